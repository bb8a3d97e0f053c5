//! `nvs poses` for long and large captures on the bundled fountain_p11 scene (11 real photos with
//! ground-truth poses): sessions joined by Sim(3) and a pose graph, the loop closure across sessions (on
//! lego's training views), the streaming window, metric scale from a reference cloud, and the errors of
//! bad inputs.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use nalgebra::{Matrix3, Vector3};
use nvs::geometry::Pose;
use nvs::geometry::rotation::exp_so3;
use nvs::geometry::triangulate::{Ray, intersect_rays};
use nvs::metrics::poses::{PoseMetrics, PoseSample, evaluate_poses};
use nvs::point_cloud::PointCloud;
use nvs::scene::poses_json::{PoseEntry, read_poses_json};
use nvs::sessions::Similarity3;
use nvs::sessions::capture::{SessionOptions, SessionRun, reconstruct_in_sessions, session_layout};
use nvs::sessions::reference::align_to_reference;
use nvs::sessions::stream_capture::reconstruct_streaming;
use nvs::sfm::Initializer;
use nvs::sfm::Reconstruction;

fn scene() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/fountain_p11")
}

fn images() -> Vec<PathBuf> {
    nvs::scene::list_images(&scene().join("images")).unwrap()
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("nvs-sessions-cli-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn features() -> Initializer {
    Initializer::Features {
        focal: None,
        detector: Default::default(),
        max_image_size: nvs::features::DEFAULT_MAX_IMAGE_SIZE,
        positioning: Default::default(),
        align: Default::default(),
    }
}

/// The session run shared by the tests: sessions of 6 images overlapping by 3 (3 sessions).
fn session_run() -> &'static SessionRun {
    static RUN: OnceLock<SessionRun> = OnceLock::new();
    RUN.get_or_init(|| {
        let options = SessionOptions {
            size: 6,
            overlap: 3,
            bundle_adjustment: true,
            global_alignment: true,
            loop_closure: false,
            progress: false,
        };
        reconstruct_in_sessions(&images(), &features(), &options).unwrap()
    })
}

fn sample_of_entry(e: &PoseEntry) -> PoseSample {
    let m = e.camera_to_world;
    let r_c2w = Matrix3::from_fn(|r, c| m[r][c]);
    let rotation = r_c2w.transpose();
    let centre = Vector3::new(m[0][3], m[1][3], m[2][3]);
    PoseSample {
        pose: Pose::from_centre(rotation, centre),
        focal: (e.fx + e.fy) / 2.0,
        width: e.width as f64,
    }
}

fn ground_truth() -> Vec<PoseEntry> {
    read_poses_json(&scene().join("poses.json")).unwrap()
}

fn name_of(file: &str) -> &str {
    Path::new(file).file_name().unwrap().to_str().unwrap()
}

/// Scores `reconstruction` against `reference` entries, matched by file name.
fn score(reconstruction: &Reconstruction, reference: &[PoseEntry]) -> PoseMetrics {
    let estimated: Vec<Option<PoseSample>> = reference
        .iter()
        .map(|r| {
            let i = reconstruction.names.iter().position(|n| n == name_of(&r.file))?;
            let pose = reconstruction.poses[i]?;
            Some(PoseSample {
                pose,
                focal: reconstruction.intrinsics[0],
                width: reconstruction.width as f64,
            })
        })
        .collect();
    let reference: Vec<PoseSample> = reference.iter().map(sample_of_entry).collect();
    evaluate_poses(&estimated, &reference)
}

fn entries_of(reconstruction: &Reconstruction) -> Vec<PoseEntry> {
    let files: Vec<String> = reconstruction.names.clone();
    nvs::sfm::export::pose_entries(reconstruction, &files)
}

