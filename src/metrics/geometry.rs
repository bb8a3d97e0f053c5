//! Geometry metrics of reconstructions: point clouds against a reference cloud, and depth maps.
//!
//! - **Accuracy**: mean distance from each predicted point to its nearest reference point.
//! - **Completeness**: mean distance from each reference point to its nearest predicted point.
//! - **Chamfer**: the mean of the two.
//! - **Colour** (coloured clouds): mean Euclidean RGB distance, colours in [0, 1] (so at most √3), between
//!   each point and its nearest neighbour in the other cloud, in each direction, and their mean.
//! - **Depth**: AbsRel `mean |d − d*| / d*` and δ < 1.25, the share of pixels with `max(d/d*, d*/d) < 1.25`,
//!   over the pixels that are valid (mask, finite, positive reference depth, finite predicted depth).
//!
//! Nearest neighbours come from [`KdTree`], an exact 3-D k-d tree (also used by the Sim(3) ICP of
//! `crate::sessions`).

use anyhow::{Result, bail, ensure};
use nalgebra::Vector3;
use serde::Serialize;

use crate::point_cloud::PointCloud;

/// An exact nearest-neighbour index over 3-D points: a balanced k-d tree split at the median of the axis of
/// largest spread, stored as a permutation of the point indices (the node of a range is its middle element).
#[derive(Clone, Debug)]
pub struct KdTree {
    points: Vec<Vector3<f64>>,
    /// Point indices in tree order.
    order: Vec<usize>,
    /// Split axis of the node at each position of `order`.
    axes: Vec<u8>,
}

impl KdTree {
    pub fn new(points: Vec<Vector3<f64>>) -> KdTree {
        let mut order: Vec<usize> = (0..points.len()).collect();
        let mut axes = vec![0u8; points.len()];
        build(&points, &mut order, &mut axes);
        KdTree { points, order, axes }
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The indexed points, in the order they were given.
    pub fn points(&self) -> &[Vector3<f64>] {
        &self.points
    }

    /// The index of the point nearest to `query` and its squared distance; `None` on an empty tree.
    pub fn nearest(&self, query: &Vector3<f64>) -> Option<(usize, f64)> {
        if self.points.is_empty() {
            return None;
        }
        let mut best = (usize::MAX, f64::INFINITY);
        self.search(0, self.order.len(), query, &mut best);
        Some(best)
    }

    fn search(&self, lo: usize, hi: usize, query: &Vector3<f64>, best: &mut (usize, f64)) {
        if lo >= hi {
            return;
        }
        let mid = lo + (hi - lo) / 2;
        let index = self.order[mid];
        let point = &self.points[index];
        let d2 = (point - query).norm_squared();
        if d2 < best.1 {
            *best = (index, d2);
        }
        let axis = self.axes[mid] as usize;
        let diff = query[axis] - point[axis];
        let (near, far) = if diff < 0.0 {
            ((lo, mid), (mid + 1, hi))
        } else {
            ((mid + 1, hi), (lo, mid))
        };
        self.search(near.0, near.1, query, best);
        if diff * diff < best.1 {
            self.search(far.0, far.1, query, best);
        }
    }
}

fn build(points: &[Vector3<f64>], order: &mut [usize], axes: &mut [u8]) {
    if order.len() <= 1 {
        return;
    }
    let mut lo = Vector3::repeat(f64::INFINITY);
    let mut hi = Vector3::repeat(f64::NEG_INFINITY);
    for &i in order.iter() {
        lo = lo.inf(&points[i]);
        hi = hi.sup(&points[i]);
    }
    let axis = (hi - lo).imax();
    let mid = order.len() / 2;
    order.select_nth_unstable_by(mid, |&a, &b| points[a][axis].total_cmp(&points[b][axis]));
    axes[mid] = axis as u8;
    let (left, right) = order.split_at_mut(mid);
    let (left_axes, right_axes) = axes.split_at_mut(mid);
    build(points, left, left_axes);
    build(points, &mut right[1..], &mut right_axes[1..]);
}

/// Point-cloud metrics of a prediction against a reference (distances in the clouds' units).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CloudMetrics {
    pub predicted_points: usize,
    pub reference_points: usize,
    pub accuracy: f64,
    pub completeness: f64,
    pub chamfer: f64,
    /// Mean RGB distance (colours in [0, 1]) from predicted points to their nearest reference point.
    pub colour_accuracy: f64,
    /// Mean RGB distance from reference points to their nearest predicted point.
    pub colour_completeness: f64,
    /// The mean of the two colour distances.
    pub colour_distance: f64,
}

