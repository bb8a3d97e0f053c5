//! SIFT keypoints and descriptors (Lowe 2004), with COLMAP's defaults: the image doubled first (first
//! octave −1), 3 scales per octave, peak threshold 0.02/3 on the difference of Gaussians of an image in
//! [0, 1], edge threshold 10, at most 2 orientations per keypoint, the largest scales kept, and RootSIFT
//! descriptors (L1-normalised, square-rooted) stored as bytes. Binary ORB descriptors stop matching
//! beyond about 30° of viewpoint change; SIFT's gradient histograms carry on further, which is what
//! wide-baseline sets need.

use image::{DynamicImage, GrayImage};
use rayon::prelude::*;

use super::orb::{Descriptors, Features, Keypoint, composite_on_white};

/// Extraction settings.
#[derive(Clone, Debug)]
pub struct SiftParams {
    /// Keep at most this many keypoints (those of largest scale), as COLMAP's `max_num_features`.
    pub max_features: usize,
    /// −1 doubles the image before the first octave; 0 starts at full resolution.
    pub first_octave: i32,
    /// Scales per octave.
    pub octave_resolution: usize,
    /// Smallest |DoG| of a kept extremum, for images in [0, 1].
    pub peak_threshold: f32,
    /// Largest ratio of the principal curvatures of a kept extremum.
    pub edge_threshold: f32,
    /// Orientations per keypoint (peaks within 80 % of the histogram's highest).
    pub max_orientations: usize,
    /// Longest side worked at: larger images are shrunk first, keypoints given in the original's pixels
    /// (0: the full resolution; see [`crate::features::DEFAULT_MAX_IMAGE_SIZE`]).
    pub max_image_size: u32,
}

impl Default for SiftParams {
    fn default() -> SiftParams {
        SiftParams {
            max_features: 2000,
            first_octave: -1,
            octave_resolution: 3,
            peak_threshold: 0.02 / 3.0,
            edge_threshold: 10.0,
            max_orientations: 2,
            max_image_size: crate::features::DEFAULT_MAX_IMAGE_SIZE,
        }
    }
}

/// A keypoint in original-image pixels, COLMAP convention (the centre of pixel (0, 0) at (0.5, 0.5)).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SiftKeypoint {
    pub x: f32,
    pub y: f32,
    /// σ of the keypoint's Gaussian in original-image pixels.
    pub scale: f32,
    /// Orientation in radians, image axes (x right, y down).
    pub orientation: f32,
}

/// 128 bytes: 4×4 spatial cells × 8 orientation bins, RootSIFT, scaled by 512 and clamped as COLMAP does.
pub type SiftDescriptor = [u8; 128];

/// σ of the first scale of each octave.
const SIGMA0: f32 = 1.6;
/// Blur already in the input image (in its own pixels).
const INPUT_SIGMA: f32 = 0.5;
/// Pixels left out at an octave's border when looking for extrema.
const BORDER: usize = 5;
const ORIENTATION_BINS: usize = 36;
const CELLS: usize = 4;
const CELL_BINS: usize = 8;

/// A single-channel f32 image, row-major.
#[derive(Clone)]
struct Plane {
    width: usize,
    height: usize,
    data: Vec<f32>,
}

