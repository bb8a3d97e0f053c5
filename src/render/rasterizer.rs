//! The wgpu rasterizer: forward and backward passes of the maths in the [module doc](crate::render), as
//! WGSL compute kernels (brush's pipeline, see `shaders/`).
//!
//! Forward, per render: `project_forward` (one invocation per Gaussian: cull, splat, tile rectangle,
//! atomic append of the visible ones) → one readback of the visible and intersection counts → radix
//! sort of the visible splats by depth → gather of their tile counts in depth order and an exclusive
//! prefix sum → `emit_intersections` (one (tile, splat) pair per touched tile, from the rectangle the
//! count pass stored, so both agree exactly) → stable radix sort by tile id → `tile_ranges_from_sorted`
//! → `rasterize` (one workgroup per 16×16 tile, front to back, early stop; each invocation owns
//! [`default_pixel_quads`] vec4 quads of pixels, 8 on CPU adapters, so one read of a splat serves 32
//! pixels).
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
//! loop over the lanes and a constant-lane broadcast one register move: at 200×200 with 32k trained
//! Gaussians the lanes kernels take forward 121 → 51 ms and backward 200 → 110 ms. The per-quad maths is
//! written once (`rasterize_common.wgsl`, `rasterize_backward_common.wgsl`) and every variant is tested
//! against the CPU reference.
//!
//! Float atomics are native `atomic<f32>` where the adapter has SHADER_FLOAT32_ATOMIC and
//! [`GpuContext::float_atomics`] is set, else a compare-exchange loop on `atomic<u32>`; both variants are
//! generated from one source.

use anyhow::{Context, Result, bail, ensure};

use crate::camera::Camera;
use std::sync::Arc;

use crate::gpu::{BufferPool, GpuContext, dispatch_size};
use crate::render::prefix_sum::PrefixSum;
use crate::render::sort::RadixSort;
use crate::render::{Gaussians, TILE_SIZE, sh_coeffs};

const COMMON_WGSL: &str = include_str!("../../shaders/render/project_common.wgsl");
const SH_WGSL: &str = include_str!("../../shaders/render/sh.wgsl");
const PROJECT_FORWARD_WGSL: &str = include_str!("../../shaders/render/project_forward.wgsl");
const MAP_INTERSECTIONS_WGSL: &str = include_str!("../../shaders/render/map_intersections.wgsl");
const RASTERIZE_COMMON_WGSL: &str = include_str!("../../shaders/render/rasterize_common.wgsl");
const RASTERIZE_WGSL: &str = include_str!("../../shaders/render/rasterize.wgsl");
const RASTERIZE_LANES_WGSL: &str = include_str!("../../shaders/render/rasterize_lanes.wgsl");
const RASTERIZE_BACKWARD_COMMON_WGSL: &str =
    include_str!("../../shaders/render/rasterize_backward_common.wgsl");
const RASTERIZE_BACKWARD_WGSL: &str = include_str!("../../shaders/render/rasterize_backward.wgsl");
const RASTERIZE_BACKWARD_LANES_WGSL: &str =
    include_str!("../../shaders/render/rasterize_backward_lanes.wgsl");
const PROJECT_BACKWARD_WGSL: &str = include_str!("../../shaders/render/project_backward.wgsl");
const REDUCE_CAMERA_GRADS_WGSL: &str = include_str!("../../shaders/render/reduce_camera_grads.wgsl");

/// f32 values per projected splat (`Splat` in `project_common.wgsl`).
const SPLAT_FLOATS: u64 = 10;
/// Smallest buffer bound anywhere: one element of the largest element type (`Splat`, 40 bytes), so
/// empty scenes and renders without intersections still bind.
const MIN_BINDING_BYTES: u64 = 64;
/// Gradient components per visible splat between the two backward kernels.
const SPLAT_GRADS: u64 = 10;
/// f32 values of the camera gradient: ∂L/∂R row-major (9), then ∂L/∂t (3).
pub const CAMERA_GRADS: usize = 12;

