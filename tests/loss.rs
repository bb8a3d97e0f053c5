//! The training loss (0.8·L1 + 0.2·D-SSIM) and its gradient, on both devices (the WGSL passes and the
//! host's Rust), against a plain f64 CPU reference, and the reference gradient against central finite
//! differences.

use std::sync::OnceLock;

use nvs::gpu::GpuContext;
use nvs::metrics::image::{SSIM_C1, SSIM_C2, SSIM_WINDOW_RADIUS, ssim_window};
use nvs::scene::PixelMask;
use nvs::train::loss::{LossDevice, LossStats, TrainingLoss};
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};

fn context() -> &'static GpuContext {
    static CONTEXT: OnceLock<GpuContext> = OnceLock::new();
    CONTEXT.get_or_init(|| GpuContext::new().expect("a GPU adapter (lavapipe in CI)"))
}

/// A direct (not separable) zero-padded 'same' 11×11 convolution of one channel plane `[H][W]`.
fn convolve(plane: &[f64], w: usize, h: usize) -> Vec<f64> {
    let g = ssim_window();
    let r = SSIM_WINDOW_RADIUS as isize;
    let mut out = vec![0.0; w * h];
    for y in 0..h as isize {
        for x in 0..w as isize {
            let mut sum = 0.0;
            for dy in -r..=r {
                for dx in -r..=r {
                    let (sx, sy) = (x + dx, y + dy);
                    if sx >= 0 && sy >= 0 && sx < w as isize && sy < h as isize {
                        sum += g[(dy + r) as usize]
                            * g[(dx + r) as usize]
                            * plane[sy as usize * w + sx as usize];
                    }
                }
            }
            out[y as usize * w + x as usize] = sum;
        }
    }
    out
}

struct Reference {
    loss: f64,
    l1: f64,
    ssim: f64,
    mse: f64,
    /// ∂L/∂x, RGB `[H][W][3]`.
    grad: Vec<f64>,
}

/// The loss of `x` against `y` (both RGB `[H][W][3]`), its parts and its analytic gradient, in f64.
fn reference(x: &[f64], y: &[f64], w: usize, h: usize, ssim_weight: f64) -> Reference {
    let n = (3 * w * h) as f64;
    let mut ssim_sum = 0.0;
    let mut grad = vec![0.0; 3 * w * h];
    for c in 0..3 {
        let xc: Vec<f64> = (0..w * h).map(|p| x[3 * p + c]).collect();
        let yc: Vec<f64> = (0..w * h).map(|p| y[3 * p + c]).collect();
        let product = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(a, b)| a * b).collect::<Vec<f64>>();
        let mx = convolve(&xc, w, h);
        let my = convolve(&yc, w, h);
        let exx = convolve(&product(&xc, &xc), w, h);
        let eyy = convolve(&product(&yc, &yc), w, h);
        let exy = convolve(&product(&xc, &yc), w, h);
        let (mut d_mean, mut d_xx, mut d_xy) = (vec![0.0; w * h], vec![0.0; w * h], vec![0.0; w * h]);
        for p in 0..w * h {
            let (a, b) = (mx[p], my[p]);
            let n1 = 2.0 * a * b + SSIM_C1;
            let n2 = 2.0 * (exy[p] - a * b) + SSIM_C2;
            let d1 = a * a + b * b + SSIM_C1;
            let d2 = (exx[p] - a * a) + (eyy[p] - b * b) + SSIM_C2;
            let s = n1 * n2 / (d1 * d2);
            ssim_sum += s;
            d_mean[p] = (2.0 * b * (n2 - n1) - 2.0 * a * s * (d2 - d1)) / (d1 * d2);
            d_xx[p] = -s / d2;
            d_xy[p] = 2.0 * n1 / (d1 * d2);
        }
        let (g_mean, g_xx, g_xy) = (
            convolve(&d_mean, w, h),
            convolve(&d_xx, w, h),
            convolve(&d_xy, w, h),
        );
        for p in 0..w * h {
            let d_ssim = (g_mean[p] + 2.0 * xc[p] * g_xx[p] + yc[p] * g_xy[p]) / n;
            let diff = xc[p] - yc[p];
            let sign = if diff > 0.0 {
                1.0
            } else if diff < 0.0 {
                -1.0
            } else {
                0.0
            };
            grad[3 * p + c] = (1.0 - ssim_weight) * sign / n - ssim_weight * d_ssim;
        }
    }
    let l1 = x.iter().zip(y).map(|(a, b)| (a - b).abs()).sum::<f64>() / n;
    let mse = x.iter().zip(y).map(|(a, b)| (a - b) * (a - b)).sum::<f64>() / n;
    let ssim = ssim_sum / n;
    Reference {
        loss: (1.0 - ssim_weight) * l1 + ssim_weight * (1.0 - ssim),
        l1,
        ssim,
        mse,
        grad,
    }
}