impl Plane {
    fn at(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x]
    }

    /// Doubles the size by bilinear interpolation (pixel centres at (i + 0.5)/2 of the source).
    fn upsampled(&self) -> Plane {
        let (w, h) = (2 * self.width, 2 * self.height);
        let mut data = vec![0.0; w * h];
        data.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            let sy = ((y as f32 + 0.5) / 2.0 - 0.5).clamp(0.0, (self.height - 1) as f32);
            let (y0, fy) = (sy.floor() as usize, sy.fract());
            let y1 = (y0 + 1).min(self.height - 1);
            for (x, out) in row.iter_mut().enumerate() {
                let sx = ((x as f32 + 0.5) / 2.0 - 0.5).clamp(0.0, (self.width - 1) as f32);
                let (x0, fx) = (sx.floor() as usize, sx.fract());
                let x1 = (x0 + 1).min(self.width - 1);
                let top = self.at(x0, y0) * (1.0 - fx) + self.at(x1, y0) * fx;
                let bottom = self.at(x0, y1) * (1.0 - fx) + self.at(x1, y1) * fx;
                *out = top * (1.0 - fy) + bottom * fy;
            }
        });
        Plane {
            width: w,
            height: h,
            data,
        }
    }

    /// Every second pixel in both directions.
    fn decimated(&self) -> Plane {
        let (w, h) = (self.width.div_ceil(2), self.height.div_ceil(2));
        let data = (0..h)
            .flat_map(|y| (0..w).map(move |x| (x, y)))
            .map(|(x, y)| self.at(2 * x, 2 * y))
            .collect();
        Plane {
            width: w,
            height: h,
            data,
        }
    }

    /// Separable Gaussian blur of σ `sigma` (radius ⌈4σ⌉), edges clamped.
    fn blurred(&self, sigma: f32) -> Plane {
        let radius = (4.0 * sigma).ceil().max(1.0) as usize;
        let mut kernel: Vec<f32> = (0..=2 * radius)
            .map(|i| {
                let d = i as f32 - radius as f32;
                (-d * d / (2.0 * sigma * sigma)).exp()
            })
            .collect();
        let sum: f32 = kernel.iter().sum();
        kernel.iter_mut().for_each(|k| *k /= sum);
        let (w, h) = (self.width, self.height);
        let mut rows = vec![0.0; w * h];
        rows.par_chunks_mut(w).enumerate().for_each(|(y, out)| {
            // The row with its edge pixels repeated `radius` times each side, so the taps run over
            // contiguous slices (which vectorise).
            let src = &self.data[y * w..(y + 1) * w];
            let mut padded = Vec::with_capacity(w + 2 * radius);
            padded.extend(std::iter::repeat_n(src[0], radius));
            padded.extend_from_slice(src);
            padded.extend(std::iter::repeat_n(src[w - 1], radius));
            for (k, &weight) in kernel.iter().enumerate() {
                for (o, &v) in out.iter_mut().zip(&padded[k..k + w]) {
                    *o += weight * v;
                }
            }
        });
        let mut data = vec![0.0; w * h];
        data.par_chunks_mut(w).enumerate().for_each(|(y, out)| {
            for (k, &weight) in kernel.iter().enumerate() {
                let sy = (y + k).saturating_sub(radius).min(h - 1);
                for (o, &v) in out.iter_mut().zip(&rows[sy * w..(sy + 1) * w]) {
                    *o += weight * v;
                }
            }
        });
        Plane {
            width: w,
            height: h,
            data,
        }
    }
}

struct Octave {
    /// Octave index: pixel step `2^index` in original pixels.
    index: i32,
    gaussians: Vec<Plane>,
    dogs: Vec<Plane>,
}

/// SIFT on `image` composited on white, as [`Features`]: each keypoint's `octave` is its octave (0 for
/// the first one at the input resolution, so the doubled image's keypoints share level 0), `angle` its
/// orientation and `response` its scale σ in pixels.
pub fn detect_sift_features(image: &DynamicImage, params: &SiftParams) -> Features {
    if let Some((small, sx, sy)) = crate::features::shrunk_for_features(image, params.max_image_size) {
        return detect_sift_features(&small, params).in_original(image.width(), image.height(), sx, sy);
    }
    let (rgb, gray) = composite_on_white(image);
    let (keypoints, descriptors) = detect_sift(&gray, params);
    let (w, h) = (image.width(), image.height());
    let colors = keypoints
        .iter()
        .map(|k| {
            let px = (k.x.max(0.0).floor() as u32).min(w.saturating_sub(1));
            let py = (k.y.max(0.0).floor() as u32).min(h.saturating_sub(1));
            rgb.get_pixel(px, py).0
        })
        .collect();
    Features {
        width: w,
        height: h,
        keypoints: keypoints
            .iter()
            .map(|k| Keypoint {
                x: k.x,
                y: k.y,
                octave: (k.scale / SIGMA0).log2().floor().clamp(0.0, 255.0) as u8,
                angle: k.orientation,
                response: k.scale,
            })
            .collect(),
        descriptors: Descriptors::Sift(descriptors),
        colors,
    }
}

