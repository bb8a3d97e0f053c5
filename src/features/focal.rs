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
    let exif = exif::Reader::new().read_from_container(&mut std::io::BufReader::new(file)).ok()?;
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
        3 => 10.0,   // centimetre
        4 => 1.0,    // millimetre
        5 => 1e-3,   // micrometre
        _ => 25.4,   // inch (the EXIF default)
    };
    let pixels_per_mm = resolution / unit_mm;
    let sensor_width_px = field_f64(&exif, exif::Tag::PixelXDimension).unwrap_or(width as f64);
    let focal = focal_mm * pixels_per_mm * width as f64 / sensor_width_px;
    (focal.is_finite() && focal > 0.0).then_some(focal)
}
