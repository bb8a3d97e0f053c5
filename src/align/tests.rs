use super::*;
use crate::geometry::rotation::exp_so3;
use rand::{RngExt, SeedableRng};

/// Cameras on an arc looking at a cloud of points, with exact matches between all pairs.
fn scene(rng: &mut impl RngExt, cameras: usize) -> (Vec<Pose>, SharedIntrinsics, Vec<PixelMatches>) {
    let intrinsics = SharedIntrinsics {
        focal: 300.0,
        cx: 160.0,
        cy: 120.0,
        width: 320,
        height: 240,
    };
    let poses: Vec<Pose> = (0..cameras)
        .map(|k| {
            let a = 0.15 * k as f64;
            Pose::looking_at_origin(Vector3::new(
                4.0 * a.sin(),
                0.8 * (k % 3) as f64 - 0.8,
                -4.0 * a.cos(),
            ))
        })
        .collect();
    let points: Vec<Vector3<f64>> = (0..120)
        .map(|_| {
            Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            )
        })
        .collect();
    let project = |p: &Pose, x: &Vector3<f64>| {
        let c = p.rotation * x + p.translation;
        [
            intrinsics.focal * c.x / c.z + intrinsics.cx,
            intrinsics.focal * c.y / c.z + intrinsics.cy,
        ]
    };
    let mut matches = Vec::new();
    for i in 0..cameras {
        for j in i + 1..cameras {
            matches.push(PixelMatches {
                i,
                j,
                points_i: points.iter().map(|x| project(&poses[i], x)).collect(),
                points_j: points.iter().map(|x| project(&poses[j], x)).collect(),
            });
        }
    }
    (poses, intrinsics, matches)
}

#[test]
fn epipolar_distance_gradient_matches_finite_differences() {
    let pi = Pose {
        rotation: exp_so3(&Vector3::new(0.1, 0.2, -0.1)),
        translation: Vector3::new(0.3, -0.2, 1.0),
    };
    let pj = Pose {
        rotation: exp_so3(&Vector3::new(-0.2, 0.1, 0.3)),
        translation: Vector3::new(-0.5, 0.4, 0.8),
    };
    let fm = fundamental(&pi, &pj, 300.0, 160.0, 120.0);
    let (xi, xj) = ([100.0, 80.0], [140.0, 130.0]);
    let (d, g) = symmetric_epipolar_distance(&fm, &xi, &xj);
    assert!(d > 1.0);
    for r in 0..3 {
        for c in 0..3 {
            let h = 1e-6 * fm[(r, c)].abs().max(1e-9);
            let mut plus = fm;
            plus[(r, c)] += h;
            let mut minus = fm;
            minus[(r, c)] -= h;
            let numeric = (symmetric_epipolar_distance(&plus, &xi, &xj).0
                - symmetric_epipolar_distance(&minus, &xi, &xj).0)
                / (2.0 * h);
            let tol = 1e-5 * numeric.abs().max(g[(r, c)].abs()).max(1.0);
            assert!(
                (numeric - g[(r, c)]).abs() < tol,
                "F[{r},{c}]: analytic {} numeric {numeric}",
                g[(r, c)]
            );
        }
    }
}

#[test]
fn loss_gradient_matches_finite_differences() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    let (mut poses, _, matches) = scene(&mut rng, 4);
    for p in poses.iter_mut().skip(1) {
        let omega = Vector3::new(
            rng.random_range(-0.03..0.03),
            rng.random_range(-0.03..0.03),
            rng.random_range(-0.03..0.03),
        );
        p.rotation = exp_so3(&omega) * p.rotation;
        p.translation += Vector3::new(rng.random_range(-0.1..0.1), rng.random_range(-0.1..0.1), 0.05);
    }
    let refs: Vec<&PixelMatches> = matches.iter().collect();
    // d = |a|·c is not differentiable where a match lies exactly on its epipolar line (ε smooths a
    // ~1e-4 px band), so matches within 0.05 px of it get weight 0 and finite differences stay valid.
    let weights: Vec<Vec<f64>> = matches
        .iter()
        .map(|m| {
            let fm = fundamental(&poses[m.i], &poses[m.j], 290.0, 0.52 * 320.0, 0.48 * 240.0);
            (0..m.points_i.len())
                .map(|k| {
                    let d = symmetric_epipolar_distance(&fm, &m.points_i[k], &m.points_j[k]).0;
                    if d < 0.05 {
                        0.0
                    } else {
                        0.5 + (k % 3) as f64 * 0.25
                    }
                })
                .collect()
        })
        .collect();
    let weight_sum = weights.iter().flatten().sum();
    let problem = Problem {
        pairs: refs,
        weights,
        weight_sum,
        width: 320.0,
        height: 240.0,
        diagonal: 400.0,
    };
    let params = Params {
        quaternions: poses.iter().map(|p| quaternion_of(&p.rotation) * 1.3).collect(),
        translations: poses.iter().map(|p| p.translation).collect(),
        log_focal: 290f64.ln(),
        principal: [0.52, 0.48],
    };
    let (_, grad) = problem.loss_and_gradient(&params);
    let analytic = flatten_gradient(&grad);
    let base = flatten(&params);
    let n = poses.len();
    let mut checked = 0;
    for k in 0..base.len() {
        let h = 1e-6;
        let mut plus = base.clone();
        plus[k] += h;
        let mut minus = base.clone();
        minus[k] -= h;
        let numeric = (problem.loss_and_gradient(&unflatten(&plus, n)).0
            - problem.loss_and_gradient(&unflatten(&minus, n)).0)
            / (2.0 * h);
        let tol = 1e-4 * numeric.abs().max(analytic[k].abs()).max(1e-3);
        assert!(
            (numeric - analytic[k]).abs() < tol,
            "parameter {k}: analytic {} numeric {numeric}",
            analytic[k]
        );
        checked += 1;
    }
    assert_eq!(checked, 7 * n + 3);
}