/// A rendered-like RGB image: a smooth pattern plus noise, and a target close to it (both in [0, 1]).
fn image_pair(w: usize, h: usize, noise: f64, seed: u64) -> (Vec<f64>, Vec<f64>) {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut x = Vec::with_capacity(3 * w * h);
    let mut y = Vec::with_capacity(3 * w * h);
    for p in 0..w * h {
        let (px, py) = ((p % w) as f64, (p / w) as f64);
        for c in 0..3 {
            let smooth = 0.5 + 0.4 * ((px * 0.3 + c as f64).sin() * (py * 0.2).cos());
            let a: f64 = smooth + noise * rng.random_range(-1.0..1.0);
            let b: f64 = smooth + noise * rng.random_range(-1.0..1.0);
            x.push(a.clamp(0.0, 1.0));
            y.push(b.clamp(0.0, 1.0));
        }
    }
    (x, y)
}

struct GpuResult {
    stats: LossStats,
    /// ∂L/∂RGBA, `[H][W][4]`.
    grad: Vec<f32>,
}

const DEVICES: [LossDevice; 2] = [LossDevice::Shader, LossDevice::Host];

fn gpu_loss(
    (x, y): (&[f64], &[f64]),
    mask: Option<&PixelMask>,
    (w, h): (usize, usize),
    ssim_weight: f32,
    device: LossDevice,
) -> GpuResult {
    let ctx = context();
    // Alpha lanes hold junk: the loss must ignore them.
    let rgba: Vec<f32> = x
        .chunks(3)
        .flat_map(|p| [p[0] as f32, p[1] as f32, p[2] as f32, 0.37])
        .collect();
    let target: Vec<f32> = y.iter().map(|&v| v as f32).collect();
    let rendered = ctx.storage_from("rendered", &rgba);
    let v_rendered = ctx.storage_from("v_rendered", &vec![f32::NAN; 4 * w * h]);
    let loss_out = ctx.storage_zeroed("loss", 16);
    let mut loss = TrainingLoss::on(ctx, w as u32, h as u32, device).unwrap();
    assert_eq!(loss.device(), device);
    loss.ssim_weight = ssim_weight;
    loss.evaluate(ctx, &rendered, &target, mask, &v_rendered, &loss_out)
        .unwrap();
    let stats = LossStats::from_values(&ctx.read_buffer::<f32>(&loss_out, 4)).unwrap();
    GpuResult {
        stats,
        grad: ctx.read_buffer(&v_rendered, 4 * w * h),
    }
}

