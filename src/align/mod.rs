//! Global alignment, VGGT-X stage 2 (`utils/opt.py`, with its constants):
//! refines every camera's rotation and translation and one shared focal length and principal point so that
//! matches lie on each other's epipolar lines.
//!
//! - Pairs: every `i < j` whose relative rotation is under 30°.
//! - Error: the symmetric epipolar distance in pixels, `d = √(a²·(1/(l₀²+l₁²+ε) + 1/(l'₀²+l'₁²+ε)) + ε)` with
//!   `a = x_jᵀ F x_i`, `l = F x_i`, `l' = Fᵀ x_j`, ε = 1e-8, and `F = K⁻ᵀ [t]× R K⁻¹` of the relative pose.
//! - Weights, computed once from the initial cameras: a 100-bin histogram over [0, 20) px (constants for a
//!   518 px long side, scaled to the working resolution); a match gets the fraction of matches in its
//!   bin, 0 at 20 px or more; then normalised to mean 1 ([`match_weights`]) and square-rooted.
//! - Loss: VGGT-X takes the mean of `w·d` over a zero-padded (pairs × max matches) array with `w` divided by
//!   its mean over that array; the padding cancels, so the loss is exactly `Σ w·d / Σ w` over real matches.
//! - Adam with betas (0.9, 0.9), no weight decay, full batch; learning rate 1e-2 when the initial median
//!   error is above 7.5 px, 5e-4 below 2.5 px, else 1e-3 (thresholds scaled like the histogram),
//!   cosine-decayed to a tenth over 300 iterations.
//! - Parameters: per image a quaternion (normalised before use) and a translation; one log focal length
//!   (clamped to [0.25, 10] × the image diagonal) and one principal point as a fraction of the image size.
//!
//! Gradients are analytic (checked against finite differences in the tests).

use nalgebra::{Matrix3, Quaternion, Rotation3, UnitQuaternion, Vector3, Vector4};
use rayon::prelude::*;

use crate::geometry::Pose;
use crate::geometry::rotation::{rotation_angle, skew};

/// Long side of the VGGT input (px) at which the VGGT-X constants are defined.
pub const REFERENCE_LONG_SIDE: f64 = 518.0;
/// Histogram range and bin count at the reference resolution.
pub const HISTOGRAM_RANGE_PX: f64 = 20.0;
pub const HISTOGRAM_BINS: usize = 100;
const EPSILON: f64 = 1e-8;

/// Whether the global alignment refines the initial cameras: `--align on|off` of `nvs poses` and
/// `nvs train`.
#[derive(
    clap::ValueEnum, Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum AlignMode {
    #[default]
    On,
    Off,
}

impl AlignMode {
    pub fn is_on(self) -> bool {
        self == AlignMode::On
    }
}

/// Matches of one image pair in pixels of the working resolution.
#[derive(Clone, Debug)]
pub struct PixelMatches {
    pub i: usize,
    pub j: usize,
    pub points_i: Vec<[f64; 2]>,
    pub points_j: Vec<[f64; 2]>,
}

/// Settings of [`global_alignment`].
#[derive(Clone, Debug)]
pub struct AlignOptions {
    pub iterations: usize,
    /// Only pairs whose relative rotation is below this (degrees) are used.
    pub max_pair_rotation_deg: f64,
    pub betas: (f64, f64),
    /// Translations are divided by this before optimisation (and multiplied back after), so that the
    /// learning rates act at VGGT's unit scene scale; e.g. the median depth of the scene points.
    pub scene_scale: f64,
}

impl Default for AlignOptions {
    fn default() -> Self {
        AlignOptions {
            iterations: 300,
            max_pair_rotation_deg: 30.0,
            betas: (0.9, 0.9),
            scene_scale: 1.0,
        }
    }
}

/// Shared pinhole intrinsics `[f, cx, cy]` and the image size they belong to.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SharedIntrinsics {
    pub focal: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: u32,
    pub height: u32,
}

/// What [`global_alignment`] returns.
#[derive(Clone, Debug)]
pub struct AlignResult {
    pub poses: Vec<Pose>,
    pub intrinsics: SharedIntrinsics,
    pub pairs_used: usize,
    pub matches_used: usize,
    pub initial_median_error: f64,
    pub final_median_error: f64,
    pub base_learning_rate: f64,
    /// Loss (the weighted mean epipolar error, px) at each iteration before its step.
    pub losses: Vec<f64>,
    /// The loss at the aligned cameras.
    pub final_loss: f64,
    /// Per pair of the input matches, per match: its histogram weight (see [`MatchWeights`]).
    pub match_weights: Vec<Vec<f64>>,
}

