//! The run folder of `nvs train`: its files, its lock, and the rule that a new run never mixes with
//! an old one.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};

use crate::metrics::eval::EvalReport;
use crate::scene::poses_json::PoseEntry;
use crate::train::config::TrainConfig;

/// A run folder and the names of what a run writes there.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RunFolder {
    root: PathBuf,
}

/// `RUN/metrics.json`: the evaluation report plus the run's figures.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunMetrics {
    #[serde(flatten)]
    pub report: EvalReport,
    pub steps: u64,
    pub gaussians: u32,
    /// Wall time of the cameras stage: estimating the cameras (COLMAP-free runs) and the initial points
    /// (null when unknown: resumed from a checkpoint that does not record it, or re-evaluated without an
    /// earlier metrics.json).
    #[serde(default)]
    pub cameras_seconds: Option<f64>,
    /// Wall time of training, summed over the processes of a resumed run (null when unknown, as
    /// `cameras_seconds`).
    pub train_seconds: Option<f64>,
    /// Wall time of the evaluation: the test-camera optimisation, rendering and scoring.
    #[serde(default)]
    pub evaluation_seconds: Option<f64>,
    /// Photometric optimisation steps per test camera before scoring (0: the cameras as estimated).
    #[serde(default)]
    pub test_pose_steps: Option<usize>,
    /// The test-view protocol and its learning rates (null when the test cameras were scored as given).
    #[serde(default)]
    pub test_protocol: Option<crate::train::test_views::TestProtocol>,
    #[serde(default)]
    pub test_pose_lr: Option<crate::train::test_views::RateRange>,
}

/// `RUN/progress.json`: where a training run is, for `nvs view` to show beside the model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunProgress {
    pub step: u64,
    pub steps: u64,
    pub loss: Option<f32>,
    pub gaussians: u32,
    /// False once the training has ended (finished or stopped).
    pub training: bool,
}

/// One entry of cameras.json: a poses.json entry and graphdeco's camera keys.
#[derive(Serialize)]
struct RunCamera<'a> {
    #[serde(flatten)]
    pose: &'a PoseEntry,
    id: usize,
    /// The image's file name without its extension, as graphdeco names cameras.
    img_name: String,
    /// The camera centre in world coordinates.
    position: [f64; 3],
    /// The camera-to-world rotation, row-major, OpenCV axes (graphdeco's convention).
    rotation: [[f64; 3]; 3],
}

impl<'a> RunCamera<'a> {
    fn new(id: usize, pose: &'a PoseEntry) -> Self {
        let m = &pose.camera_to_world;
        let name = Path::new(&pose.file)
            .file_name()
            .map_or_else(|| pose.file.clone(), |n| n.to_string_lossy().into_owned());
        // graphdeco keeps the name up to its first dot.
        let img_name = name.split('.').next().unwrap_or_default().to_string();
        RunCamera {
            pose,
            id,
            img_name,
            position: [m[0][3], m[1][3], m[2][3]],
            rotation: [0, 1, 2].map(|r| [m[r][0], m[r][1], m[r][2]]),
        }
    }
}

/// The lock of a run folder, held while it lives (an advisory lock the system drops with the process).
#[derive(Debug)]
pub struct RunLock {
    _file: std::fs::File,
}

impl RunFolder {
    pub fn new(root: impl Into<PathBuf>) -> Self {
        RunFolder { root: root.into() }
    }

    pub fn path(&self) -> &Path {
        &self.root
    }

    /// The settings of the run ([`TrainConfig`]).
    pub fn config(&self) -> PathBuf {
        self.root.join("config.json")
    }

    /// Every camera of the scene as the run ended with it (poses.json format, with graphdeco's keys).
    pub fn cameras(&self) -> PathBuf {
        self.root.join("cameras.json")
    }

