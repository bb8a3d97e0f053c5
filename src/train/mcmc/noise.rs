//! The position noise's random numbers and displacement, evaluated on the host exactly as the noise
//! kernel draws them (the tests compare the two).

use super::{NOISE_GATE_K, NOISE_GATE_T};
use crate::render::gaussians::sigmoid;

/// The PCG hash of the noise kernel.
pub fn pcg(v: u32) -> u32 {
    let state = v.wrapping_mul(747_796_405).wrapping_add(2_891_336_453);
    let word = ((state >> ((state >> 28) + 4)) ^ state).wrapping_mul(277_803_737);
    (word >> 22) ^ word
}

fn uniform01(h: u32) -> f32 {
    ((h >> 8) as f32 + 1.0) / 16_777_216.0
}

/// The three standard normals the noise kernel draws for Gaussian `index` (same hash and Box–Muller).
pub fn standard_normals(seed: u32, index: u32) -> [f32; 3] {
    let base = pcg(seed ^ pcg(index));
    let h0 = pcg(base);
    let h1 = pcg(h0);
    let h2 = pcg(h1);
    let h3 = pcg(h2);
    let tau = std::f32::consts::TAU;
    let r0 = (-2.0 * uniform01(h0).ln()).sqrt();
    let r1 = (-2.0 * uniform01(h2).ln()).sqrt();
    let (a0, a1) = (tau * uniform01(h1), tau * uniform01(h3));
    [r0 * a0.cos(), r0 * a0.sin(), r1 * a1.cos()]
}

/// The noise step's seed for training step `step` of a run seeded `seed`.
pub fn noise_seed(seed: u64, step: u64) -> u32 {
    pcg((seed as u32) ^ pcg(step as u32 ^ pcg((seed >> 32) as u32)))
}

/// CPU evaluation of the noise displacement `Σ·ε·σ(−k(o − t))·scale` of one Gaussian, in f64.
pub fn noise_displacement(
    log_scale: [f32; 3],
    quat: [f32; 4],
    raw_opacity: f32,
    eps: [f32; 3],
    scale: f64,
) -> [f64; 3] {
    let q = nalgebra::Vector4::from(quat.map(f64::from));
    let r = crate::render::reference::quat_to_rotation(&q.normalize());
    let s2: Vec<f64> = log_scale.iter().map(|&l| (2.0 * f64::from(l)).exp()).collect();
    let o = sigmoid(f64::from(raw_opacity));
    let gate = 1.0 / (1.0 + (f64::from(NOISE_GATE_K) * (o - f64::from(NOISE_GATE_T))).exp());
    let e: Vec<f64> = eps.iter().map(|&v| f64::from(v) * gate * scale).collect();
    let mut out = [0.0; 3];
    for (a, out_a) in out.iter_mut().enumerate() {
        for b in 0..3 {
            let sigma_ab: f64 = (0..3).map(|k| r[(a, k)] * s2[k] * r[(b, k)]).sum();
            *out_a += sigma_ab * e[b];
        }
    }
    out
}