/// The keypoints and descriptors of a grey image.
pub fn detect_sift(gray: &GrayImage, params: &SiftParams) -> (Vec<SiftKeypoint>, Vec<SiftDescriptor>) {
    let (w, h) = (gray.width() as usize, gray.height() as usize);
    if w < 2 * BORDER + 3 || h < 2 * BORDER + 3 || params.max_features == 0 {
        return (Vec::new(), Vec::new());
    }
    let s = params.octave_resolution.max(1);
    let mut base = Plane {
        width: w,
        height: h,
        data: gray.as_raw().iter().map(|&v| f32::from(v) / 255.0).collect(),
    };
    let mut input_sigma = INPUT_SIGMA;
    if params.first_octave < 0 {
        base = base.upsampled();
        input_sigma *= 2.0;
    }
    let mut current = base.blurred((SIGMA0 * SIGMA0 - input_sigma * input_sigma).max(0.01).sqrt());
    let mut octaves = Vec::new();
    let mut index = params.first_octave.min(0);
    while current.width >= 2 * BORDER + 3 && current.height >= 2 * BORDER + 3 {
        let mut gaussians = vec![current.clone()];
        for i in 1..s + 3 {
            let previous = SIGMA0 * 2f32.powf((i - 1) as f32 / s as f32);
            let next = SIGMA0 * 2f32.powf(i as f32 / s as f32);
            let step = (next * next - previous * previous).sqrt();
            let blurred = gaussians[i - 1].blurred(step);
            gaussians.push(blurred);
        }
        let dogs = gaussians
            .windows(2)
            .map(|pair| Plane {
                width: pair[0].width,
                height: pair[0].height,
                data: pair[1]
                    .data
                    .iter()
                    .zip(&pair[0].data)
                    .map(|(b, a)| b - a)
                    .collect(),
            })
            .collect();
        current = gaussians[s].decimated();
        octaves.push(Octave {
            index,
            gaussians,
            dogs,
        });
        index += 1;
    }

    // Extrema, refined, with the octave they came from.
    let mut found: Vec<(usize, Extremum)> = octaves
        .par_iter()
        .enumerate()
        .flat_map_iter(|(o, octave)| find_extrema(octave, s, params).into_iter().map(move |e| (o, e)))
        .collect();
    // COLMAP keeps the largest scales; ties by position so the order is deterministic.
    found.sort_by(|a, b| {
        b.1.size(b.0, &octaves)
            .total_cmp(&a.1.size(a.0, &octaves))
            .then(a.1.x.total_cmp(&b.1.x))
            .then(a.1.y.total_cmp(&b.1.y))
    });
    let origin = if params.first_octave < 0 { 0.25 } else { 0.5 };
    // Only as many extrema as the kept keypoints need are described (each gives one or two), in
    // chunks, in the order above.
    let mut kept: Vec<(SiftKeypoint, SiftDescriptor)> = Vec::with_capacity(params.max_features);
    for chunk in found.chunks(params.max_features.max(1)) {
        let described: Vec<Vec<(SiftKeypoint, SiftDescriptor)>> = chunk
            .par_iter()
            .map(|(o, e)| {
                let octave = &octaves[*o];
                let step = 2f32.powi(octave.index);
                let sigma = SIGMA0 * 2f32.powf(e.scale / s as f32);
                let image = &octave.gaussians[(e.scale.round() as usize).clamp(0, s + 2)];
                orientations(image, e.x, e.y, sigma, params.max_orientations)
                    .into_iter()
                    .map(|angle| {
                        let keypoint = SiftKeypoint {
                            x: origin + e.x * step,
                            y: origin + e.y * step,
                            scale: sigma * step,
                            orientation: angle,
                        };
                        (keypoint, descriptor(image, e.x, e.y, sigma, angle))
                    })
                    .collect()
            })
            .collect();
        kept.extend(
            described
                .into_iter()
                .flatten()
                .take(params.max_features - kept.len()),
        );
        if kept.len() >= params.max_features {
            break;
        }
    }
    kept.into_iter().unzip()
}

/// A refined scale-space extremum in octave pixels; `scale` is fractional, in steps of the octave.
#[derive(Clone, Copy, Debug)]
struct Extremum {
    x: f32,
    y: f32,
    scale: f32,
}

impl Extremum {
    /// A size comparable across octaves: `2^(octave + scale / S)`, proportional to σ in original pixels.
    fn size(&self, octave: usize, octaves: &[Octave]) -> f32 {
        let s = (octaves[octave].gaussians.len() - 3) as f32;
        2f32.powf(octaves[octave].index as f32 + self.scale / s)
    }
}