/// WGSL that declares `GradAtomic` and `grad_add_<name>(i, v)` for each storage array `name` of
/// `GradAtomic`: a native `atomicAdd` on `atomic<f32>`, or a compare-exchange loop on the bit pattern.
fn float_atomic_wgsl(native: bool, names: &[&str]) -> String {
    const NATIVE: &str = "fn grad_add_NAME(i: u32, v: f32) { atomicAdd(&NAME[i], v); }\n";
    const CAS: &str = "fn grad_add_NAME(i: u32, v: f32) {
    var old = atomicLoad(&NAME[i]);
    loop {
        let r = atomicCompareExchangeWeak(&NAME[i], old, bitcast<u32>(bitcast<f32>(old) + v));
        if r.exchanged {
            break;
        }
        old = r.old_value;
    }
}
";
    let (alias, template) = if native {
        ("alias GradAtomic = atomic<f32>;\n", NATIVE)
    } else {
        ("alias GradAtomic = atomic<u32>;\n", CAS)
    };
    let mut out = String::from(alias);
    for name in names {
        out.push_str(&template.replace("NAME", name));
    }
    out
}

/// Pixel quads (vec4 of 4 pixels) each rasterizer invocation owns: many on CPU adapters, where a
/// workgroup-memory load costs as much as a vec4 of arithmetic; one elsewhere.
pub fn default_pixel_quads(ctx: &GpuContext) -> u32 {
    if ctx.adapter_info.device_type == wgpu::DeviceType::Cpu {
        8
    } else {
        1
    }
}

/// Repeats each block between `//@lanes{` and its `//@}` (which may hold `//@quads{` blocks) once per
/// subgroup lane, with `@k` replaced by the lane number.
fn expand_lanes(source: &str, lanes: u32) -> String {
    let mut out = String::new();
    let mut block: Option<(Vec<&str>, u32)> = None;
    for line in source.lines() {
        let t = line.trim();
        match block.as_mut() {
            None if t == "//@lanes{" => block = Some((Vec::new(), 0)),
            None => {
                out.push_str(line);
                out.push('\n');
            }
            Some((lines, depth)) => {
                if t == "//@}" && *depth == 0 {
                    for k in 0..lanes {
                        for l in lines.iter() {
                            out.push_str(&l.replace("@k", &k.to_string()));
                            out.push('\n');
                        }
                    }
                    block = None;
                } else {
                    if t == "//@quads{" {
                        *depth += 1;
                    } else if t == "//@}" {
                        *depth -= 1;
                    }
                    lines.push(line);
                }
            }
        }
    }
    out
}

/// Invocations per 16×16 tile (64 pixel quads) when each owns `quads` quads.
fn threads_per_tile(quads: u32) -> u32 {
    64 / quads
}

/// Repeats the per-quad parts of a rasterizer kernel for `quads` quads: each line containing `@q` and
/// each block between `//@quads{` and `//@}` once per quad with `@q` replaced by its number; `@QUADS`
/// and `@THREADS` become the quad count and the invocations per tile ([`threads_per_tile`]).
fn expand_quads(source: &str, quads: u32) -> String {
    let mut out = String::new();
    let mut block: Option<Vec<&str>> = None;
    let repeat = |out: &mut String, lines: &[&str]| {
        for q in 0..quads {
            for line in lines {
                out.push_str(&line.replace("@q", &q.to_string()));
                out.push('\n');
            }
        }
    };
    for line in source.lines() {
        match (line.trim(), block.as_mut()) {
            ("//@quads{", None) => block = Some(Vec::new()),
            ("//@}", Some(lines)) => {
                let lines = std::mem::take(lines);
                repeat(&mut out, &lines);
                block = None;
            }
            (_, Some(lines)) => lines.push(line),
            _ if line.contains("@q") => repeat(&mut out, &[line]),
            _ => {
                out.push_str(
                    &line
                        .replace("@QUADS", &quads.to_string())
                        .replace("@THREADS", &threads_per_tile(quads).to_string()),
                );
                out.push('\n');
            }
        }
    }
    out
}