impl AlignResult {
    /// Whether the aligned cameras are worth keeping: the objective is a histogram-weighted mean, which
    /// can fall while the bulk of the matches fits worse; the median says which (docs/benchmarks.md).
    pub fn lowered_median_error(&self) -> bool {
        self.final_median_error < self.initial_median_error
    }
}

/// The histogram weights of every match at the initial cameras, before the square root: mean 1 over
/// the matches of the pairs under the rotation limit; 0 for errors at or beyond the histogram's range and
/// for the matches of other pairs. VGGT-X starts the Gaussians from the matches whose weight is above 0.1.
#[derive(Clone, Debug)]
pub struct MatchWeights {
    /// Per pair of the input matches, per match.
    pub weights: Vec<Vec<f64>>,
    /// Indices of the pairs under the rotation limit with matches.
    pub used_pairs: Vec<usize>,
    /// Initial error of every match of the used pairs, pair by pair.
    pub errors: Vec<Vec<f64>>,
}

/// [`MatchWeights`] of `matches` at `poses` (the errors do not depend on the translations' unit).
pub fn match_weights(
    poses: &[Pose],
    intrinsics: SharedIntrinsics,
    matches: &[PixelMatches],
    max_pair_rotation_deg: f64,
) -> MatchWeights {
    let n = poses.len();
    let allowed: std::collections::HashSet<(usize, usize)> =
        pairs_under_rotation(poses, max_pair_rotation_deg)
            .into_iter()
            .collect();
    let used_pairs: Vec<usize> = (0..matches.len())
        .filter(|&k| {
            let p = &matches[k];
            let key = (p.i.min(p.j), p.i.max(p.j));
            p.i < n && p.j < n && allowed.contains(&key) && !p.points_i.is_empty()
        })
        .collect();
    let used: Vec<&PixelMatches> = used_pairs.iter().map(|&k| &matches[k]).collect();
    let errors = all_errors(&used, poses, intrinsics.focal, intrinsics.cx, intrinsics.cy);
    let flat_errors: Vec<f64> = errors.iter().flatten().copied().collect();
    let scale = f64::from(intrinsics.width.max(intrinsics.height)) / REFERENCE_LONG_SIDE;
    let flat = histogram_weights(&flat_errors, scale);
    let mut weights: Vec<Vec<f64>> = matches.iter().map(|m| vec![0.0; m.points_i.len()]).collect();
    let mut offset = 0;
    for (&k, e) in used_pairs.iter().zip(&errors) {
        weights[k] = flat[offset..offset + e.len()].to_vec();
        offset += e.len();
    }
    MatchWeights {
        weights,
        used_pairs,
        errors,
    }
}

/// Pairs `i < j` whose relative rotation is under `max_deg`.
pub fn pairs_under_rotation(poses: &[Pose], max_deg: f64) -> Vec<(usize, usize)> {
    let mut pairs = Vec::new();
    for i in 0..poses.len() {
        for j in i + 1..poses.len() {
            if rotation_angle(&poses[i].rotation, &poses[j].rotation).to_degrees() < max_deg {
                pairs.push((i, j));
            }
        }
    }
    pairs
}

/// `K⁻¹` of a shared pinhole.
fn inverse_intrinsics(f: f64, cx: f64, cy: f64) -> Matrix3<f64> {
    Matrix3::new(1.0 / f, 0.0, -cx / f, 0.0, 1.0 / f, -cy / f, 0.0, 0.0, 1.0)
}

/// The fundamental matrix of `x_j = R x_i + t` with shared intrinsics (`x_jᵀ F x_i = 0` in pixels).
pub fn fundamental(pose_i: &Pose, pose_j: &Pose, f: f64, cx: f64, cy: f64) -> Matrix3<f64> {
    let r = pose_j.rotation * pose_i.rotation.transpose();
    let t = pose_j.translation - r * pose_i.translation;
    let b = inverse_intrinsics(f, cx, cy);
    b.transpose() * skew(&t) * r * b
}

