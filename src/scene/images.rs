//! The pixels of a scene's views: photos decoded upright, composited on the background, resized to the
//! camera and undistorted to the ideal pinhole the rasterizer renders.

use std::path::Path;

use anyhow::Result;
use image::metadata::Orientation;
use serde::{Deserialize, Serialize};

use crate::camera::Camera;

/// Lens distortion still present in an image: COLMAP's perspective camera models, each as the map
/// from a ray's ideal normalised coordinates (`x/z`, `y/z`) to the distorted ones, with COLMAP's
/// parameter names. SIMPLE_PINHOLE and PINHOLE have none; SIMPLE_RADIAL_FISHEYE, RADIAL_FISHEYE,
/// SIMPLE_FISHEYE and FISHEYE are [`Distortion::OpencvFisheye`] with fewer coefficients, SIMPLE_DIVISION
/// is [`Distortion::Division`] with one focal length.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "model", rename_all = "SCREAMING_SNAKE_CASE")]
pub enum Distortion {
    SimpleRadial {
        k1: f64,
    },
    Radial {
        k1: f64,
        k2: f64,
    },
    Opencv {
        k1: f64,
        k2: f64,
        p1: f64,
        p2: f64,
    },
    /// OPENCV with OpenCV's rational radial factor `(1 + k1 r² + k2 r⁴ + k3 r⁶) / (1 + k4 r² + k5 r⁴ + k6 r⁶)`.
    FullOpencv {
        k1: f64,
        k2: f64,
        p1: f64,
        p2: f64,
        k3: f64,
        k4: f64,
        k5: f64,
        k6: f64,
    },
    /// Devernay and Faugeras' field-of-view model: radius `r` is imaged at `atan(2 r tan(ω/2)) / ω`.
    Fov {
        omega: f64,
    },
    /// The equidistant fisheye of OpenCV and COLMAP: the ray's angle θ is imaged at
    /// `θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸)`.
    OpencvFisheye {
        k1: f64,
        k2: f64,
        k3: f64,
        k4: f64,
    },
    /// The equidistant fisheye's point `θ (x, y) / r` moved by four radial terms in θ², OPENCV's
    /// tangential terms and a thin prism (`sx1 θ²`, `sy1 θ²`).
    ThinPrismFisheye {
        k1: f64,
        k2: f64,
        p1: f64,
        p2: f64,
        k3: f64,
        k4: f64,
        sx1: f64,
        sy1: f64,
    },
    /// Project Aria's FISHEYE624: the equidistant point scaled by `1 + k0 θ² + … + k5 θ¹²`, then
    /// tangential (`p0`, `p1`) and thin-prism terms (`s0 r² + s1 r⁴`, `s2 r² + s3 r⁴`) on the result.
    RadTanThinPrismFisheye {
        k0: f64,
        k1: f64,
        k2: f64,
        k3: f64,
        k4: f64,
        k5: f64,
        p0: f64,
        p1: f64,
        s0: f64,
        s1: f64,
        s2: f64,
        s3: f64,
    },
    /// Fitzgibbon's division model: the ideal point is the distorted one divided by `1 + k r_d²`.
    Division {
        k: f64,
    },
    /// The enhanced unified camera model: `(x, y) / (α √(β r² + 1) + 1 − α)`.
    Eucm {
        alpha: f64,
        beta: f64,
    },
}

/// A ray's ideal normalised coordinates turned into the equidistant fisheye's, `θ (x, y) / r` with
/// `θ = atan r` (COLMAP's `FisheyeFromNormal`).
fn equidistant([x, y]: [f64; 2]) -> [f64; 2] {
    let r = x.hypot(y);
    if r > f64::EPSILON {
        let s = r.atan() / r;
        [x * s, y * s]
    } else {
        [x, y]
    }
}

/// OPENCV's tangential terms at `[x, y]`, `r2 = x² + y²`.
fn tangential(p1: f64, p2: f64, [x, y]: [f64; 2], r2: f64) -> [f64; 2] {
    [
        2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
        p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
    ]
}

