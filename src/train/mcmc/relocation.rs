//! Relocation and growth, planned on the host: which rows become copies of which, and the sources' new
//! opacities and scales (the formula of the [module doc](super)).

use rand::RngExt;

use super::{GROWTH, MAX_RELOCATION_RATIO, MIN_OPACITY};
use crate::render::gaussians::{logit, sigmoid};

/// `C(n, k)` for `n, k < MAX_RELOCATION_RATIO`.
pub fn binomial_table() -> Vec<Vec<f64>> {
    let n = MAX_RELOCATION_RATIO;
    let mut table = vec![vec![0.0; n]; n];
    for i in 0..n {
        table[i][0] = 1.0;
        for k in 1..=i {
            table[i][k] = table[i - 1][k - 1] + if k < i { table[i - 1][k] } else { 0.0 };
        }
    }
    table
}

/// The relocated opacity and the factor on the scales for a Gaussian of opacity `o` shared by `n` copies
/// (`n` clamped to [1, 51]).
pub fn relocated_opacity_and_scale(o: f64, n: usize, binomial: &[Vec<f64>]) -> (f64, f64) {
    let n = n.clamp(1, MAX_RELOCATION_RATIO);
    let eps = f64::from(f32::EPSILON);
    let new_o = (1.0 - (1.0 - o).powf(1.0 / n as f64)).clamp(f64::from(MIN_OPACITY), 1.0 - eps);
    let mut denom = 0.0;
    for i in 1..=n {
        for (k, &choose) in binomial[i - 1].iter().enumerate().take(i) {
            let sign = if k % 2 == 0 { 1.0 } else { -1.0 };
            denom += choose * sign * new_o.powi(k as i32 + 1) / ((k + 1) as f64).sqrt();
        }
    }
    (new_o, o / denom)
}

/// A source's new values, after relocation or growth.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SourceUpdate {
    pub index: u32,
    pub raw_opacity: f32,
    /// Added to each of the three log-scales: `ln(o/d)`.
    pub log_scale_delta: f32,
}

/// What one relocation or one growth does to the rows.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RelocationPlan {
    pub sources: Vec<SourceUpdate>,
    /// `(dst, src)`: row `dst` becomes a copy of the updated row `src`.
    pub copies: Vec<(u32, u32)>,
    /// Whether the destinations are new rows (growth: zero moments) or dead ones (keep their moments).
    pub appended: bool,
}

/// Samples `count` indices with replacement, with probability proportional to `weights`.
pub(super) fn multinomial(weights: &[(u32, f64)], count: usize, rng: &mut impl rand::Rng) -> Vec<u32> {
    let mut cdf = Vec::with_capacity(weights.len());
    let mut total = 0.0;
    for &(_, w) in weights {
        total += w.max(0.0);
        cdf.push(total);
    }
    (0..count)
        .map(|_| {
            let r = rng.random::<f64>() * total;
            let k = cdf.partition_point(|&c| c <= r).min(weights.len() - 1);
            weights[k].0
        })
        .collect()
}

/// Turns sampled sources into updates of those sources (with `opacities` updated in place).
fn plan_from_samples(
    sampled: &[u32],
    destinations: impl Iterator<Item = u32>,
    opacities: &mut [f64],
    binomial: &[Vec<f64>],
    appended: bool,
) -> RelocationPlan {
    let mut counts = std::collections::BTreeMap::<u32, usize>::new();
    for &s in sampled {
        *counts.entry(s).or_default() += 1;
    }
    let sources = counts
        .iter()
        .map(|(&index, &times)| {
            let (new_o, factor) = relocated_opacity_and_scale(opacities[index as usize], times + 1, binomial);
            opacities[index as usize] = new_o;
            SourceUpdate {
                index,
                raw_opacity: logit(new_o) as f32,
                log_scale_delta: factor.ln() as f32,
            }
        })
        .collect();
    let copies: Vec<(u32, u32)> = destinations.zip(sampled.iter().copied()).collect();
    for &(dst, src) in &copies {
        if (dst as usize) < opacities.len() {
            opacities[dst as usize] = opacities[src as usize];
        }
    }
    RelocationPlan {
        sources,
        copies,
        appended,
    }
}

