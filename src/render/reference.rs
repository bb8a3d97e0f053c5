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

mod scenes;
mod sh;

pub use scenes::{random_scene, test_camera};

use nalgebra::{Matrix2, Matrix2x3, Matrix3, Vector2, Vector3, Vector4};
use rayon::prelude::*;

use crate::camera::Camera;
use crate::render::{Gaussians, TILE_SIZE, sh_coeffs};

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

fn sigmoid(x: f64) -> f64 {
    if x >= 0.0 {
        1.0 / (1.0 + (-x).exp())
    } else {
        let e = x.exp();
        e / (1.0 + e)
    }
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

fn project_state(scene: &Scene64, index: usize, camera: &Camera64, degree: u32) -> Option<ProjectionState> {
    let k_stored = scene.sh_stride();
    let active_sh = &scene.sh[index * k_stored * 3..(index * k_stored + sh_coeffs(degree)) * 3];
    let finite = (scene.means[index].iter())
        .chain(&scene.log_scales[index])
        .chain(&scene.quats[index])
        .chain([&scene.raw_opacities[index]])
        .chain(active_sh)
        .all(|v| v.is_finite());
    if !finite {
        return None;
    }
    let mean = Vector3::from(scene.means[index]);
    let (r, t) = (camera.r(), camera.t());
    let p = r * mean + t;
    if !p.z.is_finite() || p.z <= NEAR_PLANE {
        return None;
    }
    let quat = Vector4::from(scene.quats[index]);
    let quat_norm2 = quat.norm_squared();
    if quat_norm2 < QUAT_NORM2_MIN {
        return None;
    }
    let quat_norm = quat_norm2.sqrt();
    let quat_unit = quat / quat_norm;
    let rotation = quat_to_rotation(&quat_unit);
    let scale = Vector3::from(scene.log_scales[index]).map(f64::exp);
    let m = rotation * Matrix3::from_diagonal(&scale);
    let sigma = m * m.transpose();

    let (fx, fy, z) = (camera.fx, camera.fy, p.z);
    let (lo_x, hi_x) = clamp_limits(camera.width, fx, camera.cx);
    let (lo_y, hi_y) = clamp_limits(camera.height, fy, camera.cy);
    let (ux, uy) = (p.x / z, p.y / z);
    let frustum_clamped = [!(lo_x <= ux && ux <= hi_x), !(lo_y <= uy && uy <= hi_y)];
    let tx = z * ux.max(lo_x).min(hi_x);
    let ty = z * uy.max(lo_y).min(hi_y);
    let j = Matrix2x3::new(fx / z, 0.0, -fx * tx / (z * z), 0.0, fy / z, -fy * ty / (z * z));
    let jr = j * r;
    let cov2 = jr * sigma * jr.transpose();
    let (a, b, c) = (cov2[(0, 0)] + COV_BLUR, cov2[(0, 1)], cov2[(1, 1)] + COV_BLUR);
    let det = a * c - b * b;
    if !(det > 0.0 && det.is_finite()) {
        return None;
    }
    let conic = [c / det, -b / det, a / det];
    let mean2d = [fx * p.x / z + camera.cx, fy * p.y / z + camera.cy];

    let opacity = sigmoid(scene.raw_opacities[index]);
    if opacity < ALPHA_MIN {
        return None;
    }
    let threshold = (255.0 * opacity).ln();
    let extent = [(2.0 * threshold * a).sqrt(), (2.0 * threshold * c).sqrt()];
    let (tiles_x, tiles_y) = camera.tiles();
    let (x0, x1) = tile_range(mean2d[0], extent[0], tiles_x);
    let (y0, y1) = tile_range(mean2d[1], extent[1], tiles_y);
    if x0 >= x1 || y0 >= y1 {
        return None;
    }

    let camera_centre = -(r.transpose() * t);
    let dir = mean - camera_centre;
    let view_dir_length = dir.norm();
    let view_dir = dir / view_dir_length;
    let basis = sh::basis(&view_dir);
    let mut colour_unclamped = [0.5; 3];
    for (k, y) in basis.iter().enumerate().take(sh_coeffs(degree)) {
        for (channel, colour) in colour_unclamped.iter_mut().enumerate() {
            *colour += active_sh[k * 3 + channel] * y;
        }
    }
    let colour = colour_unclamped.map(|v| v.max(0.0));

    let all_finite = conic
        .iter()
        .chain(&mean2d)
        .chain(&extent)
        .chain(&colour_unclamped)
        .all(|v| v.is_finite());
    if !all_finite {
        return None;
    }
    Some(ProjectionState {
        public: Projected {
            mean_camera: p.into(),
            mean2d,
            cov2d: [a, b, c],
            conic,
            opacity,
            colour_unclamped,
            colour,
            depth: z,
            extent,
            tile_min: [x0, y0],
            tile_max: [x1, y1],
            frustum_clamped,
        },
        p,
        tx,
        ty,
        quat_norm,
        quat_unit,
        rotation,
        scale,
        m,
        sigma,
        j,
        jr,
        view_dir,
        view_dir_length,
        basis,
    })
}

/// Projects Gaussian `index`; `None` when it is culled. Panics when `index` is out of range. Converts
/// the whole scene to f64: use [`project_all`] for many.
pub fn project(
    gaussians: &Gaussians,
    index: usize,
    camera: &Camera,
    active_sh_degree: u32,
) -> Option<Projected> {
    let scene = Scene64::from_gaussians(gaussians);
    let degree = active_sh_degree.min(scene.sh_degree);
    project_state(&scene, index, &Camera64::from(camera), degree).map(|state| state.public)
}

/// [`project`] of every Gaussian (`None` where culled), converting the scene once.
pub fn project_all(gaussians: &Gaussians, camera: &Camera, active_sh_degree: u32) -> Vec<Option<Projected>> {
    let scene = Scene64::from_gaussians(gaussians);
    let degree = active_sh_degree.min(scene.sh_degree);
    let camera = Camera64::from(camera);
    (0..scene.len())
        .map(|i| project_state(&scene, i, &camera, degree).map(|state| state.public))
        .collect()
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

/// The rendered image: row-major, pixel index `y·W + x`.
#[derive(Clone, Debug, PartialEq)]
pub struct ReferenceImage {
    pub width: u32,
    pub height: u32,
    /// `(rgb + T·bg, 1 − T)`.
    pub rgba: Vec<[f64; 4]>,
    /// `Σ α·T·z` (not divided by alpha).
    pub depth: Vec<f64>,
}

/// Renders `gaussians` seen by `camera` (see the module doc). Panics on inconsistent Gaussian arrays.
pub fn render(
    gaussians: &Gaussians,
    camera: &Camera,
    background: [f64; 3],
    active_sh_degree: u32,
    options: &ReferenceOptions,
) -> ReferenceImage {
    render_f64(
        &Scene64::from_gaussians(gaussians),
        &Camera64::from(camera),
        background,
        active_sh_degree,
        options,
    )
}

/// [`render`] of f64 parameters.
pub fn render_f64(
    scene: &Scene64,
    camera: &Camera64,
    background: [f64; 3],
    active_sh_degree: u32,
    options: &ReferenceOptions,
) -> ReferenceImage {
    let frame = Frame::new(scene, camera, active_sh_degree.min(scene.sh_degree));
    let pixels: Vec<([f64; 4], f64)> = (0..camera.pixel_count())
        .into_par_iter()
        .map(|pixel| {
            let trace = trace_pixel(&frame, camera, pixel, options);
            let mut rgb = [0.0; 3];
            let mut depth = 0.0;
            for step in &trace.contributions {
                let projected = &frame.state(step.gaussian).public;
                let weight = step.alpha * step.transmittance;
                for (channel, value) in rgb.iter_mut().enumerate() {
                    *value += weight * projected.colour[channel];
                }
                depth += weight * projected.depth;
            }
            let t = trace.final_transmittance;
            let rgba = [
                rgb[0] + t * background[0],
                rgb[1] + t * background[1],
                rgb[2] + t * background[2],
                1.0 - t,
            ];
            (rgba, depth)
        })
        .collect();
    let (rgba, depth) = pixels.into_iter().unzip();
    ReferenceImage {
        width: camera.width,
        height: camera.height,
        rgba,
        depth,
    }
}

/// The discrete decisions a render took: equal for two parameter sets exactly when no branch of the
/// maths flipped between them, so a finite difference across them is meaningful.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Branches {
    /// Per Gaussian: culled (`None`) or (frustum clamp x, y; colour clamped per channel).
    pub gaussians: Vec<Option<([bool; 2], [bool; 3])>>,
    pub pixels: Vec<PixelBranches>,
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PixelBranches {
    /// The Gaussian whose `T' < 1e-4` ended the pixel.
    pub stopped_by: Option<usize>,
    /// Without the smooth cutoff, the contributing Gaussians and whether each was clamped at 0.99
    /// (empty with it: the smooth α is C¹ across the skip and the clamp).
    pub contributors: Vec<(usize, bool)>,
}

/// The [`Branches`] of a render of f64 parameters.
pub fn branches(
    scene: &Scene64,
    camera: &Camera64,
    active_sh_degree: u32,
    options: &ReferenceOptions,
) -> Branches {
    let frame = Frame::new(scene, camera, active_sh_degree.min(scene.sh_degree));
    let gaussians = (frame.states.iter())
        .map(|state| {
            state.as_ref().map(|s| {
                (
                    s.public.frustum_clamped,
                    s.public.colour_unclamped.map(|c| c < 0.0),
                )
            })
        })
        .collect();
    let pixels = (0..camera.pixel_count())
        .map(|pixel| {
            let trace = trace_pixel(&frame, camera, pixel, options);
            let contributors = if options.smooth_cutoff {
                Vec::new()
            } else {
                trace
                    .contributions
                    .iter()
                    .map(|c| (c.gaussian, c.alpha_slope == 0.0))
                    .collect()
            };
            PixelBranches {
                stopped_by: trace.stopped_by,
                contributors,
            }
        })
        .collect();
    Branches { gaussians, pixels }
}

/// `∂L/∂` the per-Gaussian quantities the compositing reads (the rasterize backward's output).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ProjectedGradient {
    pub mean2d: [f64; 2],
    pub conic: [f64; 3],
    /// With respect to `o = sigmoid(raw)`.
    pub opacity: f64,
    /// With respect to the clamped colour.
    pub colour: [f64; 3],
    /// With respect to the composited camera z.
    pub depth: f64,
}

/// `∂L/∂` every parameter; culled Gaussians and SH coefficients above the active degree get 0.
#[derive(Clone, Debug, PartialEq)]
pub struct ReferenceGradients {
    pub means: Vec<[f64; 3]>,
    pub log_scales: Vec<[f64; 3]>,
    pub quats: Vec<[f64; 4]>,
    pub raw_opacities: Vec<f64>,
    /// Same layout as `Gaussians::sh`.
    pub sh: Vec<f64>,
    /// `∂L/∂R_ij` of the world-to-camera rotation, row-major, R taken as given.
    pub camera_rotation: [[f64; 3]; 3],
    pub camera_translation: [f64; 3],
    /// The intermediate per-Gaussian gradients, for comparing GPU stages.
    pub projected: Vec<ProjectedGradient>,
}

/// The gradient of `L` given `v_rgba = ∂L/∂rgba` and `v_depth = ∂L/∂depth` (both per pixel, row-major).
/// Panics on inconsistent Gaussian arrays or when the upstream gradients are not one per pixel.
pub fn render_backward(
    gaussians: &Gaussians,
    camera: &Camera,
    background: [f64; 3],
    active_sh_degree: u32,
    options: &ReferenceOptions,
    v_rgba: &[[f64; 4]],
    v_depth: &[f64],
) -> ReferenceGradients {
    let scene = Scene64::from_gaussians(gaussians);
    render_backward_f64(
        &scene,
        &Camera64::from(camera),
        background,
        active_sh_degree,
        options,
        v_rgba,
        v_depth,
    )
}

/// [`render_backward`] of f64 parameters.
pub fn render_backward_f64(
    scene: &Scene64,
    camera: &Camera64,
    background: [f64; 3],
    active_sh_degree: u32,
    options: &ReferenceOptions,
    v_rgba: &[[f64; 4]],
    v_depth: &[f64],
) -> ReferenceGradients {
    let pixel_count = camera.pixel_count();
    assert!(
        v_rgba.len() == pixel_count && v_depth.len() == pixel_count,
        "upstream gradients hold {} RGBA and {} depth values for {pixel_count} pixels",
        v_rgba.len(),
        v_depth.len()
    );
    let degree = active_sh_degree.min(scene.sh_degree);
    let frame = Frame::new(scene, camera, degree);
    let mut projected = vec![ProjectedGradient::default(); scene.len()];
    // Traces in parallel a band at a time; accumulation stays sequential in pixel order (deterministic).
    let band = 4096;
    let traces = (0..pixel_count).step_by(band).flat_map(|start| {
        let pixels = start..(start + band).min(pixel_count);
        let traces: Vec<PixelTrace> = pixels
            .clone()
            .into_par_iter()
            .map(|pixel| trace_pixel(&frame, camera, pixel, options))
            .collect();
        pixels.zip(traces)
    });
    for (pixel, trace) in traces {
        let [vr, vg, vb, v_alpha_out] = v_rgba[pixel];
        let v_rgb = Vector3::new(vr, vg, vb);
        let v_pixel_depth = v_depth[pixel];
        let t_final = trace.final_transmittance;
        // What the Gaussians behind the current one (and the background) add to the outputs.
        let mut rgb_behind = t_final * Vector3::from(background);
        let mut depth_behind = 0.0;
        for step in trace.contributions.iter().rev() {
            let state = frame.state(step.gaussian);
            let colour = Vector3::from(state.public.colour);
            let z = state.public.depth;
            let (alpha, t) = (step.alpha, step.transmittance);
            let out = &mut projected[step.gaussian];
            for channel in 0..3 {
                out.colour[channel] += alpha * t * v_rgb[channel];
            }
            out.depth += alpha * t * v_pixel_depth;
            // Everything behind is scaled by (1 − α); the final alpha is 1 − T_final.
            let v_alpha = t * (colour.dot(&v_rgb) + z * v_pixel_depth)
                - (rgb_behind.dot(&v_rgb) + depth_behind * v_pixel_depth) / (1.0 - alpha)
                + v_alpha_out * t_final / (1.0 - alpha);
            rgb_behind += alpha * t * colour;
            depth_behind += alpha * t * z;

            let v_raw_alpha = step.alpha_slope * v_alpha;
            let opacity = state.public.opacity;
            out.opacity += v_raw_alpha * step.falloff;
            let v_power = -v_raw_alpha * opacity * step.falloff;
            let [dx, dy] = step.delta;
            let [a, b, c] = state.public.conic;
            out.conic[0] += v_power * 0.5 * dx * dx;
            out.conic[1] += v_power * dx * dy;
            out.conic[2] += v_power * 0.5 * dy * dy;
            out.mean2d[0] += v_power * (a * dx + b * dy);
            out.mean2d[1] += v_power * (b * dx + c * dy);
        }
    }

    let k_stored = scene.sh_stride();
    let mut grads = ReferenceGradients {
        means: vec![[0.0; 3]; scene.len()],
        log_scales: vec![[0.0; 3]; scene.len()],
        quats: vec![[0.0; 4]; scene.len()],
        raw_opacities: vec![0.0; scene.len()],
        sh: vec![0.0; scene.sh.len()],
        camera_rotation: [[0.0; 3]; 3],
        camera_translation: [0.0; 3],
        projected,
    };
    let mut v_r = Matrix3::zeros();
    let mut v_t = Vector3::zeros();
    for index in 0..scene.len() {
        let Some(state) = &frame.states[index] else {
            continue;
        };
        let g = grads.projected[index];
        let sh = &scene.sh[index * k_stored * 3..(index + 1) * k_stored * 3];
        let v_sh = &mut grads.sh[index * k_stored * 3..(index + 1) * k_stored * 3];
        let parameters = project_backward(scene, index, camera, degree, state, &g, sh, v_sh);
        grads.means[index] = parameters.mean.into();
        grads.log_scales[index] = parameters.log_scale.into();
        grads.quats[index] = parameters.quat.into();
        grads.raw_opacities[index] = parameters.raw_opacity;
        v_r += parameters.rotation;
        v_t += parameters.translation;
    }
    grads.camera_rotation = [0, 1, 2].map(|i| [0, 1, 2].map(|j| v_r[(i, j)]));
    grads.camera_translation = v_t.into();
    grads
}

/// One Gaussian's parameter gradients and its share of the camera's.
struct GaussianGradient {
    mean: Vector3<f64>,
    log_scale: Vector3<f64>,
    quat: Vector4<f64>,
    raw_opacity: f64,
    rotation: Matrix3<f64>,
    translation: Vector3<f64>,
}

/// The vector-Jacobian product of [`project_state`]: from [`ProjectedGradient`] to the parameters.
/// Writes the SH gradient into `v_sh` (this Gaussian's slice).
#[allow(clippy::too_many_arguments)]
fn project_backward(
    scene: &Scene64,
    index: usize,
    camera: &Camera64,
    degree: u32,
    s: &ProjectionState,
    g: &ProjectedGradient,
    sh: &[f64],
    v_sh: &mut [f64],
) -> GaussianGradient {
    let (r, t) = (camera.r(), camera.t());
    let mean = Vector3::from(scene.means[index]);
    let mut v_mean = Vector3::zeros();
    let mut v_r = Matrix3::zeros();
    let mut v_t = Vector3::zeros();

    // Colour: clamp at 0, SH coefficients, view direction d = (μ − C)/|μ − C| with C = −Rᵀt.
    let k_active = sh_coeffs(degree);
    let basis_gradient = sh::basis_gradient(&s.view_dir);
    let mut v_view_dir = Vector3::zeros();
    for channel in 0..3 {
        if s.public.colour_unclamped[channel] < 0.0 {
            continue;
        }
        let v_colour = g.colour[channel];
        for k in 0..k_active {
            v_sh[k * 3 + channel] += s.basis[k] * v_colour;
            v_view_dir += basis_gradient[k] * (sh[k * 3 + channel] * v_colour);
        }
    }
    if k_active > 1 {
        let d = s.view_dir;
        let v_dir = (v_view_dir - d * d.dot(&v_view_dir)) / s.view_dir_length;
        // μ − C = μ + Rᵀt: ∂/∂μ = I, ∂(μ − C)_i/∂R_ji = t_j, ∂/∂t = R.
        v_mean += v_dir;
        v_r += t * v_dir.transpose();
        v_t += r * v_dir;
    }

    let opacity = s.public.opacity;
    let raw_opacity = g.opacity * opacity * (1.0 - opacity);

    // Conic (c, −b, a)/det of the blurred covariance (a, b, c).
    let [a, b, c] = s.public.cov2d;
    let [conic_a, conic_b, conic_c] = s.public.conic;
    let det = a * c - b * b;
    let [v_conic_a, v_conic_b, v_conic_c] = g.conic;
    let v_det = -(v_conic_a * conic_a + v_conic_b * conic_b + v_conic_c * conic_c) / det;
    let v_a = v_conic_c / det + v_det * c;
    let v_b = -v_conic_b / det - 2.0 * b * v_det;
    let v_c = v_conic_a / det + v_det * a;
    // Σ₂ = (JR)·Σ·(JR)ᵀ, written as a symmetric upstream gradient.
    let v_cov2 = Matrix2::new(v_a, 0.5 * v_b, 0.5 * v_b, v_c);
    let v_jr = 2.0 * v_cov2 * s.jr * s.sigma;
    let v_sigma = s.jr.transpose() * v_cov2 * s.jr;
    let v_j = v_jr * r.transpose();
    v_r += s.j.transpose() * v_jr;

    // J = [[fx/z, 0, −fx·tx/z²], [0, fy/z, −fy·ty/z²]] with tx = z·clamp(x/z).
    let (fx, fy) = (camera.fx, camera.fy);
    let p = s.p;
    let z = p.z;
    let (z2, z3) = (z * z, z * z * z);
    let mut v_p = Vector3::zeros();
    v_p.z += -fx / z2 * v_j[(0, 0)] - fy / z2 * v_j[(1, 1)]
        + 2.0 * fx * s.tx / z3 * v_j[(0, 2)]
        + 2.0 * fy * s.ty / z3 * v_j[(1, 2)];
    let v_tx = -fx / z2 * v_j[(0, 2)];
    let v_ty = -fy / z2 * v_j[(1, 2)];
    if s.public.frustum_clamped[0] {
        v_p.z += v_tx * s.tx / z;
    } else {
        v_p.x += v_tx;
    }
    if s.public.frustum_clamped[1] {
        v_p.z += v_ty * s.ty / z;
    } else {
        v_p.y += v_ty;
    }
    // m = (fx·x/z + cx, fy·y/z + cy) and the composited depth z.
    let v_m = Vector2::from(g.mean2d);
    v_p.x += v_m.x * fx / z;
    v_p.y += v_m.y * fy / z;
    v_p.z += -(v_m.x * fx * p.x + v_m.y * fy * p.y) / z2 + g.depth;
    // p = R·μ + t.
    v_mean += r.transpose() * v_p;
    v_r += v_p * mean.transpose();
    v_t += v_p;

    // Σ = M·Mᵀ, M = Rq·diag(exp(log_scale)), Rq of q/|q|.
    let v_m_mat = 2.0 * v_sigma * s.m;
    let mut v_rotation = Matrix3::zeros();
    let mut v_log_scale = Vector3::zeros();
    for col in 0..3 {
        for row in 0..3 {
            v_rotation[(row, col)] = v_m_mat[(row, col)] * s.scale[col];
            v_log_scale[col] += v_m_mat[(row, col)] * s.rotation[(row, col)] * s.scale[col];
        }
    }
    let v_quat_unit = quat_to_rotation_vjp(&s.quat_unit, &v_rotation);
    let q = s.quat_unit;
    let v_quat = (v_quat_unit - q * q.dot(&v_quat_unit)) / s.quat_norm;

    GaussianGradient {
        mean: v_mean,
        log_scale: v_log_scale,
        quat: v_quat,
        raw_opacity,
        rotation: v_r,
        translation: v_t,
    }
}
