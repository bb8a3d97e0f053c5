//! Camera poses from 2-D–3-D correspondences.
//!
//! With the rotation known (from rotation averaging), every correspondence says the centre lies on the
//! line through the 3-D point along its world-frame bearing, so two correspondences determine the centre
//! (the minimal sample) and all inliers give it linearly (the rays' least-squares intersection). This is
//! the registration step of hybrid SfM (Cui et al., "HSfM: Hybrid Structure-from-Motion", CVPR 2017).
//! Without a trustworthy rotation, [`pose_from_points`] finds the full pose by RANSAC over the
//! three-point problem ([`p3p`]).

use nalgebra::{Matrix3, Vector3};
use rand::{RngExt, SeedableRng};

use super::Pose;
use super::ransac::required_iterations;
use super::triangulate::{Ray, intersect_rays};
use super::umeyama::umeyama;

/// Settings of [`centre_from_known_rotation`].
#[derive(Clone, Debug)]
pub struct KnownRotationParams {
    /// Inlier threshold on the reprojection error, pixels.
    pub max_error_px: f64,
    /// Focal length in pixels (turns normalised errors into pixels).
    pub focal: f64,
    pub iterations: usize,
    pub seed: u64,
}

/// The centre estimate and the indices of its inliers (ascending).
#[derive(Clone, Debug)]
pub struct KnownRotationPose {
    pub centre: Vector3<f64>,
    pub inliers: Vec<usize>,
}

fn pixel_error(
    rotation: &Matrix3<f64>,
    centre: &Vector3<f64>,
    point: &Vector3<f64>,
    obs: &[f64; 2],
    f: f64,
) -> Option<f64> {
    let p = rotation * (point - centre);
    (p.z > 1e-9).then(|| {
        let (dx, dy) = (p.x / p.z - obs[0], p.y / p.z - obs[1]);
        // Not `hypot`: it is several times slower and this is the inner loop of the RANSACs.
        f * (dx * dx + dy * dy).sqrt()
    })
}

fn inliers_of(
    rotation: &Matrix3<f64>,
    centre: &Vector3<f64>,
    points: &[Vector3<f64>],
    observations: &[[f64; 2]],
    params: &KnownRotationParams,
) -> Vec<usize> {
    (0..points.len())
        .filter(|&k| {
            pixel_error(rotation, centre, &points[k], &observations[k], params.focal)
                .is_some_and(|e| e <= params.max_error_px)
        })
        .collect()
}

/// RANSAC over 2-point samples for the centre of a camera with world-to-camera `rotation`, seeing 3-D
/// `points` at normalised image coordinates `observations`; then a least-squares refit on the inliers.
/// `None` with fewer than two correspondences or when no sample has two inliers.
pub fn centre_from_known_rotation(
    rotation: &Matrix3<f64>,
    points: &[Vector3<f64>],
    observations: &[[f64; 2]],
    params: &KnownRotationParams,
) -> Option<KnownRotationPose> {
    let n = points.len().min(observations.len());
    if n < 2 {
        return None;
    }
    let rays: Vec<Ray> = (0..n)
        .map(|k| Ray {
            centre: points[k],
            direction: (rotation.transpose() * Vector3::new(observations[k][0], observations[k][1], 1.0))
                .normalize(),
        })
        .collect();
    let mut rng = rand::rngs::StdRng::seed_from_u64(params.seed);
    let mut best: Option<KnownRotationPose> = None;
    for _ in 0..params.iterations {
        let a = rng.random_range(0..n);
        let b = rng.random_range(0..n);
        if a == b {
            continue;
        }
        let Some(centre) = intersect_rays(&[rays[a], rays[b]]) else {
            continue;
        };
        let inliers = inliers_of(rotation, &centre, points, observations, params);
        if inliers.len() >= 2 && best.as_ref().is_none_or(|b| inliers.len() > b.inliers.len()) {
            best = Some(KnownRotationPose { centre, inliers });
        }
    }
    let mut best = best?;
    // Refit on the inliers until the inlier set stops growing.
    for _ in 0..3 {
        let subset: Vec<Ray> = best.inliers.iter().map(|&k| rays[k]).collect();
        let Some(centre) = intersect_rays(&subset) else {
            break;
        };
        let inliers = inliers_of(rotation, &centre, points, observations, params);
        if inliers.len() < best.inliers.len() {
            break;
        }
        let grew = inliers.len() > best.inliers.len();
        best = KnownRotationPose { centre, inliers };
        if !grew {
            break;
        }
    }
    Some(best)
}

