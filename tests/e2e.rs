//! End to end as a user runs it: `nvs train FOLDER` on a folder that holds only photos (the COLMAP-free
//! path: cameras from features, every 8th image held out, training with pose refinement, test-pose
//! optimisation, evaluation) leaves a complete run folder. A tiny case: the 11 fountain_p11 photos at
//! 48 px and a few steps, so it checks the joins between the stages, not the quality.

use std::path::{Path, PathBuf};
use std::process::Command;

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("nvs-e2e-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{} is not JSON: {e}", path.display()))
}

/// From the `initial points: K of the N estimated points (…), and T triangulated with the estimated
/// cameras` line: `(K, T)`.
fn initial_points(stderr: &str) -> (usize, usize) {
    let line = stderr
        .lines()
        .find(|l| l.starts_with("initial points: "))
        .unwrap_or_else(|| panic!("no initial points line in:\n{stderr}"));
    let number_before = |marker: &str| -> usize {
        let head = &line[..line
            .find(marker)
            .unwrap_or_else(|| panic!("{marker:?} not in {line:?}"))];
        let word = head.split_whitespace().last().unwrap_or_default();
        word.parse()
            .unwrap_or_else(|_| panic!("{word:?} in {line:?} is not a count"))
    };
    (
        number_before(" of the "),
        number_before(" triangulated with the estimated cameras"),
    )
}

