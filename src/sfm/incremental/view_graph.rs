//! Stages 1 and 2 of the mapper: the view graph's rotations (grown along agreeing edges, then robustly
//! averaged) and the pairs that agree with them, including candidates re-verified with the averaged
//! rotations held fixed.

use anyhow::{Result, bail};
use nalgebra::{Matrix3, Vector2};
use rayon::prelude::*;

use super::IncrementalOptions;
use crate::features::matching::PairMatches;
use crate::geometry::ransac::RansacParams;
use crate::geometry::rotation::{
    GrowParams, RelativeRotation, RotationAveragingParams, grow_rotations, refine_rotations, rotation_angle,
};
use crate::geometry::two_view::translation_from_known_rotation;
use crate::sfm::{GraphStats, ImageObservations, Reconstruction, VerifiedPair};

/// The view graph after rotation averaging.
pub struct ViewGraph<'a> {
    /// The verified pairs with enough inliers to be edges.
    pub edges: Vec<&'a VerifiedPair>,
    /// Per image: reached by rotation growth from the main group.
    pub in_main: Vec<bool>,
    /// Per image: the averaged world-to-camera rotation.
    pub averaged: Vec<Option<Matrix3<f64>>>,
    pub stats: GraphStats,
}

/// Initial rotations by growth along agreeing edges (most two-view geometries of a wide-baseline set can
/// be wrong, and often mutually consistent), then robust averaging over the edges that agree. Errors when
/// no pair has `min_pair_inliers` matches or no edge agrees with the others.
pub fn average_rotations<'a>(
    images: &[ImageObservations],
    pairs: &'a [VerifiedPair],
    options: &IncrementalOptions,
) -> Result<ViewGraph<'a>> {
    let n = images.len();
    let edges: Vec<&VerifiedPair> = pairs
        .iter()
        .filter(|p| p.i < n && p.j < n && p.i != p.j && p.matches.len() >= options.min_pair_inliers)
        .collect();
    if edges.is_empty() {
        bail!(
            "no two images overlap: no pair has {} or more verified matches (images: {})",
            options.min_pair_inliers,
            images
                .iter()
                .map(|im| im.name.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    let relative_all: Vec<RelativeRotation> = edges
        .iter()
        .map(|p| RelativeRotation {
            i: p.i,
            j: p.j,
            rotation: p.rotation,
            weight: p.matches.len() as f64,
        })
        .collect();
    let grow = GrowParams {
        max_disagreement_deg: options.max_loop_error_deg,
        allow_single_edges: true,
    };
    let (grown, agree) = grow_rotations(n, &relative_all, &grow);
    let in_main: Vec<bool> = grown.iter().map(|r| r.is_some()).collect();
    let agreeing: Vec<&VerifiedPair> = edges
        .iter()
        .zip(&agree)
        .filter(|(_, k)| **k)
        .map(|(e, _)| *e)
        .collect();
    if agreeing.is_empty() {
        bail!("no image pair has a relative rotation consistent with the others");
    }
    let stats = GraphStats {
        verified_pairs: pairs.len(),
        edges: edges.len(),
        loop_consistent_edges: agreeing.len(),
        component_images: in_main.iter().filter(|&&m| m).count(),
        ..GraphStats::default()
    };
    let mut weight = vec![0.0; n];
    for p in &agreeing {
        weight[p.i] += p.matches.len() as f64;
        weight[p.j] += p.matches.len() as f64;
    }
    let root = (0..n).max_by(|&a, &b| weight[a].total_cmp(&weight[b])).unwrap();
    let relative: Vec<RelativeRotation> = agreeing
        .iter()
        .map(|p| RelativeRotation {
            i: p.i,
            j: p.j,
            rotation: p.rotation,
            weight: (p.matches.len() as f64).sqrt(),
        })
        .collect();
    let averaged = refine_rotations(n, &relative, grown, root, &RotationAveragingParams::default());
    Ok(ViewGraph {
        edges,
        in_main,
        averaged,
        stats,
    })
}

impl ViewGraph<'_> {
    /// Every edge that agrees with the averaged rotations, including those the loop filter could not
    /// confirm, then the candidates re-verified with the averaged rotations; with the graph's
    /// statistics so far.
    pub fn consistent_pairs(
        &self,
        images: &[ImageObservations],
        candidates: &[PairMatches],
        focal_prior: f64,
        options: &IncrementalOptions,
    ) -> (Vec<VerifiedPair>, GraphStats) {
        let n = images.len();
        let averaged = &self.averaged;
        let agrees = |p: &VerifiedPair| match (averaged[p.i], averaged[p.j]) {
            (Some(ri), Some(rj)) => {
                rotation_angle(&(rj * ri.transpose()), &p.rotation).to_degrees()
                    <= options.max_rotation_residual_deg
            }
            _ => false,
        };
        let mut consistent: Vec<VerifiedPair> = self
            .edges
            .iter()
            .filter(|p| agrees(p))
            .map(|p| (*p).clone())
            .collect();
        let known: std::collections::HashSet<(usize, usize)> =
            consistent.iter().map(|p| (p.i.min(p.j), p.i.max(p.j))).collect();
        let reverified: Vec<VerifiedPair> = candidates
            .par_iter()
            .filter(|(i, j, m)| {
                *i < n
                    && *j < n
                    && i != j
                    && m.len() >= options.min_reverified_inliers
                    && !known.contains(&((*i).min(*j), (*i).max(*j)))
            })
            .filter_map(|(i, j, m)| {
                let (ri, rj) = (averaged[*i]?, averaged[*j]?);
                reverify(
                    &images[*i],
                    &images[*j],
                    *i,
                    *j,
                    m,
                    &(rj * ri.transpose()),
                    focal_prior,
                    options,
                )
            })
            .collect();
        let stats = GraphStats {
            consistent_edges: consistent.len(),
            reverified_edges: reverified.len(),
            ..self.stats.clone()
        };
        consistent.extend(reverified);
        (consistent, stats)
    }

    /// Why each image without a pose in `reconstruction` was left out.
    pub fn unregistered_reasons(
        &self,
        reconstruction: &Reconstruction,
        consistent: &[VerifiedPair],
    ) -> Vec<Option<String>> {
        let mut linked = vec![false; self.in_main.len()];
        for p in consistent {
            linked[p.i] = true;
            linked[p.j] = true;
        }
        (0..self.in_main.len())
            .map(|i| {
                reconstruction.poses[i].is_none().then(|| {
                    if !self.in_main[i] {
                        "no verified overlap with the main group of images".to_string()
                    } else if !linked[i] {
                        "its pairs disagree with the averaged rotations".to_string()
                    } else {
                        "too few 2-D–3-D correspondences to register".to_string()
                    }
                })
            })
            .collect()
    }
}

/// pair with its inliers, or `None` when too few support a translation.
#[allow(clippy::too_many_arguments)]
fn reverify(
    a: &ImageObservations,
    b: &ImageObservations,
    i: usize,
    j: usize,
    m: &[(u32, u32)],
    rotation: &Matrix3<f64>,
    focal: f64,
    options: &IncrementalOptions,
) -> Option<VerifiedPair> {
    let pixel =
        |im: &ImageObservations, k: u32| im.keypoints.get(k as usize).map(|p| Vector2::new(p[0], p[1]));
    let mut pa = Vec::with_capacity(m.len());
    let mut pb = Vec::with_capacity(m.len());
    let mut kept = Vec::with_capacity(m.len());
    for &(ka, kb) in m {
        if let (Some(x), Some(y)) = (pixel(a, ka), pixel(b, kb)) {
            pa.push(x);
            pb.push(y);
            kept.push((ka, kb));
        }
    }
    let ka = [focal, focal, a.width as f64 / 2.0, a.height as f64 / 2.0];
    let kb = [focal, focal, b.width as f64 / 2.0, b.height as f64 / 2.0];
    let params = RansacParams {
        max_error_px: options.reverify_max_error_px,
        min_inliers: options.min_reverified_inliers,
        min_inlier_ratio: options.min_reverified_ratio,
        max_iterations: 300,
        seed: (i * 7919 + j) as u64,
        ..RansacParams::default()
    };
    let g = translation_from_known_rotation(&pa, &pb, ka, kb, rotation, &params)?;
    Some(VerifiedPair {
        i,
        j,
        matches: g.inliers.iter().map(|&k| kept[k]).collect(),
        rotation: *rotation,
        translation: g.translation,
        median_triangulation_angle_deg: g.median_triangulation_angle_deg,
    })
}

/// Another image and the putative matches with it, `(own keypoint, other keypoint)`.
pub type Partner = (usize, Vec<(u32, u32)>);

/// Per image, the putative matches with each other image: the candidate pairs' matches, else the verified
/// pairs' inliers, oriented `(own keypoint, other keypoint)`.
pub fn partner_matches(
    n: usize,
    verified: &[&VerifiedPair],
    candidates: &[PairMatches],
) -> Vec<Vec<Partner>> {
    let mut partners: Vec<Vec<Partner>> = vec![Vec::new(); n];
    let mut seen = std::collections::HashSet::new();
    let all = candidates
        .iter()
        .map(|(i, j, m)| (*i, *j, m))
        .chain(verified.iter().map(|p| (p.i, p.j, &p.matches)));
    for (i, j, m) in all {
        if i >= n || j >= n || i == j || !seen.insert((i.min(j), i.max(j))) {
            continue;
        }
        partners[i].push((j, m.clone()));
        partners[j].push((i, m.iter().map(|&(a, b)| (b, a)).collect()));
    }
    partners
}