/// How the rasterization kernels read a tile's splats.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum TileStaging {
    /// The workgroup is exactly one subgroup: each lane reads one splat, the subgroup takes them in turn
    /// by broadcast and sums gradients with subgroup sums (`*_lanes.wgsl`).
    Lanes,
    /// Through workgroup memory, summing gradients over each subgroup first.
    SharedWithSubgroups,
    /// Through workgroup memory only.
    Shared,
}

impl TileStaging {
    fn for_context(ctx: &GpuContext, threads: u32) -> TileStaging {
        let info = &ctx.adapter_info;
        if !ctx.subgroups {
            TileStaging::Shared
        } else if info.subgroup_min_size == threads && info.subgroup_max_size == threads {
            TileStaging::Lanes
        } else {
            TileStaging::SharedWithSubgroups
        }
    }
}

fn rasterize_wgsl(staging: TileStaging, quads: u32) -> String {
    let kernel = match staging {
        TileStaging::Lanes => expand_lanes(RASTERIZE_LANES_WGSL, threads_per_tile(quads)),
        _ => RASTERIZE_WGSL.to_string(),
    };
    expand_quads(
        &format!("{COMMON_WGSL}\n{RASTERIZE_COMMON_WGSL}\n{kernel}"),
        quads,
    )
}

fn rasterize_backward_wgsl(float_atomics: bool, staging: TileStaging, quads: u32) -> String {
    let kernel = match staging {
        TileStaging::Lanes => expand_lanes(RASTERIZE_BACKWARD_LANES_WGSL, threads_per_tile(quads)),
        TileStaging::SharedWithSubgroups => RASTERIZE_BACKWARD_WGSL
            .replace(
                "//ACCUMULATE",
                "fn accumulate(j: u32, g: SplatGrads, lane: u32) {
    if subgroupAny(g.contributes) {
        let sum = SplatGrads(subgroupAdd(g.g0), subgroupAdd(g.g1), subgroupAdd(g.g2), true);
        if lane == 0u {
            shared_add_all(j, sum);
        }
    }
}",
            )
            .replace("//LANE_BUILTIN", "@builtin(subgroup_invocation_id) lane: u32,")
            .replace("LANE_ARG", "lane"),
        TileStaging::Shared => RASTERIZE_BACKWARD_WGSL
            .replace(
                "//ACCUMULATE",
                "fn accumulate(j: u32, g: SplatGrads, lane: u32) {
    if g.contributes {
        shared_add_all(j, g);
    }
}",
            )
            .replace("//LANE_BUILTIN", "")
            .replace("LANE_ARG", "0u"),
    };
    expand_quads(
        &format!(
            "{COMMON_WGSL}\n{}\n{RASTERIZE_BACKWARD_COMMON_WGSL}\n{kernel}",
            float_atomic_wgsl(float_atomics, &["v_splats"])
        ),
        quads,
    )
}

/// Uniforms shared by every kernel of one render (`Uniforms` in `project_common.wgsl`).
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
struct Uniforms {
    rot: [[f32; 4]; 3],
    trans: [f32; 4],
    focal: [f32; 4],
    background: [f32; 4],
    image: [u32; 4],
    counts: [u32; 4],
    counts2: [u32; 4],
}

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
fn zeroed(ctx: &GpuContext, label: &str, bytes: u64) -> wgpu::Buffer {
    ctx.storage_zeroed(label, bytes.max(MIN_BINDING_BYTES))
}