fn find_extrema(octave: &Octave, s: usize, params: &SiftParams) -> Vec<Extremum> {
    let dogs = &octave.dogs;
    let (w, h) = (dogs[0].width, dogs[0].height);
    let prefilter = 0.8 * params.peak_threshold;
    (1..=s)
        .flat_map(|layer| (BORDER..h - BORDER).map(move |y| (layer, y)))
        .collect::<Vec<_>>()
        .into_par_iter()
        .flat_map_iter(|(layer, y)| {
            let mut out = Vec::new();
            for x in BORDER..w - BORDER {
                let v = dogs[layer].at(x, y);
                if v.abs() <= prefilter || !is_extremum(dogs, layer, x, y, v) {
                    continue;
                }
                if let Some(e) = refine(dogs, layer, x, y, params) {
                    out.push(e);
                }
            }
            out.into_iter()
        })
        .collect()
}

fn is_extremum(dogs: &[Plane], layer: usize, x: usize, y: usize, v: f32) -> bool {
    let mut is_max = true;
    let mut is_min = true;
    for (l, dog) in dogs.iter().enumerate().take(layer + 2).skip(layer - 1) {
        for yy in y - 1..=y + 1 {
            for xx in x - 1..=x + 1 {
                if l == layer && xx == x && yy == y {
                    continue;
                }
                let u = dog.at(xx, yy);
                is_max &= v > u;
                is_min &= v < u;
            }
        }
        if !is_max && !is_min {
            return false;
        }
    }
    true
}

/// Quadratic refinement (up to 5 moves), then the contrast and edge tests.
fn refine(dogs: &[Plane], layer: usize, x: usize, y: usize, params: &SiftParams) -> Option<Extremum> {
    let (w, h) = (dogs[0].width, dogs[0].height);
    let last_layer = dogs.len() - 2;
    let (mut layer, mut x, mut y) = (layer, x, y);
    for _ in 0..5 {
        let d = |l: usize, xx: usize, yy: usize| dogs[l].at(xx, yy);
        let v = d(layer, x, y);
        let g = [
            0.5 * (d(layer, x + 1, y) - d(layer, x - 1, y)),
            0.5 * (d(layer, x, y + 1) - d(layer, x, y - 1)),
            0.5 * (d(layer + 1, x, y) - d(layer - 1, x, y)),
        ];
        let dxx = d(layer, x + 1, y) + d(layer, x - 1, y) - 2.0 * v;
        let dyy = d(layer, x, y + 1) + d(layer, x, y - 1) - 2.0 * v;
        let dss = d(layer + 1, x, y) + d(layer - 1, x, y) - 2.0 * v;
        let dxy = 0.25
            * (d(layer, x + 1, y + 1) - d(layer, x - 1, y + 1) - d(layer, x + 1, y - 1)
                + d(layer, x - 1, y - 1));
        let dxs = 0.25
            * (d(layer + 1, x + 1, y) - d(layer + 1, x - 1, y) - d(layer - 1, x + 1, y)
                + d(layer - 1, x - 1, y));
        let dys = 0.25
            * (d(layer + 1, x, y + 1) - d(layer + 1, x, y - 1) - d(layer - 1, x, y + 1)
                + d(layer - 1, x, y - 1));
        let hessian = nalgebra::Matrix3::new(dxx, dxy, dxs, dxy, dyy, dys, dxs, dys, dss);
        let offset = -(hessian.lu().solve(&nalgebra::Vector3::new(g[0], g[1], g[2]))?);
        if offset.iter().all(|o| o.abs() < 0.5) {
            let contrast = v + 0.5 * (g[0] * offset.x + g[1] * offset.y + g[2] * offset.z);
            if contrast.abs() < params.peak_threshold {
                return None;
            }
            let (trace, det) = (dxx + dyy, dxx * dyy - dxy * dxy);
            let r = params.edge_threshold;
            if det <= 0.0 || trace * trace * r >= (r + 1.0) * (r + 1.0) * det {
                return None;
            }
            return Some(Extremum {
                x: x as f32 + offset.x,
                y: y as f32 + offset.y,
                scale: layer as f32 + offset.z,
            });
        }
        if offset.iter().any(|o| !o.is_finite() || o.abs() > 100.0) {
            return None;
        }
        let step = |p: usize, o: f32, lo: usize, hi: usize| -> Option<usize> {
            let q = p as i64 + o.round() as i64;
            (q >= lo as i64 && q < hi as i64).then_some(q as usize)
        };
        x = step(x, offset.x, BORDER, w - BORDER)?;
        y = step(y, offset.y, BORDER, h - BORDER)?;
        layer = step(layer, offset.z, 1, last_layer + 1)?;
    }
    None
}

