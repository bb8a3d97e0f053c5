//! Ordering a capture and splitting it into overlapping sessions.

use std::ops::Range;
use std::path::{Path, PathBuf};

use anyhow::{Result, ensure};

/// The EXIF capture time of an image as a sortable `(YYYYMMDDhhmmss, sub-second digits as a fraction)`,
/// from `DateTimeOriginal` (and `SubSecTimeOriginal` when present). `None` without EXIF or the tag.
pub fn exif_capture_time(path: &Path) -> Option<(u64, f64)> {
    let file = std::fs::File::open(path).ok()?;
    let exif = exif::Reader::new()
        .read_from_container(&mut std::io::BufReader::new(file))
        .ok()?;
    let field = exif.get_field(exif::Tag::DateTimeOriginal, exif::In::PRIMARY)?;
    let exif::Value::Ascii(ref parts) = field.value else {
        return None;
    };
    let time = exif::DateTime::from_ascii(parts.first()?).ok()?;
    let stamp = ((((time.year as u64 * 100 + time.month as u64) * 100 + time.day as u64) * 100
        + time.hour as u64)
        * 100
        + time.minute as u64)
        * 100
        + time.second as u64;
    let sub_second = exif
        .get_field(exif::Tag::SubSecTimeOriginal, exif::In::PRIMARY)
        .and_then(|f| match &f.value {
            exif::Value::Ascii(p) => p
                .first()
                .and_then(|b| std::str::from_utf8(b).ok())
                .map(|s| s.trim().to_string()),
            _ => None,
        })
        .filter(|s| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit()))
        .and_then(|s| format!("0.{s}").parse::<f64>().ok())
        .unwrap_or(0.0);
    Some((stamp, sub_second))
}

/// The images in capture order: by EXIF `DateTimeOriginal` (ties by file name) when every image has it,
/// else by file name. Mixed sets fall back to names, since a partial time order cannot place the images
/// without one. Returns the order and whether EXIF time was used.
pub fn order_images(images: &[PathBuf]) -> (Vec<PathBuf>, bool) {
    let name = |p: &PathBuf| p.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    let times: Vec<Option<(u64, f64)>> = images.iter().map(|p| exif_capture_time(p)).collect();
    let mut order: Vec<usize> = (0..images.len()).collect();
    let by_time = !images.is_empty() && times.iter().all(|t| t.is_some());
    if by_time {
        order.sort_by(|&a, &b| {
            let (ta, tb) = (times[a].unwrap(), times[b].unwrap());
            ta.0.cmp(&tb.0)
                .then(ta.1.total_cmp(&tb.1))
                .then_with(|| name(&images[a]).cmp(&name(&images[b])))
        });
    } else {
        order.sort_by(|&a, &b| {
            name(&images[a])
                .cmp(&name(&images[b]))
                .then_with(|| images[a].cmp(&images[b]))
        });
    }
    (order.into_iter().map(|i| images[i].clone()).collect(), by_time)
}

