//! The reference backward pass: per pixel a back-to-front pass over the contributions the forward replay
//! recorded, then one vector-Jacobian product per Gaussian.

use nalgebra::{Matrix2, Matrix3, Vector2, Vector3, Vector4};
use rayon::prelude::*;

use super::*;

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