/// Symmetric epipolar distance (kornia `symmetrical_epipolar_distance`, not squared) and its gradient
/// with respect to `F`.
pub fn symmetric_epipolar_distance(fm: &Matrix3<f64>, xi: &[f64; 2], xj: &[f64; 2]) -> (f64, Matrix3<f64>) {
    let pi = Vector3::new(xi[0], xi[1], 1.0);
    let pj = Vector3::new(xj[0], xj[1], 1.0);
    let l = fm * pi;
    let lp = fm.transpose() * pj;
    let a = pj.dot(&l);
    let inv_a = 1.0 / (l.x * l.x + l.y * l.y + EPSILON);
    let inv_b = 1.0 / (lp.x * lp.x + lp.y * lp.y + EPSILON);
    let d = (a * a * (inv_a + inv_b) + EPSILON).sqrt();
    // ∂d/∂F = [2a(A+B) x_j x_iᵀ − a²A² ∂n₁/∂F − a²B² ∂n₂/∂F] / (2d).
    let mut grad = pj * pi.transpose() * (2.0 * a * (inv_a + inv_b));
    let ca = a * a * inv_a * inv_a;
    let cb = a * a * inv_b * inv_b;
    for c in 0..3 {
        grad[(0, c)] -= ca * 2.0 * l.x * pi[c];
        grad[(1, c)] -= ca * 2.0 * l.y * pi[c];
    }
    for r in 0..3 {
        grad[(r, 0)] -= cb * 2.0 * lp.x * pj[r];
        grad[(r, 1)] -= cb * 2.0 * lp.y * pj[r];
    }
    (d, grad / (2.0 * d))
}

/// Histogram weights of the initial errors: fraction of matches in the error's bin (0 at or beyond the
/// range), normalised to mean 1 (the optimiser takes their square roots). `scale` is the working long
/// side over 518.
/// All-zero weights (every error beyond the range) are returned as zeros.
pub fn histogram_weights(errors: &[f64], scale: f64) -> Vec<f64> {
    let range = HISTOGRAM_RANGE_PX * scale;
    let width = range / HISTOGRAM_BINS as f64;
    let bin_of = |e: f64| (e >= 0.0 && e < range).then(|| ((e / width) as usize).min(HISTOGRAM_BINS - 1));
    let mut counts = [0usize; HISTOGRAM_BINS];
    for &e in errors {
        if let Some(b) = bin_of(e) {
            counts[b] += 1;
        }
    }
    let n = errors.len().max(1) as f64;
    let raw: Vec<f64> = errors
        .iter()
        .map(|&e| bin_of(e).map_or(0.0, |b| counts[b] as f64 / n))
        .collect();
    let mean = raw.iter().sum::<f64>() / n;
    if mean <= 0.0 {
        return vec![0.0; errors.len()];
    }
    raw.iter().map(|w| w / mean).collect()
}

/// VGGT-X's base learning rate from the median initial error (pixels at the working resolution).
pub fn base_learning_rate(median_error: f64, scale: f64) -> f64 {
    if median_error > 7.5 * scale {
        1e-2
    } else if median_error < 2.5 * scale {
        5e-4
    } else {
        1e-3
    }
}

/// Cosine decay from `base` to `base / 10` over `total` iterations.
pub fn cosine_learning_rate(base: f64, iteration: usize, total: usize) -> f64 {
    let end = base / 10.0;
    let progress = iteration as f64 / total.max(1) as f64;
    end + (base - end) * (1.0 + (std::f64::consts::PI * progress).cos()) / 2.0
}

/// The unknowns in the optimiser's parametrisation.
#[derive(Clone, Debug)]
pub(crate) struct Params {
    /// Per image: quaternion (x, y, z, w), not necessarily unit.
    pub quaternions: Vec<Vector4<f64>>,
    pub translations: Vec<Vector3<f64>>,
    pub log_focal: f64,
    /// Principal point as a fraction of (width, height).
    pub principal: [f64; 2],
}

fn quaternion_of(r: &Matrix3<f64>) -> Vector4<f64> {
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(r));
    Vector4::new(q.i, q.j, q.k, q.w)
}