/// Gradient (dx, dy) by central differences; `None` on the border.
fn gradient(image: &Plane, x: i64, y: i64) -> Option<(f32, f32)> {
    if x < 1 || y < 1 || x >= image.width as i64 - 1 || y >= image.height as i64 - 1 {
        return None;
    }
    let (x, y) = (x as usize, y as usize);
    Some((
        image.at(x + 1, y) - image.at(x - 1, y),
        image.at(x, y + 1) - image.at(x, y - 1),
    ))
}

/// Dominant orientations: a 36-bin histogram of gradient directions weighted by magnitude and a Gaussian
/// of 1.5σ, smoothed, with peaks within 80 % of the highest interpolated by a parabola.
fn orientations(image: &Plane, x: f32, y: f32, sigma: f32, max_orientations: usize) -> Vec<f32> {
    let sigma_w = 1.5 * sigma;
    let radius = (3.0 * sigma_w).round() as i64;
    let (cx, cy) = (x.round() as i64, y.round() as i64);
    let mut hist = [0f32; ORIENTATION_BINS];
    for dy in -radius..=radius {
        for dx in -radius..=radius {
            let Some((gx, gy)) = gradient(image, cx + dx, cy + dy) else {
                continue;
            };
            let weight = (-((dx * dx + dy * dy) as f32) / (2.0 * sigma_w * sigma_w)).exp();
            let angle = gy.atan2(gx).rem_euclid(std::f32::consts::TAU);
            let bin = ((angle / std::f32::consts::TAU * ORIENTATION_BINS as f32) as usize) % ORIENTATION_BINS;
            hist[bin] += weight * (gx * gx + gy * gy).sqrt();
        }
    }
    let n = ORIENTATION_BINS;
    let smoothed: Vec<f32> = (0..n)
        .map(|i| {
            (hist[(i + n - 2) % n] + hist[(i + 2) % n]) / 16.0
                + (hist[(i + n - 1) % n] + hist[(i + 1) % n]) * 4.0 / 16.0
                + hist[i] * 6.0 / 16.0
        })
        .collect();
    let highest = smoothed.iter().copied().fold(0.0, f32::max);
    if highest <= 0.0 {
        return Vec::new();
    }
    let mut peaks: Vec<(f32, f32)> = (0..n)
        .filter_map(|i| {
            let (l, c, r) = (smoothed[(i + n - 1) % n], smoothed[i], smoothed[(i + 1) % n]);
            if c > l && c > r && c >= 0.8 * highest {
                let shift = 0.5 * (l - r) / (l - 2.0 * c + r);
                let bin = (i as f32 + 0.5 + shift).rem_euclid(n as f32);
                Some((c, bin / n as f32 * std::f32::consts::TAU))
            } else {
                None
            }
        })
        .collect();
    peaks.sort_by(|a, b| b.0.total_cmp(&a.0));
    peaks.into_iter().take(max_orientations).map(|p| p.1).collect()
}