    /// Writes cameras.json: each entry in the poses.json format, plus the keys graphdeco's 3DGS writes
    /// in its own cameras.json (`id`, `img_name`, `position`, `rotation`), so the viewers and scripts
    /// made for graphdeco's runs read ours. The two schemas share `width`, `height`, `fx`, `fy` with
    /// the same meaning, and readers of either ignore the other's keys.
    pub fn write_cameras(&self, entries: &[PoseEntry]) -> Result<()> {
        let entries: Vec<RunCamera> = entries
            .iter()
            .enumerate()
            .map(|(id, pose)| RunCamera::new(id, pose))
            .collect();
        crate::io::atomic::write_json(&self.cameras(), &entries)
    }

    pub fn point_cloud(&self) -> PathBuf {
        self.root.join("point_cloud.ply")
    }

    pub fn metrics(&self) -> PathBuf {
        self.root.join("metrics.json")
    }

    /// The training's progress (step, loss, Gaussians), rewritten with each snapshot of point_cloud.ply.
    pub fn progress(&self) -> PathBuf {
        self.root.join("progress.json")
    }

    pub fn checkpoint(&self) -> PathBuf {
        self.root.join("checkpoint.safetensors")
    }

    pub fn test_renders(&self) -> PathBuf {
        self.root.join("renders").join("test")
    }

    pub fn preview(&self) -> PathBuf {
        self.root.join("preview.png")
    }

    /// The cameras a COLMAP-free run estimated (the layout of `nvs poses`).
    pub fn sfm(&self) -> PathBuf {
        self.root.join("sfm")
    }

    /// Everything a run writes, for `--force` to remove.
    fn run_files(&self) -> [PathBuf; 9] {
        [
            self.config(),
            self.progress(),
            self.checkpoint(),
            self.cameras(),
            self.point_cloud(),
            self.metrics(),
            self.test_renders(),
            self.preview(),
            self.sfm(),
        ]
    }

    /// The run's settings; the message names the folder when it is not a run.
    pub fn read_config(&self) -> Result<TrainConfig> {
        let path = self.config();
        let text = std::fs::read_to_string(&path).with_context(|| {
            format!(
                "{} is not a run folder: cannot read {}",
                self.root.display(),
                path.display()
            )
        })?;
        serde_json::from_str(&text).with_context(|| format!("{} is not a valid config", path.display()))
    }

    /// The run's settings, or none when it has no config.json.
    pub fn read_config_if_any(&self) -> Result<Option<TrainConfig>> {
        if self.config().is_file() {
            self.read_config().map(Some)
        } else {
            Ok(None)
        }
    }

    pub fn write_progress(&self, progress: &RunProgress) -> Result<()> {
        crate::io::atomic::write_json(&self.progress(), progress)
    }

    /// The cameras of cameras.json (none when the run has not written it).
    pub fn read_cameras(&self) -> Result<Vec<PoseEntry>> {
        let path = self.cameras();
        if path.is_file() {
            crate::scene::poses_json::read_poses_json(&path)
        } else {
            Ok(Vec::new())
        }
    }

    /// An earlier metrics.json, when there is a readable one.
    pub fn read_metrics(&self) -> Option<RunMetrics> {
        let text = std::fs::read_to_string(self.metrics()).ok()?;
        serde_json::from_str(&text).ok()
    }

    /// Creates the folder and takes its lock (`.nvs-lock`): one training per run folder at a time.
    pub fn lock(&self) -> Result<RunLock> {
        std::fs::create_dir_all(&self.root)
            .with_context(|| format!("cannot create run folder {}", self.root.display()))?;
        let path = self.root.join(".nvs-lock");
        let file = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .with_context(|| format!("cannot open {}", path.display()))?;
        match file.try_lock() {
            Ok(()) => Ok(RunLock { _file: file }),
            Err(std::fs::TryLockError::WouldBlock) => bail!(
                "{} is in use by another nvs train (its lock {} is held); wait for it or choose another --out",
                self.root.display(),
                path.display()
            ),
            Err(std::fs::TryLockError::Error(e)) => {
                Err(e).with_context(|| format!("cannot lock {}", path.display()))
            }
        }
    }