/// Largest device-vs-reference gradient difference relative to the largest reference gradient.
fn compare(w: usize, h: usize, noise: f64, ssim_weight: f64, seed: u64, device: LossDevice) -> (f64, f64) {
    let (x, y) = image_pair(w, h, noise, seed);
    let cpu = reference(&x, &y, w, h, ssim_weight);
    let gpu = gpu_loss((&x, &y), None, (w, h), ssim_weight as f32, device);
    let what = format!("{device:?}: {w}×{h}, noise {noise}, λ {ssim_weight}");
    let rel = |a: f32, b: f64| (f64::from(a) - b).abs() / b.abs().max(1e-3);
    let loss_error = rel(gpu.stats.loss, cpu.loss);
    assert!(
        loss_error < 1e-5,
        "{what}: loss GPU {} vs CPU {} (rel {loss_error:e})",
        gpu.stats.loss,
        cpu.loss
    );
    assert!(
        rel(gpu.stats.l1, cpu.l1) < 1e-5,
        "{what}: L1 {} vs {}",
        gpu.stats.l1,
        cpu.l1
    );
    assert!(
        rel(gpu.stats.ssim, cpu.ssim) < 1e-5,
        "{what}: SSIM {} vs {}",
        gpu.stats.ssim,
        cpu.ssim
    );
    assert!(
        rel(gpu.stats.mse, cpu.mse) < 1e-5,
        "{what}: MSE {} vs {}",
        gpu.stats.mse,
        cpu.mse
    );
    let scale = cpu.grad.iter().fold(0.0f64, |m, g| m.max(g.abs()));
    let mut grad_error = 0.0f64;
    for p in 0..w * h {
        assert_eq!(gpu.grad[4 * p + 3], 0.0, "{what}: alpha gradient of pixel {p}");
        for c in 0..3 {
            let (g, r) = (f64::from(gpu.grad[4 * p + c]), cpu.grad[3 * p + c]);
            assert!(g.is_finite(), "{what}: gradient of pixel {p} channel {c} is {g}");
            grad_error = grad_error.max((g - r).abs() / scale);
        }
    }
    assert!(
        grad_error < 1e-5,
        "{what}: gradient differs by {grad_error:e} of its largest value {scale:e}"
    );
    (loss_error, grad_error)
}

#[test]
fn loss_and_gradient_match_the_cpu_reference_on_both_devices() {
    for device in DEVICES {
        let mut worst = (0.0f64, 0.0f64);
        // Smaller than the window, non-square, odd sizes, a workgroup-crossing size, and near convergence.
        for (w, h, noise, lambda, seed) in [
            (1, 1, 0.2, 0.2, 1),
            (3, 2, 0.2, 0.2, 2),
            (37, 23, 0.2, 0.2, 3),
            (64, 48, 0.01, 0.2, 4),
            (101, 67, 0.3, 0.5, 5),
            (160, 120, 0.05, 0.2, 6),
        ] {
            let (l, g) = compare(w, h, noise, lambda, seed, device);
            worst = (worst.0.max(l), worst.1.max(g));
        }
        println!(
            "{device:?}: largest relative errors: loss {:e}, gradient {:e} (of its max)",
            worst.0, worst.1
        );
    }
}

/// A loss buffer of one f32 receives the loss alone, on both devices.
#[test]
fn a_one_value_loss_buffer_receives_the_loss() {
    let ctx = context();
    let (w, h) = (20, 14);
    let (x, y) = image_pair(w, h, 0.2, 31);
    let expected = reference(&x, &y, w, h, 0.2).loss;
    let rgba: Vec<f32> = x
        .chunks(3)
        .flat_map(|p| [p[0] as f32, p[1] as f32, p[2] as f32, 1.0])
        .collect();
    let target: Vec<f32> = y.iter().map(|&v| v as f32).collect();
    for device in DEVICES {
        let rendered = ctx.storage_from("rendered", &rgba);
        let v = ctx.storage_zeroed("v", (16 * w * h) as u64);
        let out = ctx.storage_zeroed("out", 4);
        let loss = TrainingLoss::on(ctx, w as u32, h as u32, device).unwrap();
        loss.evaluate(ctx, &rendered, &target, None, &v, &out).unwrap();
        let value = ctx.read_buffer::<f32>(&out, 1)[0];
        assert!(
            (f64::from(value) - expected).abs() < 1e-5 * expected,
            "{device:?}: loss {value} vs {expected}"
        );
    }
}