/// Mean distance and mean colour distance from each point of `from` to its nearest point in `to`.
fn directed(from: &[Vector3<f64>], from_rgb: &[[u8; 3]], to: &KdTree, to_rgb: &[[u8; 3]]) -> (f64, f64) {
    use rayon::prelude::*;
    let (distance, colour) = from
        .par_iter()
        .zip(from_rgb)
        .map(|(p, rgb)| {
            let (j, d2) = to.nearest(p).expect("reference tree is not empty");
            (d2.sqrt(), colour_distance(rgb, &to_rgb[j]))
        })
        .reduce(|| (0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1));
    let n = from.len() as f64;
    (distance / n, colour / n)
}

fn colour_distance(a: &[u8; 3], b: &[u8; 3]) -> f64 {
    let d: f64 = (0..3)
        .map(|c| ((a[c] as f64 - b[c] as f64) / 255.0).powi(2))
        .sum();
    d.sqrt()
}

/// The positions of a point cloud in f64.
pub fn positions_f64(cloud: &PointCloud) -> Vec<Vector3<f64>> {
    cloud
        .positions
        .iter()
        .map(|p| Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64))
        .collect()
}

/// Accuracy, completeness, Chamfer and colour distances of `predicted` against `reference`. Both clouds
/// must be non-empty, with one colour per point and finite positions.
pub fn evaluate_clouds(predicted: &PointCloud, reference: &PointCloud) -> Result<CloudMetrics> {
    for (name, cloud) in [("predicted", predicted), ("reference", reference)] {
        ensure!(!cloud.is_empty(), "the {name} point cloud is empty");
        ensure!(
            cloud.colors.len() == cloud.positions.len(),
            "the {name} point cloud has {} positions but {} colours",
            cloud.positions.len(),
            cloud.colors.len()
        );
        if let Some(i) = cloud
            .positions
            .iter()
            .position(|p| p.iter().any(|v| !v.is_finite()))
        {
            bail!("the {name} point cloud has a non-finite position at point {i}");
        }
    }
    let pred = positions_f64(predicted);
    let refs = positions_f64(reference);
    let pred_tree = KdTree::new(pred.clone());
    let ref_tree = KdTree::new(refs.clone());
    let (accuracy, colour_accuracy) = directed(&pred, &predicted.colors, &ref_tree, &reference.colors);
    let (completeness, colour_completeness) =
        directed(&refs, &reference.colors, &pred_tree, &predicted.colors);
    Ok(CloudMetrics {
        predicted_points: pred.len(),
        reference_points: refs.len(),
        accuracy,
        completeness,
        chamfer: (accuracy + completeness) / 2.0,
        colour_accuracy,
        colour_completeness,
        colour_distance: (colour_accuracy + colour_completeness) / 2.0,
    })
}

/// Depth-map metrics over the valid pixels.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct DepthMetrics {
    pub abs_rel: f64,
    /// Share of valid pixels with `max(d/d*, d*/d) < 1.25`, in [0, 1].
    pub delta_1_25: f64,
    pub valid_pixels: usize,
}

