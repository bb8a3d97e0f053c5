//! ORB features (Rublee et al., ICCV 2011) on imageproc's FAST-9: an image pyramid, Harris ranking, an even
//! spread over each level, intensity-centroid orientation and a steered 256-bit BRIEF descriptor.
//!
//! imageproc's own `brief` is neither steered nor deterministic, so the descriptor is computed here over a
//! Gaussian-smoothed level with a fixed test pattern ([`test_pattern`]).

use image::{DynamicImage, GrayImage, Luma, RgbImage, imageops::FilterType};
use rayon::prelude::*;
use std::sync::OnceLock;

/// One ORB keypoint.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Keypoint {
    /// Horizontal position in pixels of the ORIGINAL image, COLMAP convention (the centre of pixel (0,0)
    /// is at (0.5, 0.5)).
    pub x: f32,
    /// Vertical position (downwards) in original-image pixels, same convention as `x`.
    pub y: f32,
    /// Pyramid level the keypoint was found on (0 = full resolution; level k is scaled by 1/scale^k).
    pub octave: u8,
    /// Orientation in radians, `atan2(m01, m10)` of the intensity centroid in image axes (x right, y down),
    /// in (-π, π]. The descriptor is steered by this angle.
    pub angle: f32,
    /// Harris corner response on its level (intensities in [0, 1], 7×7 window, k = 0.04); larger is
    /// stronger. Comparable within one level.
    pub response: f32,
}

/// The descriptors of one image's keypoints, of the detector that found them.
#[derive(Clone, Debug, PartialEq)]
pub enum Descriptors {
    /// Steered BRIEF, 256 bits: bit `i` is word `i / 64`, bit `i % 64`.
    Orb(Vec<[u64; 4]>),
    /// RootSIFT, 128 bytes ([`crate::features::sift`]).
    Sift(Vec<crate::features::sift::SiftDescriptor>),
}

impl Default for Descriptors {
    fn default() -> Self {
        Descriptors::Orb(Vec::new())
    }
}

