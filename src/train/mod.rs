//! train: 3DGS-MCMC on the wgpu rasterizer with per-camera pose refinement.

pub mod adam;
pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod init;
pub mod loss;
pub mod mcmc;
pub mod params;
pub mod pose;
pub mod test_views;
pub mod trainer;
