//! Cameras from the VGGT network followed by the VGGT-X global alignment ([`crate::align`]).
//!
//! VGGT predicts every image's camera and depth in one pass; pairs whose predicted relative rotation is
//! under 30° are matched and the alignment refines the cameras and the shared intrinsics on them (kept
//! when it lowers the median epipolar error of the matches, as after the feature SfM). The
//! points are VGGT's depth unprojected through the aligned cameras at the matched pixels, as VGGT-X
//! starts its Gaussians: both ends of every match whose histogram weight at VGGT's cameras is above 0.1
//! ([`crate::align::MatchWeights`]), with depth confidence at or above the 0.5 % quantile, at most 500 k.
//! Only when fewer than [`MIN_MATCHED_POINTS`] remain does every confident pixel count instead (and the
//! log says so).
//!
//! Deviation from VGGT-X: the matches come from our ORB features (brute-force Hamming, mutual and ratio
//! test, no RANSAC) instead of XFeat*, which needs learned weights of its own.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use nalgebra::Vector3;
use rayon::prelude::*;

use super::pipeline::{detect_all, stage_bar};
use super::{GraphStats, Reconstruction, SparsePoint};
use crate::align::{
    AlignMode, AlignOptions, PixelMatches, SharedIntrinsics, global_alignment, match_weights,
    pairs_under_rotation,
};
use crate::features::{FeatureParams, MatchParams, OrbParams, match_features};
use crate::geometry::Pose;
use crate::vggt::config::ArchitectureSource;
use crate::vggt::{Vggt, VggtDtype, VggtOptions};

/// Images shared by consecutive passes when a capture is too large for one pass.
const PASS_OVERLAP: usize = 16;

/// Working memory per VGGT image (activations of the 1B model at 518 px); an estimate.
pub const VGGT_BYTES_PER_IMAGE: u64 = 64 << 20;

/// How VGGT runs: the flags `--vggt-dtype`, `--vggt-chunk` and `--vggt-config` of `nvs train` and
/// `nvs poses`.
#[derive(clap::Args, Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct VggtSettings {
    /// Precision of VGGT's matrix products (LayerNorm, softmax, the residual stream and the output
    /// layers stay f32 either way).
    #[arg(long = "vggt-dtype", id = "vggt_dtype", value_enum, default_value = "bf16")]
    pub dtype: VggtDtype,
    /// Frames per DINO / frame-attention call; the global attention still sees every frame.
    #[arg(long = "vggt-chunk", id = "vggt_chunk", default_value_t = 8)]
    pub frame_chunk: usize,
    /// The architecture of the weights (the reference's JSON or a Hugging Face config.json); default:
    /// the config.json beside the weights, else the weights' own tensor shapes.
    #[arg(long = "vggt-config", id = "vggt_config")]
    pub config: Option<PathBuf>,
}

impl Default for VggtSettings {
    fn default() -> Self {
        VggtSettings {
            dtype: VggtDtype::Bf16,
            frame_chunk: 8,
            config: None,
        }
    }
}
/// At most this many points in the cloud.
const MAX_POINTS: usize = 500_000;

/// Matches whose histogram weight is above this give the initial points (VGGT-X's threshold).
pub const MATCHED_POINT_MIN_WEIGHT: f64 = 0.1;

/// Fewer matched points than this and the points come from every confident pixel instead.
pub const MIN_MATCHED_POINTS: usize = 1000;

