//! Camera position from 2-D–3-D correspondences when the camera's rotation is known (from rotation
//! averaging). With the rotation fixed, every correspondence says the centre lies on the line through the
//! 3-D point along its world-frame bearing, so two correspondences determine the centre (the minimal
//! sample) and all inliers give it linearly (the rays' least-squares intersection). This is the
//! registration step of hybrid SfM (Cui et al., "HSfM: Hybrid Structure-from-Motion", CVPR 2017).

use nalgebra::{Matrix3, Vector3};
use rand::{RngExt, SeedableRng};

use super::triangulate::{Ray, intersect_rays};

/// Settings of [`centre_from_known_rotation`].
#[derive(Clone, Debug)]
pub struct KnownRotationParams {
    /// Inlier threshold on the reprojection error, pixels.
    pub max_error_px: f64,
    /// Focal length in pixels (turns normalised errors into pixels).
    pub focal: f64,
    pub iterations: usize,
    pub seed: u64,
}

/// The centre estimate and the indices of its inliers (ascending).
#[derive(Clone, Debug)]
pub struct KnownRotationPose {
    pub centre: Vector3<f64>,
    pub inliers: Vec<usize>,
}

fn pixel_error(
    rotation: &Matrix3<f64>,
    centre: &Vector3<f64>,
    point: &Vector3<f64>,
    obs: &[f64; 2],
    f: f64,
) -> Option<f64> {
    let p = rotation * (point - centre);
    (p.z > 1e-9).then(|| f * (p.x / p.z - obs[0]).hypot(p.y / p.z - obs[1]))
}

fn inliers_of(
    rotation: &Matrix3<f64>,
    centre: &Vector3<f64>,
    points: &[Vector3<f64>],
    observations: &[[f64; 2]],
    params: &KnownRotationParams,
) -> Vec<usize> {
    (0..points.len())
        .filter(|&k| {
            pixel_error(rotation, centre, &points[k], &observations[k], params.focal)
                .is_some_and(|e| e <= params.max_error_px)
        })
        .collect()
}

/// RANSAC over 2-point samples for the centre of a camera with world-to-camera `rotation`, seeing 3-D
/// `points` at normalised image coordinates `observations`; then a least-squares refit on the inliers.
/// `None` with fewer than two correspondences or when no sample has two inliers.
pub fn centre_from_known_rotation(
    rotation: &Matrix3<f64>,
    points: &[Vector3<f64>],
    observations: &[[f64; 2]],
    params: &KnownRotationParams,
) -> Option<KnownRotationPose> {
    let n = points.len().min(observations.len());
    if n < 2 {
        return None;
    }
    let rays: Vec<Ray> = (0..n)
        .map(|k| Ray {
            centre: points[k],
            direction: (rotation.transpose() * Vector3::new(observations[k][0], observations[k][1], 1.0))
                .normalize(),
        })
        .collect();
    let mut rng = rand::rngs::StdRng::seed_from_u64(params.seed);
    let mut best: Option<KnownRotationPose> = None;
    for _ in 0..params.iterations {
        let a = rng.random_range(0..n);
        let b = rng.random_range(0..n);
        if a == b {
            continue;
        }
        let Some(centre) = intersect_rays(&[rays[a], rays[b]]) else {
            continue;
        };
        let inliers = inliers_of(rotation, &centre, points, observations, params);
        if inliers.len() >= 2 && best.as_ref().is_none_or(|b| inliers.len() > b.inliers.len()) {
            best = Some(KnownRotationPose { centre, inliers });
        }
    }
    let mut best = best?;
    // Refit on the inliers until the inlier set stops growing.
    for _ in 0..3 {
        let subset: Vec<Ray> = best.inliers.iter().map(|&k| rays[k]).collect();
        let Some(centre) = intersect_rays(&subset) else {
            break;
        };
        let inliers = inliers_of(rotation, &centre, points, observations, params);
        if inliers.len() < best.inliers.len() {
            break;
        }
        let grew = inliers.len() > best.inliers.len();
        best = KnownRotationPose { centre, inliers };
        if !grew {
            break;
        }
    }
    Some(best)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::rotation::exp_so3;

    #[test]
    fn finds_the_centre_among_outliers() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(4);
        let rotation = exp_so3(&Vector3::new(0.1, -0.3, 0.05));
        let centre = Vector3::new(1.0, -0.5, -6.0);
        let mut points = Vec::new();
        let mut observations = Vec::new();
        for k in 0..100 {
            let x = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            );
            let p = rotation * (x - centre);
            let mut o = [
                p.x / p.z + rng.random_range(-0.5..0.5) / 500.0,
                p.y / p.z + rng.random_range(-0.5..0.5) / 500.0,
            ];
            if k % 3 == 0 {
                o[0] += rng.random_range(0.05..0.2);
            }
            points.push(x);
            observations.push(o);
        }
        let params = KnownRotationParams {
            max_error_px: 3.0,
            focal: 500.0,
            iterations: 100,
            seed: 1,
        };
        let pose = centre_from_known_rotation(&rotation, &points, &observations, &params).unwrap();
        assert!(
            (pose.centre - centre).norm() < 0.05,
            "centre error {}",
            (pose.centre - centre).norm()
        );
        assert!(pose.inliers.iter().all(|k| k % 3 != 0));
        assert!(pose.inliers.len() >= 60);
        assert!(centre_from_known_rotation(&rotation, &points[..1], &observations[..1], &params).is_none());
    }
}
