//! Image features without learned weights: ORB keypoints and steered BRIEF descriptors ([`orb`], the
//! default), SIFT keypoints and RootSIFT descriptors ([`sift`], for wide baselines), brute-force matching
//! ([`matching`]), affine-simulated SIFT for the widest baselines ([`asift`]), the choice of image pairs to match ([`pairs`]) and the focal-length prior from EXIF
//! ([`focal`]).

pub mod asift;
pub mod focal;
pub mod matching;
pub mod orb;
pub mod pairs;
pub mod sift;

pub use focal::{default_focal_prior, focal_from_exif};
pub use matching::{MatchParams, hamming, match_descriptors, match_features};
pub use orb::{Descriptors, Features, Keypoint, OrbParams, detect_orb};
pub use sift::{SiftParams, detect_sift_features};

/// The detector and descriptor of the feature pipeline, with their settings.
#[derive(Clone, Debug)]
pub enum FeatureParams {
    Orb(OrbParams),
    Sift(SiftParams),
}

/// Keypoints, descriptors and colours of `image` with the chosen detector.
pub fn detect_features(image: &image::DynamicImage, params: &FeatureParams) -> Features {
    match params {
        FeatureParams::Orb(p) => detect_orb(image, p),
        FeatureParams::Sift(p) => detect_sift_features(image, p),
    }
}
pub use pairs::{
    PairStrategy, best_partners, filter_pairs_by_quick_matches, global_descriptors, quick_match_count,
    select_pairs,
};
