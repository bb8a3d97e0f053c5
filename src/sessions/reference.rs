//! Metric scale against reference files for `nvs poses --reference-cloud PLY [--reference-poses JSON]`:
//! a coarse Sim(3) from the reference trajectory (our camera centres onto the reference ones, images
//! matched by file name; [`super::coarse_from_trajectory`]), then the regularised Sim(3) ICP of our sparse
//! points onto the reference cloud ([`super::icp_sim3`]) with the bounding-box scale prior. The cameras and
//! points of the reconstruction are moved into the reference's frame and units.
//!
//! Without a reference trajectory the ICP starts from the centroids and the bounding-box scale (no
//! rotation), which converges only when the two frames are roughly aligned already. With one, the box prior
//! is used only when it agrees with the trajectory's scale within [`PRIOR_AGREEMENT`] (otherwise the clouds
//! probably cover different regions and the prior would bias the scale).

use std::collections::HashMap;
use std::path::Path;

use anyhow::{Context, Result, bail, ensure};
use nalgebra::Vector3;
use serde::Serialize;

use super::{IcpParams, Similarity3, bounding_box_scale_prior, coarse_from_trajectory, icp_sim3};
use crate::metrics::geometry::{KdTree, positions_f64};
use crate::sfm::Reconstruction;

/// The box prior is used when it is within this factor of the trajectory's scale.
pub const PRIOR_AGREEMENT: f64 = 1.25;

/// A Sim(3) as written to metric.json: `x ↦ scale·R·x + t`, `rotation` row-major.
#[derive(Clone, Debug, Serialize)]
pub struct SimilarityRecord {
    pub scale: f64,
    pub rotation: [[f64; 3]; 3],
    pub translation: [f64; 3],
}

impl From<&Similarity3> for SimilarityRecord {
    fn from(s: &Similarity3) -> Self {
        SimilarityRecord {
            scale: s.scale,
            rotation: std::array::from_fn(|r| std::array::from_fn(|c| s.rotation[(r, c)])),
            translation: [s.translation.x, s.translation.y, s.translation.z],
        }
    }
}

/// What the metric alignment did (the content of metric.json).
#[derive(Clone, Debug, Serialize)]
pub struct MetricReport {
    pub reference_cloud: String,
    pub reference_points: usize,
    pub reference_poses: Option<String>,
    /// Our images matched to reference poses by file name.
    pub matched_images: usize,
    /// Our centres → reference centres (Umeyama), when a trajectory was given.
    pub coarse: Option<SimilarityRecord>,
    /// RMS distance of the matched centres after the coarse transform (reference units).
    pub coarse_rms_centre_error: Option<f64>,
    /// The bounding-box scale prior, and whether the ICP used it.
    pub box_scale_prior: f64,
    pub prior_used: bool,
    /// Ours → reference, the final transform applied to cameras and points.
    pub transform: SimilarityRecord,
    pub icp_iterations: usize,
    pub source_points: usize,
    /// RMS nearest-neighbour distance of all our points after alignment, and of the kept matches.
    pub rms_residual: f64,
    pub rms_inlier_residual: f64,
    pub inliers: usize,
    /// RMS distance of the matched centres after the final transform (reference units).
    pub final_rms_centre_error: Option<f64>,
}

/// Checks that the reference files exist before any work is done.
pub fn check_reference_files(cloud: &Path, poses: Option<&Path>) -> Result<()> {
    ensure!(
        cloud.is_file(),
        "--reference-cloud {}: no such file",
        cloud.display()
    );
    if let Some(poses) = poses {
        ensure!(
            poses.is_file(),
            "--reference-poses {}: no such file",
            poses.display()
        );
    }
    Ok(())
}

fn file_name(file: &str) -> &str {
    Path::new(file)
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or(file)
}

/// Moves `reconstruction`'s cameras and points by `sim`.
pub fn transform_reconstruction(reconstruction: &mut Reconstruction, sim: &Similarity3) {
    for pose in reconstruction.poses.iter_mut().flatten() {
        *pose = pose.transformed(sim);
    }
    for point in &mut reconstruction.points {
        point.position = sim.transform_point(&point.position);
    }
}

fn rms_centre_error(ours: &[Vector3<f64>], reference: &[Vector3<f64>], sim: &Similarity3) -> Option<f64> {
    (!ours.is_empty()).then(|| {
        (ours
            .iter()
            .zip(reference)
            .map(|(o, r)| (sim.transform_point(o) - r).norm_squared())
            .sum::<f64>()
            / ours.len() as f64)
            .sqrt()
    })
}

