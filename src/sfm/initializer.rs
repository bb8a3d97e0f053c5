//! The camera front door of a run or a session: how a set of images gets its cameras (features and
//! global SfM, or VGGT), and the working memory that takes.

use std::path::PathBuf;

use anyhow::Result;

use super::vggt_init::{VGGT_BYTES_PER_IMAGE, VggtSettings};
use super::{Detector, Positioning, Reconstruction, SfmOptions};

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
    },
    /// VGGT and the global alignment ([`crate::sfm::estimate_cameras_vggt`]).
    Vggt {
        weights: PathBuf,
        settings: VggtSettings,
    },
}

/// Working memory per feature-pipeline image: the decoded image, its grey pyramid (f32) and keypoints.
const FEATURE_BYTES_PER_PIXEL: u64 = 16;

impl Initializer {
    /// Cameras and points of `images` (all the same size); progress bars and the summary line when
    /// `progress`.
    pub fn estimate(&self, images: &[PathBuf], progress: bool) -> Result<Reconstruction> {
        match self {
            Initializer::Vggt { weights, settings } => {
                crate::sfm::estimate_cameras_vggt(images, weights, settings, progress)
            }
            Initializer::Features { .. } => {
                crate::sfm::estimate_cameras(images, &self.sfm_options(progress).unwrap_or_default())
            }
        }
    }

    /// The settings of the feature pipeline (`None` for VGGT).
    pub fn sfm_options(&self, progress: bool) -> Option<SfmOptions> {
        match self {
            Initializer::Features {
                focal,
                detector,
                max_image_size,
                positioning,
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
