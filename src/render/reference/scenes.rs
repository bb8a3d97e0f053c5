//! Deterministic random cameras and scenes for everyone's rasterizer tests.

use glam::{EulerRot, Mat3, Quat, Vec3};
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use rand_distr::StandardNormal;

use crate::camera::Camera;
use crate::render::{Gaussians, sh_coeffs};

/// A pinhole camera with a non-trivial world-to-camera rotation and translation, focal lengths near the
/// image width (fx ≠ fy) and a principal point away from the image centre.
pub fn test_camera(width: u32, height: u32, seed: u64) -> Camera {
    let mut rng = StdRng::seed_from_u64(seed);
    let (w, h) = (width as f32, height as f32);
    let fx = w * rng.random_range(0.8..1.2);
    let fy = fx * rng.random_range(0.93..1.07);
    let cx = w * rng.random_range(0.4..0.6);
    let cy = h * rng.random_range(0.4..0.6);
    let rotation = Quat::from_euler(
        EulerRot::YXZ,
        rng.random_range(-3.0..3.0),
        rng.random_range(-0.6..0.6),
        rng.random_range(-0.4..0.4),
    );
    let translation = Vec3::new(
        rng.random_range(-2.0..2.0),
        rng.random_range(-2.0..2.0),
        rng.random_range(-2.0..2.0),
    );
    Camera {
        width,
        height,
        fx,
        fy,
        cx,
        cy,
        rotation: Mat3::from_quat(rotation),
        translation,
    }
}

/// `n` Gaussians of SH degree `sh_degree` seen by `camera`.
///
/// Gaussian 0 and about 85 % of the others project inside the image, about 12 % project up to half an
/// image beyond its edges (some beyond the frustum clamp), and about 3 % lie behind the camera. Depths
/// are log-uniform in [1, 12]; the three axis scales are log-uniform in screen size from 0.3 px up to a
/// maximum that shrinks with `n` (a fifth of the image for a handful of splats, about 1 px for 50k on
/// 256²) so that large scenes stay a few tens of splats deep; rotations are random, quaternions are not
/// normalised; opacities range from about 0.02 to 0.9975 (so some reach the 0.99 clamp); the DC colour
/// spans [0, 1] and beyond, higher SH coefficients are smaller.
pub fn random_scene(n: usize, sh_degree: u32, seed: u64, camera: &Camera) -> Gaussians {
    assert!(sh_degree <= 3, "SH degree {sh_degree} is above 3");
    let mut rng = StdRng::seed_from_u64(seed);
    let (w, h) = (camera.width as f32, camera.height as f32);
    let splats_deep = 30.0;
    let size_max = (splats_deep * w * h / (44.0 * n.max(1) as f32))
        .sqrt()
        .min(0.2 * w.min(h))
        .max(1.0);
    let camera_to_world_rotation = camera.rotation.transpose();
    let k = sh_coeffs(sh_degree);
    let mut scene = Gaussians {
        sh_degree,
        ..Default::default()
    };
    for i in 0..n {
        let placement: f32 = if i == 0 { 0.0 } else { rng.random() };
        let (u, v) = if placement < 0.85 {
            (rng.random_range(0.0..w), rng.random_range(0.0..h))
        } else {
            (
                rng.random_range(-0.5 * w..1.5 * w),
                rng.random_range(-0.5 * h..1.5 * h),
            )
        };
        let z = if placement < 0.97 {
            rng.random_range(1.0f32.ln()..12.0f32.ln()).exp()
        } else {
            rng.random_range(-3.0..0.005)
        };
        let depth_for_size = z.abs().max(0.1);
        let camera_point = Vec3::new(
            (u - camera.cx) / camera.fx * z,
            (v - camera.cy) / camera.fy * z,
            z,
        );
        let mean = camera_to_world_rotation * (camera_point - camera.translation);
        let size_px = rng.random_range(0.3f32.ln()..size_max.ln()).exp();
        let mut log_scale = [0.0f32; 3];
        for axis in &mut log_scale {
            let axis_px = size_px * rng.random_range(-0.8f32..0.8).exp();
            *axis = (axis_px * depth_for_size / camera.fx).ln();
        }
        let quat_length: f32 = rng.random_range(0.5..2.0);
        let mut quat = [0.0f32; 4];
        for q in &mut quat {
            *q = rng.sample::<f32, _>(StandardNormal);
        }
        let norm = quat.iter().map(|q| q * q).sum::<f32>().sqrt().max(1e-3);
        quat.iter_mut().for_each(|q| *q *= quat_length / norm);
        scene.means.push(mean.to_array());
        scene.log_scales.push(log_scale);
        scene.quats.push(quat);
        scene.raw_opacities.push(rng.random_range(-4.0..6.0));
        for coefficient in 0..k {
            let degree = (coefficient as f32).sqrt().floor();
            for _ in 0..3 {
                scene.sh.push(if coefficient == 0 {
                    rng.random_range(-1.9..1.9)
                } else {
                    rng.random_range(-0.5..0.5) / degree
                });
            }
        }
    }
    scene
}
