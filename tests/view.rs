//! `nvs view` in a real browser: Debian's Chromium (headless, software WebGL) driven by playwright-core
//! (`tests/browser`, installed by tests/run.sh). The page's view of a lego training camera against
//! `nvs render` of the same camera at 400×400, the live page following `nvs train --view`, and the
//! server answering nothing outside the run.

use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("nvs-view-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn path(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn nvs(args: &[&str]) -> String {
    let output = Command::new(env!("CARGO_BIN_EXE_nvs"))
        .args(args)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr).into_owned();
    assert!(output.status.success(), "nvs {args:?} failed:\n{stderr}");
    stderr
}

/// The bundled lego with 2 of its 200 test views, so that the evaluation after training is short.
fn lego(dir: &Path) -> PathBuf {
    let source = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/lego");
    let scene = dir.join("lego");
    std::fs::create_dir_all(scene.join("test")).unwrap();
    std::fs::copy(
        source.join("transforms_train.json"),
        scene.join("transforms_train.json"),
    )
    .unwrap();
    let train = scene.join("train");
    std::fs::create_dir_all(&train).unwrap();
    for entry in std::fs::read_dir(source.join("train")).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), train.join(entry.file_name())).unwrap();
    }
    let mut test: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(source.join("transforms_test.json")).unwrap()).unwrap();
    test["frames"].as_array_mut().unwrap().truncate(2);
    for frame in test["frames"].as_array().unwrap() {
        let name = format!(
            "{}.png",
            frame["file_path"].as_str().unwrap().trim_start_matches("./")
        );
        std::fs::copy(source.join(&name), scene.join(&name)).unwrap();
    }
    std::fs::write(scene.join("transforms_test.json"), test.to_string()).unwrap();
    scene
}

/// Starts `nvs ARGS` and reads its stderr until it names the page's address; the rest of stderr is
/// drained on a thread and returned by the handle when the process ends.
fn start_serving(args: &[&str]) -> (Child, String, std::thread::JoinHandle<String>) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_nvs"))
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let mut seen = String::new();
    let url = loop {
        let Some(Ok(line)) = lines.next() else {
            panic!("nvs {args:?} ended before serving:\n{seen}");
        };
        seen.push_str(&line);
        seen.push('\n');
        if let Some(at) = line.find("http://") {
            break line[at..].split_whitespace().next().unwrap().to_string();
        }
    };
    let rest = std::thread::spawn(move || {
        let mut rest = seen;
        for line in lines.map_while(Result::ok) {
            rest.push_str(&line);
            rest.push('\n');
        }
        rest
    });
    (child, url, rest)
}

