//! Geometric solvers on f64 (nalgebra): two-view geometry, triangulation, rotations, alignment.
pub mod bundle;
pub mod calibration;
pub mod distortion;
pub mod essential;
pub mod pnp;
pub mod pose;
pub mod positioning;
pub mod ransac;
pub mod rotation;
pub mod triangulate;
pub mod two_view;
pub mod umeyama;

pub use pose::Pose;
