//! Long-capture solvers on synthetic data with known answers: session joining (Umeyama, the linearity rule,
//! scale RANSAC), the Sim(3) pose graph over sessions, metric scale by ICP with a scale prior, the streaming
//! window, and the geometry metrics command.

use std::cell::Cell;
use std::rc::Rc;

use nalgebra::{Matrix3, Vector3};
use nvs::geometry::Pose;
use nvs::geometry::rotation::{exp_so3, rotation_angle};
use nvs::metrics::geometry::KdTree;
use nvs::sessions::pose_graph::{Session, SessionGraphParams};
use nvs::sessions::{
    IcpParams, JoinParams, Similarity3, SlidingWindow, WindowEstimator, aligned_centre_rmse, chain_sessions,
    coarse_from_trajectory, icp_sim3, inverse, join_session, linearity, optimise_sessions, ransac_scale,
    split_sessions,
};
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use rand_distr::{Distribution, Normal};

fn gaussian_vector(rng: &mut StdRng, sigma: f64) -> Vector3<f64> {
    let n = Normal::new(0.0, sigma).unwrap();
    Vector3::new(n.sample(rng), n.sample(rng), n.sample(rng))
}

/// A camera at `centre` looking at `target` (OpenCV axes).
fn look_at(centre: Vector3<f64>, target: Vector3<f64>) -> Pose {
    let z = (target - centre).normalize();
    let x = Vector3::new(0.0, 1.0, 0.0).cross(&z).normalize();
    let y = z.cross(&x);
    Pose::from_centre(Matrix3::from_columns(&[x, y, z]).transpose(), centre)
}

/// Cameras on a wavy circle of radius 4 looking at the origin; `turns` of the full circle over `n` cameras.
fn orbit(n: usize, turns: f64) -> Vec<Pose> {
    (0..n)
        .map(|k| {
            let a = turns * std::f64::consts::TAU * k as f64 / n as f64;
            look_at(
                Vector3::new(4.0 * a.cos(), 0.5 * (3.0 * a).sin(), 4.0 * a.sin()),
                Vector3::zeros(),
            )
        })
        .collect()
}

fn noisy(pose: &Pose, rng: &mut StdRng, rotation_sigma: f64, centre_sigma: f64) -> Pose {
    Pose::from_centre(
        exp_so3(&gaussian_vector(rng, rotation_sigma)) * pose.rotation,
        pose.centre() + gaussian_vector(rng, centre_sigma),
    )
}

fn known_sim() -> Similarity3 {
    Similarity3 {
        scale: 2.5,
        rotation: exp_so3(&Vector3::new(0.4, -1.1, 0.3)),
        translation: Vector3::new(3.0, -1.0, 7.0),
    }
}

fn sim_error(a: &Similarity3, b: &Similarity3) -> (f64, f64, f64) {
    (
        (a.scale / b.scale - 1.0).abs(),
        rotation_angle(&a.rotation, &b.rotation).to_degrees(),
        (a.translation - b.translation).norm(),
    )
}

#[test]
fn joining_recovers_a_known_similarity_under_noise() {
    let mut rng = StdRng::seed_from_u64(1);
    let map = orbit(40, 0.5)[..15].to_vec();
    let truth = known_sim(); // session → map
    let to_session = inverse(&truth);
    let session: Vec<Pose> = map
        .iter()
        .map(|p| noisy(&p.transformed(&to_session), &mut rng, 0.002, 0.004))
        .collect();
    let join = join_session(&map, &session, &JoinParams::default()).unwrap();
    assert!(
        !join.linear,
        "an arc with height changes is not linear: {}",
        join.linearity
    );
    let (ds, dr, dt) = sim_error(&join.transform, &truth);
    assert!(
        ds < 0.01 && dr < 0.5 && dt < 0.05,
        "scale {ds}, rotation {dr}°, translation {dt}"
    );
    assert!(join.inlier_cameras.iter().all(|&i| i));
    assert!(join.rms_centre_error < 0.05, "{}", join.rms_centre_error);
    // Too few cameras, or mismatched lists, are errors.
    assert!(join_session(&map[..1], &session[..1], &JoinParams::default()).is_err());
    assert!(join_session(&map[..5], &session[..4], &JoinParams::default()).is_err());
}