/// Splits `n` ordered images into sessions of `size` consecutive images, each sharing `overlap` images with
/// the previous one. The last session is moved back to end at the last image (so it has `size` images and
/// shares at least `overlap` with the previous). `n ≤ size` gives one session. The overlap must be at least
/// 3 (a Sim(3) needs three non-collinear shared centres in general) and below `size`.
pub fn split_sessions(n: usize, size: usize, overlap: usize) -> Result<Vec<Range<usize>>> {
    ensure!(
        overlap >= 3,
        "--session-overlap {overlap} is too small: joining sessions needs at least 3 shared images"
    );
    ensure!(
        size > overlap,
        "--session-size {size} must be larger than --session-overlap {overlap}"
    );
    ensure!(n > 0, "no images to split into sessions");
    if n <= size {
        return Ok(std::iter::once(0..n).collect());
    }
    let step = size - overlap;
    let mut sessions = Vec::new();
    let mut start = 0;
    loop {
        if start + size >= n {
            sessions.push(n - size..n);
            break;
        }
        sessions.push(start..start + size);
        start += step;
    }
    Ok(sessions)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sessions_cover_every_image_with_the_overlap() {
        let s = split_sessions(100, 30, 10).unwrap();
        assert_eq!(s, vec![0..30, 20..50, 40..70, 60..90, 70..100]);
        for n in [31, 45, 57, 100, 1000] {
            let s = split_sessions(n, 12, 4).unwrap();
            assert_eq!(s[0].start, 0);
            assert_eq!(s.last().unwrap().end, n);
            for w in s.windows(2) {
                assert!(w[0].end - w[1].start >= 4 && w[1].start > w[0].start);
            }
            assert!(s.iter().all(|r| r.len() == 12));
        }
        assert_eq!(split_sessions(5, 30, 10).unwrap(), vec![0..5]);
        assert!(split_sessions(100, 10, 10).is_err());
        assert!(split_sessions(100, 10, 2).is_err());
        assert!(split_sessions(0, 10, 3).is_err());
    }

    /// A JPEG with `DateTimeOriginal` (and optionally sub-seconds), written with kamadak-exif's writer.
    fn jpeg_with_time(path: &Path, time: Option<&str>, sub: Option<&str>) {
        let mut jpeg = Vec::new();
        image::DynamicImage::new_rgb8(16, 16)
            .write_to(&mut std::io::Cursor::new(&mut jpeg), image::ImageFormat::Jpeg)
            .unwrap();
        let Some(time) = time else {
            std::fs::write(path, jpeg).unwrap();
            return;
        };
        let fields: Vec<exif::Field> = [
            Some((exif::Tag::DateTimeOriginal, time)),
            sub.map(|s| (exif::Tag::SubSecTimeOriginal, s)),
        ]
        .into_iter()
        .flatten()
        .map(|(tag, v)| exif::Field {
            tag,
            ifd_num: exif::In::PRIMARY,
            value: exif::Value::Ascii(vec![v.as_bytes().to_vec()]),
        })
        .collect();
        let mut writer = exif::experimental::Writer::new();
        for f in &fields {
            writer.push_field(f);
        }
        let mut block = std::io::Cursor::new(Vec::new());
        writer.write(&mut block, false).unwrap();
        let block = block.into_inner();
        // Insert an APP1 "Exif" segment right after the SOI marker.
        let mut out = vec![0xFF, 0xD8, 0xFF, 0xE1];
        out.extend_from_slice(&((block.len() + 8) as u16).to_be_bytes());
        out.extend_from_slice(b"Exif\0\0");
        out.extend_from_slice(&block);
        out.extend_from_slice(&jpeg[2..]);
        std::fs::write(path, out).unwrap();
    }

    #[test]
    fn images_are_ordered_by_exif_time_when_all_have_it() {
        let dir = std::env::temp_dir().join(format!("nvs-sessions-order-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let files = ["a.jpg", "b.jpg", "c.jpg"].map(|n| dir.join(n));
        jpeg_with_time(&files[0], Some("2024:05:01 10:00:02"), None);
        jpeg_with_time(&files[1], Some("2024:05:01 10:00:01"), Some("50"));
        jpeg_with_time(&files[2], Some("2024:05:01 10:00:01"), Some("20"));
        assert_eq!(exif_capture_time(&files[0]), Some((20240501100002, 0.0)));
        let (order, by_time) = order_images(&files);
        assert!(by_time);
        assert_eq!(order, vec![files[2].clone(), files[1].clone(), files[0].clone()]);
        // One image without a time: name order.
        jpeg_with_time(&files[1], None, None);
        let (order, by_time) = order_images(&[files[2].clone(), files[0].clone(), files[1].clone()]);
        assert!(!by_time);
        assert_eq!(order, files.to_vec());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
