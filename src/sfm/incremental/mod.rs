//! The reconstruction engine: view graph, rotation averaging, registration with known rotations,
//! triangulation and bundle adjustment (see the module documentation of [`crate::sfm`]).
//!
//! [`reconstruct_with_candidates`] is the script; each stage lives in its own module:
//! [`view_graph`] (rotations and the pairs that agree with them), `seeding` (global positioning or an
//! initial pair), `registration` (images added one at a time), `triangulation` (tracks and points) and
//! `refinement` (bundle adjustment).

mod mapper;
mod refinement;
mod registration;
mod seeding;
mod triangulation;
pub mod view_graph;

use anyhow::{Result, bail};
use indicatif::ProgressBar;

use super::{ImageObservations, Reconstruction, VerifiedPair};
use crate::features::matching::PairMatches;
use mapper::Mapper;

/// Thresholds of the reconstruction.
#[derive(Clone, Debug)]
pub struct IncrementalOptions {
    /// Pairs with fewer inlier matches are not edges of the view graph.
    pub min_pair_inliers: usize,
    /// Pairs whose two-view rotation differs from the averaged one by more than this (degrees) are
    /// treated as wrong and their matches are not used for tracks.
    pub max_rotation_residual_deg: f64,
    /// Largest rotation error (degrees) around a triangle of pairs for the pairs to count as consistent.
    pub max_loop_error_deg: f64,
    /// Reprojection error (pixels) above which an observation is an outlier.
    pub max_reprojection_error: f64,
    /// Smallest triangulation angle (degrees) of a new point.
    pub min_triangulation_angle_deg: f64,
    /// Fewest inlier 2-D–3-D correspondences to register an image.
    pub min_registration_inliers: usize,
    /// Huber threshold of bundle adjustment, pixels.
    pub huber_threshold: f64,
    /// Huber threshold (pixels) and outlier threshold (pixels) of the final bundle adjustments and of
    /// the points kept at the end, once every image that can be is registered (the smaller of these and
    /// the thresholds above). Registration and the bundle adjustments while images are added keep the
    /// looser thresholds.
    pub final_huber_threshold: f64,
    pub final_max_reprojection_error: f64,
    /// Refine the shared focal length in bundle adjustment.
    pub refine_focal: bool,
    /// Refine the shared principal point in the final bundle adjustment.
    pub refine_principal_point: bool,
    /// Refine one shared radial distortion coefficient (SIMPLE_RADIAL `k1`) in the bundle adjustments
    /// that refine the focal length once this many images are registered; `None` keeps a pinhole.
    pub refine_k1_from_images: Option<usize>,
    /// Sampson threshold (pixels) when candidate pairs are re-verified with the averaged rotations.
    pub reverify_max_error_px: f64,
    /// Fewest inliers and smallest inlier ratio of a re-verified pair.
    pub min_reverified_inliers: usize,
    pub min_reverified_ratio: f64,
    /// Place all images with averaged rotations at once ([`crate::geometry::positioning::global_positions`]) instead of growing the
    /// reconstruction from a seed pair; images it cannot place are still registered incrementally.
    pub global_positioning: bool,
}

/// Largest |k1| accepted from bundle adjustment (beyond it a degenerate fit is assumed and k1 kept).
const MAX_K1: f64 = 0.5;

/// Registered images from which bundle adjustment refines `k1` by default.
const K1_FROM_IMAGES: usize = 6;

impl Default for IncrementalOptions {
    fn default() -> Self {
        IncrementalOptions {
            min_pair_inliers: 20,
            max_rotation_residual_deg: 5.0,
            max_loop_error_deg: 5.0,
            max_reprojection_error: 4.0,
            min_triangulation_angle_deg: 1.5,
            min_registration_inliers: 12,
            huber_threshold: 2.0,
            final_huber_threshold: 1.0,
            final_max_reprojection_error: 2.5,
            refine_focal: true,
            refine_principal_point: false,
            refine_k1_from_images: Some(K1_FROM_IMAGES),
            reverify_max_error_px: 2.0,
            min_reverified_inliers: 20,
            min_reverified_ratio: 0.2,
            global_positioning: false,
        }
    }
}

