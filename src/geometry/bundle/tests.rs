use super::*;
use rand::{RngExt, SeedableRng};

/// Cameras on a circle looking at the origin, points in a cube around it.
fn synthetic(rng: &mut impl RngExt, cameras: usize, points: usize) -> BundleProblem {
    synthetic_with(rng, cameras, points, 1.0, 0.0)
}

/// [`synthetic`] with points in a cube of half-size `spread` and observations distorted by `k1`.
fn synthetic_with(
    rng: &mut impl RngExt,
    cameras: usize,
    points: usize,
    spread: f64,
    k1: f64,
) -> BundleProblem {
    let mut rotations = Vec::new();
    let mut translations = Vec::new();
    for k in 0..cameras {
        let a = k as f64 / cameras as f64 * 1.5;
        let pose = crate::geometry::Pose::looking_at_origin(Vector3::new(
            4.0 * a.sin(),
            0.3 * (k % 2) as f64,
            -4.0 * a.cos(),
        ));
        translations.push(pose.translation);
        rotations.push(pose.rotation);
    }
    let intrinsics = [500.0, 320.0, 240.0];
    let pts: Vec<Vector3<f64>> = (0..points)
        .map(|_| {
            Vector3::new(
                rng.random_range(-spread..spread),
                rng.random_range(-spread..spread),
                rng.random_range(-spread..spread),
            )
        })
        .collect();
    let mut observations = Vec::new();
    for (p, x) in pts.iter().enumerate() {
        for c in 0..cameras {
            let [u, v] = project_distorted(&rotations[c], &translations[c], intrinsics, k1, x).unwrap();
            observations.push(Observation {
                camera: c,
                point: p,
                pixel: [u, v],
            });
        }
    }
    BundleProblem {
        rotations,
        translations,
        intrinsics,
        k1,
        points: pts,
        observations,
    }
}

#[test]
fn recovers_perturbed_cameras_points_and_focal_with_outliers() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    let truth = synthetic(&mut rng, 6, 150);
    let mut problem = truth.clone();
    for o in problem.observations.iter_mut() {
        o.pixel[0] += rng.random_range(-0.5..0.5);
        o.pixel[1] += rng.random_range(-0.5..0.5);
    }
    // 5% gross outliers (30–80 px off).
    for k in (0..problem.observations.len()).step_by(20) {
        problem.observations[k].pixel[0] += rng.random_range(30.0..80.0);
    }
    for c in 1..6 {
        let omega = Vector3::new(rng.random_range(-0.02..0.02), rng.random_range(-0.02..0.02), 0.01);
        problem.rotations[c] = exp_so3(&omega) * problem.rotations[c];
        problem.translations[c] += Vector3::new(0.05, -0.05, 0.03);
    }
    for p in problem.points.iter_mut() {
        *p += Vector3::new(rng.random_range(-0.05..0.05), rng.random_range(-0.05..0.05), 0.02);
    }
    problem.intrinsics[0] = 450.0;
    // Fix the gauge with two cameras held constant (they also fix the scale).
    let mut constant = vec![false; 6];
    constant[0] = true;
    constant[5] = true;
    problem.rotations[5] = truth.rotations[5];
    problem.translations[5] = truth.translations[5];
    let options = BundleOptions {
        constant_cameras: constant,
        max_iterations: 50,
        ..Default::default()
    };
    let report = bundle_adjust(&mut problem, &options);
    assert!(report.final_cost < report.initial_cost * 0.3, "{report:?}");
    assert!(
        (problem.intrinsics[0] - 500.0).abs() < 2.0,
        "focal {}",
        problem.intrinsics[0]
    );
    for c in 0..6 {
        let angle = super::super::rotation::rotation_angle(&problem.rotations[c], &truth.rotations[c]);
        assert!(
            angle.to_degrees() < 0.25,
            "camera {c} rotation error {}°",
            angle.to_degrees()
        );
        assert!((problem.translations[c] - truth.translations[c]).norm() < 0.02);
    }
    let worst = problem
        .points
        .iter()
        .zip(&truth.points)
        .map(|(a, b)| (a - b).norm())
        .fold(0.0, f64::max);
    assert!(worst < 0.05, "worst point error {worst}");
}

#[test]
fn pose_only_refinement_keeps_points() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(2);
    let truth = synthetic(&mut rng, 3, 60);
    let mut problem = truth.clone();
    problem.translations[1] += Vector3::new(0.1, 0.0, -0.1);
    problem.rotations[1] = exp_so3(&Vector3::new(0.0, 0.03, 0.0)) * problem.rotations[1];
    let options = BundleOptions {
        refine_points: false,
        refine_focal: false,
        constant_cameras: vec![true, false, true],
        ..Default::default()
    };
    bundle_adjust(&mut problem, &options);
    assert!((problem.translations[1] - truth.translations[1]).norm() < 1e-6);
    assert_eq!(problem.points, truth.points);
    assert!(problem.rms_error() < 1e-6);
}

