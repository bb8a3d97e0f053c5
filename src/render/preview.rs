//! Previews a person looks at instead of reading numbers: a PNG contact sheet of renders beside their
//! ground truth (one row per view, `[ground truth | render]`, a label above), and an animated GIF of
//! frames the caller rendered (an orbit). Both are written atomically.
//!
//! Names are drawn with a built-in 5×7 pixel font (digits, capitals and `. _ - : / ( ) + = %`; lower case
//! is drawn as upper case, anything else as `?`), so no font file is needed.

use std::path::Path;

use anyhow::{Context, Result, ensure};
use image::{Rgb, RgbImage};

/// Sheet background and text colours.
const BACKGROUND: Rgb<u8> = Rgb([28, 28, 28]);
const TEXT: Rgb<u8> = Rgb([235, 235, 235]);
const GLYPH_WIDTH: u32 = 5;
const GLYPH_HEIGHT: u32 = 7;
/// Horizontal advance per character, in font pixels.
const ADVANCE: u32 = GLYPH_WIDTH + 1;

/// One view of the sheet: its name, ground truth and render (same size).
#[derive(Clone, Copy, Debug)]
pub struct SheetEntry<'a> {
    pub name: &'a str,
    pub ground_truth: &'a RgbImage,
    pub render: &'a RgbImage,
}

/// Where everything goes on a contact sheet.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SheetLayout {
    pub rows: u32,
    /// Gap around and between cells, in pixels.
    pub pad: u32,
    /// Font pixel size (1 for small cells, 2 from 200 px cells up).
    pub text_scale: u32,
    /// Height of a text line (the column headers and each row's name).
    pub label_height: u32,
    /// The size of every image cell: the largest (scaled) image.
    pub cell_width: u32,
    pub cell_height: u32,
}

impl SheetLayout {
    /// The layout of `entries` with each image shrunk (keeping its aspect ratio) so that its longer side
    /// is at most `max_cell` pixels.
    pub fn for_entries(entries: &[SheetEntry], max_cell: u32) -> Result<SheetLayout> {
        ensure!(!entries.is_empty(), "a contact sheet needs at least one view");
        ensure!(
            max_cell > 0,
            "the contact sheet's cell size must be at least 1 pixel"
        );
        let (mut cell_width, mut cell_height) = (1, 1);
        for entry in entries {
            let (w, h) = entry.ground_truth.dimensions();
            ensure!(
                entry.render.dimensions() == (w, h),
                "view {}: the render is {}×{} but its ground truth is {w}×{h}",
                entry.name,
                entry.render.width(),
                entry.render.height()
            );
            ensure!(w > 0 && h > 0, "view {}: the image is empty", entry.name);
            let (sw, sh) = scaled_size(w, h, max_cell);
            cell_width = cell_width.max(sw);
            cell_height = cell_height.max(sh);
        }
        let text_scale = if cell_width >= 200 { 2 } else { 1 };
        let rows = u32::try_from(entries.len()).context("too many views for one contact sheet")?;
        Ok(SheetLayout {
            rows,
            pad: 4,
            text_scale,
            label_height: (GLYPH_HEIGHT + 4) * text_scale,
            cell_width,
            cell_height,
        })
    }

    /// Width and height of the sheet.
    pub fn size(&self) -> (u32, u32) {
        (
            3 * self.pad + 2 * self.cell_width,
            self.pad + self.label_height + self.rows * self.row_height(),
        )
    }

    fn row_height(&self) -> u32 {
        self.label_height + self.cell_height + self.pad
    }

    /// Top-left corner of the image of `row` in `column` (0: ground truth, 1: render).
    pub fn image_origin(&self, row: u32, column: u32) -> (u32, u32) {
        let (x, y) = self.label_origin(row);
        (x + column * (self.cell_width + self.pad), y + self.label_height)
    }

    /// Top-left corner of the name line of `row`.
    pub fn label_origin(&self, row: u32) -> (u32, u32) {
        (self.pad, self.pad + self.label_height + row * self.row_height())
    }

    /// Characters that fit on one line across both cells.
    pub fn label_chars(&self) -> usize {
        ((2 * self.cell_width + self.pad) / (ADVANCE * self.text_scale)) as usize
    }
}

