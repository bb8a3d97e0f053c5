//! Cameras from photos without learned weights: a hybrid global SfM.
//!
//! 1. Two-view geometries of the matched pairs form the view graph (pairs with enough inliers); images
//!    outside its largest connected component are reported by name.
//! 2. Robust rotation averaging over the graph ([`crate::geometry::rotation`]) gives every image's rotation;
//!    pairs whose two-view rotation disagrees with the averaged one are dropped before building tracks.
//! 3. Camera positions by registration with the averaged rotation held fixed: two 3-D–2-D correspondences
//!    determine a centre, so RANSAC over 2-point samples is fast and robust
//!    ([`crate::geometry::pnp`]); then each new camera's full pose is refined and new tracks are
//!    triangulated with angle, reprojection and cheirality checks. We chose this over translation
//!    averaging because pairwise translation directions are unreliable on short baselines and collinear
//!    camera paths (forward-facing captures such as fern), while track-based registration uses every
//!    point; the global rotations remove the drift and the weak-pose failures of plain incremental SfM.
//!    Each image is also registered by a full-pose three-point RANSAC ([`crate::geometry::pnp::p3p`]) on
//!    the same correspondences plus those its putative matches with registered images give; the full
//!    pose wins where it explains clearly more keypoints, since wrong pairs that agree with each other
//!    can rotate whole blocks of images in the averaging, and images the averaging could not reach are
//!    registered that way too. Once both images of a candidate pair have poses, its putative matches that
//!    agree with them extend the tracks.
//! 4. Bundle adjustment ([`crate::geometry::bundle`]): Levenberg–Marquardt with a Huber loss and one
//!    shared focal length, run on a geometric schedule while cameras are added and at the end; from a few
//!    registered images on it also refines one shared radial distortion coefficient (COLMAP's
//!    SIMPLE_RADIAL `k1`, weak prior toward 0), and keypoints are undistorted with it for registration
//!    and triangulation. The final rounds use tighter robust thresholds (Huber 1 px, outliers above
//!    2.5 px) than those while images are added (2 px, 4 px).

pub mod alignment;
pub mod check;
pub mod export;
pub mod focal;
pub mod incremental;
pub mod initializer;
pub mod known_cameras;
pub mod late_registration;
pub mod pipeline;
pub mod tracks;
pub mod vggt_init;
pub mod whole_set_bundle;

use nalgebra::{Matrix3, Vector3};

use crate::geometry::Pose;

pub use incremental::{IncrementalOptions, reconstruct, reconstruct_with_candidates};
pub use initializer::Initializer;
pub use pipeline::{Detector, Positioning, SfmOptions, estimate_cameras};
pub use vggt_init::estimate_cameras_vggt;

/// What the reconstruction needs to know about one image: its size and keypoints (pixels, centre of
/// pixel (0,0) at (0.5, 0.5)) with their colours.
#[derive(Clone, Debug)]
pub struct ImageObservations {
    pub name: String,
    pub width: u32,
    pub height: u32,
    pub keypoints: Vec<[f64; 2]>,
    pub colors: Vec<[u8; 3]>,
}

/// A geometrically verified image pair: the inlier matches and the relative pose `x_j = R x_i + t`
/// (camera coordinates, `t` of unit length).
#[derive(Clone, Debug)]
pub struct VerifiedPair {
    pub i: usize,
    pub j: usize,
    /// `(keypoint in i, keypoint in j)`, inliers only.
    pub matches: Vec<(u32, u32)>,
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
    /// Median parallax of the inliers in degrees.
    pub median_triangulation_angle_deg: f64,
}

/// A sparse scene point with its colour, mean reprojection error (pixels) and `(image, keypoint)` track.
#[derive(Clone, Debug)]
pub struct SparsePoint {
    pub position: Vector3<f64>,
    pub color: [u8; 3],
    pub error: f64,
    pub track: Vec<(usize, usize)>,
    /// The keypoint positions (pixels) of the track, in the same order.
    pub pixels: Vec<[f64; 2]>,
}

