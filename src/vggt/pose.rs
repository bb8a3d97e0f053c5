//! The "absT_quaR_FoV" pose encoding → camera-from-world extrinsics (OpenCV) and intrinsics, and
//! depth unprojection through a camera.

use glam::{Mat3, Vec3};

use crate::camera::Camera;

/// Rotation matrix (row-major) of an XYZW quaternion that need not be unit: the reference's
/// formula with `2/|q|²`.
pub fn quaternion_xyzw_to_matrix([i, j, k, r]: [f64; 4]) -> [[f64; 3]; 3] {
    let two_s = 2.0 / (i * i + j * j + k * k + r * r);
    [
        [
            1.0 - two_s * (j * j + k * k),
            two_s * (i * j - k * r),
            two_s * (i * k + j * r),
        ],
        [
            two_s * (i * j + k * r),
            1.0 - two_s * (i * i + k * k),
            two_s * (j * k - i * r),
        ],
        [
            two_s * (i * k - j * r),
            two_s * (j * k + i * r),
            1.0 - two_s * (i * i + j * j),
        ],
    ]
}

/// Extrinsic `[R | t]` (3×4, row-major, camera-from-world) and intrinsic matrix (3×3) for an image
/// of `height × width`: `fy = (H/2)/tan(fov_h/2)`, `fx = (W/2)/tan(fov_w/2)`, principal point (W/2, H/2).
pub fn pose_encoding_to_extrinsic_intrinsic(
    encoding: &[f32; 9],
    height: usize,
    width: usize,
) -> ([[f64; 4]; 3], [[f64; 3]; 3]) {
    let e: Vec<f64> = encoding.iter().map(|&x| x as f64).collect();
    let r = quaternion_xyzw_to_matrix([e[3], e[4], e[5], e[6]]);
    let mut extrinsic = [[0.0; 4]; 3];
    for row in 0..3 {
        extrinsic[row][..3].copy_from_slice(&r[row]);
        extrinsic[row][3] = e[row];
    }
    let (h, w) = (height as f64, width as f64);
    let fy = (h / 2.0) / (e[7] / 2.0).tan();
    let fx = (w / 2.0) / (e[8] / 2.0).tan();
    let intrinsic = [[fx, 0.0, w / 2.0], [0.0, fy, h / 2.0], [0.0, 0.0, 1.0]];
    (extrinsic, intrinsic)
}

/// The shared [`Camera`] of a pose encoding at the model resolution. VGGT's principal point is the
/// image centre (W/2, H/2), which in [`Camera`]'s pixel-centre-at-0.5 convention is also W/2, H/2.
pub fn pose_encoding_to_camera(encoding: &[f32; 9], height: usize, width: usize) -> Camera {
    let (ext, k) = pose_encoding_to_extrinsic_intrinsic(encoding, height, width);
    let col = |c: usize| Vec3::new(ext[0][c] as f32, ext[1][c] as f32, ext[2][c] as f32);
    Camera {
        width: width as u32,
        height: height as u32,
        fx: k[0][0] as f32,
        fy: k[1][1] as f32,
        cx: k[0][2] as f32,
        cy: k[1][2] as f32,
        rotation: Mat3::from_cols(col(0), col(1), col(2)),
        translation: col(3),
    }
}

/// World point of pixel `(u, v)` (integer indices, sampled at the pixel centre `u + 0.5`) at
/// `depth` along the camera's z axis.
pub fn unproject_pixel(camera: &Camera, u: usize, v: usize, depth: f32) -> Vec3 {
    let x = (u as f32 + 0.5 - camera.cx) * depth / camera.fx;
    let y = (v as f32 + 0.5 - camera.cy) * depth / camera.fy;
    camera.rotation.transpose() * (Vec3::new(x, y, depth) - camera.translation)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quaternion_matrix_is_a_rotation_for_any_norm() {
        let r = quaternion_xyzw_to_matrix([0.2, -0.4, 0.1, 1.7]);
        let m = nalgebra::Matrix3::from_fn(|i, j| r[i][j]);
        assert!(((m * m.transpose()) - nalgebra::Matrix3::identity()).norm() < 1e-12);
        assert!((m.determinant() - 1.0).abs() < 1e-12);
        let id = quaternion_xyzw_to_matrix([0.0, 0.0, 0.0, 3.0]);
        assert_eq!(id, [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);
    }

    #[test]
    fn unprojected_pixels_project_back() {
        let enc = [0.1, -0.2, 0.3, 0.1, 0.2, -0.1, 0.9, 1.1, 1.3];
        let cam = pose_encoding_to_camera(&enc, 48, 64);
        let p = unproject_pixel(&cam, 10, 20, 2.5);
        let px = cam.project(p).unwrap();
        assert!((px - glam::Vec2::new(10.5, 20.5)).length() < 1e-4, "{px}");
    }
}