/// Real roots of the polynomial `Σ coefficients[k] xᵏ` (degree at most 4 in practice): the roots of the
/// derivative split the real line into monotone pieces, each bisected where its ends differ in sign;
/// a critical point where the polynomial nearly vanishes counts as a (double) root.
fn real_roots(coefficients: &[f64]) -> Vec<f64> {
    let scale = coefficients.iter().fold(0.0f64, |m, c| m.max(c.abs()));
    if !scale.is_finite() || scale == 0.0 {
        return Vec::new();
    }
    let mut c: Vec<f64> = coefficients.iter().map(|v| v / scale).collect();
    while c.len() > 1 && c.last().is_some_and(|v| v.abs() < 1e-12) {
        c.pop();
    }
    let degree = c.len() - 1;
    if degree == 0 {
        return Vec::new();
    }
    if degree == 1 {
        return vec![-c[0] / c[1]];
    }
    let eval = |x: f64| c.iter().rev().fold(0.0, |acc, &k| acc * x + k);
    let derivative: Vec<f64> = (1..c.len()).map(|k| c[k] * k as f64).collect();
    let lead = c[degree];
    let bound = 1.0 + c[..degree].iter().fold(0.0f64, |m, v| m.max((v / lead).abs()));
    let mut knots = vec![-bound];
    let mut critical: Vec<f64> = real_roots(&derivative)
        .into_iter()
        .filter(|x| x.abs() < bound)
        .collect();
    critical.sort_by(f64::total_cmp);
    knots.extend(&critical);
    knots.push(bound);
    let mut roots = Vec::new();
    for w in knots.windows(2) {
        let (mut lo, mut hi) = (w[0], w[1]);
        let (flo, fhi) = (eval(lo), eval(hi));
        if flo == 0.0 {
            roots.push(lo);
            continue;
        }
        if flo.signum() == fhi.signum() {
            continue;
        }
        // The polynomial is monotone on the bracket: Newton steps, replaced by bisection whenever they
        // would leave the shrinking bracket.
        let slope = |x: f64| derivative.iter().rev().fold(0.0, |acc, &k| acc * x + k);
        let mut x = 0.5 * (lo + hi);
        for _ in 0..60 {
            let fx = eval(x);
            if fx == 0.0 {
                break;
            }
            if fx.signum() == flo.signum() {
                lo = x;
            } else {
                hi = x;
            }
            let d = slope(x);
            let mut next = if d != 0.0 { x - fx / d } else { 0.5 * (lo + hi) };
            if !(next > lo && next < hi) {
                next = 0.5 * (lo + hi);
            }
            let step = (next - x).abs();
            x = next;
            if step <= 1e-15 * (1.0 + x.abs()) {
                break;
            }
        }
        roots.push(x);
    }
    if eval(bound) == 0.0 {
        roots.push(bound);
    }
    for x in critical {
        if eval(x).abs() < 1e-9 && !roots.iter().any(|r| (r - x).abs() < 1e-9) {
            roots.push(x);
        }
    }
    roots
}

fn poly_mul(a: &[f64], b: &[f64]) -> Vec<f64> {
    let mut out = vec![0.0; a.len() + b.len() - 1];
    for (i, x) in a.iter().enumerate() {
        for (j, y) in b.iter().enumerate() {
            out[i + j] += x * y;
        }
    }
    out
}

