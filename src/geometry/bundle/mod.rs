//! Bundle adjustment: Levenberg–Marquardt on reprojection errors with a Huber loss, one shared camera
//! (focal `f`, principal point `cx, cy`, radial distortion `k1` as COLMAP's SIMPLE_RADIAL, see
//! [`super::distortion`]) for all images.
//!
//! `k1` is refined only when asked, with a Gaussian prior toward 0 (`k1 / σ` enters the cost as one more
//! residual in pixel units) so that scenes with little radial information keep it near 0.
//!
//! Each step eliminates the points (3×3 blocks) with the Schur complement and solves the reduced camera
//! system densely with Cholesky; that system has up to `6·cameras + 4` unknowns, small for a few hundred
//! images.
//! Rotations are updated on the left, `R ← exp([ω]×) R`, translations additively. The Huber loss enters
//! through iteratively reweighted least squares (weight `min(1, δ/|r|)` per observation). The gauge is
//! left to the damping and to any cameras held constant.

use nalgebra::{DMatrix, DVector, Matrix2x3, Matrix3, SMatrix, Vector2, Vector3};
use rayon::prelude::*;

use super::distortion::project_distorted;
use super::rotation::{exp_so3, skew};

/// One image measurement of a point, in pixels (centre of pixel (0,0) at (0.5, 0.5)).
#[derive(Clone, Copy, Debug)]
pub struct Observation {
    pub camera: usize,
    pub point: usize,
    pub pixel: [f64; 2],
}

/// The unknowns and data of a bundle adjustment.
#[derive(Clone, Debug)]
pub struct BundleProblem {
    /// World-to-camera rotations.
    pub rotations: Vec<Matrix3<f64>>,
    /// World-to-camera translations.
    pub translations: Vec<Vector3<f64>>,
    /// Shared `[f, cx, cy]` in pixels.
    pub intrinsics: [f64; 3],
    /// Shared radial distortion (SIMPLE_RADIAL `k1`, normalised coordinates); 0 for a pinhole.
    pub k1: f64,
    pub points: Vec<Vector3<f64>>,
    pub observations: Vec<Observation>,
}

/// What bundle adjustment may change and how.
#[derive(Clone, Debug)]
pub struct BundleOptions {
    pub max_iterations: usize,
    /// Huber threshold δ in pixels.
    pub huber_threshold: f64,
    pub refine_focal: bool,
    pub refine_principal_point: bool,
    /// Refine the shared radial distortion `k1`.
    pub refine_k1: bool,
    /// Standard deviation σ of the prior `k1 ~ N(0, σ²)` when `k1` is refined (its cost `½ (k1/σ)²` is
    /// in the units of squared pixels of the reprojection terms); infinite or non-positive for none.
    pub k1_prior_sigma: f64,
    pub refine_points: bool,
    /// Cameras held constant (e.g. one to fix the gauge); empty means none.
    pub constant_cameras: Vec<bool>,
    /// Stop when the relative decrease of the cost is below this.
    pub function_tolerance: f64,
}

/// Default σ of the prior on `k1`: weak (one k1 step of 0.01 costs as much as a 0.5 px residual), enough to
/// keep `k1` defined when the data say nothing about it.
pub const DEFAULT_K1_PRIOR_SIGMA: f64 = 0.02;

impl BundleOptions {
    /// The weight `1/σ²` of the prior on `k1` (0 when `k1` is not refined or there is no prior).
    fn k1_prior_weight(&self) -> f64 {
        let s = self.k1_prior_sigma;
        if self.refine_k1 && s.is_finite() && s > 0.0 {
            1.0 / (s * s)
        } else {
            0.0
        }
    }
}

impl Default for BundleOptions {
    fn default() -> Self {
        BundleOptions {
            max_iterations: 30,
            huber_threshold: 2.0,
            refine_focal: true,
            refine_principal_point: false,
            refine_k1: false,
            k1_prior_sigma: DEFAULT_K1_PRIOR_SIGMA,
            refine_points: true,
            constant_cameras: Vec::new(),
            function_tolerance: 1e-6,
        }
    }
}

