//! The rasterizer's kernels: which files of `shaders/render/` each is composed from, for each way the
//! kernels can be built on a device ([`RasterizerVariant`]), and the structs they read.

use crate::gpu::wgsl::{Defs, TileQuads};
use crate::gpu::{GpuContext, KernelSource};
use crate::render::TileSize;

const COMMON_WGSL: &str = include_str!("../../../shaders/render/project_common.wgsl");
const SH_WGSL: &str = include_str!("../../../shaders/render/sh.wgsl");
const PROJECT_FORWARD_WGSL: &str = include_str!("../../../shaders/render/project_forward.wgsl");
const MAP_INTERSECTIONS_WGSL: &str = include_str!("../../../shaders/render/map_intersections.wgsl");
const RASTERIZE_COMMON_WGSL: &str = include_str!("../../../shaders/render/rasterize_common.wgsl");
const RASTERIZE_WGSL: &str = include_str!("../../../shaders/render/rasterize.wgsl");
const RASTERIZE_LANES_WGSL: &str = include_str!("../../../shaders/render/rasterize_lanes.wgsl");
const RASTERIZE_BACKWARD_COMMON_WGSL: &str =
    include_str!("../../../shaders/render/rasterize_backward_common.wgsl");
const RASTERIZE_BACKWARD_WGSL: &str = include_str!("../../../shaders/render/rasterize_backward.wgsl");
const RASTERIZE_BACKWARD_LANES_WGSL: &str =
    include_str!("../../../shaders/render/rasterize_backward_lanes.wgsl");
const PROJECT_BACKWARD_WGSL: &str = include_str!("../../../shaders/render/project_backward.wgsl");
const GRAD_ATOMIC_WGSL: &str = include_str!("../../../shaders/render/grad_atomic.wgsl");
const REDUCE_CAMERA_GRADS_WGSL: &str = include_str!("../../../shaders/render/reduce_camera_grads.wgsl");

/// The pixel quads per invocation the kernels can be built for.
pub const PIXEL_QUADS: [u32; 4] = [1, 2, 4, 8];

/// The tile of `tiles` with `quads` pixel quads per invocation at 16×16: an 8×8 tile (a quarter of the
/// quads) gets a quarter of them, at least one, so that a tile keeps its invocations where it can.
pub fn tile_quads(tiles: TileSize, quads: u32) -> TileQuads {
    let side = tiles.side();
    TileQuads {
        side,
        quads: (quads * side * side / 256).max(1),
    }
}

/// How the rasterization kernels read a tile's splats.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TileStaging {
    /// The workgroup is exactly one subgroup: each lane reads one splat, the subgroup takes them in turn
    /// by broadcast and sums gradients with subgroup sums (`*_lanes.wgsl`).
    Lanes,
    /// Through workgroup memory, summing gradients over each subgroup first.
    SharedWithSubgroups,
    /// Through workgroup memory only.
    Shared,
}

/// Everything the kernels' composition depends on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RasterizerVariant {
    pub staging: TileStaging,
    /// The tile and its pixel quads per rasterizer invocation (one of [`PIXEL_QUADS`]).
    pub tile: TileQuads,
    /// Native `atomic<f32>` adds for the gradients.
    pub float_atomics: bool,
}

impl RasterizerVariant {
    /// The variant for `ctx` with `tile`.
    pub fn for_context(ctx: &GpuContext, tile: TileQuads) -> RasterizerVariant {
        let info = &ctx.adapter_info;
        let threads = tile.threads();
        let staging = if !ctx.subgroups {
            TileStaging::Shared
        } else if info.subgroup_min_size == threads && info.subgroup_max_size == threads {
            TileStaging::Lanes
        } else {
            TileStaging::SharedWithSubgroups
        };
        RasterizerVariant {
            staging,
            tile,
            float_atomics: ctx.float_atomics,
        }
    }

    /// Every variant some device can get.
    #[cfg(test)]
    pub fn all() -> Vec<RasterizerVariant> {
        let mut all = Vec::new();
        for staging in [
            TileStaging::Lanes,
            TileStaging::SharedWithSubgroups,
            TileStaging::Shared,
        ] {
            for tiles in TileSize::ALL {
                for quads in PIXEL_QUADS {
                    for float_atomics in [false, true] {
                        all.push(RasterizerVariant {
                            staging,
                            tile: TileQuads {
                                side: tiles.side(),
                                quads,
                            },
                            float_atomics,
                        });
                    }
                }
            }
        }
        all
    }

