//! Robust estimation: LO-MSAC (RANSAC scored by truncated squared error, with local optimisation by
//! non-minimal refits on the inliers of each new best model) and an adaptive number of iterations.

use rand::{RngExt, SeedableRng, rngs::StdRng};

/// Parameters of the robust two-view estimators.
#[derive(Clone, Debug)]
pub struct RansacParams {
    /// Inlier threshold on the error in pixels (Sampson distance for E, transfer distance for H).
    pub max_error_px: f64,
    /// Stop when a sample of inliers has been drawn with this probability.
    pub confidence: f64,
    /// At least this many iterations (helps low inlier ratios that look good early).
    pub min_iterations: usize,
    /// At most this many iterations (1000 finds an all-inlier sample with probability 0.99 at an inlier
    /// ratio of 0.35; each iteration costs ~20 µs, so unmatched pairs stay cheap).
    pub max_iterations: usize,
    /// Fewer inliers than this: no geometry.
    pub min_inliers: usize,
    /// Inliers over correspondences below this: no geometry.
    pub min_inlier_ratio: f64,
    /// Also fit a homography and report its inlier count (planar scenes, pure rotations).
    pub check_homography: bool,
    /// Seed of the sampler; the same input and seed always give the same result.
    pub seed: u64,
}

impl Default for RansacParams {
    /// COLMAP's two-view defaults: 4 px, confidence 0.999, at least 15 inliers and an inlier ratio of 0.25.
    fn default() -> Self {
        Self {
            max_error_px: 4.0,
            confidence: 0.999,
            min_iterations: 30,
            max_iterations: 1000,
            min_inliers: 15,
            min_inlier_ratio: 0.25,
            check_homography: true,
            seed: 0x5eed_2f1e,
        }
    }
}

/// A model family for [`lo_msac`].
pub trait Estimator {
    type Model: Clone;
    /// Correspondences in a minimal sample.
    fn sample_size(&self) -> usize;
    /// Number of data points.
    fn len(&self) -> usize;
    /// Whether there are no data points.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Models through a minimal sample (possibly several, possibly none).
    fn fit_minimal(&self, sample: &[usize], models: &mut Vec<Self::Model>);
    /// Least-squares model through many points (local optimisation); `None` when it cannot be fitted.
    fn fit_nonminimal(&self, indices: &[usize]) -> Option<Self::Model>;
    /// Squared error of point `i` under `model`, in the threshold's units squared.
    fn error_sq(&self, model: &Self::Model, i: usize) -> f64;
}

/// Result of [`lo_msac`].
#[derive(Clone, Debug)]
pub struct RansacResult<M> {
    pub model: M,
    /// Indices of the points with error under the threshold, ascending.
    pub inliers: Vec<usize>,
    /// Iterations run.
    pub iterations: usize,
}

/// Iterations needed to draw an all-inlier sample of `sample_size` with probability `confidence`.
pub fn required_iterations(inlier_ratio: f64, sample_size: usize, confidence: f64) -> usize {
    let good = inlier_ratio.clamp(0.0, 1.0).powi(sample_size as i32);
    if good >= 1.0 - 1e-12 {
        return 1;
    }
    if good <= 1e-12 {
        return usize::MAX;
    }
    let n = (1.0 - confidence).ln() / (1.0 - good).ln();
    if n.is_finite() {
        n.ceil().max(1.0) as usize
    } else {
        usize::MAX
    }
}

fn score<E: Estimator>(est: &E, model: &E::Model, threshold_sq: f64) -> (f64, usize) {
    let mut cost = 0.0;
    let mut count = 0;
    for i in 0..est.len() {
        let e = est.error_sq(model, i);
        if e < threshold_sq {
            cost += e;
            count += 1;
        } else {
            cost += threshold_sq;
        }
    }
    (cost, count)
}

fn inliers_of<E: Estimator>(est: &E, model: &E::Model, threshold_sq: f64) -> Vec<usize> {
    (0..est.len())
        .filter(|&i| est.error_sq(model, i) < threshold_sq)
        .collect()
}

