//! The one camera pose type: world-to-camera `x_cam = R·x + t` in OpenCV axes (x right, y down, z
//! forward), as [`crate::camera::Camera`] holds it, in f64 for the solvers.

use nalgebra::{Matrix3, Vector3};

use super::umeyama::Similarity3;

/// A world-to-camera pose: `rotation` R and `translation` t with `x_cam = R·x + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
}

impl Pose {
    /// The pose with world-to-camera `rotation` whose camera centre is `centre` (`t = −R·c`).
    pub fn from_centre(rotation: Matrix3<f64>, centre: Vector3<f64>) -> Pose {
        Pose {
            rotation,
            translation: -(rotation * centre),
        }
    }

    /// The camera centre in world coordinates, `c = −Rᵀ·t`.
    pub fn centre(&self) -> Vector3<f64> {
        -(self.rotation.transpose() * self.translation)
    }

    /// The camera-to-world rotation `Rᵀ`.
    pub fn camera_to_world_rotation(&self) -> Matrix3<f64> {
        self.rotation.transpose()
    }

    /// A camera at `centre` looking at the origin, image x along `y × forward` (world y down in the
    /// image): how the synthetic scenes of the tests place their cameras.
    pub fn looking_at_origin(centre: Vector3<f64>) -> Pose {
        let z = (-centre).normalize();
        let x = Vector3::y().cross(&z).normalize();
        let y = z.cross(&x);
        Pose::from_centre(
            Matrix3::from_rows(&[x.transpose(), y.transpose(), z.transpose()]),
            centre,
        )
    }

    /// The pose of a [`crate::camera::Camera`].
    pub fn from_camera(camera: &crate::camera::Camera) -> Pose {
        let r = camera.rotation.to_cols_array();
        let t = camera.translation;
        Pose {
            rotation: Matrix3::from_column_slice(&r.map(f64::from)),
            translation: Vector3::new(t.x, t.y, t.z).map(f64::from),
        }
    }

    /// `camera` with this pose (intrinsics kept).
    pub fn to_camera(&self, camera: &crate::camera::Camera) -> crate::camera::Camera {
        let r = self.rotation.map(|v| v as f32);
        let t = self.translation.map(|v| v as f32);
        crate::camera::Camera {
            rotation: glam::Mat3::from_cols_slice(r.as_slice()),
            translation: glam::Vec3::new(t.x, t.y, t.z),
            ..*camera
        }
    }

    /// The same camera seen in the frame that `sim` maps this frame into: centre `s·R·c + t`,
    /// world-to-camera rotation `R_cam·Rᵀ` (the scale does not change directions).
    pub fn transformed(&self, sim: &Similarity3) -> Pose {
        Pose::from_centre(
            self.rotation * sim.rotation.transpose(),
            sim.transform_point(&self.centre()),
        )
    }

    /// The camera-to-world similarity with scale `scale`: it maps camera coordinates (in units of
    /// `scale`) to world points.
    pub fn to_similarity(&self, scale: f64) -> Similarity3 {
        Similarity3 {
            scale,
            rotation: self.rotation.transpose(),
            translation: self.centre(),
        }
    }

    /// The pose of a camera-to-world similarity (its scale dropped).
    pub fn from_similarity(sim: &Similarity3) -> Pose {
        Pose::from_centre(sim.rotation.transpose(), sim.translation)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::rotation::exp_so3;

    #[test]
    fn centre_and_translation_convert_both_ways() {
        let rotation = exp_so3(&Vector3::new(0.2, -0.4, 0.9));
        let centre = Vector3::new(1.0, 2.0, -3.0);
        let pose = Pose::from_centre(rotation, centre);
        assert!((pose.centre() - centre).norm() < 1e-12);
        assert!((pose.rotation * centre + pose.translation).norm() < 1e-12);
        let camera = crate::camera::Camera {
            width: 10,
            height: 8,
            fx: 5.0,
            fy: 5.0,
            cx: 5.0,
            cy: 4.0,
            rotation: glam::Mat3::IDENTITY,
            translation: glam::Vec3::ZERO,
        };
        let round = Pose::from_camera(&pose.to_camera(&camera));
        assert!((round.rotation - pose.rotation).norm() < 1e-6);
        assert!((round.centre() - centre).norm() < 1e-5);
        assert!(((pose.to_camera(&camera).centre().x as f64) - 1.0).abs() < 1e-5);
        let sim = pose.to_similarity(2.0);
        assert!((Pose::from_similarity(&sim).centre() - centre).norm() < 1e-12);
    }

    #[test]
    fn a_camera_looking_at_the_origin_sees_it_on_its_axis() {
        let pose = Pose::looking_at_origin(Vector3::new(3.0, -1.0, 2.0));
        let origin = pose.translation;
        assert!(origin.x.abs() < 1e-12 && origin.y.abs() < 1e-12 && origin.z > 0.0);
    }
}
