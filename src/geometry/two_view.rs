//! Calibrated two-view geometry from pixel correspondences: five-point LO-MSAC on the Sampson error in pixels,
//! cheirality, a Levenberg–Marquardt refinement of (R, t) on the inliers, and a homography check for planar
//! scenes and pure rotations.

use super::essential::{
    eight_point, essential_from_pose, five_point, fundamental_from_essential, in_front, pose_from_essential,
    sampson_error_sq, triangulate_depths,
};
use super::ransac::{Estimator, RansacParams, lo_msac};
use nalgebra::{Matrix3, SMatrix, SVector, Vector2, Vector3};

/// The relative pose of two calibrated views and the correspondences that support it.
#[derive(Clone, Debug)]
pub struct TwoViewGeometry {
    /// Rotation from camera a to camera b: `x_b = R x_a + t` (camera coordinates, OpenCV axes).
    pub rotation: Matrix3<f64>,
    /// Unit translation from camera a to camera b in camera b's frame (`x_b = R x_a + t`); its scale is
    /// unknown from two views.
    pub translation: Vector3<f64>,
    /// Indices into the input correspondences that are epipolar inliers (Sampson distance under
    /// `max_error_px`) AND triangulate in front of both cameras, ascending.
    pub inliers: Vec<usize>,
    /// Essential matrix `[t]ₓ R` (unit Frobenius norm up to the scale of `t`), on normalised coordinates.
    pub essential: Matrix3<f64>,
    /// Fundamental matrix on pixel coordinates (COLMAP convention): `[u_b v_b 1] F [u_a v_a 1]ᵀ = 0`.
    pub fundamental: Matrix3<f64>,
    /// Inliers of the best homography within `max_error_px` (0 when `check_homography` is off).
    pub homography_inliers: usize,
    /// Median angle in degrees between the two viewing rays of the inliers (parallax): near 0 for pure
    /// rotations, where `translation` carries no information.
    pub median_triangulation_angle_deg: f64,
    /// RANSAC iterations of the essential-matrix search.
    pub iterations: usize,
}

impl TwoViewGeometry {
    /// COLMAP's "planar or panoramic" test: a homography explains more than 80 % of the essential inliers.
    pub fn is_planar_or_panoramic(&self) -> bool {
        self.homography_inliers as f64 > 0.8 * self.inliers.len() as f64
    }

    /// Whether the translation direction is meaningful: not a homography-dominated pair with a median
    /// parallax under 1° (pure rotation or a very short baseline).
    pub fn translation_is_reliable(&self) -> bool {
        !(self.is_planar_or_panoramic() && self.median_triangulation_angle_deg < 1.0)
    }
}

/// Correspondences in pixels and in normalised coordinates.
struct Correspondences<'a> {
    pixels_a: &'a [Vector2<f64>],
    pixels_b: &'a [Vector2<f64>],
    norm_a: Vec<Vector2<f64>>,
    norm_b: Vec<Vector2<f64>>,
    intrinsics_a: [f64; 4],
    intrinsics_b: [f64; 4],
}

fn normalise(p: &Vector2<f64>, k: [f64; 4]) -> Vector2<f64> {
    Vector2::new((p.x - k[2]) / k[0], (p.y - k[3]) / k[1])
}

/// Essential matrix with its pixel fundamental matrix.
#[derive(Clone)]
struct EssentialModel {
    essential: Matrix3<f64>,
    fundamental: Matrix3<f64>,
}

struct EssentialEstimator<'a>(&'a Correspondences<'a>);

impl EssentialEstimator<'_> {
    fn model(&self, essential: Matrix3<f64>) -> EssentialModel {
        let c = self.0;
        EssentialModel {
            essential,
            fundamental: fundamental_from_essential(&essential, c.intrinsics_a, c.intrinsics_b),
        }
    }
}