/// The 4×4×8 histogram of gradients in the keypoint's rotated frame (cells 3σ wide, trilinear votes, a
/// Gaussian weight of half the window), normalised, clipped at 0.2, renormalised, then RootSIFT.
fn descriptor(image: &Plane, x: f32, y: f32, sigma: f32, angle: f32) -> SiftDescriptor {
    let cell = 3.0 * sigma;
    let radius = (cell * std::f32::consts::SQRT_2 * (CELLS as f32 + 1.0) * 0.5).round() as i64;
    let (cos, sin) = (angle.cos(), angle.sin());
    let (cx, cy) = (x.round() as i64, y.round() as i64);
    let (fx, fy) = (x - cx as f32, y - cy as f32);
    let mut hist = [0f32; CELLS * CELLS * CELL_BINS];
    let half = CELLS as f32 / 2.0;
    for dy in -radius..=radius {
        for dx in -radius..=radius {
            let (ox, oy) = (dx as f32 - fx, dy as f32 - fy);
            // Rotate into the keypoint's frame, in cell units.
            let u = (cos * ox + sin * oy) / cell;
            let v = (-sin * ox + cos * oy) / cell;
            let (cu, cv) = (u + half - 0.5, v + half - 0.5);
            if cu <= -1.0 || cu >= CELLS as f32 || cv <= -1.0 || cv >= CELLS as f32 {
                continue;
            }
            let Some((gx, gy)) = gradient(image, cx + dx, cy + dy) else {
                continue;
            };
            let weight = (-(u * u + v * v) / (2.0 * half * half)).exp();
            let magnitude = weight * (gx * gx + gy * gy).sqrt();
            let theta = (gy.atan2(gx) - angle).rem_euclid(std::f32::consts::TAU);
            let co = theta / std::f32::consts::TAU * CELL_BINS as f32;
            let (u0, v0, o0) = (cu.floor(), cv.floor(), co.floor());
            let (du, dv, dor) = (cu - u0, cv - v0, co - o0);
            for (iv, wv) in [(v0 as i64, 1.0 - dv), (v0 as i64 + 1, dv)] {
                if iv < 0 || iv >= CELLS as i64 {
                    continue;
                }
                for (iu, wu) in [(u0 as i64, 1.0 - du), (u0 as i64 + 1, du)] {
                    if iu < 0 || iu >= CELLS as i64 {
                        continue;
                    }
                    for (io, wo) in [(o0 as usize, 1.0 - dor), (o0 as usize + 1, dor)] {
                        let bin = (iv as usize * CELLS + iu as usize) * CELL_BINS + io % CELL_BINS;
                        hist[bin] += magnitude * wv * wu * wo;
                    }
                }
            }
        }
    }
    let norm = hist.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
    hist.iter_mut().for_each(|v| *v = (*v / norm).min(0.2));
    let l1 = hist.iter().sum::<f32>().max(1e-12);
    let mut out = [0u8; 128];
    for (o, v) in out.iter_mut().zip(hist) {
        *o = ((v / l1).sqrt() * 512.0).round().min(255.0) as u8;
    }
    out
}

/// Matches by descriptor angle (COLMAP's rule): for each descriptor of `a` the nearest of `b` by the
/// angle between the unit descriptors, kept when that angle is under `max_angle` radians (COLMAP's
/// `max_distance` 0.7) and under `ratio` times the second nearest, and (when `mutual`) when it is also
/// the nearest to its match. The angles come from one matrix product.
pub fn match_sift(
    a: &[SiftDescriptor],
    b: &[SiftDescriptor],
    ratio: f32,
    max_angle: f32,
    mutual: bool,
) -> Vec<(u32, u32)> {
    if a.is_empty() || b.is_empty() {
        return Vec::new();
    }
    let unit = |d: &[SiftDescriptor]| -> Vec<f32> {
        d.iter()
            .flat_map(|v| {
                let norm = v
                    .iter()
                    .map(|&x| f32::from(x).powi(2))
                    .sum::<f32>()
                    .sqrt()
                    .max(1e-6);
                v.iter().map(move |&x| f32::from(x) / norm)
            })
            .collect()
    };
    let (ua, ub) = (unit(a), unit(b));
    let (n, m) = (a.len(), b.len());
    // Blocks of rows of `a` against all of `b`: each block's scores update the rows' best two and the
    // columns' best in one sequential pass, so no n × m matrix is held and nothing is read with a
    // column stride. One thread per call: callers match many pairs in parallel.
    let mut dots = vec![0f32; MATCH_BLOCK_ROWS.min(n) * m];
    let mut rows: Vec<(usize, f32, f32)> = Vec::with_capacity(n);
    let mut column_best = vec![(f32::MIN, 0usize); if mutual { m } else { 0 }];
    for start in (0..n).step_by(MATCH_BLOCK_ROWS) {
        let block = MATCH_BLOCK_ROWS.min(n - start);
        // SAFETY: dst is block × m row-major (row stride m, column stride 1) inside `dots`; lhs is the
        // block's rows of `ua` (row stride 128) starting at row `start`; rhs is `ub` read as 128 × m
        // with element (k, j) at j·128 + k, inside `ub`.
        unsafe {
            gemm::gemm(
                block,
                m,
                128,
                dots.as_mut_ptr(),
                1,
                m as isize,
                false,
                ua.as_ptr().add(start * 128),
                1,
                128,
                ub.as_ptr(),
                128,
                1,
                0.0,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::None,
            );
        }
        for (r, row) in dots[..block * m].chunks_exact(m).enumerate() {
            let (mut best, mut second, mut index) = (f32::MIN, f32::MIN, 0);
            for (j, &d) in row.iter().enumerate() {
                if d > best {
                    second = best;
                    best = d;
                    index = j;
                } else if d > second {
                    second = d;
                }
            }
            rows.push((index, best, second));
            if mutual {
                for (c, &d) in column_best.iter_mut().zip(row) {
                    if d > c.0 {
                        *c = (d, start + r);
                    }
                }
            }
        }
    }
    let angle = |d: f32| d.clamp(-1.0, 1.0).acos();
    rows.iter()
        .enumerate()
        .filter(|(i, (j, best, second))| {
            let (a1, a2) = (angle(*best), angle(*second));
            a1 < max_angle && (m == 1 || a1 < ratio * a2) && (!mutual || column_best[*j].1 == *i)
        })
        .map(|(i, (j, _, _))| (i as u32, *j as u32))
        .collect()
}

