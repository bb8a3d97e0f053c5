//! The MCMC kernels (`shaders/train/mcmc_*.wgsl`) and one refinement applied with them.

use anyhow::Result;

use super::relocation::{
    FootprintBounds, RefineReport, RelocationPlan, mark_oversized, opacities_of, plan_growth, plan_relocation,
};
use super::{NOISE_GATE_K, NOISE_GATE_T};
use crate::gpu::wgsl::Defs;
use crate::gpu::{GpuContext, Kernel, KernelSource, Workgroups};
use crate::train::params::{GROUPS, Group, TrainParams};

const WG_SIZE: u32 = 256;

const NOISE_WGSL: &str = include_str!("../../../shaders/train/mcmc_noise.wgsl");
const REGULARISE_WGSL: &str = include_str!("../../../shaders/train/mcmc_regularise.wgsl");
const ROWS_WGSL: &str = include_str!("../../../shaders/train/mcmc_rows.wgsl");

crate::wgsl_struct! {
    /// The noise step's parameters (`NoiseUniforms` in `mcmc_noise.wgsl`).
    pub(crate) struct NoiseUniforms {
        count: u32,
        seed: u32,
        _pad0: u32,
        _pad1: u32,
        /// noise_lr × the current position learning rate.
        scale: f32,
        gate_k: f32,
        gate_t: f32,
        _pad2: f32,
    }
}

crate::wgsl_struct! {
    /// The regularisers' parameters (`RegulariseUniforms` in `mcmc_regularise.wgsl`).
    pub(crate) struct RegulariseUniforms {
        count: u32,
        _pad0: u32,
        _pad1: u32,
        _pad2: u32,
        /// opacity_weight / n.
        opacity_coeff: f32,
        /// scale_weight / (3n).
        scale_coeff: f32,
        _pad3: f32,
        _pad4: f32,
    }
}

crate::wgsl_struct! {
    /// One row-edit dispatch's parameters (`RowUniforms` in `mcmc_rows.wgsl`).
    pub(crate) struct RowUniforms {
        ops: u32,
        /// f32 values per row.
        stride: u32,
        _pad0: u32,
        _pad1: u32,
    }
}

/// The MCMC kernels: noise, regularise, rows.
pub(crate) fn kernel_sources() -> [KernelSource; 3] {
    [
        KernelSource::new("mcmc noise", &[NOISE_WGSL], "main", Defs::PLAIN),
        KernelSource::new("mcmc regularise", &[REGULARISE_WGSL], "main", Defs::PLAIN),
        KernelSource::new("mcmc rows", &[ROWS_WGSL], "main", Defs::PLAIN),
    ]
}

/// The compiled MCMC kernels and their per-step uniform buffers.
pub struct McmcKernels {
    noise: Kernel,
    regularise: Kernel,
    rows: Kernel,
    noise_uniforms: wgpu::Buffer,
    regularise_uniforms: wgpu::Buffer,
}

impl McmcKernels {
    pub fn new(ctx: &GpuContext) -> McmcKernels {
        let [noise, regularise, rows] = kernel_sources().map(|k| Kernel::new(ctx, &k));
        McmcKernels {
            noise,
            regularise,
            rows,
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
            scale,
            gate_k: NOISE_GATE_K,
            gate_t: NOISE_GATE_T,
            ..bytemuck::Zeroable::zeroed()
        };
        ctx.queue
            .write_buffer(&self.noise_uniforms, 0, bytemuck::bytes_of(&u));
        let p = &params.params;
        self.noise.dispatch(
            ctx,
            encoder,
            &[
                &self.noise_uniforms,
                &p[Group::Means as usize],
                &p[Group::LogScales as usize],
                &p[Group::Quats as usize],
                &p[Group::RawOpacities as usize],
            ],
            Workgroups::covering(params.count, WG_SIZE),
        );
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
            opacity_coeff: opacity_weight / n as f32,
            scale_coeff: scale_weight / (3 * n) as f32,
            ..bytemuck::Zeroable::zeroed()
        };
        ctx.queue
            .write_buffer(&self.regularise_uniforms, 0, bytemuck::bytes_of(&u));
        let p = &params.params;
        self.regularise.dispatch(
            ctx,
            encoder,
            &[
                &self.regularise_uniforms,
                &p[Group::RawOpacities as usize],
                &p[Group::LogScales as usize],
                grad_raw_opacities,
                grad_log_scales,
            ],
            Workgroups::covering(n, WG_SIZE),
        );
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
            ..bytemuck::Zeroable::zeroed()
        };
        let uniforms = ctx.params_from("mcmc rows uniforms", &u);
        let ops_buffer = ctx.storage_from("mcmc row ops", ops);
        self.rows.dispatch(
            ctx,
            encoder,
            &[&uniforms, buffer, &ops_buffer],
            Workgroups::covering(ops.len() as u32 * stride, WG_SIZE),
        );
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
