//! `nvs train SCENE --out RUN [...]`: 3DGS-MCMC training with pose refinement into a run folder.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use rand::SeedableRng;

use crate::camera::Camera;
use crate::gpu::GpuContext;
use crate::io::interrupt::InterruptFlag;
use crate::metrics::eval::{LpipsModels, LpipsOptions};
use crate::scene::{LoadOptions, Scene, SceneError, SceneSource};
use crate::sessions::capture::Initializer;
use crate::sfm::{Detector, Positioning};
use crate::train::checkpoint::checkpoint_path;
use crate::train::config::{InitKind, TrainConfig};
use crate::train::trainer::{
    cameras_path, config_path, metrics_path, peak_rss_mib, point_cloud_path, test_renders_dir, train_run,
};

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

#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// Scene folder: transforms*.json, a COLMAP sparse/0 (or sparse) model, poses.json, or images only.
    pub scene: PathBuf,
    /// Run folder: config.json, cameras.json, point_cloud.ply, metrics.json, checkpoint, renders.
    #[arg(long)]
    pub out: PathBuf,
    /// Training steps.
    #[arg(long, default_value_t = 30_000)]
    pub steps: u64,
    /// Divide the image size by this integer factor.
    #[arg(long)]
    pub downscale: Option<u32>,
    /// Then shrink so that the longer side is at most this many pixels.
    #[arg(long)]
    pub max_size: Option<u32>,
    /// Upper bound on the Gaussian count (MCMC grows by 5 % per refinement up to it).
    #[arg(long, default_value_t = 1_000_000)]
    pub max_gaussians: u32,
    /// Background colour (default: white for Blender/NeRF-synthetic scenes, black otherwise).
    #[arg(long, value_enum)]
    pub background: Option<BackgroundArg>,
    /// Per-camera pose refinement (default: on for estimated poses, off for ground truth).
    #[arg(long, value_enum)]
    pub pose_opt: Option<OnOff>,
    /// Where the cameras come from: the scene's own (known), or the COLMAP-free path (features, vggt).
    #[arg(long, value_enum, default_value = "known")]
    pub init: InitKind,
    /// VGGT weights for `--init vggt`.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Feature detector of the COLMAP-free feature path: sift (distinctive across wide baselines) or orb.
    #[arg(long, value_enum, default_value = "sift")]
    pub features: Detector,
    /// Camera placement of the feature path: auto (global, checked against the verified pairs, and
    /// incremental as well when the check fails), global (all at once, GLOMAP-style) or incremental.
    #[arg(long, value_enum, default_value = "auto")]
    pub positioning: Positioning,
    /// Photometric optimisation steps per test camera before scoring, when poses are estimated (0: off).
    #[arg(long, default_value_t = 500)]
    pub test_pose_steps: usize,
    /// Continue the run in --out from its checkpoint, with the settings of its config.json (a larger
    /// --steps extends it; other settings that differ from the saved ones are refused).
    #[arg(long, conflicts_with = "force")]
    pub resume: bool,
    /// Train into an --out that already holds files, replacing the run files there.
    #[arg(long)]
    pub force: bool,
    /// The ids of the options given on the command line (set by the CLI, not a flag).
    #[arg(skip)]
    pub given: Vec<String>,
    /// Quick PSNR on a few test views every N steps (0: never).
    #[arg(long, default_value_t = 1000)]
    pub eval_every: u64,
    /// Write a checkpoint every N steps (0: only at the end and on Ctrl-C).
    #[arg(long, default_value_t = 5000)]
    pub checkpoint_every: u64,
    /// Random initial Gaussians when the scene has no points (capped by --max-gaussians); MCMC grows
    /// them by 5 % every 100 steps of the refine window (×3.2 over a 3000-step run; brush starts
    /// from 10 000, gsplat from 100 000).
    #[arg(long, default_value_t = crate::train::config::DEFAULT_RANDOM_INIT_COUNT)]
    pub init_count: u32,
    /// Seed of every random choice (initialisation, view order, MCMC sampling and noise).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// A posed scene without points starts from points triangulated with its cameras when at least this
/// many pass the checks (else from random Gaussians).
const MIN_TRIANGULATED_POINTS: usize = 100;

