//! The wgpu rasterizer: forward and backward passes of the maths in the [module doc](crate::render), as
//! WGSL compute kernels (brush's pipeline, see `shaders/`).
//!
//! Forward, per render: `project_forward` (one invocation per Gaussian: cull, splat, tile rectangle,
//! atomic append of the visible ones) → one readback of the visible and intersection counts → radix
//! sort of the visible splats by depth → gather of their tile counts in depth order and an exclusive
//! prefix sum → `emit_intersections` (one (tile, splat) pair per touched tile, from the rectangle the
//! count pass stored, so both agree exactly) → stable radix sort by tile id → `tile_ranges_from_sorted`
//! → `rasterize` (one workgroup per tile, front to back, early stop; each invocation owns
//! [`default_pixel_quads`] vec4 quads of pixels at 16×16, 8 on CPU adapters, so one read of a splat
//! serves 32 pixels).
//!
//! Tiles are 16×16 or 8×8 ([`TileSize`], per render in [`RenderSettings`]): the projection reads the
//! side from the render's uniforms, the two rasterization kernels are built for each side (the 8×8
//! ones on first use) with a quarter of the quads per invocation, so a tile keeps its invocations.
//!
//! Backward: `rasterize_backward` replays each tile front to back per pixel; each invocation sums its own
//! pixels' gradients of (2D mean, conic, colour, opacity, depth) per splat in registers, the tile sums
//! them and adds them with one global atomic per component per splat and batch; `project_backward` (one
//! invocation per visible splat) chains them to the Gaussian parameters (dense writes) and
//! `reduce_camera_grads` sums the camera gradient.
//!
//! How the two rasterization kernels read a tile's splats (`TileStaging`): where the workgroup is
//! exactly one subgroup (lavapipe: 8 lanes of 8 quads), each lane reads one splat into registers and the
//! subgroup takes them in turn by broadcast from a constant lane, with subgroup sums for the gradients
//! (`*_lanes.wgsl`); elsewhere splats are staged 64 at a time through workgroup memory and gradients
//! summed there (`rasterize.wgsl`, `rasterize_backward.wgsl`). On lavapipe a workgroup-memory read is a
//! loop over the lanes and a constant-lane broadcast one register move, so there the lanes kernels are
//! the faster. The per-quad maths is
//! written once (`rasterize_common.wgsl`, `rasterize_backward_common.wgsl`) and every variant is tested
//! against the CPU reference.
//!
//! Float atomics are native `atomic<f32>` where the adapter has SHADER_FLOAT32_ATOMIC and
//! [`GpuContext::float_atomics`] is set, else a compare-exchange loop on `atomic<u32>`; both variants are
//! composed from one source (`kernels`, by the rules of [`crate::gpu::wgsl`]).
//!
//! Submodules: `kernels` (which WGSL each kernel is composed from, per variant), `buffers` (the GPU
//! parameters, gradients and render outputs), `forward` and `backward` (the passes).

mod backward;
mod buffers;
mod forward;
pub(crate) mod kernels;

use std::sync::{Arc, OnceLock};

use anyhow::{Result, ensure};

use crate::gpu::{BufferPool, GpuContext, Kernel};
use crate::render::TileSize;
use crate::render::prefix_sum::PrefixSum;
use crate::render::sort::RadixSort;

pub use buffers::{GpuGaussians, GpuGradients, HostGradients, RadiusTracking, RenderOutput, RenderSettings};
pub use forward::render_rgb8;
use kernels::{PIXEL_QUADS, RasterizerVariant, tile_quads};

/// f32 values per projected splat (`Splat` in `project_common.wgsl`).
const SPLAT_FLOATS: u64 = 10;
/// Smallest buffer bound anywhere: one element of the largest element type (`Splat`, 40 bytes), so
/// empty scenes and renders without intersections still bind.
const MIN_BINDING_BYTES: u64 = 64;
/// Gradient components per visible splat between the two backward kernels.
const SPLAT_GRADS: u64 = 10;
/// f32 values of the camera gradient: ∂L/∂R row-major (9), then ∂L/∂t (3).
pub const CAMERA_GRADS: usize = 12;

/// Pixel quads (vec4 of 4 pixels) each rasterizer invocation owns: many on CPU adapters, where a
/// workgroup-memory load costs as much as a vec4 of arithmetic; one elsewhere.
pub fn default_pixel_quads(ctx: &GpuContext) -> u32 {
    if ctx.adapter_info.device_type == wgpu::DeviceType::Cpu {
        8
    } else {
        1
    }
}

