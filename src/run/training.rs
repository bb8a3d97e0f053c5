//! The training stage of a run: the step loop with its progress lines, footprint warnings, checkpoints
//! and Ctrl-C, then the evaluation of the finished model.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use anyhow::{Context, Result, ensure};

use super::RunFolder;
use super::evaluate::{EvaluationTimes, evaluate_trained};
use super::time_left::TimeLeft;
use crate::gpu::GpuContext;
use crate::metrics::eval::{EvalReport, LpipsModels};
use crate::render::Gaussians;
use crate::render::rasterizer::Rasterizer;
use crate::scene::Scene;
use crate::train::checkpoint::Checkpoint;
use crate::train::config::TrainConfig;
use crate::train::trainer::{OVERSIZED_SHARE_WARNING, Trainer};

/// What a finished (or interrupted) run reports.
#[derive(Clone, Debug)]
pub struct TrainOutcome {
    /// Steps completed.
    pub steps: u64,
    /// The step this process started from (0, or the checkpoint's when resumed).
    pub start_step: u64,
    pub gaussians: u32,
    /// Wall time of this process's steps.
    pub train_seconds: f64,
    /// This process's steps per second.
    pub steps_per_second: f64,
    /// Wall time of all the run's training, resumed parts included (None when resumed from a checkpoint
    /// that does not record it).
    pub total_train_seconds: Option<f64>,
    pub interrupted: bool,
    pub final_loss: Option<f32>,
    pub report: Option<EvalReport>,
}

/// A training stage to run: the device, the settings, the scene and where it goes.
pub struct TrainJob<'a> {
    pub ctx: &'a GpuContext,
    /// A rasterizer to share (tests build one for several runs); else one is made.
    pub rasterizer: Option<Arc<Rasterizer>>,
    pub config: &'a TrainConfig,
    pub scene: &'a Scene,
    pub run: &'a RunFolder,
    /// Continue from the run's checkpoint.
    pub resume: bool,
    /// Time already spent on the scene's cameras; the time of the initial Gaussians is added to it.
    pub cameras_seconds: f64,
    /// Raised by Ctrl-C or SIGTERM: the run stops cleanly after the step.
    pub interrupt: &'a AtomicBool,
    /// Ends the run after this step, as an interruption would (tests).
    pub stop_after: Option<u64>,
    pub lpips: &'a LpipsModels,
}

/// Wall times of a run's stages: those of the processes before this one (from the checkpoint) and
/// the start of this one's training.
struct StageClock {
    cameras_seconds: Option<f64>,
    earlier_train_seconds: Option<f64>,
    started: Instant,
}

impl StageClock {
    fn train_seconds(&self) -> Option<f64> {
        self.earlier_train_seconds
            .map(|earlier| earlier + self.started.elapsed().as_secs_f64())
    }
}

/// Writes the checkpoint, with the stages' wall times so far, and a snapshot of the training state into
/// the run.
fn save_state(
    trainer: &Trainer,
    run: &RunFolder,
    scene: &Scene,
    clock: &StageClock,
    training: bool,
) -> Result<()> {
    trainer.save_checkpoint(&run.checkpoint(), clock.train_seconds(), clock.cameras_seconds)?;
    write_snapshot(trainer, run, scene, training)
}

/// Rewrites point_cloud.ply with the Gaussians of this step (the step in its header), cameras.json, then
/// progress.json (`training`: whether the run goes on): what `nvs view` follows while the run trains.
fn write_snapshot(trainer: &Trainer, run: &RunFolder, scene: &Scene, training: bool) -> Result<()> {
    let gaussians = trainer.params.download(trainer.ctx);
    crate::io::ply::write_gaussians_of_step(&run.point_cloud(), &gaussians, trainer.step)?;
    run.write_cameras(&trainer.camera_entries(scene))?;
    run.write_progress(&crate::run::folder::RunProgress {
        step: trainer.step,
        steps: trainer.config.steps,
        loss: trainer.last_loss(),
        gaussians: trainer.params.count,
        training,
    })
}

