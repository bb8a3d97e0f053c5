//! Images the view graph left out, registered against the finished model by 2-D–3-D matching, with
//! affine-simulated SIFT for the ones seen from too far round.

use std::path::PathBuf;

use rayon::prelude::*;

use super::pipeline::{SfmOptions, verify_features};
use super::{Reconstruction, VerifiedPair};
use crate::features::asift::{TILTS, detect_affine_sift};
use crate::features::{FeatureParams, Features, MatchParams, match_features};
use crate::geometry::distortion::pixel_to_normalized;
use crate::geometry::pnp::{PnpParams, pose_from_points};
use crate::geometry::ransac::RansacParams;

/// The images the view graph left out, placed against the finished model ([`register_against_model`])
/// with affine-simulated SIFT when the detector is SIFT: an image the view graph could not join is
/// usually one seen from too far round for plain SIFT. The placed images then join one bundle
/// adjustment of the whole model, since their poses were fitted to their own correspondences alone.
pub fn place_left_out(
    reconstruction: &mut Reconstruction,
    images: &[PathBuf],
    features: &[Features],
    options: &SfmOptions,
) -> LateRegistration {
    let sift = match &options.features {
        FeatureParams::Sift(params) => Some(params),
        FeatureParams::Orb(_) => None,
    };
    let wide = |u: usize| {
        let params = sift?;
        let image = crate::io::photo::open_photo(&images[u]).ok()?;
        Some(detect_affine_sift(&image, params, &TILTS))
    };
    let late = register_against_model(reconstruction, features, options, &wide);
    if !late.registered.is_empty() {
        crate::sfm::whole_set_bundle::bundle_whole_set(reconstruction);
    }
    late
}

/// Smallest inlier share of a pair of an image placed against the model (COLMAP's two-view 0.25 is for
/// mutual nearest neighbours of plain SIFT).
const LATE_MIN_INLIER_RATIO: f64 = 0.1;

/// Fewest 2-D–3-D inliers, and smallest inlier share, of a pose found against the model (random
/// correspondences give about 1 %).
const MIN_MODEL_INLIERS: usize = 24;
const MIN_MODEL_INLIER_SHARE: f64 = 0.1;

/// An image registered by [`register_against_model`]: its inliers among its 2-D–3-D correspondences
/// (distinct points), and its pairs verified on their own two-view geometry.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ModelRegistration {
    pub name: String,
    pub inliers: usize,
    pub correspondences: usize,
    /// Registered images it was matched with directly, with the inliers of each pair's own two-view
    /// geometry (pairs without one are left out).
    pub verified_pairs: Vec<(String, usize)>,
}

/// What [`register_against_model`] placed, and the evidence the check reads for it.
#[derive(Default)]
pub struct LateRegistration {
    pub registered: Vec<ModelRegistration>,
    /// Per placed image: the features it was matched with (its own, then the affine-simulated ones
    /// when they were given), which its track entries and pairs index.
    pub features: Vec<(usize, Features)>,
    /// Pairs of each placed image with the registered images that share most of its points, verified by
    /// their own five-point geometry, as the view graph's pairs are; the check tests them against the
    /// solution like any other pair.
    pub pairs: Vec<VerifiedPair>,
}

