//! 3DGS-MCMC (Kheradmand et al. 2024, as in gsplat's `MCMCStrategy` and ubc-vision/3dgs-mcmc): the
//! per-step position noise, the gradients of the opacity and scale regularisers, and relocation and growth
//! every 100 steps. Kernels: `shaders/train/mcmc_noise.wgsl`, `shaders/train/mcmc_regularise.wgsl`,
//! `shaders/train/mcmc_rows.wgsl`.
//!
//! Relocation (the paper's Eq. 9, with gsplat's clamp): a source sampled `N − 1` times gets
//! `o' = clamp(1 − (1 − o)^(1/N), 0.005, 1 − ε)` and scales `s·o/d` with
//! `d = Σ_{i=1..N} Σ_{k=0..i−1} C(i−1, k)·(−1)^k·o'^(k+1)/√(k+1)` (`N ≤ 51`); its copies take the same
//! values; Adam moments are zeroed at the sources, appended rows start with zero moments, and relocated
//! dead rows keep theirs (as gsplat's `relocate` does).

//!
//! Submodules: `relocation` (the host's plans), `noise` (the noise's random numbers and displacement on
//! the host), `kernels` (the GPU side and [`refine`]).

mod kernels;
mod noise;
mod relocation;
#[cfg(test)]
mod tests;

pub use kernels::{McmcKernels, refine};
#[cfg(test)]
pub(crate) use kernels::{NoiseUniforms, RegulariseUniforms, RowUniforms, kernel_sources};
pub use noise::{noise_displacement, noise_seed, pcg, standard_normals};
pub use relocation::{
    FootprintBounds, RefineReport, RelocationPlan, SourceUpdate, binomial_table, mark_oversized,
    opacities_of, plan_growth, plan_relocation, relocated_opacity_and_scale,
};

/// Opacity at or below which a Gaussian is dead.
pub const MIN_OPACITY: f32 = 0.005;
/// The noise learning rate of every paper run.
pub const NOISE_LR: f32 = 5e5;
/// Steepness and threshold of the noise gate σ(−k·(o − t)).
pub const NOISE_GATE_K: f32 = 100.0;
pub const NOISE_GATE_T: f32 = 0.005;
/// Largest sample count the binomial correction handles; larger counts are clamped to it.
pub const MAX_RELOCATION_RATIO: usize = 51;
/// Growth factor per refinement.
pub const GROWTH: f64 = 1.05;
