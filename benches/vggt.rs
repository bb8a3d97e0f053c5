//! VGGT-1B speed and memory on this machine: the full-size architecture with random weights made in
//! memory (no file), run as the pipeline runs it (every frame in one pass, 8 frames per DINO /
//! frame-attention call, camera and depth heads; `--point-head` adds the point head, for the whole
//! model's figures). `benches/vggt_reference.py` runs the PyTorch reference the same way.
//!
//! `cargo bench --bench vggt -- [--frames 2,4,8] [--dtype bf16|f32,bf16] [--width 518 --height 392]
//! [--growth-frames 8,16,32|none] [--growth-width 224 --growth-height 168] [--point-head]`
//!
//! The first table is seconds per frame and peak RSS at the model's input size (bf16, the pipeline's
//! default, unless `--dtype` says otherwise); the second is peak RSS in bf16 for more frames at a
//! reduced size, to show how memory grows with the frames. Each configuration runs in a child process
//! so its peak RSS (VmHWM) is its own.

use std::process::Command;
use std::time::Instant;

use candle_core::{Device, Tensor};
use nvs::vggt::{Vggt, VggtConfig, VggtDtype, VggtOptions};

fn peak_rss_bytes() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find(|l| l.starts_with("VmHWM:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|kb| kb.parse::<u64>().ok())
        .map(|kb| kb * 1024)
        .unwrap_or(0)
}

/// User + system CPU seconds of this process (all threads), from /proc/self/stat (100 Hz ticks).
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // Fields after the parenthesised command name: utime and stime are the 12th and 13th.
    let rest = stat.rsplit_once(')').map(|(_, r)| r).unwrap_or("");
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|x| x.parse::<f64>().ok()).unwrap_or(0.0);
    (ticks(11) + ticks(12)) / 100.0
}

fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .unwrap_or_default()
        .split_whitespace()
        .next()
        .unwrap_or("?")
        .to_string()
}

/// The speed of one large f32 matrix product: the machine's state (its clock and its neighbours
/// on the host vary between runs) that the table's seconds depend on.
fn matmul_gflops() -> f64 {
    let a = Tensor::randn(0f32, 1.0, (4096, 1024), &Device::Cpu).expect("a");
    let b = Tensor::randn(0f32, 1.0, (1024, 4096), &Device::Cpu).expect("b");
    let mut rates: Vec<f64> = (0..6)
        .map(|_| {
            let t0 = Instant::now();
            let _ = a.matmul(&b).expect("matmul");
            2.0 * 4096.0 * 1024.0 * 4096.0 / 1e9 / t0.elapsed().as_secs_f64()
        })
        .skip(1)
        .collect();
    rates.sort_by(f64::total_cmp);
    rates[rates.len() / 2]
}

fn parse_dtype(s: &str) -> VggtDtype {
    match s {
        "f32" => VggtDtype::F32,
        "bf16" => VggtDtype::Bf16,
        other => panic!("unknown dtype {other} (f32 or bf16)"),
    }
}