/// Loads the scene with its cameras; a folder of images only goes through the COLMAP-free path.
fn load_scene(args: &TrainArgs, options: &LoadOptions) -> Result<Scene> {
    let estimate = |folder: &Path| -> Result<Scene> {
        // A resumed run keeps the cameras it was trained with (its checkpoint starts from them).
        let dir = args.out.join("sfm");
        if args.resume && dir.join("poses.json").is_file() {
            crate::errln!(
                "cameras: {} (the run's own estimate)",
                dir.join("poses.json").display()
            );
            return Scene::load_estimated(&dir, folder, options)
                .with_context(|| format!("loading the estimated cameras in {}", dir.display()));
        }
        let init = match args.init {
            InitKind::Vggt => Initializer::Vggt {
                weights: args
                    .weights
                    .clone()
                    .context("--init vggt needs --weights FILE (VGGT-1B model.safetensors)")?,
            },
            InitKind::Known | InitKind::Features => Initializer::Features {
                focal: None,
                detector: args.features,
                max_image_size: crate::features::DEFAULT_MAX_IMAGE_SIZE,
                positioning: args.positioning,
            },
        };
        let mut images = crate::scene::list_images(folder)?;
        if images.is_empty() && folder.join("images").is_dir() {
            images = crate::scene::list_images(&folder.join("images"))?;
        }
        if images.len() < 2 {
            bail!(
                "{} holds {} image(s); at least two are needed",
                folder.display(),
                images.len()
            );
        }
        crate::errln!(
            "estimating cameras for {} images of {} (COLMAP-free, {})",
            images.len(),
            folder.display(),
            if args.init == InitKind::Vggt {
                "VGGT"
            } else {
                "features"
            }
        );
        let reconstruction = init
            .estimate(&images, true)
            .with_context(|| format!("estimating cameras for {}", folder.display()))?;
        // poses.json names the images relative to the folder they came from (as `nvs poses` does); the
        // run's config.json holds that folder's absolute path.
        let files: Vec<String> = images
            .iter()
            .map(|p| p.strip_prefix(folder).unwrap_or(p).to_string_lossy().into_owned())
            .collect();
        crate::sfm::export::write_reconstruction(&reconstruction, &files, folder, &dir)?;
        let mut scene = Scene::load_estimated(&dir, folder, options)
            .with_context(|| format!("loading the estimated cameras in {}", dir.display()))?;
        // The Gaussians start from the points that two training images see, as a run with known
        // poses triangulates its training images only: the held-out images must not shape the model.
        // Depth points (VGGT) carry no observations and are all kept.
        let training: std::collections::HashSet<&str> =
            scene.train_views().map(|v| v.name.as_str()).collect();
        let is_training: Vec<bool> = files.iter().map(|f| training.contains(f.as_str())).collect();
        let cloud = reconstruction.point_cloud(|images| {
            images.is_empty() || images.iter().filter(|&&i| is_training[i]).count() >= 2
        });
        crate::errln!(
            "initial points: {} of the {} estimated points (those two training images see)",
            cloud.positions.len(),
            reconstruction.points.len()
        );
        scene.points = Some(cloud);
        Ok(scene)
    };
    if args.init == InitKind::Features || args.init == InitKind::Vggt {
        return estimate(&args.scene);
    }
    match Scene::load(&args.scene, options) {
        Ok(scene) => Ok(scene),
        Err(e) if matches!(e.downcast_ref::<SceneError>(), Some(SceneError::NoPoses { .. })) => {
            estimate(&args.scene)
        }
        Err(e) => Err(e),
    }
}

fn background_of(args: &TrainArgs) -> [f32; 3] {
    match args.background {
        Some(b) => b.rgb(),
        None => {
            let blender = args.scene.join("transforms_train.json").is_file()
                || args.scene.join("transforms.json").is_file();
            if blender { [1.0; 3] } else { [0.0; 3] }
        }
    }
}

