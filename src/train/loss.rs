//! The training loss with its exact gradient: `L = (1 − λ)·L1 + λ·(1 − SSIM)`, λ = 0.2 by default
//! (3DGS). On a GPU it runs as the passes of `shaders/train/loss.wgsl`, with no readback; on a CPU adapter
//! (lavapipe) the same maths runs as plain Rust on the host (`loss_host.rs`), which is several times faster
//! there ([`LossDevice`]).
//!
//! Images: `rendered` is the rasterizer's RGBA f32 `[H][W][4]` (alpha ignored); `target` is RGB f32
//! `[H][W][3]`, already composited on the background. With a mask, both are zero where it does not count
//! the pixel, before anything below (nerfstudio's splatfacto), so such a pixel has no gradient and adds
//! nothing to L1 or 1 − SSIM. With N = 3·H·W:
//! - `L1 = Σ |x − y| / N` (its gradient takes sign(0) = 0, like PyTorch);
//! - SSIM is graphdeco's `ssim`: per channel, `μx = G∗x`, `σx² = G∗x² − μx²`, `σxy = G∗(xy) − μx·μy`
//!   (likewise for y), with `G` the 11×11 Gaussian window of σ 1.5 (outer product of the normalised 1-D
//!   window, [`ssim_window`]) as a zero-padded 'same' convolution; the map
//!   `s = (2μxμy + C1)(2σxy + C2) / ((μx² + μy² + C1)(σx² + σy² + C2))`, C1 = 0.01², C2 = 0.03², and
//!   `SSIM = Σ s / N`.
//!
//! Gradient: with `a = μx`, `Exx = G∗x²`, `Exy = G∗(xy)` and the four factors `n1, n2, d1, d2` of `s`,
//! `∂s/∂a = (2μy(n2 − n1) − 2μx·s·(d2 − d1)) / (d1·d2)`, `∂s/∂Exx = −s/d2`, `∂s/∂Exy = 2·n1/(d1·d2)`, and
//! since the window is symmetric the adjoint of the convolution is the same convolution, so
//! `∂SSIM/∂x = (G∗∂s/∂a + 2x·G∗∂s/∂Exx + y·G∗∂s/∂Exy) / N`. Every convolution runs as a horizontal then a
//! vertical 11-tap pass (exact for zero padding, because the window is separable). In f32 the kernels
//! evaluate the same quantities in a form without large cancellations near convergence (through
//! `(μx − μy)²` and the blurred `(x − y)²`; see `shaders/train/loss.wgsl`).

use anyhow::{Result, ensure};

use super::loss_host::HostLoss;
use crate::gpu::wgsl::Defs;
use crate::gpu::{GpuContext, Kernel, KernelSource, Workgroups};
use crate::metrics::image::ssim_window;
use crate::scene::PixelMask;

/// Weight of the D-SSIM term in 3DGS.
pub const DEFAULT_SSIM_WEIGHT: f32 = 0.2;

const LOSS_WGSL: &str = include_str!("../../shaders/train/loss.wgsl");
/// Invocations per workgroup and pixels per invocation along a row or column (as in the shader).
const WG: u32 = 64;
const SEGMENT: u32 = 32;

crate::wgsl_struct! {
    /// What every loss pass reads (`LossParams` in `loss.wgsl`).
    pub(crate) struct LossParams {
        width: u32,
        height: u32,
        /// Workgroups of the horizontal passes and of the vertical ones.
        groups_rows: u32,
        groups_columns: u32,
        ssim_weight: f32,
        /// 1 / (3·W·H).
        inv_count: f32,
        /// 1 when the mask buffer holds a [`PixelMask`]'s bits, 0 when every pixel counts.
        masked: u32,
        _pad1: u32,
    }
}