#[test]
fn the_linearity_rule_takes_the_rotation_from_the_cameras_on_straight_paths() {
    let mut rng = StdRng::seed_from_u64(2);
    // A straight dolly shot: centres on a line, cameras looking sideways at a wall.
    let line: Vec<Pose> = (0..12)
        .map(|k| {
            let c = Vector3::new(0.3 * k as f64, 0.0, 0.0);
            look_at(c, c + Vector3::new(0.2, 0.1, 5.0))
        })
        .collect();
    let (score, axis) = linearity(&line.iter().map(|p| p.centre()).collect::<Vec<_>>()).unwrap();
    assert!(score > 0.999 && axis.x.abs() > 0.999, "{score} {axis:?}");
    let arc = orbit(12, 1.0);
    let (arc_score, _) = linearity(&arc.iter().map(|p| p.centre()).collect::<Vec<_>>()).unwrap();
    assert!(arc_score < 0.5, "a full circle is far from a line: {arc_score}");

    let truth = known_sim();
    let to_session = inverse(&truth);
    let session: Vec<Pose> = line
        .iter()
        .map(|p| noisy(&p.transformed(&to_session), &mut rng, 0.002, 0.01))
        .collect();
    let line: Vec<Pose> = line.iter().map(|p| noisy(p, &mut rng, 0.0, 0.01)).collect();
    let join = join_session(&line, &session, &JoinParams::default()).unwrap();
    assert!(join.linear);
    let (ds, dr, _) = sim_error(&join.transform, &truth);
    assert!(ds < 0.02 && dr < 0.3, "linear rule: scale {ds}, rotation {dr}°");
    // Umeyama alone cannot fix the roll about the line: its rotation is far off here.
    let centres = |v: &[Pose]| v.iter().map(|p| p.centre()).collect::<Vec<_>>();
    let umeyama = nvs::geometry::umeyama::umeyama(&centres(&session), &centres(&line), true).unwrap();
    let umeyama_error = rotation_angle(&umeyama.rotation, &truth.rotation).to_degrees();
    assert!(
        umeyama_error > 5.0 * dr.max(0.1),
        "Umeyama {umeyama_error}° vs the rule {dr}°"
    );
    // With the rule switched off (threshold above 1) the join falls back to Umeyama and is worse.
    let off = JoinParams {
        linearity_threshold: 1.1,
        ..Default::default()
    };
    let fallback = join_session(&line, &session, &off).unwrap();
    assert!(!fallback.linear);
    assert!(rotation_angle(&fallback.transform.rotation, &truth.rotation).to_degrees() > 5.0 * dr.max(0.1));
}

#[test]
fn scale_ransac_rejects_outlier_cameras() {
    let mut rng = StdRng::seed_from_u64(3);
    let map: Vec<Vector3<f64>> = orbit(60, 0.6)[..20].iter().map(|p| p.centre()).collect();
    let truth = known_sim();
    let to_session = inverse(&truth);
    let mut session: Vec<Vector3<f64>> = map
        .iter()
        .map(|c| to_session.transform_point(c) + gaussian_vector(&mut rng, 0.002))
        .collect();
    let outliers = [2, 7, 11, 15, 18];
    for &k in &outliers {
        session[k] += Vector3::new(0.6, -0.5, 0.4);
    }
    let estimate = ransac_scale(&map, &session, false, &JoinParams::default()).unwrap();
    assert!(
        (estimate.scale / truth.scale - 1.0).abs() < 0.01,
        "scale {}",
        estimate.scale
    );
    for k in 0..20 {
        assert_eq!(estimate.inlier_points[k], !outliers.contains(&k), "camera {k}");
    }
    // The plain least-squares (Umeyama) scale is pulled off by the outliers.
    let umeyama = nvs::geometry::umeyama::umeyama(&session, &map, true).unwrap();
    assert!(
        (umeyama.scale / truth.scale - 1.0).abs() > 0.03,
        "{}",
        umeyama.scale
    );
    // The whole join uses the inlier cameras only.
    let map_poses: Vec<Pose> = orbit(60, 0.6)[..20].to_vec();
    let session_poses: Vec<Pose> = map_poses
        .iter()
        .zip(&session)
        .map(|(p, c)| Pose::from_centre(p.transformed(&to_session).rotation, *c))
        .collect();
    let join = join_session(&map_poses, &session_poses, &JoinParams::default()).unwrap();
    let (ds, dr, dt) = sim_error(&join.transform, &truth);
    assert!(ds < 0.01 && dr < 0.3 && dt < 0.05, "{ds} {dr} {dt}");
    // Linear sampling on a line with outliers.
    let line: Vec<Vector3<f64>> = (0..15).map(|k| Vector3::new(0.2 * k as f64, 0.0, 1.0)).collect();
    let mut line_session: Vec<Vector3<f64>> = line
        .iter()
        .map(|c| to_session.transform_point(c) + gaussian_vector(&mut rng, 0.003))
        .collect();
    line_session[4] += Vector3::new(0.3, 0.3, 0.0);
    line_session[9] += Vector3::new(-0.2, 0.3, 0.1);
    let estimate = ransac_scale(&line, &line_session, true, &JoinParams::default()).unwrap();
    assert!(
        (estimate.scale / truth.scale - 1.0).abs() < 0.01,
        "line scale {}",
        estimate.scale
    );
    assert!(!estimate.inlier_points[4] && !estimate.inlier_points[9]);
}

