//! Camera-pose accuracy against reference poses (the VGGT / PoseDiffusion protocol, plus trajectory
//! figures):
//! - over all pairs `i < j` of reference images, the relative pose `T_j T_i⁻¹` of the world-to-camera
//!   matrices; RRE = geodesic angle between estimated and reference relative rotations; RTE = angle between
//!   the relative translation directions with the sign folded (`min(θ, 180° − θ)`);
//! - a pair with an unregistered image counts as a failure (RRE = RTE = 180°);
//! - RRA@τ / RTA@τ = fraction of pairs with RRE / RTE under τ; AUC@30 = histogram of `max(RRE, RTE)` in 1°
//!   bins over [0, 30], normalised by the number of pairs, cumulated and averaged over the 30 bins;
//! - camera-centre error after a Sim(3) Umeyama alignment of estimated onto reference centres (absolute,
//!   and relative to the reference cameras' extent), and the ratio of estimated to reference focal length.

use nalgebra::Vector3;
use serde::Serialize;

use crate::geometry::Pose;
use crate::geometry::rotation::rotation_angle;
use crate::geometry::umeyama::umeyama;

/// A camera's pose with its focal length (pixels) and image width, for one image.
#[derive(Clone, Copy, Debug)]
pub struct PoseSample {
    pub pose: Pose,
    pub focal: f64,
    pub width: f64,
}

impl PoseSample {
    pub fn centre(&self) -> Vector3<f64> {
        self.pose.centre()
    }
}

/// The figures of [`evaluate_poses`]. Accuracies are fractions in [0, 1].
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct PoseMetrics {
    pub reference_images: usize,
    pub registered_images: usize,
    pub pairs: usize,
    pub rra_5: f64,
    pub rra_15: f64,
    pub rta_5: f64,
    pub rta_15: f64,
    pub auc_30: f64,
    pub mean_rotation_error_deg: f64,
    pub mean_translation_error_deg: f64,
    /// Mean distance between Sim(3)-aligned estimated centres and reference centres (reference units);
    /// `None` with fewer than three registered images or a degenerate configuration.
    pub centre_error_mean: Option<f64>,
    pub centre_error_median: Option<f64>,
    /// `centre_error_mean` over the mean distance of the reference centres to their centroid.
    pub centre_error_relative: Option<f64>,
    /// Mean of estimated over reference focal length (both scaled to the reference image width).
    pub focal_ratio: Option<f64>,
}

/// Relative rotation and translation error (degrees) of one pair.
pub fn pair_errors(
    est_i: &PoseSample,
    est_j: &PoseSample,
    ref_i: &PoseSample,
    ref_j: &PoseSample,
) -> (f64, f64) {
    let rel = |a: &PoseSample, b: &PoseSample| {
        let r = b.pose.rotation * a.pose.rotation.transpose();
        (r, b.pose.translation - r * a.pose.translation)
    };
    let (re, te) = rel(est_i, est_j);
    let (rr, tr) = rel(ref_i, ref_j);
    let rre = rotation_angle(&re, &rr).to_degrees();
    let rte = match (te.try_normalize(1e-15), tr.try_normalize(1e-15)) {
        (Some(a), Some(b)) => {
            let theta = a.dot(&b).clamp(-1.0, 1.0).acos().to_degrees();
            theta.min(180.0 - theta)
        }
        // A zero baseline has no direction: count it as a failure.
        _ => 90.0,
    };
    (rre, rte)
}

/// AUC of `max(RRE, RTE)` up to `max_threshold` degrees with 1° bins (the VGGT definition).
pub fn auc(max_errors: &[f64], max_threshold: usize) -> f64 {
    if max_errors.is_empty() || max_threshold == 0 {
        return 0.0;
    }
    // np.histogram(bins = 0..=T): bin k holds [k, k+1), the last bin is closed at T.
    let mut hist = vec![0usize; max_threshold];
    for &e in max_errors {
        if e < 0.0 || e.is_nan() || e > max_threshold as f64 {
            continue;
        }
        let bin = (e.floor() as usize).min(max_threshold - 1);
        hist[bin] += 1;
    }
    let n = max_errors.len() as f64;
    let mut cumulative = 0.0;
    let mut total = 0.0;
    for h in hist {
        cumulative += h as f64 / n;
        total += cumulative;
    }
    total / max_threshold as f64
}

