//! `nvs eval RUN` (re)computes `RUN/metrics.json` from the test views; `nvs eval --renders DIR --gt DIR`
//! scores a folder of renders against a folder of ground-truth images. PSNR, SSIM, LPIPS-alex and
//! LPIPS-vgg (null with the reason when the trunk weights are missing), as a table and JSON.

use std::path::PathBuf;

use anyhow::{Context, Result, bail, ensure};

use crate::gpu::GpuContext;
use crate::metrics::eval::{LpipsModels, LpipsOptions, evaluate_dirs};
use crate::render::rasterizer::{GpuGaussians, Rasterizer, RenderSettings};
use crate::scene::poses_json::write_poses_json;
use crate::scene::{LoadOptions, Scene, SceneError};
use crate::train::config::TrainConfig;
use crate::train::test_views::{TestPoseSettings, optimise_test_views};
use crate::train::trainer::{
    RunMetrics, cameras_path, config_path, evaluate_views, metrics_path, point_cloud_path, set_view_cameras,
    test_renders_dir,
};

#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// A run folder of `nvs train` (its config.json names the scene).
    pub run: Option<PathBuf>,
    /// Score the images of this folder instead of rendering a run (with --gt).
    #[arg(long, requires = "gt", conflicts_with = "run")]
    pub renders: Option<PathBuf>,
    /// Ground-truth images, matched to --renders by file stem.
    #[arg(long, requires = "renders")]
    pub gt: Option<PathBuf>,
    /// JSON output for --renders/--gt (default: DIR/metrics.json of the renders).
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Background the ground truth's transparent pixels are composited on in --renders mode.
    #[arg(long, value_enum, default_value = "white")]
    pub background: super::train::BackgroundArg,
    /// Skip LPIPS (reported as null).
    #[arg(long)]
    pub no_lpips: bool,
    /// torchvision AlexNet checkpoint (default: $TORCH_HOME/hub/checkpoints/alexnet-owt-7be5be79.pth).
    #[arg(long)]
    pub alex_weights: Option<PathBuf>,
    /// torchvision VGG16 checkpoint (default: $TORCH_HOME/hub/checkpoints/vgg16-397923af.pth).
    #[arg(long)]
    pub vgg_weights: Option<PathBuf>,
    /// Print the per-image table.
    #[arg(long)]
    pub table: bool,
    /// Optimise the run's test cameras again, from their estimated start, with this many steps per
    /// view (the run's other test-pose settings), instead of scoring the cameras the run ended with.
    #[arg(long, conflicts_with = "renders")]
    pub test_pose_steps: Option<usize>,
}