/// The loss passes in order: blur_rows_stats, ssim_terms, blur_rows_partials, gradient, finish. The SSIM
/// window is written into the WGSL from the same f64 values the host reference uses.
pub(crate) fn kernel_sources() -> [KernelSource; 5] {
    let window = ssim_window()
        .iter()
        .map(|&w| format!("{:e}", w as f32))
        .collect::<Vec<_>>()
        .join(", ");
    let window = format!("const WINDOW: array<f32, 11> = array<f32, 11>({window});");
    let parts = [window.as_str(), LOSS_WGSL];
    [
        ("loss_blur_rows_stats", "blur_rows_stats"),
        ("loss_ssim_terms", "ssim_terms"),
        ("loss_blur_rows_partials", "blur_rows_partials"),
        ("loss_gradient", "gradient"),
        ("loss_finish", "finish"),
    ]
    .map(|(label, entry)| KernelSource::new(label, &parts, entry, Defs::PLAIN))
}

/// Workgroups of the horizontal passes (one invocation per row segment) and of the vertical ones.
fn workgroups(width: u32, height: u32) -> (u32, u32) {
    (
        (height * width.div_ceil(SEGMENT)).div_ceil(WG),
        (width * height.div_ceil(SEGMENT)).div_ceil(WG),
    )
}

/// What the loss buffer holds after [`TrainingLoss::record`] when it has room for 4 values.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LossStats {
    pub loss: f32,
    /// Mean absolute error over the RGB values.
    pub l1: f32,
    /// Mean SSIM over pixels and channels.
    pub ssim: f32,
    /// Mean squared error over the RGB values (of the unclamped render).
    pub mse: f32,
}

impl LossStats {
    /// Reads the 4 values of a loss buffer (as returned by `GpuContext::read_buffer::<f32>(buf, 4)`).
    pub fn from_values(values: &[f32]) -> Option<LossStats> {
        match values {
            [loss, l1, ssim, mse, ..] => Some(LossStats {
                loss: *loss,
                l1: *l1,
                ssim: *ssim,
                mse: *mse,
            }),
            _ => None,
        }
    }

    /// PSNR in dB for images in [0, 1]: `−10·log10(MSE)` (infinite for identical images).
    pub fn psnr(&self) -> f32 {
        -10.0 * self.mse.log10()
    }
}

/// Where the loss runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LossDevice {
    /// The WGSL passes, on the adapter.
    Shader,
    /// Plain Rust on the host cores: the render is read back and the gradient written back.
    Host,
}

impl LossDevice {
    /// `Host` on a CPU adapter, where the "GPU" is the host's cores and a shader's storage accesses run
    /// one lane at a time (`nvs bench train --profile`: the loss was 62 % of a step at 768×512 on
    /// lavapipe); `Shader` otherwise.
    pub fn for_adapter(ctx: &GpuContext) -> LossDevice {
        if ctx.adapter_info.device_type == wgpu::DeviceType::Cpu {
            LossDevice::Host
        } else {
            LossDevice::Shader
        }
    }
}

/// The loss for one image size: the shader's pipelines and intermediates, or the host's scratch planes.
pub struct TrainingLoss {
    width: u32,
    height: u32,
    /// λ, the weight of `1 − SSIM`; `1 − λ` weights L1.
    pub ssim_weight: f32,
    backend: Backend,
}

enum Backend {
    Shader(ShaderLoss),
    Host(HostLoss),
}

struct ShaderLoss {
    blur_rows_stats: Kernel,
    ssim_terms: Kernel,
    blur_rows_partials: Kernel,
    gradient: Kernel,
    finish: Kernel,
    /// Eight RGB planes (as vec4 per pixel): the blurred statistics, then reused for the blurred partials.
    planes: Vec<wgpu::Buffer>,
    partials: wgpu::Buffer,
    /// The target RGB f32 `[H][W][3]`, uploaded by [`TrainingLoss::evaluate`].
    target: wgpu::Buffer,
    /// A [`PixelMask`]'s bits, uploaded by [`TrainingLoss::evaluate`] when it is given one.
    mask: wgpu::Buffer,
}

impl TrainingLoss {
    /// The loss on the device [`LossDevice::for_adapter`] picks.
    pub fn new(ctx: &GpuContext, width: u32, height: u32) -> Result<TrainingLoss> {
        TrainingLoss::on(ctx, width, height, LossDevice::for_adapter(ctx))
    }