/// How a bundle adjustment went.
#[derive(Clone, Debug)]
pub struct BundleReport {
    pub initial_cost: f64,
    pub final_cost: f64,
    pub iterations: usize,
    /// Root mean square reprojection error in pixels over observations in front of their camera, at the end.
    pub rms_error: f64,
}

/// Pixel projection of `point` by a pinhole camera; `None` when it is not in front of the camera.
pub fn project(
    rotation: &Matrix3<f64>,
    translation: &Vector3<f64>,
    [f, cx, cy]: [f64; 3],
    point: &Vector3<f64>,
) -> Option<[f64; 2]> {
    let p = rotation * point + translation;
    (p.z > 1e-9).then(|| [f * p.x / p.z + cx, f * p.y / p.z + cy])
}

fn huber(s: f64, delta: f64) -> f64 {
    if s <= delta {
        0.5 * s * s
    } else {
        delta * (s - 0.5 * delta)
    }
}

/// Cost of an observation behind its camera: as if it were far off, so steps that push points behind
/// cameras are rejected.
const BEHIND_CAMERA_RESIDUAL: f64 = 1e3;

impl BundleProblem {
    /// Total Huber cost (reprojection terms only).
    pub fn cost(&self, delta: f64) -> f64 {
        self.observations
            .par_iter()
            .map(|o| {
                let s = self
                    .residual(o)
                    .map_or(BEHIND_CAMERA_RESIDUAL * delta, |r| r.norm());
                huber(s, delta)
            })
            .sum()
    }

    /// The cost that [`bundle_adjust`] minimises: [`Self::cost`] plus the prior on `k1`.
    fn objective(&self, options: &BundleOptions) -> f64 {
        self.cost(options.huber_threshold) + 0.5 * options.k1_prior_weight() * self.k1 * self.k1
    }

    /// Reprojection residual (projected − observed) of one observation.
    pub fn residual(&self, o: &Observation) -> Option<Vector2<f64>> {
        let [u, v] = project_distorted(
            &self.rotations[o.camera],
            &self.translations[o.camera],
            self.intrinsics,
            self.k1,
            &self.points[o.point],
        )?;
        Some(Vector2::new(u - o.pixel[0], v - o.pixel[1]))
    }

    /// Root mean square reprojection error (pixels) over observations in front of their camera.
    pub fn rms_error(&self) -> f64 {
        let (sum, n) = self
            .observations
            .iter()
            .filter_map(|o| self.residual(o))
            .fold((0.0, 0usize), |(s, n), r| (s + r.norm_squared(), n + 1));
        if n == 0 { 0.0 } else { (sum / n as f64).sqrt() }
    }
}

/// Camera-side Jacobian columns of one observation: ω (3), t (3), f, cx, cy, k1.
const CAMERA_SIDE: usize = 10;

/// Linearisation of one observation.
struct Linearized {
    residual: Vector2<f64>,
    /// Columns: ω (3), t (3), f, cx, cy, k1.
    camera_side: SMatrix<f64, 2, CAMERA_SIDE>,
    point: Matrix2x3<f64>,
    weight: f64,
}