/// Sessions of `truth` (global image lists), each in a random frame of its own, distorted by a bend that
/// grows along the session (`bend` radians and `stretch` per camera) and by noise.
fn session_estimates(
    truth: &[Pose],
    images: &[Vec<usize>],
    bend: f64,
    stretch: f64,
    noise: f64,
    seed: u64,
) -> Vec<Session> {
    let mut rng = StdRng::seed_from_u64(seed);
    images
        .iter()
        .enumerate()
        .map(|(k, list)| {
            let frame = if k == 0 {
                Similarity3::identity()
            } else {
                Similarity3 {
                    scale: rng.random_range(0.5..2.0),
                    rotation: exp_so3(&gaussian_vector(&mut rng, 1.0)),
                    translation: gaussian_vector(&mut rng, 3.0),
                }
            };
            let first = truth[list[0]].centre();
            let poses = list
                .iter()
                .enumerate()
                .map(|(m, &i)| {
                    let turn = exp_so3(&Vector3::new(0.0, bend * m as f64, 0.0));
                    let c = first + turn * (truth[i].centre() - first) * (1.0 + stretch * m as f64);
                    let bent = Pose::from_centre(truth[i].rotation * turn.transpose(), c);
                    let local = if k == 0 {
                        bent
                    } else {
                        bent.transformed(&inverse(&frame))
                    };
                    let sigma_c = if k == 0 { 0.002 } else { 0.002 / frame.scale };
                    noisy(&local, &mut rng, 0.001 * noise, sigma_c * noise)
                })
                .collect();
            Session {
                images: list.clone(),
                poses,
            }
        })
        .collect()
}

fn ate(poses: &[Option<Pose>], truth: &[Pose]) -> f64 {
    let est: Vec<Vector3<f64>> = poses.iter().map(|p| p.unwrap().centre()).collect();
    aligned_centre_rmse(&est, &truth.iter().map(|p| p.centre()).collect::<Vec<_>>()).unwrap()
}

#[test]
fn the_pose_graph_recovers_exact_sessions_from_perturbed_joins() {
    let truth = orbit(40, 0.8);
    let lists: Vec<Vec<usize>> = split_sessions(40, 12, 4)
        .unwrap()
        .into_iter()
        .map(|r| r.collect())
        .collect();
    let sessions = session_estimates(&truth, &lists, 0.0, 0.0, 0.0, 4);
    let mut rng = StdRng::seed_from_u64(5);
    let chained = chain_sessions(
        &sessions
            .iter()
            .map(|s| s.images.iter().copied().zip(s.poses.iter().copied()).collect())
            .collect::<Vec<_>>(),
        &JoinParams::default(),
    )
    .unwrap();
    let perturbed: Vec<Similarity3> = chained
        .iter()
        .enumerate()
        .map(|(k, (t, _))| {
            if k == 0 {
                *t
            } else {
                let d = Similarity3 {
                    scale: 1.0 + rng.random_range(-0.05..0.05),
                    rotation: exp_so3(&gaussian_vector(&mut rng, 0.03)),
                    translation: gaussian_vector(&mut rng, 0.1),
                };
                nvs::sessions::compose(&d, t)
            }
        })
        .collect();
    let result = optimise_sessions(&sessions, &perturbed, &SessionGraphParams::default()).unwrap();
    println!("exact sessions: {:?}", result.report);
    assert_eq!(result.linked_sessions, vec![(0, 1), (1, 2), (2, 3), (3, 4)]);
    for (i, t) in truth.iter().enumerate() {
        let p = result.poses[i].unwrap();
        assert!(
            (p.centre() - t.centre()).norm() < 1e-5,
            "camera {i}: {:?} vs {:?}",
            p.centre(),
            t.centre()
        );
        assert!(rotation_angle(&p.rotation, &t.rotation) < 1e-6);
    }
}