/// Rotation of a quaternion (x, y, z, w) after normalisation, and the derivatives of R with respect to
/// the normalised components.
fn rotation_and_derivatives(q: &Vector4<f64>) -> (Matrix3<f64>, [Matrix3<f64>; 4]) {
    let u = q / q.norm();
    let (x, y, z, w) = (u.x, u.y, u.z, u.w);
    let r = Matrix3::new(
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y - z * w),
        2.0 * (x * z + y * w),
        2.0 * (x * y + z * w),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z - x * w),
        2.0 * (x * z - y * w),
        2.0 * (y * z + x * w),
        1.0 - 2.0 * (x * x + y * y),
    );
    let dx = Matrix3::new(
        0.0,
        2.0 * y,
        2.0 * z,
        2.0 * y,
        -4.0 * x,
        -2.0 * w,
        2.0 * z,
        2.0 * w,
        -4.0 * x,
    );
    let dy = Matrix3::new(
        -4.0 * y,
        2.0 * x,
        2.0 * w,
        2.0 * x,
        0.0,
        2.0 * z,
        -2.0 * w,
        2.0 * z,
        -4.0 * y,
    );
    let dz = Matrix3::new(
        -4.0 * z,
        -2.0 * w,
        2.0 * x,
        2.0 * w,
        -4.0 * z,
        2.0 * y,
        2.0 * x,
        2.0 * y,
        0.0,
    );
    let dw = Matrix3::new(
        0.0,
        -2.0 * z,
        2.0 * y,
        2.0 * z,
        0.0,
        -2.0 * x,
        -2.0 * y,
        2.0 * x,
        0.0,
    );
    (r, [dx, dy, dz, dw])
}

/// The problem data that stay fixed during the optimisation.
pub(crate) struct Problem<'a> {
    pub pairs: Vec<&'a PixelMatches>,
    /// Per pair, per match: its weight (√ of the normalised histogram weight).
    pub weights: Vec<Vec<f64>>,
    pub weight_sum: f64,
    pub width: f64,
    pub height: f64,
    pub diagonal: f64,
}

/// Gradient of the loss with respect to every parameter.
#[derive(Clone, Debug)]
pub(crate) struct Gradient {
    pub quaternions: Vec<Vector4<f64>>,
    pub translations: Vec<Vector3<f64>>,
    pub log_focal: f64,
    pub principal: [f64; 2],
}

impl Problem<'_> {
    fn focal(&self, params: &Params) -> (f64, bool) {
        let f = params.log_focal.exp();
        let (lo, hi) = (0.25 * self.diagonal, 10.0 * self.diagonal);
        if f < lo {
            (lo, false)
        } else if f > hi {
            (hi, false)
        } else {
            (f, true)
        }
    }

    /// Loss `Σ w·d / Σ w` and its gradient.
    pub fn loss_and_gradient(&self, params: &Params) -> (f64, Gradient) {
        let n = params.quaternions.len();
        let (f, focal_free) = self.focal(params);
        let cx = params.principal[0] * self.width;
        let cy = params.principal[1] * self.height;
        let b = inverse_intrinsics(f, cx, cy);
        let rotations: Vec<(Matrix3<f64>, [Matrix3<f64>; 4])> =
            params.quaternions.iter().map(rotation_and_derivatives).collect();
        // Per pair: loss contribution, dL/dR_i, dL/dR_j, dL/dt_i, dL/dt_j, dL/dB.
        type PairGrad = (
            f64,
            Matrix3<f64>,
            Matrix3<f64>,
            Vector3<f64>,
            Vector3<f64>,
            Matrix3<f64>,
        );
        let per_pair: Vec<PairGrad> = self
            .pairs
            .par_iter()
            .zip(&self.weights)
            .map(|(pair, weights)| {
                let (ri, rj) = (rotations[pair.i].0, rotations[pair.j].0);
                let (ti, tj) = (params.translations[pair.i], params.translations[pair.j]);
                let r = rj * ri.transpose();
                let t = tj - r * ti;
                let e = skew(&t) * r;
                let fm = b.transpose() * e * b;
                let mut loss = 0.0;
                let mut g_f = Matrix3::zeros();
                for ((xi, xj), &w) in pair.points_i.iter().zip(&pair.points_j).zip(weights) {
                    if w == 0.0 {
                        continue;
                    }
                    let (d, g) = symmetric_epipolar_distance(&fm, xi, xj);
                    loss += w * d;
                    g_f += g * w;
                }
                let scale = 1.0 / self.weight_sum;
                loss *= scale;
                g_f *= scale;
                // F = Bᵀ E B.
                let g_e = b * g_f * b.transpose();
                let g_b = e.transpose() * b * g_f + e * b * g_f.transpose();
                // E = [t]× R.
                let s = g_e * r.transpose();
                let g_t = Vector3::new(
                    s[(2, 1)] - s[(1, 2)],
                    s[(0, 2)] - s[(2, 0)],
                    s[(1, 0)] - s[(0, 1)],
                );
                let mut g_r = skew(&t).transpose() * g_e;
                // t = t_j − R t_i.
                g_r -= g_t * ti.transpose();
                let g_tj = g_t;
                let g_ti = -(r.transpose() * g_t);
                // R = R_j R_iᵀ.
                let g_rj = g_r * ri;
                let g_ri = g_r.transpose() * rj;
                (loss, g_ri, g_rj, g_ti, g_tj, g_b)
            })
            .collect();
        let mut grad_r = vec![Matrix3::zeros(); n];
        let mut grad = Gradient {
            quaternions: vec![Vector4::zeros(); n],
            translations: vec![Vector3::zeros(); n],
            log_focal: 0.0,
            principal: [0.0; 2],
        };
        let mut loss = 0.0;
        let mut g_b = Matrix3::zeros();
        for (pair, (l, gri, grj, gti, gtj, gb)) in self.pairs.iter().zip(per_pair) {
            loss += l;
            grad_r[pair.i] += gri;
            grad_r[pair.j] += grj;
            grad.translations[pair.i] += gti;
            grad.translations[pair.j] += gtj;
            g_b += gb;
        }
        for k in 0..n {
            let (_, derivatives) = &rotations[k];
            let q = params.quaternions[k];
            let norm = q.norm();
            let u = q / norm;
            let g_unit = Vector4::from_fn(|c, _| grad_r[k].component_mul(&derivatives[c]).sum());
            grad.quaternions[k] = (g_unit - u * u.dot(&g_unit)) / norm;
        }
        // B = K⁻¹(f, cx, cy).
        let df = -g_b[(0, 0)] / (f * f) - g_b[(1, 1)] / (f * f)
            + g_b[(0, 2)] * cx / (f * f)
            + g_b[(1, 2)] * cy / (f * f);
        grad.log_focal = if focal_free { df * f } else { 0.0 };
        grad.principal = [-g_b[(0, 2)] / f * self.width, -g_b[(1, 2)] / f * self.height];
        (loss, grad)
    }
}

