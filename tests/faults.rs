//! A user's files are never lost: `nvs render` and `nvs poses` refuse to replace a file nvs did not write
//! and to write into the folder they read, `nvs train` to use the photo folder as its run folder, before
//! any work is done, and leave the files untouched.

use std::path::{Path, PathBuf};
use std::process::Command;

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("nvs-faults-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn nvs(args: &[&str]) -> (bool, String) {
    let output = Command::new(env!("CARGO_BIN_EXE_nvs"))
        .args(args)
        .output()
        .unwrap();
    (
        output.status.success(),
        String::from_utf8_lossy(&output.stderr).into_owned(),
    )
}

fn path(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn render_never_replaces_a_users_photo() {
    let dir = temp_dir("render");
    // One Gaussian and one camera named like the user's photo.
    let gaussians = nvs::render::gaussians::Gaussians {
        sh_degree: 0,
        means: vec![[0.0, 0.0, 4.0]],
        log_scales: vec![[-1.0; 3]],
        quats: vec![[1.0, 0.0, 0.0, 0.0]],
        raw_opacities: vec![2.0],
        sh: vec![0.5; 3],
    };
    let ply = dir.join("scene.ply");
    nvs::io::ply::write_gaussians(&ply, &gaussians).unwrap();
    let cameras = dir.join("cameras.json");
    std::fs::write(
        &cameras,
        r#"[{"file": "image000.png", "width": 32, "height": 24, "fx": 30, "fy": 30, "cx": 16, "cy": 12,
            "camera_to_world": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}]"#,
    )
    .unwrap();
    let photos = dir.join("photos");
    std::fs::create_dir_all(&photos).unwrap();
    std::fs::write(photos.join("image000.png"), b"the user's photo").unwrap();
    let (ok, stderr) = nvs(&[
        "render",
        path(&ply),
        "--cameras",
        path(&cameras),
        "--out",
        path(&photos),
    ]);
    assert!(!ok);
    assert!(
        stderr.contains("image000.png") && stderr.contains("not written by nvs"),
        "{stderr}"
    );
    assert_eq!(
        std::fs::read(photos.join("image000.png")).unwrap(),
        b"the user's photo"
    );
    assert!(!photos.join("poses.json").exists());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn poses_never_replaces_a_scenes_poses_json_nor_writes_into_its_input() {
    let dir = temp_dir("poses");
    let scene = dir.join("kermit");
    let images = scene.join("images");
    std::fs::create_dir_all(&images).unwrap();
    let source = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/kermit");
    for entry in std::fs::read_dir(source.join("images")).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), images.join(entry.file_name())).unwrap();
    }
    let reference = std::fs::read(source.join("poses.json")).unwrap();
    std::fs::write(scene.join("poses.json"), &reference).unwrap();
    let (ok, stderr) = nvs(&["poses", path(&images), "--out", path(&scene)]);
    assert!(!ok);
    assert!(
        stderr.contains("poses.json") && stderr.contains("not written by nvs"),
        "{stderr}"
    );
    assert_eq!(std::fs::read(scene.join("poses.json")).unwrap(), reference);
    let (ok, stderr) = nvs(&["poses", path(&images), "--out", path(&images)]);
    assert!(!ok && stderr.contains("input folder"), "{stderr}");
    // Arguments are checked before the camera stage too.
    let elsewhere = dir.join("out");
    let (ok, stderr) = nvs(&["poses", path(&images), "--out", path(&elsewhere), "--focal", "0"]);
    assert!(!ok && stderr.contains("--focal must be a positive"), "{stderr}");
    assert!(!elsewhere.exists());
    // Refused before the camera stage: nothing was written.
    assert!(!scene.join("points.ply").exists() && !images.join("poses.json").exists());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn train_refuses_the_photo_folder_as_its_run_folder() {
    let dir = temp_dir("train");
    let photos = dir.join("photos");
    std::fs::create_dir_all(&photos).unwrap();
    let source = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/kermit/images");
    for entry in std::fs::read_dir(&source).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), photos.join(entry.file_name())).unwrap();
    }
    let before = std::fs::read_dir(&photos).unwrap().count();
    let (ok, stderr) = nvs(&["train", path(&photos), "--out", path(&photos), "--steps", "5"]);
    assert!(!ok && stderr.contains("run folder of its own"), "{stderr}");
    assert_eq!(
        std::fs::read_dir(&photos).unwrap().count(),
        before,
        "a file was added to the photos"
    );
    std::fs::remove_dir_all(&dir).ok();
}