/// Checks that per-Gaussian buffers of `count` Gaussians fit the adapter's storage bindings.
fn check_gaussian_sizes(ctx: &GpuContext, count: u64, sh_degree: u32) -> Result<()> {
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
    /// [`Rasterizer::forward_tracking_radii`]).
    pub max_screen_radius: u32,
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
    pool: Arc<BufferPool>,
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
/// [`Rasterizer::backward`] overwrites all of them.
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

    fn buffers(&self) -> [&wgpu::Buffer; 7] {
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

/// The rasterizer's pipelines (built once per [`GpuContext`]) and the sort and scan it uses.
pub struct Rasterizer {
    project_forward: wgpu::ComputePipeline,
    gather_counts: wgpu::ComputePipeline,
    emit_intersections: wgpu::ComputePipeline,
    tile_ranges: wgpu::ComputePipeline,
    rasterize: wgpu::ComputePipeline,
    rasterize_backward: wgpu::ComputePipeline,
    project_backward: wgpu::ComputePipeline,
    reduce_camera_grads: wgpu::ComputePipeline,
    sort: RadixSort,
    prefix_sum: PrefixSum,
    /// Scratch and output buffers reused across renders (returned when a [`RenderOutput`] drops).
    pool: Arc<BufferPool>,
}

/// Storage buffers the widest kernel binds (`project_backward`).
const MAX_STORAGE_BINDINGS: u32 = 15;

impl Rasterizer {
    /// Compiles every kernel for `ctx` (the float-atomic variant follows `ctx.float_atomics`, the
    /// pixels per invocation [`default_pixel_quads`]).
    pub fn new(ctx: &GpuContext) -> Result<Rasterizer> {
        Self::with_pixel_quads(ctx, default_pixel_quads(ctx))
    }

    /// [`Rasterizer::new`] with `quads` (1, 2 or 4) vec4 quads of pixels per rasterizer invocation: a
    /// tuning knob; every choice renders the same image.
    pub fn with_pixel_quads(ctx: &GpuContext, quads: u32) -> Result<Rasterizer> {
        ensure!(
            matches!(quads, 1 | 2 | 4 | 8),
            "pixel quads per invocation must be 1, 2, 4 or 8, not {quads}"
        );
        let have = ctx.limits.max_storage_buffers_per_shader_stage;
        ensure!(
            have >= MAX_STORAGE_BINDINGS,
            "the rasterizer binds {MAX_STORAGE_BINDINGS} storage buffers in one kernel, above this adapter's \
             limit (max_storage_buffers_per_shader_stage = {have})"
        );
        let with_common = |source: &str| format!("{COMMON_WGSL}\n{source}");
        let staging = TileStaging::for_context(ctx, threads_per_tile(quads));
        let map = with_common(MAP_INTERSECTIONS_WGSL);
        Ok(Rasterizer {
            project_forward: ctx.compute_pipeline(
                "project_forward",
                &format!("{COMMON_WGSL}\n{SH_WGSL}\n{PROJECT_FORWARD_WGSL}"),
                "project_forward",
            ),
            gather_counts: ctx.compute_pipeline("gather_counts", &map, "gather_counts"),
            emit_intersections: ctx.compute_pipeline("emit_intersections", &map, "emit_intersections"),
            tile_ranges: ctx.compute_pipeline("tile_ranges", &map, "tile_ranges_from_sorted"),
            rasterize: ctx.compute_pipeline("rasterize", &rasterize_wgsl(staging, quads), "rasterize"),
            rasterize_backward: ctx.compute_pipeline(
                "rasterize_backward",
                &rasterize_backward_wgsl(ctx.float_atomics, staging, quads),
                "rasterize_backward",
            ),
            project_backward: ctx.compute_pipeline(
                "project_backward",
                &format!("{COMMON_WGSL}\n{SH_WGSL}\n{PROJECT_BACKWARD_WGSL}"),
                "project_backward",
            ),
            reduce_camera_grads: ctx.compute_pipeline(
                "reduce_camera_grads",
                &format!(
                    "{COMMON_WGSL}\n{}\n{REDUCE_CAMERA_GRADS_WGSL}",
                    float_atomic_wgsl(ctx.float_atomics, &["v_camera"])
                ),
                "reduce_camera_grads",
            ),
            sort: RadixSort::new(ctx),
            prefix_sum: PrefixSum::new(ctx),
            pool: Arc::new(BufferPool::default()),
        })
    }

    /// Runs the forward pass (one count readback inside, brush style) and returns the image plus the
    /// state the backward needs. The image buffers are ready once the queue has run (reading them waits).
    pub fn forward(
        &self,
        ctx: &GpuContext,
        gaussians: &GpuGaussians,
        camera: &Camera,
        settings: &RenderSettings,
    ) -> Result<RenderOutput> {
        self.forward_tracking_radii(ctx, gaussians, camera, settings, None)
    }

    /// [`Rasterizer::forward`] that also raises `screen_radii[g]` (u32 per Gaussian, at least `count`
    /// entries, cleared by the caller) to each visible Gaussian's screen radius in this render: the
    /// larger half extent of its `α ≥ 1/255` box, whole pixels. The trainer bounds it.
    pub fn forward_tracking_radii(
        &self,
        ctx: &GpuContext,
        gaussians: &GpuGaussians,
        camera: &Camera,
        settings: &RenderSettings,
        screen_radii: Option<&wgpu::Buffer>,
    ) -> Result<RenderOutput> {
        let (width, height) = (camera.width, camera.height);
        ensure!(width > 0 && height > 0, "cannot render a {width}×{height} image");
        let tiles = (width.div_ceil(TILE_SIZE), height.div_ceil(TILE_SIZE));
        let max_groups = ctx.limits.max_compute_workgroups_per_dimension;
        ensure!(
            tiles.0 <= max_groups && tiles.1 <= max_groups && tiles.0 < 1 << 16 && tiles.1 < 1 << 16,
            "a {width}×{height} image has {}×{} tiles, above this adapter's limit \
             (max_compute_workgroups_per_dimension = {max_groups})",
            tiles.0,
            tiles.1
        );
        let num_tiles = tiles.0 * tiles.1;
        let pixels = u64::from(width) * u64::from(height);
        ctx.check_storage_size(pixels * 16, &format!("a {width}×{height} RGBA image"))?;
        let n = gaussians.count;
        check_gaussian_sizes(ctx, u64::from(n), gaussians.sh_degree)?;

        let active_degree = settings.active_sh_degree.min(gaussians.sh_degree);
        let rot = camera.rotation;
        let row = |i: usize| [rot.x_axis[i], rot.y_axis[i], rot.z_axis[i], 0.0];
        let t = camera.translation;
        let mut uniforms = Uniforms {
            rot: [row(0), row(1), row(2)],
            trans: [t.x, t.y, t.z, 0.0],
            focal: [camera.fx, camera.fy, camera.cx, camera.cy],
            background: [
                settings.background[0],
                settings.background[1],
                settings.background[2],
                0.0,
            ],
            image: [width, height, tiles.0, tiles.1],
            counts: [
                n,
                sh_coeffs(gaussians.sh_degree) as u32,
                sh_coeffs(active_degree) as u32,
                0,
            ],
            counts2: [0, num_tiles, 0, 0],
        };
        let uniform_buffer = ctx.params_from("render_uniforms", &uniforms);

        let n64 = u64::from(n);
        // Every buffer is fully written before it is read, except the counters and tile ranges (cleared).
        let take = |bytes: u64| self.pool.take(ctx, bytes.max(MIN_BINDING_BYTES));
        let counters = take(16);
        let compact_to_global = take(n64 * 4);
        let depth_keys = take(n64 * 4);
        let depth_order = take(n64 * 4);
        let tile_counts = take(n64 * 4);
        let rects = take(n64 * 8);
        let splats = take(n64 * SPLAT_FLOATS * 4);
        if let Some(radii) = screen_radii {
            ensure!(
                radii.size() >= n64 * 4,
                "forward: screen_radii holds {} bytes, {n} Gaussians need {}",
                radii.size(),
                n64 * 4
            );
        }
        // Without a caller's buffer the radii go to scratch nobody reads.
        let scratch_radii = screen_radii.is_none().then(|| take(n64 * 4));
        let radii = screen_radii.unwrap_or_else(|| scratch_radii.as_ref().expect("scratch radii"));

        let mut encoder = ctx.device.create_command_encoder(&Default::default());
        encoder.clear_buffer(&counters, 0, Some(16));
        {
            let mut pass = encoder.begin_compute_pass(&Default::default());
            pass.set_pipeline(&self.project_forward);
            let bind = ctx.bind_group(
                &self.project_forward,
                &[
                    &uniform_buffer,
                    &gaussians.means,
                    &gaussians.log_scales,
                    &gaussians.quats,
                    &gaussians.raw_opacities,
                    &gaussians.sh,
                    &counters,
                    &compact_to_global,
                    &depth_keys,
                    &depth_order,
                    &tile_counts,
                    &rects,
                    &splats,
                    radii,
                ],
            );
            pass.set_bind_group(0, &bind, &[]);
            let (gx, gy) = dispatch_size(n, 256);
            pass.dispatch_workgroups(gx, gy, 1);
        }
        ctx.queue.submit([encoder.finish()]);
        let counts: Vec<u32> = ctx.read_buffer(&counters, 4);
        if let Some(b) = scratch_radii {
            self.pool.give_back([b]);
        }
        ctx.profile_lap("forward: project");
        let (num_visible, num_intersections, max_screen_radius) = (counts[0], counts[1], counts[3]);
        if counts[2] != 0 {
            bail!(
                "the scene has more than 2³² (tile, Gaussian) intersections at {width}×{height}; \
                 use fewer or smaller Gaussians or a smaller image"
            );
        }
        let ni64 = u64::from(num_intersections);
        ctx.check_storage_size(
            ni64 * 4,
            &format!("the {num_intersections} (tile, Gaussian) intersections of this render"),
        )?;
        uniforms.counts[3] = num_visible;
        uniforms.counts2[0] = num_intersections;
        ctx.queue
            .write_buffer(&uniform_buffer, 0, bytemuck::bytes_of(&uniforms));

        let gathered_counts = take(u64::from(num_visible) * 4);
        let offsets = take(u64::from(num_visible) * 4);
        let isect_tiles = take(ni64 * 4);
        let isect_splats = take(ni64 * 4);
        let tile_ranges_bytes = (u64::from(num_tiles + 1) * 8).next_multiple_of(16);
        let tile_ranges = take(tile_ranges_bytes);
        let rgba = take(pixels * 16);
        let depth = take(pixels * 4);
        let final_t = take(pixels * 4);
        let last = take(pixels * 4);

        let mut encoder = ctx.device.create_command_encoder(&Default::default());
        encoder.clear_buffer(&tile_ranges, 0, Some(tile_ranges_bytes));
        self.sort
            .sort(ctx, &mut encoder, &depth_keys, &depth_order, num_visible, 32)?;
        ctx.profile_flush(&mut encoder, "forward: depth sort");
        {
            let mut pass = encoder.begin_compute_pass(&Default::default());
            pass.set_pipeline(&self.gather_counts);
            let bind = ctx.bind_group(
                &self.gather_counts,
                &[&uniform_buffer, &depth_order, &tile_counts, &gathered_counts],
            );
            pass.set_bind_group(0, &bind, &[]);
            let (gx, gy) = dispatch_size(num_visible, 256);
            pass.dispatch_workgroups(gx, gy, 1);
        }
        self.prefix_sum
            .exclusive(ctx, &mut encoder, &gathered_counts, &offsets, num_visible)?;
        {
            let mut pass = encoder.begin_compute_pass(&Default::default());
            pass.set_pipeline(&self.emit_intersections);
            let bind = ctx.bind_group(
                &self.emit_intersections,
                &[
                    &uniform_buffer,
                    &depth_order,
                    &offsets,
                    &tile_counts,
                    &rects,
                    &isect_tiles,
                    &isect_splats,
                ],
            );
            pass.set_bind_group(0, &bind, &[]);
            let (gx, gy) = dispatch_size(num_visible, 256);
            pass.dispatch_workgroups(gx, gy, 1);
        }
        ctx.profile_flush(&mut encoder, "forward: emit intersections");
        // Tile ids 0..num_tiles, the sentinel num_tiles included.
        let tile_bits = 32 - num_tiles.leading_zeros();
        self.sort.sort(
            ctx,
            &mut encoder,
            &isect_tiles,
            &isect_splats,
            num_intersections,
            tile_bits,
        )?;
        ctx.profile_flush(&mut encoder, "forward: tile sort");
        {
            let mut pass = encoder.begin_compute_pass(&Default::default());
            pass.set_pipeline(&self.tile_ranges);
            let bind = ctx.bind_group(&self.tile_ranges, &[&uniform_buffer, &isect_tiles, &tile_ranges]);
            pass.set_bind_group(0, &bind, &[]);
            let (gx, gy) = dispatch_size(num_intersections, 256);
            pass.dispatch_workgroups(gx, gy, 1);

            pass.set_pipeline(&self.rasterize);
            let bind = ctx.bind_group(
                &self.rasterize,
                &[
                    &uniform_buffer,
                    &tile_ranges,
                    &isect_splats,
                    &splats,
                    &rgba,
                    &depth,
                    &final_t,
                    &last,
                ],
            );
            pass.set_bind_group(0, &bind, &[]);
            pass.dispatch_workgroups(tiles.0, tiles.1, 1);
        }
        ctx.queue.submit([encoder.finish()]);
        ctx.profile_lap("forward: rasterize");
        self.pool.give_back([
            counters,
            depth_keys,
            depth_order,
            tile_counts,
            rects,
            gathered_counts,
            offsets,
            isect_tiles,
        ]);

        Ok(RenderOutput {
            width,
            height,
            rgba,
            depth,
            num_visible,
            num_intersections,
            max_screen_radius,
            uniforms: uniform_buffer,
            compact_to_global,
            splats,
            isect_splats,
            tile_ranges,
            final_t,
            last,
            tiles,
            gaussian_count: n,
            camera: *camera,
            settings: *settings,
            pool: self.pool.clone(),
        })
    }

    /// Writes (overwrites) the gradients of one camera's render into `grads`, given the upstream
    /// gradients `v_rgba` (`[H][W][4]` f32) and `v_depth` (`[H][W]` f32; `None` = zero). `output` must
    /// come from [`Rasterizer::forward`] of the same Gaussians, camera and settings. Nothing is read
    /// back; the work is queued.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        ctx: &GpuContext,
        gaussians: &GpuGaussians,
        camera: &Camera,
        settings: &RenderSettings,
        output: &RenderOutput,
        v_rgba: &wgpu::Buffer,
        v_depth: Option<&wgpu::Buffer>,
        grads: &GpuGradients,
    ) -> Result<()> {
        // The render's own uniforms carry the camera and settings; these only have to agree with them.
        ensure!(
            *camera == output.camera && *settings == output.settings,
            "backward: the camera or render settings differ from those of the forward pass it differentiates"
        );
        ensure!(
            output.gaussian_count == gaussians.count
                && grads.count == gaussians.count
                && grads.sh_degree == gaussians.sh_degree,
            "backward: the render saw {} Gaussians, the parameters hold {} (SH degree {}) and the gradients \
             {} (SH degree {})",
            output.gaussian_count,
            gaussians.count,
            gaussians.sh_degree,
            grads.count,
            grads.sh_degree
        );
        let pixels = u64::from(output.width) * u64::from(output.height);
        ensure!(
            v_rgba.size() >= pixels * 16,
            "backward: v_rgba holds {} bytes, a {}×{} RGBA f32 image needs {}",
            v_rgba.size(),
            output.width,
            output.height,
            pixels * 16
        );
        if let Some(v) = v_depth {
            ensure!(
                v.size() >= pixels * 4,
                "backward: v_depth holds {} bytes, a {}×{} f32 image needs {}",
                v.size(),
                output.width,
                output.height,
                pixels * 4
            );
        }
        let nv = u64::from(output.num_visible);
        ctx.check_storage_size(nv * SPLAT_GRADS * 4, "the per-splat gradients of this render")?;
        let splat_grads_bytes = (nv * SPLAT_GRADS * 4).max(MIN_BINDING_BYTES);
        let splat_grads = self.pool.take(ctx, splat_grads_bytes);
        let camera_partials = self
            .pool
            .take(ctx, (nv * CAMERA_GRADS as u64 * 4).max(MIN_BINDING_BYTES));
        let params = ctx.params_from("backward_params", &[u32::from(v_depth.is_some()), 0, 0, 0]);
        let no_depth;
        let v_depth = match v_depth {
            Some(v) => v,
            None => {
                no_depth = ctx.storage_zeroed("no_v_depth", 4);
                &no_depth
            }
        };

        let mut encoder = ctx.device.create_command_encoder(&Default::default());
        for buffer in grads.buffers() {
            encoder.clear_buffer(buffer, 0, None);
        }
        encoder.clear_buffer(&splat_grads, 0, Some(splat_grads_bytes));
        ctx.profile_flush(&mut encoder, "backward: clear");
        {
            let mut pass = encoder.begin_compute_pass(&Default::default());
            pass.set_pipeline(&self.rasterize_backward);
            let bind = ctx.bind_group(
                &self.rasterize_backward,
                &[
                    &output.uniforms,
                    &params,
                    &output.tile_ranges,
                    &output.isect_splats,
                    &output.splats,
                    &output.rgba,
                    &output.depth,
                    &output.final_t,
                    &output.last,
                    v_rgba,
                    v_depth,
                    &splat_grads,
                ],
            );
            pass.set_bind_group(0, &bind, &[]);
            pass.dispatch_workgroups(output.tiles.0, output.tiles.1, 1);
        }
        ctx.profile_flush(&mut encoder, "backward: rasterize");
        {
            let mut pass = encoder.begin_compute_pass(&Default::default());
            pass.set_pipeline(&self.project_backward);
            let bind = ctx.bind_group(
                &self.project_backward,
                &[
                    &output.uniforms,
                    &gaussians.means,
                    &gaussians.log_scales,
                    &gaussians.quats,
                    &gaussians.raw_opacities,
                    &gaussians.sh,
                    &output.compact_to_global,
                    &splat_grads,
                    &grads.means,
                    &grads.log_scales,
                    &grads.quats,
                    &grads.raw_opacities,
                    &grads.sh,
                    &camera_partials,
                    &grads.visible,
                ],
            );
            pass.set_bind_group(0, &bind, &[]);
            let (gx, gy) = dispatch_size(output.num_visible, 256);
            pass.dispatch_workgroups(gx, gy, 1);

            pass.set_pipeline(&self.reduce_camera_grads);
            let bind = ctx.bind_group(
                &self.reduce_camera_grads,
                &[&output.uniforms, &camera_partials, &grads.camera],
            );
            pass.set_bind_group(0, &bind, &[]);
            pass.dispatch_workgroups(gx, gy, 1);
        }
        ctx.queue.submit([encoder.finish()]);
        ctx.profile_lap("backward: project");
        self.pool.give_back([splat_grads, camera_partials]);
        Ok(())
    }
}

/// Renders `camera` to 8-bit RGB.
pub fn render_rgb8(
    ctx: &GpuContext,
    rasterizer: &Rasterizer,
    gaussians: &GpuGaussians,
    camera: &Camera,
    settings: &RenderSettings,
) -> Result<image::RgbImage> {
    let out = rasterizer.forward(ctx, gaussians, camera, settings)?;
    let rgba = out.read_rgba(ctx);
    let raw: Vec<u8> = rgba
        .iter()
        .flat_map(|p| [p[0], p[1], p[2]])
        .map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
        .collect();
    image::RgbImage::from_raw(out.width, out.height, raw).context("render has the wrong size")
}
