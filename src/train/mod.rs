//! train: 3DGS-MCMC on the wgpu rasterizer with per-camera pose refinement.

pub mod adam;