#[test]
fn the_pose_graph_spreads_the_drift_of_a_loop() {
    // 72 cameras round a full circle; sessions of 12 overlapping by 4, plus a loop session that joins the
    // last cameras to the first ones. Each session is bent a little, so chaining the joins drifts.
    let n = 72;
    let truth = orbit(n, 1.0);
    let mut lists: Vec<Vec<usize>> = split_sessions(n, 12, 4)
        .unwrap()
        .into_iter()
        .map(|r| r.collect())
        .collect();
    let chain_only = lists.len();
    lists.push((66..72).chain(0..6).collect());
    let sessions = session_estimates(&truth, &lists, 0.004, 0.001, 1.0, 6);
    let as_pairs = |s: &[Session]| -> Vec<Vec<(usize, Pose)>> {
        s.iter()
            .map(|s| s.images.iter().copied().zip(s.poses.iter().copied()).collect())
            .collect()
    };
    // The chained map without the loop session: what a sequential join gives.
    let chained = chain_sessions(&as_pairs(&sessions[..chain_only]), &JoinParams::default()).unwrap();
    let mut first_placement: Vec<Option<Pose>> = vec![None; n];
    for (s, (t, _)) in sessions[..chain_only].iter().zip(&chained) {
        for (&i, p) in s.images.iter().zip(&s.poses) {
            first_placement[i].get_or_insert(p.transformed(t));
        }
    }
    let drifted = ate(&first_placement, &truth);
    let loop_gap =
        |poses: &[Option<Pose>]| (poses[0].unwrap().centre() - poses[n - 1].unwrap().centre()).norm();
    let true_gap = (truth[0].centre() - truth[n - 1].centre()).norm();

    let all = chain_sessions(&as_pairs(&sessions), &JoinParams::default()).unwrap();
    let transforms: Vec<Similarity3> = all.iter().map(|(t, _)| *t).collect();
    let result = optimise_sessions(&sessions, &transforms, &SessionGraphParams::default()).unwrap();
    assert!(
        result.linked_sessions.contains(&(0, chain_only)),
        "{:?}",
        result.linked_sessions
    );
    let optimised = ate(&result.poses, &truth);
    println!(
        "pose graph: ATE chained {drifted:.4} → optimised {optimised:.4} (radius 4); loop gap chained {:.4}, optimised {:.4}, true {true_gap:.4}; cost {:.3e} → {:.3e} in {} iterations",
        loop_gap(&first_placement),
        loop_gap(&result.poses),
        result.report.initial_cost,
        result.report.final_cost,
        result.report.iterations
    );
    assert!(drifted > 0.05, "the test should drift: {drifted}");
    assert!(optimised < 0.5 * drifted, "ATE {drifted} → {optimised}");
    assert!((loop_gap(&result.poses) - true_gap).abs() < 0.5 * (loop_gap(&first_placement) - true_gap).abs());
}

/// A curved, non-symmetric surface patch (reference units).
fn surface(x: f64, y: f64) -> Vector3<f64> {
    Vector3::new(
        x,
        y,
        0.4 * (1.5 * x).sin() * (2.0 * y).cos() + 0.15 * x * x - 0.1 * x * y,
    )
}

