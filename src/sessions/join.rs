//! Joining a session to the growing map by a Sim(3) from the cameras they share (LiDAR-VGGT's session
//! alignment).
//!
//! Given the shared cameras' poses in the map frame and in the session frame, the similarity
//! `x_map = s·R·x_session + t` is found in four steps:
//!
//! 1. **Linearity.** The PCA eigenvalues `λ1 ≥ λ2 ≥ λ3` of the shared centres (session frame) give the
//!    linearity score `(√λ1 − √λ2) / √λ1` on the standard deviations along the principal axes (0 for an
//!    isotropic spread, 1 for points on a line; a 60° arc scores about 0.8). Above
//!    [`JoinParams::linearity_threshold`] the trajectory is near-linear: Umeyama's rotation about the line is
//!    then fixed only by noise.
//! 2. **Scale (RANSAC over pairs).** Every pair `(a, b)` of shared cameras gives a scale estimate
//!    `s_ab = |c_map_a − c_map_b| / |c_ses_a − c_ses_b|`. Our reading of LiDAR-VGGT's *linearity-aware
//!    sampling*: pairs whose session baseline is below [`JoinParams::min_baseline_fraction`] of the largest
//!    are never drawn (their ratio is mostly noise); on near-linear trajectories the distances are measured
//!    along each frame's principal axis (the perpendicular part is noise there) and pairs are drawn with
//!    probability proportional to their baseline, so the long pairs that fix the scale along the line
//!    dominate; otherwise pairs are drawn uniformly. A hypothesis is one pair's `s_ab`; its inliers are the
//!    pairs with `|ln s_ab − ln s| <` [`JoinParams::scale_tolerance`]; the best hypothesis (most inliers) is
//!    refined as the baseline-weighted mean of the inliers' `ln s_ab`. A camera is an inlier when it is in
//!    at least half as many inlier pairs as the best-supported camera (a bad camera spoils all its pairs,
//!    while a good one agrees with every other good one).
//! 3. **Rotation**, over the inlier cameras: Umeyama's (`crate::geometry::umeyama`) when the trajectory is
//!    not near-linear, else the mean of the relative rotations `R_map_i · R_session_iᵀ` (camera-to-world
//!    rotations) projected back onto SO(3) by SVD.
//! 4. **Translation** `t = mean(c_map) − s·R·mean(c_session)` over the inlier cameras.

use crate::geometry::Pose;
use anyhow::{Result, bail, ensure};
use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use rand::{RngExt, SeedableRng};

use super::Similarity3;
use crate::geometry::rotation::orthonormalize;
use crate::geometry::umeyama::umeyama;

/// Settings of [`join_session`].
#[derive(Clone, Debug)]
pub struct JoinParams {
    /// Linearity score `(√λ1 − √λ2)/√λ1` above which the trajectory counts as near-linear.
    pub linearity_threshold: f64,
    /// RANSAC hypotheses drawn.
    pub ransac_iterations: usize,
    /// Inlier threshold on `|ln s_ab − ln s|` (0.05 ≈ 5 %).
    pub scale_tolerance: f64,
    /// Pairs with a session baseline below this fraction of the largest baseline are not used.
    pub min_baseline_fraction: f64,
    /// Seed of the RANSAC sampler (runs are reproducible).
    pub seed: u64,
}

impl Default for JoinParams {
    fn default() -> Self {
        JoinParams {
            linearity_threshold: 0.9,
            ransac_iterations: 200,
            scale_tolerance: 0.05,
            min_baseline_fraction: 0.1,
            seed: 0x5e55_1015,
        }
    }
}

/// The result of [`join_session`].
#[derive(Clone, Debug)]
pub struct Join {
    /// Session frame → map frame.
    pub transform: Similarity3,
    /// The linearity score of the shared centres.
    pub linearity: f64,
    /// Whether the near-linear rule (mean relative rotation) chose the rotation.
    pub linear: bool,
    /// Per shared camera, whether the scale RANSAC kept it.
    pub inlier_cameras: Vec<bool>,
    /// Pairs that support the scale, and pairs that were eligible.
    pub scale_inlier_pairs: usize,
    pub scale_pairs: usize,
    /// RMS distance between the inliers' map centres and their transformed session centres.
    pub rms_centre_error: f64,
}