/// Child: build, run once, print one `RESULT` line.
fn child(dtype: VggtDtype, frames: usize, width: usize, height: usize, point_head: bool) {
    let t0 = Instant::now();
    let model = Vggt::random(VggtConfig::vggt_1b(), dtype)
        .expect("random VGGT-1B")
        .with_options(VggtOptions {
            point_head,
            ..VggtOptions::default()
        });
    let build_s = t0.elapsed().as_secs_f64();
    let rss_weights = peak_rss_bytes();
    let images = Tensor::rand(0f32, 1.0, (frames, 3, height, width), &Device::Cpu).expect("images");
    let load = load_average();
    let cpu0 = cpu_seconds();
    let t1 = Instant::now();
    let out = model.forward(&images).expect("forward");
    let run_s = t1.elapsed().as_secs_f64();
    let cpu_s = cpu_seconds() - cpu0;
    let _ = out
        .depth
        .sum_all()
        .and_then(|t| t.to_dtype(candle_core::DType::F32)?.to_scalar::<f32>());
    println!(
        "RESULT {dtype:?} {frames} {:.2} {:.1} {:.1} {:.2} {:.2} {load}",
        run_s / frames as f64,
        run_s,
        cpu_s / frames as f64,
        peak_rss_bytes() as f64 / 1e9,
        rss_weights as f64 / 1e9
    );
    eprintln!("({})", out.seconds);
    eprintln!("(weights generated in {build_s:.1} s)");
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let value = |flag: &str| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let width: usize = value("--width")
        .map(|v| v.parse().expect("--width"))
        .unwrap_or(518);
    let height: usize = value("--height")
        .map(|v| v.parse().expect("--height"))
        .unwrap_or(392);
    let point_head = args.iter().any(|a| a == "--point-head");
    if let Some(spec) = value("--child") {
        let (dtype, frames) = spec.split_once(':').expect("--child DTYPE:FRAMES");
        child(
            parse_dtype(dtype),
            frames.parse().expect("frames"),
            width,
            height,
            point_head,
        );
        return;
    }
    let list = |flag: &str, default: &str| -> Vec<usize> {
        let spec = value(flag).unwrap_or_else(|| default.into());
        if spec == "none" {
            return Vec::new();
        }
        spec.split(',').map(|f| f.parse().expect(flag)).collect()
    };
    let frames = list("--frames", "2,4,8");
    let dtypes: Vec<String> = value("--dtype")
        .unwrap_or_else(|| "bf16".into())
        .split(',')
        .map(String::from)
        .collect();
    let growth_frames = list("--growth-frames", "8,16,32");
    let growth_width: usize = value("--growth-width")
        .map(|v| v.parse().expect("--growth-width"))
        .unwrap_or(224);
    let growth_height: usize = value("--growth-height")
        .map(|v| v.parse().expect("--growth-height"))
        .unwrap_or(168);
    let options = VggtOptions::default();
    println!(
        "VGGT-1B (random weights), {} threads, one pass over all frames, {} frames per frame-attention call, {}",
        rayon_threads(),
        options.frame_chunk,
        if point_head {
            "all three heads"
        } else {
            "camera and depth heads (the pipeline's)"
        }
    );
    println!(
        "machine speed now: candle f32 matmul 4096×1024 · 1024×4096 at {:.1} GFLOP/s (median of 5)",
        matmul_gflops()
    );
    println!("\nspeed and memory at {width}×{height}");
    println!(
        "| dtype | frames | s/frame (wall) | total s | CPU s/frame | peak RSS GB | RSS after weights GB | load avg at start |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    for dtype in &dtypes {
        for &n in &frames {
            if let Some(f) = run_child(dtype, n, width, height, point_head) {
                println!(
                    "| {} | {} | {} | {} | {} | {} | {} | {} |",
                    f[1], f[2], f[3], f[4], f[5], f[6], f[7], f[8]
                );
            }
        }
    }
    if growth_frames.is_empty() {
        return;
    }
    println!("\nmemory against frames, bf16 at {growth_width}×{growth_height}");
    println!("| frames | peak RSS GB | peak RSS above the weights GB | MB per added frame | total s |");
    println!("|---|---|---|---|---|");
    let mut previous: Option<(usize, f64)> = None;
    for &n in &growth_frames {
        if let Some(f) = run_child("bf16", n, growth_width, growth_height, point_head) {
            // RESULT dtype frames s/frame total-s CPU-s/frame peak-GB weights-GB load.
            let (peak, weights): (f64, f64) =
                (f[6].parse().unwrap_or(f64::NAN), f[7].parse().unwrap_or(f64::NAN));
            let per_frame = previous
                .map(|(m, p)| format!("{:.1}", (peak - p) * 1e3 / (n - m) as f64))
                .unwrap_or_else(|| "".into());
            println!(
                "| {n} | {peak:.2} | {:.2} | {per_frame} | {} |",
                peak - weights,
                f[4]
            );
            previous = Some((n, peak));
        }
    }
}

/// Runs one configuration in a child process; the fields of its `RESULT` line, or `None` (the failure
/// printed as a row).
fn run_child(
    dtype: &str,
    frames: usize,
    width: usize,
    height: usize,
    point_head: bool,
) -> Option<Vec<String>> {
    let exe = std::env::current_exe().expect("own executable");
    let output = Command::new(&exe)
        .args([
            "--child",
            &format!("{dtype}:{frames}"),
            "--width",
            &width.to_string(),
            "--height",
            &height.to_string(),
        ])
        .args(point_head.then_some("--point-head"))
        .output()
        .expect("run child");
    let stdout = String::from_utf8_lossy(&output.stdout);
    match stdout.lines().find(|l| l.starts_with("RESULT ")) {
        Some(line) => Some(line.split_whitespace().map(String::from).collect()),
        None => {
            println!(
                "| {dtype} | {frames} | failed: {} |",
                String::from_utf8_lossy(&output.stderr)
                    .lines()
                    .last()
                    .unwrap_or("")
            );
            None
        }
    }
}

fn rayon_threads() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}
