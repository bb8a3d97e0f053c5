//! Long and large captures: the solvers that reconstruct a sequence in overlapping sessions (as
//! LiDAR-VGGT does), or in a sliding window of constant memory (as DVGT-2 does), join the pieces by Sim(3),
//! refine them in a pose graph and bring them to metric scale against a reference cloud.
//!
//! - [`split`]: order the images (name or EXIF time) and split them into overlapping sessions.
//! - [`join`]: join a session to the growing map by a Sim(3) from the shared cameras (Umeyama, or the
//!   mean relative rotation on near-linear trajectories, with a RANSAC scale).
//! - [`loop_closure`]: for the feature initializer, match each image with its best partners outside its
//!   sessions and solve the whole view graph once more.
//! - [`pose_graph`]: a Sim(3) pose graph over all sessions (relative poses inside sessions, links between
//!   the copies of the shared cameras), Levenberg–Marquardt with a Huber loss, the first camera fixed.
//! - [`metric`]: metric scale from a reference trajectory and a reference cloud (coarse Umeyama, then a
//!   Sim(3) ICP with a bounding-box scale prior).
//! - [`stream`]: a FIFO window of W frames that a per-window estimator drives; each frame is emitted once
//!   the window has passed it.
//!
//! All in f64. Cameras are [`crate::geometry::Pose`]s (a world-to-camera rotation and translation); a
//! [`Similarity3`] `x ↦ s·R·x + t` maps one session's frame into another's.

pub mod capture;
pub mod join;
pub mod loop_closure;
pub mod metric;
pub mod pose_graph;
pub mod reference;
pub mod split;
pub mod stream;
pub mod stream_capture;

use nalgebra::Vector3;

pub use crate::geometry::umeyama::Similarity3;
pub use join::{Join, JoinParams, chain_sessions, join_session, linearity, ransac_scale};
pub use metric::{IcpParams, IcpResult, bounding_box_scale_prior, coarse_from_trajectory, icp_sim3};
pub use pose_graph::{
    PoseGraphEdge, PoseGraphParams, PoseGraphReport, Session, SessionGraphParams, SessionGraphResult,
    optimise_pose_graph, optimise_sessions,
};
pub use split::{order_images, split_sessions};
pub use stream::{EmittedFrame, SlidingWindow, WindowEstimator};

/// `a ∘ b`: first `b`, then `a`.
pub fn compose(a: &Similarity3, b: &Similarity3) -> Similarity3 {
    Similarity3 {
        scale: a.scale * b.scale,
        rotation: a.rotation * b.rotation,
        translation: a.scale * (a.rotation * b.translation) + a.translation,
    }
}

/// The inverse similarity `x ↦ Rᵀ(x − t)/s`.
pub fn inverse(sim: &Similarity3) -> Similarity3 {
    let rotation = sim.rotation.transpose();
    Similarity3 {
        scale: 1.0 / sim.scale,
        rotation,
        translation: -(rotation * sim.translation) / sim.scale,
    }
}

/// Root-mean-square distance between matched centres after the best Sim(3) (Umeyama) of `estimated` onto
/// `reference`: the absolute trajectory error. `None` when Umeyama is degenerate.
pub fn aligned_centre_rmse(estimated: &[Vector3<f64>], reference: &[Vector3<f64>]) -> Option<f64> {
    let sim = crate::geometry::umeyama::umeyama(estimated, reference, true)?;
    let sum: f64 = estimated
        .iter()
        .zip(reference)
        .map(|(e, r)| (sim.transform_point(e) - r).norm_squared())
        .sum();
    Some((sum / estimated.len() as f64).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Pose;
    use crate::geometry::rotation::exp_so3;

    #[test]
    fn similarity_algebra_is_consistent_and_moves_poses_rigidly() {
        let pose = Pose::from_centre(
            exp_so3(&Vector3::new(0.2, -0.4, 0.9)),
            Vector3::new(1.0, 2.0, -3.0),
        );
        let a = Similarity3 {
            scale: 2.0,
            rotation: exp_so3(&Vector3::new(0.0, 0.3, 0.1)),
            translation: Vector3::new(1.0, 0.0, 2.0),
        };
        let b = Similarity3 {
            scale: 0.5,
            rotation: exp_so3(&Vector3::new(0.5, 0.0, -0.2)),
            translation: Vector3::new(0.0, 3.0, 1.0),
        };
        let x = Vector3::new(0.3, -0.7, 1.1);
        assert!(
            (compose(&a, &b).transform_point(&x) - a.transform_point(&b.transform_point(&x))).norm() < 1e-12
        );
        assert!((inverse(&a).transform_point(&a.transform_point(&x)) - x).norm() < 1e-12);
        // A point in front of the camera stays at the same camera-space direction after transforming both.
        let p = pose.centre() + pose.rotation.transpose() * Vector3::new(0.1, 0.2, 1.0);
        let moved = pose.transformed(&a);
        let before = (pose.rotation * (p - pose.centre())).normalize();
        let after = (moved.rotation * (a.transform_point(&p) - moved.centre())).normalize();
        assert!((before - after).norm() < 1e-12);
    }
}