impl Distortion {
    /// Project Aria's FISHEYE624, COLMAP's RAD_TAN_THIN_PRISM_FISHEYE, from its coefficients in the order
    /// both write them: `[k0 … k5, p0, p1, s0 … s3]`.
    pub fn rad_tan_thin_prism_fisheye(
        [k0, k1, k2, k3, k4, k5, p0, p1, s0, s1, s2, s3]: [f64; 12],
    ) -> Distortion {
        Distortion::RadTanThinPrismFisheye {
            k0,
            k1,
            k2,
            k3,
            k4,
            k5,
            p0,
            p1,
            s0,
            s1,
            s2,
            s3,
        }
    }

    /// True when every coefficient is zero (an ideal pinhole).
    pub fn is_zero(&self) -> bool {
        match *self {
            Distortion::SimpleRadial { k1 } => k1 == 0.0,
            Distortion::Radial { k1, k2 } => k1 == 0.0 && k2 == 0.0,
            Distortion::Opencv { k1, k2, p1, p2 } => [k1, k2, p1, p2] == [0.0; 4],
            Distortion::FullOpencv {
                k1,
                k2,
                p1,
                p2,
                k3,
                k4,
                k5,
                k6,
            } => [k1, k2, p1, p2, k3, k4, k5, k6] == [0.0; 8],
            Distortion::Fov { omega } => omega == 0.0,
            Distortion::Division { k } => k == 0.0,
            Distortion::Eucm { alpha, .. } => alpha == 0.0,
            // θ is not tan θ: a fisheye without coefficients is still no pinhole.
            Distortion::OpencvFisheye { .. }
            | Distortion::ThinPrismFisheye { .. }
            | Distortion::RadTanThinPrismFisheye { .. } => false,
        }
    }

