//! The Gaussian scene as plain host arrays: the layout every stage agrees on.
//!
//! Struct of arrays, f32, tightly packed, the same layout the GPU buffers use:
//! - `means[n]`: world position;
//! - `log_scales[n]`: natural log of the three axis scales;
//! - `quats[n]`: rotation quaternion `[w, x, y, z]`, not necessarily normalised (normalised when used);
//! - `raw_opacities[n]`: pre-sigmoid opacity, `o = 1 / (1 + e^(−raw))`;
//! - `sh[n · K · 3]` with `K = (sh_degree + 1)²`: coefficient-major, RGB innermost, so the value of
//!   coefficient `k`, channel `c` of Gaussian `i` is `sh[(i·K + k)·3 + c]`. Coefficient 0 is the DC term.

use serde::{Deserialize, Serialize};

/// Number of SH coefficients per colour channel for a degree.
pub const fn sh_coeffs(degree: u32) -> usize {
    ((degree + 1) * (degree + 1)) as usize
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Gaussians {
    pub sh_degree: u32,
    pub means: Vec<[f32; 3]>,
    pub log_scales: Vec<[f32; 3]>,
    pub quats: Vec<[f32; 4]>,
    pub raw_opacities: Vec<f32>,
    pub sh: Vec<f32>,
}

impl Gaussians {
    pub fn len(&self) -> usize {
        self.means.len()
    }

    pub fn is_empty(&self) -> bool {
        self.means.is_empty()
    }

    /// SH coefficients per channel stored for each Gaussian.
    pub fn sh_stride(&self) -> usize {
        sh_coeffs(self.sh_degree)
    }

    /// The Gaussians at `rows`, in that order.
    pub fn select(&self, rows: impl IntoIterator<Item = usize>) -> Gaussians {
        let k = self.sh_stride() * 3;
        let mut out = Gaussians {
            sh_degree: self.sh_degree,
            ..Default::default()
        };
        for i in rows {
            out.means.push(self.means[i]);
            out.log_scales.push(self.log_scales[i]);
            out.quats.push(self.quats[i]);
            out.raw_opacities.push(self.raw_opacities[i]);
            out.sh.extend_from_slice(&self.sh[i * k..(i + 1) * k]);
        }
        out
    }

    /// Checks that every array has the length `len()` implies.
    pub fn validate(&self) -> anyhow::Result<()> {
        let n = self.len();
        let k = self.sh_stride();
        anyhow::ensure!(self.sh_degree <= 3, "SH degree {} is above 3", self.sh_degree);
        anyhow::ensure!(
            self.log_scales.len() == n && self.quats.len() == n && self.raw_opacities.len() == n,
            "Gaussian arrays disagree in length: {} means, {} scales, {} quaternions, {} opacities",
            n,
            self.log_scales.len(),
            self.quats.len(),
            self.raw_opacities.len()
        );
        anyhow::ensure!(
            self.sh.len() == n * k * 3,
            "SH array holds {} values, expected {} ({} Gaussians × {} coefficients × 3)",
            self.sh.len(),
            n * k * 3,
            n,
            k
        );
        Ok(())
    }
}

/// The opacity of a pre-sigmoid `raw` opacity, `1 / (1 + e^(−raw))`, written so that neither branch
/// overflows.
pub fn sigmoid(raw: f64) -> f64 {
    if raw >= 0.0 {
        1.0 / (1.0 + (-raw).exp())
    } else {
        let e = raw.exp();
        e / (1.0 + e)
    }
}

/// The pre-sigmoid opacity of opacity `o` in (0, 1), the inverse of [`sigmoid`].
pub fn logit(o: f64) -> f64 {
    (o / (1.0 - o)).ln()
}

/// SH value that makes colour `rgb` in [0, 1] after the `+ 0.5` offset: `(rgb − 0.5) / Y₀₀`.
pub fn rgb_to_sh_dc(rgb: f32) -> f32 {
    (rgb - 0.5) / 0.282_094_8
}