/// The result of SfM: one optional pose per input image (in input order), shared intrinsics and points.
#[derive(Clone, Debug)]
pub struct Reconstruction {
    pub names: Vec<String>,
    pub width: u32,
    pub height: u32,
    /// Shared `[f, cx, cy]` in pixels of the input images.
    pub intrinsics: [f64; 3],
    /// Shared radial distortion of the input images, COLMAP's SIMPLE_RADIAL `k1` on normalised
    /// coordinates (see [`crate::geometry::distortion`]); 0 for an ideal pinhole.
    pub k1: f64,
    pub poses: Vec<Option<Pose>>,
    pub points: Vec<SparsePoint>,
    /// Mean reprojection error in pixels over all observations of the points.
    pub mean_reprojection_error: f64,
    /// Per image: why it has no pose (`None` when registered).
    pub unregistered_reasons: Vec<Option<String>>,
    /// View-graph figures: verified pairs given, edges with enough inliers, edges consistent with the
    /// averaged rotations, images in the largest connected component, tracks.
    pub graph: GraphStats,
    /// The focal's source and the check of the solution, for the feature initializer's single run.
    pub report: Option<pipeline::CameraReport>,
}

impl Reconstruction {
    /// The points whose tracks pass `keep` (given the track's distinct images, sorted), with colours.
    pub fn point_cloud(&self, keep: impl Fn(&[usize]) -> bool) -> crate::point_cloud::PointCloud {
        let mut cloud = crate::point_cloud::PointCloud::default();
        for point in &self.points {
            let mut images: Vec<usize> = point.track.iter().map(|&(image, _)| image).collect();
            images.sort_unstable();
            images.dedup();
            if keep(&images) {
                cloud.positions.push(point.position.cast::<f32>().into());
                cloud.colors.push(point.color);
            }
        }
        cloud
    }
}

/// Figures about the view graph of a reconstruction.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct GraphStats {
    pub verified_pairs: usize,
    pub edges: usize,
    pub loop_consistent_edges: usize,
    pub consistent_edges: usize,
    /// Candidate pairs verified afresh with the averaged rotations held fixed.
    pub reverified_edges: usize,
    pub component_images: usize,
    pub tracks: usize,
}

impl Reconstruction {
    /// The shared camera model and the pose of image `i`, when it was registered. [`crate::camera::Camera`]
    /// is a pinhole: it leaves out [`Self::k1`], which [`Self::distortion`] gives.
    pub fn camera(&self, i: usize) -> Option<crate::camera::Camera> {
        let pose = self.poses.get(i)?.as_ref()?;
        let r = pose.rotation.cast::<f32>();
        let t = pose.translation.cast::<f32>();
        Some(crate::camera::Camera {
            rotation: glam::Mat3::from_cols_array(&[
                r[(0, 0)],
                r[(1, 0)],
                r[(2, 0)],
                r[(0, 1)],
                r[(1, 1)],
                r[(2, 1)],
                r[(0, 2)],
                r[(1, 2)],
                r[(2, 2)],
            ]),
            translation: glam::Vec3::new(t.x, t.y, t.z),
            ..self.lens()
        })
    }

    /// The shared camera model at the identity pose (a pinhole, like [`Self::camera`]).
    pub fn lens(&self) -> crate::camera::Camera {
        let [f, cx, cy] = self.intrinsics.map(|v| v as f32);
        crate::camera::Camera {
            width: self.width,
            height: self.height,
            fx: f,
            fy: f,
            cx,
            cy,
            rotation: glam::Mat3::IDENTITY,
            translation: glam::Vec3::ZERO,
        }
    }

    /// The shared lens distortion in the poses.json / scene form; `None` for an ideal pinhole (`k1 = 0`).
    pub fn distortion(&self) -> Option<crate::scene::Distortion> {
        (self.k1 != 0.0).then_some(crate::scene::Distortion::SimpleRadial { k1: self.k1 })
    }

    /// Number of registered images.
    pub fn registered(&self) -> usize {
        self.poses.iter().filter(|p| p.is_some()).count()
    }

    /// Names of the images without a pose, each with the reason.
    pub fn unregistered_with_reasons(&self) -> Vec<String> {
        self.names
            .iter()
            .zip(&self.unregistered_reasons)
            .filter_map(|(n, r)| r.as_ref().map(|r| format!("{n} ({r})")))
            .collect()
    }

    /// Names of the images without a pose.
    pub fn unregistered_names(&self) -> Vec<&str> {
        self.names
            .iter()
            .zip(&self.poses)
            .filter(|(_, p)| p.is_none())
            .map(|(n, _)| n.as_str())
            .collect()
    }
}
