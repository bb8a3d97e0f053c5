//! The plain f64 CPU reference of the rasterizer: the oracle the GPU kernels and the finite-difference
//! tests are checked against, not a training backend.
//!
//! It implements the maths of the [`render`](crate::render) module doc line by line, in f64 from the
//! f32 inputs: [`project`] / [`project_all`] are steps 1–10 per Gaussian, [`render`] composites every
//! pixel over the visible Gaussians of its tile in ascending camera z (ties by index), and
//! [`render_backward`] is the hand-derived chain rule of both (per pixel a back-to-front pass over the
//! contributions the forward replay recorded, then one vector-Jacobian product per Gaussian; the
//! intermediate per-Gaussian gradients are returned too). The `*_f64` variants take [`Scene64`] /
//! [`Camera64`] so finite differences can perturb parameters below f32 resolution; [`branches`] tells
//! whether a perturbation crossed a discontinuity. [`random_scene`] and [`test_camera`] make
//! deterministic test inputs. Everything panics on inconsistent array lengths (it is a test oracle).
//!
//! Points the contract leaves open, resolved as graphdeco / gsplat / brush do:
//! - "any parameter is non-finite" means the mean, log-scales, quaternion, raw opacity and the SH
//!   coefficients of the active degree (the ones that are read); stored coefficients above it are ignored.
//! - A Gaussian whose intermediates overflow (non-finite determinant, conic, centre, extent or colour) is
//!   culled like one with `det ≤ 0`, so extreme scales never leak Inf/NaN into the image.
//! - The active degree is `min(active_sh_degree, gaussians.sh_degree)`.
//! - Colour clamp: gradient passes where the unclamped colour is `≥ 0` (graphdeco's `clamped = c < 0`).
//! - Frustum clamp: `x/z` inside `[lo, hi]` (bounds included) is the unclamped side, where `tx = x`; on
//!   the clamped side `tx = z·lim`, which still depends on `z` (gsplat's `persp_proj_vjp`).
//! - A pixel composites only the Gaussians whose tile range holds its tile, exactly like the GPU; a
//!   pixel outside that range has `o·exp(−σ) < 1/255` anyway, so this only matters at the boundary.
//!
//! [`ReferenceOptions::smooth_cutoff`] (finite-difference tests only) replaces `α = min(0.99, o·G)` with
//! the skip below 1/255 by a C¹ response of `α̃ = o·G`: `0` below 1/255, `α̃·smoothstep` rising over
//! [1/255, 2/255], `α̃` up to `0.99 − 0.005`, a quadratic knee reaching 0.99 with zero slope at
//! `0.99 + 0.005`, then 0.99. The early stop at `T < 1e-4` stays (it is only a discontinuity where a
//! perturbation crosses it, which [`branches`] detects).
//!
//! Submodules: `forward` (projection and compositing), `backward` (the chain rule of both), `scenes`
//! (test inputs), `sh` (the SH basis). This file holds the types they share and the per-pixel replay both
//! passes walk.

mod backward;
mod forward;
mod scenes;
mod sh;

pub use backward::{ProjectedGradient, ReferenceGradients, render_backward, render_backward_f64};
pub use forward::{
    Branches, PixelBranches, ReferenceImage, branches, project, project_all, render, render_f64,
};
pub use scenes::{random_scene, test_camera};

use forward::project_state;

use nalgebra::{Matrix2x3, Matrix3, Vector3, Vector4};

use crate::camera::Camera;
use crate::render::gaussians::sigmoid;
use crate::render::{Gaussians, TileSize, sh_coeffs};

/// The reference bins into 16×16 tiles; its images and gradients are those of every [`TileSize`].
const TILE_SIZE: u32 = TileSize::Px16.side();

const NEAR_PLANE: f64 = 0.01;
const QUAT_NORM2_MIN: f64 = 1e-12;
const COV_BLUR: f64 = 0.3;
const FRUSTUM_MARGIN: f64 = 0.15;
const ALPHA_MIN: f64 = 1.0 / 255.0;
const ALPHA_MAX: f64 = 0.99;
const TRANSMITTANCE_MIN: f64 = 1e-4;
/// Half width of the smooth cutoff's knee around [`ALPHA_MAX`].
const SMOOTH_KNEE: f64 = 0.005;

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ReferenceOptions {
    /// Replace the alpha skip and clamp by a C¹ response (see the module doc); finite differences only.
    pub smooth_cutoff: bool,
}