#[test]
fn colmap_free_train_leaves_a_complete_run_folder() {
    let dir = temp_dir("fountain");
    let photos = dir.join("photos");
    std::fs::create_dir_all(&photos).unwrap();
    let source = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/fountain_p11/images");
    let mut names: Vec<String> = std::fs::read_dir(&source)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".jpg"))
        .collect();
    names.sort();
    assert_eq!(names.len(), 11);
    for name in &names {
        std::fs::copy(source.join(name), photos.join(name)).unwrap();
    }
    let run = dir.join("run");
    let output = Command::new(env!("CARGO_BIN_EXE_nvs"))
        .args(["train", photos.to_str().unwrap(), "--out", run.to_str().unwrap()])
        .args([
            "--steps",
            "20",
            "--max-size",
            "48",
            "--eval-every",
            "0",
            "--checkpoint-every",
            "0",
            "--test-pose-steps",
            "10",
        ])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "nvs train failed:\n{stderr}");

    // The estimated test cameras were optimised with the Gaussians frozen before scoring.
    assert!(
        stderr.contains("test poses: 2 views × 10 steps"),
        "no test-pose optimisation in:\n{stderr}"
    );
    for file in ["config.json", "cameras.json", "point_cloud.ply", "metrics.json"] {
        assert!(
            run.join(file).is_file(),
            "{file} is missing from the run folder; stderr:\n{stderr}"
        );
    }
    // The cameras' report: where the focal came from and the check of the solution, also on stderr.
    let report = json(&run.join("sfm/report.json"));
    assert_eq!(report["registered"], 11);
    assert_eq!(report["check"]["passed"], true, "{stderr}");
    assert!(report["focal"]["source"].is_string());
    assert!(stderr.contains("check: passed"), "{stderr}");
    // The start: the SfM's points that two training images see, and the points the estimated cameras
    // triangulate from the training images' matches, all of them.
    let (kept, triangulated) = initial_points(&stderr);
    assert!(kept > 0 && triangulated > 0, "{stderr}");
    assert!(
        stderr.contains(&format!("initialising from {} scene points", kept + triangulated)),
        "the start is not both sets of points:\n{stderr}"
    );
    let config = json(&run.join("config.json"));
    assert_eq!(config["steps"], 20);
    assert_eq!(config["pose_opt"], true, "estimated poses are refined");
    // Every photo has a camera; i % 8 == 0 in sorted order (0000.jpg, 0008.jpg) are the test views.
    // `file` is relative to the photo folder, which config.json names.
    let cameras = json(&run.join("cameras.json"));
    let mut files: Vec<&str> = cameras
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["file"].as_str().unwrap())
        .collect();
    files.sort();
    assert_eq!(files, names, "cameras.json names other files");
    // Each entry also carries graphdeco's keys: the centre and the camera-to-world rotation.
    for (i, entry) in cameras.as_array().unwrap().iter().enumerate() {
        let c2w = &entry["camera_to_world"];
        let stem = entry["file"].as_str().unwrap().split('.').next().unwrap();
        assert_eq!(entry["id"], i);
        assert_eq!(entry["img_name"], stem);
        for r in 0..3 {
            assert_eq!(entry["position"][r], c2w[r][3], "{entry}");
            for c in 0..3 {
                assert_eq!(entry["rotation"][r][c], c2w[r][c], "{entry}");
            }
        }
    }
    let scene = config["scene"].as_str().unwrap();
    assert!(
        Path::new(scene).is_absolute() && Path::new(scene).join(files[0]).is_file(),
        "config.json's scene {scene} does not hold {}",
        files[0]
    );
    let ply = std::fs::read(run.join("point_cloud.ply")).unwrap();
    assert!(ply.starts_with(b"ply") && ply.len() > 1000);

    let metrics = json(&run.join("metrics.json"));
    for key in ["psnr", "ssim", "lpips_alex", "lpips_vgg"] {
        assert!(metrics.get(key).is_some(), "metrics.json lacks {key}: {metrics}");
    }
    let psnr = metrics["psnr"].as_f64().unwrap();
    let ssim = metrics["ssim"].as_f64().unwrap();
    assert!(
        psnr.is_finite() && psnr > 5.0 && ssim > 0.0 && ssim <= 1.0,
        "PSNR {psnr}, SSIM {ssim}"
    );
    // LPIPS is a number or null (weights absent), never anything else.
    for key in ["lpips_alex", "lpips_vgg"] {
        assert!(
            metrics[key].is_null() || metrics[key].as_f64().is_some_and(|v| v >= 0.0),
            "{key}: {}",
            metrics[key]
        );
    }

    let renders: Vec<String> = std::fs::read_dir(run.join("renders/test"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(renders.len(), 2, "test renders: {renders:?}");
    let mut renders_sorted = renders.clone();
    renders_sorted.sort();
    assert_eq!(
        renders_sorted,
        ["0000.png", "0008.png"],
        "test renders are named by photo"
    );
    let render = image::open(run.join("renders/test").join(&renders[0])).unwrap();
    assert_eq!(render.width().max(render.height()), 48);
    // The preview a person looks at: test renders beside their ground truth.
    let preview_path = run.join("preview.png");
    assert!(
        preview_path.is_file(),
        "preview.png is missing from the run folder; stderr:\n{stderr}"
    );
    let preview = image::open(&preview_path).unwrap();
    assert!(preview.width() > 2 * render.width() && preview.height() > 2 * render.height());

    // `nvs eval RUN`, from another directory, scores the run's own cameras (the optimised test
    // cameras) and reproduces the scores of the training run.
    let output = Command::new(env!("CARGO_BIN_EXE_nvs"))
        .args(["eval", run.to_str().unwrap()])
        .current_dir(std::env::temp_dir())
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "nvs eval failed:\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let again = json(&run.join("metrics.json"));
    let psnr_again = again["psnr"].as_f64().unwrap();
    assert!(
        (psnr_again - psnr).abs() < 1e-3,
        "nvs eval gives {psnr_again} dB, the run {psnr} dB"
    );
    assert_eq!(metrics["test_pose_steps"], 10);
    assert!(metrics["cameras_seconds"].as_f64().is_some_and(|s| s > 0.0));
    assert!(metrics["evaluation_seconds"].as_f64().is_some_and(|s| s > 0.0));

    // `nvs eval RUN --test-pose-steps N` optimises the test cameras again from their estimated
    // start: the run's own 10 steps score as the run did (up to the order of the GPU's atomic
    // sums); 0 scores the estimated cameras, which cameras.json then holds, so a plain `nvs eval`
    // scores them again.
    let eval = |extra: &[&str]| -> serde_json::Value {
        let output = Command::new(env!("CARGO_BIN_EXE_nvs"))
            .args(["eval", run.to_str().unwrap()])
            .args(extra)
            .output()
            .unwrap();
        assert!(
            output.status.success(),
            "nvs eval {extra:?} failed:\n{}",
            String::from_utf8_lossy(&output.stderr)
        );
        json(&run.join("metrics.json"))
    };
    let redone = eval(&["--test-pose-steps", "10"]);
    assert_eq!(redone["test_pose_steps"], 10);
    let psnr_redone = redone["psnr"].as_f64().unwrap();
    assert!(
        (psnr_redone - psnr).abs() < 0.05,
        "re-optimised test cameras give {psnr_redone} dB, the run {psnr} dB"
    );
    let estimated = eval(&["--test-pose-steps", "0"]);
    assert_eq!(estimated["test_pose_steps"], 0);
    let psnr_estimated = estimated["psnr"].as_f64().unwrap();
    let plain = eval(&[]);
    assert_eq!(plain["test_pose_steps"], 0);
    assert!((plain["psnr"].as_f64().unwrap() - psnr_estimated).abs() < 1e-3);

    // `nvs render` along an orbit: the frames and the poses.json of the cameras they show, a posed
    // sequence (how the long-capture runs are generated).
    let orbit = dir.join("orbit");
    let output = Command::new(env!("CARGO_BIN_EXE_nvs"))
        .args([
            "render",
            run.to_str().unwrap(),
            "--cameras",
            "orbit",
            "--frames",
            "60",
        ])
        .args(["--out", orbit.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "nvs render failed:\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let entries = nvs::scene::poses_json::read_poses_json(&orbit.join("poses.json")).unwrap();
    assert_eq!(entries.len(), 60);
    for e in &entries {
        let frame = image::open(orbit.join(&e.file)).unwrap();
        assert_eq!((frame.width(), frame.height()), (e.width, e.height));
    }

    // graphdeco's layout: the test renders with their own images beside them, scored by `nvs eval
    // --renders --gt` as the run scored itself (8-bit ground truth: within 0.2 dB).
    let graphdeco = dir.join("graphdeco");
    let (renders, gt) = (graphdeco.join("renders"), graphdeco.join("gt"));
    for args in [
        vec![
            "render",
            run.to_str().unwrap(),
            "--cameras",
            "test",
            "--gt",
            "--out",
            graphdeco.to_str().unwrap(),
        ],
        vec![
            "eval",
            "--renders",
            renders.to_str().unwrap(),
            "--gt",
            gt.to_str().unwrap(),
        ],
    ] {
        let output = Command::new(env!("CARGO_BIN_EXE_nvs"))
            .args(&args)
            .output()
            .unwrap();
        assert!(
            output.status.success(),
            "nvs {args:?}:\n{}",
            String::from_utf8_lossy(&output.stderr)
        );
    }
    let scored = json(&graphdeco.join("renders/metrics.json"));
    assert_eq!(scored["views"], plain["views"]);
    let psnr = scored["psnr"].as_f64().unwrap();
    assert!(
        (psnr - psnr_estimated).abs() < 0.2,
        "{psnr} against the run's {psnr_estimated}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn colmap_free_train_with_vggt_names_the_missing_weights() {
    let dir = temp_dir("vggt-weights");
    let photos = dir.join("photos");
    std::fs::create_dir_all(&photos).unwrap();
    let source = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/fountain_p11/images");
    for name in ["0000.jpg", "0001.jpg"] {
        std::fs::copy(source.join(name), photos.join(name)).unwrap();
    }
    let run = dir.join("run");
    let train = |extra: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_nvs"))
            .args(["train", photos.to_str().unwrap(), "--out", run.to_str().unwrap()])
            .args(["--init", "vggt"])
            .args(extra)
            .output()
            .unwrap()
    };
    let output = train(&[]);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success(), "succeeded without weights:\n{stderr}");
    assert!(stderr.contains("--weights"), "no hint at --weights in:\n{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");

    let missing = dir.join("no_such_model.safetensors");
    let output = train(&["--weights", missing.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        !output.status.success(),
        "succeeded with a missing weights file:\n{stderr}"
    );
    assert!(
        stderr.contains("no_such_model.safetensors"),
        "the missing file is not named in:\n{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
    std::fs::remove_dir_all(&dir).unwrap();
}