/// LO-MSAC with a seeded sampler. `threshold` is in the estimator's error units. Returns the model with the
/// lowest truncated cost, its inliers and the iteration count; `None` with fewer points than a sample or when
/// no sample gives a model.
pub fn lo_msac<E: Estimator>(
    est: &E,
    threshold: f64,
    params: &RansacParams,
) -> Option<RansacResult<E::Model>> {
    let n = est.len();
    let s = est.sample_size();
    if n < s || s == 0 {
        return None;
    }
    let threshold_sq = threshold * threshold;
    let mut rng = StdRng::seed_from_u64(params.seed);
    let mut best: Option<(f64, usize, E::Model)> = None;
    let mut models = Vec::new();
    let mut sample = vec![0usize; s];
    let mut needed = params.max_iterations;
    let mut iterations = 0;
    while iterations < needed.max(params.min_iterations).min(params.max_iterations) {
        iterations += 1;
        // Distinct indices by rejection (s ≪ n in practice).
        for k in 0..s {
            loop {
                let c = rng.random_range(0..n);
                if !sample[..k].contains(&c) {
                    sample[k] = c;
                    break;
                }
            }
        }
        models.clear();
        est.fit_minimal(&sample, &mut models);
        for model in models.drain(..) {
            let (cost, count) = score(est, &model, threshold_sq);
            if best.as_ref().is_some_and(|(c, ..)| cost >= *c) {
                continue;
            }
            let (mut best_cost, mut best_count, mut best_model) = (cost, count, model);
            // Local optimisation: refit on the inliers while it lowers the cost.
            for _ in 0..4 {
                let inliers = inliers_of(est, &best_model, threshold_sq);
                if inliers.len() <= s {
                    break;
                }
                let Some(refit) = est.fit_nonminimal(&inliers) else {
                    break;
                };
                let (c, k) = score(est, &refit, threshold_sq);
                if c >= best_cost {
                    break;
                }
                (best_cost, best_count, best_model) = (c, k, refit);
            }
            needed = required_iterations(best_count as f64 / n as f64, s, params.confidence);
            best = Some((best_cost, best_count, best_model));
        }
    }
    let (_, _, model) = best?;
    let inliers = inliers_of(est, &model, threshold_sq);
    Some(RansacResult {
        model,
        inliers,
        iterations,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Lines y = a x + b through two points; tests the loop on a problem with an obvious answer.
    struct LineFit {
        points: Vec<(f64, f64)>,
    }

    impl Estimator for LineFit {
        type Model = (f64, f64);
        fn sample_size(&self) -> usize {
            2
        }
        fn len(&self) -> usize {
            self.points.len()
        }
        fn fit_minimal(&self, sample: &[usize], models: &mut Vec<(f64, f64)>) {
            let (p, q) = (self.points[sample[0]], self.points[sample[1]]);
            if (q.0 - p.0).abs() > 1e-12 {
                let a = (q.1 - p.1) / (q.0 - p.0);
                models.push((a, p.1 - a * p.0));
            }
        }
        fn fit_nonminimal(&self, idx: &[usize]) -> Option<(f64, f64)> {
            let n = idx.len() as f64;
            let (mut sx, mut sy, mut sxx, mut sxy) = (0.0, 0.0, 0.0, 0.0);
            for &i in idx {
                let (x, y) = self.points[i];
                sx += x;
                sy += y;
                sxx += x * x;
                sxy += x * y;
            }
            let d = n * sxx - sx * sx;
            (d.abs() > 1e-12).then(|| {
                let a = (n * sxy - sx * sy) / d;
                (a, (sy - a * sx) / n)
            })
        }
        fn error_sq(&self, m: &(f64, f64), i: usize) -> f64 {
            let (x, y) = self.points[i];
            (y - m.0 * x - m.1).powi(2)
        }
    }

    #[test]
    fn finds_the_line_among_outliers_deterministically() {
        let mut points = Vec::new();
        for i in 0..60 {
            let x = i as f64 * 0.1;
            let noise = ((i * 7919) % 13) as f64 / 13.0 * 0.02 - 0.01;
            points.push((x, 2.0 * x - 1.0 + noise));
        }
        for i in 0..40 {
            // Outliers spread over the plane.
            let x = ((i * 37) % 60) as f64 * 0.1;
            points.push((x, ((i * 53) % 17) as f64 - 8.0));
        }
        let est = LineFit { points };
        let params = RansacParams::default();
        let r1 = lo_msac(&est, 0.05, &params).unwrap();
        let r2 = lo_msac(&est, 0.05, &params).unwrap();
        assert_eq!(r1.inliers, r2.inliers, "same seed, same result");
        assert!(
            (r1.model.0 - 2.0).abs() < 0.01 && (r1.model.1 + 1.0).abs() < 0.03,
            "{:?}",
            r1.model
        );
        assert!(
            r1.inliers.len() >= 60 && r1.inliers.len() <= 63,
            "{}",
            r1.inliers.len()
        );
    }

    #[test]
    fn iteration_count_follows_the_standard_formula() {
        assert_eq!(required_iterations(1.0, 5, 0.999), 1);
        // log(0.001) / log(1 - 0.5^5) = 217.6
        assert_eq!(required_iterations(0.5, 5, 0.999), 218);
        assert_eq!(required_iterations(0.0, 5, 0.999), usize::MAX);
    }

    #[test]
    fn too_few_points_gives_none() {
        let est = LineFit {
            points: vec![(0.0, 0.0)],
        };
        assert!(lo_msac(&est, 0.1, &RansacParams::default()).is_none());
    }
}
