//! From image files to a [`Reconstruction`]: features (SIFT or ORB), pair selection, matching, two-view
//! geometry and the reconstruction engine, each stage with a progress bar.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};
use nalgebra::Vector2;
use rayon::prelude::*;

use super::incremental::{IncrementalOptions, reconstruct_with_candidates};
use super::tracks::PairMatches;
use super::{ImageObservations, Reconstruction, VerifiedPair};
use crate::features::{
    FeatureParams, Features, MatchParams, OrbParams, PairStrategy, SiftParams, default_focal_prior,
    detect_features, focal_from_exif, match_features, select_pairs,
};
use crate::geometry::ransac::RansacParams;
use crate::geometry::two_view::estimate_two_view;

/// The feature detector of the built-in initializer.
#[derive(
    Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Detector {
    /// ORB, 2000 keypoints: fast to describe, but its binary descriptors give many wrong matches
    /// across wide baselines and on repeated structure.
    Orb,
    /// SIFT with COLMAP's settings (doubled image, RootSIFT), 2000 keypoints: far fewer wrong matches
    /// (lego's every-3rd set: 27 of its 30 views within 5° of the reference rotations, against 21 with ORB).
    #[default]
    Sift,
}

/// How the built-in initializer places the cameras once their rotations are averaged.
#[derive(
    Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Positioning {
    /// From the best seed pair, one image at a time by PnP, each checked against a full-pose RANSAC.
    Incremental,
    /// All images at once from their bearings and averaged rotations (GLOMAP's global positioning),
    /// then incrementally the images that could not be placed: an image needs no dozen 2-D–3-D
    /// correspondences of its own.
    #[default]
    Global,
}

/// Settings of [`estimate_cameras`].
#[derive(Clone, Debug)]
pub struct SfmOptions {
    /// SIFT (the default) or ORB.
    pub features: FeatureParams,
    pub matching: MatchParams,
    pub pairs: PairStrategy,
    pub ransac: RansacParams,
    pub mapper: IncrementalOptions,
    /// Shared focal length in pixels; `None` takes the EXIF focal of the first image that has one, else
    /// [`default_focal_prior`]. Bundle adjustment refines it either way.
    pub focal: Option<f64>,
    /// Show progress bars and the summary line on stderr.
    pub progress: bool,
}

impl SfmOptions {
    /// The defaults with the given detector (its default settings) and camera placement.
    pub fn with_method(detector: Detector, positioning: Positioning) -> SfmOptions {
        SfmOptions {
            features: match detector {
                Detector::Orb => FeatureParams::Orb(OrbParams::default()),
                Detector::Sift => FeatureParams::Sift(SiftParams::default()),
            },
            matching: MatchParams::default(),
            pairs: PairStrategy::Auto,
            // At least 200 samples: on a pair with a high inlier ratio the adaptive count stops after
            // ~40, often at a degenerate near-identity rotation that explains the flow of an orbiting
            // camera about as well (the rotation–translation ambiguity of a narrow field of view); more
            // samples find the better true pose (NeRF-synthetic lego: 18 of 20 pairs under 20° right
            // instead of 17).
            ransac: RansacParams {
                min_iterations: 200,
                ..RansacParams::default()
            },
            mapper: IncrementalOptions {
                global_positioning: positioning == Positioning::Global,
                ..IncrementalOptions::default()
            },
            focal: None,
            progress: true,
        }
    }
}

/// SIFT and global positioning.
impl Default for SfmOptions {
    fn default() -> Self {
        SfmOptions::with_method(Detector::default(), Positioning::default())
    }
}

