//! A run of nvs, from a scene folder to a trained, scored model in a run folder. `nvs train` is
//! [`train`]: a numbered script of the stages below; `nvs eval` is [`evaluate::evaluate_run`].
//!
//! - [`folder`]: the run folder's files, its lock, config.json and metrics.json.
//! - [`scene`]: the scene with its cameras (known, or estimated into `RUN/sfm`) and the initial Gaussians.
//! - [`training`]: the step loop, checkpoints and interruption; [`time_left`] its ETA.
//! - [`evaluate`]: the test cameras optimised, the test views scored.

pub mod evaluate;
pub mod folder;
pub mod poses;
pub mod render;
pub mod scene;
pub mod test_sheet;
pub mod time_left;
pub mod training;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Result, bail, ensure};

pub use folder::{RunFolder, RunLock, RunMetrics, render_file_name};
pub use training::{TrainJob, TrainOutcome};

use crate::gpu::GpuContext;
use crate::io::interrupt::InterruptFlag;
use crate::metrics::eval::{LpipsModels, LpipsOptions};
use crate::scene::SceneSource;
use crate::train::config::TrainConfig;

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum BackgroundArg {
    White,
    Black,
}

impl BackgroundArg {
    pub fn rgb(self) -> [f32; 3] {
        match self {
            BackgroundArg::White => [1.0; 3],
            BackgroundArg::Black => [0.0; 3],
        }
    }
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum OnOff {
    On,
    Off,
}

/// `nvs train`: the run's settings, where it goes, and the two choices whose default depends on the
/// scene.
#[derive(clap::Args, Debug)]
pub struct TrainRequest {
    #[command(flatten)]
    pub config: TrainConfig,
    /// Run folder: config.json, cameras.json, point_cloud.ply, metrics.json, checkpoint, renders.
    #[arg(long)]
    pub out: PathBuf,
    /// Background colour (default: white for Blender/NeRF-synthetic scenes, black otherwise).
    #[arg(long, value_enum)]
    pub background: Option<BackgroundArg>,
    /// Per-camera pose refinement (default: on for estimated poses, off for ground truth).
    #[arg(long, value_enum)]
    pub pose_opt: Option<OnOff>,
    /// Continue the run in --out from its checkpoint, with the settings of its config.json (a larger
    /// --steps extends it; other settings that differ from the saved ones are refused).
    #[arg(long, conflicts_with = "force")]
    pub resume: bool,
    /// Train into an --out that already holds files, replacing the run files there.
    #[arg(long)]
    pub force: bool,
    /// Serve the run in the browser while it trains (the page of `nvs view`, at --host:--port), and
    /// after training until Ctrl-C.
    #[arg(long)]
    pub view: bool,
    #[command(flatten)]
    pub view_address: crate::view::ViewAddress,
    /// The ids of the options given on the command line (set by the CLI, not a flag).
    #[arg(skip)]
    pub given: Vec<String>,
}

/// A finished (or stopped) `nvs train`.
pub struct TrainSummary {
    pub config: TrainConfig,
    pub outcome: TrainOutcome,
    pub peak_rss_mib: Option<f64>,
    /// Raised by Ctrl-C or SIGTERM: the caller exits with its code.
    pub interrupted: Option<crate::io::interrupt::Interrupted>,
}

/// `nvs train`, stage by stage.
pub fn train(request: TrainRequest) -> Result<TrainSummary> {
    let run = RunFolder::new(&request.out);
    // 1. The run folder: never the scene's or its images' folder (previews and renders would land among
    //    the photos, and the next run would train on them), locked, new or resumed.
    let scene_images = request.config.scene.join("images");
    let inputs = [request.config.scene.as_path(), scene_images.as_path()];
    if crate::io::outputs::is_one_of(run.path(), &inputs) {
        bail!(
            "--out {} is the scene's folder or its images'; choose a run folder of its own",
            run.path().display()
        );
    }
    let _lock = run.lock()?;
    let mut config = if request.resume {
        resumed_config(&request, &run)?
    } else {
        run.make_room(request.force)?;
        new_config(&request)
    };
    ensure!(config.steps > 0, "--steps must be at least 1");
    ensure!(config.max_gaussians > 0, "--max-gaussians must be at least 1");
    // The page is served from the start, so a port in use is said before any work.
    let viewer = request
        .view
        .then(|| crate::view::start(crate::view::Site::Run(run.clone()), &request.view_address))
        .transpose()?;
    if let Some(server) = &viewer {
        crate::errln!("viewing the run at {}", server.url());
    }

    // 2. The scene and its cameras (estimated when it has none).
    let cameras_started = Instant::now();
    let scene = scene::load_for_training(&config, &run, request.resume)?;
    // The trainer checks the sizes too; here, before the initial points are made.
    crate::train::trainer::check_training_sizes(scene.train_views())?;
    let cameras_seconds = cameras_started.elapsed().as_secs_f64();
    if !request.resume {
        config.pose_opt = match request.pose_opt {
            Some(choice) => choice == OnOff::On,
            None => !scene.ground_truth_poses,
        };
    }
    crate::errln!(
        "{}: {} training and {} test views at {}x{}, {} poses ({}), pose refinement {}",
        config.scene.display(),
        scene.train_views().count(),
        scene.test_views().count(),
        scene.views[0].camera.width,
        scene.views[0].camera.height,
        if scene.ground_truth_poses {
            "ground-truth"
        } else {
            "estimated"
        },
        match scene.source {
            SceneSource::Transforms => "transforms.json",
            SceneSource::Colmap => "COLMAP",
            SceneSource::PosesJson => "poses.json",
        },
        if config.pose_opt { "on" } else { "off" }
    );

    // 3. Training from the initial Gaussians, then 4. the evaluation of the test views.
    let ctx = GpuContext::new()?;
    crate::errln!("adapter: {}", ctx.describe());
    // From here on Ctrl-C and SIGTERM stop the run with a checkpoint (before, nothing is lost by dying).
    let interrupt = InterruptFlag::install()?;
    let lpips = LpipsModels::load(&LpipsOptions::default());
    let job = TrainJob {
        ctx: &ctx,
        rasterizer: None,
        config: &config,
        scene: &scene,
        run: &run,
        resume: request.resume,
        cameras_seconds,
        interrupt: &interrupt.raised,
        stop_after: None,
        lpips: &lpips,
    };
    let outcome = training::train(&job, || scene::initial_gaussians(&scene, &config))?;
    let summary = TrainSummary {
        config,
        outcome,
        peak_rss_mib: crate::io::peak_rss_mib(),
        interrupted: interrupt.is_raised().then(|| interrupt.interrupted()),
    };
    if let (Some(server), None) = (&viewer, summary.interrupted) {
        crate::errln!(
            "training has ended; still viewing the run at {} (Ctrl-C to stop)",
            server.url()
        );
        interrupt.wait();
    }
    Ok(summary)
}

/// The settings of a new run: the flags, the scene's path made absolute (so `nvs eval RUN` finds it from
/// any directory) and the background for the scene.
fn new_config(request: &TrainRequest) -> TrainConfig {
    let mut config = request.config.clone();
    config.scene = absolute(&request.config.scene);
    config.background = match request.background {
        Some(choice) => choice.rgb(),
        None if scene::is_blender_scene(&request.config.scene) => [1.0; 3],
        None => [0.0; 3],
    };
    config.test_pose = config.test_pose.with_protocol_defaults(&request.given);
    config
}

fn absolute(path: &Path) -> PathBuf {
    std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf())
}