/// Rows of descriptors scored against the other image's at once by [`match_sift`].
const MATCH_BLOCK_ROWS: usize = 256;

#[cfg(test)]
mod tests {
    use super::*;
    use image::Luma;

    /// A textured test card: blobs of several sizes and some straight edges.
    fn card(w: u32, h: u32) -> GrayImage {
        GrayImage::from_fn(w, h, |x, y| {
            let (fx, fy) = (x as f32, y as f32);
            let mut v = 0.5;
            for (i, (bx, by, r)) in [
                (40.0, 50.0, 6.0),
                (120.0, 60.0, 10.0),
                (80.0, 130.0, 4.0),
                (150.0, 150.0, 14.0),
            ]
            .iter()
            .enumerate()
            {
                let d2 = (fx - bx).powi(2) + (fy - by).powi(2);
                v += if i % 2 == 0 { 0.4 } else { -0.4 } * (-d2 / (2.0 * r * r)).exp();
            }
            v += 0.05 * ((fx * 0.3).sin() * (fy * 0.23).cos());
            Luma([(v.clamp(0.0, 1.0) * 255.0) as u8])
        })
    }

    #[test]
    fn a_blob_is_found_at_its_place_and_size() {
        // One dark Gaussian blob of σ 6 px at (60.5, 70.5) in COLMAP coordinates.
        let image = GrayImage::from_fn(128, 128, |x, y| {
            let d2 = (x as f32 - 60.0).powi(2) + (y as f32 - 70.0).powi(2);
            Luma([(255.0 * (1.0 - 0.8 * (-d2 / (2.0 * 36.0)).exp())) as u8])
        });
        let (keypoints, descriptors) = detect_sift(&image, &SiftParams::default());
        assert_eq!(keypoints.len(), descriptors.len());
        let best = keypoints
            .iter()
            .min_by(|a, b| {
                let da = (a.x - 60.5).hypot(a.y - 70.5);
                let db = (b.x - 60.5).hypot(b.y - 70.5);
                da.total_cmp(&db)
            })
            .expect("a keypoint");
        assert!((best.x - 60.5).hypot(best.y - 70.5) < 1.0, "{best:?}");
        // In 2-D the scale-normalised Laplacian of a Gaussian blob of σ s peaks at σ = s.
        let expected = 6.0;
        assert!(
            (best.scale / expected - 1.0).abs() < 0.25,
            "{best:?}, expected σ {expected}"
        );
    }

    #[test]
    fn descriptors_survive_a_rotation_of_the_image() {
        let image = card(200, 200);
        // 90° rotation: (x, y) → (H − y, x) in COLMAP coordinates.
        let rotated = image::imageops::rotate90(&image);
        let params = SiftParams::default();
        let (ka, da) = detect_sift(&image, &params);
        let (kb, db) = detect_sift(&rotated, &params);
        assert!(ka.len() >= 10, "{} keypoints", ka.len());
        let mut agree = 0;
        let mut total = 0;
        for (k, d) in ka.iter().zip(&da) {
            let (ex, ey) = (200.0 - k.y, k.x);
            // The nearest keypoint in descriptor space must sit where the rotation puts this one.
            let nearest = db
                .iter()
                .enumerate()
                .min_by_key(|(_, e)| {
                    d.iter()
                        .zip(e.iter())
                        .map(|(a, b)| (*a as i32 - *b as i32).pow(2))
                        .sum::<i32>()
                })
                .map(|(j, _)| j)
                .unwrap();
            total += 1;
            if (kb[nearest].x - ex).hypot(kb[nearest].y - ey) < 2.0 {
                agree += 1;
            }
        }
        assert!(
            agree * 10 >= total * 7,
            "{agree} of {total} descriptors matched their rotated copy"
        );
    }

