//! 3DGS-MCMC (Kheradmand et al. 2024, as in gsplat's `MCMCStrategy` and ubc-vision/3dgs-mcmc): the
//! per-step position noise, the gradients of the opacity and scale regularisers, and relocation and growth
//! every 100 steps. Kernels: `shaders/train/mcmc_noise.wgsl`, `shaders/train/mcmc_regularise.wgsl`,
//! `shaders/train/mcmc_rows.wgsl`.
//!
//! Relocation (the paper's Eq. 9, with gsplat's clamp): a source sampled `N − 1` times gets
//! `o' = clamp(1 − (1 − o)^(1/N), 0.005, 1 − ε)` and scales `s·o/d` with
//! `d = Σ_{i=1..N} Σ_{k=0..i−1} C(i−1, k)·(−1)^k·o'^(k+1)/√(k+1)` (`N ≤ 51`); its copies take the same
//! values; Adam moments are zeroed at the sources, appended rows start with zero moments, and relocated
//! dead rows keep theirs (as gsplat's `relocate` does).

use anyhow::Result;
use rand::RngExt;

use super::params::{GROUPS, Group, TrainParams};
use crate::gpu::{GpuContext, dispatch_size};

/// Opacity at or below which a Gaussian is dead.
pub const MIN_OPACITY: f32 = 0.005;
/// The noise learning rate of every paper run.
pub const NOISE_LR: f32 = 5e5;
/// Steepness and threshold of the noise gate σ(−k·(o − t)).
pub const NOISE_GATE_K: f32 = 100.0;
pub const NOISE_GATE_T: f32 = 0.005;
/// Largest sample count the binomial correction handles; larger counts are clamped to it.
pub const MAX_RELOCATION_RATIO: usize = 51;
/// Growth factor per refinement.
pub const GROWTH: f64 = 1.05;

const WG_SIZE: u32 = 256;

/// `C(n, k)` for `n, k < MAX_RELOCATION_RATIO`.
pub fn binomial_table() -> Vec<Vec<f64>> {
    let n = MAX_RELOCATION_RATIO;
    let mut table = vec![vec![0.0; n]; n];
    for i in 0..n {
        table[i][0] = 1.0;
        for k in 1..=i {
            table[i][k] = table[i - 1][k - 1] + if k < i { table[i - 1][k] } else { 0.0 };
        }
    }
    table
}

/// The relocated opacity and the factor on the scales for a Gaussian of opacity `o` shared by `n` copies
/// (`n` clamped to [1, 51]).
pub fn relocated_opacity_and_scale(o: f64, n: usize, binomial: &[Vec<f64>]) -> (f64, f64) {
    let n = n.clamp(1, MAX_RELOCATION_RATIO);
    let eps = f64::from(f32::EPSILON);
    let new_o = (1.0 - (1.0 - o).powf(1.0 / n as f64)).clamp(f64::from(MIN_OPACITY), 1.0 - eps);
    let mut denom = 0.0;
    for i in 1..=n {
        for (k, &choose) in binomial[i - 1].iter().enumerate().take(i) {
            let sign = if k % 2 == 0 { 1.0 } else { -1.0 };
            denom += choose * sign * new_o.powi(k as i32 + 1) / ((k + 1) as f64).sqrt();
        }
    }
    (new_o, o / denom)
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

fn logit(p: f64) -> f64 {
    (p / (1.0 - p)).ln()
}

/// A source's new values, after relocation or growth.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SourceUpdate {
    pub index: u32,
    pub raw_opacity: f32,
    /// Added to each of the three log-scales: `ln(o/d)`.
    pub log_scale_delta: f32,
}

/// What one relocation or one growth does to the rows.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RelocationPlan {
    pub sources: Vec<SourceUpdate>,
    /// `(dst, src)`: row `dst` becomes a copy of the updated row `src`.
    pub copies: Vec<(u32, u32)>,
    /// Whether the destinations are new rows (growth: zero moments) or dead ones (keep their moments).
    pub appended: bool,
}

/// Samples `count` indices with replacement, with probability proportional to `weights`.
fn multinomial(weights: &[(u32, f64)], count: usize, rng: &mut impl rand::Rng) -> Vec<u32> {
    let mut cdf = Vec::with_capacity(weights.len());
    let mut total = 0.0;
    for &(_, w) in weights {
        total += w.max(0.0);
        cdf.push(total);
    }
    (0..count)
        .map(|_| {
            let r = rng.random::<f64>() * total;
            let k = cdf.partition_point(|&c| c <= r).min(weights.len() - 1);
            weights[k].0
        })
        .collect()
}

