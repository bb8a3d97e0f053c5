//! Cameras from real photos alone, end to end through `nvs poses` and `nvs eval-poses`: castle_p30 (30
//! photos on a loop around a courtyard, no EXIF, rows of identical windows) must come out with the
//! self-calibrated focal, a solution that passes its check, and AUC@30 ≥ 0.98; with a wrong focal forced
//! on it the global solution bends and the check must catch and repair it. Minutes in the dev profile, so
//! ignored by default: `cargo test --release --test cameras_real -- --ignored`.

use std::path::{Path, PathBuf};
use std::process::Command;

fn scene() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/castle_p30")
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("nvs-cameras-real-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Runs `nvs poses` on castle_p30's images with `extra` flags; returns its stderr, report.json and
/// AUC@30 against the ground truth.
fn poses(name: &str, extra: &[&str]) -> (String, serde_json::Value, f64) {
    poses_of(&scene().join("images"), &scene().join("poses.json"), name, extra)
}

/// [`poses`] on the images of `folder`, scored against `reference`.
fn poses_of(folder: &Path, reference: &Path, name: &str, extra: &[&str]) -> (String, serde_json::Value, f64) {
    let out = temp_dir(name);
    let output = Command::new(env!("CARGO_BIN_EXE_nvs"))
        .arg("poses")
        .arg(folder)
        .arg("--out")
        .arg(&out)
        .args(extra)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr).into_owned();
    assert!(output.status.success(), "{stderr}");
    let metrics = out.join("metrics.json");
    let eval = Command::new(env!("CARGO_BIN_EXE_nvs"))
        .arg("eval-poses")
        .arg(out.join("poses.json"))
        .arg(reference)
        .arg("--json")
        .arg(&metrics)
        .output()
        .unwrap();
    assert!(eval.status.success(), "{}", String::from_utf8_lossy(&eval.stderr));
    let metrics: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&metrics).unwrap()).unwrap();
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let auc = metrics["auc_30"].as_f64().unwrap();
    std::fs::remove_dir_all(&out).ok();
    (stderr, report, auc)
}

#[test]
#[ignore = "minutes in the dev profile; run with --release -- --ignored"]
fn castle_p30_defaults_self_calibrate_and_pass_their_check() {
    let (stderr, report, auc) = poses("defaults", &[]);
    assert_eq!(report["focal"]["source"], "self-calibrated", "{stderr}");
    let focal = report["focal"]["focal"].as_f64().unwrap();
    // The survey's focal at this size is 689.9 px.
    assert!((focal / 689.9 - 1.0).abs() < 0.05, "start focal {focal}");
    assert_eq!(report["check"]["passed"], true, "{stderr}");
    assert_eq!(report["registered"], 30);
    assert!(auc >= 0.98, "AUC@30 {auc}\n{stderr}");
}

#[test]
#[ignore = "minutes in the dev profile; run with --release -- --ignored"]
fn castle_p30_with_a_wrong_focal_is_caught_and_repaired() {
    // 1.2 × the longer side, the prior without EXIF: global positioning bends the loop.
    let (stderr, report, auc) = poses("wrong-focal", &["--focal", "921.6"]);
    let attempts = report["attempts"].as_array().unwrap();
    assert_eq!(attempts.len(), 2, "{stderr}");
    assert_eq!(attempts[0]["positioning"], "global");
    assert_eq!(attempts[0]["passed"], false);
    assert_eq!(report["positioning"], "incremental");
    assert_eq!(report["check"]["passed"], true, "{stderr}");
    assert!(auc >= 0.98, "AUC@30 {auc}\n{stderr}");
    // Asked for plainly, global positioning keeps its bent answer, and says so.
    let (stderr, report, auc) = poses(
        "wrong-focal-global",
        &["--focal", "921.6", "--positioning", "global"],
    );
    assert_eq!(report["check"]["passed"], false, "{stderr}");
    assert!(
        stderr.contains("warning: the cameras failed their check"),
        "{stderr}"
    );
    assert!(auc < 0.9, "AUC@30 {auc}");
}

#[test]
#[ignore = "minutes in the dev profile; run with --release -- --ignored"]
fn every_second_castle_image_with_a_wrong_focal_is_repaired_under_the_refined_focal() {
    // 15 images, twice the baselines: started from the prior focal, both placements fail the check, and
    // the solve from pairs verified under bundle adjustment's focal passes.
    let dir = temp_dir("every-second");
    let images = dir.join("images");
    std::fs::create_dir_all(&images).unwrap();
    let truth: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(scene().join("poses.json")).unwrap()).unwrap();
    let mut kept = Vec::new();
    for (k, entry) in truth.into_iter().enumerate() {
        if k % 2 == 0 {
            let file = entry["file"].as_str().unwrap().to_string();
            let name = Path::new(&file).file_name().unwrap();
            std::fs::copy(scene().join(&file), images.join(name)).unwrap();
            kept.push(entry);
        }
    }
    assert_eq!(kept.len(), 15);
    let reference = dir.join("reference.json");
    std::fs::write(&reference, serde_json::to_string(&kept).unwrap()).unwrap();
    let (stderr, report, auc) = poses_of(&images, &reference, "every-second-out", &["--focal", "921.6"]);
    let attempts = report["attempts"].as_array().unwrap();
    assert!(attempts.len() >= 3, "{stderr}");
    assert_eq!(attempts[0]["passed"], false);
    assert!(
        attempts
            .iter()
            .any(|a| (a["focal"].as_f64().unwrap() - 921.6).abs() > 50.0)
    );
    assert_eq!(report["check"]["passed"], true, "{stderr}");
    assert!(auc >= 0.98, "AUC@30 {auc}\n{stderr}");
    std::fs::remove_dir_all(&dir).ok();
}
