//! `RUN/test_renders/preview.png`: the contact sheet of a run's saved test renders beside their
//! ground truth, each labelled with the view's name and the PSNR of the saved render.

use std::path::Path;

use anyhow::{Context, Result, ensure};

use crate::render::preview;
use crate::scene::View;

/// The contact sheet of up to `max_views` of `views` (evenly spread, first included): each view's saved
/// render `renders_dir/render_name(view)` beside its image composited on `background`, labelled with
/// the view's name and the PSNR of the saved (8-bit) render. Written to `path` atomically.
pub fn write_test_sheet(
    path: &Path,
    views: &[View],
    renders_dir: &Path,
    render_name: impl Fn(&View) -> String,
    background: [f32; 3],
    max_views: usize,
    max_cell: u32,
) -> Result<()> {
    ensure!(!views.is_empty(), "{}: no test views to show", path.display());
    let mut images = Vec::new();
    for index in preview::spread_indices(views.len(), max_views.max(1)) {
        let view = &views[index];
        let render_path = renders_dir.join(render_name(view));
        let render = image::open(&render_path)
            .with_context(|| {
                format!(
                    "cannot read the render {} of view {}",
                    render_path.display(),
                    view.name
                )
            })?
            .to_rgb32f();
        let ground_truth = view.load_rgb(background)?;
        ensure!(
            render.dimensions() == ground_truth.dimensions(),
            "{}: the render is {}×{} but view {} is {}×{}",
            render_path.display(),
            render.width(),
            render.height(),
            view.name,
            ground_truth.width(),
            ground_truth.height()
        );
        let label = format!(
            "{} {:.2} dB",
            view.name,
            crate::metrics::image::psnr(&render, &ground_truth)
        );
        images.push((label, preview::to_rgb8(&ground_truth), preview::to_rgb8(&render)));
    }
    let entries: Vec<preview::SheetEntry> = images
        .iter()
        .map(|(name, ground_truth, render)| preview::SheetEntry {
            name,
            ground_truth,
            render,
        })
        .collect();
    preview::write_contact_sheet(path, &entries, max_cell)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::preview::tests::{gradient, temp_dir};
    use crate::render::preview::{SheetEntry, SheetLayout};

    #[test]
    fn test_sheet_reads_saved_renders_and_scene_images() {
        let dir = temp_dir("test-sheet");
        std::fs::create_dir_all(dir.join("renders")).unwrap();
        let camera = crate::render::reference::test_camera(24, 16, 1);
        let mut views = Vec::new();
        for i in 0..3u8 {
            let image_path = dir.join(format!("img{i}.png"));
            gradient(24, 16, i).save(&image_path).unwrap();
            // Render = the image with one channel off by 10 levels: PSNR 20·log10(255/10) − 10·log10(1/3).
            let mut render = gradient(24, 16, i);
            render
                .pixels_mut()
                .for_each(|p| p[2] = p[2].saturating_add(10).max(10));
            render
                .save(dir.join("renders").join(format!("img{i}.png")))
                .unwrap();
            views.push(View {
                name: format!("img{i}.png"),
                image_path,
                camera,
                split: crate::scene::Split::Test,
                distortion: None,
                orientation: image::metadata::Orientation::NoTransforms,
                mask_path: None,
            });
        }
        let path = dir.join("preview.png");
        write_test_sheet(
            &path,
            &views,
            &dir.join("renders"),
            |v| v.name.clone(),
            [0.0; 3],
            2,
            64,
        )
        .unwrap();
        let sheet = image::open(&path).unwrap().to_rgb8();
        // Two of the three views (0 and 1), laid out as for 24×16 cells.
        let gt = gradient(24, 16, 0);
        let entries = [SheetEntry {
            name: "x",
            ground_truth: &gt,
            render: &gt,
        }; 2];
        let layout = SheetLayout::for_entries(&entries, 64).unwrap();
        assert_eq!(sheet.dimensions(), layout.size());
        let (ox, oy) = layout.image_origin(1, 0);
        assert_eq!(
            sheet.get_pixel(ox + 5, oy + 3),
            gradient(24, 16, 1).get_pixel(5, 3)
        );
        let (rx, ry) = layout.image_origin(1, 1);
        assert_eq!(
            sheet.get_pixel(rx + 5, ry + 3)[2],
            gradient(24, 16, 1).get_pixel(5, 3)[2].saturating_add(10).max(10)
        );
        // A missing render is named.
        std::fs::remove_file(dir.join("renders/img0.png")).unwrap();
        let err = write_test_sheet(
            &path,
            &views,
            &dir.join("renders"),
            |v| v.name.clone(),
            [0.0; 3],
            2,
            64,
        )
        .unwrap_err();
        assert!(format!("{err:#}").contains("img0.png"), "{err:#}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
