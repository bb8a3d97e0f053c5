//! Sparse points for a scene whose cameras are already known (what COLMAP's `point_triangulator` does):
//! ORB features of the images, their keypoints undistorted where an image still has lens distortion, the
//! pairs [`crate::features::select_pairs`] picks, matches kept where they fit the pair's epipolar
//! geometry from the known cameras, tracks across images, and each track
//! triangulated from the known cameras with the reconstruction's angle, cheirality and reprojection
//! checks. The trainer starts from these points when a posed scene has none of its own (an LLFF or
//! ground-truth poses.json): random Gaussians cost several dB there (VGGT-X's ablation), and the
//! COLMAP-free run starts from its own SfM points and these, triangulated with its cameras.

use std::path::PathBuf;

use anyhow::{Result, ensure};
use nalgebra::{Matrix3, Vector2, Vector3};
use rayon::prelude::*;

use super::pipeline::{Detector, Positioning, SfmOptions, detect_all, stage_bar};
use super::tracks::build_tracks;
use crate::camera::Camera;
use crate::features::matching::PairMatches;
use crate::features::{match_features, select_pairs};
use crate::geometry::Pose;
use crate::geometry::essential::{essential_from_pose, fundamental_from_essential, sampson_error_sq};
use crate::geometry::triangulate::{TriangulationChecks, intersect_rays, max_triangulation_angle};
use crate::point_cloud::PointCloud;
use crate::scene::Distortion;

/// Thresholds of [`triangulate_known_cameras`].
#[derive(Clone, Debug)]
pub struct KnownCameraOptions {
    /// Largest Sampson distance (pixels of the cameras' image size) of a kept match.
    pub max_epipolar_error: f64,
    /// Fewest epipolar inliers for a pair's matches to be used.
    pub min_pair_inliers: usize,
    /// Largest reprojection error (pixels) of every observation of a kept point.
    pub max_reprojection_error: f64,
    /// Smallest angle (degrees) between the rays of a kept point.
    pub min_triangulation_angle_deg: f64,
}

impl Default for KnownCameraOptions {
    fn default() -> Self {
        KnownCameraOptions {
            max_epipolar_error: 2.0,
            min_pair_inliers: 15,
            max_reprojection_error: 2.0,
            min_triangulation_angle_deg: TriangulationChecks::default().min_angle.to_degrees(),
        }
    }
}

fn intrinsics_of(camera: &Camera) -> [f64; 4] {
    [camera.fx, camera.fy, camera.cx, camera.cy].map(f64::from)
}

/// The fundamental matrix of cameras `a` → `b` (`x_bᵀ F x_a = 0` in pixels).
fn fundamental(a: &Camera, b: &Camera) -> Matrix3<f64> {
    let (va, vb) = (Pose::from_camera(a), Pose::from_camera(b));
    let rotation = vb.rotation * va.rotation.transpose();
    let translation = vb.translation - rotation * va.translation;
    fundamental_from_essential(
        &essential_from_pose(&rotation, &translation),
        intrinsics_of(a),
        intrinsics_of(b),
    )
}

