//! Adam on the GPU (`shaders/train/adam.wgsl`), PyTorch's bias-corrected formulation, one dispatch per parameter
//! group, and the plain f64 CPU reference the tests compare it with.
//!
//! Per element, at global step `t ≥ 1` with gradient `g`:
//! `m ← β₁m + (1−β₁)g`, `v ← β₂v + (1−β₂)g²`, `p ← p − (lr / (1−β₁ᵗ)) · m / (√v / √(1−β₂ᵗ) + ε)`.

use anyhow::Result;

use crate::gpu::wgsl::Defs;
use crate::gpu::{GpuContext, Kernel, KernelSource, Workgroups};

/// The hyperparameters shared by every group (3DGS: β 0.9 / 0.999, ε 1e-15).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AdamHyper {
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
}

impl Default for AdamHyper {
    fn default() -> Self {
        AdamHyper {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-15,
        }
    }
}

/// Learning rates of one group for one step: within each row of `stride` values, the first `head` use
/// `lr_head` and the rest `lr_tail`; only the first `active` values of a row are updated.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GroupRates {
    pub stride: u32,
    pub head: u32,
    pub lr_head: f32,
    pub lr_tail: f32,
    /// Values of each row Adam updates; the rest have had zero gradient and zero moments since the start
    /// (SH bands above the active degree), where a full update would leave them as they are.
    pub active: u32,
}

impl GroupRates {
    /// One learning rate for every element.
    pub fn uniform(stride: u32, lr: f32) -> GroupRates {
        GroupRates {
            stride,
            head: stride,
            lr_head: lr,
            lr_tail: lr,
            active: stride,
        }
    }

    pub fn lr_of(&self, element: usize) -> f32 {
        if (element % self.stride as usize) < self.head as usize {
            self.lr_head
        } else {
            self.lr_tail
        }
    }

    /// Whether `element` is updated.
    pub fn is_active(&self, element: usize) -> bool {
        element % (self.stride as usize) < self.active as usize
    }
}

crate::wgsl_struct! {
    /// One group's step (`AdamUniforms` in `adam.wgsl`).
    pub(crate) struct AdamUniforms {
        rows: u32,
        row_vec4s: u32,
        /// Leading vec4s of each row that are updated.
        active_vec4s: u32,
        /// Values of each row that take `lr_head`; the rest take `lr_tail`.
        head: u32,
        lr_head: f32,
        lr_tail: f32,
        beta1: f32,
        beta2: f32,
        eps: f32,
        /// 1 − β₁ᵗ.
        bias_correction1: f32,
        /// √(1 − β₂ᵗ).
        bias_correction2_sqrt: f32,
        _pad0: f32,
    }
}

const ADAM_WGSL: &str = include_str!("../../shaders/train/adam.wgsl");

/// The Adam kernel.
pub(crate) fn kernel_sources() -> [KernelSource; 1] {
    [KernelSource::new("adam", &[ADAM_WGSL], "main", Defs::PLAIN)]
}

const WG_SIZE: u32 = 256;
/// vec4s each invocation updates (`PER_INVOCATION` in `adam.wgsl`).
const PER_INVOCATION: u32 = 4;

/// The compiled Adam kernel.
pub struct AdamKernel {
    kernel: Kernel,
}

/// The uniform buffer one group's dispatch reads; one per group so several groups can be recorded into
/// one submission.
pub struct AdamSlot {
    uniforms: wgpu::Buffer,
}

impl AdamSlot {
    pub fn new(ctx: &GpuContext) -> AdamSlot {
        AdamSlot {
            uniforms: ctx.params_from("adam uniforms", &AdamUniforms::zeroed_value()),
        }
    }
}

impl AdamUniforms {
    fn zeroed_value() -> AdamUniforms {
        bytemuck::Zeroable::zeroed()
    }
}

/// The buffers of one step of one group.
pub struct AdamBuffers<'a> {
    pub param: &'a wgpu::Buffer,
    pub grad: &'a wgpu::Buffer,
    pub exp_avg: &'a wgpu::Buffer,
    pub exp_avg_sq: &'a wgpu::Buffer,
}

impl AdamKernel {
    pub fn new(ctx: &GpuContext) -> AdamKernel {
        let [kernel] = kernel_sources().map(|k| Kernel::new(ctx, &k));
        AdamKernel { kernel }
    }

