//! PSNR and SSIM in the 3DGS convention (graphdeco `utils/image_utils.py::psnr`,
//! `utils/loss_utils.py::ssim`), computed in f64 on RGB images in [0, 1].
//!
//! SSIM: 11×11 Gaussian window (σ 1.5, normalised), per-channel cross-correlation with zero padding 5
//! ("same" size), C1 = 0.01², C2 = 0.03², mean of the map over every channel and pixel (no cropping).
//! PSNR: `−10·log10(MSE)` over every channel and pixel (data range 1).

use image::Rgb32FImage;
use rayon::prelude::*;

/// The SSIM window: 11 taps (radius 5), Gaussian of σ 1.5; the constants C1 and C2 for data range 1.
/// The training loss uses the same ([`crate::train::loss`]).
pub const SSIM_WINDOW_RADIUS: usize = 5;
pub const SSIM_WINDOW: usize = 2 * SSIM_WINDOW_RADIUS + 1;
pub const SSIM_SIGMA: f64 = 1.5;
pub const SSIM_C1: f64 = 0.01 * 0.01;
pub const SSIM_C2: f64 = 0.03 * 0.03;

fn assert_same_size(a: &Rgb32FImage, b: &Rgb32FImage) {
    assert_eq!(
        a.dimensions(),
        b.dimensions(),
        "metrics need images of the same size ({:?} vs {:?})",
        a.dimensions(),
        b.dimensions()
    );
}

/// Mean squared error over all channels and pixels.
pub fn mse(a: &Rgb32FImage, b: &Rgb32FImage) -> f64 {
    assert_same_size(a, b);
    let sum: f64 = a
        .as_raw()
        .par_iter()
        .zip(b.as_raw().par_iter())
        .map(|(&x, &y)| (x as f64 - y as f64).powi(2))
        .sum();
    sum / a.as_raw().len().max(1) as f64
}

/// PSNR in dB for data range 1; infinite for identical images. Panics when the sizes differ.
pub fn psnr(a: &Rgb32FImage, b: &Rgb32FImage) -> f64 {
    -10.0 * mse(a, b).log10()
}

/// The normalised 1-D SSIM window (taps −5..=5): `exp(−k²/(2σ²)) / Σ`, as graphdeco's `gaussian()`.
pub fn ssim_window() -> [f64; SSIM_WINDOW] {
    let g: [f64; SSIM_WINDOW] = std::array::from_fn(|i| {
        let k = i as f64 - SSIM_WINDOW_RADIUS as f64;
        (-(k * k) / (2.0 * SSIM_SIGMA * SSIM_SIGMA)).exp()
    });
    let sum: f64 = g.iter().sum();
    g.map(|v| v / sum)
}

/// Separable zero-padded "same" filtering of a `w`×`h` plane.
fn filter_same(plane: &[f64], w: usize, h: usize, g: &[f64; SSIM_WINDOW]) -> Vec<f64> {
    let r = SSIM_WINDOW_RADIUS as isize;
    let mut horizontal = vec![0.0; w * h];
    horizontal.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        let src = &plane[y * w..(y + 1) * w];
        for (x, out) in row.iter_mut().enumerate() {
            let mut acc = 0.0;
            for (k, &gk) in g.iter().enumerate() {
                let xx = x as isize + k as isize - r;
                if xx >= 0 && (xx as usize) < w {
                    acc += gk * src[xx as usize];
                }
            }
            *out = acc;
        }
    });
    let mut out = vec![0.0; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        for (k, &gk) in g.iter().enumerate() {
            let yy = y as isize + k as isize - r;
            if yy >= 0 && (yy as usize) < h {
                let src = &horizontal[yy as usize * w..(yy as usize + 1) * w];
                for (o, &s) in row.iter_mut().zip(src) {
                    *o += gk * s;
                }
            }
        }
    });
    out
}

/// The SSIM map, `[channel][y·w + x]` (3 planes of `w·h`). Panics when the sizes differ.
pub fn ssim_map(a: &Rgb32FImage, b: &Rgb32FImage) -> [Vec<f64>; 3] {
    assert_same_size(a, b);
    let (w, h) = (a.width() as usize, a.height() as usize);
    let g = ssim_window();
    std::array::from_fn(|c| {
        let x: Vec<f64> = a.as_raw().iter().skip(c).step_by(3).map(|&v| v as f64).collect();
        let y: Vec<f64> = b.as_raw().iter().skip(c).step_by(3).map(|&v| v as f64).collect();
        let xx: Vec<f64> = x.iter().map(|v| v * v).collect();
        let yy: Vec<f64> = y.iter().map(|v| v * v).collect();
        let xy: Vec<f64> = x.iter().zip(&y).map(|(p, q)| p * q).collect();
        let [mu1, mu2, e11, e22, e12] = [&x, &y, &xx, &yy, &xy].map(|p| filter_same(p, w, h, &g));
        (0..w * h)
            .map(|i| {
                let (m1, m2) = (mu1[i], mu2[i]);
                let s11 = e11[i] - m1 * m1;
                let s22 = e22[i] - m2 * m2;
                let s12 = e12[i] - m1 * m2;
                ((2.0 * m1 * m2 + SSIM_C1) * (2.0 * s12 + SSIM_C2))
                    / ((m1 * m1 + m2 * m2 + SSIM_C1) * (s11 + s22 + SSIM_C2))
            })
            .collect()
    })
}

/// SSIM, the mean of [`ssim_map`] over every channel and pixel. Panics when the sizes differ.
pub fn ssim(a: &Rgb32FImage, b: &Rgb32FImage) -> f64 {
    let map = ssim_map(a, b);
    let n: usize = map.iter().map(|p| p.len()).sum();
    map.iter().flatten().sum::<f64>() / n.max(1) as f64
}
