//! Writing a [`Reconstruction`]: poses.json, a coloured sparse PLY, a COLMAP text model, and the layout other
//! trainers start from (`images/` and a binary `sparse/0/`, as COLMAP's own output folder).

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result};
use nalgebra::{Rotation3, UnitQuaternion};
use rayon::prelude::*;

use super::Reconstruction;
use crate::scene::colmap::{ColmapCamera, ColmapImage, ColmapModel, ColmapPoint};
use crate::scene::poses_json::{PoseEntry, write_poses_json};

/// poses.json entries of the registered images, with `files[i]` as each image's `file`; the shared radial
/// distortion, when not zero, as `"distortion": {"model": "SIMPLE_RADIAL", "k1": …}`.
pub fn pose_entries(reconstruction: &Reconstruction, files: &[String]) -> Vec<PoseEntry> {
    (0..reconstruction.poses.len())
        .filter_map(|i| {
            let pose = reconstruction.poses[i]?;
            let mut entry = PoseEntry::from_camera(files[i].clone(), &reconstruction.camera(i)?);
            // Full f64 precision rather than the f32 of `Camera`.
            let [f, cx, cy] = reconstruction.intrinsics;
            (entry.fx, entry.fy, entry.cx, entry.cy) = (f, f, cx, cy);
            entry.distortion = reconstruction.distortion();
            let rt = pose.rotation.transpose();
            let c = pose.centre();
            for r in 0..3 {
                for k in 0..3 {
                    entry.camera_to_world[r][k] = rt[(r, k)];
                }
                entry.camera_to_world[r][3] = c[r];
            }
            entry.camera_to_world[3] = [0.0, 0.0, 0.0, 1.0];
            Some(entry)
        })
        .collect()
}

/// The COLMAP model: one camera shared by all images (SIMPLE_RADIAL `f, cx, cy, k1` when the
/// reconstruction has radial distortion, else PINHOLE), registered images with their keypoints that
/// belong to points (as observed, distorted), and the points with their tracks.
pub fn colmap_model(reconstruction: &Reconstruction, files: &[String]) -> ColmapModel {
    let [f, cx, cy] = reconstruction.intrinsics;
    let (model, params) = match reconstruction.distortion() {
        Some(_) => ("SIMPLE_RADIAL", vec![f, cx, cy, reconstruction.k1]),
        None => ("PINHOLE", vec![f, f, cx, cy]),
    };
    let mut cameras = BTreeMap::new();
    cameras.insert(
        1,
        ColmapCamera {
            id: 1,
            model: model.into(),
            width: reconstruction.width as u64,
            height: reconstruction.height as u64,
            params,
        },
    );
    // Per image: its 2-D points (the observed keypoints) and their 3-D point ids.
    let mut points2d: Vec<Vec<([f64; 2], i64)>> = vec![Vec::new(); reconstruction.poses.len()];
    let mut points = Vec::with_capacity(reconstruction.points.len());
    for (id, point) in reconstruction.points.iter().enumerate() {
        let mut track = Vec::with_capacity(point.track.len());
        for (&(image, _), &pixel) in point.track.iter().zip(&point.pixels) {
            let index = points2d[image].len() as u32;
            points2d[image].push((pixel, id as i64 + 1));
            track.push((image as u32 + 1, index));
        }
        points.push(ColmapPoint {
            id: id as u64 + 1,
            xyz: [point.position.x, point.position.y, point.position.z],
            rgb: point.color,
            error: point.error,
            track,
        });
    }
    let mut images = BTreeMap::new();
    for (i, pose) in reconstruction.poses.iter().enumerate() {
        let Some(pose) = pose else { continue };
        let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&pose.rotation));
        images.insert(
            i as u32 + 1,
            ColmapImage {
                id: i as u32 + 1,
                qvec: [q.w, q.i, q.j, q.k],
                tvec: [pose.translation.x, pose.translation.y, pose.translation.z],
                camera_id: 1,
                name: files[i].clone(),
                points2d: std::mem::take(&mut points2d[i]),
            },
        );
    }
    ColmapModel {
        cameras,
        images,
        points,
    }
}

