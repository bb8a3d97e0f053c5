//! The mapper's state (poses, tracks and points under construction) and what every stage asks of it.

use nalgebra::{Matrix3, Vector3};

use super::IncrementalOptions;
use super::view_graph::Partner;
use crate::features::matching::PairMatches;
use crate::geometry::Pose;
use crate::geometry::distortion::{pixel_to_normalized, project_distorted};
use crate::geometry::triangulate::TriangulationChecks;
use crate::sfm::tracks::{Track, build_tracks};
use crate::sfm::{GraphStats, ImageObservations, Reconstruction, SparsePoint, VerifiedPair};

pub(super) struct Mapper<'a> {
    pub(super) images: &'a [ImageObservations],
    pub(super) options: &'a IncrementalOptions,
    pub(super) tracks: Vec<Track>,
    /// Per image, per keypoint: its track.
    pub(super) track_of: Vec<Vec<Option<u32>>>,
    pub(super) averaged: Vec<Option<Matrix3<f64>>>,
    pub(super) poses: Vec<Option<Pose>>,
    pub(super) points: Vec<Option<Vector3<f64>>>,
    pub(super) intrinsics: [f64; 3],
    pub(super) initial_intrinsics: [f64; 3],
    /// Shared radial distortion (SIMPLE_RADIAL `k1`), 0 until bundle adjustment refines it.
    pub(super) k1: f64,
    /// The first registered image, held constant in bundle adjustment (the gauge).
    pub(super) anchor: usize,
    /// Per image: its putative matches with other images, `(other image, (own keypoint, other keypoint))`,
    /// for 2-D–3-D correspondences beyond the tracks and for new tracks once both images have poses.
    pub(super) partners: Vec<Vec<Partner>>,
}