#[test]
fn icp_with_the_scale_prior_recovers_a_known_similarity() {
    let mut rng = StdRng::seed_from_u64(7);
    let mut reference = Vec::new();
    for a in 0..150 {
        for b in 0..150 {
            reference.push(surface(
                -2.0 + 4.0 * a as f64 / 149.0,
                -2.0 + 4.0 * b as f64 / 149.0,
            ));
        }
    }
    let truth = Similarity3 {
        scale: 3.0,
        rotation: exp_so3(&Vector3::new(0.1, 0.5, -0.2)),
        translation: Vector3::new(0.5, -0.2, 1.0),
    };
    let to_ours = inverse(&truth);
    // Our sparse points: random points of the same patch, with noise, in our frame.
    let ours: Vec<Vector3<f64>> = (0..800)
        .map(|_| {
            let p = surface(rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0));
            to_ours.transform_point(&(p + gaussian_vector(&mut rng, 0.005)))
        })
        .collect();
    let prior = nvs::sessions::bounding_box_scale_prior(&ours, &reference).unwrap();
    assert!(
        (prior / truth.scale - 1.0).abs() < 0.02,
        "bounding-box prior {prior}"
    );
    let tree = KdTree::new(reference);
    // The reference trajectory: cameras on an arc above the patch; ours are a noisy image of them.
    let trajectory: Vec<Vector3<f64>> = (0..10)
        .map(|k| {
            let a = 0.3 * k as f64;
            Vector3::new(1.5 * a.cos(), 1.5 * a.sin(), 2.0 + 0.2 * a.sin())
        })
        .collect();
    let our_trajectory: Vec<Vector3<f64>> = trajectory
        .iter()
        .map(|c| to_ours.transform_point(&(c + gaussian_vector(&mut rng, 0.05))))
        .collect();
    let coarse = coarse_from_trajectory(&our_trajectory, &trajectory).unwrap();
    let (cs, cr, _) = sim_error(&coarse, &truth);
    assert!(
        cs > 0.003 || cr > 0.3,
        "the coarse alignment should leave something to refine: {cs} {cr}"
    );
    let result = icp_sim3(&ours, &tree, &coarse, Some(prior), &IcpParams::default()).unwrap();
    let (ds, dr, dt) = sim_error(&result.transform, &truth);
    println!(
        "ICP: coarse scale error {cs:.4} rotation {cr:.3}°; fine scale error {ds:.5} rotation {dr:.4}° translation {dt:.4}; rms residual {:.4} in {} iterations",
        result.rms_residual, result.iterations
    );
    assert!(
        ds < 0.003 && dr < 0.2 && dt < 0.02,
        "scale {ds}, rotation {dr}°, translation {dt}"
    );
    // Residual at the level of the noise plus the grid spacing (0.027).
    assert!(result.rms_residual < 0.03, "{}", result.rms_residual);
    // A start whose scale is 15 % too large: the prior pulls it back.
    let off = Similarity3 {
        scale: coarse.scale * 1.15,
        ..coarse
    };
    let with = icp_sim3(&ours, &tree, &off, Some(prior), &IcpParams::default()).unwrap();
    let without = icp_sim3(&ours, &tree, &off, None, &IcpParams::default()).unwrap();
    println!(
        "ICP from a 15 % scale error: with the prior {:.5}, without {:.5} (scale errors)",
        (with.transform.scale / truth.scale - 1.0).abs(),
        (without.transform.scale / truth.scale - 1.0).abs()
    );
    assert!(
        (with.transform.scale / truth.scale - 1.0).abs() < 0.005,
        "{}",
        with.transform.scale
    );
    assert!(coarse_from_trajectory(&our_trajectory[..2], &trajectory[..2]).is_err());
    assert!(icp_sim3(&ours, &tree, &coarse, Some(-1.0), &IcpParams::default()).is_err());
}

/// A frame of the mock stream: its true pose, counted while alive.
struct LiveFrame {
    truth: Pose,
    alive: Rc<Cell<usize>>,
}

impl LiveFrame {
    fn new(truth: Pose, alive: &Rc<Cell<usize>>) -> LiveFrame {
        alive.set(alive.get() + 1);
        LiveFrame {
            truth,
            alive: alive.clone(),
        }
    }
}

impl Drop for LiveFrame {
    fn drop(&mut self) {
        self.alive.set(self.alive.get() - 1);
    }
}

/// A mock window estimator: the true poses in a random frame of its own, with noise.
struct MockEstimator {
    rng: StdRng,
}

impl WindowEstimator<LiveFrame> for MockEstimator {
    fn estimate(&mut self, frames: &[&LiveFrame]) -> anyhow::Result<Vec<Pose>> {
        let frame = Similarity3 {
            scale: self.rng.random_range(0.5..2.0),
            rotation: exp_so3(&gaussian_vector(&mut self.rng, 1.0)),
            translation: gaussian_vector(&mut self.rng, 2.0),
        };
        let sigma = 0.002 * frame.scale;
        Ok(frames
            .iter()
            .map(|f| noisy(&f.truth.transformed(&frame), &mut self.rng, 0.001, sigma))
            .collect())
    }
}

