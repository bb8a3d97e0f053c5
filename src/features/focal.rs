//! Focal length prior: from EXIF when the photo has it, else a fixed fraction of the image size.

use std::path::Path;

/// Diagonal of a 36 × 24 mm frame; "35 mm equivalent" focal lengths refer to the same diagonal angle of view.
const FULL_FRAME_DIAGONAL_MM: f64 = 43.266_615_305_567_87;

/// Focal length in pixels that COLMAP assumes when a photo has no EXIF focal length: 1.2 × the larger image
/// side (a field of view of about 45° across it). Later stages (bundle adjustment, global alignment) refine it.
pub fn default_focal_prior(width: u32, height: u32) -> f64 {
    1.2 * width.max(height) as f64
}

fn field_f64(exif: &exif::Exif, tag: exif::Tag) -> Option<f64> {
    let field = exif.get_field(tag, exif::In::PRIMARY)?;
    let value = match &field.value {
        exif::Value::Rational(v) => v.first().map(|r| r.to_f64()),
        exif::Value::SRational(v) => v.first().map(|r| r.to_f64()),
        other => other.get_uint(0).map(|u| u as f64),
    }?;
    (value.is_finite() && value > 0.0).then_some(value)
}

/// Focal length in pixels of the image at `path` as stored (`width` × `height`), from its EXIF data.
///
/// Uses `FocalLengthIn35mmFilm` (converted over the diagonal, the 35 mm-equivalent definition), else
/// `FocalLength` in mm with `FocalPlaneXResolution` / `FocalPlaneResolutionUnit` (rescaled from
/// `PixelXDimension` when the image was resized). Returns `None` when the file has no EXIF, cannot be read,
/// or lacks these tags; use [`default_focal_prior`] then.
pub fn focal_from_exif(path: &Path, width: u32, height: u32) -> Option<f64> {
    if width == 0 || height == 0 {
        return None;
    }
    let file = std::fs::File::open(path).ok()?;
    let exif = exif::Reader::new()
        .read_from_container(&mut std::io::BufReader::new(file))
        .ok()?;
    if let Some(f35) = field_f64(&exif, exif::Tag::FocalLengthIn35mmFilm) {
        let diagonal_px = (width as f64).hypot(height as f64);
        return Some(f35 * diagonal_px / FULL_FRAME_DIAGONAL_MM);
    }
    let focal_mm = field_f64(&exif, exif::Tag::FocalLength)?;
    let resolution = field_f64(&exif, exif::Tag::FocalPlaneXResolution)?;
    let unit_mm = match exif
        .get_field(exif::Tag::FocalPlaneResolutionUnit, exif::In::PRIMARY)
        .and_then(|f| f.value.get_uint(0))
        .unwrap_or(2)
    {
        3 => 10.0, // centimetre
        4 => 1.0,  // millimetre
        5 => 1e-3, // micrometre
        _ => 25.4, // inch (the EXIF default)
    };
    let pixels_per_mm = resolution / unit_mm;
    let sensor_width_px = field_f64(&exif, exif::Tag::PixelXDimension).unwrap_or(width as f64);
    let focal = focal_mm * pixels_per_mm * width as f64 / sensor_width_px;
    (focal.is_finite() && focal > 0.0).then_some(focal)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A JPEG with an EXIF block holding `fields`, built with kamadak-exif's writer.
    fn jpeg_with_exif(path: &Path, fields: &[exif::Field]) {
        let mut jpeg = Vec::new();
        image::DynamicImage::new_rgb8(64, 48)
            .write_to(&mut std::io::Cursor::new(&mut jpeg), image::ImageFormat::Jpeg)
            .unwrap();
        let mut writer = exif::experimental::Writer::new();
        for f in fields {
            writer.push_field(f);
        }
        let mut tiff = std::io::Cursor::new(Vec::new());
        writer.write(&mut tiff, false).unwrap();
        let tiff = tiff.into_inner();
        // SOI, then an APP1 "Exif" segment, then the rest of the JPEG.
        let mut out = vec![0xff, 0xd8, 0xff, 0xe1];
        out.extend_from_slice(&((tiff.len() + 8) as u16).to_be_bytes());
        out.extend_from_slice(b"Exif\0\0");
        out.extend_from_slice(&tiff);
        out.extend_from_slice(&jpeg[2..]);
        std::fs::write(path, out).unwrap();
    }

    fn field(tag: exif::Tag, value: exif::Value) -> exif::Field {
        exif::Field {
            tag,
            ifd_num: exif::In::PRIMARY,
            value,
        }
    }

    #[test]
    fn focal_from_35mm_equivalent_and_from_the_focal_plane() {
        let dir = std::env::temp_dir().join(format!("nvs-focal-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let a = dir.join("f35.jpg");
        jpeg_with_exif(
            &a,
            &[field(
                exif::Tag::FocalLengthIn35mmFilm,
                exif::Value::Short(vec![36]),
            )],
        );
        // 36 mm equivalent on a 3:2 image: the focal length equals the width.
        let f = focal_from_exif(&a, 600, 400).unwrap();
        assert!((f - 600.0).abs() < 1e-6, "{f}");

        let b = dir.join("plane.jpg");
        jpeg_with_exif(
            &b,
            &[
                field(
                    exif::Tag::FocalLength,
                    exif::Value::Rational(vec![exif::Rational { num: 5, denom: 1 }]),
                ),
                field(
                    exif::Tag::FocalPlaneXResolution,
                    exif::Value::Rational(vec![exif::Rational { num: 200, denom: 1 }]),
                ),
                field(exif::Tag::FocalPlaneResolutionUnit, exif::Value::Short(vec![4])),
                field(exif::Tag::PixelXDimension, exif::Value::Long(vec![4000])),
            ],
        );
        // 5 mm × 200 px/mm = 1000 px on the 4000 px sensor image, so 250 px at 1000 px wide.
        let f = focal_from_exif(&b, 1000, 750).unwrap();
        assert!((f - 250.0).abs() < 1e-6, "{f}");

        // No EXIF, missing file, not an image: None.
        let c = dir.join("plain.png");
        image::DynamicImage::new_rgb8(8, 8).save(&c).unwrap();
        assert!(focal_from_exif(&c, 8, 8).is_none());
        assert!(focal_from_exif(&dir.join("missing.jpg"), 8, 8).is_none());
        let d = dir.join("garbage.jpg");
        std::fs::write(&d, b"not a jpeg").unwrap();
        assert!(focal_from_exif(&d, 8, 8).is_none());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn default_prior_is_colmaps() {
        assert_eq!(default_focal_prior(400, 300), 480.0);
        assert_eq!(default_focal_prior(378, 504), 1.2 * 504.0);
    }
}