pub(crate) fn stage_bar(show: bool, len: u64, name: &str) -> ProgressBar {
    if !show {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template("{prefix:>12} [{bar:30}] {pos}/{len} {msg} ({elapsed})")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar.set_prefix(name.to_string());
    bar
}

/// Loads and describes one image. Errors name the file.
fn load_features(path: &Path, params: &FeatureParams) -> Result<Features> {
    let image = image::open(path).with_context(|| format!("cannot read image {}", path.display()))?;
    Ok(detect_features(&image, params))
}

/// Features of every image (in parallel), with a progress bar.
pub fn detect_all(images: &[PathBuf], params: &FeatureParams, show: bool) -> Result<Vec<Features>> {
    let bar = stage_bar(show, images.len() as u64, "features");
    let features: Result<Vec<Features>> = images
        .par_iter()
        .map(|path| {
            let f = load_features(path, params);
            bar.inc(1);
            f
        })
        .collect();
    bar.finish();
    features
}

/// Matches and verifies the selected pairs; pairs without a two-view geometry are left out.
pub fn verify_pairs(
    features: &[Features],
    pairs: &[(usize, usize)],
    focal: f64,
    matching: &MatchParams,
    ransac: &RansacParams,
    show: bool,
) -> Vec<VerifiedPair> {
    verify_pairs_keeping_matches(features, pairs, focal, matching, ransac, usize::MAX, show).0
}

/// [`verify_pairs`], also returning the putative matches of every pair with at least `keep_min_matches`
/// of them (verified or not), for re-verification once the rotations are known.
pub fn verify_pairs_keeping_matches(
    features: &[Features],
    pairs: &[(usize, usize)],
    focal: f64,
    matching: &MatchParams,
    ransac: &RansacParams,
    keep_min_matches: usize,
    show: bool,
) -> (Vec<VerifiedPair>, Vec<PairMatches>) {
    let bar = stage_bar(show, pairs.len() as u64, "matching");
    let results: Vec<(Option<VerifiedPair>, Option<PairMatches>)> = pairs
        .par_iter()
        .map(|&(i, j)| {
            let (a, b) = (&features[i], &features[j]);
            let matches = match_features(a, b, matching);
            bar.inc(1);
            let kept = (matches.len() >= keep_min_matches).then(|| (i, j, matches.clone()));
            (verify_one(features, i, j, &matches, focal, ransac), kept)
        })
        .collect();
    bar.finish();
    let mut verified = Vec::new();
    let mut candidates = Vec::new();
    for (v, c) in results {
        verified.extend(v);
        candidates.extend(c);
    }
    (verified, candidates)
}

/// The five-point geometry of one matched pair.
fn verify_one(
    features: &[Features],
    i: usize,
    j: usize,
    matches: &[(u32, u32)],
    focal: f64,
    ransac: &RansacParams,
) -> Option<VerifiedPair> {
    let (a, b) = (&features[i], &features[j]);
    if matches.len() < ransac.min_inliers.max(8) {
        return None;
    }
    let pa: Vec<Vector2<f64>> = matches
        .iter()
        .map(|&(k, _)| Vector2::new(a.keypoints[k as usize].x as f64, a.keypoints[k as usize].y as f64))
        .collect();
    let pb: Vec<Vector2<f64>> = matches
        .iter()
        .map(|&(_, k)| Vector2::new(b.keypoints[k as usize].x as f64, b.keypoints[k as usize].y as f64))
        .collect();
    let ka = [focal, focal, a.width as f64 / 2.0, a.height as f64 / 2.0];
    let kb = [focal, focal, b.width as f64 / 2.0, b.height as f64 / 2.0];
    let geometry = estimate_two_view(&pa, &pb, ka, kb, ransac)?;
    Some(VerifiedPair {
        i,
        j,
        matches: geometry.inliers.iter().map(|&k| matches[k]).collect(),
        rotation: geometry.rotation,
        translation: geometry.translation,
        median_triangulation_angle_deg: if geometry.translation_is_reliable() {
            geometry.median_triangulation_angle_deg
        } else {
            0.0
        },
    })
}

/// The image's name for reports: its file name.
fn display_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| path.display().to_string())
}

/// Cameras and a sparse point cloud for the given image files, without learned weights. All images must
/// have the same size. Images that cannot be registered have no pose in the result; the summary line names
/// them.
pub fn estimate_cameras(images: &[PathBuf], options: &SfmOptions) -> Result<Reconstruction> {
    let start = Instant::now();
    if images.len() < 2 {
        bail!(
            "structure from motion needs at least two images, got {}",
            images.len()
        );
    }
    let features = detect_all(images, &options.features, options.progress)?;
    let features_seconds = start.elapsed().as_secs_f64();
    let estimate = estimate_cameras_from_features(images, &features, options)?;
    if options.progress {
        let total = start.elapsed().as_secs_f64();
        let e = &estimate;
        eprintln!(
            "{} (features {:.1} s, matching {} pairs {:.1} s, mapping {:.1} s)",
            summary(&e.reconstruction, total),
            features_seconds,
            e.matched_pairs,
            e.matching_seconds,
            e.mapping_seconds
        );
    }
    Ok(estimate.reconstruction)
}