#[test]
fn sessions_agree_with_the_single_run_and_the_ground_truth() {
    let run = session_run();
    assert_eq!(run.sessions, vec![0..6, 3..9, 5..11]);
    assert!(!run.ordered_by_time);
    assert!(run.pose_graph.is_some() && run.skipped_sessions.is_empty());
    assert!(run.bundle.as_ref().is_some_and(|b| b.final_rms < b.initial_rms));
    let merged = &run.reconstruction;
    assert_eq!(
        merged.registered(),
        11,
        "{:?}",
        merged.unregistered_with_reasons()
    );
    // Points of the overlap are fused, not repeated: fewer than the sum over the sessions.
    assert!(merged.points.len() > 1000, "{} points", merged.points.len());
    assert!(
        merged.mean_reprojection_error < 1.5,
        "{}",
        merged.mean_reprojection_error
    );

    let gt = ground_truth();
    let m = score(merged, &gt);
    eprintln!(
        "sessions vs ground truth: RRA@5 {:.3} RTA@5 {:.3} AUC@30 {:.3} rotation {:.3}° translation {:.3}° \
         centre/extent {:.5}",
        m.rra_5,
        m.rta_5,
        m.auc_30,
        m.mean_rotation_error_deg,
        m.mean_translation_error_deg,
        m.centre_error_relative.unwrap()
    );
    assert_eq!(m.registered_images, 11);
    assert_eq!((m.rra_5, m.rta_5), (1.0, 1.0));
    assert!(m.mean_rotation_error_deg < 1.0 && m.mean_translation_error_deg < 1.0);
    assert!(m.centre_error_relative.unwrap() < 0.01);

    let single = features().estimate(&images(), false).unwrap();
    let s = score(merged, &entries_of(&single));
    eprintln!(
        "sessions vs single run: rotation {:.3}° translation {:.3}° centre/extent {:.5}",
        s.mean_rotation_error_deg,
        s.mean_translation_error_deg,
        s.centre_error_relative.unwrap()
    );
    assert!(s.mean_rotation_error_deg < 1.0 && s.mean_translation_error_deg < 1.0);
    assert!(s.centre_error_relative.unwrap() < 0.02);
    let focal_ratio = merged.intrinsics[0] / single.intrinsics[0];
    assert!((focal_ratio - 1.0).abs() < 0.02, "focal ratio {focal_ratio}");
}

