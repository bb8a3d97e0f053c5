//! Affine-simulated SIFT (ASIFT, Morel and Yu 2009): SIFT on views of the image tilted by the camera
//! latitudes that SIFT itself does not cover, so that two photos 40° or more apart still share matches.
//!
//! Each simulated view rotates the image by a longitude φ, blurs it along x by `0.8 √(t² − 1)` (the
//! anti-aliasing of the paper) and compresses x by the tilt `t`; its keypoints are mapped back to the
//! original image. The tilts are √2 and 2 (latitudes 45° and 60°) with longitudes every 72°/t, nine views,
//! which with SIFT's own tolerance covers viewpoint changes up to about 75°. The cost is about nine
//! times a SIFT extraction and a matching nine times larger, so it is meant for the images that plain
//! SIFT could not place.

use image::{DynamicImage, GrayImage, Luma};
use rayon::prelude::*;

use super::orb::{Descriptors, Features, Keypoint, composite_on_white};
use super::sift::{SiftParams, detect_sift};

/// The tilts simulated by [`detect_affine_sift`] (the paper's √2 geometric series, without the
/// untilted view, which plain SIFT gives).
pub const TILTS: [f32; 2] = [std::f32::consts::SQRT_2, 2.0];

/// A simulated view: `output = S_t R_φ (p − c) + c_view`, with `S_t = diag(1/t, 1)`.
#[derive(Clone, Copy, Debug)]
struct AffineView {
    tilt: f32,
    /// Longitude φ in radians.
    longitude: f32,
}

impl AffineView {
    /// Every view of the tilts in `tilts`: longitudes 0, 72°/t, 2·72°/t, … below 180°.
    fn all(tilts: &[f32]) -> Vec<AffineView> {
        let mut views = Vec::new();
        for &tilt in tilts {
            let step = 72f32.to_radians() / tilt;
            let mut longitude = 0.0;
            while longitude < std::f32::consts::PI - 1e-4 {
                views.push(AffineView { tilt, longitude });
                longitude += step;
            }
        }
        views
    }

    /// `R_φ` applied to the vector `(x, y)`.
    fn rotate(&self, [x, y]: [f32; 2]) -> [f32; 2] {
        let (s, c) = self.longitude.sin_cos();
        [c * x - s * y, s * x + c * y]
    }

    /// `R_φᵀ` applied to the vector `(x, y)`.
    fn unrotate(&self, [x, y]: [f32; 2]) -> [f32; 2] {
        let (s, c) = self.longitude.sin_cos();
        [c * x + s * y, -s * x + c * y]
    }
}

/// The rotated canvas of one view: the image turned by φ inside its bounding box, with that box's size.
struct Canvas {
    width: usize,
    height: usize,
    /// Half the canvas size: where the image centre lands.
    centre: [f32; 2],
}

impl Canvas {
    fn of(view: &AffineView, width: f32, height: f32) -> Canvas {
        let corners = [[-1.0, -1.0], [1.0, -1.0], [-1.0, 1.0], [1.0, 1.0]]
            .map(|[sx, sy]| view.rotate([sx * width / 2.0, sy * height / 2.0]));
        let half_w = corners.iter().map(|c| c[0].abs()).fold(0.0, f32::max);
        let half_h = corners.iter().map(|c| c[1].abs()).fold(0.0, f32::max);
        let (w, h) = ((2.0 * half_w).ceil() as usize, (2.0 * half_h).ceil() as usize);
        Canvas {
            width: w.max(1),
            height: h.max(1),
            centre: [w as f32 / 2.0, h as f32 / 2.0],
        }
    }
}

/// Bilinear sample of `gray` at continuous position `(x, y)` (pixel centres at +0.5), `None` outside.
fn sample(gray: &GrayImage, x: f32, y: f32) -> Option<f32> {
    let (w, h) = (gray.width() as f32, gray.height() as f32);
    if !(0.0..=w).contains(&x) || !(0.0..=h).contains(&y) {
        return None;
    }
    let (fx, fy) = ((x - 0.5).clamp(0.0, w - 1.0), (y - 0.5).clamp(0.0, h - 1.0));
    let (x0, y0) = (fx.floor() as u32, fy.floor() as u32);
    let (x1, y1) = ((x0 + 1).min(gray.width() - 1), (y0 + 1).min(gray.height() - 1));
    let (ax, ay) = (fx - x0 as f32, fy - y0 as f32);
    let v = |x: u32, y: u32| f32::from(gray.get_pixel(x, y)[0]);
    let top = v(x0, y0) * (1.0 - ax) + v(x1, y0) * ax;
    let bottom = v(x0, y1) * (1.0 - ax) + v(x1, y1) * ax;
    Some(top * (1.0 - ay) + bottom * ay)
}

