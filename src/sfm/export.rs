//! Writing a [`Reconstruction`]: poses.json, a coloured sparse PLY and a COLMAP text model.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Result;
use nalgebra::{Rotation3, UnitQuaternion};

use super::Reconstruction;
use crate::scene::PointCloud;
use crate::scene::colmap::{ColmapCamera, ColmapImage, ColmapModel, ColmapPoint};
use crate::scene::poses_json::{PoseEntry, write_poses_json};

/// poses.json entries of the registered images, with `files[i]` as each image's `file`.
pub fn pose_entries(reconstruction: &Reconstruction, files: &[String]) -> Vec<PoseEntry> {
    (0..reconstruction.poses.len())
        .filter_map(|i| {
            let pose = reconstruction.poses[i]?;
            let mut entry = PoseEntry::from_camera(files[i].clone(), &reconstruction.camera(i)?);
            // Full f64 precision rather than the f32 of `Camera`.
            let [f, cx, cy] = reconstruction.intrinsics;
            (entry.fx, entry.fy, entry.cx, entry.cy) = (f, f, cx, cy);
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

/// The COLMAP model: one PINHOLE camera shared by all images, registered images with their keypoints
/// that belong to points, and the points with their tracks.
pub fn colmap_model(reconstruction: &Reconstruction, files: &[String]) -> ColmapModel {
    let [f, cx, cy] = reconstruction.intrinsics;
    let mut cameras = BTreeMap::new();
    cameras.insert(
        1,
        ColmapCamera {
            id: 1,
            model: "PINHOLE".into(),
            width: reconstruction.width as u64,
            height: reconstruction.height as u64,
            params: vec![f, f, cx, cy],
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

/// Writes `dir/poses.json`, `dir/points.ply` and `dir/colmap/{cameras,images,points3D}.txt`.
pub fn write_reconstruction(reconstruction: &Reconstruction, files: &[String], dir: &Path) -> Result<()> {
    write_poses_json(&dir.join("poses.json"), &pose_entries(reconstruction, files))?;
    let cloud = PointCloud {
        positions: reconstruction
            .points
            .iter()
            .map(|p| p.position.cast::<f32>().into())
            .collect(),
        colors: reconstruction.points.iter().map(|p| p.color).collect(),
    };
    crate::io::ply::write_point_cloud(&dir.join("points.ply"), &cloud)?;
    colmap_model(reconstruction, files).write_text(&dir.join("colmap"))
}
