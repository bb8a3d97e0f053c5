//! Image features without learned weights: ORB keypoints and steered BRIEF descriptors ([`orb`]), brute-force
//! Hamming matching ([`matching`]), the choice of image pairs to match ([`pairs`]) and the focal-length prior
//! from EXIF ([`focal`]).

pub mod focal;
pub mod matching;
pub mod orb;
pub mod pairs;

pub use focal::{default_focal_prior, focal_from_exif};
pub use matching::{MatchParams, hamming, match_descriptors, match_features};
pub use orb::{Features, Keypoint, OrbParams, detect_orb};
pub use pairs::{
    PairStrategy, filter_pairs_by_quick_matches, global_descriptors, quick_match_count, select_pairs,
};