fn poly_add(a: &[f64], b: &[f64], scale_b: f64) -> Vec<f64> {
    let mut out = vec![0.0; a.len().max(b.len())];
    for (k, x) in a.iter().enumerate() {
        out[k] += x;
    }
    for (k, y) in b.iter().enumerate() {
        out[k] += scale_b * y;
    }
    out
}

/// The world-to-camera poses `(R, t)` under which the world points `points[k]` lie along the unit
/// camera-frame bearings `bearings[k]` (`R X + t ∝ bearing`, in front of the camera): the three-point
/// problem (Grunert's formulation). With `u = s₂/s₁`, `v = s₃/s₁` for the depths `s` the law of cosines
/// gives two conics in `(u, v)`; their difference makes `u` a rational function of `v`, and substituting
/// it gives a quartic in `v`. Each positive solution gives the three camera-frame points, and the rigid
/// alignment of the world points onto them gives the pose. Up to four poses; none for degenerate input
/// (coincident or collinear points, parallel bearings).
pub fn p3p(points: &[Vector3<f64>; 3], bearings: &[Vector3<f64>; 3]) -> Vec<(Matrix3<f64>, Vector3<f64>)> {
    let f: Vec<Vector3<f64>> = bearings.iter().filter_map(|b| b.try_normalize(1e-12)).collect();
    if f.len() != 3 || points.iter().any(|p| !p.iter().all(|v| v.is_finite())) {
        return Vec::new();
    }
    let a2 = (points[1] - points[2]).norm_squared();
    let b2 = (points[0] - points[2]).norm_squared();
    let c2 = (points[0] - points[1]).norm_squared();
    if a2.min(b2).min(c2) < 1e-18 * a2.max(b2).max(c2) || b2 == 0.0 {
        return Vec::new();
    }
    let cos_alpha = f[1].dot(&f[2]);
    let cos_beta = f[0].dot(&f[2]);
    let cos_gamma = f[0].dot(&f[1]);
    // u(v) = N(v) / D(v), coefficients ascending in v.
    let d = a2 - c2;
    let num = [d + b2, -2.0 * d * cos_beta, d - b2];
    let den = [2.0 * b2 * cos_gamma, -2.0 * b2 * cos_alpha];
    let q = [1.0, -2.0 * cos_beta, 1.0];
    // c² Q D² = b² (D² + N² − 2 cos γ N D).
    let dd = poly_mul(&den, &den);
    let nn = poly_mul(&num, &num);
    let nd = poly_mul(&num, &den);
    let rhs = poly_add(&poly_add(&dd, &nn, 1.0), &nd, -2.0 * cos_gamma);
    let quartic = poly_add(
        &rhs.iter().map(|v| v * b2).collect::<Vec<_>>(),
        &poly_mul(&q, &dd),
        -c2,
    );
    let eval = |p: &[f64], x: f64| p.iter().rev().fold(0.0, |acc, &k| acc * x + k);
    let mut poses = Vec::new();
    for v in real_roots(&quartic) {
        if v <= 0.0 || !v.is_finite() {
            continue;
        }
        let denominator = eval(&den, v);
        if denominator.abs() < 1e-12 * b2 {
            continue;
        }
        let u = eval(&num, v) / denominator;
        let s1_sq = b2 / (1.0 + v * v - 2.0 * v * cos_beta);
        if u <= 0.0 || !(s1_sq.is_finite() && s1_sq > 0.0) {
            continue;
        }
        let s1 = s1_sq.sqrt();
        let camera = [f[0] * s1, f[1] * (u * s1), f[2] * (v * s1)];
        // A root near a double root of the quartic can be inexact: keep only poses that reproduce
        // the bearings.
        if let Some(sim) = umeyama(points, &camera, false)
            && (0..3).all(|k| {
                (sim.rotation * points[k] + sim.translation)
                    .try_normalize(1e-12)
                    .is_some_and(|b| (b - f[k]).norm() < 1e-6)
            })
        {
            poses.push((sim.rotation, sim.translation));
        }
    }
    poses
}