#[test]
fn the_streaming_window_holds_at_most_w_frames_and_drifts_little() {
    let n = 400;
    let (w, stride) = (12, 4);
    // A long winding path: 1.2 turns with height changes.
    let truth = orbit(n, 1.2);
    let alive = Rc::new(Cell::new(0));
    let estimator = MockEstimator {
        rng: StdRng::seed_from_u64(8),
    };
    let mut window = SlidingWindow::new(w, stride, estimator, JoinParams::default()).unwrap();
    let mut streamed: Vec<Option<Pose>> = vec![None; n];
    let mut order = Vec::new();
    for pose in &truth {
        if let Some(e) = window.push(LiveFrame::new(*pose, &alive)).unwrap() {
            streamed[e.index] = Some(e.pose);
            order.push(e.index);
        }
        assert!(alive.get() <= w, "{} frames alive", alive.get());
        assert!(window.len() <= w);
    }
    assert_eq!(window.peak_len(), w);
    let estimates = window.estimates();
    for e in window.finish().unwrap() {
        streamed[e.index] = Some(e.pose);
        order.push(e.index);
    }
    assert_eq!(alive.get(), 0);
    assert_eq!(
        order,
        (0..n).collect::<Vec<_>>(),
        "frames are emitted once each, in order"
    );
    assert!(estimates >= (n - w) / stride);

    // Batch: the mock estimator on the whole sequence at once.
    let frames: Vec<LiveFrame> = truth.iter().map(|p| LiveFrame::new(*p, &alive)).collect();
    let mut batch_estimator = MockEstimator {
        rng: StdRng::seed_from_u64(9),
    };
    let batch: Vec<Option<Pose>> = batch_estimator
        .estimate(&frames.iter().collect::<Vec<_>>())
        .unwrap()
        .into_iter()
        .map(Some)
        .collect();
    let streamed_ate = ate(&streamed, &truth);
    let batch_ate = ate(&batch, &truth);
    let stream_vs_batch = aligned_centre_rmse(
        &streamed.iter().map(|p| p.unwrap().centre()).collect::<Vec<_>>(),
        &batch.iter().map(|p| p.unwrap().centre()).collect::<Vec<_>>(),
    )
    .unwrap();
    let end_drift = {
        let sim = nvs::geometry::umeyama::umeyama(
            &streamed[..w]
                .iter()
                .map(|p| p.unwrap().centre())
                .collect::<Vec<_>>(),
            &truth[..w].iter().map(|p| p.centre()).collect::<Vec<_>>(),
            true,
        )
        .unwrap();
        (sim.transform_point(&streamed[n - 1].unwrap().centre()) - truth[n - 1].centre()).norm()
    };
    println!(
        "streaming {n} frames, W = {w}, stride {stride}: ATE {streamed_ate:.4} vs batch {batch_ate:.4} (radius 4), stream vs batch {stream_vs_batch:.4}, last-frame drift {end_drift:.4} when anchored on the first window"
    );
    assert!(streamed_ate < 0.2, "{streamed_ate}");
    assert!(batch_ate < 0.01);
    assert!(
        SlidingWindow::new(
            5,
            3,
            MockEstimator {
                rng: StdRng::seed_from_u64(0)
            },
            JoinParams::default()
        )
        .is_err()
    );
}

#[test]
fn eval_geometry_command_writes_the_metrics() {
    use nvs::point_cloud::PointCloud;
    let dir = std::env::temp_dir().join(format!("nvs-eval-geometry-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let reference = PointCloud {
        positions: vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0]],
        colors: vec![[255, 255, 255]; 3],
    };
    let predicted = PointCloud {
        positions: vec![[0.0, 0.0, 0.5], [1.0, 0.0, 0.5]],
        colors: vec![[255, 255, 255]; 2],
    };
    nvs::io::ply::write_point_cloud(&dir.join("ref.ply"), &reference).unwrap();
    nvs::io::ply::write_point_cloud(&dir.join("pred.ply"), &predicted).unwrap();
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_nvs"))
        .args(["eval-geometry", "pred.ply", "ref.ply", "--json", "m.json"])
        .current_dir(&dir)
        .output()
        .unwrap();
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    assert!(String::from_utf8_lossy(&status.stdout).contains("chamfer"));
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("m.json")).unwrap()).unwrap();
    assert!((json["accuracy"].as_f64().unwrap() - 0.5).abs() < 1e-6);
    // Reference → predicted: 0.5, 0.5, √(4 + 0.25).
    let completeness = (1.0 + 4.25f64.sqrt()) / 3.0;
    assert!((json["completeness"].as_f64().unwrap() - completeness).abs() < 1e-6);
    assert_eq!(json["colour_distance"].as_f64().unwrap(), 0.0);
    let missing = std::process::Command::new(env!("CARGO_BIN_EXE_nvs"))
        .args(["eval-geometry", "nothing.ply", "ref.ply"])
        .current_dir(&dir)
        .output()
        .unwrap();
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("nothing.ply"));
    std::fs::remove_dir_all(&dir).unwrap();
}
