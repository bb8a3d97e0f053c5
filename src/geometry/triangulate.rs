//! Multi-view triangulation of rays and the checks that decide whether a triangulated point is kept.
//!
//! A ray is a centre `c` and a unit direction `d` in world coordinates. The point minimising the sum of
//! squared distances to all rays solves `Σ (I − d dᵀ) X = Σ (I − d dᵀ) c` (the multi-view midpoint). The same
//! solve gives a camera centre from known 3-D points and world-frame bearings (its rays are the lines
//! through each point along its bearing), which is what registration with a known rotation needs.

use nalgebra::{Matrix3, Vector3};

use super::Pose;
use super::distortion::{pixel_to_normalized, project_distorted};

/// A ray through `centre` along the unit vector `direction`.
#[derive(Clone, Copy, Debug)]
pub struct Ray {
    pub centre: Vector3<f64>,
    pub direction: Vector3<f64>,
}

/// The point closest to all rays in the least-squares sense; `None` for fewer than two rays or when they
/// are (nearly) parallel.
pub fn intersect_rays(rays: &[Ray]) -> Option<Vector3<f64>> {
    if rays.len() < 2 {
        return None;
    }
    let mut a = Matrix3::zeros();
    let mut b = Vector3::zeros();
    for ray in rays {
        let p = Matrix3::identity() - ray.direction * ray.direction.transpose();
        a += p;
        b += p * ray.centre;
    }
    // The smallest eigenvalue measures how far the rays are from parallel (0 when they are).
    let eig = a.symmetric_eigen();
    let smallest = eig.eigenvalues.min();
    if smallest < 1e-10 * rays.len() as f64 {
        return None;
    }
    a.cholesky().map(|c| c.solve(&b))
}

/// The largest angle in radians between the rays from the centres to `point`.
pub fn max_triangulation_angle(point: &Vector3<f64>, centres: &[Vector3<f64>]) -> f64 {
    let dirs: Vec<Vector3<f64>> = centres
        .iter()
        .filter_map(|c| (point - c).try_normalize(1e-300))
        .collect();
    let mut best: f64 = 0.0;
    for a in 0..dirs.len() {
        for b in a + 1..dirs.len() {
            best = best.max(dirs[a].dot(&dirs[b]).clamp(-1.0, 1.0).acos());
        }
    }
    best
}

/// Thresholds a triangulated point must pass.
#[derive(Clone, Debug)]
pub struct TriangulationChecks {
    /// Smallest accepted largest-angle between rays, radians.
    pub min_angle: f64,
    /// Largest accepted reprojection error in pixels, per observation.
    pub max_reprojection_error: f64,
}

impl Default for TriangulationChecks {
    fn default() -> Self {
        TriangulationChecks {
            min_angle: 1.5f64.to_radians(),
            max_reprojection_error: 4.0,
        }
    }
}

/// Reprojection error in pixels of `point` seen at normalised image coordinates `observed` (x/z, y/z) by
/// `view`, with focal `focal`; `None` when the point is not in front of the camera.
pub fn reprojection_error(view: &Pose, point: &Vector3<f64>, observed: &[f64; 2], focal: f64) -> Option<f64> {
    let p = view.rotation * point + view.translation;
    if p.z <= 1e-9 {
        return None;
    }
    let dx = p.x / p.z - observed[0];
    let dy = p.y / p.z - observed[1];
    Some(focal * (dx * dx + dy * dy).sqrt())
}

/// Triangulates one point from observations in normalised image coordinates and checks it: in front of
/// every view, every reprojection error within bounds, and a large enough triangulation angle.
pub fn triangulate_checked(
    views: &[Pose],
    observations: &[[f64; 2]],
    focal: f64,
    checks: &TriangulationChecks,
) -> Option<Vector3<f64>> {
    let rays: Vec<Ray> = views
        .iter()
        .zip(observations)
        .map(|(v, o)| Ray {
            centre: v.centre(),
            direction: (v.rotation.transpose() * Vector3::new(o[0], o[1], 1.0)).normalize(),
        })
        .collect();
    let point = intersect_rays(&rays)?;
    for (v, o) in views.iter().zip(observations) {
        if reprojection_error(v, &point, o, focal)? > checks.max_reprojection_error {
            return None;
        }
    }
    let centres: Vec<Vector3<f64>> = views.iter().map(Pose::centre).collect();
    (max_triangulation_angle(&point, &centres) >= checks.min_angle).then_some(point)
}

/// Reprojection error in pixels of `point` observed at `pixel` by `view` under the shared camera
/// `[f, cx, cy]` with radial distortion `k1` (see [`super::distortion`]); `None` behind the camera.
pub fn pixel_reprojection_error(
    view: &Pose,
    point: &Vector3<f64>,
    pixel: &[f64; 2],
    intrinsics: [f64; 3],
    k1: f64,
) -> Option<f64> {
    let [u, v] = project_distorted(&view.rotation, &view.translation, intrinsics, k1, point)?;
    Some((u - pixel[0]).hypot(v - pixel[1]))
}

