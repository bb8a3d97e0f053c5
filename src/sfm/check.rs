//! The check of a solved reconstruction against the evidence it was built from: every verified pair's
//! inlier matches under the solution's relative pose and shared camera, per pair and per image.
//!
//! A bent solution (a block of images rotated against the rest, a loop that does not close) explains its
//! own tracks well, so the reprojection error does not show it; the pairs that joined the two sides do: their
//! matches no longer lie on the solution's epipolar lines. Pairs between look-alike structure (rows of
//! identical windows) disagree with a correct solution too, so the verdict asks for most of the matched
//! evidence of the whole set and of every image to agree, not for every pair.

use nalgebra::{Matrix3, Vector2, Vector3};
use serde::Serialize;

use super::{ImageObservations, Reconstruction, VerifiedPair};
use crate::geometry::distortion::pixel_to_normalized;
use crate::geometry::essential::{essential_from_pose, sampson_error_sq};
use crate::geometry::rotation::rotation_angle;

/// Settings of [`check_solution`].
#[derive(Clone, Debug)]
pub struct CheckOptions {
    /// A match agrees with the solution when its Sampson distance to the solution's epipolar geometry is
    /// under this many pixels (COLMAP's two-view threshold).
    pub max_epipolar_error_px: f64,
    /// A pair agrees when at least this share of its inlier matches does.
    pub min_pair_agreement: f64,
    /// The solution passes when at least this share of all pairs' inlier matches agrees…
    pub min_agreement: f64,
    /// … and no registered image has less than this share of its pairs' inlier matches agreeing, over all
    /// its pairs and over its strong pairs (those with at least [`Self::strong_pair_share`] of the inliers
    /// of its strongest pair): a wrong match between look-alike structure is rarely an image's strongest
    /// evidence, the pair across the fold of a bent solution often is.
    pub min_image_agreement: f64,
    pub strong_pair_share: f64,
}

impl Default for CheckOptions {
    fn default() -> Self {
        CheckOptions {
            max_epipolar_error_px: 4.0,
            min_pair_agreement: 0.5,
            min_agreement: 0.85,
            min_image_agreement: 0.7,
            strong_pair_share: 0.5,
        }
    }
}

/// One verified pair under the solution.
#[derive(Clone, Debug, Serialize)]
pub struct PairCheck {
    pub i: usize,
    pub j: usize,
    pub inliers: usize,
    /// Inlier matches within the epipolar threshold of the solution.
    pub agreeing: usize,
    /// Angle between the solution's relative rotation and the pair's own, degrees.
    pub rotation_error_deg: f64,
    /// Angle between the solution's baseline direction and the pair's own, degrees, where the pair's
    /// parallax makes its direction meaningful.
    pub translation_error_deg: Option<f64>,
    /// Its inliers over those of the strongest pair of either of its images: near 1 for the best evidence
    /// both images have.
    pub strength: f64,
}

impl PairCheck {
    pub fn agrees(&self, options: &CheckOptions) -> bool {
        self.agreeing as f64 >= options.min_pair_agreement * self.inliers as f64
    }
}

/// One image under the solution.
#[derive(Clone, Debug, Serialize)]
pub struct ImageCheck {
    pub name: String,
    pub registered: bool,
    /// Verified pairs with another registered image, and those that agree.
    pub pairs: usize,
    pub agreeing_pairs: usize,
    /// Share of those pairs' inlier matches that agree (1 without pairs), and the same over its strong
    /// pairs ([`CheckOptions::strong_pair_share`]).
    pub agreement: f64,
    pub strong_agreement: f64,
    /// Observations of the sparse points in this image, and their mean reprojection error (pixels).
    pub observations: usize,
    pub reprojection_error_px: f64,
    /// Why it is doubtful (`None` when it is not).
    pub doubt: Option<String>,
}

/// The verdict on a whole solution.
#[derive(Clone, Debug, Serialize)]
pub struct SolutionCheck {
    /// Verified pairs between registered images, and those that agree.
    pub pairs: usize,
    pub agreeing_pairs: usize,
    /// Share of those pairs' inlier matches that agree.
    pub agreement: f64,
    pub registered: usize,
    pub images: Vec<ImageCheck>,
    /// Whether the solution passed: every image registered, the set's and every image's agreement high.
    pub passed: bool,
    /// The pairs whose matches disagree most (up to ten, the strongest first).
    pub worst_pairs: Vec<PairCheck>,
}

