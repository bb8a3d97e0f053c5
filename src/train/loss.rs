//! The training loss on the GPU, with its exact gradient: `L = (1 − λ)·L1 + λ·(1 − SSIM)`, λ = 0.2 by
//! default (3DGS), recorded into a caller's command encoder, no CPU readback.
//!
//! Images: `rendered` is the rasterizer's RGBA f32 `[H][W][4]` (alpha ignored); `target` is RGB f32
//! `[H][W][3]`, already composited on the background. With N = 3·H·W:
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
//! `(μx − μy)²` and the blurred `(x − y)²`; see `shaders/loss.wgsl`).

use anyhow::{Result, ensure};

use crate::gpu::{GpuContext, dispatch_size};

/// Weight of the D-SSIM term in 3DGS.
pub const DEFAULT_SSIM_WEIGHT: f32 = 0.2;
/// SSIM window: 11 taps, Gaussian of σ 1.5.
pub const SSIM_WINDOW_RADIUS: usize = 5;
pub const SSIM_SIGMA: f64 = 1.5;
pub const SSIM_C1: f64 = 0.01 * 0.01;
pub const SSIM_C2: f64 = 0.03 * 0.03;

const LOSS_WGSL: &str = include_str!("../../shaders/loss.wgsl");
/// Invocations per workgroup and pixels per invocation along a row or column (as in the shader).
const WG: u32 = 64;
const SEGMENT: u32 = 32;

/// The normalised 1-D SSIM window (taps −5..=5): `exp(−k²/(2σ²)) / Σ`, as graphdeco's `gaussian()`.
pub fn ssim_window() -> [f64; 2 * SSIM_WINDOW_RADIUS + 1] {
    let mut window = [0.0; 2 * SSIM_WINDOW_RADIUS + 1];
    for (i, w) in window.iter_mut().enumerate() {
        let k = i as f64 - SSIM_WINDOW_RADIUS as f64;
        *w = (-(k * k) / (2.0 * SSIM_SIGMA * SSIM_SIGMA)).exp();
    }
    let sum: f64 = window.iter().sum();
    window.map(|w| w / sum)
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct LossParams {
    width: u32,
    height: u32,
    groups_rows: u32,
    groups_columns: u32,
    ssim_weight: f32,
    inv_count: f32,
    _pad: [u32; 2],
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

/// Pipelines and intermediate buffers for one image size.
pub struct TrainingLoss {
    width: u32,
    height: u32,
    /// λ, the weight of `1 − SSIM`; `1 − λ` weights L1.
    pub ssim_weight: f32,
    blur_rows_stats: wgpu::ComputePipeline,
    ssim_terms: wgpu::ComputePipeline,
    blur_rows_partials: wgpu::ComputePipeline,
    gradient: wgpu::ComputePipeline,
    finish: wgpu::ComputePipeline,
    /// Eight RGB planes (as vec4 per pixel): the blurred statistics, then reused for the blurred partials.
    planes: Vec<wgpu::Buffer>,
    partials: wgpu::Buffer,
}

impl TrainingLoss {
    /// Builds the pipelines and allocates `8·16·W·H` bytes of intermediates. Fails when a plane exceeds
    /// the adapter's storage binding limit or the size is zero.
    pub fn new(ctx: &GpuContext, width: u32, height: u32) -> Result<TrainingLoss> {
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
        let window = ssim_window()
            .iter()
            .map(|&w| format!("{:e}", w as f32))
            .collect::<Vec<_>>()
            .join(", ");
        let source = format!("const WINDOW: array<f32, 11> = array<f32, 11>({window});\n{LOSS_WGSL}");
        let (groups_rows, groups_columns) = workgroups(width, height);
        Ok(TrainingLoss {
            width,
            height,
            ssim_weight: DEFAULT_SSIM_WEIGHT,
            blur_rows_stats: ctx.compute_pipeline("loss_blur_rows_stats", &source, "blur_rows_stats"),
            ssim_terms: ctx.compute_pipeline("loss_ssim_terms", &source, "ssim_terms"),
            blur_rows_partials: ctx.compute_pipeline(
                "loss_blur_rows_partials",
                &source,
                "blur_rows_partials",
            ),
            gradient: ctx.compute_pipeline("loss_gradient", &source, "gradient"),
            finish: ctx.compute_pipeline("loss_finish", &source, "finish"),
            planes: (0..8)
                .map(|_| ctx.storage_zeroed("loss_plane", pixels * 16))
                .collect(),
            partials: ctx.storage_zeroed("loss_partials", u64::from(groups_rows + groups_columns) * 16),
        })
    }

    pub fn width(&self) -> u32 {
        self.width
    }

    pub fn height(&self) -> u32 {
        self.height
    }

    /// Records the loss of `rendered` (RGBA f32 `[H][W][4]`) against `target` (RGB f32 `[H][W][3]`):
    /// writes `∂L/∂rendered` into `v_rendered` (RGBA f32 `[H][W][4]`, alpha lane 0; overwritten, not
    /// accumulated) and the loss into `loss_out[0]` (f32). When `loss_out` holds 4 f32 it also receives
    /// the mean L1, mean SSIM and mean squared error ([`LossStats`]).
    pub fn record(
        &self,
        ctx: &GpuContext,
        encoder: &mut wgpu::CommandEncoder,
        rendered: &wgpu::Buffer,
        target: &wgpu::Buffer,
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
            target.size() >= pixels * 12,
            "training loss: target buffer is smaller than {size} RGB f32"
        );
        ensure!(
            v_rendered.size() >= pixels * 16,
            "training loss: gradient buffer is smaller than {size} RGBA f32"
        );
        ensure!(
            loss_out.size() >= 4,
            "training loss: the loss buffer must hold at least one f32"
        );
        ensure!(
            v_rendered != rendered && v_rendered != target,
            "training loss: the gradient buffer must differ from the images"
        );
        let (groups_rows, groups_columns) = workgroups(self.width, self.height);
        let params = ctx.uniform_from(
            "loss_params",
            &LossParams {
                width: self.width,
                height: self.height,
                groups_rows,
                groups_columns,
                ssim_weight: self.ssim_weight,
                inv_count: (1.0 / (3.0 * pixels as f64)) as f32,
                _pad: [0; 2],
            },
        );
        let p = &self.planes;
        let rows = dispatch_size(groups_rows, 1);
        let columns = dispatch_size(groups_columns, 1);
        let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some("training_loss"),
            timestamp_writes: None,
        });
        let mut run = |pipeline: &wgpu::ComputePipeline, buffers: &[&wgpu::Buffer], groups: (u32, u32)| {
            pass.set_pipeline(pipeline);
            pass.set_bind_group(0, &ctx.bind_group(pipeline, buffers), &[]);
            pass.dispatch_workgroups(groups.0, groups.1, 1);
        };
        // Planes 0..5: blurred x, y, x², y², (x − y)²; 5..8: the partials A, E, C; then 0..3: their row blurs.
        run(
            &self.blur_rows_stats,
            &[rendered, target, &p[0], &p[1], &p[2], &p[3], &p[4], &params],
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
                v_rendered,
                &self.partials,
                &params,
            ],
            columns,
        );
        run(&self.finish, &[&self.partials, loss_out, &params], (1, 1));
        Ok(())
    }
}