    /// The distorted normalised coordinates of the ideal ones `[x, y]`, as COLMAP's `ImgFromCam`
    /// computes them; NaN where the model images no such ray (the division model with k > 0 and
    /// the EUCM beyond their reach).
    pub fn distort(&self, [x, y]: [f64; 2]) -> [f64; 2] {
        let r2 = x * x + y * y;
        match *self {
            Distortion::SimpleRadial { k1 } => crate::geometry::distortion::distort(k1, [x, y]),
            Distortion::Radial { k1, k2 } => {
                let d = 1.0 + k1 * r2 + k2 * r2 * r2;
                [x * d, y * d]
            }
            Distortion::Opencv { k1, k2, p1, p2 } => {
                let d = 1.0 + k1 * r2 + k2 * r2 * r2;
                let [tx, ty] = tangential(p1, p2, [x, y], r2);
                [x * d + tx, y * d + ty]
            }
            Distortion::FullOpencv {
                k1,
                k2,
                p1,
                p2,
                k3,
                k4,
                k5,
                k6,
            } => {
                let d = (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)));
                let [tx, ty] = tangential(p1, p2, [x, y], r2);
                [x * d + tx, y * d + ty]
            }
            Distortion::Fov { omega } => {
                // COLMAP's factor, with its series where the closed form loses precision.
                const EPSILON: f64 = 1e-4;
                let omega2 = omega * omega;
                let factor = if omega2 < EPSILON {
                    omega2 * r2 / 3.0 - omega2 / 12.0 + 1.0
                } else if r2 < EPSILON {
                    let t = (omega / 2.0).tan();
                    -2.0 * t * (4.0 * r2 * t * t - 3.0) / (3.0 * omega)
                } else {
                    let r = r2.sqrt();
                    (r * 2.0 * (omega / 2.0).tan()).atan() / (r * omega)
                };
                [x * factor, y * factor]
            }
            Distortion::OpencvFisheye { k1, k2, k3, k4 } => {
                let [u, v] = equidistant([x, y]);
                let t2 = u * u + v * v;
                let d = 1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)));
                [u * d, v * d]
            }
            Distortion::ThinPrismFisheye {
                k1,
                k2,
                p1,
                p2,
                k3,
                k4,
                sx1,
                sy1,
            } => {
                let [u, v] = equidistant([x, y]);
                let t2 = u * u + v * v;
                let d = 1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)));
                let [tx, ty] = tangential(p1, p2, [u, v], t2);
                [u * d + tx + sx1 * t2, v * d + ty + sy1 * t2]
            }
            Distortion::RadTanThinPrismFisheye {
                k0,
                k1,
                k2,
                k3,
                k4,
                k5,
                p0,
                p1,
                s0,
                s1,
                s2,
                s3,
            } => {
                let [u, v] = equidistant([x, y]);
                let t2 = u * u + v * v;
                let d = 1.0 + t2 * (k0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * (k4 + t2 * k5)))));
                let [a, b] = [u * d, v * d];
                let s2r = a * a + b * b;
                // Aria's p0 multiplies what OpenCV's p2 does.
                let [tx, ty] = tangential(p1, p0, [a, b], s2r);
                let s4r = s2r * s2r;
                [a + tx + s0 * s2r + s1 * s4r, b + ty + s2 * s2r + s3 * s4r]
            }
            Distortion::Division { k } => {
                // The distorted radius solves k r r_d² − r_d + r = 0 (COLMAP's root of the quadratic).
                let disc = 1.0 - 4.0 * r2 * k;
                if disc < 0.0 {
                    return [f64::NAN; 2];
                }
                let s = 2.0 / (1.0 + disc.sqrt());
                [x * s, y * s]
            }
            Distortion::Eucm { alpha, beta } => {
                let rho2 = beta * r2 + 1.0;
                if rho2 < 0.0 {
                    return [f64::NAN; 2];
                }
                let den = alpha * rho2.sqrt() + 1.0 - alpha;
                if den <= 0.0 {
                    return [f64::NAN; 2];
                }
                [x / den, y / den]
            }
        }
    }

    /// The ideal normalised coordinates whose distortion is `[xd, yd]`, found as COLMAP's iterative
    /// undistortion finds them: Newton's method from the distorted point with a numerical Jacobian
    /// (SIMPLE_RADIAL by Newton on the radius alone, the division model in closed form). `None` where it
    /// does not converge, as beyond the radius up to which the model is invertible.
    pub fn undistort(&self, [xd, yd]: [f64; 2]) -> Option<[f64; 2]> {
        let exact = |[x, y]: [f64; 2]| {
            let [rx, ry] = self.distort([x, y]);
            ((rx - xd).hypot(ry - yd) <= 1e-9 * (1.0 + xd.hypot(yd))).then_some([x, y])
        };
        match *self {
            Distortion::SimpleRadial { k1 } => {
                return exact(crate::geometry::distortion::undistort(k1, [xd, yd]));
            }
            Distortion::Division { k } => {
                let d = 1.0 + k * (xd * xd + yd * yd);
                return exact([xd / d, yd / d]);
            }
            _ => {}
        }
        // The Jacobian by central differences: the models are smooth where they are invertible and a
        // step of 1e-7 keeps its error far below the tolerance.
        const H: f64 = 1e-7;
        let mut p = [xd, yd];
        for _ in 0..50 {
            let [dx, dy] = self.distort(p);
            let (ex, ey) = (dx - xd, dy - yd);
            if ex.hypot(ey) <= 1e-12 * (1.0 + xd.hypot(yd)) {
                return Some(p);
            }
            let column = |k: usize| {
                let (mut a, mut b) = (p, p);
                a[k] += H;
                b[k] -= H;
                let (fa, fb) = (self.distort(a), self.distort(b));
                [(fa[0] - fb[0]) / (2.0 * H), (fa[1] - fb[1]) / (2.0 * H)]
            };
            let ([j00, j10], [j01, j11]) = (column(0), column(1));
            let det = j00 * j11 - j01 * j10;
            if det.is_nan() || det.abs() <= 1e-12 {
                return None;
            }
            p = [
                p[0] - (j11 * ex - j01 * ey) / det,
                p[1] - (-j10 * ex + j00 * ey) / det,
            ];
            if !(p[0].is_finite() && p[1].is_finite()) {
                return None;
            }
        }
        None
    }

    /// The pixel where the ideal pinhole `camera` sees what the camera with this distortion sees at
    /// `pixel` (the keypoint moved into the undistorted image); `None` where [`Self::undistort`] is.
    pub fn undistort_pixel(&self, camera: &Camera, [u, v]: [f64; 2]) -> Option<[f64; 2]> {
        let [fx, fy, cx, cy] = [camera.fx, camera.fy, camera.cx, camera.cy].map(f64::from);
        let [x, y] = self.undistort([(u - cx) / fx, (v - cy) / fy])?;
        Some([fx * x + cx, fy * y + cy])
    }
}

