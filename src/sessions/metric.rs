//! Metric scale from a reference: a coarse Sim(3) from a reference trajectory (Umeyama on the camera
//! centres), then a regularised Sim(3) ICP of our sparse points onto a reference cloud (LiDAR-VGGT's fine
//! alignment with a bounding-box scale prior).
//!
//! **Bounding-box scale prior** ([`bounding_box_scale_prior`]). When our points and the reference cloud
//! cover the same part of the scene, the ratio of their extents is a coarse, correspondence-free estimate of
//! the scale: `s_box = diag(box(reference)) / diag(box(source))`. The box diagonal is taken from second
//! moments, `diag = √(12·tr Σ)` (exact for a uniformly filled box, whose side `a` has variance `a²/12`), so
//! it does not depend on either cloud's orientation (an axis-aligned box of a square rotated by 4° is 7 %
//! larger; principal axes are arbitrary for isotropic clouds); the points farther from the centroid than
//! the 98th percentile are left out, so stray points do not count. The caller decides whether the clouds
//! cover the same region and passes the prior (or none) to the ICP.
//!
//! **ICP objective.** Each iteration matches every source point (moved by the current estimate
//! `T = (s_T, R_T, t_T)`) to its nearest reference point `q_i` (k-d tree), keeps the
//! [`IcpParams::trim_fraction`] closest matches (and only those within [`IcpParams::max_distance`] when set),
//! and solves for the increment `(s, R, t)` minimising
//!
//! `E = Σ |s·R·p_i + t − q_i|² + λ·N·σ_p²·(s − s_box / s_T)²`
//!
//! with `p_i` the moved source points, `N` kept matches, `σ_p²` their variance and `λ` =
//! [`IcpParams::scale_prior_weight`]: the prior pulls the total scale `s·s_T` towards `s_box`, the
//! counterweight to ICP's tendency to shrink or swell a cloud that slides along a smooth surface. `R` is
//! Umeyama's rotation (it does not depend on `s`), `t = q̄ − s·R·p̄`, and `∂E/∂s = 0` gives the closed form
//!
//! `s = (D/σ_p² + λ·s_box/s_T) / (1 + λ)`, with `D = (1/N)·Σ (q_i − q̄)·R(p_i − p̄)`,
//!
//! the blend of the unregularised Umeyama scale `D/σ_p²` and the prior. A prior off by a factor `(1 + ε)`
//! biases the result by about `λ/(1 + λ)·ε`, hence the small default weight. The residual reported is the
//! RMS nearest-neighbour distance of all source points (and of the kept ones) after the final transform.

use anyhow::{Result, bail, ensure};
use nalgebra::Vector3;

use super::{Similarity3, compose};
use crate::geometry::umeyama::umeyama;
use crate::metrics::geometry::KdTree;

/// The Sim(3) taking our camera centres onto the reference trajectory's (matched by index), by Umeyama.
pub fn coarse_from_trajectory(ours: &[Vector3<f64>], reference: &[Vector3<f64>]) -> Result<Similarity3> {
    ensure!(
        ours.len() == reference.len(),
        "reference trajectory: {} of our centres but {} reference centres",
        ours.len(),
        reference.len()
    );
    match umeyama(ours, reference, true) {
        Some(sim) => Ok(sim),
        None => bail!(
            "reference trajectory: the {} matched camera centres are degenerate (fewer than 3, coincident or collinear)",
            ours.len()
        ),
    }
}

/// Settings of [`icp_sim3`].
#[derive(Clone, Debug)]
pub struct IcpParams {
    pub max_iterations: usize,
    /// Share of the closest matches kept each iteration (robust to partial overlap and outliers).
    pub trim_fraction: f64,
    /// Matches farther than this are dropped (reference units); `None` keeps all (trimming still applies).
    pub max_distance: Option<f64>,
    /// Weight λ of the scale prior (used when one is given).
    pub scale_prior_weight: f64,
    /// Stop when an iteration moves the points by less than this fraction of their spread.
    pub tolerance: f64,
}

impl Default for IcpParams {
    fn default() -> Self {
        IcpParams {
            max_iterations: 100,
            trim_fraction: 0.9,
            max_distance: None,
            scale_prior_weight: 0.2,
            tolerance: 1e-9,
        }
    }
}

/// The result of [`icp_sim3`].
#[derive(Clone, Debug)]
pub struct IcpResult {
    /// Source → reference, including the initial transform.
    pub transform: Similarity3,
    pub iterations: usize,
    /// RMS nearest-neighbour distance of all source points after alignment.
    pub rms_residual: f64,
    /// RMS distance of the kept (trimmed) matches after alignment.
    pub rms_inlier_residual: f64,
    /// Matches kept in the last iteration.
    pub inliers: usize,
}

/// The bounding-box diagonal from second moments, `√(12·tr Σ)`, of the points within the 98th percentile
/// of the distance to the centroid.
fn box_diagonal(points: &[Vector3<f64>]) -> f64 {
    let mean = points.iter().sum::<Vector3<f64>>() / points.len() as f64;
    let mut d2: Vec<f64> = points.iter().map(|p| (p - mean).norm_squared()).collect();
    let k = ((d2.len() - 1) as f64 * 0.98).round() as usize;
    let limit = *d2.select_nth_unstable_by(k, f64::total_cmp).1;
    let kept: Vec<&Vector3<f64>> = points
        .iter()
        .filter(|p| (*p - mean).norm_squared() <= limit)
        .collect();
    let centre = kept.iter().copied().sum::<Vector3<f64>>() / kept.len() as f64;
    let trace = kept.iter().map(|p| (*p - centre).norm_squared()).sum::<f64>() / kept.len() as f64;
    (12.0 * trace).sqrt()
}