/// Symmetric epipolar errors of every match at the given cameras.
fn all_errors(pairs: &[&PixelMatches], poses: &[Pose], f: f64, cx: f64, cy: f64) -> Vec<Vec<f64>> {
    pairs
        .par_iter()
        .map(|p| {
            let fm = fundamental(&poses[p.i], &poses[p.j], f, cx, cy);
            p.points_i
                .iter()
                .zip(&p.points_j)
                .map(|(a, b)| symmetric_epipolar_distance(&fm, a, b).0)
                .collect()
        })
        .collect()
}

fn median(mut values: Vec<f64>) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

/// Adam state for a flat parameter vector.
struct Adam {
    m: Vec<f64>,
    v: Vec<f64>,
    betas: (f64, f64),
    step: i32,
}

impl Adam {
    fn update(&mut self, params: &mut [f64], grad: &[f64], lr: f64) {
        self.step += 1;
        let (b1, b2) = self.betas;
        let c1 = 1.0 - b1.powi(self.step);
        let c2 = 1.0 - b2.powi(self.step);
        for k in 0..params.len() {
            self.m[k] = b1 * self.m[k] + (1.0 - b1) * grad[k];
            self.v[k] = b2 * self.v[k] + (1.0 - b2) * grad[k] * grad[k];
            params[k] -= lr * (self.m[k] / c1) / ((self.v[k] / c2).sqrt() + 1e-8);
        }
    }
}

fn flatten(p: &Params) -> Vec<f64> {
    let mut v = Vec::with_capacity(p.quaternions.len() * 7 + 3);
    for q in &p.quaternions {
        v.extend(q.iter());
    }
    for t in &p.translations {
        v.extend(t.iter());
    }
    v.push(p.log_focal);
    v.extend(p.principal);
    v
}

fn unflatten(v: &[f64], n: usize) -> Params {
    Params {
        quaternions: (0..n)
            .map(|k| Vector4::from_column_slice(&v[4 * k..4 * k + 4]))
            .collect(),
        translations: (0..n)
            .map(|k| Vector3::from_column_slice(&v[4 * n + 3 * k..4 * n + 3 * k + 3]))
            .collect(),
        log_focal: v[7 * n],
        principal: [v[7 * n + 1], v[7 * n + 2]],
    }
}