#[test]
fn histogram_weights_follow_bin_frequencies() {
    // At the reference resolution bins are 0.2 px wide. Three errors share bin 0, one is in bin 5,
    // one is at 20 px (weight 0).
    let errors = [0.05, 0.1, 0.15, 1.05, 20.0];
    let w = histogram_weights(&errors, 1.0);
    // Raw weights 3/5, 3/5, 3/5, 1/5, 0 with mean 2/5: normalised 1.5, 1.5, 1.5, 0.5, 0.
    let expected = [1.5, 1.5, 1.5, 0.5, 0.0];
    for (a, b) in w.iter().zip(expected) {
        assert!((a - b).abs() < 1e-12, "{w:?}");
    }
    // At twice the resolution the range and bins double: 20 px falls in the last-but-half bin.
    let w2 = histogram_weights(&[0.1, 0.3, 20.0, 40.0], 2.0);
    assert!(w2[0] > 0.0 && w2[0] == w2[1] && w2[2] > 0.0 && w2[3] == 0.0);
    assert!(histogram_weights(&[25.0, 30.0], 1.0).iter().all(|&w| w == 0.0));
}

#[test]
fn learning_rate_rule_and_cosine_schedule() {
    assert_eq!(base_learning_rate(8.0, 1.0), 1e-2);
    assert_eq!(base_learning_rate(7.5, 1.0), 1e-3);
    assert_eq!(base_learning_rate(2.5, 1.0), 1e-3);
    assert_eq!(base_learning_rate(2.4, 1.0), 5e-4);
    // Thresholds scale with the resolution: 10 px at twice the resolution is 5 px at 518.
    assert_eq!(base_learning_rate(10.0, 2.0), 1e-3);
    assert_eq!(base_learning_rate(16.0, 2.0), 1e-2);
    assert!((cosine_learning_rate(1e-2, 0, 300) - 1e-2).abs() < 1e-15);
    assert!((cosine_learning_rate(1e-2, 150, 300) - 5.5e-3).abs() < 1e-12);
    assert!((cosine_learning_rate(1e-2, 300, 300) - 1e-3).abs() < 1e-15);
}

#[test]
fn alignment_reduces_epipolar_error_of_perturbed_cameras() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(9);
    let (truth, intrinsics, matches) = scene(&mut rng, 6);
    let mut poses = truth.clone();
    for p in poses.iter_mut().skip(1) {
        let omega = Vector3::new(
            rng.random_range(-0.01..0.01),
            rng.random_range(-0.01..0.01),
            rng.random_range(-0.01..0.01),
        );
        p.rotation = exp_so3(&omega) * p.rotation;
        p.translation += Vector3::new(rng.random_range(-0.05..0.05), rng.random_range(-0.05..0.05), 0.0);
    }
    let start = SharedIntrinsics {
        focal: 290.0,
        ..intrinsics
    };
    let result = global_alignment(
        &poses,
        start,
        &matches,
        &AlignOptions {
            scene_scale: 4.0,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(result.pairs_used, 12);
    assert!(
        result.final_median_error < 0.5 * result.initial_median_error,
        "{} → {}",
        result.initial_median_error,
        result.final_median_error
    );
    assert!(result.losses.last().unwrap() < &(0.5 * result.losses[0]));
    assert!(result.final_loss < 0.5 * result.losses[0]);
    // The histogram weights: one per input match, mean 1 over the matches used.
    assert_eq!(result.match_weights.len(), matches.len());
    for (w, m) in result.match_weights.iter().zip(&matches) {
        assert_eq!(w.len(), m.points_i.len());
    }
    // Unused pairs weigh 0, so the sum is the number of matches used.
    let sum: f64 = result.match_weights.iter().flatten().sum();
    assert!((sum / result.matches_used as f64 - 1.0).abs() < 1e-9, "{sum}");
    // Relative rotations get closer to the truth.
    let rel_error = |p: &[Pose]| -> f64 {
        (1..p.len())
            .map(|k| {
                rotation_angle(
                    &(p[k].rotation * p[0].rotation.transpose()),
                    &(truth[k].rotation * truth[0].rotation.transpose()),
                )
            })
            .sum::<f64>()
    };
    assert!(rel_error(&result.poses) < rel_error(&poses));
    // No pair under the rotation limit: nothing to do.
    assert!(
        global_alignment(
            &poses,
            start,
            &matches,
            &AlignOptions {
                max_pair_rotation_deg: 0.0,
                ..Default::default()
            }
        )
        .is_none()
    );
}
