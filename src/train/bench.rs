//! `nvs bench train`: training steps per second and peak memory (VmHWM) on a scene, printed with the
//! adapter. The default setting is the peer measurement's: lego at 400×400 from 10 000 random Gaussians
//! (SH degree 3), the schedules of a 30 000-step run, 500 steps.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use rand::SeedableRng;

use super::config::TrainConfig;
use super::trainer::Trainer;
use crate::camera::Camera;
use crate::gpu::GpuContext;
use crate::io::{peak_rss_mib, rss_mib};
use crate::scene::{LoadOptions, Scene};

#[derive(clap::Args, Debug)]
pub struct TrainBenchArgs {
    /// Scene folder (transforms*.json, COLMAP or poses.json).
    #[arg(long, default_value = "scenes/lego")]
    pub scene: PathBuf,
    /// Steps timed (after one warm-up step that compiles the kernels).
    #[arg(long, default_value_t = 500)]
    pub steps: u64,
    /// The run length the schedules (learning rates, refine window) are laid out for.
    #[arg(long, default_value_t = 30_000)]
    pub schedule_steps: u64,
    /// Random initial Gaussians.
    #[arg(long, default_value_t = 10_000)]
    pub init_count: u32,
    #[arg(long, default_value_t = 1_000_000)]
    pub max_gaussians: u32,
    /// Longer image side in pixels.
    #[arg(long, default_value_t = 400)]
    pub max_size: u32,
    /// Start from this training checkpoint (`RUN/checkpoint.safetensors` of a run on the same scene)
    /// instead of random Gaussians, to time the steps of a trained scene.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Wait for the GPU after each phase of a step and print where the time goes (slows the steps a
    /// little: the phases no longer overlap).
    #[arg(long)]
    pub profile: bool,
    /// Tiles of the renders: auto (as `nvs train`: timed every 500 steps, the faster kept), 16 or 8.
    #[arg(long, value_enum, default_value = "auto")]
    pub tiles: super::tiles::TileChoice,
}

pub fn run(args: TrainBenchArgs) -> Result<()> {
    let ctx = GpuContext::new()?;
    crate::outln!("adapter: {}", ctx.describe());
    let options = LoadOptions {
        downscale: None,
        max_size: Some(args.max_size),
        background: [1.0; 3],
    };
    let scene = Scene::load(&args.scene, &options)?;
    let config = TrainConfig {
        scene: args.scene.clone(),
        steps: args.schedule_steps,
        max_size: Some(args.max_size),
        max_gaussians: args.max_gaussians,
        random_init_count: args.init_count,
        eval_every: 0,
        checkpoint_every: 0,
        tiles: args.tiles,
        ..TrainConfig::default()
    };
    let cams: Vec<Camera> = scene.train_views().map(|v| v.camera).collect();
    let mut rng = rand::rngs::StdRng::seed_from_u64(config.seed);
    let initial = super::init::random_in_camera_bounds(
        &cams,
        args.init_count.min(args.max_gaussians) as usize,
        config.init_scale,
        &mut rng,
    );
    let checkpoint = args
        .checkpoint
        .as_deref()
        .map(super::checkpoint::Checkpoint::load)
        .transpose()?;
    let start_count = checkpoint.as_ref().map_or(initial.len() as u32, |c| c.count);
    let mut trainer = Trainer::new(&ctx, None, config, &scene, &initial, checkpoint)?;
    drop(initial);
    trainer.step(true)?;
    ctx.set_profiling(args.profile);
    let bar = indicatif::ProgressBar::new(args.steps);
    ctx.wait();
    let rss_start = rss_mib();
    let start = Instant::now();
    for i in 0..args.steps {
        // The footprint of the last 100 steps (a refinement interval).
        if args.steps - i == 100.min(args.steps) {
            trainer.take_footprint();
        }
        trainer.step(i + 1 == args.steps)?;
        bar.inc(1);
    }
    ctx.wait();
    let seconds = start.elapsed().as_secs_f64();
    let rss_end = rss_mib();
    let footprint = trainer.take_footprint();
    bar.finish_and_clear();
    let (w, h) = (cams[0].width, cams[0].height);
    crate::outln!(
        "train {w}x{h}, {} → {} Gaussians, {} steps: {:.2} steps/s ({:.1} ms/step), loss {:.4}, peak RSS {} MiB",
        start_count,
        trainer.params.count,
        args.steps,
        args.steps as f64 / seconds,
        1e3 * seconds / args.steps as f64,
        trainer.last_loss().unwrap_or(f32::NAN),
        peak_rss_mib()
            .map(|m| format!("{m:.0}"))
            .unwrap_or_else(|| "n/a".into())
    );
    let mib = |m: Option<f64>| m.map(|m| format!("{m:.0} MiB")).unwrap_or_else(|| "n/a".into());
    crate::outln!(
        "  RSS {} at the first timed step, {} after the last; last 100 steps: up to {:.2} intersections \
         per pixel, {:.2} tiles per splat (of {} tiles), largest screen radius {} px, {:.1} % of the intersections above \
         the relocation bound of {} px",
        mib(rss_start),
        mib(rss_end),
        footprint.intersections_per_pixel,
        footprint.tiles_per_splat,
        footprint.tiles,
        footprint.max_screen_radius,
        100.0 * footprint.oversized_share,
        trainer.footprint_bounds().max_screen_radius
    );
    match trainer.tiles.last {
        Some(probe) => crate::outln!(
            "  tiles {} (probe at step {}: a step took {:.1} ms on 16×16, {:.1} ms on 8×8)",
            probe.chosen,
            probe.step,
            1e3 * probe.seconds[0],
            1e3 * probe.seconds[1]
        ),
        None => crate::outln!("  tiles {} (no probe)", trainer.tiles.current()),
    }
    if let Some(profile) = ctx.set_profiling(false) {
        for (phase, total) in &profile.phases {
            crate::outln!("  {phase:<28} {:8.1} ms/step", 1e3 * total / args.steps as f64);
        }
    }
    Ok(())
}