fn linearize(problem: &BundleProblem, o: &Observation, delta: f64) -> Option<Linearized> {
    let rotation = &problem.rotations[o.camera];
    let rx = rotation * problem.points[o.point];
    let p = rx + problem.translations[o.camera];
    if p.z <= 1e-9 {
        return None;
    }
    let [f, cx, cy] = problem.intrinsics;
    let k1 = problem.k1;
    let (x, y, iz) = (p.x / p.z, p.y / p.z, 1.0 / p.z);
    let r2 = x * x + y * y;
    let d = 1.0 + k1 * r2;
    let residual = Vector2::new(f * x * d + cx - o.pixel[0], f * y * d + cy - o.pixel[1]);
    // ∂pixel/∂(x, y) = f [[d + 2 k1 x², 2 k1 x y], [2 k1 x y, d + 2 k1 y²]]; ∂(x, y)/∂p as for a pinhole.
    let (a, b, c) = (
        f * (d + 2.0 * k1 * x * x),
        f * 2.0 * k1 * x * y,
        f * (d + 2.0 * k1 * y * y),
    );
    let d_proj = Matrix2x3::new(
        a * iz,
        b * iz,
        -(a * x + b * y) * iz,
        b * iz,
        c * iz,
        -(b * x + c * y) * iz,
    );
    let d_omega = d_proj * (-skew(&rx));
    let mut camera_side = SMatrix::<f64, 2, CAMERA_SIDE>::zeros();
    camera_side.fixed_view_mut::<2, 3>(0, 0).copy_from(&d_omega);
    camera_side.fixed_view_mut::<2, 3>(0, 3).copy_from(&d_proj);
    camera_side[(0, 6)] = x * d;
    camera_side[(1, 6)] = y * d;
    camera_side[(0, 7)] = 1.0;
    camera_side[(1, 8)] = 1.0;
    camera_side[(0, 9)] = f * x * r2;
    camera_side[(1, 9)] = f * y * r2;
    let s = residual.norm();
    let weight = if s <= delta { 1.0 } else { delta / s };
    Some(Linearized {
        residual,
        camera_side,
        point: d_proj * rotation,
        weight,
    })
}

/// Column layout of the reduced camera system.
struct Layout {
    /// Offset of each camera's 6 unknowns, or `None` when it is constant or unobserved.
    camera: Vec<Option<usize>>,
    /// Offsets of f, cx, cy, k1 when refined.
    intrinsics: [Option<usize>; 4],
    size: usize,
}

impl Layout {
    fn new(problem: &BundleProblem, options: &BundleOptions) -> Layout {
        let mut observed = vec![false; problem.rotations.len()];
        for o in &problem.observations {
            observed[o.camera] = true;
        }
        let mut size = 0;
        let camera = (0..problem.rotations.len())
            .map(|c| {
                let constant = options.constant_cameras.get(c).copied().unwrap_or(false);
                (observed[c] && !constant).then(|| {
                    size += 6;
                    size - 6
                })
            })
            .collect();
        let mut next = |on: bool| {
            on.then(|| {
                size += 1;
                size - 1
            })
        };
        let intrinsics = [
            next(options.refine_focal),
            next(options.refine_principal_point),
            next(options.refine_principal_point),
            next(options.refine_k1),
        ];
        Layout {
            camera,
            intrinsics,
            size,
        }
    }

    /// The reduced-system index of each camera-side Jacobian column of an observation.
    fn columns(&self, camera: usize) -> [Option<usize>; CAMERA_SIDE] {
        let mut cols = [None; CAMERA_SIDE];
        if let Some(offset) = self.camera[camera] {
            for (k, col) in cols.iter_mut().take(6).enumerate() {
                *col = Some(offset + k);
            }
        }
        cols[6..CAMERA_SIDE].copy_from_slice(&self.intrinsics);
        cols
    }
}

/// A point's index, damped inverse block and right-hand side, for back-substitution.
type PointSolve = (usize, Matrix3<f64>, Vector3<f64>);

/// The damped reduced system for one LM step, accumulated over a set of points.
struct Reduced {
    matrix: DMatrix<f64>,
    rhs: DVector<f64>,
    /// Diagonal of the undamped camera block U, for Marquardt damping.
    diagonal: DVector<f64>,
}

