//! Photos as a viewer shows them: the EXIF orientation of a phone or camera photo applied on load.
//!
//! The camera stage, VGGT and the training of an image folder see every photo upright. Scenes with known
//! cameras keep the frame their camera file was made in (see [`crate::scene`]): COLMAP and nerfstudio
//! read stored pixels, so their models of tagged photos are in the stored frame.

use std::path::Path;

use anyhow::{Context, Result};
use image::metadata::Orientation;
use image::{DynamicImage, ImageDecoder, ImageReader};

/// The decoder of an image file, its header read and no pixels decoded.
fn open_decoder(path: &Path) -> Result<impl ImageDecoder> {
    let cannot = || format!("cannot read image {}", path.display());
    ImageReader::open(path)
        .with_context(cannot)?
        .with_guessed_format()
        .with_context(cannot)?
        .into_decoder()
        .with_context(cannot)
}

/// The EXIF orientation `decoder` reports; a broken EXIF block is no reason to refuse the pixels.
fn orientation_of(decoder: &mut impl ImageDecoder) -> Orientation {
    decoder.orientation().unwrap_or(Orientation::NoTransforms)
}

/// The stored size and the EXIF orientation of an image file, without decoding its pixels.
pub fn stored_size_and_orientation(path: &Path) -> Result<((u32, u32), Orientation)> {
    let mut decoder = open_decoder(path)?;
    let orientation = orientation_of(&mut decoder);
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
    decode(path, Some(orientation))
}

/// Decodes the photo at `path` upright, its EXIF orientation applied.
pub fn open_photo(path: &Path) -> Result<DynamicImage> {
    decode(path, None)
}

/// Decodes `path`, turned by `orientation` (its own EXIF orientation when `None`). A photo whose pixels
/// would take more than the memory budget (half of what the system has available) is refused before
/// anything is allocated, with its size.
fn decode(path: &Path, orientation: Option<Orientation>) -> Result<DynamicImage> {
    let mut decoder = open_decoder(path)?;
    let (w, h) = decoder.dimensions();
    let bytes = decoder.total_bytes();
    let budget = super::memory_budget();
    anyhow::ensure!(
        bytes <= budget,
        "{} is {w}×{h} ({:.0} MP): decoding it needs {:.1} GiB, more than the {:.1} GiB nvs may use (half of \
         what the process can still take: the memory available, `ulimit -v`, the cgroup's limit); shrink the \
         photo first",
        path.display(),
        w as f64 * h as f64 / 1e6,
        bytes as f64 / (1u64 << 30) as f64,
        budget as f64 / (1u64 << 30) as f64
    );
    let orientation = orientation.unwrap_or_else(|| orientation_of(&mut decoder));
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

    /// A PNG header declaring a 200000×200000 16-bit RGBA image (320 GB of pixels) over almost no data:
    /// refused from its header with its size, before anything is allocated.
    #[test]
    fn a_photo_too_large_for_memory_is_refused_from_its_header() {
        let dir = std::env::temp_dir().join(format!("nvs-photo-huge-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("huge.png");
        let chunk = |kind: &[u8], data: &[u8]| {
            let mut crc = flate2::Crc::new();
            crc.update(kind);
            crc.update(data);
            let mut out = (data.len() as u32).to_be_bytes().to_vec();
            out.extend_from_slice(kind);
            out.extend_from_slice(data);
            out.extend_from_slice(&crc.sum().to_be_bytes());
            out
        };
        let mut ihdr = 200_000u32.to_be_bytes().to_vec();
        ihdr.extend_from_slice(&200_000u32.to_be_bytes());
        ihdr.extend_from_slice(&[16, 6, 0, 0, 0]);
        let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
        png.extend(chunk(b"IHDR", &ihdr));
        // The first row's filter byte and a few zeros, compressed: a decoder stops reading at the first
        // IDAT, so this is all it sees before it knows the size.
        let mut idat = Vec::new();
        std::io::Write::write_all(
            &mut flate2::write::ZlibEncoder::new(&mut idat, flate2::Compression::fast()),
            &[0u8; 64],
        )
        .unwrap();
        png.extend(chunk(b"IDAT", &idat));
        png.extend(chunk(b"IEND", &[]));
        std::fs::write(&path, png).unwrap();
        let err = format!("{:#}", open_photo(&path).unwrap_err());
        assert!(
            err.contains("huge.png is 200000×200000") && err.contains("shrink the photo"),
            "{err}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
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