/// The image an ideal pinhole `camera` would have taken, from `image` (at the camera's size) taken
/// through `distortion`: each pixel centre is distorted into the source and sampled bilinearly
/// (clamped at the borders), as COLMAP's image undistorter does with the camera kept; black where the
/// lens images no such ray.
pub fn undistort_image(
    image: &image::Rgb32FImage,
    camera: &Camera,
    distortion: &Distortion,
) -> image::Rgb32FImage {
    undistort_image_to(image, camera, distortion, camera)
}

/// [`undistort_image`] into the image of another pinhole of the same pose, `pinhole` (such as
/// [`undistorted_camera`]'s), at its size.
pub fn undistort_image_to(
    image: &image::Rgb32FImage,
    camera: &Camera,
    distortion: &Distortion,
    pinhole: &Camera,
) -> image::Rgb32FImage {
    let (w, h) = image.dimensions();
    let [fx, fy, cx, cy] = [camera.fx, camera.fy, camera.cx, camera.cy].map(f64::from);
    let [px, py, pcx, pcy] = [pinhole.fx, pinhole.fy, pinhole.cx, pinhole.cy].map(f64::from);
    let sample = |u: f64, v: f64| -> [f32; 3] {
        // Pixel (i, j) has its centre at (i + 0.5, j + 0.5).
        let (x, y) = (
            (u - 0.5).clamp(0.0, (w - 1) as f64),
            (v - 0.5).clamp(0.0, (h - 1) as f64),
        );
        let (x0, y0) = (x.floor() as u32, y.floor() as u32);
        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
        let (ax, ay) = ((x - f64::from(x0)) as f32, (y - f64::from(y0)) as f32);
        let p = |i, j| image.get_pixel(i, j).0;
        let (a, b, c, d) = (p(x0, y0), p(x1, y0), p(x0, y1), p(x1, y1));
        std::array::from_fn(|k| {
            let top = a[k] + ax * (b[k] - a[k]);
            let bottom = c[k] + ax * (d[k] - c[k]);
            top + ay * (bottom - top)
        })
    };
    image::Rgb32FImage::from_fn(pinhole.width, pinhole.height, |i, j| {
        let [xd, yd] = distortion.distort([(f64::from(i) + 0.5 - pcx) / px, (f64::from(j) + 0.5 - pcy) / py]);
        if !(xd.is_finite() && yd.is_finite()) {
            return image::Rgb([0.0; 3]);
        }
        image::Rgb(sample(fx * xd + cx, fy * yd + cy))
    })
}

/// COLMAP's `UndistortCamera` at its image undistorter's defaults (`blank_pixels` 0, the scale within
/// [0.2, 2]): the pinhole of `camera`'s focal length and pose whose every pixel the photo holds. Its
/// size is the photo's scaled to fit inside the photo's undistorted border (smaller for a pincushion
/// lens, larger for a barrel lens), its principal point scaled with it.
pub fn undistorted_camera(camera: &Camera, distortion: &Distortion) -> Camera {
    if distortion.is_zero() {
        return *camera;
    }
    let (w, h) = (f64::from(camera.width), f64::from(camera.height));
    let [fx, fy, cx, cy] = [camera.fx, camera.fy, camera.cx, camera.cy].map(f64::from);
    // Where the pinhole of the same focal length and principal point sees the photo's pixel (u, v).
    let undistorted = |u: f64, v: f64| {
        let [x, y] = distortion.undistort([(u - cx) / fx, (v - cy) / fy])?;
        Some([fx * x + cx, fy * y + cy])
    };
    // The innermost point of each border.
    let (mut left, mut right, mut top, mut bottom) = (f64::MIN, f64::MAX, f64::MIN, f64::MAX);
    for y in 0..camera.height {
        let v = f64::from(y) + 0.5;
        if let Some([u, _]) = undistorted(0.5, v) {
            left = left.max(u);
        }
        if let Some([u, _]) = undistorted(w - 0.5, v) {
            right = right.min(u);
        }
    }
    for x in 0..camera.width {
        let u = f64::from(x) + 0.5;
        if let Some([_, v]) = undistorted(u, 0.5) {
            top = top.max(v);
        }
        if let Some([_, v]) = undistorted(u, h - 0.5) {
            bottom = bottom.min(v);
        }
    }
    let scale = |inverse: f64| {
        let s = 1.0 / inverse;
        if s.is_finite() { s.clamp(0.2, 2.0) } else { 1.0 }
    };
    let scale_x = scale(f64::max(cx / (cx - left), (w - 0.5 - cx) / (right - cx)));
    let scale_y = scale(f64::max(cy / (cy - top), (h - 0.5 - cy) / (bottom - cy)));
    let width = (scale_x * w).max(1.0) as u32;
    let height = (scale_y * h).max(1.0) as u32;
    Camera {
        width,
        height,
        cx: (cx * f64::from(width) / w) as f32,
        cy: (cy * f64::from(height) / h) as f32,
        ..*camera
    }
}