/// AbsRel and δ < 1.25 of `predicted` against `reference` depths (same length, row-major maps). A pixel
/// counts when `mask` (if given) is true, the reference depth is finite and positive and the predicted
/// depth is finite (a non-positive prediction counts, with ratio ∞ for δ). Errors when no pixel is valid.
pub fn depth_metrics(predicted: &[f32], reference: &[f32], mask: Option<&[bool]>) -> Result<DepthMetrics> {
    ensure!(
        predicted.len() == reference.len(),
        "depth maps differ in size: {} predicted values, {} reference values",
        predicted.len(),
        reference.len()
    );
    if let Some(mask) = mask {
        ensure!(
            mask.len() == reference.len(),
            "the mask has {} values, the depth maps {}",
            mask.len(),
            reference.len()
        );
    }
    let (mut abs_rel, mut inside, mut count) = (0.0, 0usize, 0usize);
    for i in 0..reference.len() {
        let (d, g) = (predicted[i] as f64, reference[i] as f64);
        if mask.is_some_and(|m| !m[i]) || !g.is_finite() || g <= 0.0 || !d.is_finite() {
            continue;
        }
        abs_rel += (d - g).abs() / g;
        let ratio = if d > 0.0 {
            (d / g).max(g / d)
        } else {
            f64::INFINITY
        };
        inside += (ratio < 1.25) as usize;
        count += 1;
    }
    ensure!(
        count > 0,
        "no valid pixel: every reference depth is masked out, non-positive or not finite"
    );
    Ok(DepthMetrics {
        abs_rel: abs_rel / count as f64,
        delta_1_25: inside as f64 / count as f64,
        valid_pixels: count,
    })
}

/// The median of `reference / predicted` over the valid pixels (as in [`depth_metrics`], predictions > 0):
/// the factor that aligns a scale-ambiguous predicted depth map before scoring it.
pub fn median_depth_scale(predicted: &[f32], reference: &[f32], mask: Option<&[bool]>) -> Result<f64> {
    ensure!(predicted.len() == reference.len(), "depth maps differ in size");
    let mut ratios: Vec<f64> = (0..reference.len())
        .filter(|&i| mask.is_none_or(|m| m.get(i).copied().unwrap_or(false)))
        .map(|i| (predicted[i] as f64, reference[i] as f64))
        .filter(|(d, g)| d.is_finite() && g.is_finite() && *d > 0.0 && *g > 0.0)
        .map(|(d, g)| g / d)
        .collect();
    ensure!(
        !ratios.is_empty(),
        "no valid pixel to compute a median depth scale"
    );
    let mid = ratios.len() / 2;
    ratios.select_nth_unstable_by(mid, f64::total_cmp);
    Ok(ratios[mid])
}

