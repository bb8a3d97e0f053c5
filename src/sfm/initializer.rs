//! The camera front door of a run or a session: how a set of images gets its cameras (features and
//! global SfM, or VGGT), and the working memory that takes.

use std::path::PathBuf;

use anyhow::Result;

use super::vggt_init::{VGGT_BYTES_PER_IMAGE, VggtSettings};
use super::{Detector, Positioning, Reconstruction, SfmOptions};
use crate::align::AlignMode;

/// How each piece of the capture gets its cameras: the same code as the single run.
#[derive(Clone, Debug)]
pub enum Initializer {
    /// Features and global SfM ([`crate::sfm::estimate_cameras`]), with an optional focal prior.
    Features {
        focal: Option<f64>,
        detector: Detector,
        /// Longest side the features are found at ([`crate::features::DEFAULT_MAX_IMAGE_SIZE`]).
        max_image_size: u32,
        positioning: Positioning,
        /// The global alignment after the feature SfM, kept only when it lowers the median
        /// epipolar error ([`crate::sfm::alignment::align_checked`]).
        align: AlignMode,
    },
    /// VGGT and the global alignment ([`crate::sfm::estimate_cameras_vggt`]).
    Vggt {
        weights: PathBuf,
        settings: VggtSettings,
        /// The global alignment of VGGT's cameras on feature matches.
        align: AlignMode,
    },
}

/// Working memory per feature-pipeline image: the decoded image, its grey pyramid (f32) and keypoints.
const FEATURE_BYTES_PER_PIXEL: u64 = 16;

impl Initializer {
    /// Cameras and points of `images` (all the same size); progress bars and the summary line when
    /// `progress`.
    pub fn estimate(&self, images: &[PathBuf], progress: bool) -> Result<Reconstruction> {
        match self {
            Initializer::Vggt {
                weights,
                settings,
                align,
            } => crate::sfm::estimate_cameras_vggt(images, weights, settings, *align, progress),
            Initializer::Features { align, .. } => {
                let mut reconstruction =
                    crate::sfm::estimate_cameras(images, &self.sfm_options(progress).unwrap_or_default())?;
                if align.is_on() {
                    let bar = super::pipeline::stage_bar(progress, 1, "alignment");
                    let summary = super::alignment::align_checked(&mut reconstruction);
                    bar.inc(1);
                    bar.finish();
                    if progress {
                        crate::errln!("{}", super::alignment::describe(summary.as_ref()));
                    }
                    if let Some(report) = reconstruction.report.as_mut() {
                        report.alignment = summary;
                    }
                }
                Ok(reconstruction)
            }
        }
    }

    /// Whether the global alignment runs after the initial cameras.
    pub fn align(&self) -> AlignMode {
        match self {
            Initializer::Features { align, .. } | Initializer::Vggt { align, .. } => *align,
        }
    }

    /// The same initializer with the alignment set to `align`.
    pub fn with_align(&self, align: AlignMode) -> Initializer {
        let mut init = self.clone();
        match &mut init {
            Initializer::Features { align: a, .. } | Initializer::Vggt { align: a, .. } => *a = align,
        }
        init
    }

    /// The settings of the feature pipeline (`None` for VGGT).
    pub fn sfm_options(&self, progress: bool) -> Option<SfmOptions> {
        match self {
            Initializer::Features {
                focal,
                detector,
                max_image_size,
                positioning,
                ..
            } => {
                let mut options = SfmOptions {
                    focal: *focal,
                    progress,
                    ..SfmOptions::with_method(*detector, *positioning)
                };
                match &mut options.features {
                    crate::features::FeatureParams::Sift(p) => p.max_image_size = *max_image_size,
                    crate::features::FeatureParams::Orb(p) => p.max_image_size = *max_image_size,
                }
                Some(options)
            }
            Initializer::Vggt { .. } => None,
        }
    }

    /// Estimated working memory of one image of `width × height` pixels.
    pub fn bytes_per_image(&self, width: u32, height: u32) -> u64 {
        match self {
            Initializer::Features { .. } => FEATURE_BYTES_PER_PIXEL * width as u64 * height as u64,
            Initializer::Vggt { .. } => VGGT_BYTES_PER_IMAGE,
        }
    }
}