impl SolutionCheck {
    /// Names of the doubtful images (unregistered, or their pairs disagree with the solution).
    pub fn doubtful(&self) -> Vec<&str> {
        self.images
            .iter()
            .filter(|i| i.doubt.is_some())
            .map(|i| i.name.as_str())
            .collect()
    }

    /// The order of preference between two solutions of the same images: passed, then registered images
    /// that are not doubtful, then the share of agreeing matches.
    pub fn preference(&self) -> (bool, usize, u64) {
        let trusted = self
            .images
            .iter()
            .filter(|i| i.registered && i.doubt.is_none())
            .count();
        (self.passed, trusted, (self.agreement * 1e6) as u64)
    }
}

/// Measures `reconstruction` against the verified pairs it was built from (`observations` as given to the
/// reconstruction engine, indices shared).
pub fn check_solution(
    reconstruction: &Reconstruction,
    observations: &[ImageObservations],
    verified: &[VerifiedPair],
    options: &CheckOptions,
) -> SolutionCheck {
    let n = reconstruction.poses.len();
    let intrinsics = reconstruction.intrinsics;
    let k1 = reconstruction.k1;
    let focal = intrinsics[0];
    let threshold_sq = (options.max_epipolar_error_px / focal).powi(2);
    let normalized = |image: usize, k: u32| -> Option<Vector2<f64>> {
        let p = observations.get(image)?.keypoints.get(k as usize)?;
        let [x, y] = pixel_to_normalized(intrinsics, k1, *p);
        Some(Vector2::new(x, y))
    };
    let mut pairs = Vec::new();
    for p in verified {
        let (Some(Some(a)), Some(Some(b))) = (reconstruction.poses.get(p.i), reconstruction.poses.get(p.j))
        else {
            continue;
        };
        let rotation: Matrix3<f64> = b.rotation * a.rotation.transpose();
        let translation: Vector3<f64> = b.translation - rotation * a.translation;
        let essential = essential_from_pose(&rotation, &translation.normalize());
        let agreeing = p
            .matches
            .iter()
            .filter(|&&(ka, kb)| match (normalized(p.i, ka), normalized(p.j, kb)) {
                (Some(x), Some(y)) => sampson_error_sq(&essential, &x, &y) < threshold_sq,
                _ => false,
            })
            .count();
        let baseline = translation.norm();
        let translation_error_deg = (p.median_triangulation_angle_deg >= 1.0 && baseline > 0.0).then(|| {
            (translation / baseline)
                .dot(&p.translation.normalize())
                .clamp(-1.0, 1.0)
                .acos()
                .to_degrees()
        });
        pairs.push(PairCheck {
            i: p.i,
            j: p.j,
            inliers: p.matches.len(),
            agreeing,
            rotation_error_deg: rotation_angle(&rotation, &p.rotation).to_degrees(),
            translation_error_deg,
            strength: 0.0,
        });
    }
    // Per image: its pairs' evidence, its observations and their reprojection error.
    let mut inliers = vec![0usize; n];
    let mut agreeing = vec![0usize; n];
    let mut pair_count = vec![0usize; n];
    let mut agreeing_pairs = vec![0usize; n];
    let mut strongest = vec![0usize; n];
    for p in &pairs {
        for image in [p.i, p.j] {
            inliers[image] += p.inliers;
            agreeing[image] += p.agreeing;
            pair_count[image] += 1;
            agreeing_pairs[image] += p.agrees(options) as usize;
            strongest[image] = strongest[image].max(p.inliers);
        }
    }
    for p in pairs.iter_mut() {
        p.strength = p.inliers as f64 / strongest[p.i].max(strongest[p.j]).max(1) as f64;
    }
    let mut strong_inliers = vec![0usize; n];
    let mut strong_agreeing = vec![0usize; n];
    for p in &pairs {
        for image in [p.i, p.j] {
            if p.inliers as f64 >= options.strong_pair_share * strongest[image] as f64 {
                strong_inliers[image] += p.inliers;
                strong_agreeing[image] += p.agreeing;
            }
        }
    }
    let share = |agreeing: usize, inliers: usize| {
        if inliers == 0 {
            1.0
        } else {
            agreeing as f64 / inliers as f64
        }
    };
    // A fold: a pair that is the best evidence of both its images and disagrees.
    let mut fold: Vec<Option<String>> = vec![None; n];
    for p in &pairs {
        if p.strength >= options.strong_pair_share && !p.agrees(options) {
            for (image, other) in [(p.i, p.j), (p.j, p.i)] {
                fold[image].get_or_insert_with(|| {
                    format!(
                        "its strong pair with {} disagrees with the solution ({} of {} matches agree, rotation \
                         {:.1}° off)",
                        reconstruction.names[other], p.agreeing, p.inliers, p.rotation_error_deg
                    )
                });
            }
        }
    }
    let mut observation_count = vec![0usize; n];
    let mut error_sum = vec![0.0f64; n];
    for point in &reconstruction.points {
        for (&(image, _), pixel) in point.track.iter().zip(&point.pixels) {
            let Some(Some(pose)) = reconstruction.poses.get(image) else {
                continue;
            };
            if let Some(q) = crate::geometry::distortion::project_distorted(
                &pose.rotation,
                &pose.translation,
                intrinsics,
                k1,
                &point.position,
            ) {
                observation_count[image] += 1;
                error_sum[image] += (q[0] - pixel[0]).hypot(q[1] - pixel[1]);
            }
        }
    }
    let images: Vec<ImageCheck> = (0..n)
        .map(|i| {
            let registered = reconstruction.poses[i].is_some();
            let agreement = share(agreeing[i], inliers[i]);
            let strong_agreement = share(strong_agreeing[i], strong_inliers[i]);
            let doubt = if !registered {
                Some(
                    reconstruction.unregistered_reasons[i]
                        .clone()
                        .unwrap_or_else(|| "not registered".to_string()),
                )
            } else if pair_count[i] == 0 {
                Some("no verified pair with another registered image".to_string())
            } else if agreement.min(strong_agreement) < options.min_image_agreement {
                Some(format!(
                    "{:.0} % of its pairs' matches agree with the solution, {:.0} % of its strongest pairs' \
                     matches; {} of {} pairs agree",
                    100.0 * agreement,
                    100.0 * strong_agreement,
                    agreeing_pairs[i],
                    pair_count[i]
                ))
            } else {
                fold[i].clone()
            };
            ImageCheck {
                name: reconstruction.names[i].clone(),
                registered,
                pairs: pair_count[i],
                agreeing_pairs: agreeing_pairs[i],
                agreement,
                strong_agreement,
                observations: observation_count[i],
                reprojection_error_px: if observation_count[i] == 0 {
                    0.0
                } else {
                    error_sum[i] / observation_count[i] as f64
                },
                doubt,
            }
        })
        .collect();
    let total: usize = pairs.iter().map(|p| p.inliers).sum();
    let total_agreeing: usize = pairs.iter().map(|p| p.agreeing).sum();
    let agreement = if total == 0 {
        0.0
    } else {
        total_agreeing as f64 / total as f64
    };
    // An unregistered image is always doubtful, so this also asks for every image to be registered.
    let passed = agreement >= options.min_agreement && images.iter().all(|i| i.doubt.is_none());
    let mut worst: Vec<PairCheck> = pairs.iter().filter(|p| !p.agrees(options)).cloned().collect();
    worst.sort_by_key(|p| std::cmp::Reverse(p.inliers - p.agreeing));
    worst.truncate(10);
    SolutionCheck {
        pairs: pairs.len(),
        agreeing_pairs: pairs.iter().filter(|p| p.agrees(options)).count(),
        agreement,
        registered: reconstruction.registered(),
        images,
        passed,
        worst_pairs: worst,
    }
}

/// One line: the verdict, the agreement and the doubtful images.
pub fn describe_check(check: &SolutionCheck) -> String {
    let doubtful = check.doubtful();
    let mut line = format!(
        "check: {} — {}/{} images registered, {} of {} verified pairs agree with the solution ({:.1} % of \
         their matches)",
        if check.passed { "passed" } else { "FAILED" },
        check.registered,
        check.images.len(),
        check.agreeing_pairs,
        check.pairs,
        100.0 * check.agreement
    );
    if !doubtful.is_empty() {
        line.push_str(&format!("; doubtful: {}", doubtful.join(", ")));
    }
    line
}