    #[test]
    fn a_flat_image_has_no_keypoints() {
        let flat = GrayImage::from_pixel(100, 80, Luma([128]));
        assert!(detect_sift(&flat, &SiftParams::default()).0.is_empty());
        let tiny = GrayImage::from_pixel(8, 8, Luma([0]));
        assert!(detect_sift(&tiny, &SiftParams::default()).0.is_empty());
    }

    #[test]
    fn sift_features_match_under_rotation_and_scale() {
        use crate::features::orb::tests::{
            assert_repeatable, correct_matches, similarity, synthetic_scene, warp,
        };
        let (w, h) = (320u32, 240u32);
        let base = synthetic_scene(w, h, 42);
        for (degrees, scale, min_fraction, min_correct) in [(30.0, 1.0, 0.9, 80), (0.0, 0.7, 0.9, 60)] {
            let (ow, oh) = (
                (w as f64 * scale).round() as u32,
                (h as f64 * scale).round() as u32,
            );
            let t = similarity(w as f64, h as f64, degrees, scale, ow as f64, oh as f64);
            let warped = warp(&base, &t.try_inverse().unwrap(), ow, oh);
            let params = SiftParams::default();
            let a = detect_sift_features(&DynamicImage::ImageRgb8(base.clone()), &params);
            let b = detect_sift_features(&DynamicImage::ImageRgb8(warped), &params);
            assert_eq!(a.keypoints.len(), a.colors.len());
            assert_eq!(a.keypoints.len(), a.descriptors.len());
            assert_repeatable(
                degrees,
                scale,
                correct_matches(&a, &b, &t),
                min_fraction,
                min_correct,
            );
        }
    }

    #[test]
    fn blocked_matching_equals_a_plain_nearest_neighbour_search() {
        // Descriptors of b are noisy copies of some of a's, in another order, plus distractors.
        let mut state = 12345u64;
        let mut next = move || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 33) as u32
        };
        let a: Vec<SiftDescriptor> = (0..600)
            .map(|_| std::array::from_fn(|_| (next() % 200) as u8))
            .collect();
        let mut b: Vec<SiftDescriptor> = a
            .iter()
            .step_by(2)
            .map(|d| std::array::from_fn(|k| d[k].saturating_add((next() % 40) as u8)))
            .collect();
        b.extend((0..200).map(|_| std::array::from_fn(|_| (next() % 200) as u8)));
        b.reverse();
        let unit = |d: &SiftDescriptor| {
            let norm = d.iter().map(|&x| f64::from(x).powi(2)).sum::<f64>().sqrt();
            d.iter().map(|&x| f64::from(x) / norm).collect::<Vec<f64>>()
        };
        let (ua, ub): (Vec<_>, Vec<_>) = (a.iter().map(unit).collect(), b.iter().map(unit).collect());
        let dot = |x: &[f64], y: &[f64]| x.iter().zip(y).map(|(p, q)| p * q).sum::<f64>();
        for (ratio, max_angle, mutual) in [(0.8, 0.7, true), (0.8, 0.7, false), (0.95, 1.5, true)] {
            let mut expected = Vec::new();
            for (i, x) in ua.iter().enumerate() {
                let mut scored: Vec<(f64, usize)> =
                    ub.iter().enumerate().map(|(j, y)| (dot(x, y), j)).collect();
                scored.sort_by(|p, q| q.0.total_cmp(&p.0));
                let (best, j) = scored[0];
                let (a1, a2) = (best.clamp(-1.0, 1.0).acos(), scored[1].0.clamp(-1.0, 1.0).acos());
                let back = (0..ua.len())
                    .max_by(|&p, &q| dot(&ua[p], &ub[j]).total_cmp(&dot(&ua[q], &ub[j])))
                    .unwrap();
                if a1 < max_angle as f64 && a1 < ratio as f64 * a2 && (!mutual || back == i) {
                    expected.push((i as u32, j as u32));
                }
            }
            let found = match_sift(&a, &b, ratio, max_angle, mutual);
            assert!(expected.len() > 100, "{} expected matches", expected.len());
            assert_eq!(
                found, expected,
                "ratio {ratio}, max angle {max_angle}, mutual {mutual}"
            );
        }
    }
}