#[test]
fn analytic_jacobians_match_finite_differences() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    let mut problem = synthetic_with(&mut rng, 4, 20, 1.5, 0.03);
    problem.intrinsics = [480.0, 322.0, 236.0];
    for o in problem.observations.iter_mut() {
        o.pixel[0] += 3.0;
    }
    let eps = 1e-6;
    let residual = |p: &BundleProblem, o: &Observation| p.residual(o).unwrap();
    for o in problem.observations.iter().step_by(7) {
        let lin = linearize(&problem, o, 1e9).unwrap();
        assert!((lin.residual - residual(&problem, o)).norm() < 1e-9);
        // Camera-side columns: ω (left update), t, f, cx, cy, k1.
        for col in 0..CAMERA_SIDE {
            let shifted = |h: f64| {
                let mut p = problem.clone();
                let c = o.camera;
                match col {
                    0..3 => {
                        let mut w = Vector3::zeros();
                        w[col] = h;
                        p.rotations[c] = exp_so3(&w) * p.rotations[c];
                    }
                    3..6 => p.translations[c][col - 3] += h,
                    6..9 => p.intrinsics[col - 6] += h,
                    _ => p.k1 += h,
                }
                residual(&p, o)
            };
            let numeric = (shifted(eps) - shifted(-eps)) / (2.0 * eps);
            let analytic = lin.camera_side.column(col);
            let scale = 1.0 + numeric.norm();
            assert!(
                (numeric - analytic).norm() < 1e-5 * scale,
                "column {col}: numeric {numeric:?} analytic {analytic:?}"
            );
        }
        for d in 0..3 {
            let shifted = |h: f64| {
                let mut p = problem.clone();
                p.points[o.point][d] += h;
                residual(&p, o)
            };
            let numeric = (shifted(eps) - shifted(-eps)) / (2.0 * eps);
            let analytic = lin.point.column(d);
            assert!(
                (numeric - analytic).norm() < 1e-5 * (1.0 + numeric.norm()),
                "point column {d}: numeric {numeric:?} analytic {analytic:?}"
            );
        }
    }
}

/// Perturbs cameras 1..n−1, the points and the focal, adds noise and 5% outliers; cameras 0 and n−1
/// stay at the truth and fix the gauge.
fn perturbed(truth: &BundleProblem, rng: &mut impl RngExt) -> BundleProblem {
    let mut problem = truth.clone();
    let n = problem.rotations.len();
    for o in problem.observations.iter_mut() {
        o.pixel[0] += rng.random_range(-0.5..0.5);
        o.pixel[1] += rng.random_range(-0.5..0.5);
    }
    for k in (0..problem.observations.len()).step_by(20) {
        problem.observations[k].pixel[1] -= rng.random_range(30.0..80.0);
    }
    for c in 1..n - 1 {
        let omega = Vector3::new(
            rng.random_range(-0.01..0.01),
            0.005,
            rng.random_range(-0.01..0.01),
        );
        problem.rotations[c] = exp_so3(&omega) * problem.rotations[c];
        problem.translations[c] += Vector3::new(0.03, -0.02, 0.02);
    }
    for p in problem.points.iter_mut() {
        *p += Vector3::new(rng.random_range(-0.03..0.03), rng.random_range(-0.03..0.03), 0.01);
    }
    problem.intrinsics[0] = 480.0;
    problem.k1 = 0.0;
    problem
}

fn k1_options(cameras: usize) -> BundleOptions {
    BundleOptions {
        constant_cameras: (0..cameras).map(|c| c == 0 || c == cameras - 1).collect(),
        max_iterations: 60,
        refine_k1: true,
        ..Default::default()
    }
}

#[test]
fn recovers_radial_distortion_with_noise_and_outliers() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(4);
    let truth = synthetic_with(&mut rng, 8, 300, 1.8, 0.03);
    let mut problem = perturbed(&truth, &mut rand::rngs::StdRng::seed_from_u64(40));
    let report = bundle_adjust(&mut problem, &k1_options(8));
    assert!(
        (problem.k1 - 0.03).abs() < 0.003,
        "k1 {} ({report:?})",
        problem.k1
    );
    assert!(
        (problem.intrinsics[0] - 500.0).abs() < 3.0,
        "focal {}",
        problem.intrinsics[0]
    );
    // Without k1 the same data fit worse.
    let mut pinhole = perturbed(&truth, &mut rand::rngs::StdRng::seed_from_u64(40));
    let fixed = BundleOptions {
        refine_k1: false,
        ..k1_options(8)
    };
    let pinhole_report = bundle_adjust(&mut pinhole, &fixed);
    assert!(
        pinhole_report.final_cost > report.final_cost,
        "{pinhole_report:?} vs {report:?}"
    );
}

#[test]
fn pinhole_data_keep_k1_near_zero() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(6);
    let truth = synthetic_with(&mut rng, 8, 300, 1.8, 0.0);
    let mut problem = perturbed(&truth, &mut rng);
    bundle_adjust(&mut problem, &k1_options(8));
    assert!(problem.k1.abs() < 0.003, "k1 {}", problem.k1);
    assert!(
        (problem.intrinsics[0] - 500.0).abs() < 3.0,
        "focal {}",
        problem.intrinsics[0]
    );
}

#[test]
fn k1_prior_pulls_toward_zero_without_data() {
    // Pose-only refinement with all cameras constant: only the prior and the data speak for k1, and
    // a strong prior keeps it at 0 even though the data were made with k1 = 0.03.
    let mut rng = rand::rngs::StdRng::seed_from_u64(8);
    let mut problem = synthetic_with(&mut rng, 3, 40, 1.5, 0.03);
    problem.k1 = 0.0;
    let options = BundleOptions {
        refine_k1: true,
        k1_prior_sigma: 1e-6,
        refine_focal: false,
        refine_points: false,
        constant_cameras: vec![true; 3],
        ..Default::default()
    };
    bundle_adjust(&mut problem, &options);
    assert!(problem.k1.abs() < 1e-4, "k1 {}", problem.k1);
}
