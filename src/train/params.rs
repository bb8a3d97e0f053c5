//! The trained parameters on the GPU with their Adam moments: five groups (means, log-scales, quaternions,
//! raw opacities, SH), each a buffer of `capacity` rows of which the first `count` are live. MCMC growth
//! raises `count`; when it passes `capacity` every buffer is reallocated at double size (capped at the
//! Gaussian budget) and the live rows copied over, so memory follows the real count.

use anyhow::{Result, ensure};

use crate::gpu::GpuContext;
use crate::render::{Gaussians, sh_coeffs};

/// One parameter group, in the order of [`TrainParams::params`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Group {
    Means = 0,
    LogScales = 1,
    Quats = 2,
    RawOpacities = 3,
    Sh = 4,
}

pub const GROUPS: [Group; 5] = [
    Group::Means,
    Group::LogScales,
    Group::Quats,
    Group::RawOpacities,
    Group::Sh,
];

impl Group {
    pub fn name(self) -> &'static str {
        match self {
            Group::Means => "means",
            Group::LogScales => "log_scales",
            Group::Quats => "quats",
            Group::RawOpacities => "raw_opacities",
            Group::Sh => "sh",
        }
    }

    /// The profile phase of this group's Adam step.
    pub fn adam_phase(self) -> &'static str {
        match self {
            Group::Means => "adam means",
            Group::LogScales => "adam log_scales",
            Group::Quats => "adam quats",
            Group::RawOpacities => "adam raw_opacities",
            Group::Sh => "adam sh",
        }
    }
}

/// f32 values per Gaussian of a group.
pub fn group_stride(group: Group, sh_degree: u32) -> u32 {
    match group {
        Group::Means | Group::LogScales => 3,
        Group::Quats => 4,
        Group::RawOpacities => 1,
        Group::Sh => 3 * sh_coeffs(sh_degree) as u32,
    }
}

pub struct TrainParams {
    pub count: u32,
    pub capacity: u32,
    pub sh_degree: u32,
    pub params: [wgpu::Buffer; 5],
    pub exp_avg: [wgpu::Buffer; 5],
    pub exp_avg_sq: [wgpu::Buffer; 5],
    /// Per Gaussian (u32, `capacity` rows): the largest screen radius since the last refinement, which
    /// the renders raise and the refinement reads and clears.
    pub screen_radii: wgpu::Buffer,
}

/// Host copies of every group: `[group][count · stride]`.
pub type HostGroups = [Vec<f32>; 5];

pub fn gaussians_to_groups(g: &Gaussians) -> HostGroups {
    [
        g.means.iter().flatten().copied().collect(),
        g.log_scales.iter().flatten().copied().collect(),
        g.quats.iter().flatten().copied().collect(),
        g.raw_opacities.clone(),
        g.sh.clone(),
    ]
}

/// The Gaussians of `groups`, whose opacities and SH coefficients (most of the bytes) are moved, not
/// copied.
pub fn groups_to_gaussians(sh_degree: u32, groups: HostGroups) -> Gaussians {
    let [means, log_scales, quats, raw_opacities, sh] = groups;
    Gaussians {
        sh_degree,
        means: means.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
        log_scales: log_scales.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
        quats: quats.chunks_exact(4).map(|c| [c[0], c[1], c[2], c[3]]).collect(),
        raw_opacities,
        sh,
    }
}

fn group_buffer(
    ctx: &GpuContext,
    label: &str,
    capacity: u32,
    stride: u32,
    rows: &[f32],
) -> Result<wgpu::Buffer> {
    let bytes = u64::from(capacity) * u64::from(stride) * 4;
    ctx.check_storage_size(bytes, label)?;
    let buffer = ctx.storage_zeroed(label, bytes);
    if !rows.is_empty() {
        ctx.queue.write_buffer(&buffer, 0, bytemuck::cast_slice(rows));
    }
    Ok(buffer)
}

