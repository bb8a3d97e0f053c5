//! Tracks and their points: triangulation with the checks, and new or extended tracks from the
//! putative matches of registered partner images.

use nalgebra::{Vector2, Vector3};

use super::mapper::Mapper;
use crate::geometry::essential::{essential_from_pose, fundamental_from_essential, sampson_error_sq};
use crate::geometry::triangulate::{Ray, intersect_rays, max_triangulation_angle};
use crate::sfm::tracks::Track;

impl Mapper<'_> {
    /// Every track's point afresh from the current poses (`None` where the checks fail).
    pub(super) fn triangulate_all_tracks(&mut self) {
        for t in 0..self.tracks.len() {
            self.points[t] = self.triangulate_track(t);
        }
    }

    /// Triangulates a track from its registered observations (all of them, else the best pair that
    /// passes the checks, extended by the observations that agree with it).
    pub(super) fn triangulate_track(&self, t: usize) -> Option<Vector3<f64>> {
        let obs: Vec<(usize, usize)> = self.tracks[t]
            .observations
            .iter()
            .copied()
            .filter(|&(im, _)| self.poses[im].is_some())
            .collect();
        if obs.len() < 2 {
            return None;
        }
        let checks = self.checks();
        let solve = |subset: &[(usize, usize)]| -> Option<Vector3<f64>> {
            let rays: Vec<Ray> = subset
                .iter()
                .map(|&(im, kp)| {
                    let v = self.poses[im].unwrap();
                    let [x, y] = self.normalized(im, kp);
                    Ray {
                        centre: v.centre(),
                        direction: (v.rotation.transpose() * Vector3::new(x, y, 1.0)).normalize(),
                    }
                })
                .collect();
            let point = intersect_rays(&rays)?;
            for &(im, kp) in subset {
                if self.observation_error(im, kp, &point)? > checks.max_reprojection_error {
                    return None;
                }
            }
            let centres: Vec<Vector3<f64>> = subset
                .iter()
                .map(|&(im, _)| self.poses[im].unwrap().centre())
                .collect();
            (max_triangulation_angle(&point, &centres) >= checks.min_angle).then_some(point)
        };
        if let Some(p) = solve(&obs) {
            return Some(p);
        }
        if obs.len() == 2 {
            return None;
        }
        // An outlier observation spoils the joint solve: take the pair (among the first few) whose point
        // agrees with the most observations, and refit on those.
        let mut best: Option<(usize, Vec<(usize, usize)>)> = None;
        let limit = obs.len().min(6);
        for x in 0..limit {
            for y in x + 1..limit {
                let Some(p) = solve(&[obs[x], obs[y]]) else {
                    continue;
                };
                let agree: Vec<(usize, usize)> = obs
                    .iter()
                    .copied()
                    .filter(|&(im, kp)| {
                        self.observation_error(im, kp, &p)
                            .is_some_and(|e| e <= checks.max_reprojection_error)
                    })
                    .collect();
                if best.as_ref().is_none_or(|(c, _)| agree.len() > *c) {
                    best = Some((agree.len(), agree));
                }
            }
        }
        let (_, agree) = best?;
        solve(&agree)
    }

    /// Triangulates every track that has no point yet.
    pub(super) fn retriangulate(&mut self) {
        for t in 0..self.tracks.len() {
            if self.points[t].is_none() {
                self.points[t] = self.triangulate_track(t);
            }
        }
    }

    /// The putative matches of the newly registered `image` with registered partners that agree with both
    /// poses (Sampson distance under `reverify_max_error_px`): a match between two keypoints without
    /// tracks starts a track, a match of a keypoint without a track to a track without that image joins
    /// it (when the track's point, if any, reprojects within the threshold).
    pub(super) fn link_partners(&mut self, image: usize) {
        let Some(pv) = self.poses[image] else { return };
        let [f, cx, cy] = self.intrinsics;
        let k = [f, f, cx, cy];
        let threshold_sq = self.options.reverify_max_error_px.powi(2);
        let partners = std::mem::take(&mut self.partners[image]);
        for (other, matches) in &partners {
            let Some(pu) = self.poses[*other] else { continue };
            // x_image = R x_other + t.
            let rotation = pv.rotation * pu.rotation.transpose();
            let Some(translation) = (pv.translation - rotation * pu.translation).try_normalize(1e-12) else {
                continue;
            };
            let fundamental = fundamental_from_essential(&essential_from_pose(&rotation, &translation), k, k);
            for &(own, theirs) in matches {
                let (own, theirs) = (own as usize, theirs as usize);
                let (Some(&a), Some(&b)) = (
                    self.images[*other].keypoints.get(theirs),
                    self.images[image].keypoints.get(own),
                ) else {
                    continue;
                };
                let (a, b) = (Vector2::new(a[0], a[1]), Vector2::new(b[0], b[1]));
                if sampson_error_sq(&fundamental, &a, &b) >= threshold_sq {
                    continue;
                }
                match (self.track_of[*other][theirs], self.track_of[image][own]) {
                    (None, None) => {
                        let t = self.tracks.len() as u32;
                        let mut observations = vec![(*other, theirs), (image, own)];
                        observations.sort_unstable();
                        self.tracks.push(Track { observations });
                        self.points.push(None);
                        self.track_of[*other][theirs] = Some(t);
                        self.track_of[image][own] = Some(t);
                    }
                    (Some(t), None) => self.try_join(t, image, own),
                    (None, Some(t)) => self.try_join(t, *other, theirs),
                    _ => {}
                }
            }
        }
        self.partners[image] = partners;
    }

    /// Adds keypoint `kp` of `image` to track `t` when the track has no observation in that image and its
    /// point, if triangulated, reprojects there within the threshold.
    pub(super) fn try_join(&mut self, t: u32, image: usize, kp: usize) {
        if self.tracks[t as usize].observations.iter().any(|o| o.0 == image) {
            return;
        }
        if let Some(p) = self.points[t as usize]
            && self
                .observation_error(image, kp, &p)
                .is_none_or(|e| e > self.options.max_reprojection_error)
        {
            return;
        }
        self.add_observation(t, image, kp);
    }
}