impl Estimator for EssentialEstimator<'_> {
    type Model = EssentialModel;
    fn sample_size(&self) -> usize {
        5
    }
    fn len(&self) -> usize {
        self.0.pixels_a.len()
    }
    fn fit_minimal(&self, sample: &[usize], models: &mut Vec<EssentialModel>) {
        let a: Vec<Vector2<f64>> = sample.iter().map(|&i| self.0.norm_a[i]).collect();
        let b: Vec<Vector2<f64>> = sample.iter().map(|&i| self.0.norm_b[i]).collect();
        models.extend(five_point(&a, &b).into_iter().map(|e| self.model(e)));
    }
    fn fit_nonminimal(&self, indices: &[usize]) -> Option<EssentialModel> {
        let a: Vec<Vector2<f64>> = indices.iter().map(|&i| self.0.norm_a[i]).collect();
        let b: Vec<Vector2<f64>> = indices.iter().map(|&i| self.0.norm_b[i]).collect();
        eight_point(&a, &b).map(|e| self.model(e))
    }
    fn error_sq(&self, model: &EssentialModel, i: usize) -> f64 {
        sampson_error_sq(&model.fundamental, &self.0.pixels_a[i], &self.0.pixels_b[i])
    }
}

/// Homography on normalised coordinates `b ~ H a`, scored by the transfer error in b's pixels.
struct HomographyEstimator<'a>(&'a Correspondences<'a>);

fn homography_from_four(a: &[Vector2<f64>], b: &[Vector2<f64>]) -> Option<Matrix3<f64>> {
    let mut m = SMatrix::<f64, 8, 8>::zeros();
    let mut rhs = SVector::<f64, 8>::zeros();
    for k in 0..4 {
        let (x, y, u, v) = (a[k].x, a[k].y, b[k].x, b[k].y);
        let r = 2 * k;
        m.row_mut(r)
            .copy_from_slice(&[x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y]);
        m.row_mut(r + 1)
            .copy_from_slice(&[0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y]);
        rhs[r] = u;
        rhs[r + 1] = v;
    }
    let h = m.lu().solve(&rhs)?;
    h.iter()
        .all(|v| v.is_finite())
        .then(|| Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], 1.0))
}

impl Estimator for HomographyEstimator<'_> {
    type Model = Matrix3<f64>;
    fn sample_size(&self) -> usize {
        4
    }
    fn len(&self) -> usize {
        self.0.pixels_a.len()
    }
    fn fit_minimal(&self, sample: &[usize], models: &mut Vec<Matrix3<f64>>) {
        let a: Vec<Vector2<f64>> = sample.iter().map(|&i| self.0.norm_a[i]).collect();
        let b: Vec<Vector2<f64>> = sample.iter().map(|&i| self.0.norm_b[i]).collect();
        models.extend(homography_from_four(&a, &b));
    }
    fn fit_nonminimal(&self, indices: &[usize]) -> Option<Matrix3<f64>> {
        let mut ata = SMatrix::<f64, 9, 9>::zeros();
        for &i in indices {
            let (a, b) = (self.0.norm_a[i], self.0.norm_b[i]);
            let r1 = SVector::<f64, 9>::from([a.x, a.y, 1.0, 0.0, 0.0, 0.0, -b.x * a.x, -b.x * a.y, -b.x]);
            let r2 = SVector::<f64, 9>::from([0.0, 0.0, 0.0, a.x, a.y, 1.0, -b.y * a.x, -b.y * a.y, -b.y]);
            ata += r1 * r1.transpose() + r2 * r2.transpose();
        }
        let eig = ata.symmetric_eigen();
        let (k, _) = eig
            .eigenvalues
            .iter()
            .enumerate()
            .min_by(|x, y| x.1.total_cmp(y.1))?;
        let h = eig.eigenvectors.column(k);
        Some(Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], h[8]))
    }
    fn error_sq(&self, h: &Matrix3<f64>, i: usize) -> f64 {
        let a = self.0.norm_a[i];
        let p = h * Vector3::new(a.x, a.y, 1.0);
        if p.z.abs() < 1e-12 {
            return f64::INFINITY;
        }
        let k = self.0.intrinsics_b;
        let du = (p.x / p.z * k[0] + k[2]) - self.0.pixels_b[i].x;
        let dv = (p.y / p.z * k[1] + k[3]) - self.0.pixels_b[i].y;
        du * du + dv * dv
    }
}

/// Rodrigues: rotation by the vector `w` (axis × angle).
fn rotation_exp(w: &Vector3<f64>) -> Matrix3<f64> {
    *nalgebra::Rotation3::new(*w).matrix()
}