impl<'a> Mapper<'a> {
    /// A mapper with no image placed: the tracks of the `consistent` pairs, the averaged rotations, the
    /// shared focal length `focal_prior` and the principal point at the image centre.
    pub(super) fn new(
        images: &'a [ImageObservations],
        options: &'a IncrementalOptions,
        consistent: &[VerifiedPair],
        averaged: Vec<Option<Matrix3<f64>>>,
        focal_prior: f64,
        partners: Vec<Vec<Partner>>,
    ) -> Mapper<'a> {
        let keypoint_counts: Vec<usize> = images.iter().map(|im| im.keypoints.len()).collect();
        let track_pairs: Vec<PairMatches> =
            consistent.iter().map(|p| (p.i, p.j, p.matches.clone())).collect();
        let tracks = build_tracks(&keypoint_counts, &track_pairs);
        let mut track_of: Vec<Vec<Option<u32>>> = keypoint_counts.iter().map(|&c| vec![None; c]).collect();
        for (t, track) in tracks.iter().enumerate() {
            for &(im, kp) in &track.observations {
                track_of[im][kp] = Some(t as u32);
            }
        }
        let (width, height) = (images[0].width as f64, images[0].height as f64);
        let intrinsics = [focal_prior, width / 2.0, height / 2.0];
        Mapper {
            images,
            options,
            points: vec![None; tracks.len()],
            tracks,
            track_of,
            averaged,
            poses: vec![None; images.len()],
            intrinsics,
            initial_intrinsics: intrinsics,
            k1: 0.0,
            anchor: 0,
            partners,
        }
    }

    pub(super) fn registered(&self) -> usize {
        self.poses.iter().filter(|p| p.is_some()).count()
    }

    /// Forgets a failed initial pair (poses, points and any focal change its bundle adjustment made).
    pub(super) fn reset(&mut self) {
        self.poses.iter_mut().for_each(|p| *p = None);
        self.points.iter_mut().for_each(|p| *p = None);
        self.intrinsics = self.initial_intrinsics;
        self.k1 = 0.0;
    }

    /// Normalised coordinates of a keypoint, undistorted with the current `k1`.
    pub(super) fn normalized(&self, image: usize, keypoint: usize) -> [f64; 2] {
        pixel_to_normalized(self.intrinsics, self.k1, self.images[image].keypoints[keypoint])
    }

    pub(super) fn checks(&self) -> TriangulationChecks {
        TriangulationChecks {
            min_angle: self.options.min_triangulation_angle_deg.to_radians(),
            max_reprojection_error: self.options.max_reprojection_error,
        }
    }

    /// Pixel reprojection error of a track observation against a point, or `None` behind the camera.
    pub(super) fn observation_error(
        &self,
        image: usize,
        keypoint: usize,
        point: &Vector3<f64>,
    ) -> Option<f64> {
        self.pose_error(self.poses[image].as_ref()?, image, keypoint, point)
    }

    /// Pixel reprojection error (with the distortion) of keypoint `keypoint` of `image` under `pose`,
    /// `None` behind the camera.
    pub(super) fn pose_error(
        &self,
        pose: &Pose,
        image: usize,
        keypoint: usize,
        point: &Vector3<f64>,
    ) -> Option<f64> {
        let [pu, pv] = project_distorted(&pose.rotation, &pose.translation, self.intrinsics, self.k1, point)?;
        let [u, v] = self.images[image].keypoints[keypoint];
        Some((pu - u).hypot(pv - v))
    }

    /// Number of keypoints of `image` whose track has a triangulated point.
    pub(super) fn visible_points(&self, image: usize) -> usize {
        self.track_of[image]
            .iter()
            .filter(|t| t.is_some_and(|t| self.points[t as usize].is_some()))
            .count()
    }

    /// The observations of point `t` that currently reproject within the threshold.
    pub(super) fn good_observations(&self, t: usize) -> Vec<(usize, usize)> {
        let Some(p) = self.points[t] else {
            return Vec::new();
        };
        self.tracks[t]
            .observations
            .iter()
            .copied()
            .filter(|&(im, kp)| {
                self.observation_error(im, kp, &p)
                    .is_some_and(|e| e <= self.options.max_reprojection_error)
            })
            .collect()
    }

    /// Adds keypoint `kp` of `image` to track `t`.
    pub(super) fn add_observation(&mut self, t: u32, image: usize, kp: usize) {
        let track = &mut self.tracks[t as usize].observations;
        let at = track.partition_point(|o| *o < (image, kp));
        track.insert(at, (image, kp));
        self.track_of[image][kp] = Some(t);
    }

    pub(super) fn finish(self, width: u32, height: u32) -> Reconstruction {
        let mut points = Vec::new();
        let mut error_sum = 0.0;
        let mut error_count = 0usize;
        for t in 0..self.tracks.len() {
            let Some(position) = self.points[t] else { continue };
            let good = self.good_observations(t);
            if good.len() < 2 {
                continue;
            }
            let errors: Vec<f64> = good
                .iter()
                .filter_map(|&(im, kp)| self.observation_error(im, kp, &position))
                .collect();
            error_sum += errors.iter().sum::<f64>();
            error_count += errors.len();
            let mut color = [0u32; 3];
            for &(im, kp) in &good {
                let c = self.images[im].colors.get(kp).copied().unwrap_or([128, 128, 128]);
                for ch in 0..3 {
                    color[ch] += c[ch] as u32;
                }
            }
            let count = good.len() as u32;
            points.push(SparsePoint {
                position,
                color: color.map(|c| (c / count) as u8),
                error: errors.iter().sum::<f64>() / errors.len().max(1) as f64,
                pixels: good
                    .iter()
                    .map(|&(im, kp)| self.images[im].keypoints[kp])
                    .collect(),
                track: good,
            });
        }
        Reconstruction {
            names: self.images.iter().map(|im| im.name.clone()).collect(),
            width,
            height,
            intrinsics: self.intrinsics,
            k1: self.k1,
            poses: self.poses,
            points,
            mean_reprojection_error: if error_count == 0 {
                0.0
            } else {
                error_sum / error_count as f64
            },
            unregistered_reasons: vec![None; self.images.len()],
            graph: GraphStats::default(),
            report: None,
        }
    }
}