/// Relocates the dead Gaussians onto live ones sampled ∝ opacity. `opacities` (σ of the raw values) is
/// updated to the result. `None` when nothing is dead or nothing is alive.
pub fn plan_relocation(opacities: &mut [f64], rng: &mut impl rand::Rng) -> Option<RelocationPlan> {
    let dead: Vec<u32> = (0..opacities.len() as u32)
        .filter(|&i| {
            // NaN opacities count as dead.
            let o = opacities[i as usize];
            o.is_nan() || o <= f64::from(MIN_OPACITY)
        })
        .collect();
    let alive: Vec<(u32, f64)> = (0..opacities.len() as u32)
        .filter(|&i| opacities[i as usize] > f64::from(MIN_OPACITY))
        .map(|i| (i, opacities[i as usize]))
        .collect();
    if dead.is_empty() || alive.is_empty() {
        return None;
    }
    let sampled = multinomial(&alive, dead.len(), rng);
    Some(plan_from_samples(
        &sampled,
        dead.into_iter(),
        opacities,
        &binomial_table(),
        false,
    ))
}

/// Grows by 5 % (up to `cap`): new rows copy sources sampled ∝ opacity among all Gaussians. Returns the
/// plan and the new count; `opacities` is extended to it.
pub fn plan_growth(opacities: &mut Vec<f64>, cap: usize, rng: &mut impl rand::Rng) -> Option<RelocationPlan> {
    let n = opacities.len();
    let target = cap.min((GROWTH * n as f64).floor() as usize);
    if target <= n {
        return None;
    }
    let weights: Vec<(u32, f64)> = opacities
        .iter()
        .enumerate()
        .map(|(i, &o)| (i as u32, if o.is_finite() { o } else { 0.0 }))
        .collect();
    if weights.iter().all(|&(_, w)| w <= 0.0) {
        return None;
    }
    let sampled = multinomial(&weights, target - n, rng);
    opacities.resize(target, 0.0);
    Some(plan_from_samples(
        &sampled,
        n as u32..target as u32,
        opacities,
        &binomial_table(),
        true,
    ))
}

/// σ of raw opacities, in f64.
pub fn opacities_of(raw: &[f32]) -> Vec<f64> {
    raw.iter().map(|&r| sigmoid(f64::from(r))).collect()
}

/// The footprint past which a Gaussian is relocated as if it were dead. A splat far larger than the
/// scene, or one that covers most of a training image, costs every render that sees it (its tiles) and
/// MCMC's scale regulariser alone does not stop a few from growing; 3DGS prunes the same two ways (world
/// size against the scene's extent, screen radius). Relocating instead of pruning keeps MCMC's count and
/// its opacity-preserving split of the sources.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FootprintBounds {
    /// Largest axis scale (σ), world units.
    pub max_world_scale: f32,
    /// Largest screen radius over the renders since the last refinement, pixels.
    pub max_screen_radius: u32,
}

/// What one refinement did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RefineReport {
    /// Dead Gaussians moved onto live ones (the oversized included).
    pub relocated: usize,
    /// Of those, the ones relocated for their footprint.
    pub oversized: usize,
    pub added: usize,
}

/// Marks the Gaussians past `bounds` dead in `opacities` (so relocation moves them and samples no copy
/// from them). Returns how many there were.
pub fn mark_oversized(
    opacities: &mut [f64],
    log_scales: &[f32],
    screen_radii: &[u32],
    bounds: &FootprintBounds,
) -> usize {
    let log_bound = bounds.max_world_scale.ln();
    let mut marked = 0;
    for (i, o) in opacities.iter_mut().enumerate() {
        let largest = log_scales[3 * i..3 * i + 3]
            .iter()
            .copied()
            .fold(f32::MIN, f32::max);
        let oversized = largest > log_bound || screen_radii[i] > bounds.max_screen_radius;
        if oversized && *o > f64::from(MIN_OPACITY) {
            *o = 0.0;
            marked += 1;
        }
    }
    marked
}