    /// A new run goes into an empty (or new) folder; with `force`, into a used one, whose run files are
    /// removed first so nothing of the old run is taken for the new one's.
    pub fn make_room(&self, force: bool) -> Result<()> {
        let entries: Vec<String> = std::fs::read_dir(&self.root)
            .with_context(|| format!("cannot read run folder {}", self.root.display()))?
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|name| name != ".nvs-lock")
            .collect();
        if entries.is_empty() {
            return Ok(());
        }
        if !force {
            let what = if entries.iter().any(|e| e == "config.json") {
                "a run"
            } else {
                "files"
            };
            bail!(
                "--out {} already holds {what} ({}); continue a run with --resume, replace it with --force, \
                 or choose a new folder",
                self.root.display(),
                entries.iter().take(4).cloned().collect::<Vec<_>>().join(", ")
            );
        }
        for path in self.run_files() {
            let removed = if path.is_dir() {
                std::fs::remove_dir_all(&path)
            } else if path.exists() {
                std::fs::remove_file(&path)
            } else {
                Ok(())
            };
            removed.with_context(|| format!("--force: cannot remove {}", path.display()))?;
        }
        Ok(())
    }
}

/// The file name a view's render gets: its name with folders flattened, as PNG.
pub fn render_file_name(view_name: &str) -> String {
    let stem = Path::new(view_name).with_extension("");
    format!("{}.png", stem.to_string_lossy().replace(['/', '\\'], "_"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cameras_json_holds_both_schemas() {
        let dir = std::env::temp_dir().join(format!("nvs-run-cameras-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let run = RunFolder::new(&dir);
        let pose = glam::Mat4::from_rotation_translation(
            glam::Quat::from_rotation_y(0.4) * glam::Quat::from_rotation_x(-0.2),
            glam::Vec3::new(1.0, -2.0, 3.5),
        );
        let camera = crate::camera::Camera::from_camera_to_world(64, 48, [50.0, 51.0, 32.0, 24.0], pose);
        let entries = vec![
            PoseEntry::from_camera("images/r_7.png", &camera),
            PoseEntry::from_camera("b.JPG", &camera),
        ];
        run.write_cameras(&entries).unwrap();

        // Read back as poses.json, the graphdeco keys ignored (serde_json parses to within an ulp).
        let back = run.read_cameras().unwrap();
        assert_eq!(back.len(), 2);
        for (read, written) in back.iter().zip(&entries) {
            assert_eq!(
                (&read.file, read.width, read.fx),
                (&written.file, written.width, written.fx)
            );
            let (a, b) = (
                read.camera_to_world.as_flattened(),
                written.camera_to_world.as_flattened(),
            );
            assert!(a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-12), "{read:?}");
        }
        // graphdeco's reading: the camera centre and the camera-to-world rotation, OpenCV axes.
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(run.cameras()).unwrap()).unwrap();
        let first = &json[0];
        assert_eq!(first["id"], 0);
        assert_eq!(first["img_name"], "r_7");
        assert_eq!(json[1]["img_name"], "b");
        assert_eq!(json[1]["id"], 1);
        let centre = camera.camera_to_world().w_axis;
        let rotation = glam::Mat3::from_mat4(camera.camera_to_world());
        for r in 0..3 {
            let position = first["position"][r].as_f64().unwrap() as f32;
            assert!((position - centre[r]).abs() < 1e-5, "{first}");
            for c in 0..3 {
                let value = first["rotation"][r][c].as_f64().unwrap() as f32;
                assert!((value - rotation.col(c)[r]).abs() < 1e-6, "{first}");
            }
        }
        assert_eq!(first["fx"], 50.0);
        assert_eq!(first["width"], 64);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