/// Signed Sampson distances in pixels of `indices` under the pose (R, t).
fn sampson_residuals(
    c: &Correspondences,
    rotation: &Matrix3<f64>,
    translation: &Vector3<f64>,
    indices: &[usize],
    out: &mut Vec<f64>,
) {
    let f = fundamental_from_essential(
        &essential_from_pose(rotation, translation),
        c.intrinsics_a,
        c.intrinsics_b,
    );
    out.clear();
    for &i in indices {
        let (a, b) = (c.pixels_a[i], c.pixels_b[i]);
        let ha = Vector3::new(a.x, a.y, 1.0);
        let hb = Vector3::new(b.x, b.y, 1.0);
        let fa = f * ha;
        let ftb = f.transpose() * hb;
        let den = (fa.x * fa.x + fa.y * fa.y + ftb.x * ftb.x + ftb.y * ftb.y).max(1e-300);
        out.push(hb.dot(&fa) / den.sqrt());
    }
}

/// Levenberg–Marquardt on the 5-DoF pose (rotation increment, translation on the unit sphere) minimising the
/// Sampson distances of `indices`, with a Cauchy loss at the inlier threshold so a few wrong inliers do not
/// pull the pose.
fn refine_pose(
    c: &Correspondences,
    rotation: Matrix3<f64>,
    translation: Vector3<f64>,
    indices: &[usize],
    scale_px: f64,
) -> (Matrix3<f64>, Vector3<f64>) {
    if indices.len() < 6 {
        return (rotation, translation);
    }
    let apply = |r: &Matrix3<f64>, t: &Vector3<f64>, d: &SVector<f64, 5>| {
        // Tangent basis of the unit sphere at t.
        let helper = if t.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        };
        let b1 = t.cross(&helper).normalize();
        let b2 = t.cross(&b1);
        let r_new = rotation_exp(&Vector3::new(d[0], d[1], d[2])) * r;
        let t_new = (t + d[3] * b1 + d[4] * b2).normalize();
        (r_new, t_new)
    };
    let cauchy_cost = |res: &[f64]| {
        res.iter()
            .map(|r| (1.0 + (r / scale_px).powi(2)).ln())
            .sum::<f64>()
    };
    let (mut r, mut t) = (rotation, translation);
    let mut res = Vec::new();
    let mut res_step = Vec::new();
    sampson_residuals(c, &r, &t, indices, &mut res);
    let mut cost = cauchy_cost(&res);
    let mut lambda = 1e-3;
    for _ in 0..15 {
        // IRLS weights of the Cauchy loss.
        let weights: Vec<f64> = res.iter().map(|r| 1.0 / (1.0 + (r / scale_px).powi(2))).collect();
        let mut jac = vec![[0.0f64; 5]; indices.len()];
        for p in 0..5 {
            let h = 1e-7;
            let mut d = SVector::<f64, 5>::zeros();
            d[p] = h;
            let (rp, tp) = apply(&r, &t, &d);
            sampson_residuals(c, &rp, &tp, indices, &mut res_step);
            for (k, row) in jac.iter_mut().enumerate() {
                row[p] = (res_step[k] - res[k]) / h;
            }
        }
        let mut jtj = SMatrix::<f64, 5, 5>::zeros();
        let mut jtr = SVector::<f64, 5>::zeros();
        for (k, row) in jac.iter().enumerate() {
            let j = SVector::<f64, 5>::from(*row);
            jtj += weights[k] * j * j.transpose();
            jtr += weights[k] * res[k] * j;
        }
        let mut improved = false;
        for _ in 0..6 {
            let mut damped = jtj;
            for d in 0..5 {
                damped[(d, d)] += lambda * (jtj[(d, d)] + 1e-12);
            }
            let Some(step) = damped.cholesky().map(|ch| ch.solve(&(-jtr))) else {
                lambda *= 10.0;
                continue;
            };
            let (rn, tn) = apply(&r, &t, &step);
            sampson_residuals(c, &rn, &tn, indices, &mut res_step);
            let new_cost = cauchy_cost(&res_step);
            if new_cost < cost {
                let converged = (cost - new_cost) < 1e-10 * cost.max(1e-30);
                (r, t, cost) = (rn, tn, new_cost);
                std::mem::swap(&mut res, &mut res_step);
                lambda = (lambda * 0.3).max(1e-9);
                improved = !converged;
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    (r, t)
}

/// Relative pose of two calibrated views from pixel correspondences `points_a[k] ↔ points_b[k]`.
///
/// Points are in pixels, COLMAP convention (as [`crate::features::Keypoint`]); intrinsics are
/// `[fx, fy, cx, cy]` in the same convention. Runs five-point LO-MSAC on the Sampson distance in pixels,
/// picks the decomposition of E with most points in front of both cameras, refines (R, t) by
/// Levenberg–Marquardt on the inliers and re-selects the inliers. Returns `None` for mismatched lengths,
/// fewer than five correspondences, or when the result has fewer than `min_inliers` inliers or an inlier ratio
/// under `min_inlier_ratio`. Deterministic for a given `params.seed`.
pub fn estimate_two_view(
    points_a: &[Vector2<f64>],
    points_b: &[Vector2<f64>],
    intrinsics_a: [f64; 4],
    intrinsics_b: [f64; 4],
    params: &RansacParams,
) -> Option<TwoViewGeometry> {
    let n = points_a.len();
    let valid_k = |k: [f64; 4]| k.iter().all(|v| v.is_finite()) && k[0] > 0.0 && k[1] > 0.0;
    if n != points_b.len() || n < 5 || !valid_k(intrinsics_a) || !valid_k(intrinsics_b) {
        return None;
    }
    let c = Correspondences {
        pixels_a: points_a,
        pixels_b: points_b,
        norm_a: points_a.iter().map(|p| normalise(p, intrinsics_a)).collect(),
        norm_b: points_b.iter().map(|p| normalise(p, intrinsics_b)).collect(),
        intrinsics_a,
        intrinsics_b,
    };
    let threshold = params.max_error_px;
    let ransac = lo_msac(&EssentialEstimator(&c), threshold, params)?;
    let min_count = params
        .min_inliers
        .max((params.min_inlier_ratio * n as f64).ceil() as usize)
        .max(5);
    if ransac.inliers.len() < min_count {
        return None;
    }
    let (r0, t0, mask) = pose_from_essential(&ransac.model.essential, &c.norm_a, &c.norm_b, &ransac.inliers)?;
    let front: Vec<usize> = ransac
        .inliers
        .iter()
        .zip(&mask)
        .filter(|(_, m)| **m)
        .map(|(i, _)| *i)
        .collect();
    let (refined_r, refined_t) = refine_pose(&c, r0, t0, &front, threshold);

    // Final inliers under the refined pose: epipolar, then cheirality. The Sampson error cannot tell t from
    // -t (nor the twisted pair), so the decomposition is chosen again on the refined essential matrix.
    let refined_e = essential_from_pose(&refined_r, &refined_t);
    let fundamental = fundamental_from_essential(&refined_e, intrinsics_a, intrinsics_b);
    let threshold_sq = threshold * threshold;
    let epipolar: Vec<usize> = (0..n)
        .filter(|&i| sampson_error_sq(&fundamental, &points_a[i], &points_b[i]) < threshold_sq)
        .collect();
    let (rotation, translation, mask) = pose_from_essential(&refined_e, &c.norm_a, &c.norm_b, &epipolar)?;
    let essential = essential_from_pose(&rotation, &translation);
    let inliers: Vec<usize> = epipolar
        .iter()
        .zip(&mask)
        .filter(|(_, m)| **m)
        .map(|(i, _)| *i)
        .collect();
    if inliers.len() < min_count {
        return None;
    }
    let mut angles: Vec<f64> = inliers
        .iter()
        .filter_map(|&i| triangulate_depths(&rotation, &translation, &c.norm_a[i], &c.norm_b[i]))
        .map(|(_, _, angle)| angle.to_degrees())
        .collect();
    angles.sort_by(f64::total_cmp);
    let median_triangulation_angle_deg = angles.get(angles.len() / 2).copied().unwrap_or(0.0);
    let homography_inliers = if params.check_homography {
        lo_msac(&HomographyEstimator(&c), threshold, params).map_or(0, |h| h.inliers.len())
    } else {
        0
    };
    Some(TwoViewGeometry {
        rotation,
        translation,
        inliers,
        essential,
        fundamental,
        homography_inliers,
        median_triangulation_angle_deg,
        iterations: ransac.iterations,
    })
}

/// Translation of a view pair whose relative rotation is already known (from rotation averaging), with its
/// support.
#[derive(Clone, Debug)]
pub struct KnownRotationTwoView {
    /// Unit translation, `x_b = R x_a + t`.
    pub translation: Vector3<f64>,
    /// Indices of the correspondences within the Sampson threshold that triangulate in front of both
    /// cameras, ascending.
    pub inliers: Vec<usize>,
    /// Median parallax of the inliers, degrees.
    pub median_triangulation_angle_deg: f64,
}

/// Direction of `t` from correspondences when `R` is known: `x_bᵀ [t]ₓ R x_a = 0` says `t ⟂ (R x_a × x_b)`,
/// so two correspondences give `t` (up to sign) and many give it as the least-squares null vector.
fn epipolar_normal(rotation: &Matrix3<f64>, a: &Vector2<f64>, b: &Vector2<f64>) -> Vector3<f64> {
    (rotation * Vector3::new(a.x, a.y, 1.0)).cross(&Vector3::new(b.x, b.y, 1.0))
}

/// The translation of a calibrated pair given its relative rotation: two-point RANSAC on the Sampson
/// distance in pixels (threshold `params.max_error_px`, `params.max_iterations` samples, seeded), a
/// least-squares refit on the inliers, and the sign of `t` chosen by cheirality.
///
/// With the rotation fixed the model has two degrees of freedom, so it verifies wide-baseline pairs whose
/// inlier ratio is too low for the five-point search, and random matches rarely agree with it. Returns
/// `None` for mismatched or too short input, invalid intrinsics, or fewer than `params.min_inliers` inliers
/// or an inlier ratio under `params.min_inlier_ratio`.
pub fn translation_from_known_rotation(
    points_a: &[Vector2<f64>],
    points_b: &[Vector2<f64>],
    intrinsics_a: [f64; 4],
    intrinsics_b: [f64; 4],
    rotation: &Matrix3<f64>,
    params: &RansacParams,
) -> Option<KnownRotationTwoView> {
    let n = points_a.len();
    let valid_k = |k: [f64; 4]| k.iter().all(|v| v.is_finite()) && k[0] > 0.0 && k[1] > 0.0;
    if n != points_b.len() || n < 2 || !valid_k(intrinsics_a) || !valid_k(intrinsics_b) {
        return None;
    }
    if !rotation.iter().all(|v| v.is_finite()) {
        return None;
    }
    let norm_a: Vec<Vector2<f64>> = points_a.iter().map(|p| normalise(p, intrinsics_a)).collect();
    let norm_b: Vec<Vector2<f64>> = points_b.iter().map(|p| normalise(p, intrinsics_b)).collect();
    let normals: Vec<Vector3<f64>> = norm_a
        .iter()
        .zip(&norm_b)
        .map(|(a, b)| epipolar_normal(rotation, a, b))
        .collect();
    let threshold_sq = params.max_error_px * params.max_error_px;
    let inliers_of = |t: &Vector3<f64>| -> (Vec<usize>, f64) {
        let f = fundamental_from_essential(&essential_from_pose(rotation, t), intrinsics_a, intrinsics_b);
        let mut cost = 0.0;
        let mut inliers = Vec::new();
        for i in 0..n {
            let e = sampson_error_sq(&f, &points_a[i], &points_b[i]);
            if e < threshold_sq {
                inliers.push(i);
                cost += e;
            } else {
                cost += threshold_sq;
            }
        }
        (inliers, cost)
    };
    let refit = |indices: &[usize]| -> Option<Vector3<f64>> {
        let mut m = Matrix3::zeros();
        for &i in indices {
            if let Some(u) = normals[i].try_normalize(1e-12) {
                m += u * u.transpose();
            }
        }
        let eig = m.symmetric_eigen();
        let t: Vector3<f64> = eig.eigenvectors.column(eig.eigenvalues.imin()).into_owned();
        t.try_normalize(1e-12)
    };
    let mut state = params.seed ^ 0x7472_616e_736c_6174; // "translat"
    let mut next = move |bound: usize| {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((state >> 33) as usize) % bound
    };
    let mut best: Option<(f64, Vector3<f64>, Vec<usize>)> = None;
    let mut needed = params.max_iterations;
    let mut iteration = 0;
    while iteration < needed.max(params.min_iterations).min(params.max_iterations) {
        iteration += 1;
        let (u, v) = (next(n), next(n));
        if u == v {
            continue;
        }
        let Some(t) = normals[u].cross(&normals[v]).try_normalize(1e-12) else {
            continue;
        };
        let (inliers, cost) = inliers_of(&t);
        if best.as_ref().is_some_and(|(c, ..)| cost >= *c) {
            continue;
        }
        let (mut t, mut inliers, mut cost) = (t, inliers, cost);
        // Local optimisation: least-squares refits on the inliers while they lower the cost.
        for _ in 0..3 {
            let Some(t2) = refit(&inliers) else { break };
            let (i2, c2) = inliers_of(&t2);
            if c2 >= cost {
                break;
            }
            (t, inliers, cost) = (t2, i2, c2);
        }
        needed = super::ransac::required_iterations(inliers.len() as f64 / n as f64, 2, params.confidence);
        best = Some((cost, t, inliers));
    }
    let (_, t, inliers) = best?;
    // The sign of t: most inliers in front of both cameras.
    let count_front = |t: &Vector3<f64>| {
        inliers
            .iter()
            .filter(|&&i| in_front(rotation, t, &norm_a[i], &norm_b[i]))
            .count()
    };
    let t = if count_front(&-t) > count_front(&t) { -t } else { t };
    let inliers: Vec<usize> = inliers
        .into_iter()
        .filter(|&i| in_front(rotation, &t, &norm_a[i], &norm_b[i]))
        .collect();
    let min_count = params
        .min_inliers
        .max((params.min_inlier_ratio * n as f64).ceil() as usize)
        .max(2);
    if inliers.len() < min_count {
        return None;
    }
    let mut angles: Vec<f64> = inliers
        .iter()
        .filter_map(|&i| triangulate_depths(rotation, &t, &norm_a[i], &norm_b[i]))
        .map(|(_, _, angle)| angle.to_degrees())
        .collect();
    angles.sort_by(f64::total_cmp);
    Some(KnownRotationTwoView {
        translation: t,
        inliers,
        median_triangulation_angle_deg: angles.get(angles.len() / 2).copied().unwrap_or(0.0),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    struct Lcg(u64);
    impl Lcg {
        fn next(&mut self) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((self.0 >> 11) as f64) / ((1u64 << 53) as f64)
        }
        fn gaussian(&mut self) -> f64 {
            let (u1, u2) = (self.next().max(1e-300), self.next());
            (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
        }
    }

    const K_A: [f64; 4] = [520.0, 520.0, 320.5, 240.5];
    const K_B: [f64; 4] = [480.0, 482.0, 300.0, 250.0];

    fn project(k: [f64; 4], p: &Vector3<f64>) -> Vector2<f64> {
        Vector2::new(k[0] * p.x / p.z + k[2], k[1] * p.y / p.z + k[3])
    }

    /// `n_in` true correspondences with Gaussian pixel noise plus `n_out` random ones, shuffled together.
    /// Returns the points, the true pose and which indices are true.
    #[allow(clippy::type_complexity)]
    fn scene(
        n_in: usize,
        n_out: usize,
        noise_px: f64,
        translation: Vector3<f64>,
        seed: u64,
    ) -> (
        Vec<Vector2<f64>>,
        Vec<Vector2<f64>>,
        Matrix3<f64>,
        Vector3<f64>,
        Vec<bool>,
    ) {
        let mut rng = Lcg(seed);
        let rotation = *Rotation3::from_euler_angles(0.05, -0.25, 0.1).matrix();
        let (mut a, mut b, mut truth): (Vec<Vector2<f64>>, Vec<Vector2<f64>>, Vec<bool>) =
            (Vec::new(), Vec::new(), Vec::new());
        while truth.len() < n_in + n_out {
            let (n_true, n_false) = (
                truth.iter().filter(|&&t| t).count(),
                truth.iter().filter(|&&t| !t).count(),
            );
            let want_outlier = rng.next() * ((n_in + n_out) as f64) < n_out as f64;
            if (want_outlier && n_false < n_out) || n_true >= n_in {
                a.push(Vector2::new(rng.next() * 640.0, rng.next() * 480.0));
                b.push(Vector2::new(rng.next() * 600.0, rng.next() * 500.0));
                truth.push(false);
                continue;
            }
            let p = Vector3::new(
                rng.next() * 6.0 - 3.0,
                rng.next() * 4.0 - 2.0,
                4.0 + rng.next() * 6.0,
            );
            let q = rotation * p + translation;
            let (pa, pb) = (project(K_A, &p), project(K_B, &q));
            if q.z < 1.0
                || pa.x < 0.0
                || pa.x > 640.0
                || pb.x < 0.0
                || pb.x > 600.0
                || pb.y < 0.0
                || pb.y > 500.0
            {
                continue;
            }
            a.push(pa + noise_px * Vector2::new(rng.gaussian(), rng.gaussian()));
            b.push(pb + noise_px * Vector2::new(rng.gaussian(), rng.gaussian()));
            truth.push(true);
        }
        (a, b, rotation, translation.normalize(), truth)
    }

    fn angle_deg(r: &Matrix3<f64>) -> f64 {
        ((r.trace() - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees()
    }

    #[test]
    fn recovers_pose_with_noise_and_outliers() {
        for (noise, outlier_fraction, seed) in
            [(0.0, 0.0, 1u64), (0.5, 0.3, 2), (1.0, 0.5, 3), (1.0, 0.65, 4)]
        {
            let n = 400;
            let n_out = (n as f64 * outlier_fraction) as usize;
            let t = Vector3::new(1.0, 0.1, 0.2);
            let (a, b, r, t, truth) = scene(n - n_out, n_out, noise, t, seed);
            let params = RansacParams {
                min_inlier_ratio: 0.2,
                ..Default::default()
            };
            let g = estimate_two_view(&a, &b, K_A, K_B, &params).expect("geometry");
            let rot_err = angle_deg(&(r.transpose() * g.rotation));
            let t_err = g.translation.dot(&t).clamp(-1.0, 1.0).acos().to_degrees();
            let found_true = g.inliers.iter().filter(|&&i| truth[i]).count();
            let found_false = g.inliers.len() - found_true;
            crate::errln!(
                "noise {noise} px, {n_out} outliers: rotation error {rot_err:.4}°, translation {t_err:.4}°, \
                 {found_true}/{} true inliers, {found_false} false, {} iterations",
                n - n_out,
                g.iterations
            );
            let (max_rot, max_t) = if noise == 0.0 {
                (1e-6, 1e-5)
            } else {
                (0.2 * noise + 0.3, 1.0 * noise + 1.0)
            };
            assert!(
                rot_err < max_rot && t_err < max_t,
                "rotation {rot_err}°, translation {t_err}°"
            );
            assert!(
                found_true as f64 >= 0.95 * (n - n_out) as f64,
                "{found_true} true inliers found"
            );
            // Random outliers pass a 4 px Sampson test only when they happen to fall near an epipolar line.
            assert!(
                found_false as f64 <= 0.1 * n_out as f64 + 1.0,
                "{found_false} outliers accepted"
            );
            assert!(
                (g.rotation.determinant() - 1.0).abs() < 1e-9 && (g.translation.norm() - 1.0).abs() < 1e-9
            );
            let e = essential_from_pose(&g.rotation, &g.translation);
            assert!((e - g.essential).norm() < 1e-9);
            assert!(g.median_triangulation_angle_deg > 1.0);
            assert!(g.translation_is_reliable());
        }
    }

    #[test]
    fn cheirality_picks_the_pose_with_points_in_front() {
        // Camera b behind camera a along the optical axis (forward motion reversed): the sign of t matters.
        let (a, b, r, t, _) = scene(200, 0, 0.2, Vector3::new(0.1, -0.05, -1.0), 5);
        let g = estimate_two_view(&a, &b, K_A, K_B, &RansacParams::default()).unwrap();
        assert!(g.translation.dot(&t) > 0.99, "t = {} vs {}", g.translation, t);
        assert!(angle_deg(&(r.transpose() * g.rotation)) < 0.5);
        assert!(g.inliers.len() >= 190);
    }

    #[test]
    fn pure_rotation_is_flagged_by_the_homography_check() {
        let (a, b, _, _, _) = scene(300, 0, 0.3, Vector3::zeros(), 6);
        let g = estimate_two_view(&a, &b, K_A, K_B, &RansacParams::default());
        if let Some(g) = g {
            assert!(
                g.homography_inliers >= 290,
                "{} homography inliers",
                g.homography_inliers
            );
            assert!(g.is_planar_or_panoramic());
            assert!(
                !g.translation_is_reliable(),
                "parallax {}°",
                g.median_triangulation_angle_deg
            );
        }
    }

    #[test]
    fn random_correspondences_and_bad_input_give_none() {
        let mut rng = Lcg(8);
        let a: Vec<Vector2<f64>> = (0..300)
            .map(|_| Vector2::new(rng.next() * 640.0, rng.next() * 480.0))
            .collect();
        let b: Vec<Vector2<f64>> = (0..300)
            .map(|_| Vector2::new(rng.next() * 640.0, rng.next() * 480.0))
            .collect();
        let params = RansacParams {
            max_iterations: 500,
            ..Default::default()
        };
        assert!(estimate_two_view(&a, &b, K_A, K_B, &params).is_none());
        assert!(estimate_two_view(&a[..4], &b[..4], K_A, K_B, &params).is_none());
        assert!(estimate_two_view(&a[..10], &b[..9], K_A, K_B, &params).is_none());
        assert!(estimate_two_view(&[], &[], K_A, K_B, &params).is_none());
        assert!(estimate_two_view(&a, &b, [0.0, 500.0, 1.0, 1.0], K_B, &params).is_none());
        assert!(estimate_two_view(&a, &b, [f64::NAN, 500.0, 1.0, 1.0], K_B, &params).is_none());
        // Identical points everywhere: degenerate, no panic.
        let same = vec![Vector2::new(100.0, 100.0); 50];
        assert!(estimate_two_view(&same, &same, K_A, K_B, &params).is_none());
    }

    #[test]
    fn known_rotation_gives_the_translation_despite_many_outliers() {
        // 70 % outliers: hard for the five-point search, easy with the rotation known.
        let (a, b, r, t, truth) = scene(90, 210, 0.7, Vector3::new(0.8, -0.2, 0.3), 11);
        let params = RansacParams {
            max_error_px: 2.0,
            min_inlier_ratio: 0.1,
            ..Default::default()
        };
        let g = translation_from_known_rotation(&a, &b, K_A, K_B, &r, &params).expect("translation");
        let t_err = g.translation.dot(&t).clamp(-1.0, 1.0).acos().to_degrees();
        let found_true = g.inliers.iter().filter(|&&i| truth[i]).count();
        let found_false = g.inliers.len() - found_true;
        assert!(t_err < 2.0, "translation error {t_err}°");
        assert!(found_true >= 80, "{found_true} true inliers");
        assert!(found_false <= 15, "{found_false} outliers accepted");
        assert!(g.median_triangulation_angle_deg > 1.0);
        // Cheirality fixes the sign: the same data with camera b behind gives −t.
        let (a, b, r, t, _) = scene(150, 0, 0.3, Vector3::new(0.1, 0.0, -1.0), 12);
        let g = translation_from_known_rotation(&a, &b, K_A, K_B, &r, &params).unwrap();
        assert!(g.translation.dot(&t) > 0.99, "t = {} vs {}", g.translation, t);
    }

    #[test]
    fn known_rotation_rejects_a_wrong_rotation_and_bad_input() {
        let (a, b, r, _, _) = scene(200, 0, 0.5, Vector3::new(0.8, -0.2, 0.3), 13);
        let params = RansacParams {
            max_error_px: 2.0,
            min_inliers: 20,
            ..Default::default()
        };
        let wrong = *Rotation3::from_euler_angles(0.0, 0.3, 0.0).matrix() * r;
        let good = translation_from_known_rotation(&a, &b, K_A, K_B, &r, &params).unwrap();
        assert!(good.inliers.len() >= 190);
        let bad = translation_from_known_rotation(&a, &b, K_A, K_B, &wrong, &params);
        assert!(
            bad.as_ref()
                .is_none_or(|g| g.inliers.len() < good.inliers.len() / 3),
            "{:?} inliers under a rotation 17° off",
            bad.map(|g| g.inliers.len())
        );
        assert!(translation_from_known_rotation(&a[..1], &b[..1], K_A, K_B, &r, &params).is_none());
        assert!(translation_from_known_rotation(&a, &b[..5], K_A, K_B, &r, &params).is_none());
        assert!(translation_from_known_rotation(&a, &b, [0.0, 1.0, 0.0, 0.0], K_B, &r, &params).is_none());
        let nan = Matrix3::from_element(f64::NAN);
        assert!(translation_from_known_rotation(&a, &b, K_A, K_B, &nan, &params).is_none());
        let same = vec![Vector2::new(100.0, 100.0); 50];
        assert!(translation_from_known_rotation(&same, &same, K_A, K_B, &r, &params).is_none());
    }

    #[test]
    fn same_seed_gives_the_same_result() {
        let (a, b, ..) = scene(150, 100, 0.8, Vector3::new(0.5, 0.5, 0.1), 9);
        let p = RansacParams::default();
        let g1 = estimate_two_view(&a, &b, K_A, K_B, &p).unwrap();
        let g2 = estimate_two_view(&a, &b, K_A, K_B, &p).unwrap();
        assert_eq!(g1.inliers, g2.inliers);
        assert_eq!(g1.rotation, g2.rotation);
    }
}