/// Runs Levenberg–Marquardt until convergence or `max_iterations`, updating `problem` in place.
pub fn bundle_adjust(problem: &mut BundleProblem, options: &BundleOptions) -> BundleReport {
    let delta = options.huber_threshold;
    let initial_cost = problem.objective(options);
    let layout = Layout::new(problem, options);
    let mut by_point: Vec<Vec<usize>> = vec![Vec::new(); problem.points.len()];
    for (k, o) in problem.observations.iter().enumerate() {
        by_point[o.point].push(k);
    }
    let mut cost = initial_cost;
    let mut lambda = 1e-4;
    let mut iterations = 0;
    while iterations < options.max_iterations && (layout.size > 0 || options.refine_points) {
        iterations += 1;
        let lin: Vec<Option<Linearized>> = problem
            .observations
            .par_iter()
            .map(|o| linearize(problem, o, delta))
            .collect();
        let mut accepted = false;
        for _attempt in 0..8 {
            let Some((step_cameras, step_points)) =
                solve_step(problem, options, &layout, &lin, &by_point, lambda)
            else {
                lambda *= 10.0;
                continue;
            };
            let mut candidate = problem.clone();
            apply_step(&mut candidate, &layout, &step_cameras, &step_points);
            let new_cost = candidate.objective(options);
            if new_cost < cost {
                let relative = (cost - new_cost) / cost.max(1e-300);
                *problem = candidate;
                cost = new_cost;
                lambda = (lambda / 3.0).max(1e-9);
                accepted = true;
                if relative < options.function_tolerance {
                    return BundleReport {
                        initial_cost,
                        final_cost: cost,
                        iterations,
                        rms_error: problem.rms_error(),
                    };
                }
                break;
            }
            lambda *= 4.0;
        }
        if !accepted {
            break;
        }
    }
    BundleReport {
        initial_cost,
        final_cost: cost,
        iterations,
        rms_error: problem.rms_error(),
    }
}