/// VGGT cameras refined by the global alignment, for the given images (all the same size). The
/// architecture is `settings.config` when given, else the `config.json` beside `weights`, else the
/// weights' tensor shapes ([`crate::vggt::config::VggtConfig::for_weights`]). All images go through
/// one pass, so the global attention sees every frame; only when the memory budget cannot hold them
/// are they split into overlapping passes merged by Umeyama, and that is said.
pub fn estimate_cameras_vggt(
    images: &[PathBuf],
    weights: &Path,
    settings: &VggtSettings,
    align: AlignMode,
    show_progress: bool,
) -> Result<Reconstruction> {
    let start = Instant::now();
    if images.len() < 2 {
        bail!(
            "camera estimation needs at least two images, got {}",
            images.len()
        );
    }
    if !weights.is_file() {
        bail!(
            "VGGT weights {} not found (pass the VGGT-1B model.safetensors with --weights)",
            weights.display()
        );
    }
    let decoded: Vec<image::DynamicImage> = images
        .par_iter()
        .map(|p| crate::io::photo::open_photo(p))
        .collect::<Result<_>>()?;
    let (width, height) = (decoded[0].width(), decoded[0].height());
    if let Some((p, im)) = images
        .iter()
        .zip(&decoded)
        .find(|(_, im)| (im.width(), im.height()) != (width, height))
    {
        bail!(
            "all images must have the same size: {} is {}×{}, {} is {}×{}",
            images[0].display(),
            width,
            height,
            p.display(),
            im.width(),
            im.height()
        );
    }
    let bar = stage_bar(show_progress, 1, "vggt");
    let source = ArchitectureSource::of(weights, settings.config.as_deref());
    let architecture = source.read()?;
    if show_progress {
        crate::errln!("VGGT architecture: {}, {source}", architecture.summary());
    }
    // The weights stay in memory for the pass, the heavy layers in the chosen dtype.
    let weight_bytes = architecture.parameter_count() * settings.dtype.bytes();
    let model = Vggt::load(weights, architecture, settings.dtype).with_context(|| {
        format!(
            "the weights are read as {source} (give the architecture of other weights with a config.json \
             beside them or --vggt-config FILE)"
        )
    })?;
    let frame_chunk = settings.frame_chunk.max(1);
    let model = model.with_options(VggtOptions {
        frame_chunk,
        point_head: false,
        ..VggtOptions::default()
    });
    let per_pass = single_pass_frames(
        crate::io::memory_budget().saturating_sub(weight_bytes),
        VGGT_BYTES_PER_IMAGE,
    );
    let (prediction, passes) = if images.len() <= per_pass {
        (
            model.predict(&decoded)?,
            format!("one pass of {} frames", images.len()),
        )
    } else {
        let passes = format!(
            "{} frames need about {:.1} GiB, over the memory budget (half the available memory), so they \
             run in passes of {per_pass} frames sharing {PASS_OVERLAP}, merged by Umeyama",
            images.len(),
            (images.len() as u64 * VGGT_BYTES_PER_IMAGE) as f64 / f64::from(1u32 << 30)
        );
        (model.predict_chunked(&decoded, per_pass, PASS_OVERLAP)?, passes)
    };
    let run_note = format!(
        "{}, {passes}, {frame_chunk} frames per frame-attention call",
        settings.dtype.name()
    );
    bar.inc(1);
    bar.finish();
    let poses: Vec<Pose> = prediction
        .frames
        .iter()
        .map(|f| Pose::from_camera(&f.camera))
        .collect();
    let n = poses.len() as f64;
    let focal = prediction
        .frames
        .iter()
        .map(|f| (f.camera.fx + f.camera.fy) as f64 / 2.0)
        .sum::<f64>()
        / n;
    let cx = prediction.frames.iter().map(|f| f.camera.cx as f64).sum::<f64>() / n;
    let cy = prediction.frames.iter().map(|f| f.camera.cy as f64).sum::<f64>() / n;

    // The alignment's matches are filtered by VGGT's cameras (pairs under 30°, histogram weights), so
    // ORB's speed wins over SIFT's distinctiveness here.
    let features = detect_all(images, &FeatureParams::Orb(OrbParams::default()), show_progress)?;
    let pairs = pairs_under_rotation(&poses, AlignOptions::default().max_pair_rotation_deg);
    let match_bar = stage_bar(show_progress, pairs.len() as u64, "matching");
    let matching = MatchParams::default();
    let matches: Vec<PixelMatches> = pairs
        .par_iter()
        .map(|&(i, j)| {
            let m = match_features(&features[i], &features[j], &matching);
            match_bar.inc(1);
            let point = |f: &crate::features::Features, k: u32| {
                let kp = f.keypoints[k as usize];
                [kp.x as f64, kp.y as f64]
            };
            PixelMatches {
                i,
                j,
                points_i: m.iter().map(|&(a, _)| point(&features[i], a)).collect(),
                points_j: m.iter().map(|&(_, b)| point(&features[j], b)).collect(),
            }
        })
        .collect();
    match_bar.finish();
    let intrinsics = SharedIntrinsics {
        focal,
        cx,
        cy,
        width,
        height,
    };
    let options = AlignOptions::default();
    let aligned = if align.is_on() {
        global_alignment(&poses, intrinsics, &matches, &options)
    } else {
        None
    };
    let note = match &aligned {
        // As after the feature SfM (crate::sfm::alignment): cameras that raise the median epipolar
        // error are worse than VGGT's own.
        Some(a) => format!(
            "global alignment: {} pairs, {} matches, weighted mean epipolar error {:.3} → {:.3} px \
             (median {:.2} → {:.2} px){}",
            a.pairs_used,
            a.matches_used,
            a.losses.first().copied().unwrap_or(f64::NAN),
            a.final_loss,
            a.initial_median_error,
            a.final_median_error,
            if a.lowered_median_error() {
                ""
            } else {
                ", discarded (the median rose)"
            }
        ),
        None if align.is_on() => {
            "global alignment skipped: no pair under 30° with usable matches".to_string()
        }
        None => "global alignment off (--align off)".to_string(),
    };
    // The weights are those at VGGT's cameras either way, as VGGT-X takes them.
    let (poses, intrinsics, weights) = match aligned {
        Some(a) if a.lowered_median_error() => (a.poses, a.intrinsics, a.match_weights),
        Some(a) => (poses, intrinsics, a.match_weights),
        None => {
            let weights = match_weights(&poses, intrinsics, &matches, options.max_pair_rotation_deg).weights;
            (poses, intrinsics, weights)
        }
    };

    // Depth unprojected through the (aligned) cameras at the model resolution.
    let min_confidence = prediction.confidence_quantile(0.005);
    let (mw, mh) = (prediction.model_width, prediction.model_height);
    let sx = mw as f64 / width as f64;
    let sy = mh as f64 / height as f64;
    let (f_x, f_y) = (intrinsics.focal * sx, intrinsics.focal * sy);
    let (c_x, c_y) = (intrinsics.cx * sx, intrinsics.cy * sy);
    let unproject = |k: usize, i: usize| -> Option<SparsePoint> {
        let frame = &prediction.frames[k];
        let (d, c) = (frame.depth[i], frame.depth_confidence[i]);
        if c < min_confidence || !d.is_finite() || d <= 0.0 {
            return None;
        }
        let pose = poses[k];
        let (u, v) = ((i % mw) as f64 + 0.5, (i / mw) as f64 + 0.5);
        let camera_point = Vector3::new((u - c_x) / f_x * d as f64, (v - c_y) / f_y * d as f64, d as f64);
        Some(SparsePoint {
            position: pose.rotation.transpose() * (camera_point - pose.translation),
            color: frame.colors[i],
            error: 0.0,
            track: Vec::new(),
            pixels: Vec::new(),
        })
    };
    let matched = matched_pixels(&matches, &weights, (sx, sy), (mw, mh));
    let mut points: Vec<SparsePoint> = matched.iter().filter_map(|&(k, i)| unproject(k, i)).collect();
    let points_note = if points.len() >= MIN_MATCHED_POINTS {
        format!(
            "points from the matched pixels (weight > {MATCHED_POINT_MIN_WEIGHT}, confidence ≥ the 0.5 % quantile)"
        )
    } else {
        let matched_points = points.len();
        points = (0..prediction.frames.len())
            .flat_map(|k| (0..mw * mh).map(move |i| (k, i)))
            .filter_map(|(k, i)| unproject(k, i))
            .collect();
        format!(
            "points from every confident pixel: only {matched_points} matched pixels (weight > \
             {MATCHED_POINT_MIN_WEIGHT}) have confident depth, fewer than {MIN_MATCHED_POINTS}"
        )
    };
    if points.len() > MAX_POINTS {
        let step = points.len() as f64 / MAX_POINTS as f64;
        points = (0..MAX_POINTS)
            .map(|k| points[(k as f64 * step) as usize].clone())
            .collect();
    }
    let names = images
        .iter()
        .map(|p| {
            p.file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default()
        })
        .collect();
    let reconstruction = Reconstruction {
        names,
        width,
        height,
        intrinsics: [intrinsics.focal, intrinsics.cx, intrinsics.cy],
        k1: 0.0,
        poses: poses.into_iter().map(Some).collect(),
        points,
        mean_reprojection_error: f64::NAN,
        unregistered_reasons: vec![None; images.len()],
        graph: GraphStats {
            verified_pairs: matches.len(),
            ..GraphStats::default()
        },
        report: None,
    };
    if show_progress {
        crate::errln!(
            "VGGT ({run_note}): {} images, {note}, {} {points_note}, {:.1} s",
            reconstruction.registered(),
            reconstruction.points.len(),
            start.elapsed().as_secs_f64()
        );
    }
    Ok(reconstruction)
}

