//! From image files to a [`Reconstruction`]: features (SIFT or ORB), pair selection, matching, two-view
//! geometry and the reconstruction engine, each stage with a progress bar.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};
use nalgebra::Vector2;
use rayon::prelude::*;

use super::check::{CheckOptions, SolutionCheck, check_solution, describe_check};
use super::focal::{FocalChoice, choose_focal, describe_focal};
use super::incremental::{IncrementalOptions, reconstruct_with_candidates};
use super::late_registration::{ModelRegistration, place_left_out};
use super::{ImageObservations, Reconstruction, VerifiedPair};
use crate::features::matching::PairMatches;
use crate::features::{
    FeatureParams, Features, MatchParams, OrbParams, PairStrategy, SiftParams, detect_features,
    match_features, select_pairs,
};
use crate::geometry::ransac::RansacParams;
use crate::geometry::two_view::estimate_two_view;
use crate::scene::{load_mask, photo_mask};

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
    /// Global, checked against the verified pairs ([`super::check`]); when the check fails, incremental
    /// too, and when the best of these still fails with a focal that bundle adjustment moved by more than
    /// 5 %, both again from pairs verified under that focal; the solution the check prefers is kept.
    #[default]
    Auto,
    /// From the best seed pair, one image at a time by PnP, each checked against a full-pose RANSAC.
    Incremental,
    /// All images at once from their bearings and averaged rotations (GLOMAP's global positioning),
    /// then incrementally the images that could not be placed: an image needs no dozen 2-D–3-D
    /// correspondences of its own.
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
    /// The engine's thresholds; its `global_positioning` is set from [`Self::positioning`].
    pub mapper: IncrementalOptions,
    pub positioning: Positioning,
    /// The check of the solution, and of the repair's under [`Positioning::Auto`].
    pub check: CheckOptions,
    /// Shared focal length in pixels; `None` chooses one ([`choose_focal`]: EXIF, self-calibration or
    /// [`crate::features::default_focal_prior`]). Bundle adjustment refines it either way.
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
            mapper: IncrementalOptions::default(),
            positioning,
            check: CheckOptions::default(),
            focal: None,
            progress: true,
        }
    }
}

/// SIFT and checked global positioning.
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

/// Loads and describes one image, leaving out the keypoints where its mask (`mask_path`, found by
/// [`photo_mask`]) is black, as COLMAP's `--ImageReader.mask_path` does. Errors name the file.
fn load_features(path: &Path, mask_path: Option<&Path>, params: &FeatureParams) -> Result<Features> {
    let image = crate::io::photo::open_photo(path)?;
    let features = detect_features(&image, params);
    let Some(mask_path) = mask_path else {
        return Ok(features);
    };
    let (_, orientation) = crate::io::photo::stored_size_and_orientation(path)?;
    let (w, h) = (features.width, features.height);
    let mask = load_mask(mask_path, orientation, (w, h), None)
        .with_context(|| format!("the mask of {}", path.display()))?;
    // Keypoints are in COLMAP's convention: pixel (i, j) spans [i, i + 1) × [j, j + 1).
    let keep: Vec<usize> = (0..features.len())
        .filter(|&i| {
            let k = &features.keypoints[i];
            let pixel = |v: f32, n: u32| (v.max(0.0) as u32).min(n - 1);
            mask.counts(pixel(k.x, w), pixel(k.y, h))
        })
        .collect();
    Ok(features.subset(&keep))
}