/// Trains into the run (config.json written first), with checkpoints every `checkpoint_every` steps,
/// at the end, and when the interrupt is raised. Evaluates the test views at the end unless
/// interrupted. `initial` makes the starting Gaussians of a new run.
pub fn train(job: &TrainJob, initial: impl FnOnce() -> Result<Gaussians>) -> Result<TrainOutcome> {
    let TrainJob {
        ctx,
        ref rasterizer,
        config,
        scene,
        run,
        resume,
        cameras_seconds: earlier_seconds,
        interrupt,
        stop_after,
        lpips,
    } = *job;
    let root = run.path();
    std::fs::create_dir_all(root).with_context(|| format!("cannot create run folder {}", root.display()))?;
    let checkpoint = if resume {
        let path = run.checkpoint();
        ensure!(
            path.is_file(),
            "--resume: {} has no checkpoint ({} is missing)",
            root.display(),
            path.display()
        );
        Some(Checkpoint::load(&path)?)
    } else {
        None
    };
    let initial_started = Instant::now();
    let (initial, cameras_seconds, earlier_train_seconds) = match &checkpoint {
        Some(ck) => {
            let none = Gaussians {
                sh_degree: config.max_sh_degree,
                ..Default::default()
            };
            (none, ck.cameras_seconds, ck.train_seconds)
        }
        None => {
            let g = initial()?;
            let seconds = earlier_seconds + initial_started.elapsed().as_secs_f64();
            (g, Some(seconds), Some(0.0))
        }
    };
    let mut trainer = Trainer::new(
        ctx,
        rasterizer.clone(),
        config.clone(),
        scene,
        &initial,
        checkpoint,
    )?;
    // Written once the trainer has set the scene's length unit, which a resumed run reads back.
    crate::io::atomic::write_json(&run.config(), &trainer.config)?;
    crate::errln!(
        "scene length unit {:.4} (the cameras' median distance to the initial Gaussians; MCMC noise, scale \
         regulariser and pose rates are in it)",
        trainer.scale.length
    );
    drop(initial);
    let start_step = trainer.step;
    let end = stop_after.unwrap_or(config.steps).min(config.steps);
    // The bar's own ETA is the pace so far, which the growth of the Gaussians outruns; the message
    // carries [`TimeLeft`]'s.
    let bar = crate::io::progress::bar(config.steps, "train {bar:30} {pos}/{len} {msg} [{elapsed}]");
    bar.set_position(start_step);
    let terminal = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let started = Instant::now();
    let clock = StageClock {
        cameras_seconds,
        earlier_train_seconds,
        started,
    };
    let mut psnr: Option<f64> = None;
    let mut interrupted = false;
    let mut last_footprint_warning: Option<u64> = None;
    let mut tiles_said: Option<crate::render::TileSize> = None;
    let mut time_left = TimeLeft::default();
    let mut eta = String::new();
    // Snapshots written for `nvs view`, and the seconds they took.
    let mut snapshots = (0u32, 0.0f64);
    while trainer.step < end {
        let step = trainer.step + 1;
        trainer.step(step % 10 == 0 || step == end)?;
        bar.inc(1);
        if let Some(probe) = trainer.tiles.last
            && tiles_said != Some(probe.chosen)
        {
            tiles_said = Some(probe.chosen);
            bar.suspend(|| {
                crate::errln!(
                    "step {}: training on {} tiles, the faster here (a step took {:.2} s on 16×16 and {:.2} s on \
                     8×8; timed again every {} steps)",
                    probe.step,
                    probe.chosen,
                    probe.seconds[0],
                    probe.seconds[1],
                    crate::train::tiles::PROBE_EVERY
                )
            });
        }
        if config.eval_every > 0 && step % config.eval_every == 0 && step < config.steps {
            psnr = trainer.quick_psnr()?;
        }
        if step % 100 == 0 {
            let footprint = trainer.take_footprint();
            let bound = trainer.footprint_bounds().max_screen_radius;
            if footprint.is_costly() && last_footprint_warning.is_none_or(|s| step >= s + 1000) {
                last_footprint_warning = Some(step);
                bar.suspend(|| {
                    crate::errln!(
                        "warning: step {step}: renders are costly: splats cover up to {:.1} {} tiles on \
                         average (warning above {}), {:.0} % of the intersections are of splats \
                         whose screen radius passes the relocation bound of {bound} px (warning above {:.0} \
                         %), {:.1} intersections per pixel, largest screen radius {} px{}",
                        footprint.tiles_per_splat,
                        footprint.tiles,
                        footprint.tiles_per_splat_warning(),
                        100.0 * footprint.oversized_share,
                        100.0 * OVERSIZED_SHARE_WARNING,
                        footprint.intersections_per_pixel,
                        footprint.max_screen_radius,
                        if step < config.refine_window().1 {
                            ""
                        } else {
                            "; refinement has ended, so oversized splats are no longer relocated"
                        }
                    )
                });
            }
        }
        if step % 100 == 0 {
            let seconds = started.elapsed().as_secs_f64();
            time_left.record(step, seconds, trainer.params.count);
            let left = time_left
                .seconds_left(
                    step,
                    end,
                    trainer.params.count,
                    &trainer.config,
                    trainer.gaussian_cap,
                )
                // Before the first full window: the pace so far.
                .unwrap_or((end - step) as f64 * seconds / (step - start_step) as f64);
            eta = format!(" | ETA {}", crate::io::progress::format_duration(left));
        }
        if step % 10 == 0 || step == end {
            let rate = (step - start_step) as f64 / started.elapsed().as_secs_f64().max(1e-9);
            let message = format!(
                "loss {:.4} | PSNR {} | {} Gaussians | {rate:.2} steps/s{eta}",
                trainer.last_loss().unwrap_or(f32::NAN),
                psnr.map(|p| format!("{p:.2}")).unwrap_or_else(|| "-".into()),
                trainer.params.count
            );
            // Without a terminal the bar is hidden: a line every 100 steps instead.
            if !terminal && step % 100 == 0 {
                let oversized = match trainer.last_refine.take() {
                    Some(r) if r.oversized > 0 => format!(" | {} oversized relocated", r.oversized),
                    _ => String::new(),
                };
                crate::errln!("step {step}/{}: {message}{oversized}", config.steps);
            }
            bar.set_message(message);
        }
        if config.checkpoint_every > 0 && step % config.checkpoint_every == 0 && step < end {
            save_state(&trainer, run, scene, &clock, true)?;
        } else if config.snapshot_every > 0 && step % config.snapshot_every == 0 && step < end {
            let written = Instant::now();
            write_snapshot(&trainer, run, scene, true)?;
            snapshots.0 += 1;
            snapshots.1 += written.elapsed().as_secs_f64();
        }
        if interrupt.load(Ordering::SeqCst) {
            interrupted = true;
            break;
        }
    }
    ctx.wait();
    let train_seconds = started.elapsed().as_secs_f64();
    bar.finish_and_clear();
    if snapshots.0 > 0 {
        crate::errln!(
            "{} snapshots of point_cloud.ply for nvs view (every {} steps) took {:.1} s, {:.1} % of the training",
            snapshots.0,
            config.snapshot_every,
            snapshots.1,
            100.0 * snapshots.1 / train_seconds.max(1e-9)
        );
    }
    // This process's time plus the earlier parts', so the two figures printed agree.
    let total_train_seconds = clock.earlier_train_seconds.map(|earlier| earlier + train_seconds);
    save_state(&trainer, run, scene, &clock, false)?;
    let steps_done = trainer.step - start_step;
    let mut outcome = TrainOutcome {
        steps: trainer.step,
        start_step,
        gaussians: trainer.params.count,
        train_seconds,
        steps_per_second: steps_done as f64 / train_seconds.max(1e-9),
        total_train_seconds,
        interrupted: interrupted || trainer.step < config.steps,
        final_loss: trainer.last_loss(),
        report: None,
    };
    if !outcome.interrupted && !trainer.test_views().is_empty() {
        let times = EvaluationTimes {
            cameras_seconds,
            train_seconds: total_train_seconds,
        };
        match evaluate_trained(ctx, &trainer, scene, run, times, lpips, interrupt) {
            Ok(report) => outcome.report = Some(report),
            // Stopped while scoring: the checkpoint holds the finished training, `--resume` scores it.
            Err(e) if e.downcast_ref::<crate::io::interrupt::Interrupted>().is_some() => {
                outcome.interrupted = true
            }
            Err(e) => return Err(e),
        }
    }
    Ok(outcome)
}