/// The pixels of [`undistort_image`]'s result that the photo holds: those whose centre the lens images
/// inside the photo, where it maps the pixel's neighbourhood without folding it over. The others are
/// the photo's clamped border or a fold's mirror, not what the pinhole sees, so training leaves them
/// out. `None` when every pixel is held (a barrel lens kept at its focal length).
pub fn undistorted_coverage(camera: &Camera, distortion: &Distortion) -> Option<PixelMask> {
    let (w, h) = (camera.width, camera.height);
    let [fx, fy, cx, cy] = [camera.fx, camera.fy, camera.cx, camera.cy].map(f64::from);
    let source = |u: f64, v: f64| {
        let [xd, yd] = distortion.distort([(u - cx) / fx, (v - cy) / fy]);
        [fx * xd + cx, fy * yd + cy]
    };
    let held = |i: u32, j: u32| {
        let (u, v) = (f64::from(i) + 0.5, f64::from(j) + 0.5);
        let [su, sv] = source(u, v);
        let inside = (0.0..=f64::from(w)).contains(&su) && (0.0..=f64::from(h)).contains(&sv);
        // The Jacobian over a quarter pixel: positive where the lens keeps the image's orientation.
        const STEP: f64 = 0.25;
        let ([au, av], [bu, bv]) = (source(u + STEP, v), source(u, v + STEP));
        let det = (au - su) * (bv - sv) - (av - sv) * (bu - su);
        inside && det > 0.0
    };
    let coverage = PixelMask::from_fn(w, h, held);
    (coverage.count() < u64::from(w) * u64::from(h)).then_some(coverage)
}

/// Photos above this many pixels are shrunk in 8 bits before the float conversion of
/// [`load_rgb_resized`].
const LARGE_PHOTO_PIXELS: u64 = 16_000_000;

/// Loads `path` turned by `orientation`, composited on `background` and resized to `width`×`height`.
pub fn load_rgb_resized(
    path: &Path,
    orientation: Orientation,
    background: [f32; 3],
    width: u32,
    height: u32,
) -> Result<image::Rgb32FImage> {
    let mut decoded = crate::io::photo::open_with_orientation(path, orientation)?;
    // A photo far larger than the training size is first shrunk in 8 bits (as graphdeco's loader resizes
    // with PIL) to twice that size, so the float copy below stays small: a 48 MP photo would otherwise
    // take 768 MiB as RGBA f32 for a few seconds.
    let (w, h) = (decoded.width(), decoded.height());
    if (w as u64) * (h as u64) > LARGE_PHOTO_PIXELS && w > 2 * width && h > 2 * height {
        decoded = decoded.resize_exact(2 * width, 2 * height, image::imageops::FilterType::Triangle);
    }
    let rgba = decoded.to_rgba32f();
    let (w, h) = rgba.dimensions();
    let mut rgb = image::Rgb32FImage::new(w, h);
    for (out, px) in rgb.pixels_mut().zip(rgba.pixels()) {
        let [r, g, b, a] = px.0;
        out.0 = [
            r * a + background[0] * (1.0 - a),
            g * a + background[1] * (1.0 - a),
            b * a + background[2] * (1.0 - a),
        ];
    }
    if (w, h) == (width, height) {
        return Ok(rgb);
    }
    if w % width == 0 && h % height == 0 && w / width == h / height {
        return Ok(box_downscale(&rgb, w / width));
    }
    Ok(image::imageops::resize(
        &rgb,
        width,
        height,
        image::imageops::FilterType::Lanczos3,
    ))
}