#[test]
fn identical_images_give_zero_loss_and_gradient() {
    let (w, h) = (40, 30);
    let (x, _) = image_pair(w, h, 0.1, 9);
    for device in DEVICES {
        let gpu = gpu_loss((&x, &x), None, (w, h), 0.2, device);
        assert!(gpu.stats.loss.abs() < 1e-6, "{device:?}: loss {}", gpu.stats.loss);
        assert!((gpu.stats.ssim - 1.0).abs() < 1e-6 && gpu.stats.l1 == 0.0 && gpu.stats.mse == 0.0);
        assert!(gpu.stats.psnr().is_infinite());
        let largest = gpu.grad.iter().fold(0.0f32, |m, g| m.max(g.abs()));
        // A real mismatch has gradients of order 1/N = 2.8e-4 here.
        assert!(largest < 1e-8, "{device:?}: largest gradient {largest}");
    }
}

/// The analytic reference gradient against central differences of the reference loss, every lane.
#[test]
fn reference_gradient_matches_finite_differences() {
    for (w, h, lambda, seed) in [(12, 9, 0.2, 21), (7, 13, 1.0, 22), (5, 4, 0.0, 23)] {
        let (mut x, y) = image_pair(w, h, 0.2, seed);
        // Keep every |x − y| well away from the kink of L1.
        for (a, b) in x.iter_mut().zip(&y) {
            if (*a - b).abs() < 1e-3 {
                *a = b + 2e-3;
            }
        }
        let analytic = reference(&x, &y, w, h, lambda).grad;
        let eps = 1e-6;
        for i in 0..x.len() {
            let mut plus = x.clone();
            plus[i] += eps;
            let mut minus = x.clone();
            minus[i] -= eps;
            let numeric = (reference(&plus, &y, w, h, lambda).loss
                - reference(&minus, &y, w, h, lambda).loss)
                / (2.0 * eps);
            let error = (numeric - analytic[i]).abs();
            assert!(
                error < 1e-8 + 1e-5 * analytic[i].abs(),
                "{w}×{h} λ {lambda}: lane {i}: numeric {numeric:e} vs analytic {:e}",
                analytic[i]
            );
        }
    }
}

/// With a mask the loss is the loss of both images zeroed where the mask does not count the pixel
/// (nerfstudio's splatfacto), and such a pixel has no gradient: on both devices, against the reference
/// run on the zeroed images.
#[test]
fn a_masked_loss_is_the_loss_of_the_masked_images() {
    for device in DEVICES {
        // 37 × 23 crosses the 32-bit words mid-row; the mask has a hole, a stripe and scattered pixels.
        let (w, h) = (37, 23);
        let mask = PixelMask::from_fn(w as u32, h as u32, |x, y| {
            let hole = (8..20).contains(&x) && (5..14).contains(&y);
            !(hole || x == 30 || (x * 7 + y * 3) % 11 == 0)
        });
        let (x, y) = image_pair(w, h, 0.2, 9);
        let zeroed = |v: &[f64]| -> Vec<f64> {
            (0..3 * w * h)
                .map(|i| {
                    let p = i / 3;
                    if mask.counts((p % w) as u32, (p / w) as u32) {
                        v[i]
                    } else {
                        0.0
                    }
                })
                .collect()
        };
        let cpu = reference(&zeroed(&x), &zeroed(&y), w, h, 0.2);
        let gpu = gpu_loss((&x, &y), Some(&mask), (w, h), 0.2, device);
        let rel = |a: f32, b: f64| (f64::from(a) - b).abs() / b.abs().max(1e-3);
        assert!(
            rel(gpu.stats.loss, cpu.loss) < 1e-5 && rel(gpu.stats.mse, cpu.mse) < 1e-5,
            "{device:?}: loss {:?} against {} (MSE {})",
            gpu.stats,
            cpu.loss,
            cpu.mse
        );
        let scale = cpu.grad.iter().fold(0.0f64, |m, g| m.max(g.abs()));
        for p in 0..w * h {
            let counted = mask.counts((p % w) as u32, (p / w) as u32);
            for c in 0..3 {
                let (g, r) = (f64::from(gpu.grad[4 * p + c]), cpu.grad[3 * p + c]);
                if counted {
                    assert!(
                        (g - r).abs() < 1e-5 * scale,
                        "{device:?}: pixel {p} channel {c}: {g} against {r}"
                    );
                } else {
                    assert_eq!(g, 0.0, "{device:?}: masked pixel {p} channel {c} has a gradient");
                }
            }
        }
        // The mask must change something: unmasked, the loss differs.
        let unmasked = gpu_loss((&x, &y), None, (w, h), 0.2, device);
        assert!((unmasked.stats.loss - gpu.stats.loss).abs() > 1e-3 * unmasked.stats.loss);
    }
}