/// The simulated image of `view`: rotated into its canvas (white outside the photo), blurred along x and
/// compressed by the tilt.
fn simulate(gray: &GrayImage, view: &AffineView, canvas: &Canvas) -> GrayImage {
    let (w, h) = (gray.width() as f32, gray.height() as f32);
    let mut rotated = vec![255.0f32; canvas.width * canvas.height];
    rotated
        .par_chunks_mut(canvas.width)
        .enumerate()
        .for_each(|(y, row)| {
            for (x, out) in row.iter_mut().enumerate() {
                let q = [
                    x as f32 + 0.5 - canvas.centre[0],
                    y as f32 + 0.5 - canvas.centre[1],
                ];
                let p = view.unrotate(q);
                if let Some(v) = sample(gray, p[0] + w / 2.0, p[1] + h / 2.0) {
                    *out = v;
                }
            }
        });
    let sigma = 0.8 * (view.tilt * view.tilt - 1.0).max(0.0).sqrt();
    let radius = (4.0 * sigma).ceil() as isize;
    let kernel: Vec<f32> = (-radius..=radius)
        .map(|d| (-(d * d) as f32 / (2.0 * sigma * sigma)).exp())
        .collect();
    let norm: f32 = kernel.iter().sum();
    let out_w = ((canvas.width as f32 / view.tilt).ceil() as usize).max(1);
    let mut out = GrayImage::new(out_w as u32, canvas.height as u32);
    let rows: Vec<Vec<u8>> = rotated
        .par_chunks(canvas.width)
        .map(|row| {
            let last = row.len() as isize - 1;
            let blurred: Vec<f32> = (0..row.len() as isize)
                .map(|x| {
                    let sum: f32 = kernel
                        .iter()
                        .zip(-radius..=radius)
                        .map(|(k, d)| k * row[(x + d).clamp(0, last) as usize])
                        .sum();
                    sum / norm
                })
                .collect();
            (0..out_w)
                .map(|i| {
                    // Output pixel centre i + 0.5 sits at t (i + 0.5) on the canvas row.
                    let x = ((i as f32 + 0.5) * view.tilt - 0.5).clamp(0.0, last as f32);
                    let x0 = x.floor() as usize;
                    let x1 = (x0 + 1).min(last as usize);
                    let a = x - x0 as f32;
                    (blurred[x0] * (1.0 - a) + blurred[x1] * a)
                        .round()
                        .clamp(0.0, 255.0) as u8
                })
                .collect()
        })
        .collect();
    for (y, row) in rows.iter().enumerate() {
        for (x, &v) in row.iter().enumerate() {
            out.put_pixel(x as u32, y as u32, Luma([v]));
        }
    }
    out
}