/// The Gaussians of [`Gaussians`] in f64, same layout.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Scene64 {
    pub sh_degree: u32,
    pub means: Vec<[f64; 3]>,
    pub log_scales: Vec<[f64; 3]>,
    pub quats: Vec<[f64; 4]>,
    pub raw_opacities: Vec<f64>,
    pub sh: Vec<f64>,
}

impl Scene64 {
    /// Converts to f64. Panics when the arrays disagree in length (`Gaussians::validate`).
    pub fn from_gaussians(gaussians: &Gaussians) -> Scene64 {
        if let Err(error) = gaussians.validate() {
            panic!("reference rasterizer given inconsistent Gaussians: {error:#}");
        }
        let widen = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<f64>>();
        Scene64 {
            sh_degree: gaussians.sh_degree,
            means: gaussians.means.iter().map(|m| m.map(f64::from)).collect(),
            log_scales: gaussians.log_scales.iter().map(|s| s.map(f64::from)).collect(),
            quats: gaussians.quats.iter().map(|q| q.map(f64::from)).collect(),
            raw_opacities: widen(&gaussians.raw_opacities),
            sh: widen(&gaussians.sh),
        }
    }

    pub fn len(&self) -> usize {
        self.means.len()
    }

    pub fn is_empty(&self) -> bool {
        self.means.is_empty()
    }

    pub fn sh_stride(&self) -> usize {
        sh_coeffs(self.sh_degree)
    }
}

/// The [`Camera`] in f64; `rotation[i][j]` is row i, column j of the world-to-camera R.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera64 {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub rotation: [[f64; 3]; 3],
    pub translation: [f64; 3],
}

impl From<&Camera> for Camera64 {
    fn from(camera: &Camera) -> Camera64 {
        let row = |i: usize| camera.rotation.row(i).to_array().map(f64::from);
        Camera64 {
            width: camera.width,
            height: camera.height,
            fx: camera.fx as f64,
            fy: camera.fy as f64,
            cx: camera.cx as f64,
            cy: camera.cy as f64,
            rotation: [row(0), row(1), row(2)],
            translation: camera.translation.to_array().map(f64::from),
        }
    }
}

impl Camera64 {
    fn r(&self) -> Matrix3<f64> {
        Matrix3::from_fn(|i, j| self.rotation[i][j])
    }

    fn t(&self) -> Vector3<f64> {
        Vector3::from(self.translation)
    }

    fn tiles(&self) -> (u32, u32) {
        (self.width.div_ceil(TILE_SIZE), self.height.div_ceil(TILE_SIZE))
    }

    fn pixel_count(&self) -> usize {
        self.width as usize * self.height as usize
    }
}

/// One Gaussian after projection (contract steps 1–10).
#[derive(Clone, Debug, PartialEq)]
pub struct Projected {
    /// `p = R·μ + t`.
    pub mean_camera: [f64; 3],
    /// Pixel centre `m` (unclamped).
    pub mean2d: [f64; 2],
    /// The blurred 2D covariance `(a, b, c)`.
    pub cov2d: [f64; 3],
    /// `(A, B, C) = (c, −b, a) / det`.
    pub conic: [f64; 3],
    /// `sigmoid(raw_opacity)`.
    pub opacity: f64,
    /// `Σ sh·Y + 0.5` per channel, before the clamp at 0.
    pub colour_unclamped: [f64; 3],
    pub colour: [f64; 3],
    /// Camera z, the sort key and the depth that is composited.
    pub depth: f64,
    /// Half extents of the `α ≥ 1/255` bounding box, pixels.
    pub extent: [f64; 2],
    /// First tile (x, y) touched.
    pub tile_min: [u32; 2],
    /// One past the last tile (x, y) touched.
    pub tile_max: [u32; 2],
    /// Whether `x/z` (`[0]`) and `y/z` (`[1]`) were clamped in the Jacobian.
    pub frustum_clamped: [bool; 2],
}