/// Turns sampled sources into updates of those sources (with `opacities` updated in place).
fn plan_from_samples(
    sampled: &[u32],
    destinations: impl Iterator<Item = u32>,
    opacities: &mut [f64],
    binomial: &[Vec<f64>],
    appended: bool,
) -> RelocationPlan {
    let mut counts = std::collections::BTreeMap::<u32, usize>::new();
    for &s in sampled {
        *counts.entry(s).or_default() += 1;
    }
    let sources = counts
        .iter()
        .map(|(&index, &times)| {
            let (new_o, factor) = relocated_opacity_and_scale(opacities[index as usize], times + 1, binomial);
            opacities[index as usize] = new_o;
            SourceUpdate {
                index,
                raw_opacity: logit(new_o) as f32,
                log_scale_delta: factor.ln() as f32,
            }
        })
        .collect();
    let copies: Vec<(u32, u32)> = destinations.zip(sampled.iter().copied()).collect();
    for &(dst, src) in &copies {
        if (dst as usize) < opacities.len() {
            opacities[dst as usize] = opacities[src as usize];
        }
    }
    RelocationPlan {
        sources,
        copies,
        appended,
    }
}

/// Relocates the dead Gaussians onto live ones sampled ∝ opacity. `opacities` (σ of the raw values) is
/// updated to the result. `None` when nothing is dead or nothing is alive.
pub fn plan_relocation(opacities: &mut [f64], rng: &mut impl rand::Rng) -> Option<RelocationPlan> {
    let dead: Vec<u32> = (0..opacities.len() as u32)
        .filter(|&i| {
            // NaN opacities count as dead.
            let o = opacities[i as usize];
            o.is_nan() || o <= f64::from(MIN_OPACITY)
        })
        .collect();
    let alive: Vec<(u32, f64)> = (0..opacities.len() as u32)
        .filter(|&i| opacities[i as usize] > f64::from(MIN_OPACITY))
        .map(|i| (i, opacities[i as usize]))
        .collect();
    if dead.is_empty() || alive.is_empty() {
        return None;
    }
    let sampled = multinomial(&alive, dead.len(), rng);
    Some(plan_from_samples(
        &sampled,
        dead.into_iter(),
        opacities,
        &binomial_table(),
        false,
    ))
}

/// Grows by 5 % (up to `cap`): new rows copy sources sampled ∝ opacity among all Gaussians. Returns the
/// plan and the new count; `opacities` is extended to it.
pub fn plan_growth(opacities: &mut Vec<f64>, cap: usize, rng: &mut impl rand::Rng) -> Option<RelocationPlan> {
    let n = opacities.len();
    let target = cap.min((GROWTH * n as f64).floor() as usize);
    if target <= n {
        return None;
    }
    let weights: Vec<(u32, f64)> = opacities
        .iter()
        .enumerate()
        .map(|(i, &o)| (i as u32, if o.is_finite() { o } else { 0.0 }))
        .collect();
    if weights.iter().all(|&(_, w)| w <= 0.0) {
        return None;
    }
    let sampled = multinomial(&weights, target - n, rng);
    opacities.resize(target, 0.0);
    Some(plan_from_samples(
        &sampled,
        n as u32..target as u32,
        opacities,
        &binomial_table(),
        true,
    ))
}

/// σ of raw opacities, in f64.
pub fn opacities_of(raw: &[f32]) -> Vec<f64> {
    raw.iter().map(|&r| sigmoid(f64::from(r))).collect()
}

/// The PCG hash of the noise kernel.
pub fn pcg(v: u32) -> u32 {
    let state = v.wrapping_mul(747_796_405).wrapping_add(2_891_336_453);
    let word = ((state >> ((state >> 28) + 4)) ^ state).wrapping_mul(277_803_737);
    (word >> 22) ^ word
}

fn uniform01(h: u32) -> f32 {
    ((h >> 8) as f32 + 1.0) / 16_777_216.0
}

/// The three standard normals the noise kernel draws for Gaussian `index` (same hash and Box–Muller).
pub fn standard_normals(seed: u32, index: u32) -> [f32; 3] {
    let base = pcg(seed ^ pcg(index));
    let h0 = pcg(base);
    let h1 = pcg(h0);
    let h2 = pcg(h1);
    let h3 = pcg(h2);
    let tau = std::f32::consts::TAU;
    let r0 = (-2.0 * uniform01(h0).ln()).sqrt();
    let r1 = (-2.0 * uniform01(h2).ln()).sqrt();
    let (a0, a1) = (tau * uniform01(h1), tau * uniform01(h3));
    [r0 * a0.cos(), r0 * a0.sin(), r1 * a1.cos()]
}

