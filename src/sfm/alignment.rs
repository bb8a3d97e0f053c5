//! The global alignment ([`crate::align`]) of a reconstruction with tracks (the feature initializer's, or
//! a session run's merged one), on the matches its tracks imply, kept only when it lowers the median
//! epipolar error of those matches. Its objective is a histogram-weighted mean, which it can lower by
//! trading the bulk of the matches for the tail; when the median rises, the cameras got worse (fern:
//! median 0.434 → 0.459 px, AUC@30 0.9972 → 0.9949 against the reference), and where it fell they got
//! better (castle_p30 0.9905 → 0.9937, lego 0.9869 → 0.9942). The tracks' reprojection error is no guide:
//! after a bundle adjustment, which minimised it, any other cameras raise it (docs/cameras.md).
use std::collections::HashMap;

use crate::align::{AlignOptions, PixelMatches, SharedIntrinsics, global_alignment, pairs_under_rotation};
use crate::geometry::Pose;
use crate::geometry::distortion::undistort_pixel;
use crate::geometry::triangulate::{
    TriangulationChecks, pixel_reprojection_error, triangulate_checked_pixels,
};
use crate::sfm::{Reconstruction, SparsePoint};

/// What the global alignment over the whole set did (in report.json as `alignment`).
#[derive(Clone, Debug, serde::Serialize)]
pub struct GlobalAlignmentSummary {
    pub pairs: usize,
    pub matches: usize,
    pub initial_median_error: f64,
    pub final_median_error: f64,
    /// Mean reprojection error (px) of the re-triangulated tracks before and after the alignment.
    pub reprojection_error: (f64, f64),
    /// Whether its cameras were kept: only when they lowered the median epipolar error.
    pub accepted: bool,
}

/// At most this many matches feed the global alignment over the whole set (about 32 bytes each, and as
/// much again inside the alignment), so its memory does not grow with the length of the capture: the
/// observation pairs of long tracks grow with its square (150 orbit frames already gave 1.66 M).
pub const MAX_WHOLE_SET_MATCHES: usize = 400_000;

/// Whether the `m`-th of `total` candidates is kept when `cap` of them are kept evenly spaced.
fn kept_evenly(m: usize, total: usize, cap: usize) -> bool {
    total <= cap || (m + 1) * cap / total > m * cap / total
}

/// Every observation pair of `point` between allowed cameras, as `(i, j, a, b)`: local camera indices
/// `i < j` (`local` maps images to them, `usize::MAX` when unregistered) and the observations' indices.
fn observation_pairs<'a>(
    point: &'a SparsePoint,
    local: &'a [usize],
    allowed: &'a std::collections::HashSet<(usize, usize)>,
) -> impl Iterator<Item = (usize, usize, usize, usize)> + 'a {
    let track = &point.track;
    (0..track.len()).flat_map(move |a| {
        (a + 1..track.len()).filter_map(move |b| {
            let (la, lb) = (local[track[a].0], local[track[b].0]);
            if la == usize::MAX || lb == usize::MAX {
                return None;
            }
            let (i, j, a, b) = if la < lb { (la, lb, a, b) } else { (lb, la, b, a) };
            allowed.contains(&(i, j)).then_some((i, j, a, b))
        })
    })
}