/// The rasterizer's pipelines (built once per [`GpuContext`]) and the sort and scan it uses.
pub struct Rasterizer {
    project_forward: Kernel,
    gather_counts: Kernel,
    emit_intersections: Kernel,
    tile_ranges: Kernel,
    /// The two kernels built per tile size, in the order of [`TileSize::ALL`].
    tile_kernels: [OnceLock<TileKernels>; 2],
    /// Pixel quads per rasterizer invocation at 16×16.
    quads: u32,
    project_backward: Kernel,
    reduce_camera_grads: Kernel,
    sort: RadixSort,
    prefix_sum: PrefixSum,
    /// Scratch and output buffers reused across renders (returned when a [`RenderOutput`] drops).
    pool: Arc<BufferPool>,
}

/// The rasterization kernels of one tile size.
struct TileKernels {
    rasterize: Kernel,
    rasterize_backward: Kernel,
}

impl TileKernels {
    fn new(ctx: &GpuContext, tiles: TileSize, quads: u32) -> TileKernels {
        let variant = RasterizerVariant::for_context(ctx, tile_quads(tiles, quads));
        let [_, _, _, _, rasterize, rasterize_backward, _, _] = kernels::kernel_sources(variant);
        TileKernels {
            rasterize: Kernel::new(ctx, &rasterize),
            rasterize_backward: Kernel::new(ctx, &rasterize_backward),
        }
    }
}

/// Storage buffers the widest kernel binds (`project_backward`).
const MAX_STORAGE_BINDINGS: u32 = 15;

impl Rasterizer {
    /// Compiles every kernel for `ctx` (the float-atomic variant follows `ctx.float_atomics`, the
    /// pixels per invocation [`default_pixel_quads`]).
    pub fn new(ctx: &GpuContext) -> Result<Rasterizer> {
        Self::with_pixel_quads(ctx, default_pixel_quads(ctx))
    }

    /// [`Rasterizer::new`] with `quads` (1, 2, 4 or 8) vec4 quads of pixels per rasterizer invocation
    /// at 16×16 (at 8×8 a quarter, at least one): a tuning knob; every choice renders the same image.
    pub fn with_pixel_quads(ctx: &GpuContext, quads: u32) -> Result<Rasterizer> {
        ensure!(
            PIXEL_QUADS.contains(&quads),
            "pixel quads per invocation must be 1, 2, 4 or 8, not {quads}"
        );
        let have = ctx.limits.max_storage_buffers_per_shader_stage;
        ensure!(
            have >= MAX_STORAGE_BINDINGS,
            "the rasterizer binds {MAX_STORAGE_BINDINGS} storage buffers in one kernel, above this adapter's \
             limit (max_storage_buffers_per_shader_stage = {have})"
        );
        let [
            project_forward,
            gather_counts,
            emit_intersections,
            tile_ranges,
            rasterize,
            rasterize_backward,
            project_backward,
            reduce_camera_grads,
        ] = kernels::kernel_sources(RasterizerVariant::for_context(
            ctx,
            tile_quads(TileSize::Px16, quads),
        ))
        .map(|k| Kernel::new(ctx, &k));
        Ok(Rasterizer {
            project_forward,
            gather_counts,
            emit_intersections,
            tile_ranges,
            tile_kernels: [
                OnceLock::from(TileKernels {
                    rasterize,
                    rasterize_backward,
                }),
                OnceLock::new(),
            ],
            quads,
            project_backward,
            reduce_camera_grads,
            sort: RadixSort::new(ctx),
            prefix_sum: PrefixSum::new(ctx),
            pool: Arc::new(BufferPool::default()),
        })
    }

    /// Builds the kernels of `tiles` now rather than at their first render.
    pub fn prepare(&self, ctx: &GpuContext, tiles: TileSize) {
        self.tile_kernels(ctx, tiles);
    }

    /// The rasterization kernels of `tiles`, built on first use.
    fn tile_kernels(&self, ctx: &GpuContext, tiles: TileSize) -> &TileKernels {
        let slot = TileSize::ALL
            .iter()
            .position(|&t| t == tiles)
            .expect("every tile size has a slot");
        self.tile_kernels[slot].get_or_init(|| TileKernels::new(ctx, tiles, self.quads))
    }
}
