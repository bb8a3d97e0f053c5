//! The evaluation of a run, the same at the end of `nvs train` and in `nvs eval RUN`: the estimated test
//! cameras optimised against their photos (Gaussians frozen, as VGGT-X and InstantSplat evaluate),
//! cameras.json with the cameras scored, the test renders, and metrics.json.

use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use anyhow::{Context, Result, ensure};

use super::RunFolder;
use super::folder::{RunMetrics, render_file_name};
use crate::gpu::GpuContext;
use crate::metrics::eval::{EvalReport, LpipsModels};
use crate::render::rasterizer::{GpuGaussians, Rasterizer, RenderSettings, render_rgb8};
use crate::scene::poses_json::PoseEntry;
use crate::scene::{Scene, View};
use crate::train::test_views::{TestPoseSettings, optimise_test_views};
use crate::train::trainer::{Trainer, gpu_view};

/// The model to evaluate, on the device.
pub struct Model<'a> {
    pub ctx: &'a GpuContext,
    pub rasterizer: &'a Rasterizer,
    pub gaussians: &'a GpuGaussians,
    pub settings: RenderSettings,
    /// The run's scene length unit, in which test-view poses move ([`crate::train::init::SceneScale`]).
    pub length_unit: f64,
}

/// Wall times of the stages before the evaluation, for metrics.json.
#[derive(Clone, Copy, Debug)]
pub struct EvaluationTimes {
    pub cameras_seconds: Option<f64>,
    pub train_seconds: Option<f64>,
}

/// The test views with their cameras optimised photometrically (`settings.steps` per view; none: as
/// given).
pub fn optimised_test_views(
    model: &Model,
    views: &[View],
    settings: &TestPoseSettings,
    interrupt: &AtomicBool,
) -> Result<Vec<View>> {
    if settings.steps == 0 {
        return Ok(views.to_vec());
    }
    Ok(optimise_test_views(
        model.ctx,
        model.rasterizer,
        model.gaussians,
        &model.settings,
        views,
        settings,
        model.length_unit,
        Some(interrupt),
    )?
    .0)
}

/// Renders `views` (their cameras as given), optionally writes the PNGs to `renders_dir`, and scores
/// them against their images composited on the background (PSNR/SSIM/LPIPS of 8-bit renders, as 3DGS
/// scores its saved PNGs). Stops with [`crate::io::interrupt::Interrupted`] between views once
/// `interrupt` is raised.
pub fn score_views(
    model: &Model,
    views: &[View],
    renders_dir: Option<&Path>,
    lpips: &LpipsModels,
    interrupt: Option<&AtomicBool>,
) -> Result<EvalReport> {
    ensure!(!views.is_empty(), "the scene has no test views to evaluate");
    let bar = crate::io::progress::bar(
        views.len() as u64,
        "render {bar:30} {pos}/{len} [{elapsed}<{eta}]",
    );
    let mut renders = Vec::with_capacity(views.len());
    for view in views {
        crate::io::interrupt::check(interrupt)?;
        let img = render_rgb8(
            model.ctx,
            model.rasterizer,
            model.gaussians,
            &view.camera,
            &model.settings,
        )
        .with_context(|| format!("rendering test view {}", view.name))?;
        if let Some(dir) = renders_dir {
            crate::io::atomic::save_image(
                &dir.join(render_file_name(&view.name)),
                &image::DynamicImage::ImageRgb8(img.clone()),
            )?;
        }
        renders.push(img);
        bar.inc(1);
    }
    bar.finish_and_clear();
    let names: Vec<String> = views.iter().map(|v| v.name.clone()).collect();
    let background = model.settings.background;
    crate::metrics::eval::evaluate_pairs(
        &names,
        |i| {
            let render = image::DynamicImage::ImageRgb8(renders[i].clone()).to_rgb32f();
            Ok((render, views[i].load_rgb(background)?))
        },
        lpips,
    )
}

/// Sets the camera of each entry that names one of `views` (matched by name) to that view's camera.
pub fn set_view_cameras(entries: &mut [PoseEntry], views: &[View]) {
    for entry in entries {
        if let Some(view) = views.iter().find(|v| v.name == entry.file) {
            let fresh = PoseEntry::from_camera(entry.file.clone(), &view.camera);
            entry.camera_to_world = fresh.camera_to_world;
        }
    }
}