/// Registers the images the view graph left out against the finished model: each is matched with the
/// triangulated keypoints of every registered image, and a full-pose RANSAC ([`pose_from_points`], 4 px)
/// on those 2-D–3-D correspondences gives its pose when enough of them agree; its inliers join the points'
/// tracks. An image with no verified pair, whose pairs all fell below the two-view thresholds, can still
/// share enough points with the model. `wide_features(u)` gives more keypoints of image `u` to match
/// (affine-simulated SIFT, [`detect_affine_sift`]), appended to its own; `None` matches its own only.
/// Each placed image is then matched with the registered images that share most of its points and those
/// pairs are verified on their own, so the check can confirm or refute the pose.
pub fn register_against_model(
    reconstruction: &mut Reconstruction,
    features: &[Features],
    options: &SfmOptions,
    wide_features: &(dyn Fn(usize) -> Option<Features> + Sync),
) -> LateRegistration {
    let n = reconstruction.poses.len();
    let unregistered: Vec<usize> = (0..n).filter(|&u| reconstruction.poses[u].is_none()).collect();
    if unregistered.is_empty() || features.len() != n || reconstruction.points.is_empty() {
        return LateRegistration::default();
    }
    // Per registered image and keypoint: the point it observes.
    let mut point_at: Vec<Vec<Option<usize>>> = features.iter().map(|f| vec![None; f.len()]).collect();
    for (p, point) in reconstruction.points.iter().enumerate() {
        for &(image, kp) in &point.track {
            if reconstruction.poses[image].is_some() && kp < features[image].len() {
                point_at[image][kp] = Some(p);
            }
        }
    }
    let registered: Vec<usize> = (0..n).filter(|&v| reconstruction.poses[v].is_some()).collect();
    let matching = MatchParams {
        mutual: false,
        ..options.matching.clone()
    };
    // The simulated views' matches carry more outliers than a plain pair's: a lower inlier ratio, with
    // the samples to find it. The check then tests each such pair against the pose found.
    let ransac = RansacParams {
        min_inlier_ratio: LATE_MIN_INLIER_RATIO,
        min_iterations: 500,
        max_iterations: 5000,
        ..options.ransac.clone()
    };
    let (intrinsics, k1) = (reconstruction.intrinsics, reconstruction.k1);
    let points = &reconstruction.points;
    // (image, its features as matched, pose, its inlier (keypoint, point) pairs, its correspondences,
    // its verified pairs)
    type Found = (
        usize,
        Features,
        crate::geometry::Pose,
        Vec<(usize, usize)>,
        usize,
        Vec<(VerifiedPair, f64)>,
    );
    let found: Vec<Found> = unregistered
        .par_iter()
        .filter_map(|&u| {
            let mut own = features[u].clone();
            if let Some(wide) = wide_features(u) {
                own.append(wide);
            }
            // u against every registered image, each pair verified on its own geometry.
            // (pair, its inlier share)
            let pairs: Vec<(VerifiedPair, f64)> = registered
                .par_iter()
                .filter_map(|&v| {
                    // One match per keypoint of v: the simulated views repeat u's keypoints.
                    let mut taken = std::collections::HashSet::new();
                    let matches: Vec<(u32, u32)> = match_features(&own, &features[v], &matching)
                        .into_iter()
                        .filter(|&(_, kv)| taken.insert(kv))
                        .collect();
                    let pair = verify_features(&own, &features[v], u, v, &matches, intrinsics[0], &ransac)?;
                    let share = pair.matches.len() as f64 / matches.len() as f64;
                    Some((pair, share))
                })
                .collect();
            // Their inliers that see a point of the model: one correspondence per keypoint of u and per
            // point.
            let mut point_of: Vec<Option<usize>> = vec![None; own.len()];
            let mut seen = std::collections::HashSet::new();
            for (pair, _) in &pairs {
                for &(ku, kv) in &pair.matches {
                    if let Some(p) = point_at[pair.j][kv as usize]
                        && point_of[ku as usize].is_none()
                        && seen.insert(p)
                    {
                        point_of[ku as usize] = Some(p);
                    }
                }
            }
            let correspondences: Vec<(usize, usize)> = point_of
                .iter()
                .enumerate()
                .filter_map(|(k, p)| p.map(|p| (k, p)))
                .collect();
            if correspondences.len() < MIN_MODEL_INLIERS {
                return None;
            }
            let positions: Vec<nalgebra::Vector3<f64>> =
                correspondences.iter().map(|&(_, p)| points[p].position).collect();
            let observations: Vec<[f64; 2]> = correspondences
                .iter()
                .map(|&(k, _)| {
                    let kp = own.keypoints[k];
                    pixel_to_normalized(intrinsics, k1, [kp.x as f64, kp.y as f64])
                })
                .collect();
            let params = PnpParams {
                max_error_px: 4.0,
                focal: intrinsics[0],
                min_iterations: 200,
                max_iterations: 5000,
                confidence: 0.9999,
                seed: 0x6d6f_6465_6c00 + u as u64,
            };
            let pose = pose_from_points(&positions, &observations, &params)?;
            let enough = pose.inliers.len() >= MIN_MODEL_INLIERS
                && pose.inliers.len() as f64 >= MIN_MODEL_INLIER_SHARE * correspondences.len() as f64;
            enough.then(|| {
                let inliers = pose.inliers.iter().map(|&k| correspondences[k]).collect();
                (u, own, pose.pose, inliers, correspondences.len(), pairs)
            })
        })
        .collect();
    let mut late = LateRegistration::default();
    for (u, own, pose, inliers, correspondences, pairs) in found {
        reconstruction.poses[u] = Some(pose);
        reconstruction.unregistered_reasons[u] = None;
        for &(k, p) in &inliers {
            let kp = own.keypoints[k];
            let point = &mut reconstruction.points[p];
            point.track.push((u, k));
            point.pixels.push([kp.x as f64, kp.y as f64]);
        }
        // The check reads the pairs that pass the view graph's own standard; the looser ones only
        // brought correspondences, which the pose RANSAC against the model verified.
        let confirming: Vec<VerifiedPair> = pairs
            .into_iter()
            .filter(|(_, share)| *share >= options.ransac.min_inlier_ratio)
            .map(|(pair, _)| pair)
            .collect();
        late.registered.push(ModelRegistration {
            name: reconstruction.names[u].clone(),
            inliers: inliers.len(),
            correspondences,
            verified_pairs: confirming
                .iter()
                .map(|p| (reconstruction.names[p.j].clone(), p.matches.len()))
                .collect(),
        });
        late.pairs.extend(confirming);
        late.features.push((u, own));
    }
    late
}