    /// The loss on `device`. The shader allocates `9·16·W·H` bytes of intermediates on the adapter and
    /// fails when a plane exceeds its storage binding limit; either fails for an empty size.
    pub fn on(ctx: &GpuContext, width: u32, height: u32, device: LossDevice) -> Result<TrainingLoss> {
        ensure!(
            width > 0 && height > 0,
            "training loss: image size {width}×{height} is empty"
        );
        let pixels = u64::from(width) * u64::from(height);
        ensure!(
            pixels <= u64::from(u32::MAX / 4),
            "training loss: image {width}×{height} is too large"
        );
        ctx.check_storage_size(pixels * 16, "training loss (RGBA f32 image)")?;
        let backend = match device {
            LossDevice::Host => Backend::Host(HostLoss::new(width, height)),
            LossDevice::Shader => Backend::Shader(ShaderLoss::new(ctx, width, height)),
        };
        Ok(TrainingLoss {
            width,
            height,
            ssim_weight: DEFAULT_SSIM_WEIGHT,
            backend,
        })
    }

    pub fn device(&self) -> LossDevice {
        match self.backend {
            Backend::Shader(_) => LossDevice::Shader,
            Backend::Host(_) => LossDevice::Host,
        }
    }

    pub fn width(&self) -> u32 {
        self.width
    }

    pub fn height(&self) -> u32 {
        self.height
    }

    /// The loss of `rendered` (RGBA f32 `[H][W][4]` on the adapter) against `target` (RGB f32 `[H][W][3]`
    /// in host memory) over the pixels `mask` counts (all without one): writes `∂L/∂rendered` into
    /// `v_rendered` (RGBA f32 `[H][W][4]`, alpha lane 0; overwritten, not accumulated) and the loss into
    /// `loss_out[0]` (f32). When `loss_out` holds 4 f32 it also receives the mean L1, mean SSIM and mean
    /// squared error ([`LossStats`]). Submits its own work, after anything already submitted; the host
    /// device waits for the render.
    pub fn evaluate(
        &self,
        ctx: &GpuContext,
        rendered: &wgpu::Buffer,
        target: &[f32],
        mask: Option<&PixelMask>,
        v_rendered: &wgpu::Buffer,
        loss_out: &wgpu::Buffer,
    ) -> Result<()> {
        let pixels = u64::from(self.width) * u64::from(self.height);
        let size = format!("{}×{}", self.width, self.height);
        ensure!(
            rendered.size() >= pixels * 16,
            "training loss: rendered buffer is smaller than {size} RGBA f32"
        );
        ensure!(
            target.len() as u64 == pixels * 3,
            "training loss: the target holds {} values, not {size} RGB",
            target.len()
        );
        if let Some(m) = mask {
            ensure!(
                (m.width(), m.height()) == (self.width, self.height),
                "training loss: the mask is {}×{}, not {size}",
                m.width(),
                m.height()
            );
        }
        ensure!(
            v_rendered.size() >= pixels * 16,
            "training loss: gradient buffer is smaller than {size} RGBA f32"
        );
        ensure!(
            loss_out.size() >= 4,
            "training loss: the loss buffer must hold at least one f32"
        );
        ensure!(
            v_rendered != rendered,
            "training loss: the gradient buffer must differ from the render"
        );
        match &self.backend {
            Backend::Shader(shader) => {
                ctx.queue
                    .write_buffer(&shader.target, 0, bytemuck::cast_slice(target));
                if let Some(m) = mask {
                    ctx.queue
                        .write_buffer(&shader.mask, 0, bytemuck::cast_slice(m.bits()));
                }
                let mut encoder = ctx.device.create_command_encoder(&Default::default());
                shader.record(
                    ctx,
                    &mut encoder,
                    (self.width, self.height, self.ssim_weight, mask.is_some()),
                    rendered,
                    v_rendered,
                    loss_out,
                );
                ctx.queue.submit([encoder.finish()]);
            }
            Backend::Host(host) => {
                let rgba: Vec<f32> = ctx.read_buffer(rendered, 4 * pixels as usize);
                let mut grad = vec![0.0f32; 4 * pixels as usize];
                let stats = host.evaluate(&rgba, target, mask, self.ssim_weight, &mut grad);
                ctx.queue.write_buffer(v_rendered, 0, bytemuck::cast_slice(&grad));
                let values = [stats.loss, stats.l1, stats.ssim, stats.mse];
                let count = if loss_out.size() >= 16 { 4 } else { 1 };
                ctx.queue
                    .write_buffer(loss_out, 0, bytemuck::cast_slice(&values[..count]));
            }
        }
        Ok(())
    }
}

