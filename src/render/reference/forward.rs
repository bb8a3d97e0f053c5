//! The reference forward pass: steps 1–10 per Gaussian ([`project`]) and the compositing of every pixel
//! ([`render`]), and where a perturbation crosses a discontinuity ([`branches`]).

use nalgebra::{Matrix2x3, Matrix3, Vector3, Vector4};
use rayon::prelude::*;

use super::*;

pub(super) fn project_state(
    scene: &Scene64,
    index: usize,
    camera: &Camera64,
    degree: u32,
) -> Option<ProjectionState> {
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