/// Settings of [`pose_from_points`].
#[derive(Clone, Debug)]
pub struct PnpParams {
    /// Inlier threshold on the reprojection error, pixels.
    pub max_error_px: f64,
    /// Focal length in pixels (turns normalised errors into pixels).
    pub focal: f64,
    /// Samples at least and at most; in between, stop once an all-inlier sample has been drawn with
    /// probability `confidence`.
    pub min_iterations: usize,
    pub max_iterations: usize,
    pub confidence: f64,
    pub seed: u64,
}

/// A full camera pose from [`pose_from_points`] and its inliers (ascending).
#[derive(Clone, Debug)]
pub struct PnpPose {
    pub pose: Pose,
    pub inliers: Vec<usize>,
}

/// Full 6-DoF pose (world-to-camera) of a camera that sees the 3-D `points` at normalised image
/// coordinates `observations`: RANSAC over three-point samples ([`p3p`]), scored by the number of
/// correspondences that reproject within `max_error_px` in front of the camera. Needs no prior rotation,
/// so it can register an image whose averaged rotation is wrong or missing. `None` with fewer than four
/// correspondences or when no sample gives a pose with four inliers.
pub fn pose_from_points(
    points: &[Vector3<f64>],
    observations: &[[f64; 2]],
    params: &PnpParams,
) -> Option<PnpPose> {
    let n = points.len().min(observations.len());
    if n < 4 || !(params.focal.is_finite() && params.focal > 0.0) {
        return None;
    }
    let bearings: Vec<Vector3<f64>> = observations[..n]
        .iter()
        .map(|o| Vector3::new(o[0], o[1], 1.0).normalize())
        .collect();
    let threshold_sq = (params.max_error_px / params.focal).powi(2);
    let is_inlier = |rotation: &Matrix3<f64>, translation: &Vector3<f64>, k: usize| -> bool {
        let p = rotation * points[k] + translation;
        if p.z <= 1e-9 {
            return false;
        }
        let (dx, dy) = (p.x / p.z - observations[k][0], p.y / p.z - observations[k][1]);
        dx * dx + dy * dy <= threshold_sq
    };
    let inliers_of = |rotation: &Matrix3<f64>, translation: &Vector3<f64>| -> Vec<usize> {
        (0..n).filter(|&k| is_inlier(rotation, translation, k)).collect()
    };
    // Inliers when more than `beat`, else `None` (stops as soon as the rest cannot make up the gap).
    let count_beating = |rotation: &Matrix3<f64>, translation: &Vector3<f64>, beat: usize| -> Option<usize> {
        let mut count = 0;
        for k in 0..n {
            if count + (n - k) <= beat {
                return None;
            }
            count += is_inlier(rotation, translation, k) as usize;
        }
        (count > beat).then_some(count)
    };
    let mut rng = rand::rngs::StdRng::seed_from_u64(params.seed);
    let mut best: Option<PnpPose> = None;
    let mut needed = params.max_iterations;
    let mut iteration = 0;
    while iteration < needed.max(params.min_iterations).min(params.max_iterations) {
        iteration += 1;
        let a = rng.random_range(0..n);
        let b = rng.random_range(0..n);
        let c = rng.random_range(0..n);
        if a == b || b == c || a == c {
            continue;
        }
        for (rotation, translation) in p3p(
            &[points[a], points[b], points[c]],
            &[bearings[a], bearings[b], bearings[c]],
        ) {
            let beat = best.as_ref().map_or(3, |b| b.inliers.len());
            if count_beating(&rotation, &translation, beat).is_some() {
                let inliers = inliers_of(&rotation, &translation);
                needed = required_iterations(inliers.len() as f64 / n as f64, 3, params.confidence);
                best = Some(PnpPose {
                    pose: Pose {
                        rotation,
                        translation,
                    },
                    inliers,
                });
            }
        }
    }
    let mut best = best?;
    // Local refinement on the inliers: alternately the rotation that best aligns the bearings with the
    // directions to the points from the centre (Wahba's problem), and the centre for that rotation (the
    // rays' intersection), while the inlier set does not shrink.
    let mut centre = best.pose.centre();
    for _ in 0..10 {
        let mut b = Matrix3::zeros();
        for &k in &best.inliers {
            if let Some(d) = (points[k] - centre).try_normalize(1e-12) {
                b += bearings[k] * d.transpose();
            }
        }
        let svd = b.svd(true, true);
        let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
            break;
        };
        let sign = (u.determinant() * v_t.determinant()).signum();
        let rotation = u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, sign)) * v_t;
        let rays: Vec<Ray> = best
            .inliers
            .iter()
            .map(|&k| Ray {
                centre: points[k],
                direction: rotation.transpose() * bearings[k],
            })
            .collect();
        let Some(new_centre) = intersect_rays(&rays) else {
            break;
        };
        let translation = -(rotation * new_centre);
        let inliers = inliers_of(&rotation, &translation);
        if inliers.len() < best.inliers.len() {
            break;
        }
        let moved = (new_centre - centre).norm();
        centre = new_centre;
        best = PnpPose {
            pose: Pose {
                rotation,
                translation,
            },
            inliers,
        };
        if moved < 1e-9 {
            break;
        }
    }
    Some(best)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::rotation::{exp_so3, rotation_angle};

    /// `n` random points in the unit cube and their normalised image coordinates in the camera
    /// `(rotation, centre)`, with half a pixel of noise at a focal of 500.
    fn observed_points(
        rng: &mut rand::rngs::StdRng,
        rotation: &Matrix3<f64>,
        centre: &Vector3<f64>,
        n: usize,
    ) -> (Vec<Vector3<f64>>, Vec<[f64; 2]>) {
        (0..n)
            .map(|_| {
                let x = Vector3::new(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                );
                let p = rotation * (x - centre);
                let o = [
                    p.x / p.z + rng.random_range(-0.5..0.5) / 500.0,
                    p.y / p.z + rng.random_range(-0.5..0.5) / 500.0,
                ];
                (x, o)
            })
            .unzip()
    }

    #[test]
    fn finds_the_centre_among_outliers() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(4);
        let rotation = exp_so3(&Vector3::new(0.1, -0.3, 0.05));
        let centre = Vector3::new(1.0, -0.5, -6.0);
        let (points, mut observations) = observed_points(&mut rng, &rotation, &centre, 100);
        for o in observations.iter_mut().step_by(3) {
            o[0] += rng.random_range(0.05..0.2);
        }
        let params = KnownRotationParams {
            max_error_px: 3.0,
            focal: 500.0,
            iterations: 100,
            seed: 1,
        };
        let pose = centre_from_known_rotation(&rotation, &points, &observations, &params).unwrap();
        assert!(
            (pose.centre - centre).norm() < 0.05,
            "centre error {}",
            (pose.centre - centre).norm()
        );
        assert!(pose.inliers.iter().all(|k| k % 3 != 0));
        assert!(pose.inliers.len() >= 60);
        assert!(centre_from_known_rotation(&rotation, &points[..1], &observations[..1], &params).is_none());
    }

    fn random_pose(rng: &mut impl RngExt) -> (Matrix3<f64>, Vector3<f64>) {
        let rotation = exp_so3(&Vector3::new(
            rng.random_range(-1.5..1.5),
            rng.random_range(-1.5..1.5),
            rng.random_range(-1.5..1.5),
        ));
        // Camera about 5 units from the origin, looking roughly at it.
        let centre = rotation.transpose()
            * Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                -rng.random_range(4.0..6.0),
            );
        (rotation, -(rotation * centre))
    }

    #[test]
    fn real_roots_of_a_quartic() {
        // (x − 1)(x + 2)(x − 3)(x + 0.5) = x⁴ − 1.5x³ − 6x² + 3.5x + 3.
        let mut roots = real_roots(&[3.0, 3.5, -6.0, -1.5, 1.0]);
        roots.sort_by(f64::total_cmp);
        let expected = [-2.0, -0.5, 1.0, 3.0];
        assert_eq!(roots.len(), 4, "{roots:?}");
        for (r, e) in roots.iter().zip(expected) {
            assert!((r - e).abs() < 1e-9, "{roots:?}");
        }
        // x² + 1 has none; a double root (x − 2)² is found; zero polynomial gives none.
        assert!(real_roots(&[1.0, 0.0, 1.0]).is_empty());
        let double = real_roots(&[4.0, -4.0, 1.0]);
        assert!(double.iter().any(|r| (r - 2.0).abs() < 1e-6), "{double:?}");
        assert!(real_roots(&[0.0, 0.0]).is_empty());
    }

    #[test]
    fn p3p_finds_the_true_pose_among_its_solutions() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        for trial in 0..200 {
            let (rotation, translation) = random_pose(&mut rng);
            let centre = -(rotation.transpose() * translation);
            let points: [Vector3<f64>; 3] = std::array::from_fn(|_| {
                Vector3::new(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                )
            });
            let bearings = points.map(|p| (rotation * (p - centre)).normalize());
            let poses = p3p(&points, &bearings);
            assert!(poses.len() <= 4);
            let best = poses
                .iter()
                .map(|(r, t)| (rotation_angle(r, &rotation) + (t - translation).norm(), r, t))
                .min_by(|a, b| a.0.total_cmp(&b.0));
            let Some((error, ..)) = best else {
                panic!("trial {trial}: no solution");
            };
            assert!(error < 1e-6, "trial {trial}: error {error}");
            // Every solution explains the three bearings.
            for (r, t) in &poses {
                for k in 0..3 {
                    let b = (r * points[k] + t).normalize();
                    let off = (b - bearings[k]).norm();
                    assert!(off < 1e-4, "trial {trial}: bearing {k} off by {off}");
                }
            }
        }
        // Degenerate input: collinear or coincident points, zero bearings.
        let line = [Vector3::zeros(), Vector3::x(), Vector3::x() * 2.0];
        let dirs = [
            Vector3::z(),
            Vector3::new(0.1, 0.0, 1.0),
            Vector3::new(0.2, 0.0, 1.0),
        ];
        assert!(
            p3p(&line, &dirs)
                .iter()
                .all(|(r, t)| r.iter().chain(t.iter()).all(|v| v.is_finite()))
        );
        assert!(p3p(&[Vector3::zeros(); 3], &dirs).is_empty());
        assert!(p3p(&line, &[Vector3::zeros(); 3]).is_empty());
    }

    #[test]
    fn pnp_finds_the_pose_among_outliers() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(9);
        let (rotation, translation) = random_pose(&mut rng);
        let centre = -(rotation.transpose() * translation);
        let (points, mut observations) = observed_points(&mut rng, &rotation, &centre, 200);
        // 60 % outliers.
        for (k, o) in observations.iter_mut().enumerate() {
            if k % 5 < 3 {
                *o = [rng.random_range(-0.5..0.5), rng.random_range(-0.5..0.5)];
            }
        }
        let params = PnpParams {
            max_error_px: 2.0,
            focal: 500.0,
            min_iterations: 50,
            max_iterations: 5000,
            confidence: 0.999,
            seed: 3,
        };
        let pose = pose_from_points(&points, &observations, &params).expect("pose");
        let found_centre = pose.pose.centre();
        assert!(rotation_angle(&pose.pose.rotation, &rotation).to_degrees() < 0.5);
        assert!(
            (found_centre - centre).norm() < 0.05,
            "centre error {}",
            (found_centre - centre).norm()
        );
        let true_inliers = pose.inliers.iter().filter(|&&k| k % 5 >= 3).count();
        assert!(true_inliers >= 76, "{true_inliers} of 80 true inliers");
        assert!(
            pose.inliers.len() - true_inliers <= 3,
            "{} outliers accepted",
            pose.inliers.len() - true_inliers
        );
        // Too little data, bad focal: none.
        assert!(pose_from_points(&points[..3], &observations[..3], &params).is_none());
        let bad = PnpParams { focal: 0.0, ..params };
        assert!(pose_from_points(&points, &observations, &bad).is_none());
    }
}