    /// Records one Adam step over the first `elements` values of a group, at global step `step ≥ 1`.
    /// The slot's uniforms are written now and take effect at the next submission. The buffers are read
    /// as vec4s: their sizes must be multiples of 16 bytes (as [`GpuContext`]'s buffers are), and values
    /// past `elements` in the last vec4 must have zero gradient and zero moments (then they stay as they are).
    #[allow(clippy::too_many_arguments)]
    pub fn record(
        &self,
        ctx: &GpuContext,
        encoder: &mut wgpu::CommandEncoder,
        slot: &AdamSlot,
        buffers: AdamBuffers,
        elements: u32,
        rates: GroupRates,
        hyper: AdamHyper,
        step: u64,
    ) -> Result<()> {
        anyhow::ensure!(step >= 1, "Adam steps count from 1");
        if elements == 0 {
            return Ok(());
        }
        let stride = rates.stride.max(1);
        // Rows of whole vec4s keep their structure (SH: 48 values); other groups are one flat row.
        let (rows, row_vec4s, active_vec4s, head) =
            if stride.is_multiple_of(4) && elements.is_multiple_of(stride) {
                (
                    elements / stride,
                    stride / 4,
                    rates.active.min(stride).div_ceil(4),
                    rates.head,
                )
            } else {
                anyhow::ensure!(
                    rates.active >= stride && rates.lr_head == rates.lr_tail,
                    "Adam: rows of {stride} values need a single learning rate and every value active"
                );
                let vec4s = elements.div_ceil(4);
                (1, vec4s, vec4s, 0)
            };
        for (b, what) in [
            (buffers.param, "param"),
            (buffers.grad, "grad"),
            (buffers.exp_avg, "exp_avg"),
            (buffers.exp_avg_sq, "exp_avg_sq"),
        ] {
            anyhow::ensure!(
                b.size().is_multiple_of(16) && b.size() >= u64::from(elements.div_ceil(4)) * 16,
                "Adam: the {what} buffer holds {} bytes, {elements} values need {} in whole vec4s",
                b.size(),
                u64::from(elements.div_ceil(4)) * 16
            );
        }
        let t = step as f64;
        let uniforms = AdamUniforms {
            rows,
            row_vec4s,
            active_vec4s,
            head,
            lr_head: rates.lr_head,
            lr_tail: rates.lr_tail,
            beta1: hyper.beta1,
            beta2: hyper.beta2,
            eps: hyper.eps,
            bias_correction1: (1.0 - f64::from(hyper.beta1).powf(t)) as f32,
            bias_correction2_sqrt: (1.0 - f64::from(hyper.beta2).powf(t)).sqrt() as f32,
            _pad0: 0.0,
        };
        ctx.queue
            .write_buffer(&slot.uniforms, 0, bytemuck::bytes_of(&uniforms));
        self.kernel.dispatch(
            ctx,
            encoder,
            &[
                &slot.uniforms,
                buffers.param,
                buffers.grad,
                buffers.exp_avg,
                buffers.exp_avg_sq,
            ],
            Workgroups::covering((rows * active_vec4s).div_ceil(PER_INVOCATION), WG_SIZE),
        );
        Ok(())
    }
}

/// Adam state of a small parameter vector kept on the CPU (the per-camera pose residuals), in f64.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CpuAdam {
    pub exp_avg: Vec<f64>,
    pub exp_avg_sq: Vec<f64>,
}

impl CpuAdam {
    pub fn new(len: usize) -> CpuAdam {
        CpuAdam {
            exp_avg: vec![0.0; len],
            exp_avg_sq: vec![0.0; len],
        }
    }