impl ShaderLoss {
    fn new(ctx: &GpuContext, width: u32, height: u32) -> ShaderLoss {
        let pixels = u64::from(width) * u64::from(height);
        let (groups_rows, groups_columns) = workgroups(width, height);
        let [blur_rows_stats, ssim_terms, blur_rows_partials, gradient, finish] =
            kernel_sources().map(|k| Kernel::new(ctx, &k));
        ShaderLoss {
            blur_rows_stats,
            ssim_terms,
            blur_rows_partials,
            gradient,
            finish,
            planes: (0..8)
                .map(|_| ctx.storage_zeroed("loss_plane", pixels * 16))
                .collect(),
            partials: ctx.storage_zeroed("loss_partials", u64::from(groups_rows + groups_columns) * 16),
            target: ctx.storage_zeroed("loss_target", pixels * 12),
            mask: ctx.storage_zeroed("loss_mask", pixels.div_ceil(32) * 4),
        }
    }

    /// Records the five passes for an image of `(width, height)` with D-SSIM weight λ, through the mask
    /// buffer when `masked`.
    fn record(
        &self,
        ctx: &GpuContext,
        encoder: &mut wgpu::CommandEncoder,
        (width, height, ssim_weight, masked): (u32, u32, f32, bool),
        rendered: &wgpu::Buffer,
        v_rendered: &wgpu::Buffer,
        loss_out: &wgpu::Buffer,
    ) {
        let pixels = u64::from(width) * u64::from(height);
        let target = &self.target;
        let (groups_rows, groups_columns) = workgroups(width, height);
        let params = ctx.params_from(
            "loss_params",
            &LossParams {
                width,
                height,
                groups_rows,
                groups_columns,
                ssim_weight,
                inv_count: (1.0 / (3.0 * pixels as f64)) as f32,
                masked: u32::from(masked),
                _pad1: 0,
            },
        );
        let p = &self.planes;
        let rows = Workgroups::covering(groups_rows, 1);
        let columns = Workgroups::covering(groups_columns, 1);
        let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some("training_loss"),
            timestamp_writes: None,
        });
        let mut run = |kernel: &Kernel, buffers: &[&wgpu::Buffer], groups: Workgroups| {
            kernel.record(ctx, &mut pass, buffers, groups);
        };
        // Planes 0..5: blurred x, y, x², y², (x − y)²; 5..8: the partials A, E, C; then 0..3: their row blurs.
        run(
            &self.blur_rows_stats,
            &[
                rendered, target, &self.mask, &p[0], &p[1], &p[2], &p[3], &p[4], &params,
            ],
            rows,
        );
        run(
            &self.ssim_terms,
            &[&p[0], &p[1], &p[2], &p[3], &p[4], &p[5], &p[6], &p[7], &params],
            columns,
        );
        run(
            &self.blur_rows_partials,
            &[&p[5], &p[6], &p[7], &p[0], &p[1], &p[2], &self.partials, &params],
            rows,
        );
        run(
            &self.gradient,
            &[
                &p[0],
                &p[1],
                &p[2],
                rendered,
                target,
                &self.mask,
                v_rendered,
                &self.partials,
                &params,
            ],
            columns,
        );
        run(
            &self.finish,
            &[&self.partials, loss_out, &params],
            Workgroups::grid(1, 1),
        );
    }
}
