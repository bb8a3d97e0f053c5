//! Self-calibration of one shared focal length from the fundamental matrices of many image pairs (the
//! view-graph calibration of GLOMAP, after Sweeney et al. 2015 and Fetzer et al. 2020).
//!
//! A fundamental matrix `F` on pixels and the true intrinsics `K` give an essential matrix `Kᵀ F K`, whose
//! two non-zero singular values are equal. With one shared focal `f` and the principal point at the image
//! centre, each pair scores a candidate `f` by how far `Kᵀ F K` is from that; the robust sum over all pairs
//! is minimised by a log-spaced scan and a golden-section refinement. The estimate says whether the pairs
//! constrain it: when the optical axes of a pair meet (an orbit around an object), the focal cannot be
//! recovered from that pair, and when all pairs are so the cost is flat and the prior is kept.

use nalgebra::{Matrix3, Vector2};

use super::essential::epipolar_least_squares;
use super::ransac::{Estimator, RansacParams, lo_msac};

/// Smallest and largest focal length searched, as multiples of the longer image side (fields of view of
/// about 160° and 10° across it).
const SEARCH_RANGE: (f64, f64) = (0.2, 6.0);

/// Scan steps over the search range (log-spaced, about 1.7 % apart).
const SCAN_STEPS: usize = 200;

/// Scale of the Cauchy loss on a pair's singular-value gap: pairs whose gap stays above it for every
/// focal (wrong matches, a wrong `F`) add about the same to every candidate and so do not move the
/// minimum (GLOMAP uses 0.01 on a similar measure).
const LOSS_SCALE: f64 = 0.02;

/// The focal is taken as determined when the robust cost a factor of [`CONSTRAINT_FACTOR`] away on either
/// side exceeds the minimum by at least [`MIN_COST_RISE`] per unit of pair weight. Pairs that disagree
/// everywhere (wrong matches, look-alike structure) add about the same cost at every focal, so the rise,
/// unlike the ratio of the costs, does not depend on how many of them there are; a degenerate set (the
/// optical axes of every pair meeting, as in an orbit) rises by under a tenth of this.
const CONSTRAINT_FACTOR: f64 = 1.25;
const MIN_COST_RISE: f64 = 0.1;

/// Fewest pairs for an estimate.
pub const MIN_CALIBRATION_PAIRS: usize = 5;

/// The normalised eight-point fundamental matrix on pixel coordinates, rank 2 (Hartley's normalisation):
/// `[b 1] F [a 1]ᵀ = 0`. `None` when underdetermined or degenerate.
pub fn fundamental_eight_point(a: &[Vector2<f64>], b: &[Vector2<f64>]) -> Option<Matrix3<f64>> {
    if a.len() < 8 || a.len() != b.len() {
        return None;
    }
    let ta = normalising_transform(a)?;
    let tb = normalising_transform(b)?;
    let normalised =
        |t: (f64, f64, f64), p: &Vector2<f64>| Vector2::new(t.0 * (p.x - t.1), t.0 * (p.y - t.2));
    let f = epipolar_least_squares(
        a.iter()
            .zip(b)
            .map(|(pa, pb)| (normalised(ta, pa), normalised(tb, pb))),
    )?;
    let svd = f.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let s = svd.singular_values;
    let rank2 = u * Matrix3::from_diagonal(&nalgebra::Vector3::new(s[0], s[1], 0.0)) * vt;
    let to_matrix =
        |t: (f64, f64, f64)| Matrix3::new(t.0, 0.0, -t.0 * t.1, 0.0, t.0, -t.0 * t.2, 0.0, 0.0, 1.0);
    let denormalised = to_matrix(tb).transpose() * rank2 * to_matrix(ta);
    let norm = denormalised.norm();
    (norm.is_finite() && norm > 0.0).then(|| denormalised / norm)
}

/// `(scale, mean x, mean y)` moving the points' centroid to the origin at a mean distance of √2.
fn normalising_transform(points: &[Vector2<f64>]) -> Option<(f64, f64, f64)> {
    let n = points.len() as f64;
    let (mx, my) = points
        .iter()
        .fold((0.0, 0.0), |(x, y), p| (x + p.x / n, y + p.y / n));
    let mean_distance = points.iter().map(|p| (p.x - mx).hypot(p.y - my)).sum::<f64>() / n;
    (mean_distance > 1e-12).then(|| (std::f64::consts::SQRT_2 / mean_distance, mx, my))
}

struct FundamentalEstimator<'a> {
    a: &'a [Vector2<f64>],
    b: &'a [Vector2<f64>],
}