#[test]
fn sessions_that_fail_are_left_out_and_their_images_reported() {
    // kermit circles a toy with wide baselines: small sessions register few images, and some sessions
    // cannot be joined. Every image without a camera must say why.
    let images =
        nvs::scene::list_images(&Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/kermit/images")).unwrap();
    let options = SessionOptions {
        size: 6,
        overlap: 3,
        bundle_adjustment: true,
        global_alignment: false,
        loop_closure: false,
        progress: false,
    };
    let run = reconstruct_in_sessions(&images, &features(), &options).unwrap();
    let r = &run.reconstruction;
    assert_eq!(r.names.len(), 11);
    assert!(r.registered() >= 5, "{} registered", r.registered());
    for (i, pose) in r.poses.iter().enumerate() {
        let reason = r.unregistered_reasons[i].as_deref();
        assert_eq!(pose.is_none(), reason.is_some(), "{}: {reason:?}", r.names[i]);
        if let Some(reason) = reason {
            assert!(reason.starts_with("session "), "{reason}");
        }
    }
    eprintln!(
        "kermit in sessions of 6: {}/11 registered, {} sessions left out: {:?}",
        r.registered(),
        run.skipped_sessions.len(),
        r.unregistered_with_reasons()
    );
}

#[test]
fn loop_closure_joins_sessions_that_share_too_little() {
    // lego's 100 training views in name order are scattered over the hemisphere: at 200×200 a session of
    // 30 is too sparse to join its neighbours (without loop closure 3 of 100 images end up registered).
    // Matching across sessions and solving the whole view graph must give the single run's cameras.
    let lego = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/lego");
    let images = nvs::scene::list_images(&lego.join("train")).unwrap();
    assert_eq!(images.len(), 100);
    let reference: Vec<PoseEntry> = read_poses_json(&lego.join("poses.json"))
        .unwrap()
        .into_iter()
        .filter(|e| e.file.starts_with("train/"))
        .collect();
    assert_eq!(reference.len(), 100);
    let options = SessionOptions {
        size: 30,
        overlap: 10,
        bundle_adjustment: true,
        global_alignment: false,
        loop_closure: true,
        progress: false,
    };
    let run = reconstruct_in_sessions(&images, &features(), &options).unwrap();
    let closure = run.loop_closure.as_ref().expect("loop closure ran");
    // Pairs across sessions: all pairs less those inside one of the sessions 0–29, 20–49, 40–69,
    // 60–89, 70–99.
    assert_eq!(run.sessions, vec![0..30, 20..50, 40..70, 60..90, 70..100]);
    assert_eq!(closure.scored_pairs, 3100);
    assert!(closure.verified_pairs > 100, "{closure:?}");
    assert!(
        closure.accepted && closure.whole_set_registered > closure.session_registered,
        "{closure:?}"
    );
    let sessions = score(&run.reconstruction, &reference);
    let single = score(&features().estimate(&images, false).unwrap(), &reference);
    eprintln!(
        "lego 200×200 in sessions of 30/10 with loop closure: {}/100 registered (joined sessions {}), \
         AUC@30 {:.4}; single run {}/100, AUC@30 {:.4}",
        sessions.registered_images,
        closure.session_registered,
        sessions.auc_30,
        single.registered_images,
        single.auc_30
    );
    assert!(sessions.registered_images >= 90, "{sessions:?}");
    assert!(
        sessions.auc_30 > single.auc_30 - 0.02,
        "sessions {:.4} against single {:.4}",
        sessions.auc_30,
        single.auc_30
    );
}

#[test]
fn streaming_window_places_every_frame() {
    let run = reconstruct_streaming(&images(), &features(), 6, false).unwrap();
    assert_eq!(run.stride, 3);
    assert!(run.peak_frames <= 6);
    assert_eq!(run.estimates, 3);
    assert_eq!(run.reconstruction.registered(), 11);
    let m = score(&run.reconstruction, &ground_truth());
    eprintln!(
        "stream (window 6) vs ground truth: RRA@5 {:.3} RTA@5 {:.3} rotation {:.3}° translation {:.3}° \
         centre/extent {:.5}",
        m.rra_5,
        m.rta_5,
        m.mean_rotation_error_deg,
        m.mean_translation_error_deg,
        m.centre_error_relative.unwrap()
    );
    assert_eq!(m.rra_5, 1.0);
    assert!(m.mean_rotation_error_deg < 2.0 && m.mean_translation_error_deg < 3.0);
    assert!(m.centre_error_relative.unwrap() < 0.05);
}

/// A known Sim(3) near `base` (ours → ground truth): scale 4 % larger, 3° more rotation about the points'
/// centroid, shifted by 5 cm.
fn perturbed(base: &Similarity3, centroid: &Vector3<f64>) -> Similarity3 {
    let extra = Similarity3 {
        scale: 1.04,
        rotation: exp_so3(&Vector3::new(0.2, -0.6, 0.3).normalize().scale(3f64.to_radians())),
        translation: Vector3::zeros(),
    };
    // x ↦ c' + extra(base(x) − c'), c' = base(centroid).
    let c = base.transform_point(centroid);
    Similarity3 {
        scale: extra.scale * base.scale,
        rotation: extra.rotation * base.rotation,
        translation: extra.scale * extra.rotation * (base.translation - c)
            + c
            + Vector3::new(0.05, -0.03, 0.02),
    }
}

#[test]
fn metric_scale_is_recovered_from_a_reference_cloud() {
    let run = session_run();
    let ours = &run.reconstruction;
    let gt = ground_truth();
    let (mut mine, mut theirs) = (Vec::new(), Vec::new());
    for e in &gt {
        let i = ours.names.iter().position(|n| n == name_of(&e.file)).unwrap();
        mine.push(ours.poses[i].unwrap().centre());
        let m = e.camera_to_world;
        theirs.push(Vector3::new(m[0][3], m[1][3], m[2][3]));
    }
    let base = nvs::geometry::umeyama::umeyama(&mine, &theirs, true).unwrap();
    let points: Vec<Vector3<f64>> = ours.points.iter().map(|p| p.position).collect();
    let centroid = points.iter().sum::<Vector3<f64>>() / points.len() as f64;
    let known = perturbed(&base, &centroid);
    // Not the same samples: every third point left out and the rest jittered by up to ±1 cm per axis
    // (a deterministic hash, so the test is repeatable).
    let jitter = |k: usize, axis: usize| {
        let x = ((k * 3 + axis) as f64 * 12.9898).sin() * 43758.5453;
        0.02 * (x - x.floor() - 0.5)
    };
    let positions: Vec<[f32; 3]> = points
        .iter()
        .enumerate()
        .filter(|(k, _)| k % 3 != 0)
        .map(|(k, p)| {
            let q = known.transform_point(p) + Vector3::new(jitter(k, 0), jitter(k, 1), jitter(k, 2));
            q.cast::<f32>().into()
        })
        .collect();
    let cloud = PointCloud {
        colors: vec![[128; 3]; positions.len()],
        positions,
    };
    let dir = temp_dir("metric");
    let cloud_path = dir.join("reference.ply");
    nvs::io::ply::write_point_cloud(&cloud_path, &cloud).unwrap();

    let mut aligned = ours.clone();
    let poses_path = scene().join("poses.json");
    let report = align_to_reference(&mut aligned, &cloud_path, Some(&poses_path)).unwrap();
    assert!(report.prior_used);
    let scale_error = report.transform.scale / known.scale - 1.0;
    let coarse_error = report.coarse.as_ref().unwrap().scale / known.scale - 1.0;
    eprintln!(
        "metric: known scale {:.5}, coarse {:.5} ({:+.2} %), ICP {:.5} ({:+.3} %), residual RMS {:.4} m (kept \
         matches {:.4} m), {} iterations",
        known.scale,
        report.coarse.as_ref().unwrap().scale,
        100.0 * coarse_error,
        report.transform.scale,
        100.0 * scale_error,
        report.rms_residual,
        report.rms_inlier_residual,
        report.icp_iterations
    );
    assert_eq!(report.matched_images, 11);
    // The coarse alignment alone is off by the 4 %; the ICP must recover the known scale within 1 %.
    assert!(coarse_error.abs() > 0.02);
    assert!(scale_error.abs() < 0.01);
    // Cameras moved into the reference frame: each centre lands where the known Sim(3) puts it.
    for (i, pose) in ours.poses.iter().enumerate() {
        let expected = known.transform_point(&pose.unwrap().centre());
        let got = aligned.poses[i].unwrap().centre();
        assert!((expected - got).norm() < 0.05, "camera {i}: {expected} vs {got}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Issue 7's metric check: the reference trajectory is fountain_p11's ground-truth camera centres and the
/// reference cloud is our tracks triangulated with the ground-truth cameras, so the cameras end in metres and
/// their error is measured against the survey.
#[test]
fn metric_cameras_land_within_one_percent_of_the_extent_on_fountain() {
    let run = session_run();
    let ours = &run.reconstruction;
    let gt = ground_truth();
    let by_name: std::collections::HashMap<&str, &PoseEntry> =
        gt.iter().map(|e| (name_of(&e.file), e)).collect();
    let camera = |image: usize| {
        let e = by_name[name_of(&ours.names[image])];
        let m = e.camera_to_world;
        let c2w = Matrix3::from_fn(|r, c| m[r][c]);
        (e, c2w, Vector3::new(m[0][3], m[1][3], m[2][3]))
    };
    let mut positions = Vec::new();
    for point in &ours.points {
        let rays: Vec<Ray> = point
            .track
            .iter()
            .zip(&point.pixels)
            .map(|(&(image, _), px)| {
                let (e, c2w, centre) = camera(image);
                let bearing = Vector3::new((px[0] - e.cx) / e.fx, (px[1] - e.cy) / e.fy, 1.0);
                Ray {
                    centre,
                    direction: (c2w * bearing).normalize(),
                }
            })
            .collect();
        let Some(x) = intersect_rays(&rays) else { continue };
        let fits = point.track.iter().zip(&point.pixels).all(|(&(image, _), px)| {
            let (e, c2w, centre) = camera(image);
            let p = c2w.transpose() * (x - centre);
            p.z > 0.0 && (e.fx * p.x / p.z + e.cx - px[0]).hypot(e.fy * p.y / p.z + e.cy - px[1]) < 3.0
        });
        if fits {
            positions.push(x.cast::<f32>().into());
        }
    }
    assert!(
        positions.len() > ours.points.len() / 2,
        "{} of {} tracks",
        positions.len(),
        ours.points.len()
    );
    // The scene extent: the diagonal of the reference cloud's box between the 1st and 99th percentiles.
    let extent = (0..3)
        .map(|axis| {
            let mut v: Vec<f32> = positions.iter().map(|p: &[f32; 3]| p[axis]).collect();
            v.sort_by(f32::total_cmp);
            let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize] as f64;
            (at(0.99) - at(0.01)).powi(2)
        })
        .sum::<f64>()
        .sqrt();
    let cloud = PointCloud {
        colors: vec![[128; 3]; positions.len()],
        positions,
    };
    let dir = temp_dir("metric-gt");
    let cloud_path = dir.join("reference.ply");
    nvs::io::ply::write_point_cloud(&cloud_path, &cloud).unwrap();
    let mut aligned = ours.clone();
    let report = align_to_reference(&mut aligned, &cloud_path, Some(&scene().join("poses.json"))).unwrap();
    let errors: Vec<f64> = (0..aligned.names.len())
        .filter_map(|i| Some((aligned.poses[i]?.centre() - camera(i).2).norm()))
        .collect();
    let rms = (errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64).sqrt();
    let max = errors.iter().cloned().fold(0.0, f64::max);
    let centres: Vec<Vector3<f64>> = (0..aligned.names.len()).map(|i| camera(i).2).collect();
    let trajectory = centres
        .iter()
        .flat_map(|a| centres.iter().map(move |b| (a - b).norm()))
        .fold(0.0, f64::max);
    eprintln!(
        "metric on fountain_p11: {} reference points, extent {extent:.3} m; camera centres RMS {rms:.4} m \
         ({:.3} % of the extent), max {max:.4} m; camera path span {trajectory:.3} m; coarse RMS {:.4} m; \
         scale {:.5}; cloud residual RMS {:.4} m",
        cloud.len(),
        100.0 * rms / extent,
        report.coarse_rms_centre_error.unwrap(),
        report.transform.scale,
        report.rms_residual
    );
    assert_eq!(errors.len(), 11);
    assert!((report.final_rms_centre_error.unwrap() - rms).abs() < 1e-6);
    assert!(rms < 0.01 * extent, "centre RMS {rms} m of extent {extent} m");
    std::fs::remove_dir_all(&dir).unwrap();
}

fn nvs_poses(args: &[&str]) -> (bool, String) {
    let output = Command::new(env!("CARGO_BIN_EXE_nvs"))
        .arg("poses")
        .args(args)
        .output()
        .unwrap();
    (
        output.status.success(),
        String::from_utf8_lossy(&output.stderr).into_owned(),
    )
}

#[test]
fn command_line_writes_metric_outputs_and_names_bad_inputs() {
    let folder = scene().join("images");
    let folder = folder.to_str().unwrap();
    let dir = temp_dir("cli");
    let out = dir.join("out");
    let out = out.to_str().unwrap();
    let missing = dir.join("missing.ply");
    let missing = missing.to_str().unwrap();

    for (args, needle) in [
        (
            vec!["--session-size", "6", "--session-overlap", "6"],
            "--session-overlap 6",
        ),
        (vec!["--session-size", "2"], "--session-size 2"),
        (vec!["--session-overlap", "2"], "--session-overlap 2"),
        (vec!["--reference-cloud", missing], missing),
        (vec!["--stream", "--window", "3"], "--window 3"),
    ] {
        let mut all = vec![folder, "--out", out];
        all.extend(&args);
        let (ok, stderr) = nvs_poses(&all);
        assert!(!ok, "{args:?} should fail");
        assert!(stderr.contains(needle), "{args:?}: {stderr}");
    }
    // A reference cloud that exists with reference poses that do not.
    let cloud_path = dir.join("cloud.ply");
    let cloud = PointCloud {
        positions: (0..50)
            .map(|k| [k as f32, (k * k % 7) as f32, (k % 5) as f32])
            .collect(),
        colors: vec![[0; 3]; 50],
    };
    nvs::io::ply::write_point_cloud(&cloud_path, &cloud).unwrap();
    let cloud_arg = cloud_path.to_str().unwrap();
    let missing_poses = dir.join("missing.json");
    let (ok, stderr) = nvs_poses(&[
        folder,
        "--out",
        out,
        "--reference-cloud",
        cloud_arg,
        "--reference-poses",
        missing_poses.to_str().unwrap(),
    ]);
    assert!(
        !ok && stderr.contains("--reference-poses") && stderr.contains("missing.json"),
        "{stderr}"
    );

    // Reference poses none of whose images are ours.
    let mut reconstruction = session_run().reconstruction.clone();
    let mut other = ground_truth();
    for e in &mut other {
        e.file = format!("elsewhere/{}", e.file.replace(".jpg", "-other.jpg"));
    }
    let other_path = dir.join("other.json");
    nvs::scene::poses_json::write_poses_json(&other_path, &other).unwrap();
    let error = align_to_reference(&mut reconstruction, &cloud_path, Some(&other_path)).unwrap_err();
    let message = format!("{error:#}");
    assert!(
        message.contains("--reference-poses") && message.contains("none of its"),
        "{message}"
    );

    assert!(session_layout(Some(6), Some(6), 1, 1).is_err());
    assert_eq!(session_layout(Some(12), None, 1, 1).unwrap(), (12, 4));
    assert_eq!(session_layout(None, Some(4), 1000, 50_000).unwrap(), (50, 4));
    assert_eq!(session_layout(None, Some(4), 1000, 1000).unwrap(), (12, 4));

    // The whole command: sessions, then metric scale against the ground-truth trajectory and a cloud made
    // of the library run's points in metres (the ground-truth frame).
    let run = session_run();
    let (mut mine, mut theirs) = (Vec::new(), Vec::new());
    for e in &ground_truth() {
        let i = run
            .reconstruction
            .names
            .iter()
            .position(|n| n == name_of(&e.file))
            .unwrap();
        mine.push(run.reconstruction.poses[i].unwrap().centre());
        let m = e.camera_to_world;
        theirs.push(Vector3::new(m[0][3], m[1][3], m[2][3]));
    }
    let to_metres = nvs::geometry::umeyama::umeyama(&mine, &theirs, true).unwrap();
    let metric_cloud = PointCloud {
        positions: run
            .reconstruction
            .points
            .iter()
            .map(|p| to_metres.transform_point(&p.position).cast::<f32>().into())
            .collect(),
        colors: run.reconstruction.points.iter().map(|p| p.color).collect(),
    };
    nvs::io::ply::write_point_cloud(&cloud_path, &metric_cloud).unwrap();
    let gt_path = scene().join("poses.json");
    let (ok, stderr) = nvs_poses(&[
        folder,
        "--out",
        out,
        "--session-size",
        "6",
        "--session-overlap",
        "3",
        // The library run above has no loop closure; the same cameras, so the same frame and scale.
        "--no-loop-closure",
        "--reference-cloud",
        cloud_arg,
        "--reference-poses",
        gt_path.to_str().unwrap(),
    ]);
    assert!(ok, "{stderr}");
    assert!(
        stderr.contains("3 sessions") && stderr.contains("11/11 images registered"),
        "{stderr}"
    );
    let metric: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("out/metric.json")).unwrap()).unwrap();
    let scale = metric["transform"]["scale"].as_f64().unwrap();
    assert!(
        (scale / to_metres.scale - 1.0).abs() < 0.01,
        "{scale} vs {}",
        to_metres.scale
    );
    // The written cameras are in metres: close to the ground truth without any further alignment.
    let written = read_poses_json(&dir.join("out/poses.json")).unwrap();
    assert_eq!(written.len(), 11);
    let mut worst: f64 = 0.0;
    for (e, c) in ground_truth().iter().zip(&theirs) {
        let w = written
            .iter()
            .find(|w| name_of(&w.file) == name_of(&e.file))
            .unwrap();
        let m = w.camera_to_world;
        worst = worst.max((Vector3::new(m[0][3], m[1][3], m[2][3]) - c).norm());
    }
    eprintln!("command line: metric scale {scale:.5}, worst camera centre error {worst:.4} m");
    assert!(worst < 0.1, "worst camera centre {worst} m from the ground truth");
    for file in [
        "points.ply",
        "colmap/cameras.txt",
        "colmap/images.txt",
        "colmap/points3D.txt",
    ] {
        assert!(dir.join("out").join(file).is_file(), "{file}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