/// Which pixels of an image the training loss counts: one bit per pixel, row-major, bit `p % 32` of
/// word `p / 32`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PixelMask {
    width: u32,
    height: u32,
    bits: Vec<u32>,
}

impl PixelMask {
    pub fn from_fn(width: u32, height: u32, counts: impl Fn(u32, u32) -> bool) -> PixelMask {
        let pixels = width as usize * height as usize;
        let mut bits = vec![0u32; pixels.div_ceil(32)];
        for y in 0..height {
            for x in 0..width {
                if counts(x, y) {
                    let p = y as usize * width as usize + x as usize;
                    bits[p / 32] |= 1 << (p % 32);
                }
            }
        }
        PixelMask { width, height, bits }
    }

    pub fn width(&self) -> u32 {
        self.width
    }

    pub fn height(&self) -> u32 {
        self.height
    }

    pub fn counts(&self, x: u32, y: u32) -> bool {
        self.counts_pixel(y as usize * self.width as usize + x as usize)
    }

    /// [`Self::counts`] of row-major pixel `p`.
    pub fn counts_pixel(&self, p: usize) -> bool {
        self.bits[p / 32] >> (p % 32) & 1 == 1
    }

    /// The packed words, `ceil(W·H / 32)` of them.
    pub fn bits(&self) -> &[u32] {
        &self.bits
    }

    /// The pixels both masks count.
    pub fn intersect(&self, other: &PixelMask) -> PixelMask {
        assert_eq!(
            (self.width, self.height),
            (other.width, other.height),
            "masks of different sizes"
        );
        let bits = self.bits.iter().zip(&other.bits).map(|(a, b)| a & b).collect();
        PixelMask {
            width: self.width,
            height: self.height,
            bits,
        }
    }

    /// Pixels counted.
    pub fn count(&self) -> u64 {
        self.bits.iter().map(|w| u64::from(w.count_ones())).sum()
    }
}

/// Loads the mask at `path` for a photo turned by `orientation`, at `width`×`height`, and undistorted
/// like the photo when `undistort` gives its camera (at that size) and lens. Black is ignored
/// (nerfstudio, COLMAP, brush): a pixel counts when it is brighter than half the mask's brightest, so
/// masks of 0 and 1 and of 0 and 255 read alike, and a JPEG's ringing near the edges does not count. The
/// mask is turned like its photo and resized; a resampled pixel counts when at least half of it does.
pub fn load_mask(
    path: &Path,
    orientation: Orientation,
    (width, height): (u32, u32),
    undistort: Option<(&Camera, &Distortion)>,
) -> Result<PixelMask> {
    let decoded = crate::io::photo::open_with_orientation(path, orientation)?;
    let (w, h) = (decoded.width(), decoded.height());
    // Within a pixel of the camera's aspect at the mask's size: the mask is of this photo.
    anyhow::ensure!(
        (f64::from(w) * f64::from(height) / f64::from(width) - f64::from(h)).abs() <= 1.0,
        "mask {} is {w}x{h}, not of the shape of its image ({width}x{height} as loaded)",
        path.display()
    );
    let rgb = decoded.to_rgb32f();
    let brightness = |p: &image::Rgb<f32>| p.0.iter().fold(0.0f32, |m, &v| m.max(v));
    let half = 0.5 * rgb.pixels().map(brightness).fold(0.0f32, f32::max);
    let binary = image::Rgb32FImage::from_fn(w, h, |x, y| {
        let counts = half > 0.0 && brightness(rgb.get_pixel(x, y)) > half;
        image::Rgb([if counts { 1.0 } else { 0.0 }; 3])
    });
    let resized = if (w, h) == (width, height) {
        binary
    } else if w % width == 0 && h % height == 0 && w / width == h / height {
        box_downscale(&binary, w / width)
    } else {
        image::imageops::resize(&binary, width, height, image::imageops::FilterType::Triangle)
    };
    let resampled = match undistort {
        Some((camera, d)) if !d.is_zero() => undistort_image(&resized, camera, d),
        _ => resized,
    };
    Ok(PixelMask::from_fn(width, height, |x, y| {
        resampled.get_pixel(x, y).0[0] >= 0.5
    }))
}

