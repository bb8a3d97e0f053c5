//! Training: 3DGS-MCMC on the wgpu rasterizer with per-camera pose refinement.
//!
//! [`trainer`] runs the loop and writes the run folder; [`params`] holds the GPU parameters and Adam
//! moments (growing with the Gaussian count), [`adam`] the GPU optimiser, [`loss`] the GPU
//! 0.8·L1 + 0.2·(1 − SSIM), [`mcmc`] the noise, regularisers and relocation/growth, [`pose`] the 9-D camera
//! residuals, [`init`] the initial Gaussians, [`config`] every setting and schedule, [`checkpoint`] resume,
//! [`tiles`] the tile size of each step, [`bench`] `nvs bench train`.

pub mod adam;
pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod init;
pub mod loss;
mod loss_host;
pub mod mcmc;
pub mod params;
pub mod pose;
pub mod test_views;
pub mod tiles;
pub mod trainer;
