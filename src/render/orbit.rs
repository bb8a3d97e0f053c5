//! Camera paths for renders: an orbit around what a capture's cameras look at, or around a point cloud
//! that comes without cameras.

use glam::{Mat3, Mat4, Vec3};

use crate::camera::Camera;

/// A camera at `centre` looking at `target` with `up` pointing up in the image (OpenCV axes).
pub fn look_at(centre: Vec3, target: Vec3, up: Vec3, template: &Camera) -> Camera {
    let z = (target - centre).normalize();
    let mut x = z.cross(-up);
    if x.length_squared() < 1e-12 {
        x = z.any_orthonormal_vector();
    }
    let x = x.normalize();
    let y = z.cross(x);
    let c2w = Mat4::from_cols(x.extend(0.0), y.extend(0.0), z.extend(0.0), centre.extend(1.0));
    Camera::from_camera_to_world(
        template.width,
        template.height,
        [template.fx, template.fy, template.cx, template.cy],
        c2w,
    )
}

/// `frames` cameras around the scene the `reference` cameras look at: for cameras spread around an
/// object (a 360° capture), a circle about their mean up axis at their mean distance and height, all
/// looking at the point nearest to every optical axis; for a forward-facing capture, a small circle of
/// the cameras' own spread in the plane facing the scene (a spiral-like wobble).
pub fn orbit(reference: &[Camera], frames: usize) -> Vec<Camera> {
    let n = reference.len() as f32;
    let centres: Vec<Vec3> = reference.iter().map(Camera::centre).collect();
    let forwards: Vec<Vec3> = reference
        .iter()
        .map(|c| c.rotation.transpose() * Vec3::Z)
        .collect();
    let mean_centre = centres.iter().copied().sum::<Vec3>() / n;
    let mean_forward = forwards.iter().copied().sum::<Vec3>() / n;
    let up = -(reference
        .iter()
        .map(|c| c.rotation.transpose() * Vec3::Y)
        .sum::<Vec3>()
        / n)
        .normalize_or(Vec3::Z);
    // Least-squares point nearest to every optical axis: Σ(I − ddᵀ)·p = Σ(I − ddᵀ)·c.
    let mut a = Mat3::ZERO;
    let mut b = Vec3::ZERO;
    for (c, d) in centres.iter().zip(&forwards) {
        let m = Mat3::IDENTITY - Mat3::from_cols(*d * d.x, *d * d.y, *d * d.z);
        a += m;
        b += m * *c;
    }
    let spread = (centres
        .iter()
        .map(|c| (*c - mean_centre).length_squared())
        .sum::<f32>()
        / n)
        .sqrt();
    let forward_facing = mean_forward.length() > 0.9;
    let template = reference[0];
    if !forward_facing && a.determinant().abs() > 1e-6 {
        let target = a.inverse() * b;
        let rel: Vec<Vec3> = centres.iter().map(|c| *c - target).collect();
        let height = rel.iter().map(|r| r.dot(up)).sum::<f32>() / n;
        let radius = rel.iter().map(|r| (*r - up * r.dot(up)).length()).sum::<f32>() / n;
        let e1 = (rel[0] - up * rel[0].dot(up)).normalize_or(up.any_orthonormal_vector());
        let e2 = up.cross(e1);
        (0..frames)
            .map(|i| {
                let t = i as f32 / frames as f32 * std::f32::consts::TAU;
                let centre = target + up * height + (e1 * t.cos() + e2 * t.sin()) * radius;
                look_at(centre, target, up, &template)
            })
            .collect()
    } else {
        let forward = mean_forward.normalize_or(Vec3::Z);
        let depth = if a.determinant().abs() > 1e-6 {
            (a.inverse() * b - mean_centre).dot(forward).abs()
        } else {
            0.0
        };
        let depth = if depth.is_finite() && depth > 1e-3 {
            depth
        } else {
            4.0 * spread.max(1e-3)
        };
        let target = mean_centre + forward * depth;
        let e1 = up.cross(forward).normalize_or(forward.any_orthonormal_vector());
        let e2 = forward.cross(e1);
        let r = spread.max(1e-3);
        (0..frames)
            .map(|i| {
                let t = i as f32 / frames as f32 * std::f32::consts::TAU;
                look_at(
                    mean_centre + (e1 * t.cos() + e2 * t.sin()) * r,
                    target,
                    up,
                    &template,
                )
            })
            .collect()
    }
}

/// Cameras on a circle around Gaussians that come without any cameras: at 2.5× their spread.
pub fn orbit_around_points(means: &[[f32; 3]], size: u32, frames: usize) -> Vec<Camera> {
    let n = means.len().max(1) as f32;
    let centre = means.iter().map(|m| Vec3::from_array(*m)).sum::<Vec3>() / n;
    let spread = (means
        .iter()
        .map(|m| (Vec3::from_array(*m) - centre).length_squared())
        .sum::<f32>()
        / n)
        .sqrt()
        .max(1e-3);
    let template = Camera {
        width: size,
        height: size,
        fx: size as f32,
        fy: size as f32,
        cx: size as f32 / 2.0,
        cy: size as f32 / 2.0,
        rotation: Mat3::IDENTITY,
        translation: Vec3::ZERO,
    };
    (0..frames)
        .map(|i| {
            let t = i as f32 / frames as f32 * std::f32::consts::TAU;
            let eye = centre + Vec3::new(t.cos(), 0.4, t.sin()) * 2.5 * spread;
            look_at(eye, centre, Vec3::Y, &template)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn orbit_circles_an_object_capture_and_looks_at_it() {
        let template = Camera {
            width: 32,
            height: 32,
            fx: 30.0,
            fy: 30.0,
            cx: 16.0,
            cy: 16.0,
            rotation: Mat3::IDENTITY,
            translation: Vec3::ZERO,
        };
        let target = Vec3::new(1.0, 2.0, 0.5);
        let refs: Vec<Camera> = (0..12)
            .map(|i| {
                let t = i as f32 * std::f32::consts::TAU / 12.0;
                look_at(
                    target + Vec3::new(3.0 * t.cos(), 1.0, 3.0 * t.sin()),
                    target,
                    Vec3::Y,
                    &template,
                )
            })
            .collect();
        let path = orbit(&refs, 60);
        assert_eq!(path.len(), 60);
        for cam in &path {
            // The target projects to the image centre, and the camera is 3 away horizontally, 1 up.
            let p = cam.project(target).unwrap();
            assert!((p - glam::Vec2::new(16.0, 16.0)).length() < 1e-2, "{p}");
            let rel = cam.centre() - target;
            assert!((rel.y - 1.0).abs() < 1e-3 && (Vec3::new(rel.x, 0.0, rel.z).length() - 3.0).abs() < 1e-3);
        }
        // Up stays up: a point above the target is above the image centre.
        assert!(path[0].project(target + Vec3::Y * 0.1).unwrap().y < 16.0);
    }
}