impl Descriptors {
    pub fn len(&self) -> usize {
        match self {
            Descriptors::Orb(d) => d.len(),
            Descriptors::Sift(d) => d.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Keypoints, descriptors and colours of one image; the three have the same length.
#[derive(Clone, Debug, Default)]
pub struct Features {
    /// Width of the original image in pixels.
    pub width: u32,
    /// Height of the original image in pixels.
    pub height: u32,
    pub keypoints: Vec<Keypoint>,
    pub descriptors: Descriptors,
    /// sRGB colour at each keypoint (transparent pixels composited on white).
    pub colors: Vec<[u8; 3]>,
}

impl Features {
    /// Number of keypoints.
    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    /// Whether no keypoint was found.
    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }

    /// These features of a shrunk copy, in the pixels of the `width`×`height` original: positions
    /// scaled by `(sx, sy)` (pixel-centre convention kept), SIFT scales by their mean.
    pub(crate) fn in_original(mut self, width: u32, height: u32, sx: f32, sy: f32) -> Features {
        let sift = matches!(self.descriptors, Descriptors::Sift(_));
        for k in &mut self.keypoints {
            k.x *= sx;
            k.y *= sy;
            if sift {
                k.response *= (sx * sy).sqrt();
            }
        }
        self.width = width;
        self.height = height;
        self
    }

    /// `other`'s keypoints, descriptors and colours after these (the same detector and image).
    pub fn append(&mut self, other: Features) {
        match (&mut self.descriptors, other.descriptors) {
            (Descriptors::Orb(d), Descriptors::Orb(o)) => d.extend(o),
            (Descriptors::Sift(d), Descriptors::Sift(o)) => d.extend(o),
            _ => panic!("Features::append: ORB and SIFT descriptors cannot be mixed"),
        }
        self.keypoints.extend(other.keypoints);
        self.colors.extend(other.colors);
    }

    /// The keypoints `keep` (indices into these), with their descriptors and colours, in that order.
    pub fn subset(&self, keep: &[usize]) -> Features {
        Features {
            width: self.width,
            height: self.height,
            keypoints: keep.iter().map(|&k| self.keypoints[k]).collect(),
            descriptors: match &self.descriptors {
                Descriptors::Orb(d) => Descriptors::Orb(keep.iter().map(|&k| d[k]).collect()),
                Descriptors::Sift(d) => Descriptors::Sift(keep.iter().map(|&k| d[k]).collect()),
            },
            colors: keep.iter().map(|&k| self.colors[k]).collect(),
        }
    }
}

/// Parameters of [`detect_orb`].
#[derive(Clone, Debug)]
pub struct OrbParams {
    /// Target number of keypoints over all levels (fewer are returned on weakly textured images). Matching
    /// costs grow with its square: 2000 (the default) costs ~8 ms per pair on one core, so 100 images
    /// matched exhaustively take ~40 core-seconds; small sets (≤ ~30 images) can afford 4000, which gives
    /// more matches per pair.
    pub n_features: usize,
    /// Scale between consecutive pyramid levels.
    pub scale_factor: f32,
    /// Number of pyramid levels.
    pub n_levels: usize,
    /// FAST threshold used first in each grid cell.
    pub fast_threshold: u8,
    /// Lower FAST threshold used in grid cells where `fast_threshold` finds nothing.
    pub min_fast_threshold: u8,
    /// Pixels at each level's border where no keypoint is placed (the rotated pattern and the orientation
    /// patch must fit).
    pub edge_threshold: u32,
    /// Harris `k`.
    pub harris_k: f32,
    /// For images with transparency: drop keypoints within 4 level pixels of a transparent pixel (points on
    /// the silhouette, which is no fixed 3D point). Off by default: on the NeRF-synthetic lego it lowered
    /// the share of correct two-view geometries (fewer keypoints on a weakly textured object).
    pub reject_silhouette: bool,
    /// Longest side worked at: larger images are shrunk first, keypoints given in the original's pixels
    /// (0: the full resolution; see [`crate::features::DEFAULT_MAX_IMAGE_SIZE`]).
    pub max_image_size: u32,
}

impl Default for OrbParams {
    fn default() -> Self {
        Self {
            n_features: 2000,
            scale_factor: 1.2,
            n_levels: 8,
            fast_threshold: 20,
            min_fast_threshold: 7,
            edge_threshold: 19,
            harris_k: 0.04,
            reject_silhouette: false,
            max_image_size: crate::features::DEFAULT_MAX_IMAGE_SIZE,
        }
    }
}

/// Radius of the orientation patch (31×31 circle) and extent of the test pattern.
const PATCH_RADIUS: i32 = 15;
/// Keypoints of images with alpha need every pixel within this many level pixels to be opaque (alpha ≥ 128):
/// the FAST circle (radius 3) plus one pixel.
const OPAQUE_RADIUS: u32 = 4;
/// Harris window (7×7, as in OpenCV's ORB).
const HARRIS_HALF_BLOCK: i32 = 3;
/// Gaussian smoothing of the level before descriptor tests (OpenCV ORB: 7×7, σ = 2).
const DESCRIPTOR_BLUR_SIGMA: f32 = 2.0;

/// The 256 point pairs of the BRIEF tests, as offsets `[x1, y1, x2, y2]` from the keypoint.
///
/// Fixed and deterministic: points drawn i.i.d. from an isotropic Gaussian with σ = 31/5 (BRIEF's G II
/// arrangement) by a SplitMix64 stream with a fixed seed, kept inside a disc of radius 13 so that the pattern
/// rotated by any angle stays inside the 31×31 patch, and pairs closer than 2 px rejected (they test noise).
pub fn test_pattern() -> &'static [[i8; 4]; 256] {
    static PATTERN: OnceLock<[[i8; 4]; 256]> = OnceLock::new();
    PATTERN.get_or_init(|| {
        let mut state: u64 = 0x4f52_425f_5041_5454; // "ORB_PATT"
        let mut next_unit = move || {
            state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = state;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            z ^= z >> 31;
            ((z >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        };
        let sigma = 31.0 / 5.0;
        let mut gaussian_point = || loop {
            // Box–Muller.
            let (u1, u2) = (next_unit(), next_unit());
            let r = (-2.0 * u1.ln()).sqrt() * sigma;
            let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
            let (x, y) = ((r * c).round(), (r * s).round());
            if x * x + y * y <= 13.0 * 13.0 {
                return (x as i8, y as i8);
            }
        };
        let mut pattern = [[0i8; 4]; 256];
        let mut filled = 0;
        while filled < 256 {
            let (x1, y1) = gaussian_point();
            let (x2, y2) = gaussian_point();
            let (dx, dy) = (x1 as i32 - x2 as i32, y1 as i32 - y2 as i32);
            if dx * dx + dy * dy < 4 || pattern[..filled].contains(&[x1, y1, x2, y2]) {
                continue;
            }
            pattern[filled] = [x1, y1, x2, y2];
            filled += 1;
        }
        pattern
    })
}

/// Half-widths of the circular orientation patch per row offset `v` in `0..=15`.
fn circle_half_widths() -> &'static [i32; 16] {
    static WIDTHS: OnceLock<[i32; 16]> = OnceLock::new();
    WIDTHS.get_or_init(|| {
        let mut w = [0i32; 16];
        let r2 = (PATCH_RADIUS * PATCH_RADIUS) as f64;
        for (v, wv) in w.iter_mut().enumerate() {
            *wv = (r2 - (v * v) as f64).max(0.0).sqrt().floor() as i32;
        }
        w
    })
}

/// Composites an image on white and returns its colour and its luminance (Rec. 601 weights).
pub(crate) fn composite_on_white(image: &DynamicImage) -> (RgbImage, GrayImage) {
    let rgba = image.to_rgba8();
    let (w, h) = rgba.dimensions();
    let mut rgb = RgbImage::new(w, h);
    let mut gray = GrayImage::new(w, h);
    for (x, y, p) in rgba.enumerate_pixels() {
        let a = p[3] as u32;
        let blend = |c: u8| ((c as u32 * a + 255 * (255 - a) + 127) / 255) as u8;
        let c = [blend(p[0]), blend(p[1]), blend(p[2])];
        rgb.put_pixel(x, y, image::Rgb(c));
        let l = 0.299 * c[0] as f32 + 0.587 * c[1] as f32 + 0.114 * c[2] as f32;
        gray.put_pixel(x, y, Luma([l.round().clamp(0.0, 255.0) as u8]));
    }
    (rgb, gray)
}

/// Number of keypoints wanted on each level: a geometric series in the level's linear scale, as in ORB-SLAM,
/// so that each level gets a share proportional to its size along one axis.
fn level_quotas(n_features: usize, scale_factor: f32, n_levels: usize) -> Vec<usize> {
    let factor = 1.0 / scale_factor as f64;
    let mut quotas = Vec::with_capacity(n_levels);
    let first = if (factor - 1.0).abs() < 1e-9 {
        n_features as f64 / n_levels as f64
    } else {
        n_features as f64 * (1.0 - factor) / (1.0 - factor.powi(n_levels as i32))
    };
    let mut assigned = 0usize;
    let mut share = first;
    for level in 0..n_levels {
        let q = if level + 1 == n_levels {
            n_features.saturating_sub(assigned)
        } else {
            (share.round() as usize).min(n_features - assigned)
        };
        quotas.push(q);
        assigned += q;
        share *= factor;
    }
    quotas
}

/// Detects ORB keypoints and computes their steered BRIEF descriptors and colours.
///
/// RGBA images are composited on white first (the NeRF-synthetic scenes have a transparent background), so
/// the object's silhouette gives corners and the background gives none. Images too small for one pyramid
/// level (under `2 * edge_threshold + 8` pixels on a side) or without texture give empty [`Features`].
/// Deterministic: the same image and parameters always give the same output.
pub fn detect_orb(image: &DynamicImage, params: &OrbParams) -> Features {
    if let Some((small, sx, sy)) = crate::features::shrunk_for_features(image, params.max_image_size) {
        return detect_orb(&small, params).in_original(image.width(), image.height(), sx, sy);
    }
    let (width, height) = (image.width(), image.height());
    let mut features = Features {
        width,
        height,
        ..Default::default()
    };
    if width == 0 || height == 0 || params.n_features == 0 || params.n_levels == 0 {
        return features;
    }
    let (rgb, gray) = composite_on_white(image);
    let quotas = level_quotas(
        params.n_features,
        params.scale_factor.max(1.0001),
        params.n_levels,
    );
    let min_side = 2 * params.edge_threshold + 8;

    // The pyramid, each level resized from the previous one (bilinear with area support), as in ORB-SLAM.
    let scale_factor = params.scale_factor.max(1.0001);
    // Alpha pyramid when silhouette keypoints are rejected: an occluding contour slides over the object as the
    // view changes, so keypoints on it are no fixed 3D point.
    let alpha = (params.reject_silhouette && image.color().has_alpha()).then(|| {
        let rgba = image.to_rgba8();
        GrayImage::from_fn(width, height, |x, y| Luma([rgba.get_pixel(x, y)[3]]))
    });
    let mut alpha_levels: Vec<GrayImage> = Vec::new();
    let mut levels: Vec<(usize, GrayImage)> = Vec::with_capacity(params.n_levels);
    for level in 0..params.n_levels {
        let scale = scale_factor.powi(level as i32);
        let lw = (width as f32 / scale).round() as u32;
        let lh = (height as f32 / scale).round() as u32;
        if lw < min_side || lh < min_side {
            break;
        }
        let image = match levels.last() {
            None => gray.clone(),
            Some((_, previous)) => image::imageops::resize(previous, lw, lh, FilterType::Triangle),
        };
        levels.push((level, image));
        if let Some(alpha) = &alpha {
            let a = match alpha_levels.last() {
                None => alpha.clone(),
                Some(previous) => image::imageops::resize(previous, lw, lh, FilterType::Triangle),
            };
            alpha_levels.push(a);
        }
    }
    let per_level: Vec<Vec<(Keypoint, [u64; 4])>> = levels
        .par_iter()
        .map(|(level, level_image)| {
            let sx = width as f32 / level_image.width() as f32;
            let sy = height as f32 / level_image.height() as f32;
            detect_level(level_image, alpha_levels.get(*level), quotas[*level], params)
                .into_iter()
                .map(|(mut kp, d)| {
                    kp.x = (kp.x + 0.5) * sx;
                    kp.y = (kp.y + 0.5) * sy;
                    kp.octave = *level as u8;
                    (kp, d)
                })
                .collect()
        })
        .collect();

    let mut descriptors = Vec::new();
    for (kp, d) in per_level.into_iter().flatten() {
        let px = (kp.x.floor() as u32).min(width - 1);
        let py = (kp.y.floor() as u32).min(height - 1);
        features.colors.push(rgb.get_pixel(px, py).0);
        features.keypoints.push(kp);
        descriptors.push(d);
    }
    features.descriptors = Descriptors::Orb(descriptors);
    features
}

/// A FAST corner at integer level coordinates with its Harris response.
#[derive(Clone, Copy)]
struct Candidate {
    x: u32,
    y: u32,
    harris: f32,
}

/// Finds up to `quota` keypoints on one level: FAST-9 with non-maximum suppression, Harris ranking inside
/// grid cells, cells taken round-robin (each cell's best, then each cell's second best, ...) so that the
/// keypoints spread over the level. Returned keypoints have integer level pixel indices in `x`, `y`.
fn detect_level(
    level: &GrayImage,
    alpha: Option<&GrayImage>,
    quota: usize,
    params: &OrbParams,
) -> Vec<(Keypoint, [u64; 4])> {
    let (w, h) = level.dimensions();
    let edge = params.edge_threshold;
    if quota == 0 || w < 2 * edge + 1 || h < 2 * edge + 1 {
        return Vec::new();
    }
    let high = params.fast_threshold.max(params.min_fast_threshold);
    let low = params.min_fast_threshold.min(params.fast_threshold);
    // Grid cells about the size that gives one keypoint per cell at the quota.
    let (inner_w, inner_h) = (w - 2 * edge, h - 2 * edge);
    let cell = (((inner_w as f64 * inner_h as f64 / quota as f64).sqrt().floor()) as u32).max(8);
    let cells_x = inner_w.div_ceil(cell).max(1);
    let cells_y = inner_h.div_ceil(cell).max(1);
    let mut cells: Vec<Vec<Candidate>> = vec![Vec::new(); (cells_x * cells_y) as usize];
    let opaque = |x: u32, y: u32| {
        alpha.is_none_or(|a| {
            (y - OPAQUE_RADIUS..=y + OPAQUE_RADIUS)
                .all(|yy| (x - OPAQUE_RADIUS..=x + OPAQUE_RADIUS).all(|xx| a.get_pixel(xx, yy)[0] >= 128))
        })
    };
    let cell_of = |x: u32, y: u32| {
        let inside = x >= edge && y >= edge && x < w - edge && y < h - edge && opaque(x, y);
        inside.then(|| {
            (((y - edge) / cell).min(cells_y - 1) * cells_x + ((x - edge) / cell).min(cells_x - 1)) as usize
        })
    };
    for c in fast_with_suppression(level, high) {
        if let Some(k) = cell_of(c.x, c.y) {
            cells[k].push(c);
        }
    }
    // Cells where the high threshold finds nothing are searched again with the low one (ORB-SLAM's rule);
    // the crop has a 3 px margin because FAST needs a radius-3 circle.
    if low < high {
        for cy in 0..cells_y {
            for cx in 0..cells_x {
                let k = (cy * cells_x + cx) as usize;
                if !cells[k].is_empty() {
                    continue;
                }
                let x0 = edge + cx * cell - 3;
                let y0 = edge + cy * cell - 3;
                let x1 = (edge + (cx + 1) * cell + 3).min(w);
                let y1 = (edge + (cy + 1) * cell + 3).min(h);
                let crop = image::imageops::crop_imm(level, x0, y0, x1 - x0, y1 - y0).to_image();
                for mut c in fast_with_suppression(&crop, low) {
                    c.x += x0;
                    c.y += y0;
                    if cell_of(c.x, c.y) == Some(k) {
                        cells[k].push(c);
                    }
                }
            }
        }
    }
    let mut cells: Vec<Vec<Candidate>> = cells
        .into_iter()
        .filter(|c| !c.is_empty())
        .map(|mut cell_candidates| {
            for c in &mut cell_candidates {
                c.harris = harris_response(level, c.x as i32, c.y as i32, params.harris_k);
            }
            cell_candidates.sort_by(|a, b| b.harris.total_cmp(&a.harris).then((a.y, a.x).cmp(&(b.y, b.x))));
            cell_candidates
        })
        .collect();
    let mut chosen: Vec<Candidate> = Vec::with_capacity(quota);
    let mut rank = 0;
    while chosen.len() < quota && !cells.is_empty() {
        let mut round: Vec<Candidate> = cells.iter().map(|c| c[rank]).collect();
        round.sort_by(|a, b| b.harris.total_cmp(&a.harris).then((a.y, a.x).cmp(&(b.y, b.x))));
        let take = (quota - chosen.len()).min(round.len());
        chosen.extend_from_slice(&round[..take]);
        rank += 1;
        cells.retain(|c| c.len() > rank);
    }

    let smoothed: GrayImage = imageproc::filter::gaussian_blur_f32(level, DESCRIPTOR_BLUR_SIGMA);
    chosen
        .par_iter()
        .map(|c| {
            let angle = intensity_centroid_angle(level, c.x as i32, c.y as i32);
            let descriptor = steered_brief(&smoothed, c.x as i32, c.y as i32, angle);
            let kp = Keypoint {
                x: c.x as f32,
                y: c.y as f32,
                octave: 0,
                angle,
                response: c.harris,
            };
            (kp, descriptor)
        })
        .collect()
}

/// FAST-9 corners at `threshold` that are maxima of the FAST score in their 3×3 neighbourhood (on ties the
/// first in scan order is kept, so a plateau gives one corner).
fn fast_with_suppression(image: &GrayImage, threshold: u8) -> Vec<Candidate> {
    let (w, h) = image.dimensions();
    let corners = imageproc::corners::corners_fast9(image, threshold);
    let mut score_map = vec![0u8; (w * h) as usize];
    for c in &corners {
        score_map[(c.y * w + c.x) as usize] = c.score as u8;
    }
    corners
        .iter()
        .filter(|c| {
            let s = c.score as u8;
            let (x, y) = (c.x as i64, c.y as i64);
            for dy in -1..=1i64 {
                for dx in -1..=1i64 {
                    let (nx, ny) = (x + dx, y + dy);
                    if (dx == 0 && dy == 0) || nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                        continue;
                    }
                    let n = score_map[(ny * w as i64 + nx) as usize];
                    if n > s || (n == s && (dy < 0 || (dy == 0 && dx < 0))) {
                        return false;
                    }
                }
            }
            true
        })
        .map(|c| Candidate {
            x: c.x,
            y: c.y,
            harris: 0.0,
        })
        .collect()
}

#[inline]
fn pixel(image: &GrayImage, x: i32, y: i32) -> f32 {
    image.as_raw()[(y as u32 * image.width() + x as u32) as usize] as f32
}

/// Harris response over a 7×7 window of central-difference gradients, intensities scaled to [0, 1].
fn harris_response(image: &GrayImage, x: i32, y: i32, k: f32) -> f32 {
    let (mut a, mut b, mut c) = (0.0f32, 0.0f32, 0.0f32);
    for v in -HARRIS_HALF_BLOCK..=HARRIS_HALF_BLOCK {
        for u in -HARRIS_HALF_BLOCK..=HARRIS_HALF_BLOCK {
            let (px, py) = (x + u, y + v);
            let ix = (pixel(image, px + 1, py) - pixel(image, px - 1, py)) * (0.5 / 255.0);
            let iy = (pixel(image, px, py + 1) - pixel(image, px, py - 1)) * (0.5 / 255.0);
            a += ix * ix;
            b += iy * iy;
            c += ix * iy;
        }
    }
    a * b - c * c - k * (a + b) * (a + b)
}

/// Orientation of the intensity centroid over the circular patch of radius 15, `atan2(m01, m10)`.
fn intensity_centroid_angle(image: &GrayImage, x: i32, y: i32) -> f32 {
    let widths = circle_half_widths();
    let (mut m01, mut m10) = (0.0f64, 0.0f64);
    for u in -PATCH_RADIUS..=PATCH_RADIUS {
        m10 += (u as f64) * pixel(image, x + u, y) as f64;
    }
    for v in 1..=PATCH_RADIUS {
        let half = widths[v as usize];
        let mut v_sum = 0.0f64;
        for u in -half..=half {
            let plus = pixel(image, x + u, y + v) as f64;
            let minus = pixel(image, x + u, y - v) as f64;
            v_sum += plus - minus;
            m10 += u as f64 * (plus + minus);
        }
        m01 += v as f64 * v_sum;
    }
    m01.atan2(m10) as f32
}

/// Angle bins of the pre-rotated patterns: 4° each, so a sample moves by at most 0.45 px against exact
/// rotation (the pixel rounding already moves it by up to 0.7 px).
const ANGLE_BINS: usize = 90;

/// The test pattern rotated to the centre of each angle bin, as integer pixel offsets `[dx1, dy1, dx2, dy2]`.
fn rotated_patterns() -> &'static [[[i8; 4]; 256]; ANGLE_BINS] {
    static TABLE: OnceLock<Box<[[[i8; 4]; 256]; ANGLE_BINS]>> = OnceLock::new();
    TABLE.get_or_init(|| {
        let mut table = Box::new([[[0i8; 4]; 256]; ANGLE_BINS]);
        for (bin, rotated) in table.iter_mut().enumerate() {
            let angle = bin as f64 * std::f64::consts::TAU / ANGLE_BINS as f64;
            let (sin, cos) = angle.sin_cos();
            let rot = |x: i8, y: i8| {
                let (x, y) = (x as f64, y as f64);
                (
                    (x * cos - y * sin).round() as i8,
                    (x * sin + y * cos).round() as i8,
                )
            };
            for (r, [x1, y1, x2, y2]) in rotated.iter_mut().zip(test_pattern()) {
                let (a, b) = rot(*x1, *y1);
                let (c, d) = rot(*x2, *y2);
                *r = [a, b, c, d];
            }
        }
        table
    })
}

