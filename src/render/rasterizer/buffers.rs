//! The rasterizer's GPU data: the Gaussians' parameters, their gradients, and what a render leaves for
//! its backward.

use std::sync::Arc;

use anyhow::{Context, Result, ensure};

use super::{CAMERA_GRADS, MIN_BINDING_BYTES, SPLAT_FLOATS};
use crate::camera::Camera;
use crate::gpu::{BufferPool, GpuContext};
use crate::render::{Gaussians, TileSize, sh_coeffs};

/// The Gaussians' parameters as GPU storage buffers, in the layout of [`Gaussians`] (f32, tightly packed).
pub struct GpuGaussians {
    pub count: u32,
    pub sh_degree: u32,
    /// `count × 3` f32.
    pub means: wgpu::Buffer,
    /// `count × 3` f32, natural log of the axis scales.
    pub log_scales: wgpu::Buffer,
    /// `count × 4` f32, `[w, x, y, z]`, not necessarily normalised.
    pub quats: wgpu::Buffer,
    /// `count` f32, pre-sigmoid.
    pub raw_opacities: wgpu::Buffer,
    /// `count × K × 3` f32 with `K = (sh_degree + 1)²`, coefficient-major, RGB innermost.
    pub sh: wgpu::Buffer,
}

impl GpuGaussians {
    /// Copies `g` to new storage buffers (STORAGE | COPY_SRC | COPY_DST). Fails with the adapter's limit
    /// named when an array does not fit one storage binding.
    pub fn upload(ctx: &GpuContext, g: &Gaussians) -> Result<Self> {
        g.validate().context("uploading Gaussians to the GPU")?;
        let count = u32::try_from(g.len()).context("more than 2³² Gaussians")?;
        check_gaussian_sizes(ctx, u64::from(count), g.sh_degree)?;
        // An empty scene still binds buffers of at least one element (16 bytes for the vec4 quaternions).
        let buffer = |label: &str, data: &[f32]| {
            if data.is_empty() {
                ctx.storage_zeroed(label, MIN_BINDING_BYTES)
            } else {
                ctx.storage_from(label, data)
            }
        };
        Ok(GpuGaussians {
            count,
            sh_degree: g.sh_degree,
            means: buffer("means", g.means.as_flattened()),
            log_scales: buffer("log_scales", g.log_scales.as_flattened()),
            quats: buffer("quats", g.quats.as_flattened()),
            raw_opacities: buffer("raw_opacities", &g.raw_opacities),
            sh: buffer("sh", &g.sh),
        })
    }

    /// Reads the parameters back to the host (waits for the GPU).
    pub fn download(&self, ctx: &GpuContext) -> Gaussians {
        let n = self.count as usize;
        Gaussians {
            sh_degree: self.sh_degree,
            means: ctx.read_buffer(&self.means, n),
            log_scales: ctx.read_buffer(&self.log_scales, n),
            quats: ctx.read_buffer(&self.quats, n),
            raw_opacities: ctx.read_buffer(&self.raw_opacities, n),
            sh: ctx.read_buffer(&self.sh, n * sh_coeffs(self.sh_degree) * 3),
        }
    }
}

/// A zeroed storage buffer of `bytes`, at least [`MIN_BINDING_BYTES`].
pub(super) fn zeroed(ctx: &GpuContext, label: &str, bytes: u64) -> wgpu::Buffer {
    ctx.storage_zeroed(label, bytes.max(MIN_BINDING_BYTES))
}

/// Checks that per-Gaussian buffers of `count` Gaussians fit the adapter's storage bindings.
pub(super) fn check_gaussian_sizes(ctx: &GpuContext, count: u64, sh_degree: u32) -> Result<()> {
    ensure!(sh_degree <= 3, "SH degree {sh_degree} is above 3");
    let k = sh_coeffs(sh_degree) as u64;
    ctx.check_storage_size(
        count * k * 3 * 4,
        &format!("the SH coefficients of {count} Gaussians"),
    )?;
    ctx.check_storage_size(
        count * SPLAT_FLOATS * 4,
        &format!("the projected splats of {count} Gaussians"),
    )?;
    Ok(())
}

/// What a render needs besides the camera.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RenderSettings {
    /// Colour behind the Gaussians.
    pub background: [f32; 3],
    /// SH degree used (coefficients above it are ignored and get zero gradient); clipped to the
    /// Gaussians' stored degree.
    pub active_sh_degree: u32,
    /// The tiles the splats are binned into (the image is the same for every size).
    pub tiles: TileSize,
}

/// What a training render records of its splats' screen radii.
pub struct RadiusTracking<'a> {
    /// u32 per Gaussian (at least `count`, cleared by the caller): raised to each visible Gaussian's
    /// screen radius in the render.
    pub radii: &'a wgpu::Buffer,
    /// The radius above which a splat's intersections are counted in
    /// [`RenderOutput::oversized_intersections`].
    pub oversized_above: u32,
}

