//! Image and pose metrics.
//!
//! Images are `image::Rgb32FImage` (RGB interleaved f32 in [0, 1]); wrap a render's buffer with
//! `Rgb32FImage::from_raw(width, height, data)`.

pub mod eval;
pub mod geometry;
pub mod image;
pub mod lpips;
pub mod lpips_trunks;
pub mod poses;

pub use self::image::{psnr, ssim};
pub use eval::{EvalReport, ImageScores, LpipsModels, LpipsOptions, evaluate_dirs, evaluate_pairs};
pub use lpips::{Lpips, LpipsNet};