/// The global alignment ([`crate::align::global_alignment`]) over all registered cameras, on the matches
/// that the merged tracks imply (pairs of observations of a point, between cameras whose relative
/// rotation the alignment accepts), thinned evenly to at most [`MAX_WHOLE_SET_MATCHES`]. It
/// moves the cameras and the intrinsics (the points are left for the caller to re-triangulate). `None` when
/// no pair qualifies.
pub fn align_whole_set(reconstruction: &mut Reconstruction) -> Option<GlobalAlignmentSummary> {
    let registered: Vec<usize> = (0..reconstruction.poses.len())
        .filter(|&i| reconstruction.poses[i].is_some())
        .collect();
    let mut local = vec![usize::MAX; reconstruction.poses.len()];
    for (k, &i) in registered.iter().enumerate() {
        local[i] = k;
    }
    let poses: Vec<Pose> = registered
        .iter()
        .map(|&i| reconstruction.poses[i].unwrap())
        .collect();
    let options = AlignOptions::default();
    let allowed: std::collections::HashSet<(usize, usize)> =
        pairs_under_rotation(&poses, options.max_pair_rotation_deg)
            .into_iter()
            .collect();
    // Count first, then allocate only what is kept.
    let total: usize = reconstruction
        .points
        .iter()
        .map(|p| observation_pairs(p, &local, &allowed).count())
        .sum();
    let mut pairs: HashMap<(usize, usize), PixelMatches> = HashMap::new();
    let mut depths = Vec::new();
    // The alignment's camera is a pinhole: it gets the keypoints undistorted with the shared k1 (which it
    // leaves as it is).
    let (pinhole, k1) = (reconstruction.intrinsics, reconstruction.k1);
    let mut m = 0;
    for point in &reconstruction.points {
        for &(image, _) in &point.track {
            if let Some(pose) = reconstruction.poses[image] {
                depths.push((pose.rotation * point.position + pose.translation).z);
            }
        }
        for (i, j, a, b) in observation_pairs(point, &local, &allowed) {
            m += 1;
            if !kept_evenly(m - 1, total, MAX_WHOLE_SET_MATCHES) {
                continue;
            }
            let entry = pairs.entry((i, j)).or_insert_with(|| PixelMatches {
                i,
                j,
                points_i: Vec::new(),
                points_j: Vec::new(),
            });
            entry.points_i.push(undistort_pixel(pinhole, k1, point.pixels[a]));
            entry.points_j.push(undistort_pixel(pinhole, k1, point.pixels[b]));
        }
    }
    if pairs.is_empty() {
        return None;
    }
    depths.retain(|d| d.is_finite() && *d > 0.0);
    depths.sort_by(f64::total_cmp);
    let scene_scale = depths.get(depths.len() / 2).copied().unwrap_or(1.0);
    let mut matches: Vec<PixelMatches> = pairs.into_values().collect();
    matches.sort_by_key(|m| (m.i, m.j));
    let [focal, cx, cy] = reconstruction.intrinsics;
    let intrinsics = SharedIntrinsics {
        focal,
        cx,
        cy,
        width: reconstruction.width,
        height: reconstruction.height,
    };
    let options = AlignOptions {
        scene_scale,
        ..options
    };
    let result = global_alignment(&poses, intrinsics, &matches, &options)?;
    for (&i, pose) in registered.iter().zip(&result.poses) {
        reconstruction.poses[i] = Some(*pose);
    }
    reconstruction.intrinsics = [
        result.intrinsics.focal,
        result.intrinsics.cx,
        result.intrinsics.cy,
    ];
    Some(GlobalAlignmentSummary {
        pairs: result.pairs_used,
        matches: result.matches_used,
        initial_median_error: result.initial_median_error,
        final_median_error: result.final_median_error,
        reprojection_error: (f64::NAN, f64::NAN),
        accepted: result.lowered_median_error(),
    })
}

/// The log line of an alignment (`None`: it found no pair to work on).
pub fn describe(summary: Option<&GlobalAlignmentSummary>) -> String {
    match summary {
        Some(a) => format!(
            "global alignment: {} pairs, {} matches, median epipolar error {:.3} → {:.3} px, track \
             reprojection error {:.3} → {:.3} px: {}",
            a.pairs,
            a.matches,
            a.initial_median_error,
            a.final_median_error,
            a.reprojection_error.0,
            a.reprojection_error.1,
            if a.accepted {
                "kept"
            } else {
                "discarded (the median epipolar error rose)"
            }
        ),
        None => "global alignment skipped: no two cameras under 30° share a track".to_string(),
    }
}

/// [`align_whole_set`] on a copy, kept (re-triangulated) only when it lowered the median epipolar error
/// of its matches. `None` when no pair qualifies (the reconstruction is unchanged).
pub fn align_checked(reconstruction: &mut Reconstruction) -> Option<GlobalAlignmentSummary> {
    let mut aligned = reconstruction.clone();
    let mut summary = align_whole_set(&mut aligned)?;
    retriangulate(&mut aligned);
    summary.reprojection_error = (
        reconstruction.mean_reprojection_error,
        aligned.mean_reprojection_error,
    );
    if summary.accepted {
        *reconstruction = aligned;
    }
    Some(summary)
}