/// The files [`write_reconstruction`] writes into its folder for the images `files`, relative to it
/// (for the folder's output manifest); `images/…` only when that folder is not `image_folder` itself.
pub fn reconstruction_outputs(dir: &Path, files: &[String], image_folder: &Path) -> Vec<String> {
    let mut outputs: Vec<String> = [
        "poses.json",
        "points.ply",
        "report.json",
        "colmap/cameras.txt",
        "colmap/images.txt",
        "colmap/points3D.txt",
        "sparse/0/cameras.bin",
        "sparse/0/images.bin",
        "sparse/0/points3D.bin",
    ]
    .map(String::from)
    .to_vec();
    if !links_images_in_place(dir, image_folder) {
        outputs.extend(files.iter().map(|f| format!("images/{f}")));
    }
    outputs
}

/// Whether `dir/images` is the image folder itself (`nvs poses SCENE/images --out SCENE`).
fn links_images_in_place(dir: &Path, image_folder: &Path) -> bool {
    crate::io::outputs::is_one_of(&dir.join("images"), &[image_folder])
}

/// Writes `dir/poses.json`, `dir/points.ply`, `dir/colmap/{cameras,images,points3D}.txt`, when the
/// reconstruction has one `dir/report.json` (the focal's source and the check of the solution), and
/// COLMAP's own layout: `dir/sparse/0/{cameras,images,points3D}.bin` and `dir/images/` with a link to
/// each image of `image_folder` (`files` are relative to it), so that brush, gsplat and graphdeco's
/// trainer start from `dir` unchanged. Where `dir/images` is `image_folder` itself nothing is linked.
pub fn write_reconstruction(
    reconstruction: &Reconstruction,
    files: &[String],
    image_folder: &Path,
    dir: &Path,
) -> Result<()> {
    write_poses_json(&dir.join("poses.json"), &pose_entries(reconstruction, files))?;
    let cloud = reconstruction.point_cloud(|_| true);
    crate::io::ply::write_point_cloud(&dir.join("points.ply"), &cloud)?;
    let model = colmap_model(reconstruction, files);
    model.write_text(&dir.join("colmap"))?;
    model.write_binary(&dir.join("sparse/0"))?;
    if !links_images_in_place(dir, image_folder) {
        link_images(files, image_folder, &dir.join("images"))?;
    }
    if let Some(report) = &reconstruction.report {
        crate::io::atomic::write_json(&dir.join("report.json"), report)?;
    }
    Ok(())
}

/// The files [`write_undistorted`] writes into `dir` for the images `files` (for the output manifest).
pub fn undistorted_outputs(files: &[String]) -> Vec<String> {
    let mut outputs: Vec<String> = ["cameras.bin", "images.bin", "points3D.bin"]
        .iter()
        .map(|f| format!("undistorted/sparse/0/{f}"))
        .collect();
    outputs.extend(files.iter().map(|f| format!("undistorted/images/{f}")));
    outputs
}