/// SIFT features of the tilted views of `image` (for `tilts`, see [`TILTS`]), their keypoints in the
/// original image's pixels. The untilted view is not included: append these to the image's plain SIFT
/// features. A keypoint whose support (3σ around it in its view) leaves the photo is dropped, so the
/// canvas border makes no features. `angle` is the keypoint's orientation and `response` its scale, both
/// carried back to the original image through the view's affine map (its mean scale for `response`).
pub fn detect_affine_sift(image: &DynamicImage, params: &SiftParams, tilts: &[f32]) -> Features {
    if let Some((small, sx, sy)) = super::shrunk_for_features(image, params.max_image_size) {
        return detect_affine_sift(&small, params, tilts).in_original(image.width(), image.height(), sx, sy);
    }
    let (rgb, gray) = composite_on_white(image);
    let (w, h) = (image.width() as f32, image.height() as f32);
    let views = AffineView::all(tilts);
    let per_view: Vec<(Vec<Keypoint>, Vec<super::sift::SiftDescriptor>)> = views
        .iter()
        .map(|view| {
            let canvas = Canvas::of(view, w, h);
            let simulated = simulate(&gray, view, &canvas);
            let (keypoints, descriptors) = detect_sift(&simulated, params);
            // Output position → original position.
            let back = |[x, y]: [f32; 2]| {
                let p = view.unrotate([x * view.tilt - canvas.centre[0], y - canvas.centre[1]]);
                [p[0] + w / 2.0, p[1] + h / 2.0]
            };
            let inside = |[x, y]: [f32; 2]| (0.0..w).contains(&x) && (0.0..h).contains(&y);
            keypoints
                .iter()
                .zip(descriptors)
                .filter_map(|(k, d)| {
                    let r = 3.0 * k.scale;
                    let support = [[-r, -r], [r, -r], [-r, r], [r, r]];
                    if !support.iter().all(|[dx, dy]| inside(back([k.x + dx, k.y + dy]))) {
                        return None;
                    }
                    let [x, y] = back([k.x, k.y]);
                    let (s, c) = k.orientation.sin_cos();
                    let dir = view.unrotate([c * view.tilt, s]);
                    let keypoint = Keypoint {
                        x,
                        y,
                        octave: 0,
                        angle: dir[1].atan2(dir[0]),
                        response: k.scale * view.tilt.sqrt(),
                    };
                    Some((keypoint, d))
                })
                .unzip()
        })
        .collect();
    let mut keypoints = Vec::new();
    let mut descriptors = Vec::new();
    for (k, d) in per_view {
        keypoints.extend(k);
        descriptors.extend(d);
    }
    let colors = keypoints
        .iter()
        .map(|k| {
            let px = (k.x.max(0.0) as u32).min(rgb.width() - 1);
            let py = (k.y.max(0.0) as u32).min(rgb.height() - 1);
            rgb.get_pixel(px, py).0
        })
        .collect();
    Features {
        width: image.width(),
        height: image.height(),
        keypoints,
        descriptors: Descriptors::Sift(descriptors),
        colors,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A textured test image: smooth blobs of several sizes, so SIFT finds keypoints at several scales.
    fn texture(w: u32, h: u32) -> GrayImage {
        let blobs: Vec<(f32, f32, f32, f32)> = (0..60)
            .map(|k| {
                let k = k as f32;
                let x = (k * 37.3) % w as f32;
                let y = (k * 91.7) % h as f32;
                (
                    x,
                    y,
                    3.0 + (k * 1.7) % 9.0,
                    if (k as u32).is_multiple_of(2) { 1.0 } else { -1.0 },
                )
            })
            .collect();
        GrayImage::from_fn(w, h, |x, y| {
            let v: f32 = blobs
                .iter()
                .map(|&(bx, by, s, sign)| {
                    let d2 = (x as f32 - bx).powi(2) + (y as f32 - by).powi(2);
                    sign * 90.0 * (-d2 / (2.0 * s * s)).exp()
                })
                .sum();
            Luma([(128.0 + v).clamp(0.0, 255.0) as u8])
        })
    }

    #[test]
    fn views_cover_the_longitudes_of_each_tilt() {
        let views = AffineView::all(&TILTS);
        // √2: 0, 50.9, 101.8, 152.7; 2: 0, 36, 72, 108, 144.
        assert_eq!(views.len(), 9);
        assert!(views.iter().all(|v| v.longitude < std::f32::consts::PI));
    }

    /// The keypoints mapped back land where the same blob is in the original: every simulated keypoint
    /// is compared with the position of the brightest or darkest pixel nearby in the original, which
    /// for a blob is its centre.
    #[test]
    fn keypoints_map_back_to_the_original_image() {
        let (w, h) = (240, 180);
        let gray = texture(w, h);
        let image = DynamicImage::ImageLuma8(gray.clone());
        let params = SiftParams::default();
        let features = detect_affine_sift(&image, &params, &TILTS);
        assert!(features.len() > 50, "{} keypoints", features.len());
        assert_eq!(features.keypoints.len(), features.colors.len());
        let plain = super::super::sift::detect_sift_features(&image, &params);
        // Each affine keypoint of a small blob lies within 2 px of a plain keypoint (the same blob seen
        // untilted): a wrong back-mapping would put them anywhere.
        let small: Vec<&Keypoint> = features.keypoints.iter().filter(|k| k.response < 6.0).collect();
        assert!(small.len() > 20, "{} small keypoints", small.len());
        let near = small
            .iter()
            .filter(|k| {
                plain
                    .keypoints
                    .iter()
                    .any(|p| (p.x - k.x).powi(2) + (p.y - k.y).powi(2) < 4.0)
            })
            .count();
        assert!(
            near * 10 >= small.len() * 8,
            "{near} of {} near a plain keypoint",
            small.len()
        );
        assert!(
            features
                .keypoints
                .iter()
                .all(|k| k.x >= 0.0 && k.x < w as f32 && k.y >= 0.0 && k.y < h as f32)
        );
    }
}