/// The bounding-box scale prior `diag(box(reference)) / diag(box(source))` (see the module documentation).
pub fn bounding_box_scale_prior(source: &[Vector3<f64>], reference: &[Vector3<f64>]) -> Result<f64> {
    ensure!(
        source.len() >= 3 && reference.len() >= 3,
        "a bounding-box scale prior needs at least 3 points per cloud"
    );
    let (ours, theirs) = (box_diagonal(source), box_diagonal(reference));
    ensure!(
        ours > 0.0 && theirs > 0.0 && ours.is_finite() && theirs.is_finite(),
        "a bounding-box scale prior needs clouds with an extent (got diagonals {ours} and {theirs})"
    );
    Ok(theirs / ours)
}

/// Matches of `moved` points to the reference, trimmed: `(source index, reference index, distance²)`.
fn matches(moved: &[Vector3<f64>], tree: &KdTree, params: &IcpParams) -> Vec<(usize, usize, f64)> {
    use rayon::prelude::*;
    let mut m: Vec<(usize, usize, f64)> = moved
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            let (j, d2) = tree.nearest(p).expect("reference cloud is not empty");
            (i, j, d2)
        })
        .collect();
    if let Some(limit) = params.max_distance {
        m.retain(|x| x.2 <= limit * limit);
    }
    let keep = ((m.len() as f64 * params.trim_fraction.clamp(0.0, 1.0)).ceil() as usize).min(m.len());
    if keep < m.len() {
        m.select_nth_unstable_by(keep, |a, b| a.2.total_cmp(&b.2));
        m.truncate(keep);
    }
    m
}

/// Sim(3) ICP of `source` onto the points of `reference` from `initial`, regularised towards the total scale
/// `scale_prior` when given (see the module documentation).
pub fn icp_sim3(
    source: &[Vector3<f64>],
    reference: &KdTree,
    initial: &Similarity3,
    scale_prior: Option<f64>,
    params: &IcpParams,
) -> Result<IcpResult> {
    if let Some(prior) = scale_prior {
        ensure!(
            prior.is_finite() && prior > 0.0,
            "ICP: the scale prior {prior} is not positive"
        );
    }
    ensure!(
        source.len() >= 3,
        "ICP needs at least 3 source points, got {}",
        source.len()
    );
    ensure!(
        reference.len() >= 3,
        "ICP needs at least 3 reference points, got {}",
        reference.len()
    );
    ensure!(
        source.iter().all(|p| p.iter().all(|v| v.is_finite())),
        "ICP: the source points are not all finite"
    );
    let mut transform = *initial;
    let mut iterations = 0;
    let spread = box_diagonal(source).max(1e-300);
    let mut kept = 0;
    for _ in 0..params.max_iterations {
        iterations += 1;
        let moved: Vec<Vector3<f64>> = source.iter().map(|p| transform.transform_point(p)).collect();
        let m = matches(&moved, reference, params);
        ensure!(
            m.len() >= 3,
            "ICP: only {} matches within the distance limit",
            m.len()
        );
        kept = m.len();
        let p: Vec<Vector3<f64>> = m.iter().map(|x| moved[x.0]).collect();
        let q: Vec<Vector3<f64>> = m.iter().map(|x| reference.points()[x.1]).collect();
        let Some(rigid) = umeyama(&p, &q, false) else {
            bail!(
                "ICP: the {} matched points are degenerate (collinear or coincident)",
                m.len()
            );
        };
        let n = p.len() as f64;
        let (mean_p, mean_q) = (
            p.iter().sum::<Vector3<f64>>() / n,
            q.iter().sum::<Vector3<f64>>() / n,
        );
        let variance = p.iter().map(|x| (x - mean_p).norm_squared()).sum::<f64>() / n;
        let d = p
            .iter()
            .zip(&q)
            .map(|(a, b)| (b - mean_q).dot(&(rigid.rotation * (a - mean_p))))
            .sum::<f64>()
            / n;
        let scale = match scale_prior {
            Some(prior) => {
                let lambda = params.scale_prior_weight;
                (d / variance + lambda * prior / transform.scale) / (1.0 + lambda)
            }
            None => d / variance,
        };
        ensure!(
            scale.is_finite() && scale > 0.0,
            "ICP: the scale update is not positive ({scale})"
        );
        let step = Similarity3 {
            scale,
            rotation: rigid.rotation,
            translation: mean_q - scale * rigid.rotation * mean_p,
        };
        transform = compose(&step, &transform);
        let motion = p
            .iter()
            .map(|x| (step.transform_point(x) - x).norm())
            .fold(0.0, f64::max);
        if motion < params.tolerance * spread * transform.scale {
            break;
        }
    }
    transform.rotation = crate::geometry::rotation::orthonormalize(&transform.rotation);
    let moved: Vec<Vector3<f64>> = source.iter().map(|p| transform.transform_point(p)).collect();
    let all: Vec<f64> = moved.iter().map(|p| reference.nearest(p).unwrap().1).collect();
    let rms_residual = (all.iter().sum::<f64>() / all.len() as f64).sqrt();
    let m = matches(&moved, reference, params);
    let rms_inlier_residual = (m.iter().map(|x| x.2).sum::<f64>() / m.len().max(1) as f64).sqrt();
    Ok(IcpResult {
        transform,
        iterations,
        rms_residual,
        rms_inlier_residual,
        inliers: kept,
    })
}