/// The undistorted variant for trainers that take ideal pinholes only (graphdeco's), as COLMAP's
/// `image_undistorter` writes it: every registered image of `image_folder` resampled to the PINHOLE
/// camera of the same focal length that the photo fills ([`crate::scene::undistorted_camera`], its size
/// and principal point scaled; `dir/undistorted/images/`, same names, JPEG at quality 95 where the photo
/// was JPEG) and the model with that camera and the undistorted 2-D points (`dir/undistorted/sparse/0/`).
pub fn write_undistorted(
    reconstruction: &Reconstruction,
    files: &[String],
    image_folder: &Path,
    dir: &Path,
) -> Result<()> {
    let root = dir.join("undistorted");
    let distortion = reconstruction.distortion();
    let [f, cx, cy] = reconstruction.intrinsics;
    let lens = reconstruction.lens();
    let target = match &distortion {
        Some(d) => crate::scene::undistorted_camera(&lens, d),
        None => lens,
    };
    let (target_cx, target_cy) = (f64::from(target.cx), f64::from(target.cy));
    let mut pinhole = reconstruction.clone();
    for point in &mut pinhole.points {
        for pixel in &mut point.pixels {
            let [u, v] = crate::geometry::distortion::undistort_pixel(
                reconstruction.intrinsics,
                reconstruction.k1,
                *pixel,
            );
            *pixel = [u - cx + target_cx, v - cy + target_cy];
        }
    }
    pinhole.k1 = 0.0;
    pinhole.width = target.width;
    pinhole.height = target.height;
    pinhole.intrinsics = [f, target_cx, target_cy];
    colmap_model(&pinhole, files).write_binary(&root.join("sparse/0"))?;
    let written: Result<Vec<()>> = (0..files.len())
        .into_par_iter()
        .filter_map(|i| Some((i, reconstruction.camera(i)?)))
        .map(|(i, camera)| {
            let source = image_folder.join(&files[i]);
            let photo = crate::io::photo::open_photo(&source)?.to_rgb32f();
            let image = match &distortion {
                Some(d) => {
                    let pinhole = crate::camera::Camera {
                        rotation: camera.rotation,
                        translation: camera.translation,
                        ..target
                    };
                    crate::scene::undistort_image_to(&photo, &camera, d, &pinhole)
                }
                None => photo,
            };
            let image = image::DynamicImage::ImageRgb32F(image).to_rgb8();
            let path = root.join("images").join(&files[i]);
            let jpeg = matches!(image::ImageFormat::from_path(&path), Ok(image::ImageFormat::Jpeg));
            if jpeg {
                let mut bytes = Vec::new();
                image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 95)
                    .encode_image(&image)
                    .with_context(|| format!("cannot encode {}", path.display()))?;
                crate::io::atomic::write_bytes(&path, &bytes)
            } else {
                crate::io::atomic::save_image(&path, &image::DynamicImage::ImageRgb8(image))
            }
        })
        .collect();
    written.map(|_| ())
}

