//! Stage 5 of the mapper: images registered one at a time against the points so far, each with two
//! pose hypotheses, and registered again once the structure is finished.

use indicatif::ProgressBar;
use nalgebra::Vector3;

use super::mapper::Mapper;
use crate::geometry::Pose;
use crate::geometry::bundle::{BundleOptions, BundleProblem, Observation, bundle_adjust};
use crate::geometry::pnp::{KnownRotationParams, PnpParams, centre_from_known_rotation, pose_from_points};
use crate::geometry::rotation::rotation_angle;

/// While some image can be registered with this many times `min_registration_inliers` supporting
/// keypoints, weaker poses wait.
const STRICT_SUPPORT_FACTOR: usize = 4;

impl Mapper<'_> {
    /// Registers images until none can be added: the best-connected candidates first; when none
    /// registers, a full bundle adjustment and retriangulation get one more chance, then weaker poses
    /// are accepted one at a time.
    pub(super) fn register_remaining(&mut self, progress: &ProgressBar) {
        let n = self.poses.len();
        let options = self.options;
        let mut last_bundle = 2;
        // Registered count at the last time no image could be added; a full bundle adjustment and
        // retriangulation then get one more chance to make images registrable.
        let mut stuck_at: Option<usize> = None;
        let mut failed_at: Vec<usize> = vec![usize::MAX; n];
        // Registration first asks for a well supported pose (a weakly supported one is often wrong while
        // few points exist); only when no image passes that are weaker poses accepted, one at a time.
        let strict_support = options.min_registration_inliers * STRICT_SUPPORT_FACTOR;
        let mut relaxed = false;
        loop {
            let registered = self.registered();
            // Images with the most correspondences through verified tracks first, then through putative
            // matches.
            let mut candidates: Vec<((usize, usize), usize)> = (0..n)
                .filter(|&i| self.poses[i].is_none() && failed_at[i] != registered)
                .map(|i| ((self.visible_points(i), self.correspondence_count(i)), i))
                .filter(|&((_, count), _)| count >= options.min_registration_inliers)
                .collect();
            candidates.sort_by(|a, b| b.cmp(a));
            let mut added = false;
            let min_support = if relaxed {
                options.min_registration_inliers
            } else {
                strict_support
            };
            for &(_, image) in candidates.iter().take(5) {
                if self.register(image, min_support) {
                    added = true;
                    progress.inc(1);
                    break;
                }
                failed_at[image] = registered;
            }
            if added {
                relaxed = false;
                let registered = self.registered();
                if registered as f64 >= last_bundle as f64 * 1.3 {
                    self.bundle(10, registered >= 4);
                    last_bundle = registered;
                }
                continue;
            }
            if stuck_at == Some(registered) {
                if relaxed {
                    break;
                }
                relaxed = true;
                failed_at.iter_mut().for_each(|f| *f = usize::MAX);
                continue;
            }
            stuck_at = Some(registered);
            self.bundle(30, true);
            self.retriangulate();
            failed_at.iter_mut().for_each(|f| *f = usize::MAX);
        }
    }

    /// Registers `image`. Two hypotheses: the averaged rotation with the centre from 2-point RANSAC, and a
    /// full pose from three-point RANSAC ([`pose_from_points`]), which does not trust the averaged rotation
    /// (a block of images can be rotated together when wrong pairs agreed during rotation growth). Each
    /// is refined with the points held fixed; the full pose wins when it explains clearly more keypoints.
    /// The pose needs `min_support` keypoints that reproject within the threshold. Then the correspondences found through partner images join their tracks, the partners' putative
    /// matches consistent with both poses extend or start tracks, and new points are triangulated.
    pub(super) fn register(&mut self, image: usize, min_support: usize) -> bool {
        let correspondences = self.correspondences(image);
        let min_inliers = self.options.min_registration_inliers;
        if correspondences.len() < min_inliers {
            return false;
        }
        let points: Vec<Vector3<f64>> = correspondences.iter().map(|c| c.0).collect();
        let keypoints: Vec<usize> = correspondences.iter().map(|c| c.1).collect();
        let observations: Vec<[f64; 2]> = keypoints.iter().map(|&kp| self.normalized(image, kp)).collect();
        let focal = self.intrinsics[0];
        let mut best: Option<(Pose, usize)> = None;
        if let Some(rotation) = self.averaged[image] {
            let params = KnownRotationParams {
                max_error_px: 2.0 * self.options.max_reprojection_error,
                focal,
                iterations: 200,
                seed: image as u64,
            };
            if let Some(found) = centre_from_known_rotation(&rotation, &points, &observations, &params)
                && found.inliers.len() >= min_inliers
            {
                let start = Pose {
                    rotation,
                    translation: -(rotation * found.centre),
                };
                let pose = self.refine_pose(image, start, &points, &keypoints, &found.inliers);
                let support = self.supported_keypoints(image, &pose, &points, &keypoints);
                if support >= min_support.max(min_inliers) {
                    best = Some((pose, support));
                }
            }
        }
        let params = PnpParams {
            max_error_px: self.options.max_reprojection_error,
            focal,
            min_iterations: 100,
            max_iterations: 2000,
            confidence: 0.999,
            seed: image as u64 ^ 0x0070_6e70,
        };
        if let Some(found) = pose_from_points(&points, &observations, &params)
            && found.inliers.len() >= 2 * min_inliers
        {
            let start = found.pose;
            let pose = self.refine_pose(image, start, &points, &keypoints, &found.inliers);
            let support = self.supported_keypoints(image, &pose, &points, &keypoints);
            let wins = match best {
                None => support >= min_support.max(2 * min_inliers),
                Some((_, known)) => support > known + (known / 10).max(5),
            };
            if wins {
                best = Some((pose, support));
                self.averaged[image] = Some(pose.rotation);
            }
        }
        let Some((pose, _)) = best else {
            return false;
        };
        self.poses[image] = Some(pose);
        // Correspondences through partners join their tracks: per keypoint the best-fitting track, per
        // track one keypoint.
        let mut attach: Vec<(f64, usize, u32)> = correspondences
            .iter()
            .filter(|c| !c.3)
            .filter_map(|&(p, kp, t, _)| {
                self.observation_error(image, kp, &p)
                    .filter(|&e| e <= self.options.max_reprojection_error)
                    .map(|e| (e, kp, t))
            })
            .collect();
        attach.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut used_tracks = std::collections::HashSet::new();
        for (_, kp, t) in attach {
            if self.track_of[image][kp].is_none() && used_tracks.insert(t) {
                self.add_observation(t, image, kp);
            }
        }
        self.link_partners(image);
        for kp in 0..self.track_of[image].len() {
            if let Some(t) = self.track_of[image][kp]
                && self.points[t as usize].is_none()
            {
                self.points[t as usize] = self.triangulate_track(t as usize);
            }
        }
        true
    }

    /// Registers every image again against the finished structure, its current pose competing as the
    /// known-rotation hypothesis with a fresh full-pose RANSAC: an image registered early with a wrong
    /// pose (while its nearest neighbours were missing) is moved to the pose its neighbours' points
    /// support. Returns how many images turned by more than `max_rotation_residual_deg`.
    pub(super) fn reregister_all(&mut self) -> usize {
        let mut changed = 0;
        for image in 0..self.poses.len() {
            let Some(old) = self.poses[image] else { continue };
            if image == self.anchor {
                continue;
            }
            let averaged = self.averaged[image];
            self.averaged[image] = Some(old.rotation);
            self.poses[image] = None;
            if !self.register(image, self.options.min_registration_inliers) {
                self.poses[image] = Some(old);
                self.averaged[image] = averaged;
                continue;
            }
            let new = self.poses[image].unwrap_or(old);
            if rotation_angle(&new.rotation, &old.rotation).to_degrees()
                > self.options.max_rotation_residual_deg
            {
                changed += 1;
            }
        }
        changed
    }

    /// The 2-D–3-D correspondences of `image`: its keypoints whose track has a point (`from_track`), then
    /// keypoints without a track whose putative match in a registered partner image has a point. Each is
    /// `(point, keypoint, track, from_track)`. Only points that two other registered images see count,
    /// so that an image being registered again is not judged by points its own pose placed.
    pub(super) fn correspondences(&self, image: usize) -> Vec<(Vector3<f64>, usize, u32, bool)> {
        let mut out = Vec::new();
        for (kp, track) in self.track_of[image].iter().enumerate() {
            if let Some(t) = *track
                && let Some(p) = self.points[t as usize]
                && self.registered_views(t as usize, image) >= 2
            {
                out.push((p, kp, t, true));
            }
        }
        let mut seen = std::collections::HashSet::new();
        for (other, matches) in &self.partners[image] {
            if self.poses[*other].is_none() {
                continue;
            }
            for &(own, theirs) in matches {
                let (own, theirs) = (own as usize, theirs as usize);
                if own >= self.track_of[image].len() || self.track_of[image][own].is_some() {
                    continue;
                }
                let Some(Some(t)) = self.track_of[*other].get(theirs) else {
                    continue;
                };
                if self.tracks[*t as usize].observations.iter().any(|o| o.0 == image) {
                    continue;
                }
                if let Some(p) = self.points[*t as usize]
                    && self.registered_views(*t as usize, image) >= 2
                    && seen.insert((own, *t))
                {
                    out.push((p, own, *t, false));
                }
            }
        }
        out
    }

    /// Registered images other than `image` that observe track `t`.
    pub(super) fn registered_views(&self, t: usize, image: usize) -> usize {
        self.tracks[t]
            .observations
            .iter()
            .filter(|&&(im, _)| im != image && self.poses[im].is_some())
            .count()
    }

    /// How many 2-D–3-D correspondences [`Self::correspondences`] would give (without de-duplication).
    pub(super) fn correspondence_count(&self, image: usize) -> usize {
        let mut count = self.visible_points(image);
        for (other, matches) in &self.partners[image] {
            if self.poses[*other].is_none() {
                continue;
            }
            count += matches
                .iter()
                .filter(|&&(own, theirs)| {
                    self.track_of[image]
                        .get(own as usize)
                        .is_some_and(|t| t.is_none())
                        && self.track_of[*other]
                            .get(theirs as usize)
                            .is_some_and(|t| t.is_some_and(|t| self.points[t as usize].is_some()))
                })
                .count();
        }
        count
    }

    /// Full-pose refinement of `image` on the correspondences `inliers` with the points held fixed.
    pub(super) fn refine_pose(
        &self,
        image: usize,
        pose: Pose,
        points: &[Vector3<f64>],
        keypoints: &[usize],
        inliers: &[usize],
    ) -> Pose {
        let mut problem = BundleProblem {
            rotations: vec![pose.rotation],
            translations: vec![pose.translation],
            intrinsics: self.intrinsics,
            k1: self.k1,
            points: inliers.iter().map(|&k| points[k]).collect(),
            observations: inliers
                .iter()
                .enumerate()
                .map(|(p, &k)| Observation {
                    camera: 0,
                    point: p,
                    pixel: self.images[image].keypoints[keypoints[k]],
                })
                .collect(),
        };
        let options = BundleOptions {
            max_iterations: 10,
            huber_threshold: self.options.huber_threshold,
            refine_focal: false,
            refine_principal_point: false,
            refine_k1: false,
            k1_prior_sigma: f64::INFINITY,
            refine_points: false,
            constant_cameras: Vec::new(),
            function_tolerance: 1e-6,
        };
        bundle_adjust(&mut problem, &options);
        Pose {
            rotation: problem.rotations[0],
            translation: problem.translations[0],
        }
    }

    /// Distinct keypoints of `image` whose correspondence reprojects within the threshold under `pose`.
    pub(super) fn supported_keypoints(
        &self,
        image: usize,
        pose: &Pose,
        points: &[Vector3<f64>],
        keypoints: &[usize],
    ) -> usize {
        let mut good: Vec<usize> = (0..points.len())
            .filter(|&k| {
                self.pose_error(pose, image, keypoints[k], &points[k])
                    .is_some_and(|e| e <= self.options.max_reprojection_error)
            })
            .map(|k| keypoints[k])
            .collect();
        good.sort_unstable();
        good.dedup();
        good.len()
    }
}
