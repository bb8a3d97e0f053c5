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

/// Longest image side the detectors work at unless asked otherwise: a larger photo is shrunk first and its
/// keypoints scaled back. COLMAP's SIFT bounds its input at 3200 px and doubles nothing by default; nvs's
/// SIFT doubles the first octave, so 1600 px bounds the work at the same size (a 12 MP photo would
/// otherwise be worked on at 48 MP).
pub const DEFAULT_MAX_IMAGE_SIZE: u32 = 1600;

/// `image` shrunk so that its longer side is `max_size` pixels, with the factors `(sx, sy)` from its
/// pixels to the original's; `None` when it is no larger (or `max_size` is 0, no bound).
pub(crate) fn shrunk_for_features(
    image: &image::DynamicImage,
    max_size: u32,
) -> Option<(image::DynamicImage, f32, f32)> {
    let (w, h) = (image.width(), image.height());
    if max_size == 0 || w.max(h) <= max_size {
        return None;
    }
    let s = max_size as f64 / w.max(h) as f64;
    let (sw, sh) = (
        ((w as f64 * s).round() as u32).max(1),
        ((h as f64 * s).round() as u32).max(1),
    );
    // Triangle widens its support with the factor, so the shrink is anti-aliased.
    let small = image.resize_exact(sw, sh, image::imageops::FilterType::Triangle);
    Some((small, w as f32 / sw as f32, h as f32 / sh as f32))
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A large photo is described at the bounded size and its keypoints given in its own pixels: the
    /// same keypoints as on the shrunk copy, scaled by the factor.
    #[test]
    fn large_images_are_described_at_the_bounded_size() {
        let (w, h) = (480u32, 360u32);
        let image = image::DynamicImage::ImageRgb8(image::RgbImage::from_fn(w, h, |x, y| {
            let v = ((x as f32 * 0.11).sin() * (y as f32 * 0.07).cos() * 100.0 + 128.0) as u8;
            let blob = if (x / 40 + y / 40) % 3 == 0 { 60 } else { 0 };
            image::Rgb([v, v.saturating_add(blob), 255 - v])
        }));
        for params in [
            FeatureParams::Sift(SiftParams {
                max_image_size: 240,
                ..SiftParams::default()
            }),
            FeatureParams::Orb(OrbParams {
                max_image_size: 240,
                ..OrbParams::default()
            }),
        ] {
            let bounded = detect_features(&image, &params);
            assert_eq!((bounded.width, bounded.height), (w, h));
            assert!(bounded.len() > 20, "{} keypoints", bounded.len());
            let (small, sx, sy) = shrunk_for_features(&image, 240).unwrap();
            assert_eq!((small.width(), small.height(), sx, sy), (240, 180, 2.0, 2.0));
            let unbounded = match &params {
                FeatureParams::Sift(p) => FeatureParams::Sift(SiftParams {
                    max_image_size: 0,
                    ..p.clone()
                }),
                FeatureParams::Orb(p) => FeatureParams::Orb(OrbParams {
                    max_image_size: 0,
                    ..p.clone()
                }),
            };
            let on_small = detect_features(&small, &unbounded);
            assert_eq!(on_small.len(), bounded.len());
            for (a, b) in bounded.keypoints.iter().zip(&on_small.keypoints) {
                assert!((a.x - 2.0 * b.x).abs() < 1e-4 && (a.y - 2.0 * b.y).abs() < 1e-4);
            }
            assert_eq!(bounded.descriptors, on_small.descriptors);
        }
        assert!(shrunk_for_features(&image, 480).is_none());
        assert!(shrunk_for_features(&image, 0).is_none());
    }
}
