//! `nvs bench render`: the rasterizer's forward pass and forward + backward timed on random scenes
//! (`reference::random_scene`, seen by `reference::test_camera`) for each Gaussian count and square
//! image size asked for, printed with the adapter as a table of milliseconds and Gaussians per second.
//! A combination whose time, extrapolated from the smaller counts already measured at the same size,
//! would exceed the per-case budget is skipped and marked so.

use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use crate::gpu::GpuContext;
use crate::render::reference;
use crate::render::{GpuGaussians, GpuGradients, Rasterizer, RenderSettings, TileSize};

#[derive(Args, Debug)]
pub struct RenderBenchArgs {
    /// Gaussian counts, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "10000,100000,1000000")]
    pub counts: Vec<usize>,
    /// Square image sides in pixels, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "256,400,512,1024")]
    pub sizes: Vec<u32>,
    /// Timed repetitions per case (after one warm-up); the median is reported.
    #[arg(long, default_value_t = 5)]
    pub repeats: usize,
    /// Skip a case whose forward+backward is expected to take longer than this many seconds per run.
    #[arg(long, default_value_t = 10.0)]
    pub max_seconds: f64,
    /// SH degree of the random scenes.
    #[arg(long, default_value_t = 3)]
    pub sh_degree: u32,
    /// Side of the tiles: 16 or 8.
    #[arg(long, value_enum, default_value = "16")]
    pub tiles: TileSize,
}

/// One row of the table.
struct Row {
    count: usize,
    size: u32,
    /// (visible, intersections, forward ms, forward+backward ms), or why it was skipped.
    result: Result<(u32, u32, f64, f64), String>,
}

fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

pub fn run(args: RenderBenchArgs) -> Result<()> {
    anyhow::ensure!(args.repeats > 0, "--repeats must be at least 1");
    anyhow::ensure!(args.sh_degree <= 3, "--sh-degree must be at most 3");
    let ctx = GpuContext::new()?;
    crate::outln!("adapter: {}", ctx.describe());
    let rasterizer = Rasterizer::new(&ctx)?;
    let settings = RenderSettings {
        background: [0.0; 3],
        active_sh_degree: args.sh_degree,
        tiles: args.tiles,
    };
    let mut counts = args.counts.clone();
    counts.sort_unstable();

    let progress = ProgressBar::new((counts.len() * args.sizes.len()) as u64);
    progress.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} {msg}").context("progress bar template")?,
    );
    let mut rows = Vec::new();
    for &size in &args.sizes {
        // Seconds per Gaussian of forward+backward at this size, from the largest count measured so far.
        let mut seconds_per_gaussian: Option<f64> = None;
        for &count in &counts {
            progress.set_message(format!("{count} Gaussians at {size}²"));
            let expected = seconds_per_gaussian.map(|s| s * count as f64);
            let result = match expected {
                Some(e) if e > args.max_seconds => Err(format!(
                    "skipped: about {e:.0} s per forward+backward (> --max-seconds)"
                )),
                // A case the adapter cannot hold (e.g. a buffer above its binding limit) is reported, not fatal.
                _ => match time_case(&ctx, &rasterizer, &settings, count, size, &args) {
                    Ok(measured) => {
                        seconds_per_gaussian = Some(measured.3 / 1000.0 / count as f64);
                        Ok(measured)
                    }
                    Err(e) => Err(format!("not run: {e:#}")),
                },
            };
            rows.push(Row { count, size, result });
            progress.inc(1);
        }
    }
    progress.finish_and_clear();

    crate::outln!("tiles {}", settings.tiles);
    crate::outln!(
        "{:>9} {:>6} {:>9} {:>11} {:>11} {:>14} {:>12}",
        "gaussians",
        "image",
        "visible",
        "intersects",
        "forward ms",
        "fwd+bwd ms",
        "fwd Gauss/s"
    );
    for row in &rows {
        match &row.result {
            Ok((visible, isects, forward, both)) => crate::outln!(
                "{:>9} {:>5}² {:>9} {:>11} {:>11.1} {:>14.1} {:>12.3e}",
                row.count,
                row.size,
                visible,
                isects,
                forward,
                both,
                row.count as f64 / (forward / 1000.0)
            ),
            Err(why) => crate::outln!("{:>9} {:>5}² {why}", row.count, row.size),
        }
    }
    let measured = rows.iter().filter(|r| r.result.is_ok()).count();
    crate::outln!(
        "bench render: {measured} of {} cases measured (median of {} runs each, SH degree {})",
        rows.len(),
        args.repeats,
        args.sh_degree
    );
    Ok(())
}

fn time_case(
    ctx: &GpuContext,
    rasterizer: &Rasterizer,
    settings: &RenderSettings,
    count: usize,
    size: u32,
    args: &RenderBenchArgs,
) -> Result<(u32, u32, f64, f64)> {
    let camera = reference::test_camera(size, size, 1);
    let scene = reference::random_scene(count, args.sh_degree, 2, &camera);
    let gaussians = GpuGaussians::upload(ctx, &scene)?;
    let pixels = (size * size) as usize;
    let v_rgba = ctx.storage_from("v_rgba", &vec![[1.0f32, 0.5, -0.5, 0.25]; pixels]);
    let grads = GpuGradients::new(ctx, gaussians.count, gaussians.sh_degree);

    let forward_once = || -> Result<(u32, u32, f64)> {
        let start = Instant::now();
        let out = rasterizer.forward(ctx, &gaussians, &camera, settings)?;
        ctx.wait();
        Ok((
            out.num_visible,
            out.num_intersections,
            start.elapsed().as_secs_f64() * 1000.0,
        ))
    };
    let both_once = || -> Result<f64> {
        let start = Instant::now();
        let out = rasterizer.forward(ctx, &gaussians, &camera, settings)?;
        rasterizer.backward(ctx, &gaussians, &camera, settings, &out, &v_rgba, None, &grads)?;
        ctx.wait();
        Ok(start.elapsed().as_secs_f64() * 1000.0)
    };
    // Warm-up: pipeline caches, sort scratch; also tells whether repeats fit the budget.
    let (visible, isects, _) = forward_once()?;
    let warm_both = both_once()?;
    let repeats = if warm_both / 1000.0 * args.repeats as f64 > 3.0 * args.max_seconds {
        1
    } else {
        args.repeats
    };
    let mut forward = Vec::new();
    let mut both = Vec::new();
    for _ in 0..repeats {
        forward.push(forward_once()?.2);
        both.push(both_once()?);
    }
    Ok((visible, isects, median(forward), median(both)))
}