/// Scores `estimated[k]` (None = not registered) against `reference[k]`.
pub fn evaluate_poses(estimated: &[Option<PoseSample>], reference: &[PoseSample]) -> PoseMetrics {
    let n = reference.len().min(estimated.len());
    let mut rre = Vec::new();
    let mut rte = Vec::new();
    for i in 0..n {
        for j in i + 1..n {
            let (r, t) = match (estimated[i], estimated[j]) {
                (Some(ei), Some(ej)) => pair_errors(&ei, &ej, &reference[i], &reference[j]),
                _ => (180.0, 180.0),
            };
            rre.push(r);
            rte.push(t);
        }
    }
    let pairs = rre.len();
    let frac = |v: &[f64], tau: f64| {
        if v.is_empty() {
            0.0
        } else {
            v.iter().filter(|&&e| e < tau).count() as f64 / v.len() as f64
        }
    };
    let mean = |v: &[f64]| {
        if v.is_empty() {
            0.0
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    };
    let max_errors: Vec<f64> = rre.iter().zip(&rte).map(|(a, b)| a.max(*b)).collect();

    let registered: Vec<usize> = (0..n).filter(|&k| estimated[k].is_some()).collect();
    let est_centres: Vec<Vector3<f64>> = registered
        .iter()
        .map(|&k| estimated[k].unwrap().centre())
        .collect();
    let ref_centres: Vec<Vector3<f64>> = registered.iter().map(|&k| reference[k].centre()).collect();
    let (mut centre_error_mean, mut centre_error_median, mut centre_error_relative) = (None, None, None);
    if let Some(sim) = umeyama(&est_centres, &ref_centres, true) {
        let mut errors: Vec<f64> = est_centres
            .iter()
            .zip(&ref_centres)
            .map(|(e, r)| (sim.transform_point(e) - r).norm())
            .collect();
        errors.sort_by(f64::total_cmp);
        let m = mean(&errors);
        centre_error_mean = Some(m);
        centre_error_median = Some(errors[errors.len() / 2]);
        let all_ref: Vec<Vector3<f64>> = reference[..n].iter().map(PoseSample::centre).collect();
        let centroid = all_ref.iter().sum::<Vector3<f64>>() / n as f64;
        let extent = all_ref.iter().map(|c| (c - centroid).norm()).sum::<f64>() / n as f64;
        if extent > 0.0 {
            centre_error_relative = Some(m / extent);
        }
    }
    let focal_ratio = (!registered.is_empty()).then(|| {
        registered
            .iter()
            .map(|&k| {
                let e = estimated[k].unwrap();
                let r = reference[k];
                (e.focal * r.width / e.width) / r.focal
            })
            .sum::<f64>()
            / registered.len() as f64
    });
    PoseMetrics {
        reference_images: n,
        registered_images: registered.len(),
        pairs,
        rra_5: frac(&rre, 5.0),
        rra_15: frac(&rre, 15.0),
        rta_5: frac(&rte, 5.0),
        rta_15: frac(&rte, 15.0),
        auc_30: auc(&max_errors, 30),
        mean_rotation_error_deg: mean(&rre),
        mean_translation_error_deg: mean(&rte),
        centre_error_mean,
        centre_error_median,
        centre_error_relative,
        focal_ratio,
    }
}

/// A human-readable table of the metrics.
pub fn format_table(m: &PoseMetrics) -> String {
    let opt = |v: Option<f64>, digits: usize| v.map_or("n/a".to_string(), |v| format!("{v:.digits$}"));
    [
        format!(
            "{:<28}{}/{}",
            "registered images", m.registered_images, m.reference_images
        ),
        format!("{:<28}{}", "pairs", m.pairs),
        format!("{:<28}{:.4}", "RRA@5", m.rra_5),
        format!("{:<28}{:.4}", "RRA@15", m.rra_15),
        format!("{:<28}{:.4}", "RTA@5", m.rta_5),
        format!("{:<28}{:.4}", "RTA@15", m.rta_15),
        format!("{:<28}{:.4}", "AUC@30", m.auc_30),
        format!(
            "{:<28}{:.3}",
            "mean rotation error (deg)", m.mean_rotation_error_deg
        ),
        format!(
            "{:<28}{:.3}",
            "mean translation error (deg)", m.mean_translation_error_deg
        ),
        format!(
            "{:<28}{}",
            "centre error mean (Sim3)",
            opt(m.centre_error_mean, 5)
        ),
        format!("{:<28}{}", "centre error median", opt(m.centre_error_median, 5)),
        format!(
            "{:<28}{}",
            "centre error / extent",
            opt(m.centre_error_relative, 5)
        ),
        format!("{:<28}{}", "focal ratio (est/ref)", opt(m.focal_ratio, 4)),
    ]
    .join("\n")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::rotation::exp_so3;

    fn ring(n: usize) -> Vec<PoseSample> {
        (0..n)
            .map(|k| {
                let a = k as f64 * 0.4;
                let rotation = exp_so3(&Vector3::new(0.0, a, 0.1));
                let centre = Vector3::new(3.0 * a.sin(), 0.2, -3.0 * a.cos());
                PoseSample {
                    pose: Pose::from_centre(rotation, centre),
                    focal: 500.0,
                    width: 400.0,
                }
            })
            .collect()
    }

    #[test]
    fn perfect_poses_up_to_similarity_score_one() {
        let reference = ring(6);
        // The same cameras in another similarity frame: x' = 2 Q x + d, with the image at double width.
        let q = exp_so3(&Vector3::new(0.5, -0.2, 1.0));
        let d = Vector3::new(1.0, 2.0, 3.0);
        let estimated: Vec<Option<PoseSample>> = reference
            .iter()
            .map(|p| {
                let rotation = p.pose.rotation * q.transpose();
                let centre = 2.0 * q * p.centre() + d;
                Some(PoseSample {
                    pose: Pose::from_centre(rotation, centre),
                    focal: 1000.0,
                    width: 800.0,
                })
            })
            .collect();
        let m = evaluate_poses(&estimated, &reference);
        assert_eq!(m.pairs, 15);
        assert!((m.auc_30 - 1.0).abs() < 1e-12 && m.rra_5 == 1.0 && m.rta_5 == 1.0);
        assert!(m.centre_error_mean.unwrap() < 1e-9);
        assert!((m.focal_ratio.unwrap() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn unregistered_images_fail_their_pairs_and_auc_follows_the_histogram() {
        let reference = ring(5);
        let mut estimated: Vec<Option<PoseSample>> = reference.iter().copied().map(Some).collect();
        estimated[4] = None;
        let m = evaluate_poses(&estimated, &reference);
        // 4 of 10 pairs involve the missing image.
        assert!((m.rra_15 - 0.6).abs() < 1e-12);
        assert!((m.auc_30 - 0.6).abs() < 1e-12);
        assert_eq!(m.registered_images, 4);
        // Hand-computed AUC: errors 0.5° and 10.5° → bins 0 and 10; cumulative fractions 0.5 for
        // bins 0..9 and 1.0 for 10..29: (10·0.5 + 20·1) / 30.
        assert!((auc(&[0.5, 10.5], 30) - 25.0 / 30.0).abs() < 1e-12);
        assert!((auc(&[30.0], 30) - 1.0 / 30.0).abs() < 1e-12);
        assert_eq!(auc(&[31.0, 180.0], 30), 0.0);
    }

    #[test]
    fn translation_error_is_sign_folded_and_rotation_error_is_exact() {
        let reference = ring(2);
        let mut flipped = reference.clone();
        // Reverse the baseline of camera 1 around camera 0 (same rotation): 180° → folded to 0°.
        let c0 = reference[0].centre();
        let c1 = 2.0 * c0 - reference[1].centre();
        flipped[1].pose = Pose::from_centre(flipped[1].pose.rotation, c1);
        let (_, rte) = pair_errors(&flipped[0], &flipped[1], &reference[0], &reference[1]);
        assert!(rte < 1e-6);
        let mut rotated = reference.clone();
        rotated[1].pose.rotation =
            exp_so3(&Vector3::new(0.0, 0.0, 10f64.to_radians())) * rotated[1].pose.rotation;
        let (rre, _) = pair_errors(&rotated[0], &rotated[1], &reference[0], &reference[1]);
        assert!((rre - 10.0).abs() < 1e-9);
    }
}
