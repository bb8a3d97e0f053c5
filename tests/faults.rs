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

/// Trains the bundled lego at 24 px for `steps` steps into `run` with `extra` flags.
fn train_lego(run: &Path, steps: &str, extra: &[&str]) -> (bool, String) {
    let scene = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/lego");
    let mut args = vec![
        "train",
        path(&scene),
        "--out",
        path(run),
        "--steps",
        steps,
        "--max-size",
        "24",
        "--eval-every",
        "0",
    ];
    args.extend_from_slice(extra);
    nvs(&args)
}

/// A run folder is not trained over by mistake: a used folder needs `--resume` or `--force`, `--resume`
/// refuses settings that contradict the run and extends it with a larger `--steps` (and takes a new
/// `--tiles`, which changes only its speed).
#[test]
fn train_keeps_an_existing_run() {
    let dir = temp_dir("train-used");
    let run = dir.join("run");
    let (ok, stderr) = train_lego(&run, "20", &[]);
    assert!(ok, "{stderr}");
    let checkpoint = std::fs::read(run.join("checkpoint.safetensors")).unwrap();

    let (ok, stderr) = train_lego(&run, "20", &[]);
    assert!(
        !ok && stderr.contains("already holds a run") && stderr.contains("--resume"),
        "{stderr}"
    );
    let (ok, stderr) = train_lego(&run, "20", &["--resume", "--seed", "4"]);
    assert!(!ok && stderr.contains("--seed 4 (the run has 0)"), "{stderr}");
    let (ok, stderr) = train_lego(&run, "10", &["--resume"]);
    assert!(!ok && stderr.contains("can only be extended"), "{stderr}");
    assert_eq!(
        std::fs::read(run.join("checkpoint.safetensors")).unwrap(),
        checkpoint
    );

    let (ok, stderr) = train_lego(&run, "30", &["--resume", "--tiles", "8"]);
    assert!(
        ok && stderr.contains("extending the run from 20 to 30 steps"),
        "{stderr}"
    );
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["steps"], 30);
    assert_eq!(config["tiles"], "8");

    // A folder of other files is not a run folder either; --force replaces a run.
    let photos = dir.join("photos");
    std::fs::create_dir_all(&photos).unwrap();
    std::fs::write(photos.join("mine.txt"), b"the user's notes").unwrap();
    let (ok, stderr) = train_lego(&photos, "5", &[]);
    assert!(
        !ok && stderr.contains("already holds files (mine.txt)"),
        "{stderr}"
    );
    let (ok, stderr) = train_lego(&run, "10", &["--force"]);
    assert!(ok, "{stderr}");
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["steps"], 10);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// SIGTERM stops training like Ctrl-C: a checkpoint to resume from and exit status 143; a second
/// training on the same folder meanwhile is refused by the run's lock.
#[cfg(unix)]
#[test]
fn sigterm_stops_training_with_a_checkpoint() {
    let dir = temp_dir("train-term");
    let run = dir.join("run");
    let scene = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/lego");
    let child = Command::new(env!("CARGO_BIN_EXE_nvs"))
        .args([
            "train",
            path(&scene),
            "--out",
            path(&run),
            "--steps",
            "100000",
            "--max-size",
            "24",
        ])
        .args(["--eval-every", "0", "--checkpoint-every", "0"])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // config.json is written when the training loop starts.
    let started = std::time::Instant::now();
    while !run.join("config.json").is_file() {
        assert!(started.elapsed().as_secs() < 300, "training did not start");
        std::thread::sleep(std::time::Duration::from_millis(200));
    }
    let (ok, stderr) = train_lego(&run, "10", &["--resume"]);
    assert!(!ok && stderr.contains("in use by another nvs train"), "{stderr}");
    std::thread::sleep(std::time::Duration::from_secs(2));
    let killed = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    let output = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(143), "{stderr}");
    assert!(
        stderr.contains("--resume") && stderr.contains("SIGTERM"),
        "{stderr}"
    );
    assert!(run.join("checkpoint.safetensors").is_file());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Impossible cameras are refused by the loader, naming the file, the image and the field, before they