/// The noise step's seed for training step `step` of a run seeded `seed`.
pub fn noise_seed(seed: u64, step: u64) -> u32 {
    pcg((seed as u32) ^ pcg(step as u32 ^ pcg((seed >> 32) as u32)))
}

/// CPU evaluation of the noise displacement `Σ·ε·σ(−k(o − t))·scale` of one Gaussian, in f64.
pub fn noise_displacement(
    log_scale: [f32; 3],
    quat: [f32; 4],
    raw_opacity: f32,
    eps: [f32; 3],
    scale: f64,
) -> [f64; 3] {
    let q = nalgebra::Vector4::from(quat.map(f64::from));
    let r = crate::render::reference::quat_to_rotation(&q.normalize());
    let s2: Vec<f64> = log_scale.iter().map(|&l| (2.0 * f64::from(l)).exp()).collect();
    let o = sigmoid(f64::from(raw_opacity));
    let gate = 1.0 / (1.0 + (f64::from(NOISE_GATE_K) * (o - f64::from(NOISE_GATE_T))).exp());
    let e: Vec<f64> = eps.iter().map(|&v| f64::from(v) * gate * scale).collect();
    let mut out = [0.0; 3];
    for (a, out_a) in out.iter_mut().enumerate() {
        for b in 0..3 {
            let sigma_ab: f64 = (0..3).map(|k| r[(a, k)] * s2[k] * r[(b, k)]).sum();
            *out_a += sigma_ab * e[b];
        }
    }
    out
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct NoiseUniforms {
    count: u32,
    seed: u32,
    _pad0: [u32; 2],
    scale: f32,
    gate_k: f32,
    gate_t: f32,
    _pad1: f32,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct RegulariseUniforms {
    count: u32,
    _pad0: [u32; 3],
    opacity_coeff: f32,
    scale_coeff: f32,
    _pad1: [f32; 2],
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct RowUniforms {
    ops: u32,
    stride: u32,
    _pad: [u32; 2],
}

/// The compiled MCMC kernels and their per-step uniform buffers.
pub struct McmcKernels {
    noise: wgpu::ComputePipeline,
    regularise: wgpu::ComputePipeline,
    rows: wgpu::ComputePipeline,
    noise_uniforms: wgpu::Buffer,
    regularise_uniforms: wgpu::Buffer,
}

fn dispatch(
    encoder: &mut wgpu::CommandEncoder,
    label: &str,
    pipeline: &wgpu::ComputePipeline,
    bind: &wgpu::BindGroup,
    n: u32,
) {
    let (x, y) = dispatch_size(n, WG_SIZE);
    let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
        label: Some(label),
        timestamp_writes: None,
    });
    pass.set_pipeline(pipeline);
    pass.set_bind_group(0, bind, &[]);
    pass.dispatch_workgroups(x, y, 1);
}

impl McmcKernels {
    pub fn new(ctx: &GpuContext) -> McmcKernels {
        McmcKernels {
            noise: ctx.compute_pipeline(
                "mcmc noise",
                include_str!("../../shaders/train/mcmc_noise.wgsl"),
                "main",
            ),
            regularise: ctx.compute_pipeline(
                "mcmc regularise",
                include_str!("../../shaders/train/mcmc_regularise.wgsl"),
                "main",
            ),
            rows: ctx.compute_pipeline(
                "mcmc rows",
                include_str!("../../shaders/train/mcmc_rows.wgsl"),
                "main",
            ),
            noise_uniforms: ctx.params_from(
                "mcmc noise uniforms",
                &<NoiseUniforms as bytemuck::Zeroable>::zeroed(),
            ),
            regularise_uniforms: ctx.params_from(
                "mcmc regularise uniforms",
                &<RegulariseUniforms as bytemuck::Zeroable>::zeroed(),
            ),
        }
    }

    /// Records the position noise of the live Gaussians: `scale` = noise_lr × the current position lr.
    pub fn record_noise(
        &self,
        ctx: &GpuContext,
        encoder: &mut wgpu::CommandEncoder,
        params: &TrainParams,
        seed: u32,
        scale: f32,
    ) {
        if params.count == 0 {
            return;
        }
        let u = NoiseUniforms {
            count: params.count,
            seed,
            _pad0: [0; 2],
            scale,
            gate_k: NOISE_GATE_K,
            gate_t: NOISE_GATE_T,
            _pad1: 0.0,
        };
        ctx.queue
            .write_buffer(&self.noise_uniforms, 0, bytemuck::bytes_of(&u));
        let p = &params.params;
        let bind = ctx.bind_group(
            &self.noise,
            &[
                &self.noise_uniforms,
                &p[Group::Means as usize],
                &p[Group::LogScales as usize],
                &p[Group::Quats as usize],
                &p[Group::RawOpacities as usize],
            ],
        );
        dispatch(encoder, "mcmc noise", &self.noise, &bind, params.count);
    }

    /// Records adding the regularisers' gradients (`opacity_weight`·mean σ(o), `scale_weight`·mean exp(s))
    /// to the gradient buffers of raw opacities and log-scales.
    #[allow(clippy::too_many_arguments)]
    pub fn record_regularisers(
        &self,
        ctx: &GpuContext,
        encoder: &mut wgpu::CommandEncoder,
        params: &TrainParams,
        grad_raw_opacities: &wgpu::Buffer,
        grad_log_scales: &wgpu::Buffer,
        opacity_weight: f32,
        scale_weight: f32,
    ) {
        let n = params.count;
        if n == 0 {
            return;
        }
        let u = RegulariseUniforms {
            count: n,
            _pad0: [0; 3],
            opacity_coeff: opacity_weight / n as f32,
            scale_coeff: scale_weight / (3 * n) as f32,
            _pad1: [0.0; 2],
        };
        ctx.queue
            .write_buffer(&self.regularise_uniforms, 0, bytemuck::bytes_of(&u));
        let p = &params.params;
        let bind = ctx.bind_group(
            &self.regularise,
            &[
                &self.regularise_uniforms,
                &p[Group::RawOpacities as usize],
                &p[Group::LogScales as usize],
                grad_raw_opacities,
                grad_log_scales,
            ],
        );
        dispatch(encoder, "mcmc regularise", &self.regularise, &bind, n);
    }

    fn record_rows(
        &self,
        ctx: &GpuContext,
        encoder: &mut wgpu::CommandEncoder,
        buffer: &wgpu::Buffer,
        stride: u32,
        ops: &[[u32; 4]],
    ) {
        if ops.is_empty() {
            return;
        }
        let u = RowUniforms {
            ops: ops.len() as u32,
            stride,
            _pad: [0; 2],
        };
        let uniforms = ctx.params_from("mcmc rows uniforms", &u);
        let ops_buffer = ctx.storage_from("mcmc row ops", ops);
        let bind = ctx.bind_group(&self.rows, &[&uniforms, buffer, &ops_buffer]);
        dispatch(encoder, "mcmc rows", &self.rows, &bind, ops.len() as u32 * stride);
    }

    /// Applies a plan on the GPU: updates the sources (opacity, scales, zero moments), then writes the
    /// copies (and zero moments for appended rows). `params.count` must already cover the destinations.
    pub fn apply(&self, ctx: &GpuContext, params: &TrainParams, plan: &RelocationPlan) -> Result<()> {
        if let Some(&(dst, _)) = plan.copies.iter().max_by_key(|c| c.0) {
            anyhow::ensure!(
                dst < params.count,
                "relocation writes row {dst} beyond the {} live rows",
                params.count
            );
        }
        let set = |i: u32, v: f32| [i, 0, 1, v.to_bits()];
        let add = |i: u32, v: f32| [i, 0, 2, v.to_bits()];
        let opacity_ops: Vec<[u32; 4]> = plan.sources.iter().map(|s| set(s.index, s.raw_opacity)).collect();
        let scale_ops: Vec<[u32; 4]> = plan
            .sources
            .iter()
            .map(|s| add(s.index, s.log_scale_delta))
            .collect();
        let zero_sources: Vec<[u32; 4]> = plan.sources.iter().map(|s| set(s.index, 0.0)).collect();
        let copy_ops: Vec<[u32; 4]> = plan.copies.iter().map(|&(dst, src)| [dst, src, 0, 0]).collect();
        let zero_new: Vec<[u32; 4]> = plan.copies.iter().map(|&(dst, _)| set(dst, 0.0)).collect();

        let mut encoder = ctx.device.create_command_encoder(&Default::default());
        let p = &params.params;
        self.record_rows(
            ctx,
            &mut encoder,
            &p[Group::RawOpacities as usize],
            1,
            &opacity_ops,
        );
        self.record_rows(ctx, &mut encoder, &p[Group::LogScales as usize], 3, &scale_ops);
        for (gi, &g) in GROUPS.iter().enumerate() {
            let stride = params.stride(g);
            self.record_rows(ctx, &mut encoder, &params.exp_avg[gi], stride, &zero_sources);
            self.record_rows(ctx, &mut encoder, &params.exp_avg_sq[gi], stride, &zero_sources);
        }
        for (gi, &g) in GROUPS.iter().enumerate() {
            let stride = params.stride(g);
            self.record_rows(ctx, &mut encoder, &p[gi], stride, &copy_ops);
            if plan.appended {
                self.record_rows(ctx, &mut encoder, &params.exp_avg[gi], stride, &zero_new);
                self.record_rows(ctx, &mut encoder, &params.exp_avg_sq[gi], stride, &zero_new);
            }
        }
        ctx.queue.submit([encoder.finish()]);
        Ok(())
    }
}

/// The footprint past which a Gaussian is relocated as if it were dead. A splat far larger than the
/// scene, or one that covers most of a training image, costs every render that sees it (its tiles) and
/// MCMC's scale regulariser alone does not stop a few from growing; 3DGS prunes the same two ways (world
/// size against the scene's extent, screen radius). Relocating instead of pruning keeps MCMC's count and
/// its opacity-preserving split of the sources.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FootprintBounds {
    /// Largest axis scale (σ), world units.
    pub max_world_scale: f32,
    /// Largest screen radius over the renders since the last refinement, pixels.
    pub max_screen_radius: u32,
}