    /// The substitutions of the tile kernels (rasterization, forward and backward, and the camera
    /// gradient's sum).
    fn tile_defs(&self) -> Defs {
        Defs {
            subgroups: self.staging != TileStaging::Shared,
            float_atomics: self.float_atomics,
            tile: Some(self.tile),
            lanes: (self.staging == TileStaging::Lanes).then(|| self.tile.threads()),
        }
    }
}

/// The kernels of one variant, in the order of [`super::Rasterizer`]'s fields: project_forward,
/// gather_counts, emit_intersections, tile_ranges, rasterize, rasterize_backward, project_backward,
/// reduce_camera_grads.
pub fn kernel_sources(variant: RasterizerVariant) -> [KernelSource; 8] {
    let tile = variant.tile_defs();
    let (rasterize, rasterize_backward) = match variant.staging {
        TileStaging::Lanes => (RASTERIZE_LANES_WGSL, RASTERIZE_BACKWARD_LANES_WGSL),
        _ => (RASTERIZE_WGSL, RASTERIZE_BACKWARD_WGSL),
    };
    let map = [COMMON_WGSL, MAP_INTERSECTIONS_WGSL];
    [
        KernelSource::new(
            "project_forward",
            &[COMMON_WGSL, SH_WGSL, PROJECT_FORWARD_WGSL],
            "project_forward",
            Defs::PLAIN,
        ),
        KernelSource::new("gather_counts", &map, "gather_counts", Defs::PLAIN),
        KernelSource::new("emit_intersections", &map, "emit_intersections", Defs::PLAIN),
        KernelSource::new("tile_ranges", &map, "tile_ranges_from_sorted", Defs::PLAIN),
        KernelSource::new(
            "rasterize",
            &[COMMON_WGSL, RASTERIZE_COMMON_WGSL, rasterize],
            "rasterize",
            tile,
        ),
        KernelSource::new(
            "rasterize_backward",
            &[
                COMMON_WGSL,
                GRAD_ATOMIC_WGSL,
                RASTERIZE_BACKWARD_COMMON_WGSL,
                rasterize_backward,
            ],
            "rasterize_backward",
            tile,
        ),
        KernelSource::new(
            "project_backward",
            &[COMMON_WGSL, SH_WGSL, PROJECT_BACKWARD_WGSL],
            "project_backward",
            Defs::PLAIN,
        ),
        KernelSource::new(
            "reduce_camera_grads",
            &[COMMON_WGSL, GRAD_ATOMIC_WGSL, REDUCE_CAMERA_GRADS_WGSL],
            "reduce_camera_grads",
            Defs {
                float_atomics: variant.float_atomics,
                ..Defs::PLAIN
            },
        ),
    ]
}

crate::wgsl_struct! {
    /// What every kernel of one render reads (`RenderUniforms` in `project_common.wgsl`).
    pub struct RenderUniforms {
        /// The rows of the world-to-camera rotation R.
        pub rotation_row0: [f32; 3],
        pub _pad0: f32,
        pub rotation_row1: [f32; 3],
        pub _pad1: f32,
        pub rotation_row2: [f32; 3],
        pub _pad2: f32,
        /// The world-to-camera translation t.
        pub translation: [f32; 3],
        pub _pad3: f32,
        pub fx: f32,
        pub fy: f32,
        pub cx: f32,
        pub cy: f32,
        pub background: [f32; 3],
        pub _pad4: f32,
        pub width: u32,
        pub height: u32,
        pub tiles_x: u32,
        pub tiles_y: u32,
        pub gaussian_count: u32,
        /// SH coefficients per colour channel as stored, and of the active degree.
        pub stored_sh_coeffs: u32,
        pub active_sh_coeffs: u32,
        /// Set after the projection's count readback, like `intersection_count`.
        pub visible_count: u32,
        pub intersection_count: u32,
        pub tile_count: u32,
        /// Screen radius above which a splat's intersections are also counted as oversized.
        pub oversized_radius: u32,
        /// The tiles' side in pixels ([`TileSize::side`]).
        pub tile_side: u32,
    }
}

crate::wgsl_struct! {
    /// What the backward rasterization reads besides the render's uniforms (`BackwardParams` in
    /// `rasterize_backward_common.wgsl`).
    pub struct BackwardParams {
        /// 1 when the loss has a depth gradient (`v_depth` is bound), else 0.
        pub has_v_depth: u32,
        pub _pad0: u32,
        pub _pad1: u32,
        pub _pad2: u32,
    }
}
