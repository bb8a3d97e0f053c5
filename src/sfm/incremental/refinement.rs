//! Bundle adjustment of the mapper, during registration and at the end (stage 6).

use indicatif::ProgressBar;
use nalgebra::Vector3;

use super::mapper::Mapper;
use super::{IncrementalOptions, MAX_K1};
use crate::geometry::Pose;
use crate::geometry::bundle::{BundleOptions, BundleProblem, Observation, bundle_adjust};
use crate::geometry::triangulate::max_triangulation_angle;

impl<'a> Mapper<'a> {
    /// The final refinement with `final_options` (the tighter thresholds): bundle adjustment and
    /// retriangulation, every image registered again, and the principal point when asked.
    pub(super) fn refine_final(&mut self, final_options: &'a IncrementalOptions, progress: &ProgressBar) {
        self.options = final_options;
        self.bundle(40, true);
        self.retriangulate();
        progress.set_message("re-registering images");
        if self.reregister_all() > 0 {
            self.bundle(30, true);
            self.retriangulate();
        }
        self.bundle(20, true);
        if self.options.refine_principal_point {
            self.bundle_with_principal_point(20);
        }
    }

    pub(super) fn bundle(&mut self, iterations: usize, refine_focal: bool) {
        self.bundle_inner(iterations, refine_focal && self.options.refine_focal, false);
    }

    pub(super) fn bundle_with_principal_point(&mut self, iterations: usize) {
        self.bundle_inner(iterations, self.options.refine_focal, true);
    }

    /// Global bundle adjustment over the registered images and the points with two or more good
    /// observations; afterwards points that lost support (outliers, too small an angle) are removed.
    pub(super) fn bundle_inner(
        &mut self,
        iterations: usize,
        refine_focal: bool,
        refine_principal_point: bool,
    ) {
        let registered: Vec<usize> = (0..self.poses.len())
            .filter(|&i| self.poses[i].is_some())
            .collect();
        let mut camera_index = vec![usize::MAX; self.poses.len()];
        for (k, &i) in registered.iter().enumerate() {
            camera_index[i] = k;
        }
        let mut point_tracks = Vec::new();
        let mut points = Vec::new();
        let mut observations = Vec::new();
        for t in 0..self.tracks.len() {
            let good = self.good_observations(t);
            if good.len() < 2 {
                self.points[t] = None;
                continue;
            }
            let p = points.len();
            points.push(self.points[t].unwrap());
            point_tracks.push(t);
            for (im, kp) in good {
                observations.push(Observation {
                    camera: camera_index[im],
                    point: p,
                    pixel: self.images[im].keypoints[kp],
                });
            }
        }
        let mut problem = BundleProblem {
            rotations: registered
                .iter()
                .map(|&i| self.poses[i].unwrap().rotation)
                .collect(),
            translations: registered
                .iter()
                .map(|&i| self.poses[i].unwrap().translation)
                .collect(),
            intrinsics: self.intrinsics,
            k1: self.k1,
            points,
            observations,
        };
        let refine_k1 = refine_focal
            && self
                .options
                .refine_k1_from_images
                .is_some_and(|from| registered.len() >= from);
        let constant: Vec<bool> = registered.iter().map(|&i| i == self.anchor).collect();
        let options = BundleOptions {
            max_iterations: iterations,
            huber_threshold: self.options.huber_threshold,
            refine_focal,
            refine_principal_point,
            refine_k1,
            k1_prior_sigma: crate::geometry::bundle::DEFAULT_K1_PRIOR_SIGMA,
            refine_points: true,
            constant_cameras: constant,
            function_tolerance: 1e-5,
        };
        bundle_adjust(&mut problem, &options);
        // Keep the focal length physical even if a degenerate configuration pulls it away.
        if problem.intrinsics[0] > 0.0 && problem.intrinsics[0].is_finite() {
            self.intrinsics = problem.intrinsics;
        }
        if problem.k1.is_finite() && problem.k1.abs() <= MAX_K1 {
            self.k1 = problem.k1;
        }
        for (k, &i) in registered.iter().enumerate() {
            self.poses[i] = Some(Pose {
                rotation: problem.rotations[k],
                translation: problem.translations[k],
            });
        }
        let min_angle = self.options.min_triangulation_angle_deg.to_radians();
        for (p, &t) in point_tracks.iter().enumerate() {
            self.points[t] = Some(problem.points[p]);
            let good = self.good_observations(t);
            let centres: Vec<Vector3<f64>> = good
                .iter()
                .map(|&(im, _)| self.poses[im].unwrap().centre())
                .collect();
            if good.len() < 2 || max_triangulation_angle(&problem.points[p], &centres) < min_angle {
                self.points[t] = None;
            }
        }
    }
}