/// Everything the projection computes, kept for the backward.
struct ProjectionState {
    public: Projected,
    p: Vector3<f64>,
    tx: f64,
    ty: f64,
    quat_norm: f64,
    quat_unit: Vector4<f64>,
    rotation: Matrix3<f64>,
    scale: Vector3<f64>,
    m: Matrix3<f64>,
    sigma: Matrix3<f64>,
    j: Matrix2x3<f64>,
    jr: Matrix2x3<f64>,
    view_dir: Vector3<f64>,
    view_dir_length: f64,
    basis: [f64; 16],
}

/// The rotation matrix of the unit quaternion `(w, x, y, z)` (contract step 3).
pub(crate) fn quat_to_rotation(q: &Vector4<f64>) -> Matrix3<f64> {
    let (w, x, y, z) = (q[0], q[1], q[2], q[3]);
    Matrix3::new(
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y - w * z),
        2.0 * (x * z + w * y),
        2.0 * (x * y + w * z),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z - w * x),
        2.0 * (x * z - w * y),
        2.0 * (y * z + w * x),
        1.0 - 2.0 * (x * x + y * y),
    )
}

/// `∂L/∂(w, x, y, z)` of [`quat_to_rotation`] given `∂L/∂R`.
fn quat_to_rotation_vjp(q: &Vector4<f64>, v: &Matrix3<f64>) -> Vector4<f64> {
    let (w, x, y, z) = (q[0], q[1], q[2], q[3]);
    // Partials of each entry R_ab with respect to (w, x, y, z), row-major like quat_to_rotation.
    let partials: [[f64; 4]; 9] = [
        [0.0, 0.0, -4.0 * y, -4.0 * z],
        [-2.0 * z, 2.0 * y, 2.0 * x, -2.0 * w],
        [2.0 * y, 2.0 * z, 2.0 * w, 2.0 * x],
        [2.0 * z, 2.0 * y, 2.0 * x, 2.0 * w],
        [0.0, -4.0 * x, 0.0, -4.0 * z],
        [-2.0 * x, -2.0 * w, 2.0 * z, 2.0 * y],
        [-2.0 * y, 2.0 * z, -2.0 * w, 2.0 * x],
        [2.0 * x, 2.0 * w, 2.0 * z, 2.0 * y],
        [0.0, -4.0 * x, -4.0 * y, 0.0],
    ];
    let mut out = Vector4::zeros();
    for (entry, partial) in partials.iter().enumerate() {
        out += Vector4::from(*partial) * v[(entry / 3, entry % 3)];
    }
    out
}

/// The frustum clamp limits `(lo, hi)` of `x/z` for an image side of `size` pixels.
fn clamp_limits(size: u32, focal: f64, principal: f64) -> (f64, f64) {
    let size = size as f64;
    (
        (-FRUSTUM_MARGIN * size - principal) / focal,
        ((1.0 + FRUSTUM_MARGIN) * size - principal) / focal,
    )
}

/// Tile range `[floor((m − e)/16), ceil((m + e)/16))` clipped to `[0, tiles]`.
fn tile_range(centre: f64, extent: f64, tiles: u32) -> (u32, u32) {
    let tile = TILE_SIZE as f64;
    let clip = |v: f64| v.max(0.0).min(tiles as f64) as u32;
    (
        clip(((centre - extent) / tile).floor()),
        clip(((centre + extent) / tile).ceil()),
    )
}
/// The projections of a scene and, per tile, its visible Gaussians in ascending depth (ties by index).
struct Frame {
    states: Vec<Option<ProjectionState>>,
    tile_lists: Vec<Vec<usize>>,
}

impl Frame {
    fn new(scene: &Scene64, camera: &Camera64, degree: u32) -> Frame {
        let states: Vec<_> = (0..scene.len())
            .map(|i| project_state(scene, i, camera, degree))
            .collect();
        let mut order: Vec<usize> = (0..scene.len()).filter(|&i| states[i].is_some()).collect();
        let depth = |i: usize| states[i].as_ref().map_or(0.0, |s| s.public.depth);
        order.sort_by(|&i, &j| depth(i).total_cmp(&depth(j)).then(i.cmp(&j)));
        let (tiles_x, tiles_y) = camera.tiles();
        let mut tile_lists = vec![Vec::new(); (tiles_x * tiles_y) as usize];
        for &i in &order {
            let projected = &states[i].as_ref().expect("ordered Gaussians are visible").public;
            for ty in projected.tile_min[1]..projected.tile_max[1] {
                for tx in projected.tile_min[0]..projected.tile_max[0] {
                    tile_lists[(ty * tiles_x + tx) as usize].push(i);
                }
            }
        }
        Frame { states, tile_lists }
    }