pub fn run(args: EvalArgs) -> Result<()> {
    let lpips = LpipsModels::load(&LpipsOptions {
        disabled: args.no_lpips,
        alex_trunk: args.alex_weights.clone(),
        vgg_trunk: args.vgg_weights.clone(),
    });
    if let (Some(renders), Some(gt)) = (&args.renders, &args.gt) {
        let report = evaluate_dirs(renders, gt, args.background.rgb(), &lpips)?;
        let json = args.json.clone().unwrap_or_else(|| renders.join("metrics.json"));
        report.write_json(&json)?;
        crate::outln!("{}", report.table().trim_end());
        crate::errln!("{} → {}", report.summary(), json.display());
        return Ok(());
    }
    let Some(run) = &args.run else {
        bail!("give a run folder, or --renders DIR --gt DIR")
    };
    let path = config_path(run);
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "{} is not a run folder: cannot read {}",
            run.display(),
            path.display()
        )
    })?;
    let config: TrainConfig =
        serde_json::from_str(&text).with_context(|| format!("{} is not a valid config", path.display()))?;
    let scene = load_run_scene(run, &config)?;
    // The cameras the run ended with (refined training cameras, optimised test cameras).
    let cameras = cameras_path(run);
    let mut entries = if cameras.is_file() {
        crate::scene::poses_json::read_poses_json(&cameras)?
    } else {
        Vec::new()
    };
    // Re-optimised test cameras start where the run's did: at the estimated ones.
    let reoptimise = args.test_pose_steps;
    let test: Vec<_> = scene
        .test_views()
        .map(|view| {
            let mut view = view.clone();
            if reoptimise.is_some() {
                return view;
            }
            if let Some(entry) = entries.iter().find(|e| e.file == view.name) {
                let camera = entry.camera();
                if (camera.width, camera.height) == (view.camera.width, view.camera.height) {
                    view.camera = camera;
                }
            }
            view
        })
        .collect();
    ensure!(!test.is_empty(), "{} has no test views", config.scene.display());
    let ply = point_cloud_path(run);
    let gaussians =
        crate::io::ply::read_gaussians(&ply).with_context(|| format!("reading {}", ply.display()))?;
    let ctx = GpuContext::new()?;
    let rasterizer = Rasterizer::new(&ctx)?;
    let gpu = GpuGaussians::upload(&ctx, &gaussians)?;
    let settings = RenderSettings {
        background: config.background,
        active_sh_degree: config.active_sh_degree(config.steps),
    };
    let interrupt = crate::io::interrupt::InterruptFlag::install()?;
    let stop = |e: anyhow::Error| match e.downcast_ref::<crate::io::interrupt::Interrupted>() {
        Some(_) => anyhow::Error::from(interrupt.interrupted()),
        None => e,
    };
    let evaluation_started = std::time::Instant::now();
    let test = match reoptimise {
        Some(steps) => {
            let test = if steps > 0 {
                let pose_settings = TestPoseSettings {
                    steps,
                    ..config.test_pose
                };
                let length = f64::from(config.length_unit());
                optimise_test_views(
                    &ctx,
                    &rasterizer,
                    &gpu,
                    &settings,
                    &test,
                    &pose_settings,
                    length,
                    Some(&interrupt.raised),
                )
                .map_err(stop)?
                .0
            } else {
                test
            };
            // cameras.json then holds the cameras scored, as after training.
            set_view_cameras(&mut entries, &test);
            if !entries.is_empty() {
                write_poses_json(&cameras, &entries)?;
            }
            test
        }
        None => test,
    };
    let report = evaluate_views(
        &ctx,
        &rasterizer,
        &gpu,
        &test,
        &settings,
        Some(&test_renders_dir(run)),
        &lpips,
        Some(&interrupt.raised),
    )
    .map_err(stop)?;
    // Keep the run's own figures from an earlier metrics.json (train_seconds is null without one).
    let previous: Option<RunMetrics> = std::fs::read_to_string(metrics_path(run))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    let metrics = RunMetrics {
        report: report.clone(),
        steps: previous.as_ref().map(|m| m.steps).unwrap_or(config.steps),
        gaussians: gaussians.len() as u32,
        cameras_seconds: previous.as_ref().and_then(|m| m.cameras_seconds),
        train_seconds: previous.as_ref().and_then(|m| m.train_seconds),
        evaluation_seconds: Some(evaluation_started.elapsed().as_secs_f64()),
        // The test cameras scored are re-optimised here, the run's (optimised by it), or the scene's
        // as they are.
        test_pose_steps: match reoptimise {
            Some(steps) => Some(steps),
            None if entries.is_empty() => Some(0),
            None => previous.as_ref().and_then(|m| m.test_pose_steps),
        },
    };
    crate::io::atomic::write_json(&metrics_path(run), &metrics)?;
    if args.table {
        crate::outln!("{}", report.table().trim_end());
    } else {
        crate::outln!(
            "{:>8}  {:>7}  {:>10}  {:>9}  {:>5}",
            "PSNR",
            "SSIM",
            "LPIPS-alex",
            "LPIPS-vgg",
            "views"
        );
        let opt = |v: Option<f64>| v.map(|v| format!("{v:.4}")).unwrap_or_else(|| "n/a".into());
        crate::outln!(
            "{:>8.3}  {:>7.4}  {:>10}  {:>9}  {:>5}",
            report.psnr,
            report.ssim,
            opt(report.lpips_alex),
            opt(report.lpips_vgg),
            report.views
        );
        for (net, why) in [
            ("alex", &report.lpips_alex_unavailable),
            ("vgg", &report.lpips_vgg_unavailable),
        ] {
            if let Some(why) = why {
                crate::outln!("LPIPS-{net} unavailable: {why}");
            }
        }
    }
    crate::errln!("{} → {}", report.summary(), metrics_path(run).display());
    Ok(())
}

/// The scene a run was trained on, loaded as the run loaded it. A COLMAP-free run's scene is a folder
/// of images: its cameras are the run's own (RUN/sfm).
pub(crate) fn load_run_scene(run: &std::path::Path, config: &TrainConfig) -> Result<Scene> {
    let options = LoadOptions {
        downscale: config.downscale,
        max_size: config.max_size,
        background: config.background,
    };
    match Scene::load(&config.scene, &options) {
        Err(e) if matches!(e.downcast_ref::<SceneError>(), Some(SceneError::NoPoses { .. })) => {
            Scene::load_estimated(&run.join("sfm"), &config.scene, &options)
        }
        loaded => loaded,
    }
    .with_context(|| format!("loading the run's scene {}", config.scene.display()))
}