#[test]
fn loss_rejects_bad_buffers() {
    let ctx = context();
    for device in DEVICES {
        assert!(TrainingLoss::on(ctx, 0, 10, device).is_err());
        let loss = TrainingLoss::on(ctx, 8, 8, device).unwrap();
        let rgba = ctx.storage_zeroed("rgba", 8 * 8 * 16);
        let rgb = vec![0.5f32; 8 * 8 * 3];
        let short = ctx.storage_zeroed("short", 8 * 8 * 12);
        let v = ctx.storage_zeroed("v", 8 * 8 * 16);
        let out = ctx.storage_zeroed("out", 4);
        assert!(loss.evaluate(ctx, &short, &rgb, None, &v, &out).is_err());
        assert!(loss.evaluate(ctx, &rgba, &rgb[1..], None, &v, &out).is_err());
        assert!(loss.evaluate(ctx, &rgba, &rgb, None, &short, &out).is_err());
        assert!(loss.evaluate(ctx, &rgba, &rgb, None, &rgba, &out).is_err());
        assert!(loss.evaluate(ctx, &rgba, &rgb, None, &v, &out).is_ok());
        let wrong_size = PixelMask::from_fn(8, 7, |_, _| true);
        assert!(
            loss.evaluate(ctx, &rgba, &rgb, Some(&wrong_size), &v, &out)
                .is_err()
        );
    }
}

/// Timing figures, not a check: `cargo test --release --test loss -- --ignored --nocapture`.
#[test]
#[ignore = "benchmark; prints milliseconds per loss evaluation"]
fn bench_loss() {
    let ctx = context();
    println!("adapter: {}", ctx.describe());
    for size in [200u32, 400, 800] {
        let pixels = (size * size) as usize;
        let (x, y) = image_pair(size as usize, size as usize, 0.1, 1);
        let rgba: Vec<f32> = x
            .chunks(3)
            .flat_map(|p| [p[0] as f32, p[1] as f32, p[2] as f32, 1.0])
            .collect();
        let target: Vec<f32> = y.iter().map(|&v| v as f32).collect();
        let rendered = ctx.storage_from("rendered", &rgba);
        let v_rendered = ctx.storage_zeroed("v_rendered", pixels as u64 * 16);
        let loss_out = ctx.storage_zeroed("loss", 4);
        for device in DEVICES {
            let loss = TrainingLoss::on(ctx, size, size, device).unwrap();
            let mut times = Vec::new();
            for _ in 0..7 {
                let start = std::time::Instant::now();
                loss.evaluate(ctx, &rendered, &target, None, &v_rendered, &loss_out)
                    .unwrap();
                ctx.wait();
                times.push(start.elapsed().as_secs_f64());
            }
            times.sort_by(f64::total_cmp);
            println!(
                "loss + gradient {size}×{size} on {device:?}: {:7.2} ms (median of 7)",
                times[3] * 1e3
            );
        }
    }
}