/// A text table of the cloud metrics.
pub fn format_table(m: &CloudMetrics) -> String {
    let mut s = String::new();
    s.push_str(&format!("{:<22}{:>14}\n", "metric", "value"));
    let rows = [
        ("accuracy", m.accuracy),
        ("completeness", m.completeness),
        ("chamfer", m.chamfer),
        ("colour accuracy", m.colour_accuracy),
        ("colour completeness", m.colour_completeness),
        ("colour distance", m.colour_distance),
    ];
    for (name, value) in rows {
        s.push_str(&format!("{name:<22}{value:>14.6}\n"));
    }
    s.push_str(&format!("{:<22}{:>14}\n", "predicted points", m.predicted_points));
    s.push_str(&format!("{:<22}{:>14}", "reference points", m.reference_points));
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    #[test]
    fn kd_tree_matches_brute_force() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let mut random = || {
            Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-0.1..0.1),
            )
        };
        let points: Vec<Vector3<f64>> = (0..2000).map(|_| random()).collect();
        let queries: Vec<Vector3<f64>> = (0..300).map(|_| random() * 1.3).collect();
        let tree = KdTree::new(points.clone());
        for q in &queries {
            let (i, d2) = tree.nearest(q).unwrap();
            let brute = points
                .iter()
                .map(|p| (p - q).norm_squared())
                .fold(f64::INFINITY, f64::min);
            assert_eq!(d2, brute);
            assert_eq!((points[i] - q).norm_squared(), d2);
        }
        assert!(KdTree::new(Vec::new()).nearest(&Vector3::zeros()).is_none());
        // Duplicates are fine.
        let same = KdTree::new(vec![Vector3::new(1.0, 1.0, 1.0); 7]);
        assert_eq!(same.nearest(&Vector3::zeros()).unwrap().1, 3.0);
    }

    fn cloud(points: &[[f32; 3]], colors: &[[u8; 3]]) -> PointCloud {
        PointCloud {
            positions: points.to_vec(),
            colors: colors.to_vec(),
        }
    }

    #[test]
    fn cloud_metrics_on_hand_computed_clouds() {
        // Reference: the unit square's corners, black. Prediction: two corners shifted up by 0.1 and a point
        // 3 away, one of them red.
        let reference = cloud(
            &[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]],
            &[[0, 0, 0]; 4],
        );
        let predicted = cloud(
            &[[0.0, 0.0, 0.1], [1.0, 0.0, 0.1], [4.0, 0.0, 0.0]],
            &[[255, 0, 0], [0, 0, 0], [0, 0, 0]],
        );
        let m = evaluate_clouds(&predicted, &reference).unwrap();
        // Predicted → reference: 0.1, 0.1, 3 → 3.2 / 3.
        assert!((m.accuracy - 3.2 / 3.0).abs() < 1e-6, "{}", m.accuracy);
        // Reference → predicted: 0.1, 0.1, √(1 + 0.01) twice.
        let expected = (0.2 + 2.0 * 1.01f64.sqrt()) / 4.0;
        assert!((m.completeness - expected).abs() < 1e-6);
        assert!((m.chamfer - (m.accuracy + m.completeness) / 2.0).abs() < 1e-12);
        // Colour: only the red point differs (distance 1); it is nearest to (0,0) and (0,1) of the reference.
        assert!((m.colour_accuracy - 1.0 / 3.0).abs() < 1e-12);
        assert!((m.colour_completeness - 2.0 / 4.0).abs() < 1e-12);
        let same = evaluate_clouds(&reference, &reference).unwrap();
        assert_eq!(
            (same.accuracy, same.completeness, same.colour_distance),
            (0.0, 0.0, 0.0)
        );
        assert!(evaluate_clouds(&cloud(&[], &[]), &reference).is_err());
        assert!(evaluate_clouds(&cloud(&[[f32::NAN, 0.0, 0.0]], &[[0; 3]]), &reference).is_err());
    }

    #[test]
    fn depth_metrics_on_hand_computed_maps() {
        let reference = [1.0, 2.0, 4.0, 0.0, 5.0];
        let predicted = [1.1, 3.0, 4.0, 7.0, f32::NAN];
        // Pixel 3 (reference 0) and 4 (NaN prediction) are invalid.
        let m = depth_metrics(&predicted, &reference, None).unwrap();
        assert_eq!(m.valid_pixels, 3);
        assert!((m.abs_rel - (0.1f64 / 1.0 + 0.5 + 0.0) / 3.0).abs() < 1e-6);
        assert!((m.delta_1_25 - 2.0 / 3.0).abs() < 1e-12); // 3/2 = 1.5 fails.
        let mask = [true, false, true, true, true];
        let m = depth_metrics(&predicted, &reference, Some(&mask)).unwrap();
        assert_eq!((m.valid_pixels, m.delta_1_25), (2, 1.0));
        assert!(depth_metrics(&predicted, &reference, Some(&[false; 5])).is_err());
        assert!(depth_metrics(&predicted[..2], &reference, None).is_err());
        let scale = median_depth_scale(&[0.5, 1.0, 2.0], &[1.0, 2.0, 4.0], None).unwrap();
        assert_eq!(scale, 2.0);
    }
}