/// `images/f` → the absolute path of `image_folder/f`, for every `f` (an existing link replaced); a
/// copy where links are not available.
fn link_images(files: &[String], image_folder: &Path, images: &Path) -> Result<()> {
    let folder = std::fs::canonicalize(image_folder)
        .with_context(|| format!("cannot resolve the image folder {}", image_folder.display()))?;
    for file in files {
        let (target, link) = (folder.join(file), images.join(file));
        if let Some(parent) = link.parent() {
            std::fs::create_dir_all(parent).with_context(|| format!("cannot create {}", parent.display()))?;
        }
        if link.symlink_metadata().is_ok() {
            std::fs::remove_file(&link).with_context(|| format!("cannot replace {}", link.display()))?;
        }
        #[cfg(unix)]
        let linked = std::os::unix::fs::symlink(&target, &link);
        #[cfg(not(unix))]
        let linked = std::fs::copy(&target, &link).map(|_| ());
        linked.with_context(|| format!("cannot link {} to {}", link.display(), target.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Pose;
    use crate::scene::Distortion;
    use crate::sfm::GraphStats;

    fn reconstruction(k1: f64) -> Reconstruction {
        let pose = Pose::looking_at_origin(nalgebra::Vector3::new(0.0, 0.0, -4.0));
        Reconstruction {
            names: vec!["a.png".into(), "b.png".into()],
            width: 64,
            height: 48,
            intrinsics: [50.0, 32.0, 24.0],
            k1,
            poses: vec![Some(pose), None],
            points: Vec::new(),
            mean_reprojection_error: 0.0,
            unregistered_reasons: vec![None, Some("why".into())],
            graph: GraphStats::default(),
            report: None,
        }
    }

    #[test]
    fn radial_distortion_is_exported_as_simple_radial() {
        let files = vec!["a.png".to_string(), "b.png".to_string()];
        let r = reconstruction(0.0198);
        let entries = pose_entries(&r, &files);
        assert_eq!(entries.len(), 1);
        assert_eq!(
            entries[0].distortion,
            Some(Distortion::SimpleRadial { k1: 0.0198 })
        );
        let json = serde_json::to_string(&entries).unwrap();
        assert!(
            json.contains(r#""distortion":{"model":"SIMPLE_RADIAL","k1":0.0198}"#),
            "{json}"
        );
        let model = colmap_model(&r, &files);
        let camera = &model.cameras[&1];
        assert_eq!(camera.model, "SIMPLE_RADIAL");
        assert_eq!(camera.params, vec![50.0, 32.0, 24.0, 0.0198]);
        let (k, d) = crate::scene::colmap_intrinsics(camera).unwrap();
        assert_eq!(k, [50.0, 50.0, 32.0, 24.0]);
        assert_eq!(d, Some(Distortion::SimpleRadial { k1: 0.0198 }));

        // A pinhole stays PINHOLE without a distortion entry.
        let r = reconstruction(0.0);
        assert_eq!(pose_entries(&r, &files)[0].distortion, None);
        assert_eq!(colmap_model(&r, &files).cameras[&1].model, "PINHOLE");
    }

    /// The folder other trainers start from: `sparse/0` in COLMAP's binary format, read back equal to the
    /// text model, and `images/` linking every image.
    #[test]
    fn colmap_layout_is_written_beside_the_text_model() {
        let root = std::env::temp_dir().join(format!("nvs-export-layout-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let (photos, out) = (root.join("photos"), root.join("out"));
        std::fs::create_dir_all(&photos).unwrap();
        let files = vec!["a.png".to_string(), "b.png".to_string()];
        for f in &files {
            std::fs::write(photos.join(f), f.as_bytes()).unwrap();
        }
        let mut r = reconstruction(0.0198);
        r.points = vec![crate::sfm::SparsePoint {
            position: nalgebra::Vector3::new(0.1, 0.2, 0.3),
            color: [10, 20, 30],
            error: 0.5,
            track: vec![(0, 0)],
            pixels: vec![[30.0, 20.0]],
        }];
        write_reconstruction(&r, &files, &photos, &out).unwrap();
        let binary = ColmapModel::read_binary(&out.join("sparse/0")).unwrap();
        let text = ColmapModel::read_text(&out.join("colmap")).unwrap();
        assert_eq!(binary.cameras[&1].model, "SIMPLE_RADIAL");
        assert_eq!(binary.cameras[&1].params, text.cameras[&1].params);
        assert_eq!(binary.images.len(), 1);
        assert_eq!(binary.images.len(), text.images.len());
        assert_eq!(binary.points.len(), 1);
        for f in &files {
            assert_eq!(std::fs::read(out.join("images").join(f)).unwrap(), f.as_bytes());
        }
        let outputs = reconstruction_outputs(&out, &files, &photos);
        assert!(
            outputs.contains(&"sparse/0/images.bin".to_string())
                && outputs.contains(&"images/b.png".to_string())
        );
        // Written again (a rerun), the links are replaced.
        write_reconstruction(&r, &files, &photos, &out).unwrap();
        // Into the folder that holds the photos as `images/`, nothing is linked.
        let scene = root.join("scene");
        std::fs::create_dir_all(&scene).unwrap();
        std::fs::rename(&photos, scene.join("images")).unwrap();
        write_reconstruction(&r, &files, &scene.join("images"), &scene).unwrap();
        assert!(
            !scene
                .join("images/a.png")
                .symlink_metadata()
                .unwrap()
                .file_type()
                .is_symlink()
        );
        assert!(
            !reconstruction_outputs(&scene, &files, &scene.join("images"))
                .iter()
                .any(|o| o.starts_with("images/"))
        );
        std::fs::remove_dir_all(&root).unwrap();
    }

    /// The undistorted variant: a PINHOLE camera, the 2-D points moved as the images are resampled.
    #[test]
    fn undistorted_variant_is_pinhole_with_undistorted_points() {
        let root = std::env::temp_dir().join(format!("nvs-export-undistorted-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let photos = root.join("photos");
        std::fs::create_dir_all(&photos).unwrap();
        let files = vec!["a.png".to_string(), "b.png".to_string()];
        for f in &files {
            image::RgbImage::from_fn(64, 48, |x, y| image::Rgb([(x * 4) as u8, (y * 5) as u8, 100]))
                .save(photos.join(f))
                .unwrap();
        }
        let mut r = reconstruction(0.05);
        let corner = [60.0, 44.0];
        r.points = vec![crate::sfm::SparsePoint {
            position: nalgebra::Vector3::new(0.1, 0.2, 0.3),
            color: [10, 20, 30],
            error: 0.5,
            track: vec![(0, 0)],
            pixels: vec![corner],
        }];
        write_undistorted(&r, &files, &photos, &root).unwrap();
        let model = ColmapModel::read_binary(&root.join("undistorted/sparse/0")).unwrap();
        // COLMAP's image undistorter (pycolmap 4.2.1's `undistort_camera`) gives this camera a
        // 61×45 pinhole of the same focal length, its principal point at (30.5, 22.5).
        let camera = &model.cameras[&1];
        assert_eq!(camera.model, "PINHOLE");
        assert_eq!((camera.width, camera.height), (61, 45));
        assert_eq!(camera.params, vec![50.0, 50.0, 30.5, 22.5]);
        let [u, v] = crate::geometry::distortion::undistort_pixel(r.intrinsics, r.k1, corner);
        let expected = [u - 1.5, v - 1.5];
        let written = model.images.values().next().unwrap().points2d[0].0;
        assert!((written[0] - expected[0]).abs() < 1e-9 && (written[1] - expected[1]).abs() < 1e-9);
        assert!(
            (written[0] - corner[0]).abs() > 0.5,
            "k1 = 0.05 moves a corner point"
        );
        // Only the registered image is resampled, at the pinhole's size.
        let a = image::open(root.join("undistorted/images/a.png")).unwrap();
        assert_eq!((a.width(), a.height()), (61, 45));
        assert!(!root.join("undistorted/images/b.png").exists());
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn point_clouds_keep_the_points_whose_images_pass() {
        let mut r = reconstruction(0.0);
        let point = |x: f64, track: Vec<(usize, usize)>| crate::sfm::SparsePoint {
            position: nalgebra::Vector3::new(x, 0.0, 0.0),
            color: [x as u8, 0, 0],
            error: 0.0,
            pixels: vec![[0.0, 0.0]; track.len()],
            track,
        };
        r.points = vec![
            point(1.0, vec![(0, 3), (1, 4), (2, 5)]),
            point(2.0, vec![(2, 1), (0, 7), (2, 9)]),
            point(3.0, Vec::new()),
        ];
        // Each point's distinct images, sorted.
        let seen = std::cell::RefCell::new(Vec::new());
        let all = r.point_cloud(|images| {
            seen.borrow_mut().push(images.to_vec());
            true
        });
        assert_eq!(all.positions.len(), 3);
        assert_eq!(seen.into_inner(), vec![vec![0, 1, 2], vec![0, 2], vec![]]);
        let two_of_first_two = r.point_cloud(|images| images.iter().filter(|&&i| i < 2).count() >= 2);
        assert_eq!(two_of_first_two.positions, vec![[1.0, 0.0, 0.0]]);
        assert_eq!(two_of_first_two.colors, vec![[1, 0, 0]]);
    }
}