/// reach training or an output: poses.json, nerfstudio's transforms.json and a COLMAP text model.
#[test]
fn scene_loading_refuses_impossible_cameras() {
    let dir = temp_dir("cameras");
    image::RgbImage::new(8, 6).save(dir.join("a.png")).unwrap();
    let load = |dir: &Path| nvs::scene::Scene::load(dir, &nvs::scene::LoadOptions::default());
    let refused = |dir: &Path, file: &str, expected: &[&str]| {
        let message = match load(dir) {
            Ok(_) => panic!("{file} with {expected:?} loaded"),
            Err(e) => format!("{e:#}"),
        };
        assert!(
            message.contains(file)
                && message.contains("a.png")
                && expected.iter().any(|e| message.contains(e)),
            "{message} (expected one of {expected:?})"
        );
    };
    let identity = "[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]";
    let scaled = "[[2,0,0,0],[0,2,0,0],[0,0,2,0],[0,0,0,1]]";
    let far = "[[1,0,0,1e30],[0,1,0,0],[0,0,1,0],[0,0,0,1]]";

    let poses = |fx: &str, c2w: &str| {
        format!(
            r#"[{{"file": "a.png", "width": 8, "height": 6, "fx": {fx}, "fy": 7, "cx": 4, "cy": 3,
                "camera_to_world": {c2w}}}]"#
        )
    };
    for (fx, c2w, expected) in [
        ("1e39", identity, &["fx is inf"][..]),
        ("0", identity, &["fx 0", "fx is 0"][..]),
        ("7", scaled, &["orthonormal", "not a rotation"][..]),
        ("7", far, &["the translation is"][..]),
    ] {
        std::fs::write(dir.join("poses.json"), poses(fx, c2w)).unwrap();
        refused(&dir, "poses.json", expected);
    }
    std::fs::write(dir.join("poses.json"), poses("7", identity)).unwrap();
    load(&dir).unwrap();
    std::fs::remove_file(dir.join("poses.json")).unwrap();

    let transforms = |fx: &str, c2w: &str| {
        format!(
            r#"{{"fl_x": {fx}, "fl_y": 7, "cx": 4, "cy": 3, "w": 8, "h": 6,
                "frames": [{{"file_path": "a.png", "transform_matrix": {c2w}}}]}}"#
        )
    };
    for (fx, c2w, expected) in [
        ("1e39", identity, "fx is inf"),
        ("7", scaled, "not a rotation"),
        ("7", far, "the translation is"),
    ] {
        std::fs::write(dir.join("transforms.json"), transforms(fx, c2w)).unwrap();
        refused(&dir, "transforms", &[expected]);
    }
    std::fs::remove_file(dir.join("transforms.json")).unwrap();

    let sparse = dir.join("sparse/0");
    std::fs::create_dir_all(&sparse).unwrap();
    std::fs::create_dir_all(dir.join("images")).unwrap();
    std::fs::rename(dir.join("a.png"), dir.join("images/a.png")).unwrap();
    std::fs::write(sparse.join("cameras.txt"), "1 PINHOLE 8 6 nan 7 4 3\n").unwrap();
    std::fs::write(sparse.join("images.txt"), "1 1 0 0 0 0 0 0 1 a.png\n\n").unwrap();
    std::fs::write(sparse.join("points3D.txt"), "").unwrap();
    refused(&dir, "COLMAP", &["fx is NaN", "fx"]);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A 3DGS PLY's rows that cannot be rendered (NaN, a zero quaternion, an impossible scale) are dropped