    fn state(&self, index: usize) -> &ProjectionState {
        self.states[index]
            .as_ref()
            .expect("tile lists hold only visible Gaussians")
    }

    fn tile_list(&self, camera: &Camera64, pixel: usize) -> &[usize] {
        let (x, y) = (pixel as u32 % camera.width, pixel as u32 / camera.width);
        let tiles_x = camera.tiles().0;
        &self.tile_lists[((y / TILE_SIZE) * tiles_x + x / TILE_SIZE) as usize]
    }
}

/// One Gaussian that contributed to a pixel.
struct Contribution {
    gaussian: usize,
    alpha: f64,
    /// `∂α/∂(o·G)`: 0 where α is clamped at 0.99.
    alpha_slope: f64,
    /// `G = exp(−σ)`.
    falloff: f64,
    /// `m − pixel centre`.
    delta: [f64; 2],
    /// Transmittance before this Gaussian.
    transmittance: f64,
}

struct PixelTrace {
    contributions: Vec<Contribution>,
    final_transmittance: f64,
    /// The Gaussian whose `T' < 1e-4` ended the pixel.
    stopped_by: Option<usize>,
}

/// α and `∂α/∂α̃` of `α̃ = o·G`, `None` when the Gaussian is skipped.
fn alpha_response(raw: f64, options: &ReferenceOptions) -> Option<(f64, f64)> {
    if raw < ALPHA_MIN {
        return None;
    }
    if !options.smooth_cutoff {
        return Some(if raw > ALPHA_MAX {
            (ALPHA_MAX, 0.0)
        } else {
            (raw, 1.0)
        });
    }
    let ramp = (raw - ALPHA_MIN) / ALPHA_MIN;
    let knee = raw - (ALPHA_MAX - SMOOTH_KNEE);
    Some(if ramp < 1.0 {
        let step = ramp * ramp * (3.0 - 2.0 * ramp);
        let step_slope = 6.0 * ramp * (1.0 - ramp) / ALPHA_MIN;
        (raw * step, step + raw * step_slope)
    } else if knee <= 0.0 {
        (raw, 1.0)
    } else if knee < 2.0 * SMOOTH_KNEE {
        (
            raw - knee * knee / (4.0 * SMOOTH_KNEE),
            1.0 - knee / (2.0 * SMOOTH_KNEE),
        )
    } else {
        (ALPHA_MAX, 0.0)
    })
}

/// The front-to-back compositing of one pixel, recording what the backward needs.
fn trace_pixel(frame: &Frame, camera: &Camera64, pixel: usize, options: &ReferenceOptions) -> PixelTrace {
    let centre = [
        (pixel as u32 % camera.width) as f64 + 0.5,
        (pixel as u32 / camera.width) as f64 + 0.5,
    ];
    let mut transmittance = 1.0;
    let mut contributions = Vec::new();
    let mut stopped_by = None;
    for &gaussian in frame.tile_list(camera, pixel) {
        let projected = &frame.state(gaussian).public;
        let delta = [projected.mean2d[0] - centre[0], projected.mean2d[1] - centre[1]];
        let [a, b, c] = projected.conic;
        let power = 0.5 * (a * delta[0] * delta[0] + c * delta[1] * delta[1]) + b * delta[0] * delta[1];
        if power < 0.0 {
            continue;
        }
        let falloff = (-power).exp();
        let Some((alpha, alpha_slope)) = alpha_response(projected.opacity * falloff, options) else {
            continue;
        };
        let next = transmittance * (1.0 - alpha);
        if next < TRANSMITTANCE_MIN {
            stopped_by = Some(gaussian);
            break;
        }
        contributions.push(Contribution {
            gaussian,
            alpha,
            alpha_slope,
            falloff,
            delta,
            transmittance,
        });
        transmittance = next;
    }
    PixelTrace {
        contributions,
        final_transmittance: transmittance,
        stopped_by,
    }
}