/// Re-triangulates every track of two or more registered observations from the current cameras, drops
/// the points that fail the checks, and recomputes the mean reprojection error.
pub fn retriangulate(reconstruction: &mut Reconstruction) {
    let checks = TriangulationChecks::default();
    let intrinsics = reconstruction.intrinsics;
    let k1 = reconstruction.k1;
    let poses = &reconstruction.poses;
    let mut error_sum = 0.0;
    let mut observations = 0usize;
    reconstruction.points.retain_mut(|point| {
        if point.track.is_empty() {
            return true;
        }
        let mut track = Vec::with_capacity(point.track.len());
        let mut pixels = Vec::with_capacity(point.track.len());
        for (&o, &px) in point.track.iter().zip(&point.pixels) {
            if poses[o.0].is_some() {
                track.push(o);
                pixels.push(px);
            }
        }
        if track.len() < 2 {
            return false;
        }
        let views: Vec<Pose> = track.iter().map(|o| poses[o.0].unwrap()).collect();
        let Some(position) = triangulate_checked_pixels(&views, &pixels, intrinsics, k1, &checks) else {
            return false;
        };
        let errors: Vec<f64> = views
            .iter()
            .zip(&pixels)
            .filter_map(|(v, p)| pixel_reprojection_error(v, &position, p, intrinsics, k1))
            .collect();
        error_sum += errors.iter().sum::<f64>();
        observations += errors.len();
        point.position = position;
        point.error = errors.iter().sum::<f64>() / errors.len().max(1) as f64;
        point.track = track;
        point.pixels = pixels;
        true
    });
    reconstruction.mean_reprojection_error = if observations > 0 {
        error_sum / observations as f64
    } else {
        f64::NAN
    };
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::rotation::exp_so3;
    use nalgebra::Vector3;
    use rand::{RngExt, SeedableRng};

    /// Six cameras on an arc looking at a cloud of 400 points, every point seen by every camera (exact
    /// pixels), `[f, cx, cy]` = [300, 160, 120] on 320×240 images.
    fn scene() -> (Vec<Pose>, Reconstruction) {
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let intrinsics = [300.0, 160.0, 120.0];
        let poses: Vec<Pose> = (0..6)
            .map(|k| {
                let angle = (k as f64 - 2.5) * 0.08;
                let centre = Vector3::new(4.0 * angle.sin(), 0.1 * k as f64, -4.0 * angle.cos());
                Pose::looking_at_origin(centre)
            })
            .collect();
        let points = (0..400)
            .map(|_| {
                let position = Vector3::from_fn(|_, _| rng.random_range(-1.0..1.0));
                let pixels: Vec<[f64; 2]> = poses
                    .iter()
                    .map(|p| {
                        let c = p.rotation * position + p.translation;
                        [
                            intrinsics[0] * c.x / c.z + intrinsics[1],
                            intrinsics[0] * c.y / c.z + intrinsics[2],
                        ]
                    })
                    .collect();
                SparsePoint {
                    position,
                    color: [0; 3],
                    error: 0.0,
                    track: (0..6).map(|k| (k, 0)).collect(),
                    pixels,
                }
            })
            .collect();
        let reconstruction = Reconstruction {
            names: (0..6).map(|k| format!("{k}.png")).collect(),
            width: 320,
            height: 240,
            intrinsics,
            k1: 0.0,
            poses: poses.iter().copied().map(Some).collect(),
            points,
            mean_reprojection_error: 0.0,
            unregistered_reasons: vec![None; 6],
            graph: Default::default(),
            report: None,
        };
        (poses, reconstruction)
    }

    /// Cameras turned off the truth are aligned and kept (the median falls, the rotations come closer);
    /// exact cameras are not moved; a reconstruction without tracks has nothing to align.
    #[test]
    fn the_alignment_is_kept_when_it_lowers_the_median_and_moves_nothing_without_tracks() {
        let (truth, mut reconstruction) = scene();
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        for pose in reconstruction.poses.iter_mut().skip(1).flatten() {
            let omega = Vector3::from_fn(|_, _| rng.random_range(-0.004..0.004));
            pose.rotation = exp_so3(&omega) * pose.rotation;
        }
        retriangulate(&mut reconstruction);
        let angle = |r: &Reconstruction| -> f64 {
            (1..6)
                .map(|k| {
                    let p = r.poses[k].unwrap();
                    let relative = p.rotation * r.poses[0].unwrap().rotation.transpose();
                    let true_relative = truth[k].rotation * truth[0].rotation.transpose();
                    crate::geometry::rotation::rotation_angle(&relative, &true_relative)
                })
                .sum()
        };
        let before = angle(&reconstruction);
        let summary = align_checked(&mut reconstruction).expect("pairs under 30°");
        assert!(
            summary.accepted && summary.final_median_error < summary.initial_median_error,
            "{summary:?}"
        );
        assert!(
            angle(&reconstruction) < before,
            "{} → {}",
            before,
            angle(&reconstruction)
        );

        // At the exact cameras every error is at its floor: the alignment can only raise the median, and
        // the cameras stay.
        let (_, mut exact) = scene();
        let poses = exact.poses.clone();
        let summary = align_checked(&mut exact).expect("pairs under 30°");
        assert!(!summary.accepted, "{summary:?}");
        assert_eq!(exact.poses, poses);

        let mut untracked = reconstruction.clone();
        untracked.points.iter_mut().for_each(|p| {
            p.track.clear();
            p.pixels.clear();
        });
        let poses = untracked.poses.clone();
        assert!(align_checked(&mut untracked).is_none());
        assert_eq!(untracked.poses, poses);
    }

    #[test]
    fn kept_evenly_keeps_the_cap_spread_over_the_candidates() {
        for (total, cap) in [(10, 20), (10, 10), (1000, 7), (1001, 400), (65_537, 1000)] {
            let kept: Vec<usize> = (0..total).filter(|&m| kept_evenly(m, total, cap)).collect();
            assert_eq!(kept.len(), cap.min(total), "total {total}, cap {cap}");
            // Evenly spread: no gap between kept candidates is longer than the stride rounded up.
            let stride = total.div_ceil(cap);
            assert!(
                kept.windows(2).all(|w| w[1] - w[0] <= stride),
                "total {total}, cap {cap}"
            );
            assert!(kept[0] < stride && total - 1 - kept[kept.len() - 1] < stride);
        }
    }
}