/// and counted; a file that is mostly such rows (a wrong byte order reads so) is refused.
#[test]
fn ply_rows_that_cannot_be_rendered_are_dropped_or_refused() {
    let dir = temp_dir("ply");
    let row = |mean: [f32; 3], log_scale: f32, quat: [f32; 4]| nvs::render::gaussians::Gaussians {
        sh_degree: 0,
        means: vec![mean],
        log_scales: vec![[log_scale; 3]],
        quats: vec![quat],
        raw_opacities: vec![1.0],
        sh: vec![0.5; 3],
    };
    let rows = [
        row([0.0, 0.0, 4.0], -1.0, [1.0, 0.0, 0.0, 0.0]),
        row([f32::NAN, 0.0, 4.0], -1.0, [1.0, 0.0, 0.0, 0.0]),
        row([0.0, 1.0, 4.0], -1.0, [0.0; 4]),
        row([1.0, 0.0, 4.0], 50.0, [1.0, 0.0, 0.0, 0.0]),
    ];
    let join = |rows: &[nvs::render::gaussians::Gaussians]| {
        let mut g = rows[0].clone();
        for r in &rows[1..] {
            g.means.extend(&r.means);
            g.log_scales.extend(&r.log_scales);
            g.quats.extend(&r.quats);
            g.raw_opacities.extend(&r.raw_opacities);
            g.sh.extend(&r.sh);
        }
        g
    };
    let mut good = vec![rows[0].clone(); 7];
    good.extend_from_slice(&rows[1..]);
    let ply = dir.join("some_bad.ply");
    nvs::io::ply::write_gaussians(&ply, &join(&good)).unwrap();
    let read = nvs::io::ply::read_gaussians(&ply).unwrap();
    assert_eq!(read.len(), 7);
    assert!(read.means.iter().all(|m| *m == [0.0, 0.0, 4.0]));

    let ply = dir.join("mostly_bad.ply");
    nvs::io::ply::write_gaussians(&ply, &join(&rows)).unwrap();
    let message = format!("{:#}", nvs::io::ply::read_gaussians(&ply).unwrap_err());
    assert!(
        message.contains("3 of its 4 Gaussians cannot be rendered")
            && message.contains("row 1: a value that is not finite")
            && message.contains("row 2: a zero quaternion")
            && message.contains("row 3: a scale beyond"),
        "{message}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Images shrunk to nothing are refused before any work, naming the image.
#[test]
fn train_refuses_images_too_small_to_train() {
    let dir = temp_dir("tiny");
    let (ok, stderr) = train_lego(&dir.join("run"), "5", &["--downscale", "1000"]);
    assert!(
        !ok && stderr.contains("at the loaded size") && stderr.contains("r_0.png"),
        "{stderr}"
    );
    assert!(!dir.join("run/config.json").exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `nvs eval --renders RUN/renders/test --gt SCENE/test` pairs a run's renders (named `test_r_0.png`
/// for the view `test/r_0.png`) with the scene's images.
#[test]
fn eval_pairs_a_runs_renders_with_the_scenes_test_folder() {
    let dir = temp_dir("eval-pairs");
    let (renders, gt) = (dir.join("renders"), dir.join("test"));
    std::fs::create_dir_all(&renders).unwrap();
    std::fs::create_dir_all(&gt).unwrap();
    for name in ["r_0", "r_10"] {
        let img = image::RgbImage::from_fn(16, 12, |x, y| image::Rgb([(x * 9) as u8, (y * 13) as u8, 90]));
        img.save(gt.join(format!("{name}.png"))).unwrap();
        img.save(renders.join(format!("test_{name}.png"))).unwrap();
    }
    let (ok, stderr) = nvs(&["eval", "--renders", path(&renders), "--gt", path(&gt)]);
    assert!(ok, "{stderr}");
    let metrics: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(renders.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(metrics["views"], 2, "{metrics}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A file name the outputs could not write exactly (not UTF-8, or with a line break) is refused before
/// any work, naming the file.
#[test]
fn image_names_the_outputs_cannot_hold_are_refused() {
    use std::os::unix::ffi::OsStrExt;
    let img = image::RgbImage::from_fn(16, 12, |x, y| image::Rgb([(x * 9) as u8, (y * 13) as u8, 90]));
    for (label, name, expected) in [
        ("latin1", &b"caf\xe9.png"[..], "not valid UTF-8"),
        ("newline", &b"two\nlines.png"[..], "control character"),
    ] {
        let dir = temp_dir(&format!("names-{label}"));
        let photos = dir.join("photos");
        std::fs::create_dir_all(&photos).unwrap();
        img.save(photos.join("a.png")).unwrap();
        img.save(photos.join(std::ffi::OsStr::from_bytes(name))).unwrap();
        let (ok, stderr) = nvs(&["poses", path(&photos), "--out", path(&dir.join("out"))]);
        assert!(
            !ok && stderr.contains(expected) && stderr.contains("rename"),
            "{stderr}"
        );
        assert!(!dir.join("out/poses.json").exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

/// Two copies of one photo: the error says they are the same view, not that nothing overlaps.
#[test]
fn copies_of_one_photo_are_named_as_the_same_view() {
    let dir = temp_dir("same-view");
    let photos = dir.join("photos");
    std::fs::create_dir_all(&photos).unwrap();
    let source = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/fountain_p11/images/0000.jpg");
    for name in ["a.jpg", "b.jpg"] {
        std::fs::copy(&source, photos.join(name)).unwrap();
    }
    let (ok, stderr) = nvs(&["poses", path(&photos), "--out", path(&dir.join("out"))]);
    assert!(
        !ok && stderr.contains("a.jpg and b.jpg show the same view") && stderr.contains("different places"),
        "{stderr}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A closed stderr (`nvs poses … 2>&1 | head -1`) drops the progress lines; the work finishes and
/// writes its outputs instead of dying on the first line it cannot print.
#[test]
fn a_closed_pipe_drops_the_progress_lines_not_the_work() {
    use std::process::Stdio;
    let dir = temp_dir("closed-pipe");
    let out = dir.join("out");
    let images = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/fountain_p11/images");
    let mut child = Command::new(env!("CARGO_BIN_EXE_nvs"))
        .args(["poses", path(&images), "--out", path(&out)])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Both pipes closed before the first line is written.
    drop(child.stderr.take());
    drop(child.stdout.take());
    let status = child.wait().unwrap();
    assert!(status.success(), "{status:?}");
    assert!(out.join("poses.json").is_file());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `nvs poses` under an address-space limit (`ulimit -v`, 2 GB): three 12 MP photos are worked at the
/// bounded feature size and registered; a photo whose pixels alone would take most of the limit is
/// refused by name from the memory left, not aborted in the allocator.
#[test]
fn large_photos_stay_within_an_address_space_limit() {
    let dir = temp_dir("ulimit");
    let photos = dir.join("photos");
    std::fs::create_dir_all(&photos).unwrap();
    let source = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/fountain_p11/images");
    for i in 0..3 {
        let image = image::open(source.join(format!("{i:04}.jpg"))).unwrap().to_rgb8();
        let large = image::imageops::resize(&image, 4243, 2829, image::imageops::FilterType::Triangle);
        large.save(photos.join(format!("{i:04}.jpg"))).unwrap();
    }
    let limited = |out: &Path| {
        let script = format!(
            "ulimit -v 2000000 && exec '{}' poses '{}' --out '{}'",
            env!("CARGO_BIN_EXE_nvs"),
            path(&photos),
            path(out)
        );
        let output = Command::new("sh").args(["-c", &script]).output().unwrap();
        (
            output.status,
            String::from_utf8_lossy(&output.stderr).into_owned(),
        )
    };
    let (status, stderr) = limited(&dir.join("out"));
    assert!(status.success(), "{status:?}\n{stderr}");
    assert!(stderr.contains("3/3 images registered"), "{stderr}");

    // 20000×20000 RGB, 1.2 GB of pixels, all zeros (a few MB compressed).
    write_blank_png(&photos.join("huge.png"), 20_000, 20_000);
    let (status, stderr) = limited(&dir.join("out2"));
    assert_eq!(status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("huge.png is 20000×20000") && stderr.contains("shrink the photo"),
        "{stderr}"
    );
    assert!(!dir.join("out2/poses.json").exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A black RGB PNG of `width`×`height`, written row by row so the test never holds its pixels.
fn write_blank_png(path: &Path, width: u32, height: u32) {
    use std::io::Write;
    let chunk = |out: &mut Vec<u8>, kind: &[u8], data: &[u8]| {
        let mut crc = flate2::Crc::new();
        crc.update(kind);
        crc.update(data);
        out.extend_from_slice(&(data.len() as u32).to_be_bytes());
        out.extend_from_slice(kind);
        out.extend_from_slice(data);
        out.extend_from_slice(&crc.sum().to_be_bytes());
    };
    let mut ihdr = width.to_be_bytes().to_vec();
    ihdr.extend_from_slice(&height.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    let mut encoder = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::fast());
    let row = vec![0u8; 1 + 3 * width as usize];
    for _ in 0..height {
        encoder.write_all(&row).unwrap();
    }
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    chunk(&mut png, b"IHDR", &ihdr);
    chunk(&mut png, b"IDAT", &encoder.finish().unwrap());
    chunk(&mut png, b"IEND", &[]);
    std::fs::write(path, png).unwrap();
}

/// Without a terminal the progress bar is hidden and a line every 100 steps says where the run is and
/// the time left at its recent pace.
#[test]
fn progress_lines_without_a_terminal_give_the_time_left() {
    let dir = temp_dir("eta");
    let (ok, stderr) = train_lego(&dir.join("run"), "100", &[]);
    assert!(ok, "{stderr}");
    let line = stderr
        .lines()
        .find(|l| l.starts_with("step 100/100:"))
        .unwrap_or_else(|| panic!("no progress line in:\n{stderr}"));
    assert!(line.contains("steps/s") && line.contains("| ETA "), "{line}");
    std::fs::remove_dir_all(&dir).unwrap();
}
