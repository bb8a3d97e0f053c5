//! Bundle adjustment of a whole reconstruction: every registered camera, the shared focal length and
//! every track, after the pieces of a capture have been put together.

use super::Reconstruction;
use crate::geometry::Pose;
use crate::geometry::bundle::{BundleOptions, BundleProblem, Observation, bundle_adjust};

/// What the bundle adjustment over the whole set did.
#[derive(Clone, Debug)]
pub struct BundleSummary {
    pub cameras: usize,
    pub points: usize,
    pub observations: usize,
    pub iterations: usize,
    /// RMS reprojection error (px) before and after.
    pub initial_rms: f64,
    pub final_rms: f64,
}

/// The bundle adjustment over the whole set is skipped above this many registered images.
pub const MAX_BUNDLE_CAMERAS: usize = 400;

/// Bundle adjustment ([`crate::geometry::bundle`]) of all registered cameras, the shared focal length and
/// the merged tracks, the first registered camera held constant. `None` without tracks or above
/// [`MAX_BUNDLE_CAMERAS`] cameras.
pub fn bundle_whole_set(reconstruction: &mut Reconstruction) -> Option<BundleSummary> {
    let registered: Vec<usize> = (0..reconstruction.poses.len())
        .filter(|&i| reconstruction.poses[i].is_some())
        .collect();
    if registered.len() > MAX_BUNDLE_CAMERAS || registered.len() < 2 {
        return None;
    }
    let mut camera = vec![usize::MAX; reconstruction.poses.len()];
    for (k, &i) in registered.iter().enumerate() {
        camera[i] = k;
    }
    let mut points = Vec::new();
    let mut owners = Vec::new();
    let mut observations = Vec::new();
    for (id, point) in reconstruction.points.iter().enumerate() {
        if point.track.len() < 2 {
            continue;
        }
        for (&(image, _), &pixel) in point.track.iter().zip(&point.pixels) {
            observations.push(Observation {
                camera: camera[image],
                point: points.len(),
                pixel,
            });
        }
        points.push(point.position);
        owners.push(id);
    }
    if points.is_empty() {
        return None;
    }
    let mut problem = BundleProblem {
        rotations: registered
            .iter()
            .map(|&i| reconstruction.poses[i].unwrap().rotation)
            .collect(),
        translations: registered
            .iter()
            .map(|&i| reconstruction.poses[i].unwrap().translation)
            .collect(),
        intrinsics: reconstruction.intrinsics,
        k1: reconstruction.k1,
        points,
        observations,
    };
    let initial_rms = problem.rms_error();
    let options = BundleOptions {
        constant_cameras: (0..registered.len()).map(|k| k == 0).collect(),
        // Sessions whose cameras have radial distortion (the feature pipeline) keep refining it.
        refine_k1: reconstruction.k1 != 0.0,
        ..BundleOptions::default()
    };
    let report = bundle_adjust(&mut problem, &options);
    // A degenerate configuration may pull the focal length away; keep the cameras physical.
    if !(problem.intrinsics[0] > 0.0 && problem.intrinsics[0].is_finite()) {
        return None;
    }
    reconstruction.intrinsics = problem.intrinsics;
    if problem.k1.is_finite() {
        reconstruction.k1 = problem.k1;
    }
    for (k, &i) in registered.iter().enumerate() {
        reconstruction.poses[i] = Some(Pose {
            rotation: problem.rotations[k],
            translation: problem.translations[k],
        });
    }
    for (p, &id) in problem.points.iter().zip(&owners) {
        reconstruction.points[id].position = *p;
    }
    Some(BundleSummary {
        cameras: registered.len(),
        points: owners.len(),
        observations: problem.observations.len(),
        iterations: report.iterations,
        initial_rms,
        final_rms: report.rms_error,
    })
}