fn solve_step(
    problem: &BundleProblem,
    options: &BundleOptions,
    layout: &Layout,
    lin: &[Option<Linearized>],
    by_point: &[Vec<usize>],
    lambda: f64,
) -> Option<(DVector<f64>, Vec<Vector3<f64>>)> {
    let size = layout.size;
    let chunk = by_point
        .len()
        .div_ceil(rayon::current_num_threads().max(1) * 2)
        .max(1);
    let point_ids: Vec<usize> = (0..by_point.len()).collect();
    // Per point: the damped inverse of its 3×3 block and its right-hand side, for back-substitution.
    let mut point_solves: Vec<(Matrix3<f64>, Vector3<f64>)> =
        vec![(Matrix3::zeros(), Vector3::zeros()); by_point.len()];
    let parts: Vec<(Reduced, Vec<PointSolve>)> = point_ids
        .par_chunks(chunk)
        .map(|ids| {
            let mut reduced = Reduced {
                matrix: DMatrix::zeros(size, size),
                rhs: DVector::zeros(size),
                diagonal: DVector::zeros(size),
            };
            let mut solves = Vec::new();
            for &p in ids {
                let obs: Vec<(usize, &Linearized)> = by_point[p]
                    .iter()
                    .filter_map(|&k| lin[k].as_ref().map(|l| (k, l)))
                    .collect();
                // Camera-side normal equations of every observation.
                for (k, l) in &obs {
                    let cols = layout.columns(problem.observations[*k].camera);
                    let jtj = l.camera_side.transpose() * l.camera_side * l.weight;
                    let jtr = l.camera_side.transpose() * l.residual * l.weight;
                    for a in 0..CAMERA_SIDE {
                        let Some(ia) = cols[a] else { continue };
                        reduced.rhs[ia] -= jtr[a];
                        reduced.diagonal[ia] += jtj[(a, a)];
                        for b in 0..CAMERA_SIDE {
                            if let Some(ib) = cols[b] {
                                reduced.matrix[(ia, ib)] += jtj[(a, b)];
                            }
                        }
                    }
                }
                if !options.refine_points || obs.is_empty() {
                    continue;
                }
                let mut v = Matrix3::zeros();
                let mut gp = Vector3::zeros();
                for (_, l) in &obs {
                    v += l.point.transpose() * l.point * l.weight;
                    gp -= l.point.transpose() * l.residual * l.weight;
                }
                for d in 0..3 {
                    v[(d, d)] += lambda * v[(d, d)] + 1e-12;
                }
                let Some(v_inv) = v.try_inverse() else { continue };
                // W_a = J_cᵀ w J_p; subtract W_a V⁻¹ W_bᵀ and W_a V⁻¹ g_p.
                let ws: Vec<(SMatrix<f64, CAMERA_SIDE, 3>, [Option<usize>; CAMERA_SIDE])> = obs
                    .iter()
                    .map(|(k, l)| {
                        (
                            l.camera_side.transpose() * l.point * l.weight,
                            layout.columns(problem.observations[*k].camera),
                        )
                    })
                    .collect();
                let v_inv_g = v_inv * gp;
                for (wa, cols_a) in &ws {
                    let ta = wa * v_inv;
                    let ra = wa * v_inv_g;
                    for a in 0..CAMERA_SIDE {
                        if let Some(ia) = cols_a[a] {
                            reduced.rhs[ia] -= ra[a];
                        }
                    }
                    for (wb, cols_b) in &ws {
                        let block = ta * wb.transpose();
                        for a in 0..CAMERA_SIDE {
                            let Some(ia) = cols_a[a] else { continue };
                            for b in 0..CAMERA_SIDE {
                                if let Some(ib) = cols_b[b] {
                                    reduced.matrix[(ia, ib)] -= block[(a, b)];
                                }
                            }
                        }
                    }
                }
                solves.push((p, v_inv, gp));
            }
            (reduced, solves)
        })
        .collect();
    let mut matrix = DMatrix::<f64>::zeros(size, size);
    let mut rhs = DVector::<f64>::zeros(size);
    let mut diagonal = DVector::<f64>::zeros(size);
    for (reduced, solves) in parts {
        matrix += reduced.matrix;
        rhs += reduced.rhs;
        diagonal += reduced.diagonal;
        for (p, v_inv, gp) in solves {
            point_solves[p] = (v_inv, gp);
        }
    }
    // The prior on k1: ½ w k1² adds w to its diagonal and −w k1 to the right-hand side.
    if let Some(i) = layout.intrinsics[3] {
        let w = options.k1_prior_weight();
        matrix[(i, i)] += w;
        diagonal[i] += w;
        rhs[i] -= w * problem.k1;
    }
    // Marquardt damping of the camera side. The Schur complement was formed from the undamped camera
    // blocks, so damping its diagonal equals damping U before elimination.
    for d in 0..size {
        matrix[(d, d)] += lambda * diagonal[d] + 1e-12;
    }
    let step_cameras = if size > 0 {
        matrix.cholesky()?.solve(&rhs)
    } else {
        DVector::zeros(0)
    };
    if step_cameras.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let mut step_points = vec![Vector3::zeros(); problem.points.len()];
    if options.refine_points {
        for (p, obs) in by_point.iter().enumerate() {
            let (v_inv, gp) = point_solves[p];
            if v_inv == Matrix3::zeros() {
                continue;
            }
            let mut r = gp;
            for &k in obs {
                let Some(l) = lin[k].as_ref() else { continue };
                let cols = layout.columns(problem.observations[k].camera);
                let w = l.camera_side.transpose() * l.point * l.weight;
                for (a, col) in cols.iter().enumerate() {
                    if let Some(ia) = col {
                        r -= w.row(a).transpose() * step_cameras[*ia];
                    }
                }
            }
            step_points[p] = v_inv * r;
        }
    }
    Some((step_cameras, step_points))
}

fn apply_step(
    problem: &mut BundleProblem,
    layout: &Layout,
    step_cameras: &DVector<f64>,
    step_points: &[Vector3<f64>],
) {
    for (c, offset) in layout.camera.iter().enumerate() {
        if let Some(o) = offset {
            let omega = Vector3::new(step_cameras[*o], step_cameras[o + 1], step_cameras[o + 2]);
            problem.rotations[c] = exp_so3(&omega) * problem.rotations[c];
            problem.translations[c] +=
                Vector3::new(step_cameras[o + 3], step_cameras[o + 4], step_cameras[o + 5]);
        }
    }
    let [f, cx, cy, k1] = layout.intrinsics;
    if let Some(i) = f {
        problem.intrinsics[0] += step_cameras[i];
    }
    if let Some(i) = cx {
        problem.intrinsics[1] += step_cameras[i];
    }
    if let Some(i) = cy {
        problem.intrinsics[2] += step_cameras[i];
    }
    if let Some(i) = k1 {
        problem.k1 += step_cameras[i];
    }
    for (p, step) in problem.points.iter_mut().zip(step_points) {
        *p += step;
    }
}

#[cfg(test)]
mod tests;
