//! One radial distortion coefficient, COLMAP's SIMPLE_RADIAL model on normalised image coordinates:
//! `x_d = x · (1 + k1 · r²)` with `r² = x² + y²`, and pixel `= f · x_d + c`.
//!
//! [`undistort`] inverts it by Newton's method on the radius. For `k1 < 0` the map `r ↦ r (1 + k1 r²)` is
//! monotone only up to `r = 1/√(−3 k1)`; a distorted radius beyond the largest it reaches there has no
//! inverse and is mapped to that radius (no panic, finite output).

use nalgebra::{Matrix3, Vector3};

/// Distorts normalised coordinates `[x, y]` with `k1`.
pub fn distort(k1: f64, [x, y]: [f64; 2]) -> [f64; 2] {
    let d = 1.0 + k1 * (x * x + y * y);
    [x * d, y * d]
}

/// The normalised coordinates whose distortion with `k1` is `[xd, yd]` (see the module documentation for
/// the radii without an inverse). Exact identity for `k1 = 0`.
pub fn undistort(k1: f64, [xd, yd]: [f64; 2]) -> [f64; 2] {
    if k1 == 0.0 || !k1.is_finite() {
        return [xd, yd];
    }
    let rd = xd.hypot(yd);
    if !(rd.is_finite() && rd > 1e-300) {
        return [xd, yd];
    }
    // Solve r + k1 r³ = rd on the monotone branch.
    let r_max = if k1 < 0.0 {
        (-1.0 / (3.0 * k1)).sqrt()
    } else {
        f64::INFINITY
    };
    let mut r = rd.min(r_max);
    for _ in 0..30 {
        let g = r + k1 * r * r * r - rd;
        let dg = 1.0 + 3.0 * k1 * r * r;
        if dg <= 1e-12 {
            break;
        }
        let next = (r - g / dg).clamp(0.0, r_max);
        let done = (next - r).abs() <= 1e-14 * (1.0 + r);
        r = next;
        if done {
            break;
        }
    }
    let scale = r / rd;
    [xd * scale, yd * scale]
}

/// Normalised, undistorted coordinates of a pixel under the shared camera `[f, cx, cy]` and `k1`.
pub fn pixel_to_normalized([f, cx, cy]: [f64; 3], k1: f64, [u, v]: [f64; 2]) -> [f64; 2] {
    undistort(k1, [(u - cx) / f, (v - cy) / f])
}

/// Pixel of normalised, undistorted coordinates under `[f, cx, cy]` and `k1`.
pub fn normalized_to_pixel([f, cx, cy]: [f64; 3], k1: f64, xy: [f64; 2]) -> [f64; 2] {
    let [xd, yd] = distort(k1, xy);
    [f * xd + cx, f * yd + cy]
}

/// The pixel where the pinhole camera `[f, cx, cy]` without distortion would see what the distorted
/// camera sees at `pixel` (the keypoint moved to an ideal pinhole image).
pub fn undistort_pixel(intrinsics: [f64; 3], k1: f64, pixel: [f64; 2]) -> [f64; 2] {
    let [x, y] = pixel_to_normalized(intrinsics, k1, pixel);
    normalized_to_pixel(intrinsics, 0.0, [x, y])
}

/// Pixel projection of `point` by a world-to-camera pose with distortion `k1`; `None` when the point is
/// not in front of the camera.
pub fn project_distorted(
    rotation: &Matrix3<f64>,
    translation: &Vector3<f64>,
    intrinsics: [f64; 3],
    k1: f64,
    point: &Vector3<f64>,
) -> Option<[f64; 2]> {
    let p = rotation * point + translation;
    (p.z > 1e-9).then(|| normalized_to_pixel(intrinsics, k1, [p.x / p.z, p.y / p.z]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn undistort_inverts_distort() {
        for k1 in [-0.2, -0.05, 0.0, 0.02, 0.3] {
            for &(x, y) in &[(0.0, 0.0), (0.3, -0.2), (-0.6, 0.45), (1e-9, 0.0), (0.9, 0.7)] {
                let d = distort(k1, [x, y]);
                let u = undistort(k1, d);
                assert!(
                    (u[0] - x).abs() < 1e-12 && (u[1] - y).abs() < 1e-12,
                    "k1 {k1}: {u:?} vs {x},{y}"
                );
            }
        }
        // Pixels round-trip through the camera.
        let k = [400.0, 250.0, 190.0];
        let p = normalized_to_pixel(k, 0.02, pixel_to_normalized(k, 0.02, [10.0, 370.0]));
        assert!((p[0] - 10.0).abs() < 1e-9 && (p[1] - 370.0).abs() < 1e-9);
    }

    #[test]
    fn radii_without_inverse_stay_finite() {
        // k1 = −0.5: the largest distorted radius is r(1 + k1 r²) at r = √(2/3), about 0.544.
        let u = undistort(-0.5, [3.0, 4.0]);
        assert!(u.iter().all(|v| v.is_finite()));
        let r = u[0].hypot(u[1]);
        assert!((r - (2.0f64 / 3.0).sqrt()).abs() < 1e-9, "{r}");
        assert_eq!(undistort(f64::NAN, [0.1, 0.2]), [0.1, 0.2]);
        assert!(undistort(0.1, [f64::NAN, 0.2])[0].is_nan());
    }
}