impl TrainParams {
    /// Uploads `gaussians` with zero moments into buffers of `capacity ≥ len` rows.
    pub fn new(ctx: &GpuContext, gaussians: &Gaussians, capacity: u32) -> Result<TrainParams> {
        gaussians.validate()?;
        let n = gaussians.len();
        let zeros: HostGroups = std::array::from_fn(|_| Vec::new());
        Self::from_host(
            ctx,
            gaussians.sh_degree,
            n as u32,
            capacity,
            &gaussians_to_groups(gaussians),
            &zeros,
            &zeros,
        )
    }

    /// Uploads parameters and moments (`exp_avg`/`exp_avg_sq` may be empty vectors for zeros).
    pub fn from_host(
        ctx: &GpuContext,
        sh_degree: u32,
        count: u32,
        capacity: u32,
        params: &HostGroups,
        exp_avg: &HostGroups,
        exp_avg_sq: &HostGroups,
    ) -> Result<TrainParams> {
        let capacity = capacity.max(count).max(1);
        for (gi, &group) in GROUPS.iter().enumerate() {
            let want = count as usize * group_stride(group, sh_degree) as usize;
            ensure!(
                params[gi].len() == want,
                "{} holds {} values, expected {want}",
                group.name(),
                params[gi].len()
            );
            for (what, moments) in [("exp_avg", exp_avg), ("exp_avg_sq", exp_avg_sq)] {
                ensure!(
                    moments[gi].is_empty() || moments[gi].len() == want,
                    "{what} of {} holds {} values, expected {want}",
                    group.name(),
                    moments[gi].len()
                );
            }
        }
        let make = |set: &HostGroups, what: &str| -> Result<[wgpu::Buffer; 5]> {
            let buffers: Vec<wgpu::Buffer> = GROUPS
                .iter()
                .enumerate()
                .map(|(gi, &g)| {
                    group_buffer(
                        ctx,
                        &format!("{what} {}", g.name()),
                        capacity,
                        group_stride(g, sh_degree),
                        &set[gi],
                    )
                })
                .collect::<Result<_>>()?;
            Ok(buffers.try_into().expect("five groups"))
        };
        Ok(TrainParams {
            count,
            capacity,
            sh_degree,
            screen_radii: ctx.storage_zeroed("screen radii", u64::from(capacity) * 4),
            params: make(params, "param")?,
            exp_avg: make(exp_avg, "exp_avg")?,
            exp_avg_sq: make(exp_avg_sq, "exp_avg_sq")?,
        })
    }

    pub fn stride(&self, group: Group) -> u32 {
        group_stride(group, self.sh_degree)
    }

    /// Makes room for `needed` rows: doubles the capacity (at least to `needed`, at most `limit`) and
    /// copies the live rows of every buffer. Returns whether the buffers were replaced.
    pub fn ensure_capacity(&mut self, ctx: &GpuContext, needed: u32, limit: u32) -> Result<bool> {
        if needed <= self.capacity {
            return Ok(false);
        }
        ensure!(needed <= limit, "{needed} Gaussians exceed the budget of {limit}");
        let capacity = self.capacity.saturating_mul(2).max(needed).min(limit);
        let mut encoder = ctx.device.create_command_encoder(&Default::default());
        let mut grow = |old: &[wgpu::Buffer; 5], what: &str| -> Result<[wgpu::Buffer; 5]> {
            let buffers: Vec<wgpu::Buffer> = GROUPS
                .iter()
                .enumerate()
                .map(|(gi, &g)| {
                    let stride = u64::from(group_stride(g, self.sh_degree));
                    let new =
                        group_buffer(ctx, &format!("{what} {}", g.name()), capacity, stride as u32, &[])?;
                    let live = u64::from(self.count) * stride * 4;
                    if live > 0 {
                        encoder.copy_buffer_to_buffer(&old[gi], 0, &new, 0, live);
                    }
                    Ok(new)
                })
                .collect::<Result<_>>()?;
            Ok(buffers.try_into().expect("five groups"))
        };
        let params = grow(&self.params, "param")?;
        let exp_avg = grow(&self.exp_avg, "exp_avg")?;
        let exp_avg_sq = grow(&self.exp_avg_sq, "exp_avg_sq")?;
        ctx.queue.submit([encoder.finish()]);
        self.params = params;
        self.exp_avg = exp_avg;
        self.exp_avg_sq = exp_avg_sq;
        // Radii restart at the growth; the refinement that grows clears them anyway.
        self.screen_radii = ctx.storage_zeroed("screen radii", u64::from(capacity) * 4);
        self.capacity = capacity;
        Ok(true)
    }