impl Estimator for FundamentalEstimator<'_> {
    type Model = Matrix3<f64>;
    fn sample_size(&self) -> usize {
        8
    }
    fn len(&self) -> usize {
        self.a.len()
    }
    fn fit_minimal(&self, sample: &[usize], models: &mut Vec<Matrix3<f64>>) {
        self.fit_nonminimal(sample)
            .into_iter()
            .for_each(|f| models.push(f));
    }
    fn fit_nonminimal(&self, indices: &[usize]) -> Option<Matrix3<f64>> {
        let a: Vec<Vector2<f64>> = indices.iter().map(|&i| self.a[i]).collect();
        let b: Vec<Vector2<f64>> = indices.iter().map(|&i| self.b[i]).collect();
        fundamental_eight_point(&a, &b)
    }
    fn error_sq(&self, model: &Matrix3<f64>, i: usize) -> f64 {
        super::essential::sampson_error_sq(model, &self.a[i], &self.b[i])
    }
}

/// An uncalibrated two-view geometry: the fundamental matrix and its inliers.
#[derive(Clone, Debug)]
pub struct FundamentalGeometry {
    pub fundamental: Matrix3<f64>,
    pub inliers: Vec<usize>,
}

/// The fundamental matrix of pixel correspondences `a[k] ↔ b[k]` by LO-MSAC over eight-point samples on the
/// Sampson distance in pixels; `None` below `params.min_inliers` or `params.min_inlier_ratio`.
pub fn estimate_fundamental(
    a: &[Vector2<f64>],
    b: &[Vector2<f64>],
    params: &RansacParams,
) -> Option<FundamentalGeometry> {
    if a.len() != b.len() {
        return None;
    }
    let result = lo_msac(&FundamentalEstimator { a, b }, params.max_error_px, params)?;
    let min_count = params
        .min_inliers
        .max((params.min_inlier_ratio * a.len() as f64).ceil() as usize)
        .max(8);
    (result.inliers.len() >= min_count).then_some(FundamentalGeometry {
        fundamental: result.model,
        inliers: result.inliers,
    })
}

/// How far `Kᵀ F K` is from an essential matrix for the focal `f` and principal point `(cx, cy)`:
/// `(σ₁ − σ₂) / (σ₁ + σ₂)` of its two largest singular values, 0 for an exact essential matrix, 1 at worst.
pub fn essential_gap(fundamental: &Matrix3<f64>, focal: f64, cx: f64, cy: f64) -> f64 {
    let k = Matrix3::new(focal, 0.0, cx, 0.0, focal, cy, 0.0, 0.0, 1.0);
    let e = k.transpose() * fundamental * k;
    let mut s: [f64; 3] = e.singular_values().into();
    s.sort_by(|x, y| y.total_cmp(x));
    let sum = s[0] + s[1];
    if !(sum.is_finite() && sum > 0.0) {
        return 1.0;
    }
    (s[0] - s[1]) / sum
}

/// A fundamental matrix and how much it counts (its inlier count).
#[derive(Clone, Debug)]
pub struct WeightedFundamental {
    pub fundamental: Matrix3<f64>,
    pub weight: f64,
}

/// The outcome of [`calibrate_shared_focal`].
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct FocalCalibration {
    /// The focal length in pixels minimising the robust cost.
    pub focal: f64,
    /// Whether the cost rises clearly on both sides of it, so the pairs determine the focal.
    pub constrained: bool,
    /// Robust cost at the minimum and a factor of 1.25 below and above it (normalised by the weights).
    pub cost: f64,
    pub cost_below: f64,
    pub cost_above: f64,
    /// Pairs whose gap at the estimate is under the loss scale (the pairs that agree with it).
    pub agreeing_pairs: usize,
    pub pairs: usize,
}