/// What one refinement did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RefineReport {
    /// Dead Gaussians moved onto live ones (the oversized included).
    pub relocated: usize,
    /// Of those, the ones relocated for their footprint.
    pub oversized: usize,
    pub added: usize,
}

/// Marks the Gaussians past `bounds` dead in `opacities` (so relocation moves them and samples no copy
/// from them). Returns how many there were.
pub fn mark_oversized(
    opacities: &mut [f64],
    log_scales: &[f32],
    screen_radii: &[u32],
    bounds: &FootprintBounds,
) -> usize {
    let log_bound = bounds.max_world_scale.ln();
    let mut marked = 0;
    for (i, o) in opacities.iter_mut().enumerate() {
        let largest = log_scales[3 * i..3 * i + 3]
            .iter()
            .copied()
            .fold(f32::MIN, f32::max);
        let oversized = largest > log_bound || screen_radii[i] > bounds.max_screen_radius;
        if oversized && *o > f64::from(MIN_OPACITY) {
            *o = 0.0;
            marked += 1;
        }
    }
    marked
}

/// One MCMC refinement: relocation of the dead and the oversized, then 5 % growth up to `cap`, applied
/// on the GPU (buffers grow as needed). Clears the screen radii for the next interval.
pub fn refine(
    ctx: &GpuContext,
    kernels: &McmcKernels,
    params: &mut TrainParams,
    cap: u32,
    bounds: &FootprintBounds,
    rng: &mut impl rand::Rng,
) -> Result<RefineReport> {
    let mut opacities = opacities_of(&params.download_raw_opacities(ctx));
    let oversized = mark_oversized(
        &mut opacities,
        &params.download_log_scales(ctx),
        &params.download_screen_radii(ctx),
        bounds,
    );
    let mut report = RefineReport {
        oversized,
        ..RefineReport::default()
    };
    if let Some(plan) = plan_relocation(&mut opacities, rng) {
        report.relocated = plan.copies.len();
        kernels.apply(ctx, params, &plan)?;
    }
    if let Some(plan) = plan_growth(&mut opacities, cap.max(params.count) as usize, rng) {
        report.added = plan.copies.len();
        let new_count = opacities.len() as u32;
        params.ensure_capacity(ctx, new_count, cap.max(new_count))?;
        params.count = new_count;
        kernels.apply(ctx, params, &plan)?;
    }
    params.clear_screen_radii(ctx);
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::Gaussians;
    use rand::SeedableRng;

    #[test]
    fn relocation_formula_matches_direct_evaluation() {
        let table = binomial_table();
        assert_eq!(table[4][2], 6.0);
        assert_eq!(table[50][25], 126_410_606_437_752.0);
        // The example of the notes: o = 0.9, N = 2.
        let (o, s) = relocated_opacity_and_scale(0.9, 2, &table);
        assert!(
            (o - (1.0 - 0.1f64.sqrt())).abs() < 1e-12 && (o - 0.684).abs() < 5e-4,
            "o' = {o}"
        );
        let direct = 0.9 / (o + (o - o * o / 2f64.sqrt()));
        assert!(
            (s - direct).abs() < 1e-12 && (s - 0.868).abs() < 5e-4,
            "scale factor {s}"
        );
        // N = 1 leaves the Gaussian unchanged.
        let (o1, s1) = relocated_opacity_and_scale(0.37, 1, &table);
        assert!((o1 - 0.37).abs() < 1e-12 && (s1 - 1.0).abs() < 1e-12);
        // N = 3, written out: d = o' + (o' − o'²/√2) + (o' − 2o'²/√2 + o'³/√3).
        let (o3, s3) = relocated_opacity_and_scale(0.5, 3, &table);
        let e = 1.0 - 0.5f64.powf(1.0 / 3.0);
        let d = e + (e - e * e / 2f64.sqrt()) + (e - 2.0 * e * e / 2f64.sqrt() + e.powi(3) / 3f64.sqrt());
        assert!((o3 - e).abs() < 1e-12 && (s3 - 0.5 / d).abs() < 1e-12);
        // The clamp: a tiny opacity split many ways stays at the dead threshold.
        let (oc, _) = relocated_opacity_and_scale(0.006, 40, &table);
        assert_eq!(oc, f64::from(MIN_OPACITY));
        // Counts above 51 are clamped to 51.
        assert_eq!(
            relocated_opacity_and_scale(0.8, 80, &table),
            relocated_opacity_and_scale(0.8, 51, &table)
        );
    }

    #[test]
    fn relocation_plan_moves_dead_onto_live_by_opacity() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let mut o = vec![0.9, 0.001, 0.0, 0.6, 0.004, 0.00499];
        let plan = plan_relocation(&mut o, &mut rng).unwrap();
        let dead: Vec<u32> = plan.copies.iter().map(|c| c.0).collect();
        assert_eq!(dead, vec![1, 2, 4, 5]);
        assert!(plan.copies.iter().all(|c| c.1 == 0 || c.1 == 3));
        let table = binomial_table();
        for s in &plan.sources {
            let times = plan.copies.iter().filter(|c| c.1 == s.index).count();
            let orig = [0.9, 0.0, 0.0, 0.6][s.index as usize];
            let (new_o, factor) = relocated_opacity_and_scale(orig, times + 1, &table);
            assert!((sigmoid(f64::from(s.raw_opacity)) - new_o).abs() < 1e-6);
            assert!((f64::from(s.log_scale_delta) - factor.ln()).abs() < 1e-6);
            assert!((o[s.index as usize] - new_o).abs() < 1e-12);
        }
        // Sampling ∝ opacity: over many draws the 0.9 : 0.6 ratio shows.
        let weights = [(0u32, 0.9), (1, 0.6), (2, 0.0)];
        let draws = multinomial(&weights, 20_000, &mut rng);
        let zeros = draws.iter().filter(|&&d| d == 0).count() as f64;
        assert!(draws.iter().all(|&d| d != 2));
        assert!((zeros / 20_000.0 - 0.6).abs() < 0.02);
        // Growth: 5 %, capped.
        let mut o = vec![0.5; 100];
        let plan = plan_growth(&mut o, 1000, &mut rng).unwrap();
        assert_eq!((plan.copies.len(), o.len(), plan.appended), (5, 105, true));
        let mut o = vec![0.5; 100];
        assert!(plan_growth(&mut o, 100, &mut rng).is_none());
    }

    fn small_scene(n: usize) -> Gaussians {
        let k = 16;
        Gaussians {
            sh_degree: 3,
            means: (0..n)
                .map(|i| [i as f32 * 0.1, -(i as f32) * 0.05, 1.0 + i as f32 * 0.01])
                .collect(),
            log_scales: (0..n)
                .map(|i| [-1.0 - 0.1 * i as f32, -0.5, -2.0 + 0.05 * i as f32])
                .collect(),
            quats: (0..n).map(|i| [1.0, 0.1 * i as f32, -0.2, 0.3]).collect(),
            raw_opacities: (0..n).map(|i| -6.0 + 0.8 * i as f32).collect(),
            sh: (0..n * k * 3).map(|j| (j % 13) as f32 * 0.01).collect(),
        }
    }

    #[test]
    #[allow(clippy::needless_range_loop)] // parallel arrays indexed together
    fn gpu_noise_matches_cpu_evaluation() {
        let ctx = GpuContext::new().unwrap();
        let kernels = McmcKernels::new(&ctx);
        let g = small_scene(20);
        let params = TrainParams::new(&ctx, &g, 32).unwrap();
        let seed = noise_seed(7, 123);
        let scale = NOISE_LR * 1.6e-4 * 0.01;
        let mut encoder = ctx.device.create_command_encoder(&Default::default());
        kernels.record_noise(&ctx, &mut encoder, &params, seed, scale);
        ctx.queue.submit([encoder.finish()]);
        let after = params.download(&ctx);
        let mut moved = 0;
        for i in 0..g.len() {
            let eps = standard_normals(seed, i as u32);
            let d = noise_displacement(
                g.log_scales[i],
                g.quats[i],
                g.raw_opacities[i],
                eps,
                f64::from(scale),
            );
            for c in 0..3 {
                let got = f64::from(after.means[i][c]) - f64::from(g.means[i][c]);
                assert!(
                    (got - d[c]).abs() < 1e-6 + 1e-4 * d[c].abs(),
                    "Gaussian {i} axis {c}: {got} vs {}",
                    d[c]
                );
                if d[c].abs() > 1e-5 {
                    moved += 1;
                }
            }
        }
        assert!(moved > 10, "the low-opacity Gaussians must move");
        // Opaque Gaussians barely move: the gate at o = 0.9 is e^-89.5.
        let last = g.len() - 1;
        assert!((after.means[last][0] - g.means[last][0]).abs() < 1e-9);
    }

    #[test]
    fn hashed_normals_are_standard() {
        let n = 30_000;
        let v: Vec<f64> = (0..n)
            .flat_map(|i| standard_normals(99, i))
            .map(f64::from)
            .collect();
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        let var = v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / v.len() as f64;
        assert!(
            mean.abs() < 0.02 && (var - 1.0).abs() < 0.03,
            "mean {mean} var {var}"
        );
        assert_ne!(noise_seed(1, 5), noise_seed(1, 6));
    }

    #[test]
    fn gpu_regulariser_gradients_match_formula() {
        let ctx = GpuContext::new().unwrap();
        let kernels = McmcKernels::new(&ctx);
        let g = small_scene(10);
        let params = TrainParams::new(&ctx, &g, 10).unwrap();
        let base_op: Vec<f32> = (0..10).map(|i| i as f32 * 0.1).collect();
        let base_sc: Vec<f32> = (0..30).map(|i| -(i as f32) * 0.01).collect();
        let grad_op = ctx.storage_from("g op", &base_op);
        let grad_sc = ctx.storage_from("g sc", &base_sc);
        let mut encoder = ctx.device.create_command_encoder(&Default::default());
        kernels.record_regularisers(&ctx, &mut encoder, &params, &grad_op, &grad_sc, 0.01, 0.01);
        ctx.queue.submit([encoder.finish()]);
        let op: Vec<f32> = ctx.read_buffer(&grad_op, 10);
        let sc: Vec<f32> = ctx.read_buffer(&grad_sc, 30);
        // Finite differences of the regulariser itself.
        let reg = |raw: &[f32], ls: &[[f32; 3]]| -> f64 {
            0.01 * raw.iter().map(|&r| sigmoid(f64::from(r))).sum::<f64>() / raw.len() as f64
                + 0.01 * ls.iter().flatten().map(|&l| f64::from(l).exp()).sum::<f64>() / (3 * ls.len()) as f64
        };
        let h = 1e-3f32;
        for i in 0..10 {
            let (mut a, mut b) = (g.raw_opacities.clone(), g.raw_opacities.clone());
            a[i] += h;
            b[i] -= h;
            let fd = (reg(&a, &g.log_scales) - reg(&b, &g.log_scales)) / (2.0 * f64::from(h));
            assert!(
                (f64::from(op[i] - base_op[i]) - fd).abs() < 1e-7 + 1e-3 * fd.abs(),
                "opacity {i}"
            );
            for c in 0..3 {
                let (mut a, mut b) = (g.log_scales.clone(), g.log_scales.clone());
                a[i][c] += h;
                b[i][c] -= h;
                let fd = (reg(&g.raw_opacities, &a) - reg(&g.raw_opacities, &b)) / (2.0 * f64::from(h));
                let got = f64::from(sc[3 * i + c] - base_sc[3 * i + c]);
                assert!(
                    (got - fd).abs() < 1e-8 + 1e-3 * fd.abs(),
                    "scale {i},{c}: {got} vs {fd}"
                );
            }
        }
    }

    const UNBOUNDED: FootprintBounds = FootprintBounds {
        max_world_scale: f32::INFINITY,
        max_screen_radius: u32::MAX,
    };

    #[test]
    fn gpu_refine_relocates_the_oversized() {
        let ctx = GpuContext::new().unwrap();
        let kernels = McmcKernels::new(&ctx);
        let mut g = small_scene(40);
        // Gaussian 0 is dead (opacity 0.0025); 20 is huge in the world, 30 on the screen.
        g.log_scales[20] = [5.0, -1.0, -1.0];
        let mut params = TrainParams::new(&ctx, &g, 40).unwrap();
        let mut radii = vec![3u32; 40];
        radii[30] = 500;
        ctx.queue
            .write_buffer(&params.screen_radii, 0, bytemuck::cast_slice(&radii));
        let bounds = FootprintBounds {
            max_world_scale: 10.0,
            max_screen_radius: 100,
        };
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let report = refine(&ctx, &kernels, &mut params, 40, &bounds, &mut rng).unwrap();
        assert_eq!(
            report,
            RefineReport {
                relocated: 3,
                oversized: 2,
                added: 0
            }
        );
        let after = params.download(&ctx);
        assert!(after.log_scales.iter().flatten().all(|&l| l < 10f32.ln()));
        for i in [0, 20, 30] {
            assert_ne!(after.means[i], g.means[i], "Gaussian {i} was not relocated");
        }
        let unchanged = (1..40).filter(|&i| after.means[i] == g.means[i]).count();
        assert_eq!(unchanged, 37);
        assert!(params.download_screen_radii(&ctx).iter().all(|&r| r == 0));
    }

    #[test]
    #[allow(clippy::needless_range_loop)] // parallel arrays indexed together
    fn gpu_refine_relocates_and_grows() {
        let ctx = GpuContext::new().unwrap();
        let kernels = McmcKernels::new(&ctx);
        let mut g = small_scene(40);
        // Eight dead Gaussians, the rest alive.
        for i in 0..8 {
            g.raw_opacities[i * 5] = -9.0;
        }
        let mut params = TrainParams::new(&ctx, &g, 40).unwrap();
        // Non-zero moments everywhere, to see which are reset.
        for gi in 0..5 {
            let n = 40 * params.stride(GROUPS[gi]) as usize;
            ctx.queue
                .write_buffer(&params.exp_avg[gi], 0, bytemuck::cast_slice(&vec![1.0f32; n]));
            ctx.queue
                .write_buffer(&params.exp_avg_sq[gi], 0, bytemuck::cast_slice(&vec![2.0f32; n]));
        }
        let mut rng = rand::rngs::StdRng::seed_from_u64(11);
        let mut expected_rng = rand::rngs::StdRng::seed_from_u64(11);
        let report = refine(&ctx, &kernels, &mut params, 1000, &UNBOUNDED, &mut rng).unwrap();
        assert_eq!((report.relocated, report.added, params.count), (8, 2, 42));
        assert_eq!(report.oversized, 0);
        assert!(params.capacity >= 42);
        // Replay the plans on the CPU.
        let mut o = opacities_of(&g.raw_opacities);
        let reloc = plan_relocation(&mut o, &mut expected_rng).unwrap();
        let growth = plan_growth(&mut o, 1000, &mut expected_rng).unwrap();
        let mut cpu = super::super::params::gaussians_to_groups(&g);
        for plan in [&reloc, &growth] {
            for s in &plan.sources {
                cpu[3][s.index as usize] = s.raw_opacity;
                for c in 0..3 {
                    cpu[1][3 * s.index as usize + c] += s.log_scale_delta;
                }
            }
            for (gi, &grp) in GROUPS.iter().enumerate() {
                let st = params.stride(grp) as usize;
                for &(dst, src) in &plan.copies {
                    let row: Vec<f32> = cpu[gi][src as usize * st..(src as usize + 1) * st].to_vec();
                    if dst as usize * st >= cpu[gi].len() {
                        cpu[gi].extend_from_slice(&row);
                    } else {
                        cpu[gi][dst as usize * st..(dst as usize + 1) * st].copy_from_slice(&row);
                    }
                }
            }
        }
        let gpu = params.download_params(&ctx);
        for gi in 0..5 {
            assert_eq!(gpu[gi].len(), cpu[gi].len());
            for (a, b) in gpu[gi].iter().zip(&cpu[gi]) {
                assert!((a - b).abs() < 1e-6, "group {gi}: {a} vs {b}");
            }
        }
        let (m, v) = params.download_moments(&ctx);
        let zeroed: std::collections::BTreeSet<u32> = reloc
            .sources
            .iter()
            .chain(&growth.sources)
            .map(|s| s.index)
            .chain(40..42)
            .collect();
        for i in 0..42u32 {
            let want_m = if zeroed.contains(&i) { 0.0 } else { 1.0 };
            assert_eq!(m[3][i as usize], want_m, "exp_avg of opacity {i}");
            assert_eq!(v[4][i as usize * 48 + 7], 2.0 * want_m, "exp_avg_sq of SH {i}");
        }
        // Every relocated Gaussian is alive now.
        assert!(
            opacities_of(&gpu[3])
                .iter()
                .all(|&o| o >= f64::from(MIN_OPACITY) - 1e-6)
        );
    }
}