/// The end of training: the test cameras optimised (estimated poses), cameras.json, the scores and
/// renders, the preview sheet and metrics.json.
pub(super) fn evaluate_trained(
    ctx: &GpuContext,
    trainer: &Trainer,
    scene: &Scene,
    run: &RunFolder,
    times: EvaluationTimes,
    lpips: &LpipsModels,
    interrupt: &AtomicBool,
) -> Result<EvalReport> {
    let started = Instant::now();
    let config = &trainer.config;
    let test_pose = TestPoseSettings {
        steps: if config.pose_opt {
            config.test_pose.steps
        } else {
            0
        },
        ..config.test_pose
    };
    let gaussians = gpu_view(&trainer.params);
    let model = Model {
        ctx,
        rasterizer: &trainer.rasterizer,
        gaussians: &gaussians,
        settings: trainer.settings(config.steps),
        length_unit: f64::from(trainer.scale.length),
    };
    let test_views = optimised_test_views(&model, trainer.test_views(), &test_pose, interrupt)?;
    // cameras.json then holds the cameras the scores come from, so `nvs eval RUN` reproduces them.
    let mut entries = trainer.camera_entries(scene);
    set_view_cameras(&mut entries, &test_views);
    run.write_cameras(&entries)?;
    let report = score_views(
        &model,
        &test_views,
        Some(&run.test_renders()),
        lpips,
        Some(interrupt),
    )?;
    super::test_sheet::write_test_sheet(
        &run.preview(),
        &test_views,
        &run.test_renders(),
        |v| render_file_name(&v.name),
        config.background,
        8,
        320,
    )?;
    let metrics = RunMetrics {
        report: report.clone(),
        steps: trainer.step,
        gaussians: trainer.params.count,
        cameras_seconds: times.cameras_seconds,
        train_seconds: times.train_seconds,
        evaluation_seconds: Some(started.elapsed().as_secs_f64()),
        test_pose_steps: Some(test_pose.steps),
        test_protocol: (test_pose.steps > 0).then_some(test_pose.protocol),
        test_pose_lr: (test_pose.steps > 0).then_some(test_pose.lr),
    };
    crate::io::atomic::write_json(&run.metrics(), &metrics)?;
    Ok(report)
}

/// `nvs eval RUN`: scores the run's point cloud from its test cameras and rewrites metrics.json. With
/// `test_pose_steps`, the test cameras are optimised again from their estimated start with that many
/// steps per view (the run's other test-pose settings), and cameras.json then holds them.
pub fn evaluate_run(
    run: &RunFolder,
    test_pose_steps: Option<usize>,
    lpips: &LpipsModels,
) -> Result<EvalReport> {
    let config = run.read_config()?;
    let scene = super::scene::load_trained(&config, run)?;
    // The cameras the run ended with (refined training cameras, optimised test cameras).
    let mut entries = run.read_cameras()?;
    let test: Vec<View> = scene
        .test_views()
        .map(|view| {
            let mut view = view.clone();
            // Re-optimised test cameras start where the run's did: at the estimated ones.
            if test_pose_steps.is_some() {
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
    let ply = run.point_cloud();
    let gaussians =
        crate::io::ply::read_gaussians(&ply).with_context(|| format!("reading {}", ply.display()))?;
    let ctx = GpuContext::new()?;
    let rasterizer = Rasterizer::new(&ctx)?;
    let gpu = GpuGaussians::upload(&ctx, &gaussians)?;
    let model = Model {
        ctx: &ctx,
        rasterizer: &rasterizer,
        gaussians: &gpu,
        settings: config.render_settings(config.steps),
        length_unit: f64::from(config.length_unit()),
    };
    let interrupt = crate::io::interrupt::InterruptFlag::install()?;
    let stop = |e: anyhow::Error| match e.downcast_ref::<crate::io::interrupt::Interrupted>() {
        Some(_) => anyhow::Error::from(interrupt.interrupted()),
        None => e,
    };
    let started = Instant::now();
    let test = match test_pose_steps {
        Some(steps) => {
            let settings = TestPoseSettings {
                steps,
                ..config.test_pose
            };
            let test = optimised_test_views(&model, &test, &settings, &interrupt.raised).map_err(stop)?;
            // cameras.json then holds the cameras scored, as after training.
            set_view_cameras(&mut entries, &test);
            if !entries.is_empty() {
                run.write_cameras(&entries)?;
            }
            test
        }
        None => test,
    };
    let report = score_views(
        &model,
        &test,
        Some(&run.test_renders()),
        lpips,
        Some(&interrupt.raised),
    )
    .map_err(stop)?;
    // Keep the run's own figures from an earlier metrics.json (train_seconds is null without one).
    let previous = run.read_metrics();
    let metrics = RunMetrics {
        report: report.clone(),
        steps: previous.as_ref().map(|m| m.steps).unwrap_or(config.steps),
        gaussians: gaussians.len() as u32,
        cameras_seconds: previous.as_ref().and_then(|m| m.cameras_seconds),
        train_seconds: previous.as_ref().and_then(|m| m.train_seconds),
        evaluation_seconds: Some(started.elapsed().as_secs_f64()),
        // The test cameras scored are re-optimised here, the run's (optimised by it), or the scene's
        // as they are.
        test_pose_steps: match test_pose_steps {
            Some(steps) => Some(steps),
            None if entries.is_empty() => Some(0),
            None => previous.as_ref().and_then(|m| m.test_pose_steps),
        },
        test_protocol: match test_pose_steps {
            Some(steps) => (steps > 0).then_some(config.test_pose.protocol),
            None => previous.as_ref().and_then(|m| m.test_protocol),
        },
        test_pose_lr: match test_pose_steps {
            Some(steps) => (steps > 0).then_some(config.test_pose.lr),
            None => previous.as_ref().and_then(|m| m.test_pose_lr),
        },
    };
    crate::io::atomic::write_json(&run.metrics(), &metrics)?;
    Ok(report)
}