impl IncrementalOptions {
    /// These options with the tighter robust thresholds of the final bundle adjustments and of the
    /// points kept at the end.
    fn final_thresholds(&self) -> IncrementalOptions {
        IncrementalOptions {
            huber_threshold: self.huber_threshold.min(self.final_huber_threshold),
            max_reprojection_error: self.max_reprojection_error.min(self.final_max_reprojection_error),
            ..self.clone()
        }
    }
}

/// Reconstructs cameras and points from verified pairs. `focal_prior` is the initial shared focal length
/// in pixels; the principal point starts at the image centre. Errors when fewer than two images are given,
/// their sizes differ, or no pair of images overlaps. Images that cannot be registered keep `None` poses
/// (see [`Reconstruction::unregistered_names`]).
pub fn reconstruct(
    images: &[ImageObservations],
    pairs: &[VerifiedPair],
    focal_prior: f64,
    options: &IncrementalOptions,
    progress: &ProgressBar,
) -> Result<Reconstruction> {
    reconstruct_with_candidates(images, pairs, &[], focal_prior, options, progress)
}

/// [`reconstruct`] with the putative matches of candidate pairs (`(i, j, matches)`, keypoint indices of
/// `images[i]` and `images[j]`): once rotation averaging has given both images a rotation, a candidate that
/// is not already a consistent edge is re-verified with that relative rotation held fixed
/// ([`crate::geometry::two_view::translation_from_known_rotation`]), which recovers wide-baseline pairs
/// whose five-point geometry was missing or wrong, and its inliers join the tracks.
pub fn reconstruct_with_candidates(
    images: &[ImageObservations],
    pairs: &[VerifiedPair],
    candidates: &[PairMatches],
    focal_prior: f64,
    options: &IncrementalOptions,
    progress: &ProgressBar,
) -> Result<Reconstruction> {
    let (width, height) = check_inputs(images, focal_prior)?;
    let final_options = options.final_thresholds();

    // 1. The view graph: rotations grown along agreeing edges, then averaged.
    progress.set_message("rotation averaging");
    let graph = view_graph::average_rotations(images, pairs, options)?;

    // 2. The pairs that agree with the averaged rotations, and the candidates re-verified with them.
    progress.set_message("re-verifying pairs");
    let (consistent, mut stats) = graph.consistent_pairs(images, candidates, focal_prior, options);

    // 3. Tracks over the consistent pairs.
    let partners = view_graph::partner_matches(images.len(), &graph.edges, candidates);
    let mut mapper = Mapper::new(
        images,
        options,
        &consistent,
        graph.averaged.clone(),
        focal_prior,
        partners,
    );
    stats.tracks = mapper.tracks.len();

    // 4. The first cameras: all at once by global positioning, else an initial pair.
    progress.set_message("initial pair");
    mapper.seed(&consistent, progress)?;

    // 5. The other images, one at a time.
    progress.set_message("registering images");
    mapper.register_remaining(progress);

    // 6. Final bundle adjustments with the tighter thresholds, every image registered again.
    progress.set_message("final bundle adjustment");
    mapper.refine_final(&final_options, progress);

    // 7. The reconstruction, with why each image left out was left out.
    let mut reconstruction = mapper.finish(width, height);
    reconstruction.unregistered_reasons = graph.unregistered_reasons(&reconstruction, &consistent);
    reconstruction.graph = stats;
    Ok(reconstruction)
}

/// The shared image size; errors when fewer than two images are given, their sizes differ or the focal
/// prior is not a positive length.
fn check_inputs(images: &[ImageObservations], focal_prior: f64) -> Result<(u32, u32)> {
    let n = images.len();
    if n < 2 {
        bail!("structure from motion needs at least two images, got {n}");
    }
    let (width, height) = (images[0].width, images[0].height);
    if let Some(other) = images.iter().find(|im| (im.width, im.height) != (width, height)) {
        bail!(
            "all images must have the same size (one shared camera): {} is {}×{}, {} is {}×{}",
            images[0].name,
            width,
            height,
            other.name,
            other.width,
            other.height
        );
    }
    if !(focal_prior.is_finite() && focal_prior > 0.0) {
        bail!("focal length prior must be positive, got {focal_prior}");
    }
    Ok((width, height))
}