/// The distinct `(frame, pixel index)` at the model resolution of both ends of every match whose weight
/// is above [`MATCHED_POINT_MIN_WEIGHT`] (pixel centres at half-integers: a keypoint at `x` lies in
/// pixel `⌊x·s⌋`).
fn matched_pixels(
    matches: &[PixelMatches],
    weights: &[Vec<f64>],
    (sx, sy): (f64, f64),
    (mw, mh): (usize, usize),
) -> Vec<(usize, usize)> {
    let index = |p: &[f64; 2]| -> Option<usize> {
        let (u, v) = ((p[0] * sx).floor(), (p[1] * sy).floor());
        (u >= 0.0 && v >= 0.0 && (u as usize) < mw && (v as usize) < mh).then(|| v as usize * mw + u as usize)
    };
    let mut pixels = std::collections::BTreeSet::new();
    for (pair, weights) in matches.iter().zip(weights) {
        for ((a, b), &w) in pair.points_i.iter().zip(&pair.points_j).zip(weights) {
            if w > MATCHED_POINT_MIN_WEIGHT {
                pixels.extend(index(a).map(|i| (pair.i, i)));
                pixels.extend(index(b).map(|i| (pair.j, i)));
            }
        }
    }
    pixels.into_iter().collect()
}

/// The most frames one VGGT pass may take within `budget` bytes at `bytes_per_frame`: all of them
/// unless the budget says otherwise, and never fewer than enough for passes to overlap.
fn single_pass_frames(budget: u64, bytes_per_frame: u64) -> usize {
    ((budget / bytes_per_frame.max(1)) as usize).max(3 * PASS_OVERLAP)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matched_pixels_are_both_ends_of_the_heavy_matches_once_each() {
        let matches = [
            PixelMatches {
                i: 0,
                j: 1,
                points_i: vec![[0.5, 0.5], [3.9, 1.2], [7.5, 7.5]],
                points_j: vec![[1.5, 0.5], [3.9, 1.2], [-0.5, 2.0]],
            },
            PixelMatches {
                i: 0,
                j: 2,
                points_i: vec![[0.7, 0.2]],
                points_j: vec![[4.0, 4.0]],
            },
        ];
        // The second match is too light; the third's end in image 1 lies outside.
        let weights = [vec![1.0, 0.1, 2.0], vec![0.5]];
        // Model resolution half the image's: 4 × 4 pixels.
        let pixels = matched_pixels(&matches, &weights, (0.5, 0.5), (4, 4));
        assert_eq!(pixels, vec![(0, 0), (0, 15), (1, 0), (2, 10)]);
    }

    #[test]
    fn a_capture_is_split_only_past_the_budget_and_passes_can_overlap() {
        assert_eq!(single_pass_frames(100 << 30, 64 << 20), 1600);
        assert_eq!(single_pass_frames(1 << 20, 64 << 20), 3 * PASS_OVERLAP);
    }
}