/// [`triangulate_checked`] from pixel observations under the shared camera `[f, cx, cy]` with radial
/// distortion `k1`: the rays come from the undistorted keypoints, the reprojection check is on the
/// (distorted) pixels.
pub fn triangulate_checked_pixels(
    views: &[Pose],
    pixels: &[[f64; 2]],
    intrinsics: [f64; 3],
    k1: f64,
    checks: &TriangulationChecks,
) -> Option<Vector3<f64>> {
    let normalised: Vec<[f64; 2]> = pixels
        .iter()
        .map(|p| pixel_to_normalized(intrinsics, k1, *p))
        .collect();
    let unchecked = TriangulationChecks {
        max_reprojection_error: f64::INFINITY,
        ..checks.clone()
    };
    let point = triangulate_checked(views, &normalised, intrinsics[0], &unchecked)?;
    for (v, p) in views.iter().zip(pixels) {
        if pixel_reprojection_error(v, &point, p, intrinsics, k1)? > checks.max_reprojection_error {
            return None;
        }
    }
    Some(point)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::rotation::exp_so3;
    use rand::{RngExt, SeedableRng};

    fn look_views() -> Vec<Pose> {
        (0..4)
            .map(|k| {
                let rotation = exp_so3(&Vector3::new(0.0, 0.15 * k as f64, 0.02 * k as f64));
                let centre = Vector3::new(0.5 * k as f64, 0.1 * k as f64, -5.0);
                Pose {
                    rotation,
                    translation: -(rotation * centre),
                }
            })
            .collect()
    }

    fn project(view: &Pose, x: &Vector3<f64>) -> [f64; 2] {
        let p = view.rotation * x + view.translation;
        [p.x / p.z, p.y / p.z]
    }

    #[test]
    fn triangulates_exactly_and_under_noise() {
        let views = look_views();
        let truth = Vector3::new(0.3, -0.4, 1.0);
        let obs: Vec<[f64; 2]> = views.iter().map(|v| project(v, &truth)).collect();
        let x = triangulate_checked(&views, &obs, 500.0, &TriangulationChecks::default()).unwrap();
        assert!((x - truth).norm() < 1e-9);

        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let noisy: Vec<[f64; 2]> = obs
            .iter()
            .map(|o| {
                [
                    o[0] + rng.random_range(-1.0..1.0) / 500.0,
                    o[1] + rng.random_range(-1.0..1.0) / 500.0,
                ]
            })
            .collect();
        let x = triangulate_checked(&views, &noisy, 500.0, &TriangulationChecks::default()).unwrap();
        assert!((x - truth).norm() < 0.05, "error {}", (x - truth).norm());
    }

    #[test]
    fn checks_reject_bad_points() {
        let views = look_views();
        let truth = Vector3::new(0.3, -0.4, 1.0);
        let mut obs: Vec<[f64; 2]> = views.iter().map(|v| project(v, &truth)).collect();
        // An outlier observation (20 px off) fails the reprojection check.
        obs[2][0] += 20.0 / 500.0;
        assert!(triangulate_checked(&views, &obs, 500.0, &TriangulationChecks::default()).is_none());
        // A point behind the cameras fails cheirality.
        let behind = Vector3::new(0.0, 0.0, -10.0);
        let obs: Vec<[f64; 2]> = views.iter().map(|v| project(v, &behind)).collect();
        assert!(triangulate_checked(&views, &obs, 500.0, &TriangulationChecks::default()).is_none());
        // A far point seen under a tiny angle fails the angle check.
        let far = Vector3::new(0.0, 0.0, 1e4);
        let obs: Vec<[f64; 2]> = views[..2].iter().map(|v| project(v, &far)).collect();
        assert!(triangulate_checked(&views[..2], &obs, 500.0, &TriangulationChecks::default()).is_none());
        // Parallel rays and single rays give nothing.
        let ray = Ray {
            centre: Vector3::zeros(),
            direction: Vector3::z(),
        };
        assert!(intersect_rays(&[ray, ray]).is_none());
        assert!(intersect_rays(&[ray]).is_none());
    }

    #[test]
    fn triangulates_distorted_pixels() {
        let views = look_views();
        let (k, k1) = ([500.0, 320.0, 240.0], 0.05);
        let truth = Vector3::new(2.5, -2.0, 1.0);
        let pixels: Vec<[f64; 2]> = views
            .iter()
            .map(|v| crate::geometry::distortion::normalized_to_pixel(k, k1, project(v, &truth)))
            .collect();
        let checks = TriangulationChecks::default();
        let x = triangulate_checked_pixels(&views, &pixels, k, k1, &checks).unwrap();
        assert!((x - truth).norm() < 1e-9, "{x:?}");
        for (v, p) in views.iter().zip(&pixels) {
            assert!(pixel_reprojection_error(v, &x, p, k, k1).unwrap() < 1e-6);
        }
        // The same pixels read as a pinhole miss by more than the threshold somewhere, or triangulate
        // elsewhere.
        let pinhole = triangulate_checked_pixels(&views, &pixels, k, 0.0, &checks);
        assert!(pinhole.is_none_or(|p| (p - truth).norm() > 1e-3));
        // An outlier pixel fails the check.
        let mut bad = pixels.clone();
        bad[1][1] += 20.0;
        assert!(triangulate_checked_pixels(&views, &bad, k, k1, &checks).is_none());
    }
}