fn scaled_size(w: u32, h: u32, max_side: u32) -> (u32, u32) {
    let longer = w.max(h);
    if longer <= max_side {
        return (w, h);
    }
    let s = f64::from(max_side) / f64::from(longer);
    (
        ((f64::from(w) * s).round() as u32).max(1),
        ((f64::from(h) * s).round() as u32).max(1),
    )
}

fn fit(image: &RgbImage, max_side: u32) -> RgbImage {
    let (w, h) = scaled_size(image.width(), image.height(), max_side);
    if (w, h) == image.dimensions() {
        image.clone()
    } else {
        image::imageops::resize(image, w, h, image::imageops::FilterType::Triangle)
    }
}

/// The contact sheet of `entries`, cells at most `max_cell` pixels on their longer side.
pub fn contact_sheet(entries: &[SheetEntry], max_cell: u32) -> Result<RgbImage> {
    let layout = SheetLayout::for_entries(entries, max_cell)?;
    let (width, height) = layout.size();
    let mut sheet = RgbImage::from_pixel(width, height, BACKGROUND);
    let header_y = layout.pad + layout.text_scale * 2;
    draw_text(
        &mut sheet,
        "GROUND TRUTH",
        layout.pad,
        header_y,
        layout.text_scale,
    );
    draw_text(
        &mut sheet,
        "RENDER",
        layout.image_origin(0, 1).0,
        header_y,
        layout.text_scale,
    );
    for (row, entry) in (0u32..).zip(entries) {
        let (lx, ly) = layout.label_origin(row);
        let name: String = entry.name.chars().take(layout.label_chars()).collect();
        draw_text(
            &mut sheet,
            &name,
            lx,
            ly + layout.text_scale * 2,
            layout.text_scale,
        );
        for (column, image) in [entry.ground_truth, entry.render].into_iter().enumerate() {
            let (x, y) = layout.image_origin(row, column as u32);
            image::imageops::replace(&mut sheet, &fit(image, max_cell), i64::from(x), i64::from(y));
        }
    }
    Ok(sheet)
}

/// Writes the contact sheet of `entries` to `path` (PNG) atomically.
pub fn write_contact_sheet(path: &Path, entries: &[SheetEntry], max_cell: u32) -> Result<()> {
    let sheet = contact_sheet(entries, max_cell).with_context(|| format!("making {}", path.display()))?;
    crate::io::atomic::save_image(path, &image::DynamicImage::ImageRgb8(sheet))
}

/// Up to `count` indices of `0..len`, evenly spread and including the first (the views a sheet shows).
pub fn spread_indices(len: usize, count: usize) -> Vec<usize> {
    let take = count.min(len);
    (0..take).map(|k| k * len / take).collect()
}