/// The linearity score `(√λ1 − √λ2)/√λ1` of a point set from its PCA eigenvalues (the standard deviations
/// along the principal axes, as in the eigenvalue features of Demantké et al. 2011), and its principal axis.
/// `None` for fewer than two points or when they all coincide.
pub fn linearity(points: &[Vector3<f64>]) -> Option<(f64, Vector3<f64>)> {
    if points.len() < 2 {
        return None;
    }
    let mean = points.iter().sum::<Vector3<f64>>() / points.len() as f64;
    let covariance = points
        .iter()
        .map(|p| (p - mean) * (p - mean).transpose())
        .sum::<Matrix3<f64>>()
        / points.len() as f64;
    let eigen = SymmetricEigen::new(covariance);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eigen.eigenvalues[b].total_cmp(&eigen.eigenvalues[a]));
    let (l1, l2) = (eigen.eigenvalues[order[0]], eigen.eigenvalues[order[1]].max(0.0));
    if l1.is_nan() || l1 <= 1e-300 {
        return None;
    }
    let (s1, s2) = (l1.sqrt(), l2.sqrt());
    Some(((s1 - s2) / s1, eigen.eigenvectors.column(order[0]).into_owned()))
}

/// The outcome of [`ransac_scale`].
#[derive(Clone, Debug)]
pub struct ScaleEstimate {
    pub scale: f64,
    pub inlier_pairs: usize,
    pub pairs: usize,
    /// Per point, whether it is in at least half as many inlier pairs as the best-supported point.
    pub inlier_points: Vec<bool>,
}

/// The scale `s` with `|map_a − map_b| ≈ s·|session_a − session_b|` by RANSAC over pairs (see the module
/// documentation). `linear` switches on the near-linear sampling: distances along each frame's principal
/// axis and baseline-weighted draws. `None` when no pair has a usable baseline.
pub fn ransac_scale(
    map: &[Vector3<f64>],
    session: &[Vector3<f64>],
    linear: bool,
    params: &JoinParams,
) -> Option<ScaleEstimate> {
    let n = map.len().min(session.len());
    let axes = if linear {
        Some((linearity(&map[..n])?.1, linearity(&session[..n])?.1))
    } else {
        None
    };
    let distance = |points: &[Vector3<f64>], a: usize, b: usize, axis: Option<Vector3<f64>>| match axis {
        Some(axis) => (points[a] - points[b]).dot(&axis).abs(),
        None => (points[a] - points[b]).norm(),
    };
    // (a, b, baseline in the session frame, ln s_ab)
    let mut pairs = Vec::new();
    for a in 0..n {
        for b in a + 1..n {
            let ds = distance(session, a, b, axes.map(|x| x.1));
            let dm = distance(map, a, b, axes.map(|x| x.0));
            if ds > 0.0 && dm > 0.0 && ds.is_finite() && dm.is_finite() {
                pairs.push((a, b, ds, (dm / ds).ln()));
            }
        }
    }
    let longest = pairs.iter().map(|p| p.2).fold(0.0, f64::max);
    pairs.retain(|p| p.2 >= params.min_baseline_fraction * longest);
    if pairs.is_empty() {
        return None;
    }
    let weights: Vec<f64> = pairs.iter().map(|p| if linear { p.2 } else { 1.0 }).collect();
    let total: f64 = weights.iter().sum();
    let mut rng = rand::rngs::StdRng::seed_from_u64(params.seed);
    let inliers_of = |log_scale: f64| -> Vec<bool> {
        pairs
            .iter()
            .map(|p| (p.3 - log_scale).abs() < params.scale_tolerance)
            .collect()
    };
    let mut best: Option<(usize, f64)> = None;
    for _ in 0..params.ransac_iterations.max(1) {
        let mut pick = rng.random_range(0.0..total);
        let mut k = 0;
        while k + 1 < pairs.len() && pick >= weights[k] {
            pick -= weights[k];
            k += 1;
        }
        let count = inliers_of(pairs[k].3).iter().filter(|&&i| i).count();
        if best.is_none_or(|(c, _)| count > c) {
            best = Some((count, pairs[k].3));
        }
    }
    let (_, hypothesis) = best?;
    let inliers = inliers_of(hypothesis);
    let (mut sum, mut weight) = (0.0, 0.0);
    for (p, _) in pairs.iter().zip(&inliers).filter(|(_, i)| **i) {
        sum += p.2 * p.3;
        weight += p.2;
    }
    let scale = (sum / weight).exp();
    let mut good = vec![0usize; n];
    for (p, _) in pairs.iter().zip(&inliers).filter(|(_, i)| **i) {
        good[p.0] += 1;
        good[p.1] += 1;
    }
    let most = good.iter().copied().max().unwrap_or(0);
    Some(ScaleEstimate {
        scale,
        inlier_pairs: inliers.iter().filter(|&&i| i).count(),
        pairs: pairs.len(),
        inlier_points: (0..n).map(|c| good[c] > 0 && 2 * good[c] >= most).collect(),
    })
}

