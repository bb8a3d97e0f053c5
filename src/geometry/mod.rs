//! Geometric solvers on f64 (nalgebra): two-view geometry, triangulation, rotations, alignment.
pub mod umeyama;
