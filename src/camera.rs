//! The pinhole camera shared by every stage.
//!
//! Conventions (COLMAP / OpenCV): camera axes x right, y down, z forward; a world point `p` maps to
//! camera coordinates `R·p + t` (`world_to_camera`), then to pixels `(fx·x/z + cx, fy·y/z + cy)`
//! measured from the image's top-left corner, with the centre of pixel (0,0) at (0.5, 0.5).

use glam::{Mat3, Mat4, Vec3};
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    /// Rotation of the world-to-camera transform.
    pub rotation: Mat3,
    /// Translation of the world-to-camera transform.
    pub translation: Vec3,
}

/// Focal lengths past this many image sides are refused as impossible (a 1e6× telephoto).
const MAX_FOCAL_PER_SIDE: f32 = 1e6;
/// Translations past this are refused: squared, they would overflow f32 in the kernels.
const MAX_TRANSLATION: f32 = 1e9;

impl Camera {
    /// What makes this camera impossible, naming the field: a zero size, a focal that is not finite
    /// and positive (or absurdly long), a principal point that is not finite, a rotation that is not
    /// orthonormal with determinant 1 (within 1e-2), a translation that is not finite or beyond 1e9.
    pub fn problem(&self) -> Option<String> {
        if self.width == 0 || self.height == 0 {
            return Some(format!("the size is {}x{}", self.width, self.height));
        }
        let side = self.width.max(self.height) as f32;
        for (name, f) in [("fx", self.fx), ("fy", self.fy)] {
            if !(f.is_finite() && f > 0.0 && f <= MAX_FOCAL_PER_SIDE * side) {
                return Some(format!(
                    "{name} is {f} (a focal length must be positive, finite and below \
                     {MAX_FOCAL_PER_SIDE:e} image sides)"
                ));
            }
        }
        for (name, c) in [("cx", self.cx), ("cy", self.cy)] {
            if !c.is_finite() {
                return Some(format!("{name} is {c}"));
            }
        }
        let r = self.rotation;
        let off = (r.transpose() * r - Mat3::IDENTITY)
            .to_cols_array()
            .iter()
            .fold(0f32, |m, v| m.max(v.abs()));
        let det = r.determinant();
        if !(off < 1e-2 && (det - 1.0).abs() < 1e-2) {
            return Some(format!(
                "the rotation is not a rotation (|RᵀR − I| up to {off:.3e}, det {det:.4}); a scaled or \
                 mirrored pose matrix"
            ));
        }
        let t = self.translation;
        if !(t.is_finite() && t.abs().max_element() <= MAX_TRANSLATION) {
            return Some(format!(
                "the translation is {t} (it must be finite and within {MAX_TRANSLATION:e})"
            ));
        }
        None
    }

    /// A camera from its intrinsics and a camera-to-world matrix (OpenCV axes).
    pub fn from_camera_to_world(
        width: u32,
        height: u32,
        [fx, fy, cx, cy]: [f32; 4],
        camera_to_world: Mat4,
    ) -> Camera {
        let world_to_camera = camera_to_world.inverse();
        Camera {
            width,
            height,
            fx,
            fy,
            cx,
            cy,
            rotation: Mat3::from_mat4(world_to_camera),
            translation: world_to_camera.w_axis.truncate(),
        }
    }

    /// The camera-to-world matrix (OpenCV axes).
    pub fn camera_to_world(&self) -> Mat4 {
        let rt = self.rotation.transpose();
        let centre = -(rt * self.translation);
        Mat4::from_cols(
            rt.x_axis.extend(0.0),
            rt.y_axis.extend(0.0),
            rt.z_axis.extend(0.0),
            centre.extend(1.0),
        )
    }

    /// The camera centre in world coordinates, `−Rᵀ·t`.
    pub fn centre(&self) -> Vec3 {
        -(self.rotation.transpose() * self.translation)
    }

    /// Projects a world point to pixel coordinates; `None` when it is not in front of the camera.
    pub fn project(&self, world: Vec3) -> Option<glam::Vec2> {
        let p = self.rotation * world + self.translation;
        (p.z > 0.0).then(|| glam::Vec2::new(self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy))
    }

    /// The same camera for an image scaled by `factor` (e.g. 0.5 for half size): exact in the
    /// pixel-centre-at-0.5 convention.
    pub fn scaled(&self, width: u32, height: u32) -> Camera {
        let sx = width as f32 / self.width as f32;
        let sy = height as f32 / self.height as f32;
        Camera {
            width,
            height,
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: self.cx * sx,
            cy: self.cy * sy,
            ..*self
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_to_world_round_trip() {
        let c2w = Mat4::from_rotation_translation(
            glam::Quat::from_euler(glam::EulerRot::XYZ, 0.3, -0.7, 1.1),
            Vec3::new(1.0, -2.0, 3.0),
        );
        let cam = Camera::from_camera_to_world(64, 48, [50.0, 51.0, 32.0, 24.0], c2w);
        assert!(cam.camera_to_world().abs_diff_eq(c2w, 1e-5));
        assert!(cam.centre().abs_diff_eq(Vec3::new(1.0, -2.0, 3.0), 1e-5));
        // A point on the optical axis projects to the principal point.
        let on_axis = c2w.transform_point3(Vec3::new(0.0, 0.0, 2.0));
        let px = cam.project(on_axis).unwrap();
        assert!((px - glam::Vec2::new(32.0, 24.0)).length() < 1e-4);
    }
}