/// The shared focal length of images `width × height` (principal point at the centre) that makes the most
/// pairs' `Kᵀ F K` essential. `None` with fewer than [`MIN_CALIBRATION_PAIRS`] pairs.
pub fn calibrate_shared_focal(
    pairs: &[WeightedFundamental],
    width: u32,
    height: u32,
) -> Option<FocalCalibration> {
    if pairs.len() < MIN_CALIBRATION_PAIRS {
        return None;
    }
    let (cx, cy) = (width as f64 / 2.0, height as f64 / 2.0);
    let side = width.max(height) as f64;
    let total_weight: f64 = pairs.iter().map(|p| p.weight).sum();
    if total_weight.is_nan() || total_weight <= 0.0 {
        return None;
    }
    let cost = |focal: f64| {
        pairs
            .iter()
            .map(|p| {
                let g = essential_gap(&p.fundamental, focal, cx, cy) / LOSS_SCALE;
                p.weight * (1.0 + g * g).ln()
            })
            .sum::<f64>()
            / total_weight
    };
    let (lo, hi) = (SEARCH_RANGE.0.ln(), SEARCH_RANGE.1.ln());
    let step = (hi - lo) / (SCAN_STEPS - 1) as f64;
    let scan: Vec<(f64, f64)> = (0..SCAN_STEPS)
        .map(|k| {
            let log_f = lo + step * k as f64;
            (log_f, cost(side * log_f.exp()))
        })
        .collect();
    let best = (0..SCAN_STEPS).min_by(|&a, &b| scan[a].1.total_cmp(&scan[b].1))?;
    // Golden-section search in log focal over the neighbouring scan steps.
    let (mut a, mut b) = (scan[best].0 - step, scan[best].0 + step);
    let g = (5f64.sqrt() - 1.0) / 2.0;
    let at = |log_f: f64| cost(side * log_f.exp());
    let (mut c, mut d) = (b - g * (b - a), a + g * (b - a));
    let (mut fc, mut fd) = (at(c), at(d));
    for _ in 0..40 {
        if fc < fd {
            b = d;
            (d, fd) = (c, fc);
            c = b - g * (b - a);
            fc = at(c);
        } else {
            a = c;
            (c, fc) = (d, fd);
            d = a + g * (b - a);
            fd = at(d);
        }
    }
    let focal = side * ((a + b) / 2.0).exp();
    let minimum = cost(focal);
    let cost_below = cost(focal / CONSTRAINT_FACTOR);
    let cost_above = cost(focal * CONSTRAINT_FACTOR);
    let constrained = cost_below.min(cost_above) - minimum >= MIN_COST_RISE
        && focal > side * SEARCH_RANGE.0 * 1.05
        && focal < side * SEARCH_RANGE.1 / 1.05;
    let agreeing_pairs = pairs
        .iter()
        .filter(|p| essential_gap(&p.fundamental, focal, cx, cy) < LOSS_SCALE)
        .count();
    Some(FocalCalibration {
        focal,
        constrained,
        cost: minimum,
        cost_below,
        cost_above,
        agreeing_pairs,
        pairs: pairs.len(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::essential::{essential_from_pose, fundamental_from_essential};
    use nalgebra::{Rotation3, Vector3};
    use rand::{RngExt, SeedableRng, rngs::StdRng};

    fn project(k: [f64; 4], r: &Matrix3<f64>, t: &Vector3<f64>, x: &Vector3<f64>) -> Option<Vector2<f64>> {
        let c = r * x + t;
        (c.z > 0.1).then(|| Vector2::new(k[0] * c.x / c.z + k[2], k[1] * c.y / c.z + k[3]))
    }

    /// Pixel correspondences of a random pair of cameras looking at a cloud in front of camera a, with
    /// Gaussian pixel noise.
    fn synthetic_pair(
        rng: &mut StdRng,
        k: [f64; 4],
        noise_px: f64,
    ) -> (Vec<Vector2<f64>>, Vec<Vector2<f64>>, Matrix3<f64>) {
        let axis = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-0.3..0.3),
        );
        let r = *Rotation3::from_scaled_axis(axis.normalize() * rng.random_range(0.05..0.35)).matrix();
        let t = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-0.5..0.5),
            rng.random_range(-0.3..0.3),
        )
        .normalize();
        let (mut a, mut b) = (Vec::new(), Vec::new());
        let gauss = |rng: &mut StdRng| {
            let (u, v): (f64, f64) = (rng.random_range(1e-9..1.0), rng.random_range(0.0..1.0));
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        };
        while a.len() < 300 {
            let x = Vector3::new(
                rng.random_range(-2.0..2.0),
                rng.random_range(-1.5..1.5),
                rng.random_range(3.0..8.0),
            );
            let (Some(pa), Some(pb)) = (
                project(k, &Matrix3::identity(), &Vector3::zeros(), &x),
                project(k, &r, &t, &x),
            ) else {
                continue;
            };
            let inside = |p: &Vector2<f64>| p.x >= 0.0 && p.y >= 0.0 && p.x < 2.0 * k[2] && p.y < 2.0 * k[3];
            if inside(&pa) && inside(&pb) {
                a.push(pa + Vector2::new(gauss(rng), gauss(rng)) * noise_px);
                b.push(pb + Vector2::new(gauss(rng), gauss(rng)) * noise_px);
            }
        }
        let f = fundamental_from_essential(&essential_from_pose(&r, &t), k, k);
        (a, b, f)
    }

    #[test]
    fn eight_point_fundamental_satisfies_the_epipolar_constraint() {
        let mut rng = StdRng::seed_from_u64(1);
        let k = [700.0, 700.0, 384.0, 256.0];
        let (a, b, truth) = synthetic_pair(&mut rng, k, 0.0);
        let f = fundamental_eight_point(&a, &b).unwrap();
        let worst = a
            .iter()
            .zip(&b)
            .map(|(p, q)| super::super::essential::sampson_error_sq(&f, p, q).sqrt())
            .fold(0.0, f64::max);
        assert!(worst < 1e-6, "largest Sampson error {worst} px");
        let sign = if (truth / truth.norm()).dot(&f) < 0.0 {
            -1.0
        } else {
            1.0
        };
        assert!((truth / truth.norm() - sign * f).norm() < 1e-6);
        assert!(essential_gap(&f, 700.0, 384.0, 256.0) < 1e-9);
        assert!(essential_gap(&f, 900.0, 384.0, 256.0) > 1e-3);
    }

    #[test]
    fn ransac_fundamental_rejects_wrong_matches() {
        let mut rng = StdRng::seed_from_u64(2);
        let k = [700.0, 700.0, 384.0, 256.0];
        let (mut a, mut b, _) = synthetic_pair(&mut rng, k, 0.5);
        for _ in 0..150 {
            a.push(Vector2::new(
                rng.random_range(0.0..768.0),
                rng.random_range(0.0..512.0),
            ));
            b.push(Vector2::new(
                rng.random_range(0.0..768.0),
                rng.random_range(0.0..512.0),
            ));
        }
        let g = estimate_fundamental(&a, &b, &RansacParams::default()).unwrap();
        let true_inliers = g.inliers.iter().filter(|&&i| i < 300).count();
        assert!(true_inliers >= 290, "{true_inliers} of 300 true matches kept");
        assert!(
            g.inliers.len() - true_inliers < 25,
            "{} wrong matches kept",
            g.inliers.len() - true_inliers
        );
    }

    /// The check: a known focal recovered within 1 % from noisy synthetic pairs, with a few wrong
    /// fundamental matrices among them.
    #[test]
    fn shared_focal_from_noisy_pairs_within_one_percent() {
        for (seed, focal) in [(3u64, 690.0), (4, 450.0), (5, 1100.0)] {
            let mut rng = StdRng::seed_from_u64(seed);
            let k = [focal, focal, 384.0, 256.0];
            let mut pairs = Vec::new();
            for _ in 0..30 {
                let (a, b, _) = synthetic_pair(&mut rng, k, 0.7);
                let g = estimate_fundamental(&a, &b, &RansacParams::default()).unwrap();
                pairs.push(WeightedFundamental {
                    fundamental: g.fundamental,
                    weight: g.inliers.len() as f64,
                });
            }
            for _ in 0..5 {
                let random = Matrix3::from_fn(|_, _| rng.random_range(-1.0..1.0));
                pairs.push(WeightedFundamental {
                    fundamental: random,
                    weight: 300.0,
                });
            }
            let c = calibrate_shared_focal(&pairs, 768, 512).unwrap();
            let error = (c.focal / focal - 1.0).abs();
            assert!(
                error < 0.01,
                "focal {focal}: estimated {:.1} ({:.2} %)",
                c.focal,
                100.0 * error
            );
            assert!(c.constrained, "{c:?}");
        }
    }

    /// Cameras on a circle all looking at its centre: every pair's optical axes meet, the focal cannot be
    /// recovered, and the estimate must say so rather than return a number.
    #[test]
    fn orbit_with_meeting_axes_is_reported_unconstrained() {
        let mut rng = StdRng::seed_from_u64(6);
        let focal = 800.0;
        let k = [focal, focal, 400.0, 400.0];
        let points: Vec<Vector3<f64>> = (0..400)
            .map(|_| {
                Vector3::new(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                )
            })
            .collect();
        let cameras: Vec<(Matrix3<f64>, Vector3<f64>)> = (0..8)
            .map(|i| {
                let angle = i as f64 * 0.4;
                let pose = crate::geometry::Pose::looking_at_origin(Vector3::new(
                    4.0 * angle.cos(),
                    0.0,
                    4.0 * angle.sin(),
                ));
                (pose.rotation, pose.translation)
            })
            .collect();
        let mut pairs = Vec::new();
        for i in 0..cameras.len() {
            for j in i + 1..cameras.len() {
                let (mut a, mut b) = (Vec::new(), Vec::new());
                for x in &points {
                    if let (Some(p), Some(q)) = (
                        project(k, &cameras[i].0, &cameras[i].1, x),
                        project(k, &cameras[j].0, &cameras[j].1, x),
                    ) {
                        a.push(p + Vector2::new(rng.random_range(-0.3..0.3), rng.random_range(-0.3..0.3)));
                        b.push(q + Vector2::new(rng.random_range(-0.3..0.3), rng.random_range(-0.3..0.3)));
                    }
                }
                let g = estimate_fundamental(&a, &b, &RansacParams::default()).unwrap();
                pairs.push(WeightedFundamental {
                    fundamental: g.fundamental,
                    weight: g.inliers.len() as f64,
                });
            }
        }
        let c = calibrate_shared_focal(&pairs, 800, 800).unwrap();
        assert!(!c.constrained, "{c:?}");
    }
}
