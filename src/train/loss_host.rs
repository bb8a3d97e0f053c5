//! The training loss of `loss.wgsl` in plain Rust, for CPU adapters. lavapipe runs each storage-buffer
//! access of a shader one SIMD lane at a time, so the five memory-bound loss passes cost about 600 ns
//! per pixel there; the same passes as contiguous, vectorised Rust loops over rows cost a small fraction
//! of that on the same cores. Same maths, same f32 conditioning, same outputs as the shader.
//!
//! Layout: every intermediate plane is `[H][W][K]` with the K per-pixel values interleaved (15 statistics:
//! x, y, x², y², (x − y)² for each of 3 channels; then 9 partials: A, E, C per channel), so both the
//! horizontal blur (taps K floats apart) and the vertical blur (taps one row apart) are multiply-adds over
//! contiguous runs. Rows are shared out with rayon.

use std::sync::Mutex;

use rayon::prelude::*;

use super::loss::LossStats;
use crate::metrics::image::{SSIM_C1, SSIM_C2, SSIM_WINDOW_RADIUS, ssim_window};
use crate::scene::PixelMask;

const TAPS: usize = 2 * SSIM_WINDOW_RADIUS + 1;
/// Values per pixel of the statistics planes and of the partials planes.
const STATS: usize = 15;
const PARTIALS: usize = 9;

/// Scratch planes for one image size, kept between calls (a step would otherwise fault in ~60 MB).
pub struct HostLoss {
    width: usize,
    height: usize,
    scratch: Mutex<Scratch>,
}

#[derive(Default)]
struct Scratch {
    /// Row-blurred statistics `[H][W][15]`.
    stats: Vec<f32>,
    /// The partials A, E, C `[H][W][9]`, then their row blurs.
    partials: Vec<f32>,
    blurred_partials: Vec<f32>,
}

impl HostLoss {
    pub fn new(width: u32, height: u32) -> HostLoss {
        HostLoss {
            width: width as usize,
            height: height as usize,
            scratch: Mutex::new(Scratch::default()),
        }
    }

    /// The loss of `rendered` (RGBA `[H][W][4]`, alpha ignored) against `target` (RGB `[H][W][3]`) with
    /// D-SSIM weight `ssim_weight`, both zero where `mask` does not count the pixel; writes
    /// `∂L/∂rendered` (RGBA, alpha 0) into `grad`.
    pub fn evaluate(
        &self,
        rendered: &[f32],
        target: &[f32],
        mask: Option<&PixelMask>,
        ssim_weight: f32,
        grad: &mut [f32],
    ) -> LossStats {
        let (w, h) = (self.width, self.height);
        assert_eq!(rendered.len(), 4 * w * h, "rendered image size");
        assert_eq!(target.len(), 3 * w * h, "target image size");
        assert_eq!(grad.len(), 4 * w * h, "gradient image size");
        let window = ssim_window().map(|v| v as f32);
        let inv_count = (1.0 / (3.0 * (w * h) as f64)) as f32;
        let mut guard = self.scratch.lock().unwrap_or_else(|e| e.into_inner());
        let scratch = &mut *guard;
        scratch.stats.resize(STATS * w * h, 0.0);
        scratch.partials.resize(PARTIALS * w * h, 0.0);
        scratch.blurred_partials.resize(PARTIALS * w * h, 0.0);

        // 1. Row blur of the statistics.
        scratch
            .stats
            .par_chunks_mut(STATS * w)
            .enumerate()
            .for_each_init(Vec::new, |padded, (row, out)| {
                padded.clear();
                padded.resize(STATS * (w + TAPS - 1), 0.0);
                for i in 0..w {
                    let p = row * w + i;
                    let v = &mut padded[STATS * (i + SSIM_WINDOW_RADIUS)..][..STATS];
                    let m = weight(mask, p);
                    for c in 0..3 {
                        let (x, y) = (m * rendered[4 * p + c], m * target[3 * p + c]);
                        let d = x - y;
                        v[5 * c..5 * c + 5].copy_from_slice(&[x, y, x * x, y * y, d * d]);
                    }
                }
                blur_row(padded, out, STATS, &window);
            });

        // 2. Column blur, then the SSIM map and its partials; returns Σ(1 − s) per row.
        let dssim_sum: f64 = scratch
            .partials
            .par_chunks_mut(PARTIALS * w)
            .enumerate()
            .map_init(Vec::new, |blurred, (row, out)| {
                blur_column(&scratch.stats, blurred, row, w, h, STATS, &window);
                let mut sum = 0.0f64;
                for i in 0..w {
                    let s = &blurred[STATS * i..][..STATS];
                    for c in 0..3 {
                        let [mx, my, exx, eyy, edd] =
                            [s[5 * c], s[5 * c + 1], s[5 * c + 2], s[5 * c + 3], s[5 * c + 4]];
                        let terms = ssim_terms(mx, my, exx, eyy, edd);
                        out[PARTIALS * i + 3 * c..][..3].copy_from_slice(&terms[..3]);
                        sum += f64::from(terms[3]);
                    }
                }
                sum
            })
            .sum();

        // 3. Row blur of the partials (the window's adjoint is itself).
        scratch
            .blurred_partials
            .par_chunks_mut(PARTIALS * w)
            .enumerate()
            .for_each_init(Vec::new, |padded, (row, out)| {
                padded.clear();
                padded.resize(PARTIALS * (w + TAPS - 1), 0.0);
                padded[PARTIALS * SSIM_WINDOW_RADIUS..][..PARTIALS * w]
                    .copy_from_slice(&scratch.partials[PARTIALS * w * row..][..PARTIALS * w]);
                blur_row(padded, out, PARTIALS, &window);
            });

        // 4. Column blur and the gradient; returns (Σ|x − y|, Σ(x − y)²) per row.
        let (l1_sum, squared_sum) = grad
            .par_chunks_mut(4 * w)
            .enumerate()
            .map_init(Vec::new, |blurred, (row, out)| {
                blur_column(&scratch.blurred_partials, blurred, row, w, h, PARTIALS, &window);
                let (mut l1, mut squared) = (0.0f64, 0.0f64);
                for i in 0..w {
                    let p = row * w + i;
                    let m = weight(mask, p);
                    for c in 0..3 {
                        let (x, y) = (m * rendered[4 * p + c], m * target[3 * p + c]);
                        let diff = x - y;
                        let b = &blurred[PARTIALS * i + 3 * c..][..3];
                        let d_ssim = b[0] + x * b[1] - diff * b[2];
                        out[4 * i + c] =
                            m * ((1.0 - ssim_weight) * sign(diff) - ssim_weight * d_ssim) * inv_count;
                        l1 += f64::from(diff.abs());
                        squared += f64::from(diff * diff);
                    }
                    out[4 * i + 3] = 0.0;
                }
                (l1, squared)
            })
            .reduce(|| (0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1));

        let count = 3.0 * (w * h) as f64;
        let (l1, dssim) = ((l1_sum / count) as f32, (dssim_sum / count) as f32);
        LossStats {
            loss: (1.0 - ssim_weight) * l1 + ssim_weight * dssim,
            l1,
            ssim: 1.0 - dssim,
            mse: (squared_sum / count) as f32,
        }
    }
}