/// The Sim(3) taking the session frame onto the map frame from the poses of the cameras both hold
/// (`map[i]` and `session[i]` are the same image). Needs at least two shared cameras (three when the
/// trajectory is not near-linear).
pub fn join_session(map: &[Pose], session: &[Pose], params: &JoinParams) -> Result<Join> {
    ensure!(
        map.len() == session.len(),
        "joining a session: {} map poses but {} session poses for the shared cameras",
        map.len(),
        session.len()
    );
    ensure!(
        map.len() >= 2,
        "joining a session needs at least 2 shared cameras, got {}",
        map.len()
    );
    let map_centres: Vec<Vector3<f64>> = map.iter().map(|p| p.centre()).collect();
    let session_centres: Vec<Vector3<f64>> = session.iter().map(|p| p.centre()).collect();
    let Some((score, _)) = linearity(&session_centres) else {
        bail!("joining a session: the shared cameras' centres all coincide in the session frame");
    };
    let linear = score > params.linearity_threshold;
    let Some(scale) = ransac_scale(&map_centres, &session_centres, linear, params) else {
        bail!("joining a session: no pair of shared cameras has a usable baseline to fix the scale");
    };
    let keep: Vec<usize> = (0..map.len()).filter(|&i| scale.inlier_points[i]).collect();
    ensure!(
        keep.len() >= 2,
        "joining a session: only {} camera(s) agree on the scale",
        keep.len()
    );
    let pick = |v: &[Vector3<f64>]| keep.iter().map(|&i| v[i]).collect::<Vec<_>>();
    let (kept_map, kept_session) = (pick(&map_centres), pick(&session_centres));
    let rotation = if linear {
        let sum: Matrix3<f64> = keep
            .iter()
            .map(|&i| map[i].camera_to_world_rotation() * session[i].camera_to_world_rotation().transpose())
            .sum();
        orthonormalize(&sum)
    } else {
        match umeyama(&kept_session, &kept_map, true) {
            Some(sim) => sim.rotation,
            None => bail!(
                "joining a session: the {} inlier shared centres are degenerate for Umeyama",
                keep.len()
            ),
        }
    };
    let n = keep.len() as f64;
    let mean_map = kept_map.iter().sum::<Vector3<f64>>() / n;
    let mean_session = kept_session.iter().sum::<Vector3<f64>>() / n;
    let transform = Similarity3 {
        scale: scale.scale,
        rotation,
        translation: mean_map - scale.scale * rotation * mean_session,
    };
    let rms = (kept_map
        .iter()
        .zip(&kept_session)
        .map(|(m, s)| (transform.transform_point(s) - m).norm_squared())
        .sum::<f64>()
        / n)
        .sqrt();
    Ok(Join {
        transform,
        linearity: score,
        linear,
        inlier_cameras: scale.inlier_points,
        scale_inlier_pairs: scale.inlier_pairs,
        scale_pairs: scale.pairs,
        rms_centre_error: rms,
    })
}

/// Joins sessions one after another into a growing map. `sessions[k]` lists `(image, pose in session k's
/// frame)`; the first session defines the map frame; each later session is joined on the images it shares with the
/// map (whose pose is the one of the first session that placed them). Returns each session's
/// session → map transform and join report (`None` for the first).
pub fn chain_sessions(
    sessions: &[Vec<(usize, Pose)>],
    params: &JoinParams,
) -> Result<Vec<(Similarity3, Option<Join>)>> {
    let mut placed: std::collections::HashMap<usize, Pose> = std::collections::HashMap::new();
    let mut out = Vec::with_capacity(sessions.len());
    for (k, session) in sessions.iter().enumerate() {
        let (transform, join) = if k == 0 {
            (Similarity3::identity(), None)
        } else {
            let shared: Vec<(Pose, Pose)> = session
                .iter()
                .filter_map(|(image, pose)| placed.get(image).map(|m| (*m, *pose)))
                .collect();
            let (map, local): (Vec<Pose>, Vec<Pose>) = shared.into_iter().unzip();
            let join = join_session(&map, &local, params).map_err(|e| e.context(format!("session {k}")))?;
            (join.transform, Some(join))
        };
        for (image, pose) in session {
            placed
                .entry(*image)
                .or_insert_with(|| pose.transformed(&transform));
        }
        out.push((transform, join));
    }
    Ok(out)
}
