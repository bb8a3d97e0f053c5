//! Photos as a viewer shows them: the EXIF orientation of a phone or camera photo applied on load.
//!
//! The camera stage, VGGT and the training of an image folder see every photo upright. Scenes with known
//! cameras keep the frame their camera file was made in (see [`crate::scene`]): COLMAP and nerfstudio
//! read stored pixels, so their models of tagged photos are in the stored frame.

use std::path::Path;

use anyhow::{Context, Result};
use image::metadata::Orientation;
use image::{DynamicImage, ImageDecoder, ImageReader};

/// The stored size and the EXIF orientation of an image file, without decoding its pixels.
pub fn stored_size_and_orientation(path: &Path) -> Result<((u32, u32), Orientation)> {
    let mut decoder = ImageReader::open(path)
        .with_context(|| format!("cannot read image {}", path.display()))?
        .with_guessed_format()
        .with_context(|| format!("cannot read image {}", path.display()))?
        .into_decoder()
        .with_context(|| format!("cannot read image {}", path.display()))?;
    // A broken EXIF block is no reason to refuse the pixels.
    let orientation = decoder.orientation().unwrap_or(Orientation::NoTransforms);
    Ok((decoder.dimensions(), orientation))
}

/// Whether `orientation` turns the image by 90° (its width and height swap).
pub fn swaps_sides(orientation: Orientation) -> bool {
    matches!(
        orientation,
        Orientation::Rotate90
            | Orientation::Rotate270
            | Orientation::Rotate90FlipH
            | Orientation::Rotate270FlipH
    )
}

/// The size of `(width, height)` stored pixels once `orientation` is applied.
pub fn oriented_size((width, height): (u32, u32), orientation: Orientation) -> (u32, u32) {
    if swaps_sides(orientation) {
        (height, width)
    } else {
        (width, height)
    }
}

/// The size of the photo at `path` as shown (EXIF orientation applied).
pub fn photo_size(path: &Path) -> Result<(u32, u32)> {
    let (size, orientation) = stored_size_and_orientation(path)?;
    Ok(oriented_size(size, orientation))
}

/// Decodes `path` and applies `orientation` to it.
pub fn open_with_orientation(path: &Path, orientation: Orientation) -> Result<DynamicImage> {
    let mut image = image::open(path).with_context(|| format!("cannot read image {}", path.display()))?;
    image.apply_orientation(orientation);
    Ok(image)
}

/// Decodes the photo at `path` upright, its EXIF orientation applied.
pub fn open_photo(path: &Path) -> Result<DynamicImage> {
    let reader = ImageReader::open(path)
        .with_context(|| format!("cannot read image {}", path.display()))?
        .with_guessed_format()
        .with_context(|| format!("cannot read image {}", path.display()))?;
    let mut decoder = reader
        .into_decoder()
        .with_context(|| format!("cannot read image {}", path.display()))?;
    let orientation = decoder.orientation().unwrap_or(Orientation::NoTransforms);
    let mut image = DynamicImage::from_decoder(decoder)
        .with_context(|| format!("cannot read image {}", path.display()))?;
    image.apply_orientation(orientation);
    Ok(image)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A JPEG of `image` with an EXIF block holding only the orientation tag `value` (1–8), the APP1
    /// segment written by hand right after the SOI marker as cameras do.
    pub(crate) fn jpeg_with_orientation(image: &image::RgbImage, value: u16) -> Vec<u8> {
        let mut plain = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut plain, 95)
            .encode_image(image)
            .unwrap();
        // TIFF header (little endian), one IFD with one entry: tag 0x0112 SHORT count 1.
        let mut tiff = vec![b'I', b'I', 42, 0, 8, 0, 0, 0, 1, 0];
        tiff.extend_from_slice(&0x0112u16.to_le_bytes());
        tiff.extend_from_slice(&3u16.to_le_bytes());
        tiff.extend_from_slice(&1u32.to_le_bytes());
        tiff.extend_from_slice(&value.to_le_bytes());
        tiff.extend_from_slice(&[0, 0]);
        tiff.extend_from_slice(&0u32.to_le_bytes());
        let mut app1 = b"Exif\0\0".to_vec();
        app1.extend_from_slice(&tiff);
        let mut out = plain[..2].to_vec();
        out.extend_from_slice(&[0xFF, 0xE1]);
        out.extend_from_slice(&((app1.len() + 2) as u16).to_be_bytes());
        out.extend_from_slice(&app1);
        out.extend_from_slice(&plain[2..]);
        out
    }

    /// A 24×16 image whose top-left 8×8 block is red and the rest dark: where the red block lands
    /// shows the turn.
    fn marked() -> image::RgbImage {
        image::RgbImage::from_fn(24, 16, |x, y| {
            if x < 8 && y < 8 {
                image::Rgb([255, 0, 0])
            } else {
                image::Rgb([20, 20, 20])
            }
        })
    }

    #[test]
    fn a_turned_phone_photo_loads_upright() {
        let dir = std::env::temp_dir().join(format!("nvs-photo-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("turned.jpg");
        // Orientation 6: the stored pixels must be turned 90° clockwise to be upright.
        std::fs::write(&path, jpeg_with_orientation(&marked(), 6)).unwrap();
        let (stored, orientation) = stored_size_and_orientation(&path).unwrap();
        assert_eq!(stored, (24, 16));
        assert_eq!(orientation, Orientation::Rotate90);
        assert_eq!(photo_size(&path).unwrap(), (16, 24));
        let upright = open_photo(&path).unwrap().to_rgb8();
        assert_eq!(upright.dimensions(), (16, 24));
        // Turned clockwise, the stored top-left corner is the top-right one.
        let red = |p: &image::Rgb<u8>| p[0] > 150 && p[1] < 100;
        assert!(red(upright.get_pixel(13, 3)), "{:?}", upright.get_pixel(13, 3));
        assert!(!red(upright.get_pixel(3, 3)));
        assert!(!red(upright.get_pixel(3, 20)));
        // Without the tag nothing turns.
        let plain = dir.join("plain.jpg");
        std::fs::write(&plain, jpeg_with_orientation(&marked(), 1)).unwrap();
        assert_eq!(photo_size(&plain).unwrap(), (24, 16));
        assert!(red(open_photo(&plain).unwrap().to_rgb8().get_pixel(3, 3)));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