/// The image of one forward pass and the state its backward needs.
pub struct RenderOutput {
    pub width: u32,
    pub height: u32,
    /// `[H][W][4]` f32: RGB composited over the background, alpha = 1 − final transmittance.
    pub rgba: wgpu::Buffer,
    /// `[H][W]` f32: the accumulated `Σ α·T·z` (divide by alpha for the normalised expected depth).
    pub depth: wgpu::Buffer,
    /// Gaussians that survived culling (touch at least one tile).
    pub num_visible: u32,
    /// (tile, Gaussian) pairs rasterized.
    pub num_intersections: u32,
    /// The largest screen radius of a visible Gaussian, pixels (see
    /// [`super::Rasterizer::forward_tracking_radii`]).
    pub max_screen_radius: u32,
    /// Of `num_intersections`, those of splats whose screen radius passes
    /// [`RadiusTracking::oversized_above`] (0 without tracking).
    pub oversized_intersections: u32,
    pub(crate) uniforms: wgpu::Buffer,
    pub(crate) compact_to_global: wgpu::Buffer,
    pub(crate) splats: wgpu::Buffer,
    pub(crate) isect_splats: wgpu::Buffer,
    pub(crate) tile_ranges: wgpu::Buffer,
    pub(crate) final_t: wgpu::Buffer,
    pub(crate) last: wgpu::Buffer,
    pub(crate) tiles: (u32, u32),
    pub(crate) gaussian_count: u32,
    pub(crate) camera: Camera,
    pub(crate) settings: RenderSettings,
    pub(super) pool: Arc<BufferPool>,
}

impl Drop for RenderOutput {
    fn drop(&mut self) {
        self.pool.give_back([
            self.rgba.clone(),
            self.depth.clone(),
            self.compact_to_global.clone(),
            self.splats.clone(),
            self.isect_splats.clone(),
            self.tile_ranges.clone(),
            self.final_t.clone(),
            self.last.clone(),
        ]);
    }
}

impl RenderOutput {
    /// The RGBA image, row-major (waits for the GPU).
    pub fn read_rgba(&self, ctx: &GpuContext) -> Vec<[f32; 4]> {
        ctx.read_buffer(&self.rgba, (self.width * self.height) as usize)
    }

    /// The accumulated depth `Σ α·T·z`, row-major (waits for the GPU).
    pub fn read_depth(&self, ctx: &GpuContext) -> Vec<f32> {
        ctx.read_buffer(&self.depth, (self.width * self.height) as usize)
    }
}

/// Gradients of a scalar loss for one camera, as GPU buffers in the layouts of [`GpuGaussians`].
/// [`super::Rasterizer::backward`] overwrites all of them.
pub struct GpuGradients {
    pub count: u32,
    pub sh_degree: u32,
    /// `count × 3` f32.
    pub means: wgpu::Buffer,
    /// `count × 3` f32 (with respect to the log-scales).
    pub log_scales: wgpu::Buffer,
    /// `count × 4` f32 (with respect to the raw, unnormalised quaternions).
    pub quats: wgpu::Buffer,
    /// `count` f32 (with respect to the pre-sigmoid opacities).
    pub raw_opacities: wgpu::Buffer,
    /// `count × K × 3` f32; coefficients above the active degree get 0.
    pub sh: wgpu::Buffer,
    /// [`CAMERA_GRADS`] f32: ∂L/∂R of the world-to-camera rotation, row-major (9), then ∂L/∂t (3).
    pub camera: wgpu::Buffer,
    /// `count` u32: 1 where the Gaussian survived culling in the render (touches a tile), else 0.
    pub visible: wgpu::Buffer,
}

/// [`GpuGradients`] read back to the host.
#[derive(Clone, Debug, PartialEq)]
pub struct HostGradients {
    /// Gradients in the parameters' own layout (`sh_degree` as stored).
    pub gaussians: Gaussians,
    /// ∂L/∂R, row-major.
    pub camera_rotation: [[f32; 3]; 3],
    /// ∂L/∂t.
    pub camera_translation: [f32; 3],
    /// 1 where the Gaussian was visible.
    pub visible: Vec<u32>,
}

impl GpuGradients {
    /// Zeroed gradient buffers for `count` Gaussians of SH degree `sh_degree`.
    pub fn new(ctx: &GpuContext, count: u32, sh_degree: u32) -> Self {
        let n = u64::from(count);
        let k = sh_coeffs(sh_degree) as u64;
        GpuGradients {
            count,
            sh_degree,
            means: zeroed(ctx, "grad_means", n * 12),
            log_scales: zeroed(ctx, "grad_log_scales", n * 12),
            quats: zeroed(ctx, "grad_quats", n * 16),
            raw_opacities: zeroed(ctx, "grad_raw_opacities", n * 4),
            sh: zeroed(ctx, "grad_sh", n * k * 12),
            camera: zeroed(ctx, "grad_camera", CAMERA_GRADS as u64 * 4),
            visible: zeroed(ctx, "visible", n * 4),
        }
    }

    /// Reads every gradient back (waits for the GPU); for tests and diagnostics.
    pub fn read(&self, ctx: &GpuContext) -> HostGradients {
        let n = self.count as usize;
        let camera: Vec<f32> = ctx.read_buffer(&self.camera, CAMERA_GRADS);
        HostGradients {
            gaussians: Gaussians {
                sh_degree: self.sh_degree,
                means: ctx.read_buffer(&self.means, n),
                log_scales: ctx.read_buffer(&self.log_scales, n),
                quats: ctx.read_buffer(&self.quats, n),
                raw_opacities: ctx.read_buffer(&self.raw_opacities, n),
                sh: ctx.read_buffer(&self.sh, n * sh_coeffs(self.sh_degree) * 3),
            },
            camera_rotation: [
                [camera[0], camera[1], camera[2]],
                [camera[3], camera[4], camera[5]],
                [camera[6], camera[7], camera[8]],
            ],
            camera_translation: [camera[9], camera[10], camera[11]],
            visible: ctx.read_buffer(&self.visible, n),
        }
    }

    pub(super) fn buffers(&self) -> [&wgpu::Buffer; 7] {
        [
            &self.means,
            &self.log_scales,
            &self.quats,
            &self.raw_opacities,
            &self.sh,
            &self.camera,
            &self.visible,
        ]
    }
}