/// The page's states at each shot (window.nvsView), from `tests/browser/shot.mjs`.
fn screenshot(url: &str, out: &Path, extra: &[&str]) -> Vec<serde_json::Value> {
    let browser = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/browser");
    assert!(
        browser.join("node_modules/playwright-core").is_dir() && Path::new("/usr/bin/chromium").exists(),
        "the viewer test needs Chromium and playwright-core: run `bash tests/run.sh`, which installs them \
         (Debian's chromium package, `npm ci` in tests/browser)"
    );
    let output = Command::new("node")
        .current_dir(&browser)
        .arg("shot.mjs")
        .arg(url)
        .arg(out)
        .args(extra)
        .output()
        .expect("node (Node.js) is needed for the viewer test");
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success(),
        "the browser failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    stdout
        .lines()
        .filter(|l| l.starts_with('{'))
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn psnr(a: &Path, b: &Path) -> f64 {
    let a = image::open(a).unwrap().to_rgb8();
    let b = image::open(b).unwrap().to_rgb8();
    assert_eq!(a.dimensions(), b.dimensions());
    let mse: f64 = a
        .as_raw()
        .iter()
        .zip(b.as_raw())
        .map(|(&x, &y)| ((x as f64 - y as f64) / 255.0).powi(2))
        .sum::<f64>()
        / a.as_raw().len() as f64;
    10.0 * (1.0 / mse.max(1e-12)).log10()
}

/// The status line of a raw request to the server (what a browser would not send, too).
fn status_of(address: &str, request: &str) -> String {
    let mut stream = std::net::TcpStream::connect(address).unwrap();
    stream.write_all(request.as_bytes()).unwrap();
    let mut answer = Vec::new();
    let _ = stream.read_to_end(&mut answer);
    let answer = String::from_utf8_lossy(&answer);
    answer.lines().next().unwrap_or_default().to_string()
}

fn interrupt(child: &Child) {
    let status = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
}

#[test]
fn the_page_shows_a_training_camera_as_nvs_renders_it() {
    let dir = temp_dir("camera");
    let run = dir.join("run");
    let scene = lego(&dir);
    nvs(&[
        "train",
        path(&scene),
        "--out",
        path(&run),
        "--steps",
        "300",
        "--eval-every",
        "0",
    ]);

    // Camera 3 (a training view, 200×200) at 400×400: the intrinsics scaled by 2.
    let cameras: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("cameras.json")).unwrap()).unwrap();
    let camera = &cameras[3];
    assert_ne!(camera["split"], "test");
    let mut scaled = serde_json::Map::new();
    scaled.insert("file".into(), "camera3.png".into());
    for key in ["width", "height"] {
        scaled.insert(key.into(), (camera[key].as_u64().unwrap() * 2).into());
    }
    for key in ["fx", "fy", "cx", "cy"] {
        scaled.insert(key.into(), (camera[key].as_f64().unwrap() * 2.0).into());
    }
    scaled.insert("camera_to_world".into(), camera["camera_to_world"].clone());
    let poses = dir.join("camera3.json");
    std::fs::write(&poses, serde_json::to_string(&[scaled]).unwrap()).unwrap();
    let renders = dir.join("renders");
    nvs(&[
        "render",
        path(&run),
        "--cameras",
        path(&poses),
        "--out",
        path(&renders),
    ]);

    let (child, url, rest) = start_serving(&["view", path(&run), "--port", "0"]);
    let shot = dir.join("page.png");
    let states = screenshot(
        &format!("{url}?camera=3&width=400&height=400"),
        &shot,
        &["--camera", "3"],
    );
    assert_eq!(states[0]["camera"], 3, "{states:?}");
    let db = psnr(&shot, &renders.join("camera3.png"));
    eprintln!("page against nvs render, camera 3 at 400×400: {db:.2} dB");
    assert!(db >= 30.0, "{db:.2} dB");

    // Nothing outside the run answers, however the path is spelled; a forged Host is refused.
    let address = url.trim_start_matches("http://").trim_end_matches('/');
    for target in [
        "/../config.json",
        "/assets/../../Cargo.toml",
        "/assets/%2e%2e/%2e%2e/Cargo.toml",
        "/assets/..%2f..%2fCargo.toml",
        "//etc/passwd",
        "/etc/passwd",
        "/config.json",
        "/checkpoint.safetensors",
        "/image/3/../../config.json",
        "/image/..%2fconfig.json",
        "/image/99999",
    ] {
        let status = status_of(
            address,
            &format!("GET {target} HTTP/1.1\r\nHost: {address}\r\nConnection: close\r\n\r\n"),
        );
        assert!(status.contains(" 404"), "{target}: {status}");
    }
    let ok = status_of(
        address,
        &format!("GET /image/3 HTTP/1.1\r\nHost: {address}\r\nConnection: close\r\n\r\n"),
    );
    assert!(ok.contains(" 200"), "{ok}");
    let forged = status_of(
        address,
        "GET / HTTP/1.1\r\nHost: attacker.example\r\nConnection: close\r\n\r\n",
    );
    assert!(forged.contains(" 403"), "{forged}");

    // Ctrl-C stops it cleanly.
    let mut child = child;
    interrupt(&child);
    let status = child.wait().unwrap();
    let log = rest.join().unwrap();
    assert!(status.success(), "{status:?}\n{log}");
    assert!(log.contains("stopped"), "{log}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_live_page_follows_the_training() {
    let dir = temp_dir("live");
    let run = dir.join("run");
    let scene = lego(&dir);
    let (mut child, url, rest) = start_serving(&[
        "train",
        path(&scene),
        "--out",
        path(&run),
        "--steps",
        "20000",
        "--snapshot-every",
        "300",
        "--eval-every",
        "0",
        "--view",
        "--port",
        "0",
    ]);
    let (first, second) = (dir.join("first.png"), dir.join("second.png"));
    // The page reloads the model every 300 steps, while training takes the cores: a few frames each.
    // The first model comes at step 300, which on a machine busy with other work can take several
    // minutes, so each wait may take up to ten.
    let states = screenshot(
        &url,
        &first,
        &["--frames", "20", "--newer", path(&second), "--timeout", "600"],
    );
    interrupt(&child);
    let status = child.wait().unwrap();
    let log = rest.join().unwrap();
    assert_eq!(
        status.code(),
        Some(130),
        "Ctrl-C stops the training with its checkpoint:\n{log}"
    );
    assert_eq!(states.len(), 2, "{states:?}");
    let steps: Vec<u64> = states.iter().map(|s| s["step"].as_u64().unwrap()).collect();
    eprintln!(
        "the live page showed step {} and then step {}",
        steps[0], steps[1]
    );
    assert!(steps[1] > steps[0], "{states:?}");
    assert_ne!(states[0]["version"], states[1]["version"]);
    // The two frames differ: the model on screen changed.
    assert!(psnr(&first, &second) < 60.0);
    assert!(run.join("checkpoint.safetensors").is_file(), "{log}");
    std::fs::remove_dir_all(&dir).unwrap();
}
