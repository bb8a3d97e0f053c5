//! What `nvs view` answers to each request: the page and its vendored assets, compiled into the binary,
//! and a fixed set of the run's files, each by name or by camera index. No request path is ever joined
//! onto a folder, so nothing outside the run can be reached, whatever the path spells.

use std::path::{Path, PathBuf};

use serde_json::{Value, json};

use crate::run::folder::RunFolder;
use crate::scene::poses_json::PoseEntry;
use crate::train::config::TrainConfig;

/// What a request is answered with.
#[derive(Debug)]
pub enum Reply {
    Asset {
        content_type: &'static str,
        bytes: &'static [u8],
    },
    Json(Value),
    File {
        content_type: &'static str,
        path: PathBuf,
    },
    NotFound,
}

/// What is being viewed: a run folder, or a 3DGS PLY file made anywhere.
#[derive(Clone, Debug)]
pub enum Site {
    Run(RunFolder),
    Ply(PathBuf),
}

/// The page, its script and the vendored renderer (three.js and Spark, MIT; their licences beside them).
const ASSETS: &[(&str, &str, &[u8])] = &[
    (
        "index.html",
        "text/html; charset=utf-8",
        include_bytes!("../../viewer/index.html"),
    ),
    (
        "viewer.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../../viewer/viewer.js"),
    ),
    (
        "three.module.min.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../../viewer/vendor/three.module.min.js"),
    ),
    (
        "three.core.min.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../../viewer/vendor/three.core.min.js"),
    ),
    (
        "spark.module.min.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../../viewer/vendor/spark.module.min.js"),
    ),
    (
        "addons/controls/OrbitControls.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../../viewer/vendor/addons/controls/OrbitControls.js"),
    ),
    (
        "addons/postprocessing/Pass.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../../viewer/vendor/addons/postprocessing/Pass.js"),
    ),
    (
        "LICENSE-three",
        "text/plain; charset=utf-8",
        include_bytes!("../../viewer/vendor/LICENSE-three"),
    ),
    (
        "LICENSE-spark",
        "text/plain; charset=utf-8",
        include_bytes!("../../viewer/vendor/LICENSE-spark"),
    ),
];

impl Site {
    /// The PLY the page shows: the run's point_cloud.ply (rewritten by a training run every
    /// `--snapshot-every` steps), or the file given.
    pub fn splats(&self) -> PathBuf {
        match self {
            Site::Run(run) => run.point_cloud(),
            Site::Ply(path) => path.clone(),
        }
    }

    /// The answer to a GET of `url` (path and query).
    pub fn reply(&self, url: &str) -> Reply {
        let path = url.split(['?', '#']).next().unwrap_or_default();
        match path {
            "/" | "/index.html" => asset("index.html"),
            "/api/run" => Reply::Json(self.description()),
            "/api/progress" => Reply::Json(self.progress()),
            "/splats.ply" if self.splats().is_file() => Reply::File {
                content_type: "application/octet-stream",
                path: self.splats(),
            },
            _ => {
                if let Some(name) = path.strip_prefix("/assets/") {
                    asset(name)
                } else if let Some(index) = path.strip_prefix("/image/") {
                    self.image(index)
                } else {
                    Reply::NotFound
                }
            }
        }
    }

    /// The run for the page: its name, background, cameras and metrics.
    fn description(&self) -> Value {
        match self {
            Site::Ply(path) => json!({
                "name": path.file_name().map(|n| n.to_string_lossy().into_owned()),
                "background": null,
                "cameras": [],
                "metrics": null,
                "frame": crate::io::ply::read_gaussians(path).ok().and_then(|g| frame(&g.means)),
            }),
            Site::Run(run) => {
                let config = run.read_config_if_any().ok().flatten();
                let background = config.as_ref().map(|c| c.background);
                let entries = run.read_cameras().unwrap_or_default();
                let cameras: Vec<Value> = entries
                    .iter()
                    .enumerate()
                    .map(|(index, entry)| {
                        json!({
                            "index": index,
                            "file": entry.file,
                            "split": entry.split,
                            "width": entry.width,
                            "height": entry.height,
                            "fx": entry.fx,
                            "fy": entry.fy,
                            "cx": entry.cx,
                            "cy": entry.cy,
                            "camera_to_world": entry.camera_to_world,
                            "image": config.as_ref().and_then(|c| image_file(c, entry)).is_some(),
                        })
                    })
                    .collect();
                let metrics = std::fs::read_to_string(run.metrics())
                    .ok()
                    .and_then(|text| serde_json::from_str::<Value>(&text).ok());
                json!({
                    "name": run.path().file_name().map(|n| n.to_string_lossy().into_owned()),
                    "background": background,
                    "cameras": cameras,
                    "metrics": metrics,
                    "steps": config.map(|c| c.steps),
                })
            }
        }
    }

    /// The model's version (its file's modification time and length: the page reloads when it
    /// changes) and the training's progress.json when there is one.
    fn progress(&self) -> Value {
        let version = std::fs::metadata(self.splats()).ok().map(|m| {
            let modified = m
                .modified()
                .ok()
                .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
                .map_or(0, |d| d.as_nanos());
            format!("{modified}-{}", m.len())
        });
        let progress = match self {
            Site::Run(run) => std::fs::read_to_string(run.progress())
                .ok()
                .and_then(|text| serde_json::from_str::<Value>(&text).ok()),
            Site::Ply(_) => None,
        };
        json!({ "version": version, "progress": progress })
    }