/// What [`estimate_cameras_from_features`] built, with the view graph it was built from (a session run
/// keeps the graph for the solve over the whole capture).
pub struct FeatureEstimate {
    pub reconstruction: Reconstruction,
    /// The pairs whose two-view geometry was verified.
    pub verified: Vec<VerifiedPair>,
    /// The putative matches of every matched pair with enough of them (verified or not).
    pub candidates: Vec<PairMatches>,
    pub matched_pairs: usize,
    pub matching_seconds: f64,
    pub mapping_seconds: f64,
}

/// The focal length prior of a feature run: `options.focal`, else the EXIF focal of the first image that
/// has one, else [`default_focal_prior`].
pub fn focal_prior(images: &[PathBuf], width: u32, height: u32, options: &SfmOptions) -> f64 {
    options
        .focal
        .or_else(|| images.iter().find_map(|p| focal_from_exif(p, width, height)))
        .unwrap_or_else(|| default_focal_prior(width, height))
}

/// The observations (keypoints and their colours) the reconstruction engine works on.
pub fn observations_of(images: &[PathBuf], features: &[Features]) -> Vec<ImageObservations> {
    images
        .iter()
        .zip(features)
        .map(|(path, f)| ImageObservations {
            name: display_name(path),
            width: f.width,
            height: f.height,
            keypoints: f.keypoints.iter().map(|k| [k.x as f64, k.y as f64]).collect(),
            colors: f.colors.clone(),
        })
        .collect()
}

/// [`estimate_cameras`] from already detected features (`features[k]` of `images[k]`): pair selection,
/// matching, two-view geometry and the reconstruction engine.
pub fn estimate_cameras_from_features(
    images: &[PathBuf],
    features: &[Features],
    options: &SfmOptions,
) -> Result<FeatureEstimate> {
    let start = Instant::now();
    if images.len() < 2 || features.len() != images.len() {
        bail!(
            "structure from motion needs at least two images with features, got {} images and {} feature sets",
            images.len(),
            features.len()
        );
    }
    let (width, height) = (features[0].width, features[0].height);
    for (path, f) in images.iter().zip(features) {
        if (f.width, f.height) != (width, height) {
            bail!(
                "all images must have the same size: {} is {}×{}, {} is {}×{}",
                images[0].display(),
                width,
                height,
                path.display(),
                f.width,
                f.height
            );
        }
    }
    let focal = focal_prior(images, width, height, options);
    let pairs = select_pairs(features, options.pairs);
    let (verified, candidates) = verify_pairs_keeping_matches(
        features,
        &pairs,
        focal,
        &options.matching,
        &options.ransac,
        options.mapper.min_reverified_inliers,
        options.progress,
    );
    let matching_seconds = start.elapsed().as_secs_f64();
    let observations = observations_of(images, features);
    let bar = stage_bar(options.progress, images.len() as u64, "mapping");
    let reconstruction = reconstruct_with_candidates(
        &observations,
        &verified,
        &candidates,
        focal,
        &options.mapper,
        &bar,
    )?;
    bar.finish();
    Ok(FeatureEstimate {
        reconstruction,
        verified,
        candidates,
        matched_pairs: pairs.len(),
        matching_seconds,
        mapping_seconds: start.elapsed().as_secs_f64() - matching_seconds,
    })
}

/// The one-line summary: registered images, points, mean reprojection error, time, and the names of
/// images left out.
pub fn summary(reconstruction: &Reconstruction, seconds: f64) -> String {
    let unregistered = reconstruction.unregistered_with_reasons();
    let g = &reconstruction.graph;
    let error = if reconstruction.mean_reprojection_error.is_finite() {
        format!("{:.3} px", reconstruction.mean_reprojection_error)
    } else {
        "n/a".to_string()
    };
    let mut line = format!(
        "registered {}/{} images, {} points, mean reprojection error {error}, focal {:.1} px, k1 {:.4}, \
         {:.1} s [view graph: {} verified pairs, {} edges, {} loop-consistent, {} consistent after averaging, \
         {} re-verified, {} images connected, {} tracks]",
        reconstruction.registered(),
        reconstruction.names.len(),
        reconstruction.points.len(),
        reconstruction.intrinsics[0],
        reconstruction.k1,
        seconds,
        g.verified_pairs,
        g.edges,
        g.loop_consistent_edges,
        g.consistent_edges,
        g.reverified_edges,
        g.component_images,
        g.tracks
    );
    if !unregistered.is_empty() {
        line.push_str(&format!("; not registered: {}", unregistered.join(", ")));
    }
    line
}
