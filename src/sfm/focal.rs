//! The start focal length of a feature run: `--focal`, EXIF, or the shared focal the matched pairs'
//! fundamental matrices agree on.

use std::path::PathBuf;

use rayon::prelude::*;

use super::pipeline::{SfmOptions, matched_pixels};
use crate::features::matching::PairMatches;
use crate::features::{Features, default_focal_prior, focal_from_exif};
use crate::geometry::calibration::{
    FocalCalibration, WeightedFundamental, calibrate_shared_focal, estimate_fundamental,
};
use crate::geometry::ransac::RansacParams;

/// Where the start focal length of a feature run came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum FocalSource {
    /// `--focal`.
    Given,
    /// The images' EXIF data.
    Exif,
    /// The fundamental matrices of the matched pairs ([`calibrate_shared_focal`]).
    SelfCalibrated,
    /// [`default_focal_prior`]: no EXIF and the pairs do not pin the focal down.
    DefaultPrior,
}

impl FocalSource {
    pub fn describe(self) -> &'static str {
        match self {
            FocalSource::Given => "given",
            FocalSource::Exif => "EXIF",
            FocalSource::SelfCalibrated => "self-calibrated",
            FocalSource::DefaultPrior => "default prior, 1.2 × the longer side",
        }
    }
}

/// The start focal length of a feature run and the evidence for it. Bundle adjustment refines it.
#[derive(Clone, Debug, serde::Serialize)]
pub struct FocalChoice {
    pub focal: f64,
    pub source: FocalSource,
    /// The EXIF focal of the first image that has one.
    pub exif: Option<f64>,
    /// What the pairs' fundamental matrices say, when enough pairs had one.
    pub self_calibration: Option<FocalCalibration>,
}

/// Pairs whose fundamental matrices the self-calibration uses: those with the most putative matches.
const CALIBRATION_PAIRS: usize = 60;

/// An EXIF focal is kept unless the pairs pin the focal down further than this ratio away from it.
const EXIF_TOLERANCE: f64 = 0.15;

/// The shared focal the matched pairs' fundamental matrices agree on (principal point at the centre); `None`
/// with too few pairs.
pub fn self_calibrate(
    features: &[Features],
    matched: &[PairMatches],
    width: u32,
    height: u32,
    ransac: &RansacParams,
) -> Option<FocalCalibration> {
    let mut order: Vec<&PairMatches> = matched.iter().filter(|(_, _, m)| m.len() >= 30).collect();
    order.sort_by_key(|(_, _, m)| std::cmp::Reverse(m.len()));
    order.truncate(CALIBRATION_PAIRS);
    // A tighter threshold than the pairs' verification: the focal lives in the small epipolar errors.
    let params = RansacParams {
        max_error_px: ransac.max_error_px.min(2.0),
        min_iterations: 100,
        ..ransac.clone()
    };
    let fundamentals: Vec<WeightedFundamental> = order
        .par_iter()
        .filter_map(|(i, j, m)| {
            let (pa, pb) = matched_pixels(&features[*i], &features[*j], m);
            let params = RansacParams {
                seed: params.seed ^ ((*i as u64) << 32 | *j as u64),
                ..params.clone()
            };
            let g = estimate_fundamental(&pa, &pb, &params)?;
            Some(WeightedFundamental {
                fundamental: g.fundamental,
                weight: (g.inliers.len() as f64).sqrt(),
            })
        })
        .collect();
    calibrate_shared_focal(&fundamentals, width, height)
}

/// The start focal: `--focal`, else EXIF (unless the pairs clearly disagree with it), else the
/// self-calibrated focal when the pairs constrain it, else [`default_focal_prior`].
pub fn choose_focal(
    images: &[PathBuf],
    features: &[Features],
    matched: &[PairMatches],
    options: &SfmOptions,
) -> FocalChoice {
    let (width, height) = (features[0].width, features[0].height);
    if let Some(focal) = options.focal {
        return FocalChoice {
            focal,
            source: FocalSource::Given,
            exif: None,
            self_calibration: None,
        };
    }
    let exif = images.iter().find_map(|p| focal_from_exif(p, width, height));
    let calibration = self_calibrate(features, matched, width, height, &options.ransac);
    let pinned = calibration.as_ref().filter(|c| c.constrained).map(|c| c.focal);
    let (focal, source) = match (exif, pinned) {
        (Some(e), Some(c)) if (e / c - 1.0).abs() > EXIF_TOLERANCE => (c, FocalSource::SelfCalibrated),
        (Some(e), _) => (e, FocalSource::Exif),
        (None, Some(c)) => (c, FocalSource::SelfCalibrated),
        (None, None) => (default_focal_prior(width, height), FocalSource::DefaultPrior),
    };
    FocalChoice {
        focal,
        source,
        exif,
        self_calibration: calibration,
    }
}

/// One line on the start focal: its value, its source and what the pairs said.
pub fn describe_focal(choice: &FocalChoice) -> String {
    let mut line = format!("focal: {:.1} px ({})", choice.focal, choice.source.describe());
    if let Some(c) = &choice.self_calibration {
        line.push_str(&format!(
            "; the pairs' fundamental matrices {} {:.1} px ({} of {} pairs agree, cost {:.3} against {:.3} / {:.3} \
             at ×0.8 / ×1.25)",
            if c.constrained { "give" } else { "do not pin it down, best" },
            c.focal,
            c.agreeing_pairs,
            c.pairs,
            c.cost,
            c.cost_below,
            c.cost_above
        ));
    }
    if let (Some(e), FocalSource::SelfCalibrated) = (choice.exif, choice.source) {
        line.push_str(&format!("; EXIF's {e:.1} px disagrees"));
    }
    line
}