/// Averages `factor`×`factor` blocks (area filter for an exact integer downscale).
pub fn box_downscale(img: &image::Rgb32FImage, factor: u32) -> image::Rgb32FImage {
    let (w, h) = (img.width() / factor, img.height() / factor);
    let norm = 1.0 / (factor * factor) as f32;
    image::Rgb32FImage::from_fn(w, h, |x, y| {
        let mut acc = [0.0f32; 3];
        for dy in 0..factor {
            for dx in 0..factor {
                let p = img.get_pixel(x * factor + dx, y * factor + dy).0;
                for c in 0..3 {
                    acc[c] += p[c];
                }
            }
        }
        image::Rgb(acc.map(|v| v * norm))
    })
}

#[cfg(test)]
mod tests {
    use super::Distortion;

    /// Every model, over the image of a wide lens (normalised radius up to 0.9), with coefficients
    /// of the size COLMAP estimates: distorting what `undistort` returns gives the point back.
    #[test]
    fn every_model_undistorts_to_the_point_it_distorted() {
        let models = [
            Distortion::SimpleRadial { k1: -0.12 },
            Distortion::SimpleRadial { k1: 0.2 },
            Distortion::Radial { k1: -0.1, k2: 0.02 },
            Distortion::Opencv {
                k1: -0.15,
                k2: 0.03,
                p1: 0.002,
                p2: -0.001,
            },
            Distortion::OpencvFisheye {
                k1: 0.05,
                k2: -0.01,
                k3: 0.002,
                k4: -0.0005,
            },
            Distortion::FullOpencv {
                k1: -0.15,
                k2: 0.03,
                p1: 0.002,
                p2: -0.001,
                k3: 0.004,
                k4: 0.01,
                k5: -0.002,
                k6: 0.0005,
            },
            Distortion::Fov { omega: 0.9 },
            Distortion::Fov { omega: 0.005 },
            Distortion::ThinPrismFisheye {
                k1: 0.05,
                k2: -0.01,
                p1: 0.001,
                p2: -0.002,
                k3: 0.002,
                k4: -0.0005,
                sx1: 0.0008,
                sy1: -0.0006,
            },
            Distortion::RadTanThinPrismFisheye {
                k0: 0.03,
                k1: -0.01,
                k2: 0.004,
                k3: -0.002,
                k4: 0.0005,
                k5: -0.0001,
                p0: 0.001,
                p1: -0.002,
                s0: 0.0008,
                s1: -0.0003,
                s2: -0.0006,
                s3: 0.0002,
            },
            Distortion::Division { k: -0.12 },
            Distortion::Division { k: 0.1 },
            Distortion::Eucm {
                alpha: 0.6,
                beta: 1.1,
            },
        ];
        for d in models {
            for i in 0..=12 {
                for j in 0..=12 {
                    let ideal = [-0.6 + 0.1 * f64::from(i), -0.6 + 0.1 * f64::from(j)];
                    let distorted = d.distort(ideal);
                    let back = d
                        .undistort(distorted)
                        .unwrap_or_else(|| panic!("{d:?} at {ideal:?}"));
                    let err = (back[0] - ideal[0]).hypot(back[1] - ideal[1]);
                    assert!(err < 1e-9, "{d:?} at {ideal:?}: {back:?} ({err:e})");
                }
            }
        }
    }

    /// Beyond the radius where `r (1 + k1 r²)` turns (k1 < 0), no ideal point distorts there.
    #[test]
    fn undistort_refuses_radii_without_an_inverse() {
        let d = Distortion::SimpleRadial { k1: -0.3 };
        // The largest distorted radius is r (1 + k1 r²) at r = 1/√(−3 k1): 0.7027 here.
        assert!(d.undistort([0.9, 0.0]).is_none());
        assert!(d.undistort([0.6, 0.0]).is_some());
    }
}