/// Triangulated points (with the colours of their keypoints) of `images` seen by `cameras` (one camera
/// per image, world-to-camera, and the lens distortion still in each image; an image file of another
/// size than its camera is matched at its own size with the camera scaled to it, and the thresholds are
/// in its pixels). Errors name an unreadable image.
pub fn triangulate_known_cameras(
    images: &[PathBuf],
    cameras: &[Camera],
    distortions: &[Option<Distortion>],
    options: &KnownCameraOptions,
    progress: bool,
) -> Result<PointCloud> {
    ensure!(
        images.len() == cameras.len() && images.len() == distortions.len(),
        "{} images but {} cameras and {} distortions",
        images.len(),
        cameras.len(),
        distortions.len()
    );
    // ORB: the cameras are known, so the epipolar check removes wrong matches and speed decides.
    let sfm = SfmOptions::with_method(Detector::Orb, Positioning::Incremental);
    let features = detect_all(images, &sfm.features, progress)?;
    let cameras: Vec<Camera> = cameras
        .iter()
        .zip(&features)
        .map(|(c, f)| c.scaled(f.width, f.height))
        .collect();
    // The geometry below is the pinhole's: each keypoint as the ideal camera sees it (distortion is on
    // normalised coordinates, so the scaled camera serves). One that cannot be undistorted is NaN,
    // which passes no epipolar test.
    let pixels: Vec<Vec<Vector2<f64>>> = features
        .iter()
        .zip(&cameras)
        .zip(distortions)
        .map(|((f, camera), distortion)| {
            let lens = distortion.filter(|d| !d.is_zero());
            f.keypoints
                .iter()
                .map(|k| {
                    let pixel = [f64::from(k.x), f64::from(k.y)];
                    let [u, v] = lens
                        .map_or(Some(pixel), |d| d.undistort_pixel(camera, pixel))
                        .unwrap_or([f64::NAN; 2]);
                    Vector2::new(u, v)
                })
                .collect()
        })
        .collect();
    let pairs = select_pairs(&features, sfm.pairs);
    let bar = stage_bar(progress, pairs.len() as u64, "matching");
    let max_sq = options.max_epipolar_error * options.max_epipolar_error;
    let matches: Vec<PairMatches> = pairs
        .par_iter()
        .filter_map(|&(i, j)| {
            let f = fundamental(&cameras[i], &cameras[j]);
            let inliers: Vec<(u32, u32)> = match_features(&features[i], &features[j], &sfm.matching)
                .into_iter()
                .filter(|&(a, b)| {
                    sampson_error_sq(&f, &pixels[i][a as usize], &pixels[j][b as usize]) <= max_sq
                })
                .collect();
            bar.inc(1);
            (inliers.len() >= options.min_pair_inliers).then_some((i, j, inliers))
        })
        .collect();
    bar.finish();
    let counts: Vec<usize> = pixels.iter().map(Vec::len).collect();
    let tracks = build_tracks(&counts, &matches);
    let views: Vec<Pose> = cameras.iter().map(Pose::from_camera).collect();
    let min_angle = options.min_triangulation_angle_deg.to_radians();
    let points: Vec<([f32; 3], [u8; 3])> = tracks
        .par_iter()
        .filter_map(|track| {
            let obs = &track.observations;
            let rays: Vec<crate::geometry::triangulate::Ray> = obs
                .iter()
                .map(|&(im, kp)| {
                    let [fx, fy, cx, cy] = intrinsics_of(&cameras[im]);
                    let p = pixels[im][kp];
                    let v = &views[im];
                    let direction =
                        v.rotation.transpose() * Vector3::new((p.x - cx) / fx, (p.y - cy) / fy, 1.0);
                    crate::geometry::triangulate::Ray {
                        centre: v.centre(),
                        direction: direction.normalize(),
                    }
                })
                .collect();
            let point = intersect_rays(&rays)?;
            let world = glam::Vec3::new(point.x as f32, point.y as f32, point.z as f32);
            for &(im, kp) in obs {
                let projected = cameras[im].project(world)?;
                let seen = pixels[im][kp];
                if projected.distance(glam::Vec2::new(seen.x as f32, seen.y as f32))
                    > options.max_reprojection_error as f32
                {
                    return None;
                }
            }
            let centres: Vec<Vector3<f64>> = obs.iter().map(|&(im, _)| views[im].centre()).collect();
            if max_triangulation_angle(&point, &centres) < min_angle {
                return None;
            }
            let (im, kp) = obs[0];
            Some((world.to_array(), features[im].colors[kp]))
        })
        .collect();
    Ok(PointCloud {
        positions: points.iter().map(|p| p.0).collect(),
        colors: points.iter().map(|p| p.1).collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::{Mat3, Vec3};

    fn camera(rotation: Mat3, centre: Vec3) -> Camera {
        Camera {
            width: 640,
            height: 480,
            fx: 500.0,
            fy: 510.0,
            cx: 320.0,
            cy: 240.0,
            rotation,
            translation: -(rotation * centre),
        }
    }

    #[test]
    fn the_fundamental_matrix_of_known_cameras_holds_for_projected_points() {
        let a = camera(Mat3::IDENTITY, Vec3::ZERO);
        let b = camera(
            Mat3::from_rotation_y(0.2) * Mat3::from_rotation_x(-0.05),
            Vec3::new(1.0, 0.1, 0.2),
        );
        let f = fundamental(&a, &b);
        let pixel = |c: &Camera, p: Vec3| {
            let q = c.project(p).unwrap();
            Vector2::new(f64::from(q.x), f64::from(q.y))
        };
        for p in [
            Vec3::new(0.3, -0.2, 5.0),
            Vec3::new(-1.0, 0.5, 8.0),
            Vec3::new(0.0, 0.0, 3.0),
        ] {
            let (pa, pb) = (pixel(&a, p), pixel(&b, p));
            assert!(sampson_error_sq(&f, &pa, &pb) < 1e-6, "{p}");
            // A point moved off the epipolar line by 3 px is about 3 px away (Sampson ≈ geometric).
            let moved = pb + Vector2::new(0.0, 3.0);
            let e = sampson_error_sq(&f, &pa, &moved).sqrt();
            assert!(e > 0.5 && e < 3.5, "{e}");
        }
    }
}