/// An RGB f32 image in [0, 1] (clamped) as 8-bit.
pub fn to_rgb8(image: &image::Rgb32FImage) -> RgbImage {
    let raw = image
        .as_raw()
        .iter()
        .map(|&v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
        .collect();
    RgbImage::from_raw(image.width(), image.height(), raw).expect("same size")
}

/// Writes `frames` (all the same size) as a looping animated GIF, `frame_ms` milliseconds each, to
/// `path` atomically. Colours are quantised per frame to the GIF's 256-colour palette.
pub fn write_gif(path: &Path, frames: &[RgbImage], frame_ms: u32) -> Result<()> {
    use image::codecs::gif::{GifEncoder, Repeat};
    ensure!(
        !frames.is_empty(),
        "{}: an animation needs at least one frame",
        path.display()
    );
    let size = frames[0].dimensions();
    ensure!(
        size.0 > 0 && size.1 > 0,
        "{}: the frames are empty",
        path.display()
    );
    ensure!(
        size.0 <= u32::from(u16::MAX) && size.1 <= u32::from(u16::MAX),
        "{}: frames of {}×{} exceed the GIF limit of 65535 pixels a side",
        path.display(),
        size.0,
        size.1
    );
    if let Some((i, f)) = frames.iter().enumerate().find(|(_, f)| f.dimensions() != size) {
        anyhow::bail!(
            "{}: frame {i} is {}×{}, frame 0 is {}×{}",
            path.display(),
            f.width(),
            f.height(),
            size.0,
            size.1
        );
    }
    let delay = image::Delay::from_numer_denom_ms(frame_ms.max(10), 1);
    let mut bytes = Vec::new();
    {
        // Speed 10 of 1..=30: NeuQuant's quality is ample for a preview at a fraction of the time of 1.
        let mut encoder = GifEncoder::new_with_speed(&mut bytes, 10);
        encoder
            .set_repeat(Repeat::Infinite)
            .with_context(|| format!("encoding {}", path.display()))?;
        encoder
            .encode_frames(frames.iter().map(|f| {
                image::Frame::from_parts(image::DynamicImage::ImageRgb8(f.clone()).to_rgba8(), 0, 0, delay)
            }))
            .with_context(|| format!("encoding {}", path.display()))?;
    }
    crate::io::atomic::write_bytes(path, &bytes)
}

/// Draws `text` with its top-left corner at `(x, y)`, `scale` sheet pixels per font pixel, clipped to
/// the image.
fn draw_text(image: &mut RgbImage, text: &str, x: u32, y: u32, scale: u32) {
    for (i, c) in (0u32..).zip(text.chars()) {
        let rows = glyph(c);
        let gx = x + i * ADVANCE * scale;
        for (ry, bits) in (0u32..).zip(rows) {
            for rx in 0..GLYPH_WIDTH {
                if bits & (1 << (GLYPH_WIDTH - 1 - rx)) == 0 {
                    continue;
                }
                for dy in 0..scale {
                    for dx in 0..scale {
                        let (px, py) = (gx + rx * scale + dx, y + ry * scale + dy);
                        if px < image.width() && py < image.height() {
                            image.put_pixel(px, py, TEXT);
                        }
                    }
                }
            }
        }
    }
}

/// Rows (top to bottom, bit 4 leftmost) of a character of the 5×7 font (HD44780 shapes).
fn glyph(c: char) -> [u8; 7] {
    match c.to_ascii_uppercase() {
        ' ' => [0; 7],
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        'A' => [0x0E, 0x11, 0x11, 0x11, 0x1F, 0x11, 0x11],
        'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
        'D' => [0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C],
        'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
        'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
        'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'J' => [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C],
        'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
        'N' => [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11],
        'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
        'Q' => [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'U' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'V' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'W' => [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
        'Y' => [0x11, 0x11, 0x11, 0x0A, 0x04, 0x04, 0x04],
        'Z' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F],
        '.' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x0C, 0x0C],
        '_' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x1F],
        '-' => [0x00, 0x00, 0x00, 0x1F, 0x00, 0x00, 0x00],
        ':' => [0x00, 0x0C, 0x0C, 0x00, 0x0C, 0x0C, 0x00],
        '/' => [0x00, 0x01, 0x02, 0x04, 0x08, 0x10, 0x00],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
        '+' => [0x00, 0x04, 0x04, 0x1F, 0x04, 0x04, 0x00],
        '=' => [0x00, 0x00, 0x1F, 0x00, 0x1F, 0x00, 0x00],
        '%' => [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03],
        _ => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x00, 0x04],
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn gradient(w: u32, h: u32, seed: u8) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| {
            Rgb([(x * 7) as u8 ^ seed, (y * 5) as u8, seed.wrapping_mul(3)])
        })
    }

    pub(crate) fn temp_dir(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("nvs-preview-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    #[test]
    fn sheet_places_ground_truth_and_render_side_by_side() {
        let (gt0, r0) = (gradient(40, 30, 1), gradient(40, 30, 2));
        let (gt1, r1) = (gradient(40, 30, 3), gradient(40, 30, 4));
        let entries = [
            SheetEntry {
                name: "r_0.png",
                ground_truth: &gt0,
                render: &r0,
            },
            SheetEntry {
                name: "r_8.png",
                ground_truth: &gt1,
                render: &r1,
            },
        ];
        let layout = SheetLayout::for_entries(&entries, 64).unwrap();
        assert_eq!(
            (layout.cell_width, layout.cell_height, layout.text_scale),
            (40, 30, 1)
        );
        // pad 4, labels 11 px: width 3·4 + 2·40, height 4 + 11 + 2·(11 + 30 + 4).
        assert_eq!(layout.size(), (92, 105));
        let sheet = contact_sheet(&entries, 64).unwrap();
        assert_eq!(sheet.dimensions(), layout.size());
        for (row, (gt, render)) in [(&gt0, &r0), (&gt1, &r1)].into_iter().enumerate() {
            for (column, image) in [gt, render].into_iter().enumerate() {
                let (ox, oy) = layout.image_origin(row as u32, column as u32);
                assert_eq!((ox, oy), (4 + column as u32 * 44, 4 + 11 + row as u32 * 45 + 11));
                for (x, y) in [(0, 0), (39, 0), (0, 29), (39, 29), (17, 11)] {
                    assert_eq!(
                        sheet.get_pixel(ox + x, oy + y),
                        image.get_pixel(x, y),
                        "row {row} col {column}"
                    );
                }
            }
        }
        // The names are drawn in the label lines: text pixels there, none in the gap between cells.
        let (lx, ly) = layout.label_origin(1);
        let label_pixels = (lx..lx + 60).flat_map(|x| (ly..ly + 11).map(move |y| (x, y)));
        assert!(
            label_pixels
                .filter(|&(x, y)| *sheet.get_pixel(x, y) == TEXT)
                .count()
                > 20
        );
        for row in 0..2 {
            let (_, oy) = layout.image_origin(row, 0);
            assert!((oy..oy + 30).all(|y| (44..48).all(|x| *sheet.get_pixel(x, y) == BACKGROUND)));
        }
    }

    #[test]
    fn sheet_shrinks_large_images_and_rejects_mismatched_sizes() {
        let (gt, render) = (gradient(400, 200, 5), gradient(400, 200, 6));
        let entries = [SheetEntry {
            name: "big",
            ground_truth: &gt,
            render: &render,
        }];
        let layout = SheetLayout::for_entries(&entries, 256).unwrap();
        assert_eq!(
            (layout.cell_width, layout.cell_height, layout.text_scale),
            (256, 128, 2)
        );
        assert_eq!(contact_sheet(&entries, 256).unwrap().dimensions(), layout.size());
        let small = gradient(399, 200, 6);
        let bad = [SheetEntry {
            name: "odd",
            ground_truth: &gt,
            render: &small,
        }];
        let err = contact_sheet(&bad, 256).unwrap_err().to_string();
        assert!(err.contains("odd") && err.contains("399×200"), "{err}");
        assert!(contact_sheet(&[], 256).is_err());
    }

    #[test]
    fn sheet_is_written_as_png() {
        let dir = temp_dir("sheet");
        let (gt, render) = (gradient(24, 16, 7), gradient(24, 16, 8));
        let path = dir.join("preview.png");
        write_contact_sheet(
            &path,
            &[SheetEntry {
                name: "a",
                ground_truth: &gt,
                render: &render,
            }],
            64,
        )
        .unwrap();
        let back = image::open(&path).unwrap().to_rgb8();
        assert_eq!(
            back,
            contact_sheet(
                &[SheetEntry {
                    name: "a",
                    ground_truth: &gt,
                    render: &render
                }],
                64
            )
            .unwrap()
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn gif_decodes_with_every_frame() {
        use image::AnimationDecoder;
        let dir = temp_dir("gif");
        let path = dir.join("orbit.gif");
        let frames: Vec<RgbImage> = (0..7)
            .map(|i| RgbImage::from_pixel(20, 12, Rgb([i * 30, 255 - i * 30, 128])))
            .collect();
        write_gif(&path, &frames, 50).unwrap();
        let file = std::io::BufReader::new(std::fs::File::open(&path).unwrap());
        let decoded = image::codecs::gif::GifDecoder::new(file)
            .unwrap()
            .into_frames()
            .collect_frames()
            .unwrap();
        assert_eq!(decoded.len(), 7);
        for (frame, want) in decoded.iter().zip(&frames) {
            assert_eq!(frame.buffer().dimensions(), (20, 12));
            assert_eq!(frame.delay().numer_denom_ms(), (50, 1));
            // Flat colours survive the palette within a few levels.
            let got = frame.buffer().get_pixel(10, 6);
            for c in 0..3 {
                assert!(
                    (i32::from(got[c]) - i32::from(want.get_pixel(10, 6)[c])).abs() <= 8,
                    "{got:?} vs {want:?}"
                );
            }
        }
        let odd = vec![frames[0].clone(), RgbImage::new(21, 12)];
        assert!(
            write_gif(&dir.join("bad.gif"), &odd, 50)
                .unwrap_err()
                .to_string()
                .contains("frame 1")
        );
        assert!(!dir.join("bad.gif").exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn spread_indices_cover_the_range() {
        assert_eq!(spread_indices(25, 8), vec![0, 3, 6, 9, 12, 15, 18, 21]);
        assert_eq!(spread_indices(3, 8), vec![0, 1, 2]);
        assert!(spread_indices(0, 8).is_empty());
    }
}