    /// The live rows of group `gi` ([`GROUPS`]) of the parameters (`set` 0) or of Adam's first or
    /// second moment (1, 2).
    pub fn download_tensor(&self, ctx: &GpuContext, set: usize, gi: usize) -> Vec<f32> {
        let buffers = [&self.params, &self.exp_avg, &self.exp_avg_sq][set];
        let n = self.count as usize * self.stride(GROUPS[gi]) as usize;
        ctx.read_buffer::<f32>(&buffers[gi], n)
    }

    fn read(&self, ctx: &GpuContext, set: usize) -> HostGroups {
        std::array::from_fn(|gi| self.download_tensor(ctx, set, gi))
    }

    pub fn download_params(&self, ctx: &GpuContext) -> HostGroups {
        self.read(ctx, 0)
    }

    pub fn download_moments(&self, ctx: &GpuContext) -> (HostGroups, HostGroups) {
        (self.read(ctx, 1), self.read(ctx, 2))
    }

    pub fn download(&self, ctx: &GpuContext) -> Gaussians {
        groups_to_gaussians(self.sh_degree, self.download_params(ctx))
    }

    /// The raw opacities of the live Gaussians (for MCMC sampling).
    pub fn download_raw_opacities(&self, ctx: &GpuContext) -> Vec<f32> {
        ctx.read_buffer::<f32>(&self.params[Group::RawOpacities as usize], self.count as usize)
    }

    /// The log scales of the live Gaussians, `[count × 3]`.
    pub fn download_log_scales(&self, ctx: &GpuContext) -> Vec<f32> {
        ctx.read_buffer::<f32>(&self.params[Group::LogScales as usize], 3 * self.count as usize)
    }

    /// Sets the live Gaussians' largest screen radii (one per live Gaussian), as a checkpoint kept them.
    pub fn upload_screen_radii(&self, ctx: &GpuContext, radii: &[u32]) -> Result<()> {
        ensure!(
            radii.len() == self.count as usize,
            "{} screen radii for {} Gaussians",
            radii.len(),
            self.count
        );
        if !radii.is_empty() {
            ctx.queue
                .write_buffer(&self.screen_radii, 0, bytemuck::cast_slice(radii));
        }
        Ok(())
    }

    /// The live Gaussians' largest screen radii since the last [`TrainParams::clear_screen_radii`].
    pub fn download_screen_radii(&self, ctx: &GpuContext) -> Vec<u32> {
        ctx.read_buffer::<u32>(&self.screen_radii, self.count as usize)
    }

    pub fn clear_screen_radii(&self, ctx: &GpuContext) {
        let mut encoder = ctx.device.create_command_encoder(&Default::default());
        encoder.clear_buffer(&self.screen_radii, 0, None);
        ctx.queue.submit([encoder.finish()]);
    }

    /// Bytes held on the GPU by parameters, moments and screen radii.
    pub fn gpu_bytes(&self) -> u64 {
        let per_row: u64 = GROUPS.iter().map(|&g| u64::from(self.stride(g))).sum::<u64>() * 4;
        (3 * per_row + 4) * u64::from(self.capacity)
    }
}