pub fn run(args: TrainArgs) -> Result<()> {
    // The run folder is never the scene's or its images' folder: previews and renders would land among
    // the photos, and the next run would train on them.
    let images = args.scene.join("images");
    if crate::io::outputs::is_one_of(&args.out, &[args.scene.as_path(), images.as_path()]) {
        bail!(
            "--out {} is the scene's folder or its images'; choose a run folder of its own",
            args.out.display()
        );
    }
    // One training per run folder at a time; the lock goes with the process.
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create run folder {}", args.out.display()))?;
    let _lock = lock_run(&args.out)?;
    let config = if args.resume {
        let path = config_path(&args.out);
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("--resume: cannot read {}", path.display()))?;
        let mut config: TrainConfig = serde_json::from_str(&text)
            .with_context(|| format!("{} is not a valid config", path.display()))?;
        check_resume(&args, &config, &path)?;
        if args.given.iter().any(|g| g == "steps") && args.steps > config.steps {
            crate::errln!("extending the run from {} to {} steps", config.steps, args.steps);
            config.steps = args.steps;
        }
        crate::errln!(
            "resuming {} with the settings of {}",
            args.out.display(),
            path.display()
        );
        config
    } else {
        refuse_used_run_folder(&args.out, args.force)?;
        TrainConfig {
            // Absolute, so that `nvs eval RUN` finds the scene from any directory.
            scene: std::fs::canonicalize(&args.scene).unwrap_or_else(|_| args.scene.clone()),
            steps: args.steps,
            downscale: args.downscale,
            max_size: args.max_size,
            max_gaussians: args.max_gaussians,
            background: background_of(&args),
            pose_opt: false,
            init: args.init,
            weights: args.weights.clone(),
            random_init_count: args.init_count,
            seed: args.seed,
            eval_every: args.eval_every,
            checkpoint_every: args.checkpoint_every,
            test_pose: test_pose_settings(args.test_pose_steps),
            ..TrainConfig::default()
        }
    };
    anyhow::ensure!(config.steps > 0, "--steps must be at least 1");
    anyhow::ensure!(config.max_gaussians > 0, "--max-gaussians must be at least 1");
    let options = LoadOptions {
        downscale: config.downscale,
        max_size: config.max_size,
        background: config.background,
    };
    let scene_args = TrainArgs {
        scene: config.scene.clone(),
        init: config.init,
        ..args
    };
    let cameras_started = std::time::Instant::now();
    let scene = load_scene(&scene_args, &options)?;
    // Checked again when training starts; here, before the initial points are made.
    crate::train::trainer::check_training_sizes(scene.train_views())?;
    let scene_seconds = cameras_started.elapsed().as_secs_f64();
    let mut config = config;
    if !scene_args.resume {
        config.pose_opt = match scene_args.pose_opt {
            Some(OnOff::On) => true,
            Some(OnOff::Off) => false,
            None => !scene.ground_truth_poses,
        };
    }
    let train_count = scene.train_views().count();
    let test_count = scene.test_views().count();
    crate::errln!(
        "{}: {} training and {} test views at {}x{}, {} poses ({}), pose refinement {}",
        config.scene.display(),
        train_count,
        test_count,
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

    let ctx = GpuContext::new()?;
    crate::errln!("adapter: {}", ctx.describe());
    // From here on Ctrl-C and SIGTERM stop the run with a checkpoint (before, nothing is lost by dying).
    let interrupt = InterruptFlag::install()?;
    let initial = || -> Result<crate::render::Gaussians> {
        let g = match &scene.points {
            Some(points) if !points.is_empty() => {
                crate::errln!("initialising from {} scene points", points.len());
                crate::train::init::from_points(points, config.init_scale)
            }
            _ => {
                let cams: Vec<Camera> = scene.train_views().map(|v| v.camera).collect();
                let files: Vec<PathBuf> = scene.train_views().map(|v| v.image_path.clone()).collect();
                if cams.len() >= 2 {
                    let start = std::time::Instant::now();
                    let options = crate::sfm::known_cameras::KnownCameraOptions::default();
                    let points =
                        crate::sfm::known_cameras::triangulate_known_cameras(&files, &cams, &options, true)?;
                    if points.len() >= MIN_TRIANGULATED_POINTS {
                        crate::errln!(
                            "initialising from {} points triangulated with the known cameras of the {} \
                             training images ({:.1} s)",
                            points.len(),
                            cams.len(),
                            start.elapsed().as_secs_f64()
                        );
                        return Ok(crate::train::init::from_points(&points, config.init_scale));
                    }
                    crate::errln!(
                        "only {} points triangulated with the known cameras (fewer than \
                         {MIN_TRIANGULATED_POINTS}): random initialisation instead",
                        points.len()
                    );
                }
                let n = config.random_init_count.min(config.max_gaussians) as usize;
                match crate::train::init::looked_at_cube(&cams) {
                    Some((c, half)) => crate::errln!(
                        "initialising {n} random Gaussians in the cube the cameras look at \
                         (centre {:.2} {:.2} {:.2}, half-width {half:.2})",
                        c[0],
                        c[1],
                        c[2]
                    ),
                    None => crate::errln!("initialising {n} random Gaussians inside the camera bounds"),
                }
                let mut rng = rand::rngs::StdRng::seed_from_u64(config.seed);
                crate::train::init::random_in_camera_bounds(&cams, n, config.init_scale, &mut rng)
            }
        };
        Ok(g)
    };
    let lpips = LpipsModels::load(&LpipsOptions::default());
    let outcome = train_run(
        &ctx,
        None,
        &config,
        &scene,
        &scene_args.out,
        scene_args.resume,
        scene_seconds,
        initial,
        &interrupt.raised,
        None,
        &lpips,
    )?;
    let memory = peak_rss_mib()
        .map(|m| format!(", peak memory {m:.0} MiB"))
        .unwrap_or_default();
    let quality = outcome
        .report
        .as_ref()
        .map(|r| {
            format!(
                "; test PSNR {:.2} dB, SSIM {:.4} over {} views",
                r.psnr, r.ssim, r.views
            )
        })
        .unwrap_or_default();
    crate::errln!(
        "{} {} of {} steps in {:.1} s ({:.2} steps/s), {} Gaussians{memory}{quality} → {}",
        if outcome.interrupted {
            "stopped after"
        } else {
            "trained"
        },
        outcome.steps,
        config.steps,
        outcome.train_seconds,
        outcome.steps_per_second,
        outcome.gaussians,
        scene_args.out.display()
    );
    if outcome.interrupted {
        crate::errln!(
            "continue with: nvs train {} --out {} --resume",
            config.scene.display(),
            scene_args.out.display()
        );
    }
    if interrupt.is_raised() {
        return Err(interrupt.interrupted().into());
    }
    Ok(())
}