    /// The ground-truth image of camera `index` (decimal digits only), as the run's scene holds it.
    fn image(&self, index: &str) -> Reply {
        if index.is_empty() || !index.bytes().all(|b| b.is_ascii_digit()) || index.len() > 9 {
            return Reply::NotFound;
        }
        let Ok(index) = index.parse::<usize>() else {
            return Reply::NotFound;
        };
        match self.image_path(index) {
            Some(path) => Reply::File {
                content_type: image_type(&path),
                path,
            },
            None => Reply::NotFound,
        }
    }

    /// The image of camera `index` (see [`image_file`]).
    fn image_path(&self, index: usize) -> Option<PathBuf> {
        let Site::Run(run) = self else { return None };
        let config = run.read_config_if_any().ok()??;
        let entry = run.read_cameras().ok()?.into_iter().nth(index)?;
        image_file(&config, &entry)
    }
}

/// A camera's image: the entry's `file` in the scene folder config.json names, when it is an image
/// file there (a `file` that climbs out of the scene folder names nothing).
fn image_file(config: &TrainConfig, entry: &PoseEntry) -> Option<PathBuf> {
    let inside = Path::new(&entry.file)
        .components()
        .all(|c| matches!(c, std::path::Component::Normal(_) | std::path::Component::CurDir));
    if !inside {
        return None;
    }
    let path = config.scene.join(&entry.file);
    (path.is_file() && image_type(&path) != "application/octet-stream").then_some(path)
}

/// Where to look at a model without cameras: the per-axis median of the splats' centres and the 90th
/// percentile of their distances to it (a bounding box would follow the few splats far out).
fn frame(means: &[[f32; 3]]) -> Option<Value> {
    if means.is_empty() {
        return None;
    }
    let median = |mut v: Vec<f32>| {
        v.sort_by(f32::total_cmp);
        v[v.len() / 2]
    };
    let centre: [f32; 3] = std::array::from_fn(|axis| median(means.iter().map(|m| m[axis]).collect()));
    let mut distances: Vec<f32> = means
        .iter()
        .map(|m| (0..3).map(|a| (m[a] - centre[a]).powi(2)).sum::<f32>().sqrt())
        .collect();
    distances.sort_by(f32::total_cmp);
    let radius = distances[(distances.len() * 9) / 10].max(1e-6);
    Some(json!({ "centre": centre, "radius": radius }))
}

fn asset(name: &str) -> Reply {
    match ASSETS.iter().find(|(n, _, _)| *n == name) {
        Some(&(_, content_type, bytes)) => Reply::Asset { content_type, bytes },
        None => Reply::NotFound,
    }
}

fn image_type(path: &Path) -> &'static str {
    let extension = path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase());
    match extension.as_deref() {
        Some("png") => "image/png",
        Some("jpg" | "jpeg") => "image/jpeg",
        Some("webp") => "image/webp",
        Some("gif") => "image/gif",
        _ => "application/octet-stream",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_asset_is_found_and_nothing_else() {
        let site = Site::Ply(PathBuf::from("/nonexistent/model.ply"));
        for (name, _, bytes) in ASSETS {
            match site.reply(&format!("/assets/{name}")) {
                Reply::Asset { bytes: b, .. } => assert_eq!(b.len(), bytes.len()),
                other => panic!("{name}: {other:?}"),
            }
        }
        assert!(matches!(site.reply("/"), Reply::Asset { .. }));
        assert!(matches!(site.reply("/?camera=3"), Reply::Asset { .. }));
        for url in [
            "/assets/../Cargo.toml",
            "/assets/%2e%2e/Cargo.toml",
            "/assets//etc/passwd",
            "/assets/",
            "/etc/passwd",
            "//etc/passwd",
            "/splats.ply",
            "/image/0",
            "/image/-1",
            "/image/1e3",
            "/image/0/../../x",
            "/api/run/..",
        ] {
            assert!(matches!(site.reply(url), Reply::NotFound), "{url}");
        }
    }

    #[test]
    fn a_model_without_cameras_is_framed_by_the_bulk_of_its_splats() {
        let mut means: Vec<[f32; 3]> = (0..100)
            .map(|i| [1.0 + (i % 10) as f32 * 0.1, 2.0, -1.0])
            .collect();
        means.extend([[1e4, 0.0, 0.0], [0.0, -1e4, 0.0]]);
        let frame = frame(&means).unwrap();
        let centre: Vec<f64> = frame["centre"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert!(
            (centre[0] - 1.5).abs() < 0.11 && centre[1] == 2.0 && centre[2] == -1.0,
            "{frame}"
        );
        let radius = frame["radius"].as_f64().unwrap();
        assert!(radius > 0.3 && radius < 0.6, "{frame}");
        assert!(super::frame(&[]).is_none());
    }

    #[test]
    fn a_cameras_image_must_lie_in_the_scene_folder() {
        let dir = std::env::temp_dir().join(format!("nvs-view-images-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("scene/images")).unwrap();
        for name in ["scene/images/a.png", "outside.png", "scene/notes.txt"] {
            std::fs::write(dir.join(name), b"x").unwrap();
        }
        let config = TrainConfig {
            scene: dir.join("scene"),
            ..TrainConfig::default()
        };
        let camera =
            crate::camera::Camera::from_camera_to_world(4, 4, [4.0, 4.0, 2.0, 2.0], glam::Mat4::IDENTITY);
        let image = |file: &str| image_file(&config, &PoseEntry::from_camera(file, &camera));
        assert_eq!(image("images/a.png"), Some(dir.join("scene/images/a.png")));
        assert_eq!(image("./images/a.png"), Some(dir.join("scene/./images/a.png")));
        for file in [
            "../outside.png",
            "images/../../outside.png",
            "notes.txt",
            "images/missing.png",
        ] {
            assert_eq!(image(file), None, "{file}");
        }
        let outside = dir.join("outside.png");
        assert_eq!(image(outside.to_str().unwrap()), None, "an absolute path");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