/// `--resume` continues the saved run: a scene or a flag given on the command line that differs from
/// config.json is refused (only a larger `--steps`, which extends the run, and `--tiles`, which changes
/// only its speed, are taken). Flags left at their defaults say nothing.
fn resumed_config(request: &TrainRequest, run: &RunFolder) -> Result<TrainConfig> {
    let path = run.config();
    let mut saved = run
        .read_config()
        .map_err(|e| e.context(format!("--resume: cannot read {}", path.display())))?;
    let scene = absolute(&request.config.scene);
    if scene != saved.scene {
        bail!(
            "--resume: the run in {} was trained on {}, not {}",
            run.path().display(),
            saved.scene.display(),
            scene.display()
        );
    }
    let mut asked = request.config.clone();
    asked.scene = scene;
    asked.background = request
        .background
        .map(BackgroundArg::rgb)
        .unwrap_or(saved.background);
    asked.pose_opt = request.pose_opt.map(|p| p == OnOff::On).unwrap_or(saved.pose_opt);
    let asked_json = serde_json::to_value(&asked)?;
    let saved_json = serde_json::to_value(&saved)?;
    let mut contradictions = Vec::new();
    for id in &request.given {
        // Where each flag is saved in config.json; flags that are not settings say nothing here.
        let pointers: Vec<String> = match id.as_str() {
            "out" | "resume" | "force" | "scene" | "steps" | "tiles" | "view" | "port" | "host" => continue,
            "init_count" => vec!["/random_init_count".into()],
            "protocol" => vec!["/test_pose/protocol".into()],
            "test_pose_steps" => vec!["/test_pose/steps".into()],
            "test_pose_lr" => vec!["/test_pose/lr_init".into(), "/test_pose/lr_final".into()],
            "vggt_dtype" => vec!["/vggt/dtype".into()],
            "vggt_chunk" => vec!["/vggt/frame_chunk".into()],
            "vggt_config" => vec!["/vggt/config".into()],
            other => vec![format!("/{other}")],
        };
        let read = |json: &serde_json::Value| -> Vec<String> {
            pointers
                .iter()
                .map(|p| json.pointer(p).map(|v| v.to_string()).unwrap_or_default())
                .collect()
        };
        let (a, s) = (read(&asked_json), read(&saved_json));
        if a != s {
            contradictions.push(format!(
                "--{} {} (the run has {})",
                id.replace('_', "-"),
                a.join(":"),
                s.join(":")
            ));
        }
    }
    let extends = request.given.iter().any(|g| g == "steps");
    if extends && asked.steps < saved.steps {
        contradictions.push(format!(
            "--steps {} (the run has {}; a resumed run can only be extended)",
            asked.steps, saved.steps
        ));
    }
    if !contradictions.is_empty() {
        bail!(
            "--resume continues the run with the settings of {}, which the command line contradicts: {}; \
             drop these flags, or start a new run",
            path.display(),
            contradictions.join(", ")
        );
    }
    if request.given.iter().any(|g| g == "tiles") {
        saved.tiles = asked.tiles;
    }
    if extends && asked.steps > saved.steps {
        crate::errln!("extending the run from {} to {} steps", saved.steps, asked.steps);
        saved.steps = asked.steps;
    }
    crate::errln!(
        "resuming {} with the settings of {}",
        run.path().display(),
        path.display()
    );
    Ok(saved)
}