/// 1 where `mask` counts pixel `p` (or there is no mask), else 0.
fn weight(mask: Option<&PixelMask>, p: usize) -> f32 {
    if mask.is_none_or(|m| m.counts_pixel(p)) {
        1.0
    } else {
        0.0
    }
}

/// WGSL's `sign`: 0 at 0 (PyTorch's L1 gradient).
fn sign(v: f32) -> f32 {
    if v > 0.0 {
        1.0
    } else if v < 0.0 {
        -1.0
    } else {
        0.0
    }
}

/// `out[i·K + m] = Σ_k window[k]·padded[(i + k)·K + m]`: `padded` holds the row with `RADIUS` zero pixels
/// on each side.
fn blur_row(padded: &[f32], out: &mut [f32], k_values: usize, window: &[f32; TAPS]) {
    out.fill(0.0);
    for (k, &weight) in window.iter().enumerate() {
        let shifted = &padded[k * k_values..][..out.len()];
        for (o, &v) in out.iter_mut().zip(shifted) {
            *o += weight * v;
        }
    }
}

/// Row `row` of the column blur of `plane` (`[H][W][K]`, zero outside) into `out` (`W·K` values).
fn blur_column(
    plane: &[f32],
    out: &mut Vec<f32>,
    row: usize,
    w: usize,
    h: usize,
    k_values: usize,
    window: &[f32; TAPS],
) {
    let len = k_values * w;
    out.clear();
    out.resize(len, 0.0);
    for (k, &weight) in window.iter().enumerate() {
        let Some(source) = (row + k).checked_sub(SSIM_WINDOW_RADIUS).filter(|&r| r < h) else {
            continue;
        };
        for (o, &v) in out.iter_mut().zip(&plane[source * len..][..len]) {
            *o += weight * v;
        }
    }
}

/// From the blurred statistics of one pixel and channel: `[A, E, C, 1 − s]`, in the conditioned form of
/// `ssim_terms` in `shaders/train/loss.wgsl` (through δ1 = (μx − μy)² and δ2 = σ²(x − y), no large cancellations).
fn ssim_terms(mx: f32, my: f32, exx: f32, eyy: f32, edd: f32) -> [f32; 4] {
    let (c1, c2) = (SSIM_C1 as f32, SSIM_C2 as f32);
    let mean_diff = mx - my;
    let delta1 = mean_diff * mean_diff;
    let delta2 = (edd - delta1).max(0.0);
    let d1 = mx * mx + my * my + c1;
    let d2 = (exx - mx * mx + eyy - my * my).max(0.0) + c2;
    let n1 = d1 - delta1;
    let inv_d = 1.0 / (d1 * d2);
    let one_minus_s = (delta1 * d2 + delta2 * n1) * inv_d;
    let a = 2.0 * ((d2 - d1) * (-mean_diff + mx * one_minus_s) + my * (delta1 - delta2)) * inv_d;
    let c = 2.0 * n1 * inv_d;
    let e = c * delta2 / d2;
    [a, e, c, one_minus_s]
}