/// Features of every image (in parallel), with a progress bar.
pub fn detect_all(images: &[PathBuf], params: &FeatureParams, show: bool) -> Result<Vec<Features>> {
    let masks: Vec<Option<PathBuf>> = images.iter().map(|p| photo_mask(p)).collect();
    let masked = masks.iter().flatten().count();
    if masked > 0 {
        crate::errln!(
            "{masked} of {} photos have a mask: their keypoints where it is black are left out",
            images.len()
        );
    }
    let bar = stage_bar(show, images.len() as u64, "features");
    let features: Result<Vec<Features>> = images
        .par_iter()
        .zip(&masks)
        .map(|(path, mask)| {
            let f = load_features(path, mask.as_deref(), params);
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
    let matched = match_pairs(features, pairs, matching, show);
    let verified = verify_matched(features, &matched, focal, ransac);
    let candidates = matched
        .into_iter()
        .filter(|(_, _, m)| m.len() >= keep_min_matches)
        .collect();
    (verified, candidates)
}

/// The putative matches of every selected pair (in parallel, with a progress bar); pairs with fewer than
/// eight are left out (no two-view geometry can be fitted to them).
pub fn match_pairs(
    features: &[Features],
    pairs: &[(usize, usize)],
    matching: &MatchParams,
    show: bool,
) -> Vec<PairMatches> {
    let bar = stage_bar(show, pairs.len() as u64, "matching");
    let matched: Vec<PairMatches> = pairs
        .par_iter()
        .filter_map(|&(i, j)| {
            let matches = match_features(&features[i], &features[j], matching);
            bar.inc(1);
            (matches.len() >= 8).then_some((i, j, matches))
        })
        .collect();
    bar.finish();
    matched
}

/// The five-point geometry of every matched pair under the shared `focal` (in parallel); pairs without one
/// are left out.
pub fn verify_matched(
    features: &[Features],
    matched: &[PairMatches],
    focal: f64,
    ransac: &RansacParams,
) -> Vec<VerifiedPair> {
    matched
        .par_iter()
        .filter_map(|&(i, j, ref m)| verify_features(&features[i], &features[j], i, j, m, focal, ransac))
        .collect()
}

/// Pixel positions of the matches of images `i` and `j`.
pub(super) fn matched_pixels(
    a: &Features,
    b: &Features,
    matches: &[(u32, u32)],
) -> (Vec<Vector2<f64>>, Vec<Vector2<f64>>) {
    let pa = matches
        .iter()
        .map(|&(k, _)| Vector2::new(a.keypoints[k as usize].x as f64, a.keypoints[k as usize].y as f64))
        .collect();
    let pb = matches
        .iter()
        .map(|&(_, k)| Vector2::new(b.keypoints[k as usize].x as f64, b.keypoints[k as usize].y as f64))
        .collect();
    (pa, pb)
}

/// The five-point geometry of the matches of `a` (image `i`) and `b` (image `j`).
pub(super) fn verify_features(
    a: &Features,
    b: &Features,
    i: usize,
    j: usize,
    matches: &[(u32, u32)],
    focal: f64,
    ransac: &RansacParams,
) -> Option<VerifiedPair> {
    if matches.len() < ransac.min_inliers.max(8) {
        return None;
    }
    let (pa, pb) = matched_pixels(a, b, matches);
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

/// A pair whose matches are (nearly) all where they were: at least this many matches…
const SAME_VIEW_MIN_MATCHES: usize = 30;
/// … with a median displacement under this many pixels.
const SAME_VIEW_MAX_MEDIAN_SHIFT_PX: f64 = 0.5;

/// The matched pairs that are the same view (copies of one photo, or a camera that did not move): many
/// matches whose median displacement is under half a pixel, as `(i, j, matches)`.
fn same_view_pairs(features: &[Features], matched: &[PairMatches]) -> Vec<(usize, usize, usize)> {
    matched
        .iter()
        .filter(|(_, _, m)| m.len() >= SAME_VIEW_MIN_MATCHES)
        .filter_map(|&(i, j, ref m)| {
            let (pa, pb) = matched_pixels(&features[i], &features[j], m);
            let mut shifts: Vec<f64> = pa.iter().zip(&pb).map(|(a, b)| (a - b).norm()).collect();
            let mid = shifts.len() / 2;
            let (_, median, _) = shifts.select_nth_unstable_by(mid, f64::total_cmp);
            (*median < SAME_VIEW_MAX_MEDIAN_SHIFT_PX).then_some((i, j, m.len()))
        })
        .collect()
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
        crate::errln!(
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
    /// The start focal and where it came from.
    pub focal: FocalChoice,
    pub matched_pairs: usize,
    pub matching_seconds: f64,
    pub mapping_seconds: f64,
}

/// A solution that fails its check is solved again from pairs verified under its refined focal when that
/// differs from the start focal by more than this ratio.
const REFOCUS_RATIO: f64 = 0.05;

/// The observations (keypoints and their colours) the reconstruction engine works on.
pub fn observations_of(images: &[PathBuf], features: &[Features]) -> Vec<ImageObservations> {
    images
        .iter()
        .zip(features)
        .map(|(path, f)| observation_of(path, f))
        .collect()
}

/// What the reconstruction engine sees of one image: its name and keypoints.
fn observation_of(path: &Path, f: &Features) -> ImageObservations {
    ImageObservations {
        name: display_name(path),
        width: f.width,
        height: f.height,
        keypoints: f.keypoints.iter().map(|k| [k.x as f64, k.y as f64]).collect(),
        colors: f.colors.clone(),
    }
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
    let pairs = select_pairs(features, options.pairs);
    let matched = match_pairs(features, &pairs, &options.matching, options.progress);
    let focal_start = Instant::now();
    let focal = choose_focal(images, features, &matched, options);
    if options.progress {
        crate::errln!(
            "{} ({:.2} s)",
            describe_focal(&focal),
            focal_start.elapsed().as_secs_f64()
        );
    }
    let mut verified = verify_matched(features, &matched, focal.focal, &options.ransac);
    let candidates: Vec<PairMatches> = matched
        .iter()
        .filter(|(_, _, m)| m.len() >= options.mapper.min_reverified_inliers)
        .cloned()
        .collect();
    let matching_seconds = start.elapsed().as_secs_f64();
    let observations = observations_of(images, features);
    let bar = stage_bar(options.progress, images.len() as u64, "mapping");
    // Copies of one photo (or photos from one spot) match everywhere and give no baseline: say so, and
    // say it in the error when nothing else overlaps.
    let same_views = same_view_pairs(features, &matched);
    let same_views_text = same_views
        .iter()
        .map(|&(i, j, m)| {
            format!(
                "{} and {} show the same view ({m} matches that have not moved: the camera did not change \
                 place between them)",
                display_name(&images[i]),
                display_name(&images[j])
            )
        })
        .collect::<Vec<_>>()
        .join("; ");
    if options.progress && !same_views.is_empty() {
        bar.suspend(|| crate::errln!("warning: {same_views_text}; such a pair adds nothing to the cameras"));
    }
    let mut reconstruction = solve_view_graph(&observations, &verified, &candidates, &focal, options, &bar)
        .map_err(|e| {
        if same_views.is_empty() {
            e
        } else {
            e.context(format!(
                "{same_views_text}; structure from motion needs photos taken from different places"
            ))
        }
    })?;
    // Under `auto`, a failed solution whose bundle adjustment moved the focal far from its start: the pairs
    // were verified under a wrong focal, so verify them again under the refined one and solve once more.
    let refined = reconstruction.intrinsics[0];
    let failed = reconstruction.report.as_ref().is_some_and(|r| !r.check.passed);
    if options.positioning == Positioning::Auto
        && failed
        && (refined / focal.focal - 1.0).abs() > REFOCUS_RATIO
    {
        if options.progress {
            bar.suspend(|| {
                crate::errln!(
                    "the solution failed its check and moved the focal from {:.1} to {refined:.1} px; verifying \
                     the pairs again with it",
                    focal.focal
                )
            });
        }
        let reverified = verify_matched(features, &matched, refined, &options.ransac);
        let refocused = FocalChoice {
            focal: refined,
            ..focal.clone()
        };
        if let Ok(mut other) =
            solve_view_graph(&observations, &reverified, &candidates, &refocused, options, &bar)
            && let (Some(first), Some(second)) = (reconstruction.report.take(), other.report.as_mut())
        {
            let mut attempts = first.attempts.clone();
            attempts.append(&mut second.attempts);
            if second.check.preference() > first.check.preference() {
                second.attempts = attempts;
                second.focal = focal.clone();
                reconstruction = other;
                verified = reverified;
            } else {
                reconstruction.report = Some(CameraReport { attempts, ..first });
            }
        }
    }
    // Images the view graph left out, against the finished model; the check then tests the pairs each
    // placed image verified on its own.
    let late = place_left_out(&mut reconstruction, images, features, options);
    if !late.registered.is_empty() {
        let mut observations = observations;
        for (u, own) in &late.features {
            observations[*u] = observation_of(&images[*u], own);
        }
        let checked: Vec<VerifiedPair> = verified.iter().chain(&late.pairs).cloned().collect();
        let mut check = check_solution(&reconstruction, &observations, &checked, &options.check);
        for registration in &late.registered {
            if let Some(image) = check.images.iter_mut().find(|i| i.name == registration.name)
                && let Some(doubt) = image.doubt.as_mut()
            {
                *doubt = format!(
                    "registered against the model: {} of {} 2-D–3-D correspondences agree; {doubt}",
                    registration.inliers, registration.correspondences
                );
            }
        }
        let registered = reconstruction.registered();
        if let Some(report) = reconstruction.report.as_mut() {
            report.registered = registered;
            report.check = check;
            report.registered_against_model = late.registered;
        }
    }
    bar.finish();
    if options.progress
        && let Some(report) = &reconstruction.report
    {
        let check = &report.check;
        crate::errln!("{}", describe_check(check));
        if !check.passed {
            crate::errln!(
                "warning: the cameras failed their check{}: {} — their poses may be wrong; report.json lists \
                 the pairs that disagree",
                if report.attempts.len() > 1 {
                    " after the repair"
                } else {
                    ""
                },
                describe_doubts(check)
            );
        }
    }
    Ok(FeatureEstimate {
        reconstruction,
        verified,
        candidates,
        focal,
        matched_pairs: pairs.len(),
        matching_seconds,
        mapping_seconds: start.elapsed().as_secs_f64() - matching_seconds,
    })
}

/// The reconstruction engine on a verified view graph, its solution checked against the pairs
/// ([`check_solution`]); under [`Positioning::Auto`] a global solution that fails the check is solved again
/// incrementally and the solution the check prefers is kept. The result carries its [`CameraReport`].
pub fn solve_view_graph(
    observations: &[ImageObservations],
    verified: &[VerifiedPair],
    candidates: &[PairMatches],
    focal: &FocalChoice,
    options: &SfmOptions,
    bar: &ProgressBar,
) -> Result<Reconstruction> {
    let solve = |positioning: Positioning| -> Result<Reconstruction> {
        let mapper = IncrementalOptions {
            global_positioning: positioning != Positioning::Incremental,
            ..options.mapper.clone()
        };
        bar.set_position(0);
        reconstruct_with_candidates(observations, verified, candidates, focal.focal, &mapper, bar)
    };
    let check = |r: &Reconstruction| check_solution(r, observations, verified, &options.check);
    let on_failure = |c: &SolutionCheck| {
        if options.progress {
            bar.suspend(|| crate::errln!("{} (global positioning); trying incremental", describe_check(c)));
        }
    };
    let (mut reconstruction, check, kept, attempts) =
        solve_checked(options.positioning, focal.focal, solve, check, on_failure)?;
    reconstruction.report = Some(CameraReport {
        registered: reconstruction.registered(),
        images: reconstruction.names.len(),
        focal: focal.clone(),
        refined_focal: reconstruction.intrinsics[0],
        k1: reconstruction.k1,
        positioning: kept,
        attempts,
        check,
        registered_against_model: Vec::new(),
        alignment: None,
    });
    Ok(reconstruction)
}

/// The solution of `solve` for `positioning` with its check; under [`Positioning::Auto`] the global
/// solution, and when it fails `check` (after `on_failure` is told) the incremental one too, keeping the
/// one the check prefers ([`SolutionCheck::preference`]). Returns the kept solution, its check, its
/// placement and every attempt (each with `focal`, the start focal of the solves).
pub fn solve_checked(
    positioning: Positioning,
    focal: f64,
    mut solve: impl FnMut(Positioning) -> Result<Reconstruction>,
    check: impl Fn(&Reconstruction) -> SolutionCheck,
    on_failure: impl FnOnce(&SolutionCheck),
) -> Result<(Reconstruction, SolutionCheck, Positioning, Vec<Attempt>)> {
    let first = match positioning {
        Positioning::Incremental => Positioning::Incremental,
        Positioning::Global | Positioning::Auto => Positioning::Global,
    };
    let mut reconstruction = solve(first)?;
    let mut verdict = check(&reconstruction);
    let mut kept = first;
    let mut attempts = vec![Attempt::of(first, focal, &verdict)];
    if positioning == Positioning::Auto && !verdict.passed {
        on_failure(&verdict);
        match solve(Positioning::Incremental) {
            Ok(other) => {
                let other_verdict = check(&other);
                attempts.push(Attempt::of(Positioning::Incremental, focal, &other_verdict));
                if other_verdict.preference() > verdict.preference() {
                    (reconstruction, verdict, kept) = (other, other_verdict, Positioning::Incremental);
                }
            }
            Err(e) => attempts.push(Attempt {
                positioning: Positioning::Incremental,
                passed: false,
                registered: 0,
                agreement: 0.0,
                doubtful: Vec::new(),
                focal,
                failure: Some(format!("{e:#}")),
            }),
        }
    }
    Ok((reconstruction, verdict, kept, attempts))
}

/// The doubtful images with their reasons, or the share of agreeing matches when no image is doubtful.
fn describe_doubts(check: &SolutionCheck) -> String {
    let doubts: Vec<String> = check
        .images
        .iter()
        .filter_map(|i| i.doubt.as_ref().map(|d| format!("{} ({d})", i.name)))
        .collect();
    if doubts.is_empty() {
        format!(
            "{:.1} % of the verified matches agree with the solution",
            100.0 * check.agreement
        )
    } else {
        format!("doubtful images: {}", doubts.join("; "))
    }
}

/// One solve of the view graph and its check's verdict.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Attempt {
    pub positioning: Positioning,
    pub passed: bool,
    pub registered: usize,
    pub agreement: f64,
    pub doubtful: Vec<String>,
    /// The start focal of the solve (the chosen one, or the refined one of a failed first solve).
    pub focal: f64,
    /// Why the solve failed outright.
    pub failure: Option<String>,
}

impl Attempt {
    fn of(positioning: Positioning, focal: f64, check: &SolutionCheck) -> Attempt {
        Attempt {
            positioning,
            passed: check.passed,
            registered: check.registered,
            agreement: check.agreement,
            doubtful: check.doubtful().into_iter().map(String::from).collect(),
            focal,
            failure: None,
        }
    }
}

/// What a user needs to trust (or not) the cameras of a feature run: `report.json` beside the poses.
#[derive(Clone, Debug, serde::Serialize)]
pub struct CameraReport {
    pub registered: usize,
    pub images: usize,
    /// The start focal and its source (each attempt's start focal is in `attempts`); bundle adjustment's
    /// result.
    pub focal: FocalChoice,
    pub refined_focal: f64,
    pub k1: f64,
    /// The placement kept, and every solve tried.
    pub positioning: Positioning,
    pub attempts: Vec<Attempt>,
    /// The kept solution against the verified pairs.
    pub check: SolutionCheck,
    /// Images the view graph left out that [`super::late_registration::register_against_model`] placed.
    pub registered_against_model: Vec<ModelRegistration>,
    /// The global alignment after the SfM (`--align on`); `check` is of the cameras before it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub alignment: Option<super::alignment::GlobalAlignmentSummary>,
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
