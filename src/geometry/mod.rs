//! Geometric solvers on f64 (nalgebra): two-view geometry, triangulation, rotations, alignment.
pub mod essential;
pub mod ransac;
pub mod two_view;
pub mod umeyama;
pub mod bundle;
pub mod rotation;
pub mod triangulate;
pub mod pnp;
