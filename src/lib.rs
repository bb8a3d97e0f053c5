//! nvs: COLMAP-free novel view synthesis.
//!
//! Data flows one way through the stages:
//! `scene` (images + cameras on disk) → `features` → `geometry` → `sfm` (cameras without weights) or
//! `vggt` (feed-forward cameras) → `align` (global epipolar alignment) → `render` (the differentiable
//! wgpu rasterizer) → `train` (3DGS-MCMC with pose refinement) → `metrics` (PSNR, SSIM, LPIPS, poses).
//! `camera`, `gpu` and `io` are shared by all stages; `run` puts them together into one run (run
//! folder, scene, training, evaluation); `cli` is the `nvs` command line, which parses and calls.

/// `crate::errln!` that never panics: when stderr is a closed pipe (`nvs train … 2>&1 | head`) the line is
/// dropped and the work goes on, as a progress line should be.
#[macro_export]
macro_rules! errln {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stderr(), $($arg)*);
    }};
}

/// `crate::outln!` that never panics on a closed stdout (`nvs eval … | head -1`): the rest is dropped.
#[macro_export]
macro_rules! outln {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stdout(), $($arg)*);
    }};
}

pub mod align;
pub mod camera;
pub mod cli;
pub mod features;
pub mod geometry;
pub mod gpu;
pub mod io;
pub mod metrics;
pub mod point_cloud;
pub mod render;
pub mod run;
pub mod scene;
pub mod sessions;
pub mod sfm;
pub mod train;
pub mod vggt;
pub mod view;