/// Takes the run folder's lock (`.nvs-lock`, an advisory lock the system drops with the process).
fn lock_run(run: &Path) -> Result<std::fs::File> {
    let path = run.join(".nvs-lock");
    let file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .with_context(|| format!("cannot open {}", path.display()))?;
    match file.try_lock() {
        Ok(()) => Ok(file),
        Err(std::fs::TryLockError::WouldBlock) => bail!(
            "{} is in use by another nvs train (its lock {} is held); wait for it or choose another --out",
            run.display(),
            path.display()
        ),
        Err(std::fs::TryLockError::Error(e)) => {
            Err(e).with_context(|| format!("cannot lock {}", path.display()))
        }
    }
}

/// A new run goes into an empty (or new) folder; with `force`, into a used one, whose run files are
/// removed first so nothing of the old run is taken for the new one's.
fn refuse_used_run_folder(run: &Path, force: bool) -> Result<()> {
    let entries: Vec<String> = std::fs::read_dir(run)
        .with_context(|| format!("cannot read run folder {}", run.display()))?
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
            run.display(),
            entries.iter().take(4).cloned().collect::<Vec<_>>().join(", ")
        );
    }
    // What a run writes (trainer.rs names them), and the camera stage's sfm/.
    let run_files = [
        config_path(run),
        checkpoint_path(run),
        cameras_path(run),
        point_cloud_path(run),
        metrics_path(run),
        test_renders_dir(run),
        run.join("preview.png"),
        run.join("sfm"),
    ];
    for path in run_files {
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

/// `--resume` continues the saved run: a scene or a setting given on the command line that differs from
/// config.json is refused (only a larger `--steps`, which extends the run, is taken). Options left at
/// their defaults say nothing.
fn check_resume(args: &TrainArgs, saved: &TrainConfig, path: &Path) -> Result<()> {
    let scene = std::fs::canonicalize(&args.scene).unwrap_or_else(|_| args.scene.clone());
    if scene != saved.scene {
        bail!(
            "--resume: the run in {} was trained on {}, not {}",
            path.parent().unwrap_or(path).display(),
            saved.scene.display(),
            scene.display()
        );
    }
    let given = |id: &str| args.given.iter().any(|g| g == id);
    let mut contradictions = Vec::new();
    let mut differs = |id: &str, given_value: String, saved_value: String| {
        if given(id) && given_value != saved_value {
            let flag = id.replace('_', "-");
            contradictions.push(format!("--{flag} {given_value} (the run has {saved_value})"));
        }
    };
    let show = |v: &dyn std::fmt::Debug| format!("{v:?}");
    let background = args
        .background
        .map(BackgroundArg::rgb)
        .unwrap_or(saved.background);
    let pose_opt = args.pose_opt.map(|p| p == OnOff::On).unwrap_or(saved.pose_opt);
    differs("downscale", show(&args.downscale), show(&saved.downscale));
    differs("max_size", show(&args.max_size), show(&saved.max_size));
    differs(
        "max_gaussians",
        show(&args.max_gaussians),
        show(&saved.max_gaussians),
    );
    differs("background", show(&background), show(&saved.background));
    differs("pose_opt", show(&pose_opt), show(&saved.pose_opt));
    differs("init", show(&args.init), show(&saved.init));
    differs("weights", show(&args.weights), show(&saved.weights));
    differs(
        "init_count",
        show(&args.init_count),
        show(&saved.random_init_count),
    );
    differs("seed", show(&args.seed), show(&saved.seed));
    differs("eval_every", show(&args.eval_every), show(&saved.eval_every));
    differs(
        "checkpoint_every",
        show(&args.checkpoint_every),
        show(&saved.checkpoint_every),
    );
    differs(
        "test_pose_steps",
        show(&args.test_pose_steps),
        show(&saved.test_pose.steps),
    );
    if given("steps") && args.steps < saved.steps {
        contradictions.push(format!(
            "--steps {} (the run has {}; a resumed run can only be extended)",
            args.steps, saved.steps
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
    Ok(())
}

fn test_pose_settings(steps: usize) -> crate::train::test_views::TestPoseSettings {
    crate::train::test_views::TestPoseSettings {
        steps,
        ..Default::default()
    }
}
