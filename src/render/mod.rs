//! The differentiable Gaussian rasterizer: wgpu compute shaders (forward and backward), the GPU sort
//! and prefix sum they use, and the plain f64 CPU reference that is the oracle of the tests.
//!
//! # The maths (the contract between the WGSL kernels and the CPU reference)
//!
//! Inputs: a [`Camera`](crate::camera::Camera) (W, H, fx, fy, cx, cy, world-to-camera R, t), the
//! [`Gaussians`] (layout in `gaussians.rs`), a background colour `bg`, and the active SH degree
//! `D ≤ sh_degree` (coefficients above it are ignored and get zero gradient).
//!
//! Per Gaussian (culled ones are invisible and get zero gradient):
//! 1. Cull when any parameter is non-finite.
//! 2. `p = R·μ + t`; cull unless `p.z > 0.01` (near plane).
//! 3. `q̂ = q/|q|`, cull when `|q|² < 1e-12`; `Rq` = the rotation of `q̂ = (w, x, y, z)`:
//!    `[[1−2(y²+z²), 2(xy−wz), 2(xz+wy)], [2(xy+wz), 1−2(x²+z²), 2(yz−wx)], [2(xz−wy), 2(yz+wx), 1−2(x²+y²)]]`.
//! 4. `M = Rq·diag(exp(log_scale))`, world covariance `Σ = M·Mᵀ`.
//! 5. Jacobian with the frustum clamp: `tx = z·clamp(x/z, (−0.15W − cx)/fx, (1.15W − cx)/fx)`, `ty` likewise
//!    with H, fy, cy; `J = [[fx/z, 0, −fx·tx/z²], [0, fy/z, −fy·ty/z²]]`.
//! 6. `Σ₂ = (J·R)·Σ·(J·R)ᵀ`; `a = Σ₂₀₀ + 0.3`, `b = Σ₂₀₁`, `c = Σ₂₁₁ + 0.3` (0.3 px² blur).
//! 7. `det = a·c − b·b` (not fused); cull unless `det > 0`; conic `(A, B, C) = (c/det, −b/det, a/det)`.
//! 8. Centre `m = (fx·x/z + cx, fy·y/z + cy)` (unclamped).
//! 9. `o = sigmoid(raw_opacity)`; cull when `o < 1/255`. Cutoff `thr = ln(255·o)`; half extents
//!    `e = (sqrt(2·thr·a), sqrt(2·thr·c))`: the exact bounding box of the ellipse where `α ≥ 1/255`.
//!    Tiles of side S touched (S = 16, or 8: [`TileSize`]): x in `[floor((m.x − e.x)/S), ceil((m.x + e.x)/S))`
//!    clipped to the image's tiles, y likewise; cull when empty. The side changes only which tiles a
//!    splat is binned into, never a pixel: every pixel a splat reaches lies in its tiles.
//! 10. Colour: view direction `d = (μ − C)/|μ − C|` with camera centre `C = −Rᵀ·t`; per channel
//!     `colour = Σ_k sh_k·Y_k(d) + 0.5`, then `max(colour, 0)`. `Y_k` are graphdeco's real SH (`eval_sh`),
//!     with C0 = 0.28209479177387814, C1 = 0.4886025119029199 (`−C1·y, C1·z, −C1·x`),
//!     C2 = [1.0925484305920792, −1.0925484305920792, 0.31539156525252005, −1.0925484305920792,
//!     0.5462742152960396] (`xy, yz, 2z²−x²−y², xz, x²−y²`), C3 = [−0.5900435899266435, 2.890611442640554,
//!     −0.4570457994644658, 0.3731763325901154, −0.4570457994644658, 1.445305721320277,
//!     −0.5900435899266435] (`y(3x²−y²), xyz, y(4z²−x²−y²), z(2z²−3x²−3y²), x(4z²−x²−y²), z(x²−y²),
//!     x(x²−3y²)`).
//!
//! Per pixel `(px, py)` with centre `(px + 0.5, py + 0.5)`, visible Gaussians in ascending `p.z`: start
//! `T = 1`, `rgb = 0`, `depth = 0`; for each, `Δ = m − centre`, `σ = ½(A·Δx² + C·Δy²) + B·Δx·Δy`; skip when
//! `σ < 0`; `α = min(0.99, o·exp(−σ))`; skip when `α < 1/255`; `T' = T·(1 − α)`; stop (without this
//! Gaussian) when `T' < 1e-4`; else `rgb += α·T·colour`, `depth += α·T·p.z`, `T = T'`.
//! Outputs: RGBA `[H][W][4]` f32 = (`rgb + T·bg`, `1 − T`) and depth `[H][W]` f32 = the accumulated
//! `Σ α·T·z` (divide by alpha for the normalised expected depth).
//!
//! Backward: the gradient of a scalar loss given `∂L/∂RGBA` and `∂L/∂depth`, with respect to means,
//! log-scales, raw quaternions (through the normalisation), raw opacities, every stored SH coefficient,
//! and the camera's R (9 entries, row-major, as given: not re-orthonormalised) and t, including the path
//! from the view direction through SH into μ and the camera. Piecewise parts are differentiated where they
//! are: no gradient through α when `o·exp(−σ) > 0.99`, none through a colour clamped at 0, the skips and the
//! stop are constants, the frustum clamp passes gradient only on the unclamped side.

pub mod bench;
pub mod gaussians;
pub mod orbit;
pub mod prefix_sum;
pub mod preview;
pub mod rasterizer;
pub mod reference;
pub mod sort;

/// The square screen tiles a render bins its splats into. Both sides render the same image and
/// gradients; they cost differently: a small tile stops compositing sooner where its pixels saturate
/// and skips more of the empty screen, a large one makes fewer (tile, splat) intersections.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, clap::ValueEnum)]
pub enum TileSize {
    /// 16×16 pixels (brush's and gsplat's tiles).
    #[default]
    #[value(name = "16")]
    Px16,
    /// 8×8 pixels.
    #[value(name = "8")]
    Px8,
}

impl TileSize {
    pub const ALL: [TileSize; 2] = [TileSize::Px16, TileSize::Px8];

    /// The side in pixels.
    pub const fn side(self) -> u32 {
        match self {
            TileSize::Px16 => 16,
            TileSize::Px8 => 8,
        }
    }

    /// The tiles that cover a `width × height` image.
    pub fn grid(self, width: u32, height: u32) -> (u32, u32) {
        (width.div_ceil(self.side()), height.div_ceil(self.side()))
    }
}

impl std::fmt::Display for TileSize {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{0}×{0}", self.side())
    }
}

pub use gaussians::{Gaussians, sh_coeffs};
pub use rasterizer::{
    GpuGaussians, GpuGradients, HostGradients, RadiusTracking, Rasterizer, RenderOutput, RenderSettings,
};