/// Brings `reconstruction` to the reference's frame and units (see the module documentation) and says
/// how well it fits.
pub fn align_to_reference(
    reconstruction: &mut Reconstruction,
    cloud_path: &Path,
    poses_path: Option<&Path>,
) -> Result<MetricReport> {
    check_reference_files(cloud_path, poses_path)?;
    let cloud = crate::io::ply::read_point_cloud(cloud_path)
        .with_context(|| format!("--reference-cloud {}", cloud_path.display()))?;
    ensure!(
        cloud.len() >= 3,
        "--reference-cloud {}: {} point(s); at least 3 are needed",
        cloud_path.display(),
        cloud.len()
    );
    let reference = positions_f64(&cloud);
    let source: Vec<Vector3<f64>> = reconstruction.points.iter().map(|p| p.position).collect();
    ensure!(
        source.len() >= 3,
        "aligning to --reference-cloud {} needs at least 3 of our sparse points, the reconstruction has {}",
        cloud_path.display(),
        source.len()
    );
    let box_scale_prior = bounding_box_scale_prior(&source, &reference)
        .with_context(|| format!("--reference-cloud {}", cloud_path.display()))?;

    let mut ours_centres = Vec::new();
    let mut reference_centres = Vec::new();
    let coarse = match poses_path {
        Some(path) => {
            let entries = crate::scene::poses_json::read_poses_json(path)
                .with_context(|| format!("--reference-poses {}", path.display()))?;
            let mut by_name: HashMap<&str, Vector3<f64>> = HashMap::new();
            for e in &entries {
                let m = e.camera_to_world;
                by_name.insert(file_name(&e.file), Vector3::new(m[0][3], m[1][3], m[2][3]));
            }
            for (name, pose) in reconstruction.names.iter().zip(&reconstruction.poses) {
                if let (Some(pose), Some(c)) = (pose, by_name.get(file_name(name))) {
                    ours_centres.push(pose.centre());
                    reference_centres.push(*c);
                }
            }
            if ours_centres.is_empty() {
                bail!(
                    "--reference-poses {}: none of its {} images matches a registered image by file name \
                     (ours are e.g. {})",
                    path.display(),
                    entries.len(),
                    reconstruction.names.first().map(String::as_str).unwrap_or("none")
                );
            }
            Some(
                coarse_from_trajectory(&ours_centres, &reference_centres)
                    .with_context(|| format!("--reference-poses {}", path.display()))?,
            )
        }
        None => None,
    };
    let (initial, prior) = match &coarse {
        Some(c) => {
            let agrees = (box_scale_prior / c.scale).ln().abs() <= PRIOR_AGREEMENT.ln();
            (*c, agrees.then_some(box_scale_prior))
        }
        None => {
            let mean = |v: &[Vector3<f64>]| v.iter().sum::<Vector3<f64>>() / v.len() as f64;
            let (ms, mr) = (mean(&source), mean(&reference));
            (
                Similarity3 {
                    scale: box_scale_prior,
                    rotation: nalgebra::Matrix3::identity(),
                    translation: mr - box_scale_prior * ms,
                },
                Some(box_scale_prior),
            )
        }
    };
    let tree = KdTree::new(reference);
    let icp = icp_sim3(&source, &tree, &initial, prior, &IcpParams::default())
        .with_context(|| format!("ICP onto --reference-cloud {}", cloud_path.display()))?;
    transform_reconstruction(reconstruction, &icp.transform);
    Ok(MetricReport {
        reference_cloud: cloud_path.display().to_string(),
        reference_points: tree.len(),
        reference_poses: poses_path.map(|p| p.display().to_string()),
        matched_images: ours_centres.len(),
        coarse: coarse.as_ref().map(SimilarityRecord::from),
        coarse_rms_centre_error: coarse
            .as_ref()
            .and_then(|c| rms_centre_error(&ours_centres, &reference_centres, c)),
        box_scale_prior,
        prior_used: prior.is_some(),
        transform: SimilarityRecord::from(&icp.transform),
        icp_iterations: icp.iterations,
        source_points: source.len(),
        rms_residual: icp.rms_residual,
        rms_inlier_residual: icp.rms_inlier_residual,
        inliers: icp.inliers,
        final_rms_centre_error: rms_centre_error(&ours_centres, &reference_centres, &icp.transform),
    })
}