/// 256 intensity comparisons of the smoothed level at the pattern rotated by `angle` (nearest 4° bin).
/// The keypoint lies at least `edge_threshold` ≥ 14 px inside the level, so every sample is in bounds.
fn steered_brief(smoothed: &GrayImage, x: i32, y: i32, angle: f32) -> [u64; 4] {
    let turns = (angle as f64 / std::f64::consts::TAU).rem_euclid(1.0);
    let bin = ((turns * ANGLE_BINS as f64).round() as usize) % ANGLE_BINS;
    let raw = smoothed.as_raw();
    let (w, h) = (smoothed.width() as i32, smoothed.height() as i32);
    let at = |dx: i8, dy: i8| {
        let sx = (x + dx as i32).clamp(0, w - 1);
        let sy = (y + dy as i32).clamp(0, h - 1);
        raw[(sy * w + sx) as usize]
    };
    let mut descriptor = [0u64; 4];
    for (i, [x1, y1, x2, y2]) in rotated_patterns()[bin].iter().enumerate() {
        if at(*x1, *y1) < at(*x2, *y2) {
            descriptor[i / 64] |= 1u64 << (i % 64);
        }
    }
    descriptor
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use image::{Rgb, Rgba, RgbaImage};
    use imageproc::drawing::{draw_filled_circle_mut, draw_filled_rect_mut, draw_polygon_mut};
    use imageproc::point::Point;
    use imageproc::rect::Rect;
    use nalgebra::{Matrix3, Vector3};

    /// Deterministic pseudo-random numbers in [0, 1) for test scenes.
    pub(crate) struct Lcg(pub u64);
    impl Lcg {
        pub(crate) fn next(&mut self) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((self.0 >> 11) as f64) / ((1u64 << 53) as f64)
        }
    }

    /// A textured test picture: a shaded background under a few hundred random filled shapes, slightly
    /// blurred, with mild noise (corners of every size, as in a cluttered photo).
    pub(crate) fn synthetic_scene(width: u32, height: u32, seed: u64) -> RgbImage {
        let mut rng = Lcg(seed);
        let mut img = RgbImage::from_fn(width, height, |x, y| {
            let v = 110.0 + 40.0 * ((x as f64 * 0.013).sin() + (y as f64 * 0.021).cos());
            Rgb([v as u8, (v * 0.9) as u8, (v * 1.1).min(255.0) as u8])
        });
        let area = (width * height) as f64;
        let shapes = (area / 900.0) as usize;
        for _ in 0..shapes {
            let color = Rgb([
                (rng.next() * 255.0) as u8,
                (rng.next() * 255.0) as u8,
                (rng.next() * 255.0) as u8,
            ]);
            let cx = (rng.next() * width as f64) as i32;
            let cy = (rng.next() * height as f64) as i32;
            let size = 4.0 + rng.next() * 28.0;
            match (rng.next() * 3.0) as u32 {
                0 => draw_filled_circle_mut(&mut img, (cx, cy), size as i32 / 2, color),
                1 => draw_filled_rect_mut(
                    &mut img,
                    Rect::at(cx, cy).of_size(size as u32, (4.0 + rng.next() * 28.0) as u32),
                    color,
                ),
                _ => {
                    let mut poly: Vec<Point<i32>> = (0..3)
                        .map(|_| {
                            Point::new(
                                cx + ((rng.next() - 0.5) * 2.0 * size) as i32,
                                cy + ((rng.next() - 0.5) * 2.0 * size) as i32,
                            )
                        })
                        .collect();
                    poly.dedup();
                    if poly.len() == 3 && poly[0] != poly[2] {
                        draw_polygon_mut(&mut img, &poly, color);
                    }
                }
            }
        }
        let mut img = imageproc::filter::gaussian_blur_f32(&img, 0.7);
        for p in img.pixels_mut() {
            let n = ((rng.next() - 0.5) * 6.0) as i32;
            for c in p.0.iter_mut() {
                *c = (*c as i32 + n).clamp(0, 255) as u8;
            }
        }
        img
    }

    /// Bilinear warp in COLMAP pixel coordinates: `out(p) = in(inverse · p)`, white outside the source.
    pub(crate) fn warp(image: &RgbImage, inverse: &Matrix3<f64>, width: u32, height: u32) -> RgbImage {
        RgbImage::from_fn(width, height, |x, y| {
            let q = inverse * Vector3::new(x as f64 + 0.5, y as f64 + 0.5, 1.0);
            let (sx, sy) = (q.x / q.z - 0.5, q.y / q.z - 0.5);
            let (x0, y0) = (sx.floor(), sy.floor());
            if x0 < 0.0 || y0 < 0.0 || x0 + 1.0 >= image.width() as f64 || y0 + 1.0 >= image.height() as f64 {
                return Rgb([255, 255, 255]);
            }
            let (fx, fy) = (sx - x0, sy - y0);
            let (x0, y0) = (x0 as u32, y0 as u32);
            let mut out = [0u8; 3];
            for (c, o) in out.iter_mut().enumerate() {
                let p = |xx: u32, yy: u32| image.get_pixel(xx, yy)[c] as f64;
                let v = (1.0 - fy) * ((1.0 - fx) * p(x0, y0) + fx * p(x0 + 1, y0))
                    + fy * ((1.0 - fx) * p(x0, y0 + 1) + fx * p(x0 + 1, y0 + 1));
                *o = v.round().clamp(0.0, 255.0) as u8;
            }
            Rgb(out)
        })
    }

    /// Similarity about the image centre (COLMAP coordinates): rotation by `degrees`, then scaling.
    pub(crate) fn similarity(
        width: f64,
        height: f64,
        degrees: f64,
        scale: f64,
        out_w: f64,
        out_h: f64,
    ) -> Matrix3<f64> {
        let (s, c) = degrees.to_radians().sin_cos();
        let to_origin = Matrix3::new(1.0, 0.0, -width / 2.0, 0.0, 1.0, -height / 2.0, 0.0, 0.0, 1.0);
        let rot = Matrix3::new(
            scale * c,
            -scale * s,
            0.0,
            scale * s,
            scale * c,
            0.0,
            0.0,
            0.0,
            1.0,
        );
        let back = Matrix3::new(1.0, 0.0, out_w / 2.0, 0.0, 1.0, out_h / 2.0, 0.0, 0.0, 1.0);
        back * rot * to_origin
    }

    /// Fraction of matches whose keypoint in b lies within 3 px (times the level scale) of the warped
    /// keypoint of a, and the number of such matches.
    pub(crate) fn correct_matches(
        a: &Features,
        b: &Features,
        transform: &Matrix3<f64>,
    ) -> (f64, usize, usize) {
        let matches = crate::features::match_features(a, b, &crate::features::MatchParams::default());
        let correct = matches
            .iter()
            .filter(|&&(i, j)| {
                let (ka, kb) = (a.keypoints[i as usize], b.keypoints[j as usize]);
                let p = transform * Vector3::new(ka.x as f64, ka.y as f64, 1.0);
                let tol = 3.0 * 1.2f64.powi(kb.octave as i32);
                ((p.x / p.z - kb.x as f64).powi(2) + (p.y / p.z - kb.y as f64).powi(2)).sqrt() < tol
            })
            .count();
        (
            correct as f64 / matches.len().max(1) as f64,
            correct,
            matches.len(),
        )
    }

    fn repeatability(degrees: f64, scale: f64) -> (f64, usize, usize) {
        let (w, h) = (480u32, 360u32);
        let base = synthetic_scene(w, h, 42);
        // Canvas large enough for the rotated image.
        let (ow, oh) = if (degrees - 90.0).abs() < 1e-9 {
            (h, w)
        } else {
            (w, h)
        };
        let (ow, oh) = (
            (ow as f64 * scale).round() as u32,
            (oh as f64 * scale).round() as u32,
        );
        let t = similarity(w as f64, h as f64, degrees, scale, ow as f64, oh as f64);
        let warped = warp(&base, &t.try_inverse().unwrap(), ow, oh);
        let params = OrbParams {
            n_features: 2000,
            ..Default::default()
        };
        let a = detect_orb(&DynamicImage::ImageRgb8(base), &params);
        let b = detect_orb(&DynamicImage::ImageRgb8(warped), &params);
        assert!(
            a.len() > 1000 && b.len() > 500,
            "{} and {} keypoints",
            a.len(),
            b.len()
        );
        correct_matches(&a, &b, &t)
    }

    #[test]
    fn orb_is_repeatable_under_rotation_and_scale() {
        for (degrees, scale, min_fraction, min_correct) in [
            (0.0, 1.0, 0.99, 1500),
            (30.0, 1.0, 0.9, 500),
            (90.0, 1.0, 0.97, 1200),
            (0.0, 0.7, 0.93, 500),
        ] {
            assert_repeatable(
                degrees,
                scale,
                repeatability(degrees, scale),
                min_fraction,
                min_correct,
            );
        }
    }

    /// Prints and checks a [`correct_matches`] result under a rotation by `degrees` and a `scale`.
    pub(crate) fn assert_repeatable(
        degrees: f64,
        scale: f64,
        (fraction, correct, total): (f64, usize, usize),
        min_fraction: f64,
        min_correct: usize,
    ) {
        crate::errln!(
            "rotation {degrees}°, scale {scale}: {correct} of {total} matches correct ({fraction:.3})"
        );
        assert!(
            fraction >= min_fraction && correct >= min_correct,
            "rotation {degrees}°, scale {scale}: {correct} of {total} correct"
        );
    }

    #[test]
    fn keypoints_are_in_original_pixels_with_colmap_centres_and_spread_out() {
        let (w, h) = (480u32, 360u32);
        let f = detect_orb(
            &DynamicImage::ImageRgb8(synthetic_scene(w, h, 7)),
            &OrbParams::default(),
        );
        assert_eq!((f.width, f.height), (w, h));
        assert_eq!(f.keypoints.len(), f.descriptors.len());
        assert_eq!(f.keypoints.len(), f.colors.len());
        assert!(f.len() <= OrbParams::default().n_features);
        // Level-0 keypoints sit on pixel centres (k + 0.5).
        for kp in f.keypoints.iter().filter(|k| k.octave == 0) {
            assert_eq!(kp.x.fract(), 0.5);
            assert_eq!(kp.y.fract(), 0.5);
        }
        let octaves: std::collections::BTreeSet<u8> = f.keypoints.iter().map(|k| k.octave).collect();
        assert!(octaves.len() >= 6, "levels used: {octaves:?}");
        for kp in &f.keypoints {
            assert!(kp.x > 0.0 && kp.x < w as f32 && kp.y > 0.0 && kp.y < h as f32);
            assert!(kp.angle.is_finite() && kp.angle.abs() <= std::f32::consts::PI + 1e-6);
        }
        // Even spread: every cell of a 4×3 grid inside the border gets keypoints.
        let mut counts = [0usize; 12];
        for kp in &f.keypoints {
            let cx = ((kp.x / w as f32 * 4.0) as usize).min(3);
            let cy = ((kp.y / h as f32 * 3.0) as usize).min(2);
            counts[cy * 4 + cx] += 1;
        }
        let (min, max) = (*counts.iter().min().unwrap(), *counts.iter().max().unwrap());
        assert!(min * 4 > max, "uneven spread {counts:?}");
        // Deterministic.
        let again = detect_orb(
            &DynamicImage::ImageRgb8(synthetic_scene(w, h, 7)),
            &OrbParams::default(),
        );
        assert_eq!(f.descriptors, again.descriptors);
        assert_eq!(f.keypoints, again.keypoints);
    }

    #[test]
    fn orientation_follows_the_image_rotation() {
        // A bright blob right of a corner: the centroid angle points along +x; rotating the picture by 90°
        // (clockwise on screen with y down) turns it to +y.
        let mut img = GrayImage::from_pixel(64, 64, Luma([20]));
        for y in 24..40 {
            for x in 32..48 {
                img.put_pixel(x, y, Luma([220]));
            }
        }
        let a = intensity_centroid_angle(&img, 32, 32);
        assert!(a.abs() < 0.1, "angle {a}");
        let rotated = image::imageops::rotate90(&img);
        // rotate90 maps (x, y) to (h - 1 - y, x): the centre (32, 32) goes to (31, 32).
        let b = intensity_centroid_angle(&rotated, 31, 32);
        assert!((b - std::f32::consts::FRAC_PI_2).abs() < 0.1, "angle {b}");
    }

    #[test]
    fn test_pattern_is_fixed_and_fits_the_patch() {
        let p = test_pattern();
        for [x1, y1, x2, y2] in p {
            for (x, y) in [(*x1 as i32, *y1 as i32), (*x2 as i32, *y2 as i32)] {
                assert!(x * x + y * y <= 13 * 13);
            }
        }
        let distinct: std::collections::BTreeSet<[i8; 4]> = p.iter().copied().collect();
        assert_eq!(distinct.len(), 256);
        // Every bit of the descriptor varies over a textured image (no constant tests).
        let f = detect_orb(
            &DynamicImage::ImageRgb8(synthetic_scene(320, 240, 3)),
            &OrbParams::default(),
        );
        let mut ones = [0usize; 256];
        let Descriptors::Orb(descriptors) = &f.descriptors else {
            panic!("ORB features carry ORB descriptors")
        };
        for d in descriptors {
            for (bit, o) in ones.iter_mut().enumerate() {
                *o += ((d[bit / 64] >> (bit % 64)) & 1) as usize;
            }
        }
        let n = f.len();
        // Steering biases some tests (Rublee et al. §4.2), but none may be nearly constant.
        assert!(
            ones.iter().all(|&o| o > n * 3 / 100 && o < n * 97 / 100),
            "bit frequencies {ones:?}"
        );
    }

    #[test]
    fn transparent_background_gives_no_keypoints_and_colours_are_composited() {
        let (w, h) = (320u32, 240u32);
        let texture = synthetic_scene(w, h, 5);
        let mut rng = Lcg(9);
        // Left half opaque texture; right half transparent with noisy colour underneath.
        let rgba = RgbaImage::from_fn(w, h, |x, y| {
            if x < w / 2 {
                let p = texture.get_pixel(x, y);
                Rgba([p[0], p[1], p[2], 255])
            } else {
                let v = (rng.next() * 255.0) as u8;
                Rgba([v, 255 - v, v / 2, 0])
            }
        });
        let f = detect_orb(&DynamicImage::ImageRgba8(rgba), &OrbParams::default());
        assert!(f.len() > 200, "{} keypoints", f.len());
        for (kp, c) in f.keypoints.iter().zip(&f.colors) {
            // 19 px border plus the 1.2^7 level scale at the half boundary.
            assert!(
                kp.x < (w / 2) as f32 + 4.0,
                "keypoint at x = {} on the transparent half",
                kp.x
            );
            if kp.x < (w / 2) as f32 - 1.0 {
                let p = texture.get_pixel(kp.x as u32, kp.y as u32);
                assert_eq!(*c, [p[0], p[1], p[2]]);
            }
        }
    }

    #[test]
    fn silhouette_rejection_keeps_keypoints_away_from_transparent_pixels() {
        let (w, h) = (320u32, 240u32);
        let texture = synthetic_scene(w, h, 5);
        // An opaque disc of radius 90 on a transparent background.
        let rgba = RgbaImage::from_fn(w, h, |x, y| {
            let p = texture.get_pixel(x, y);
            let r2 = (x as f32 - 160.0).powi(2) + (y as f32 - 120.0).powi(2);
            Rgba([p[0], p[1], p[2], if r2 < 90.0 * 90.0 { 255 } else { 0 }])
        });
        let image = DynamicImage::ImageRgba8(rgba);
        let all = detect_orb(&image, &OrbParams::default());
        let inner = detect_orb(
            &image,
            &OrbParams {
                reject_silhouette: true,
                ..Default::default()
            },
        );
        let radius = |k: &Keypoint| ((k.x - 160.0).powi(2) + (k.y - 120.0).powi(2)).sqrt();
        assert!(
            all.keypoints.iter().any(|k| (radius(k) - 90.0).abs() < 2.0),
            "the rim gives corners"
        );
        assert!(inner.len() > 100);
        for k in &inner.keypoints {
            let margin = 4.0 * 1.2f32.powi(k.octave as i32);
            assert!(
                radius(k) < 90.0 - margin + 1.5,
                "keypoint at radius {} (octave {})",
                radius(k),
                k.octave
            );
        }
    }

    #[test]
    fn tiny_blank_and_empty_images_give_no_features() {
        let params = OrbParams::default();
        for (w, h) in [(0, 0), (1, 1), (10, 10), (45, 400), (400, 45)] {
            let f = detect_orb(&DynamicImage::new_rgb8(w, h), &params);
            assert!(f.is_empty(), "{w}×{h}");
            assert_eq!((f.width, f.height), (w, h));
        }
        let blank = DynamicImage::ImageLuma8(GrayImage::from_pixel(300, 200, Luma([128])));
        assert!(detect_orb(&blank, &params).is_empty());
        let none = OrbParams {
            n_features: 0,
            ..Default::default()
        };
        assert!(detect_orb(&DynamicImage::ImageRgb8(synthetic_scene(100, 100, 1)), &none).is_empty());
    }

    #[test]
    fn level_quotas_add_up() {
        let q = level_quotas(4000, 1.2, 8);
        assert_eq!(q.iter().sum::<usize>(), 4000);
        assert!(q.windows(2).all(|w| w[0] >= w[1]), "{q:?}");
        assert_eq!(level_quotas(5, 1.2, 8).iter().sum::<usize>(), 5);
    }
}