fn flatten_gradient(g: &Gradient) -> Vec<f64> {
    flatten(&Params {
        quaternions: g.quaternions.clone(),
        translations: g.translations.clone(),
        log_focal: g.log_focal,
        principal: g.principal,
    })
}

/// Refines `poses` and the shared intrinsics on the matches of the pairs under the rotation limit.
/// Matches of other pairs are ignored. `None` when no pair qualifies or no match has a non-zero weight.
pub fn global_alignment(
    poses: &[Pose],
    intrinsics: SharedIntrinsics,
    matches: &[PixelMatches],
    options: &AlignOptions,
) -> Option<AlignResult> {
    let n = poses.len();
    let (w, h) = (intrinsics.width as f64, intrinsics.height as f64);
    let scale = w.max(h) / REFERENCE_LONG_SIDE;
    let scene_scale = if options.scene_scale > 0.0 {
        options.scene_scale
    } else {
        1.0
    };
    let scaled: Vec<Pose> = poses
        .iter()
        .map(|p| Pose {
            rotation: p.rotation,
            translation: p.translation / scene_scale,
        })
        .collect();
    let initial = match_weights(&scaled, intrinsics, matches, options.max_pair_rotation_deg);
    if initial.used_pairs.is_empty() {
        return None;
    }
    let pairs: Vec<&PixelMatches> = initial.used_pairs.iter().map(|&k| &matches[k]).collect();
    // The optimiser weighs each match by the square root of its histogram weight.
    let weights: Vec<Vec<f64>> = initial
        .used_pairs
        .iter()
        .map(|&k| initial.weights[k].iter().map(|w| w.sqrt()).collect())
        .collect();
    let weight_sum: f64 = weights.iter().flatten().sum();
    if weight_sum <= 0.0 {
        return None;
    }
    let flat_errors: Vec<f64> = initial.errors.iter().flatten().copied().collect();
    let initial_median_error = median(flat_errors.clone());
    let base = base_learning_rate(initial_median_error, scale);
    let problem = Problem {
        pairs: pairs.clone(),
        weights,
        weight_sum,
        width: w,
        height: h,
        diagonal: w.hypot(h),
    };
    let params = Params {
        quaternions: scaled.iter().map(|p| quaternion_of(&p.rotation)).collect(),
        translations: scaled.iter().map(|p| p.translation).collect(),
        log_focal: intrinsics.focal.ln(),
        principal: [intrinsics.cx / w, intrinsics.cy / h],
    };
    let mut flat = flatten(&params);
    let mut adam = Adam {
        m: vec![0.0; flat.len()],
        v: vec![0.0; flat.len()],
        betas: options.betas,
        step: 0,
    };
    let mut losses = Vec::with_capacity(options.iterations);
    for it in 0..options.iterations {
        let (loss, grad) = problem.loss_and_gradient(&unflatten(&flat, n));
        losses.push(loss);
        adam.update(
            &mut flat,
            &flatten_gradient(&grad),
            cosine_learning_rate(base, it, options.iterations),
        );
    }
    let result = unflatten(&flat, n);
    let (f, _) = problem.focal(&result);
    let out_poses: Vec<Pose> = result
        .quaternions
        .iter()
        .zip(&result.translations)
        .map(|(q, t)| {
            let u = UnitQuaternion::from_quaternion(Quaternion::new(q.w, q.x, q.y, q.z));
            Pose {
                rotation: *u.to_rotation_matrix().matrix(),
                translation: t * scene_scale,
            }
        })
        .collect();
    let out_intrinsics = SharedIntrinsics {
        focal: f,
        cx: result.principal[0] * w,
        cy: result.principal[1] * h,
        width: intrinsics.width,
        height: intrinsics.height,
    };
    let (final_loss, _) = problem.loss_and_gradient(&result);
    let final_errors = all_errors(&pairs, &out_poses, f, out_intrinsics.cx, out_intrinsics.cy);
    Some(AlignResult {
        poses: out_poses,
        intrinsics: out_intrinsics,
        pairs_used: pairs.len(),
        matches_used: flat_errors.len(),
        initial_median_error,
        final_median_error: median(final_errors.into_iter().flatten().collect()),
        base_learning_rate: base,
        losses,
        final_loss,
        match_weights: initial.weights,
    })
}

#[cfg(test)]
mod tests;