    /// One Adam step at global step `step ≥ 1`, `lr(i)` the learning rate of element `i`.
    pub fn step(
        &mut self,
        param: &mut [f64],
        grad: &[f64],
        lr: impl Fn(usize) -> f64,
        hyper: AdamHyper,
        step: u64,
    ) {
        let (b1, b2, eps) = (
            f64::from(hyper.beta1),
            f64::from(hyper.beta2),
            f64::from(hyper.eps),
        );
        let bc1 = 1.0 - b1.powf(step as f64);
        let bc2_sqrt = (1.0 - b2.powf(step as f64)).sqrt();
        for i in 0..param.len() {
            let g = grad[i];
            self.exp_avg[i] = b1 * self.exp_avg[i] + (1.0 - b1) * g;
            self.exp_avg_sq[i] = b2 * self.exp_avg_sq[i] + (1.0 - b2) * g * g;
            let denom = self.exp_avg_sq[i].sqrt() / bc2_sqrt + eps;
            param[i] -= lr(i) / bc1 * self.exp_avg[i] / denom;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Several GPU steps of a group of `n` values with changing gradients against the f64 reference.
    /// Inactive values (past `rates.active` in a row) get gradients too, except those sharing a vec4 with
    /// active ones (zero there, as the rasterizer's inactive SH bands are), and must not move.
    fn check_against_cpu(n: usize, rates: GroupRates) -> Vec<f32> {
        let ctx = GpuContext::new().unwrap();
        let kernel = AdamKernel::new(&ctx);
        let slot = AdamSlot::new(&ctx);
        let hyper = AdamHyper::default();
        let mut p: Vec<f64> = (0..n).map(|i| ((i * 37 % 101) as f64 / 50.0) - 1.0).collect();
        let initial = p.clone();
        let param = ctx.storage_from("p", &p.iter().map(|&x| x as f32).collect::<Vec<f32>>());
        let exp_avg = ctx.storage_zeroed("m", (n * 4) as u64);
        let exp_avg_sq = ctx.storage_zeroed("v", (n * 4) as u64);
        let mut cpu = CpuAdam::new(n);
        for step in 1..=5u64 {
            // Gradients of mixed sign and magnitude, some exactly zero (inactive SH bands).
            let shares_vec4 = |i: usize| rates.is_active(i - i % 4);
            let g: Vec<f32> = (0..n)
                .map(|i| {
                    if i % 7 == 0 || (!rates.is_active(i) && shares_vec4(i)) {
                        0.0
                    } else {
                        ((i as f32 * 0.37 + step as f32).sin()) * 10f32.powi((i % 5) as i32 - 3)
                    }
                })
                .collect();
            let grad = ctx.storage_from("g", &g);
            let mut encoder = ctx.device.create_command_encoder(&Default::default());
            kernel
                .record(
                    &ctx,
                    &mut encoder,
                    &slot,
                    AdamBuffers {
                        param: &param,
                        grad: &grad,
                        exp_avg: &exp_avg,
                        exp_avg_sq: &exp_avg_sq,
                    },
                    n as u32,
                    rates,
                    hyper,
                    step,
                )
                .unwrap();
            ctx.queue.submit([encoder.finish()]);
            let g64: Vec<f64> = (0..n)
                .map(|i| if rates.is_active(i) { f64::from(g[i]) } else { 0.0 })
                .collect();
            cpu.step(&mut p, &g64, |i| f64::from(rates.lr_of(i)), hyper, step);
        }
        let gpu_p: Vec<f32> = ctx.read_buffer(&param, n);
        let gpu_m: Vec<f32> = ctx.read_buffer(&exp_avg, n);
        let gpu_v: Vec<f32> = ctx.read_buffer(&exp_avg_sq, n);
        for i in 0..n {
            assert!(
                (f64::from(gpu_p[i]) - p[i]).abs() < 1e-6,
                "param {i}: {} vs {}",
                gpu_p[i],
                p[i]
            );
            // Relative to the gradient's scale: a moment can cancel to near zero.
            let scale = 10f64.powi((i % 5) as i32 - 3);
            let m_tol = 1e-6 * scale;
            assert!((f64::from(gpu_m[i]) - cpu.exp_avg[i]).abs() <= m_tol, "m {i}");
            let v_tol = 1e-6 * scale * scale;
            assert!((f64::from(gpu_v[i]) - cpu.exp_avg_sq[i]).abs() <= v_tol, "v {i}");
        }
        for i in (0..n).filter(|&i| !rates.is_active(i)) {
            assert_eq!(
                f64::from(gpu_p[i]),
                f64::from(initial[i] as f32),
                "inactive value {i} moved"
            );
        }
        gpu_p
    }

    #[test]
    fn gpu_adam_matches_cpu_reference() {
        // SH rows of 48 values, DC (3 values) at its own rate, every band active.
        let rates = GroupRates {
            stride: 48,
            head: 3,
            lr_head: 2.5e-3,
            lr_tail: 2.5e-3 / 20.0,
            active: 48,
        };
        let p = check_against_cpu(48 * 37, rates);
        // A DC element moved by about lr_head per step, a higher band by lr_tail (Adam's sign-like steps).
        let moved_dc = (f64::from(p[1]) - (37.0 / 50.0 - 1.0)).abs();
        assert!(
            moved_dc > 1e-3 && moved_dc < 5.0 * 2.5e-3 + 1e-6,
            "DC moved {moved_dc}"
        );
        // Degree 1 active (12 values) and degree 0 (3 values: a partial vec4).
        for active in [12, 3] {
            check_against_cpu(48 * 37, GroupRates { active, ..rates });
        }
        // Flat groups whose size is not a whole number of vec4s (means of 1001 Gaussians, opacities).
        check_against_cpu(3 * 1001, GroupRates::uniform(3, 1e-3));
        check_against_cpu(1001, GroupRates::uniform(1, 0.05));
    }
}
