//! The common `poses.json` format (one object per posed image; see `scenes/README.md`): read and write.
//!
//! `file` is relative to the folder holding poses.json; `camera_to_world` is a 4×4 row-major matrix with
//! OpenCV camera axes (x right, y down, z forward); intrinsics are in pixels of the stored image.

use std::path::Path;

use anyhow::{Context, Result};
use glam::Mat4;
use serde::{Deserialize, Serialize};

use super::{Distortion, Split};

/// One posed image of a poses.json file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PoseEntry {
    pub file: String,
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Row-major 4×4 camera-to-world matrix, OpenCV axes.
    pub camera_to_world: [[f64; 4]; 4],
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub split: Option<Split>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distortion: Option<Distortion>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mask: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub near: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub far: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source_image: Option<String>,
}

impl PoseEntry {
    /// An entry for `camera` (its size, intrinsics and pose), no optional keys set.
    pub fn from_camera(file: impl Into<String>, camera: &crate::camera::Camera) -> PoseEntry {
        let m = camera.camera_to_world();
        let rows = m.transpose().to_cols_array_2d();
        PoseEntry {
            file: file.into(),
            width: camera.width,
            height: camera.height,
            fx: camera.fx as f64,
            fy: camera.fy as f64,
            cx: camera.cx as f64,
            cy: camera.cy as f64,
            camera_to_world: rows.map(|r| r.map(|v| v as f64)),
            split: None,
            distortion: None,
            mask: None,
            near: None,
            far: None,
            source_image: None,
        }
    }

    /// The camera-to-world matrix as a glam (column-major) matrix.
    pub fn camera_to_world_mat4(&self) -> Mat4 {
        let rows = self.camera_to_world.map(|r| r.map(|v| v as f32));
        Mat4::from_cols_array_2d(&rows).transpose()
    }

    /// The pinhole camera of this entry (at the stored image size).
    pub fn camera(&self) -> crate::camera::Camera {
        crate::camera::Camera::from_camera_to_world(
            self.width,
            self.height,
            [self.fx as f32, self.fy as f32, self.cx as f32, self.cy as f32],
            self.camera_to_world_mat4(),
        )
    }

    /// Checks the values a loader relies on: positive size and focal lengths, finite numbers, an
    /// affine last row and an orthonormal rotation block.
    pub fn validate(&self) -> Result<()> {
        anyhow::ensure!(!self.file.is_empty(), "empty `file`");
        anyhow::ensure!(
            self.width > 0 && self.height > 0,
            "image size {}x{} is empty",
            self.width,
            self.height
        );
        for (name, v) in [("fx", self.fx), ("fy", self.fy), ("cx", self.cx), ("cy", self.cy)] {
            anyhow::ensure!(v.is_finite(), "`{name}` is not finite ({v})");
        }
        anyhow::ensure!(
            self.fx > 0.0 && self.fy > 0.0,
            "focal lengths must be positive (fx {}, fy {})",
            self.fx,
            self.fy
        );
        let m = &self.camera_to_world;
        anyhow::ensure!(
            m.iter().flatten().all(|v| v.is_finite()),
            "camera_to_world holds a non-finite value"
        );
        let last = m[3];
        anyhow::ensure!(
            (last[0].abs() + last[1].abs() + last[2].abs() + (last[3] - 1.0).abs()) < 1e-6,
            "camera_to_world's last row is {last:?}, expected [0, 0, 0, 1]"
        );
        // RᵀR = I up to rounding of the stored digits.
        for i in 0..3 {
            for j in 0..3 {
                let dot: f64 = (0..3).map(|k| m[k][i] * m[k][j]).sum();
                let want = if i == j { 1.0 } else { 0.0 };
                anyhow::ensure!(
                    (dot - want).abs() < 1e-3,
                    "camera_to_world's rotation block is not orthonormal (column {i}·column {j} = {dot:.6})"
                );
            }
        }
        Ok(())
    }
}

/// Reads a poses.json file, naming the file (and the JSON line and column) in every error.
pub fn read_poses_json(path: &Path) -> Result<Vec<PoseEntry>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let entries: Vec<PoseEntry> = serde_json::from_str(&text)
        .with_context(|| format!("{} is not a valid poses.json", path.display()))?;
    for (i, e) in entries.iter().enumerate() {
        e.validate()
            .with_context(|| format!("{}: entry {i} (`{}`)", path.display(), e.file))?;
    }
    Ok(entries)
}

/// Writes `entries` as poses.json atomically.
pub fn write_poses_json(path: &Path, entries: &[PoseEntry]) -> Result<()> {
    crate::io::atomic::write_json(path, entries)
}
