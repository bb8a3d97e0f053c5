//! Rotations: the SO(3) exponential and logarithm, geodesic angles, and robust rotation averaging over a
//! view graph (Chatterjee & Govindu, "Robust Relative Rotation Averaging", TPAMI 2018): a maximum
//! spanning tree gives the initial rotations, then iteratively reweighted least squares in the Lie
//! algebra, first with L1 weights and then with Geman–McClure weights, removes the effect of outlier
//! relative rotations.

use nalgebra::{DMatrix, DVector, Matrix3, Rotation3, Vector3};

/// `exp([ω]×)`, the rotation by `|ω|` radians about `ω`.
pub fn exp_so3(omega: &Vector3<f64>) -> Matrix3<f64> {
    *Rotation3::new(*omega).matrix()
}

/// The axis-angle vector `ω` with `exp([ω]×) = r` (|ω| ≤ π). `r` is re-orthonormalised first.
pub fn log_so3(r: &Matrix3<f64>) -> Vector3<f64> {
    Rotation3::from_matrix(r).scaled_axis()
}

/// The geodesic angle between two rotations in radians, `acos((tr(a bᵀ) − 1) / 2)`.
pub fn rotation_angle(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
    let c = ((a * b.transpose()).trace() - 1.0) / 2.0;
    c.clamp(-1.0, 1.0).acos()
}

/// The skew-symmetric matrix `[v]×` with `[v]× w = v × w`.
pub fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// The nearest rotation to a matrix (polar decomposition via SVD).
pub fn orthonormalize(m: &Matrix3<f64>) -> Matrix3<f64> {
    let svd = m.svd(true, true);
    let (u, v_t) = (svd.u.unwrap_or_default(), svd.v_t.unwrap_or_default());
    let mut r = u * v_t;
    if r.determinant() < 0.0 {
        let mut u = u;
        u.column_mut(2).neg_mut();
        r = u * v_t;
    }
    r
}

/// A measured relative rotation between views `i` and `j` of world-to-camera rotations: `R_j ≈ rotation · R_i`.
#[derive(Clone, Debug)]
pub struct RelativeRotation {
    pub i: usize,
    pub j: usize,
    pub rotation: Matrix3<f64>,
    /// Confidence of the measurement (e.g. its inlier count); the spanning tree prefers heavy edges and
    /// the least-squares steps scale each edge's weight by it.
    pub weight: f64,
}

/// Settings of [`average_rotations`].
#[derive(Clone, Debug)]
pub struct RotationAveragingParams {
    /// IRLS iterations with L1 weights `1/|r|`.
    pub l1_iterations: usize,
    /// IRLS iterations with Geman–McClure weights `σ²/(|r|²+σ²)²`.
    pub irls_iterations: usize,
    /// Scale σ of the Geman–McClure loss, radians.
    pub sigma: f64,
}

impl Default for RotationAveragingParams {
    fn default() -> Self {
        RotationAveragingParams {
            l1_iterations: 10,
            irls_iterations: 20,
            sigma: 5f64.to_radians(),
        }
    }
}

/// Global world-to-camera rotations of `n` views from relative rotations. Views not connected to
/// `root` (through the edges) get `None`. The root keeps the identity (the gauge).
pub fn average_rotations(
    n: usize,
    edges: &[RelativeRotation],
    root: usize,
    params: &RotationAveragingParams,
) -> Vec<Option<Matrix3<f64>>> {
    let initial = spanning_tree_rotations(n, edges, root);
    refine_rotations(n, edges, initial, root, params)
}

/// The IRLS of [`average_rotations`] from given initial rotations (views with `None` stay unknown, edges
/// touching them are ignored); `root` is held fixed.
pub fn refine_rotations(
    n: usize,
    edges: &[RelativeRotation],
    initial: Vec<Option<Matrix3<f64>>>,
    root: usize,
    params: &RotationAveragingParams,
) -> Vec<Option<Matrix3<f64>>> {
    let mut rotations = initial;
    rotations.resize(n, None);
    // Unknowns: the connected views other than the root, 3 each.
    let mut index = vec![usize::MAX; n];
    let mut count = 0;
    for v in 0..n {
        if v != root && rotations[v].is_some() {
            index[v] = count;
            count += 1;
        }
    }
    let active: Vec<&RelativeRotation> = edges
        .iter()
        .filter(|e| e.i != e.j && rotations[e.i].is_some() && rotations[e.j].is_some())
        .collect();
    if count == 0 || active.is_empty() {
        return rotations;
    }
    let total = params.l1_iterations + params.irls_iterations;
    for iteration in 0..total {
        let mut h = DMatrix::<f64>::zeros(3 * count, 3 * count);
        let mut g = DVector::<f64>::zeros(3 * count);
        let mut max_step: f64 = 0.0;
        for e in &active {
            let (ri, rj) = (rotations[e.i].unwrap(), rotations[e.j].unwrap());
            let current = rj * ri.transpose();
            // exp(ω_j) R_j R_iᵀ exp(−ω_i) ≈ exp(ω_j − M ω_i) M with M = R_j R_iᵀ, so the linearised residual
            // equation is ω_j − M ω_i = log(R_ij Mᵀ).
            let residual = log_so3(&(e.rotation * current.transpose()));
            let r = residual.norm();
            let robust = if iteration < params.l1_iterations {
                1.0 / r.max(1e-5)
            } else {
                let s2 = params.sigma * params.sigma;
                s2 / (r * r + s2).powi(2) * s2
            };
            let w = robust * e.weight;
            let m = current;
            let (bi, bj) = (index[e.i], index[e.j]);
            if bi != usize::MAX {
                add_block(&mut h, bi, bi, &(Matrix3::identity() * w));
                let gi = -(m.transpose() * residual) * w;
                let mut block = g.fixed_rows_mut::<3>(3 * bi);
                block += gi;
            }
            if bj != usize::MAX {
                add_block(&mut h, bj, bj, &(Matrix3::identity() * w));
                let mut block = g.fixed_rows_mut::<3>(3 * bj);
                block += residual * w;
            }
            if bi != usize::MAX && bj != usize::MAX {
                add_block(&mut h, bi, bj, &(-m.transpose() * w));
                add_block(&mut h, bj, bi, &(-m * w));
            }
        }
        for d in 0..3 * count {
            h[(d, d)] += 1e-9;
        }
        let Some(step) = h.cholesky().map(|c| c.solve(&g)) else {
            break;
        };
        for v in 0..n {
            if index[v] != usize::MAX {
                let omega = Vector3::new(step[3 * index[v]], step[3 * index[v] + 1], step[3 * index[v] + 2]);
                max_step = max_step.max(omega.norm());
                let r = rotations[v].unwrap();
                rotations[v] = Some(orthonormalize(&(exp_so3(&omega) * r)));
            }
        }
        if max_step < 1e-7 && iteration + 1 >= params.l1_iterations {
            break;
        }
    }
    rotations
}

fn add_block(h: &mut DMatrix<f64>, bi: usize, bj: usize, block: &Matrix3<f64>) {
    let mut view = h.fixed_view_mut::<3, 3>(3 * bi, 3 * bj);
    view += block;
}

/// Settings of [`grow_rotations`].
#[derive(Clone, Debug)]
pub struct GrowParams {
    /// Two relative rotations agree on a view's rotation when the rotations they give differ by less than
    /// this, degrees.
    pub max_disagreement_deg: f64,
    /// Add a view that only one edge (or only mutually disagreeing edges) links to the placed views, once
    /// no view with two agreeing edges is left. Such a view's rotation is unverified; later stages
    /// (registration against 3-D points) must check it.
    pub allow_single_edges: bool,
}

impl Default for GrowParams {
    fn default() -> Self {
        GrowParams {
            max_disagreement_deg: 5.0,
            allow_single_edges: true,
        }
    }
}

/// Greedy, outlier-resistant initial rotations when many relative rotations are wrong.
///
/// Starts from the edge that closes the most consistent triangles (loop error under
/// `max_disagreement_deg`), then repeatedly places the view whose edges to already placed views agree
/// best: every such edge proposes a rotation for the view, proposals within `max_disagreement_deg` of each
/// other form a cluster, and a view whose largest cluster holds two or more edges (an independent check,
/// like a consistent triangle) goes first, heaviest cluster first; its rotation is the chordal mean of
/// the cluster. With `allow_single_edges`, views reachable only through unconfirmed edges are placed
/// afterwards by their heaviest edge. A spanning tree, by contrast, takes the heaviest edges whether they
/// agree or not, and one wrong edge then corrupts a whole subtree. Returns per view its rotation (the
/// seed edge's first view is the identity) and per edge whether it agrees with the result within
/// `max_disagreement_deg`; views not reached get `None`.
pub fn grow_rotations(
    n: usize,
    edges: &[RelativeRotation],
    params: &GrowParams,
) -> (Vec<Option<Matrix3<f64>>>, Vec<bool>) {
    let threshold = params.max_disagreement_deg.to_radians();
    let valid = |e: &RelativeRotation| {
        e.i < n && e.j < n && e.i != e.j && e.weight.is_finite() && e.rotation.iter().all(|v| v.is_finite())
    };
    let mut adjacency: Vec<Vec<usize>> = vec![Vec::new(); n];
    for (k, e) in edges.iter().enumerate() {
        if valid(e) {
            adjacency[e.i].push(k);
            adjacency[e.j].push(k);
        }
    }
    let mut rotations: Vec<Option<Matrix3<f64>>> = vec![None; n];
    // Seed: the edge on the most consistent triangles, then the heaviest.
    let consistent_triangles = {
        use std::collections::HashMap;
        let mut lookup: HashMap<(usize, usize), Matrix3<f64>> = HashMap::new();
        for e in edges.iter().filter(|e| valid(e)) {
            lookup.insert((e.i, e.j), e.rotation);
            lookup.insert((e.j, e.i), e.rotation.transpose());
        }
        edges
            .iter()
            .map(|e| {
                if !valid(e) {
                    return 0usize;
                }
                adjacency[e.i]
                    .iter()
                    .map(|&k| if edges[k].i == e.i { edges[k].j } else { edges[k].i })
                    .filter(|&c| c != e.j)
                    .filter(|&c| match (lookup.get(&(e.j, c)), lookup.get(&(e.i, c))) {
                        (Some(jc), Some(ic)) => rotation_angle(&(jc * e.rotation), ic) < threshold,
                        _ => false,
                    })
                    .count()
            })
            .collect::<Vec<_>>()
    };
    let Some(seed) = (0..edges.len()).filter(|&k| valid(&edges[k])).max_by(|&a, &b| {
        (consistent_triangles[a], edges[a].weight)
            .partial_cmp(&(consistent_triangles[b], edges[b].weight))
            .unwrap_or(std::cmp::Ordering::Equal)
    }) else {
        return (rotations, vec![false; edges.len()]);
    };
    rotations[edges[seed].i] = Some(Matrix3::identity());
    rotations[edges[seed].j] = Some(edges[seed].rotation);
    // The rotation edge `k` proposes for its end `v` from its other end's placed rotation.
    let proposal = |k: usize, v: usize, rotations: &[Option<Matrix3<f64>>]| -> Option<Matrix3<f64>> {
        let e = &edges[k];
        if e.j == v {
            rotations[e.i].map(|ri| e.rotation * ri)
        } else {
            rotations[e.j].map(|rj| e.rotation.transpose() * rj)
        }
    };
    loop {
        // Per unplaced view: (edges in the best cluster, cluster weight, chordal mean).
        let mut best: Option<(usize, f64, usize, Matrix3<f64>)> = None;
        for v in 0..n {
            if rotations[v].is_some() {
                continue;
            }
            let proposals: Vec<(Matrix3<f64>, f64)> = adjacency[v]
                .iter()
                .filter_map(|&k| proposal(k, v, &rotations).map(|r| (r, edges[k].weight)))
                .collect();
            for (r, _) in &proposals {
                let members: Vec<&(Matrix3<f64>, f64)> = proposals
                    .iter()
                    .filter(|(q, _)| rotation_angle(q, r) < threshold)
                    .collect();
                let count = members.len();
                let weight: f64 = members.iter().map(|(_, w)| w).sum();
                if count < 2 && !params.allow_single_edges {
                    continue;
                }
                let better = best
                    .as_ref()
                    .is_none_or(|(c, w, ..)| (count.min(2), weight) > ((*c).min(2), *w));
                if better {
                    let sum: Matrix3<f64> = members.iter().map(|(q, w)| q * *w).sum();
                    best = Some((count, weight, v, orthonormalize(&sum)));
                }
            }
        }
        let Some((_, _, v, r)) = best else { break };
        rotations[v] = Some(r);
    }
    let agrees = edges
        .iter()
        .map(|e| {
            valid(e)
                && match (rotations[e.i], rotations[e.j]) {
                    (Some(ri), Some(rj)) => rotation_angle(&(rj * ri.transpose()), &e.rotation) < threshold,
                    _ => false,
                }
        })
        .collect();
    (rotations, agrees)
}

/// Loop-consistency filter on relative rotations: for every triangle of edges `(i, j), (j, k), (i, k)` the
/// composition `R_ik⁻¹ R_jk R_ij` should be the identity. An edge that lies on triangles but on no
/// consistent one (loop error under `max_loop_error_deg`) is most likely wrong (a false match between
/// similar-looking views) and is rejected. Edges on no triangle cannot be checked and are kept. Returns
/// one flag per edge (true = keep).
pub fn loop_consistent_edges(n: usize, edges: &[RelativeRotation], max_loop_error_deg: f64) -> Vec<bool> {
    use std::collections::HashMap;
    // Oriented lookup: (a, b) → rotation taking a to b.
    let mut lookup: HashMap<(usize, usize), Matrix3<f64>> = HashMap::new();
    let mut neighbours: Vec<Vec<usize>> = vec![Vec::new(); n];
    for e in edges {
        if e.i >= n || e.j >= n || e.i == e.j {
            continue;
        }
        lookup.insert((e.i, e.j), e.rotation);
        lookup.insert((e.j, e.i), e.rotation.transpose());
        neighbours[e.i].push(e.j);
        neighbours[e.j].push(e.i);
    }
    let threshold = max_loop_error_deg.to_radians();
    edges
        .iter()
        .map(|e| {
            if e.i >= n || e.j >= n || e.i == e.j {
                return false;
            }
            let mut triangles = 0;
            for &k in &neighbours[e.i] {
                if k == e.j {
                    continue;
                }
                let (Some(jk), Some(ik)) = (lookup.get(&(e.j, k)), lookup.get(&(e.i, k))) else {
                    continue;
                };
                triangles += 1;
                if rotation_angle(&(jk * e.rotation), ik) < threshold {
                    return true;
                }
            }
            triangles == 0
        })
        .collect()
}

/// Rotations chained along the maximum-weight spanning tree from `root` (Kruskal, then a breadth-first walk).
pub fn spanning_tree_rotations(
    n: usize,
    edges: &[RelativeRotation],
    root: usize,
) -> Vec<Option<Matrix3<f64>>> {
    let mut order: Vec<usize> = (0..edges.len()).collect();
    order.sort_by(|&a, &b| edges[b].weight.total_cmp(&edges[a].weight));
    let mut parent: Vec<usize> = (0..n).collect();
    fn find(parent: &mut [usize], mut x: usize) -> usize {
        while parent[x] != x {
            parent[x] = parent[parent[x]];
            x = parent[x];
        }
        x
    }
    let mut adjacency: Vec<Vec<(usize, Matrix3<f64>)>> = vec![Vec::new(); n];
    for &k in &order {
        let e = &edges[k];
        if e.i >= n || e.j >= n || e.i == e.j {
            continue;
        }
        let (a, b) = (find(&mut parent, e.i), find(&mut parent, e.j));
        if a != b {
            parent[a] = b;
            adjacency[e.i].push((e.j, e.rotation));
            adjacency[e.j].push((e.i, e.rotation.transpose()));
        }
    }
    let mut rotations = vec![None; n];
    if root >= n {
        return rotations;
    }
    rotations[root] = Some(Matrix3::identity());
    let mut queue = std::collections::VecDeque::from([root]);
    while let Some(v) = queue.pop_front() {
        let rv = rotations[v].unwrap();
        for &(w, rel) in &adjacency[v] {
            if rotations[w].is_none() {
                rotations[w] = Some(rel * rv);
                queue.push_back(w);
            }
        }
    }
    rotations
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    fn random_rotation(rng: &mut impl RngExt, max_angle: f64) -> Matrix3<f64> {
        let axis = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        )
        .normalize();
        exp_so3(&(axis * rng.random_range(0.0..max_angle)))
    }

    #[test]
    fn exp_and_log_are_inverse() {
        let omega = Vector3::new(0.3, -1.2, 0.7);
        assert!((log_so3(&exp_so3(&omega)) - omega).norm() < 1e-12);
        assert!((rotation_angle(&exp_so3(&omega), &Matrix3::identity()) - omega.norm()).abs() < 1e-12);
        let v = Vector3::new(1.0, 2.0, 3.0);
        let w = Vector3::new(-0.5, 0.1, 2.0);
        assert!((skew(&v) * w - v.cross(&w)).norm() < 1e-12);
    }

    #[test]
    fn averaging_recovers_rotations_under_noise_and_outliers() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(11);
        let n = 30;
        let truth: Vec<Matrix3<f64>> = (0..n).map(|_| random_rotation(&mut rng, 3.0)).collect();
        let mut edges = Vec::new();
        let mut outliers = 0;
        for i in 0..n {
            for j in i + 1..n {
                if rng.random_range(0.0..1.0) > 0.5 {
                    continue;
                }
                let exact = truth[j] * truth[i].transpose();
                let rotation = if rng.random_range(0.0..1.0) < 0.15 {
                    outliers += 1;
                    random_rotation(&mut rng, 3.1)
                } else {
                    random_rotation(&mut rng, 1f64.to_radians()) * exact
                };
                edges.push(RelativeRotation {
                    i,
                    j,
                    rotation,
                    weight: 1.0,
                });
            }
        }
        assert!(outliers > 20);
        let estimate = average_rotations(n, &edges, 0, &RotationAveragingParams::default());
        // Compare after fixing the gauge: the root is the identity, so align with truth[0].
        let mut worst: f64 = 0.0;
        for v in 0..n {
            let aligned = estimate[v].unwrap() * truth[0];
            worst = worst.max(rotation_angle(&aligned, &truth[v]));
        }
        assert!(worst.to_degrees() < 1.0, "worst error {}°", worst.to_degrees());
    }

    #[test]
    fn growth_survives_a_majority_of_wrong_edges() {
        // 20 views on a circle, each linked to its 5 nearest on either side, and 60 % of all edges replaced by wrong rotations that partly agree with each other (a fixed wrong
        // rotation, as a repeated structure or a degenerate pair gives). A spanning tree through such a
        // graph is corrupt; growth by agreeing edges is not.
        let mut rng = rand::rngs::StdRng::seed_from_u64(21);
        let n = 20;
        let truth: Vec<Matrix3<f64>> = (0..n)
            .map(|k| {
                exp_so3(&Vector3::new(
                    0.0,
                    k as f64 * std::f64::consts::TAU / n as f64,
                    0.1,
                ))
            })
            .collect();
        let wrong_fixed = exp_so3(&Vector3::new(0.0, 0.0, 0.4));
        let mut edges = Vec::new();
        let mut wrong = 0;
        for i in 0..n {
            for d in 1..=5 {
                let j = (i + d) % n;
                let exact = truth[j] * truth[i].transpose();
                let bad = rng.random_range(0.0..1.0) < 0.6;
                wrong += bad as usize;
                let rotation = if bad {
                    if rng.random_range(0.0..1.0) < 0.5 {
                        wrong_fixed
                    } else {
                        random_rotation(&mut rng, 3.1)
                    }
                } else {
                    random_rotation(&mut rng, 0.5f64.to_radians()) * exact
                };
                // Wrong edges are often as heavy as good ones.
                let weight = if bad {
                    rng.random_range(50.0..150.0)
                } else {
                    rng.random_range(40.0..120.0)
                };
                edges.push(RelativeRotation {
                    i,
                    j,
                    rotation,
                    weight,
                });
            }
        }
        assert!(wrong * 2 > edges.len(), "{wrong} wrong of {}", edges.len());
        let (grown, agrees) = grow_rotations(
            n,
            &edges,
            &GrowParams {
                allow_single_edges: false,
                ..Default::default()
            },
        );
        let placed: Vec<usize> = (0..n).filter(|&v| grown[v].is_some()).collect();
        assert!(placed.len() >= 15, "{} views placed", placed.len());
        let a = placed[0];
        let gauge = truth[a].transpose() * grown[a].unwrap();
        for &v in &placed {
            let err = rotation_angle(&(grown[v].unwrap() * gauge.transpose()), &truth[v]).to_degrees();
            assert!(err < 2.0, "view {v}: {err}°");
        }
        // The edges flagged as agreeing are the right ones.
        for (e, &ok) in edges.iter().zip(&agrees) {
            if ok {
                let exact = truth[e.j] * truth[e.i].transpose();
                assert!(rotation_angle(&exact, &e.rotation).to_degrees() < 10.0);
            }
        }
        // Bad input: no panic, nothing placed.
        let (none, flags) = grow_rotations(
            3,
            &[RelativeRotation {
                i: 0,
                j: 5,
                rotation: Matrix3::identity(),
                weight: 1.0,
            }],
            &GrowParams::default(),
        );
        assert!(none.iter().all(|r| r.is_none()) && flags == vec![false]);
        assert!(
            grow_rotations(4, &[], &GrowParams::default())
                .0
                .iter()
                .all(|r| r.is_none())
        );
    }

    #[test]
    fn loop_filter_rejects_wrong_edges() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(12);
        let n = 8;
        let truth: Vec<Matrix3<f64>> = (0..n).map(|_| random_rotation(&mut rng, 3.0)).collect();
        let mut edges = Vec::new();
        for i in 0..n {
            for j in i + 1..n {
                let exact = truth[j] * truth[i].transpose();
                edges.push(RelativeRotation {
                    i,
                    j,
                    rotation: random_rotation(&mut rng, 0.5f64.to_radians()) * exact,
                    weight: 1.0,
                });
            }
        }
        let wrong = [3, 10, 17];
        for &w in &wrong {
            edges[w].rotation = exp_so3(&Vector3::new(0.0, 0.7, 0.0)) * edges[w].rotation;
        }
        // An isolated edge to a ninth view cannot be checked and is kept.
        edges.push(RelativeRotation {
            i: 0,
            j: 8,
            rotation: Matrix3::identity(),
            weight: 1.0,
        });
        let keep = loop_consistent_edges(9, &edges, 3.0);
        for (k, kept) in keep.iter().enumerate() {
            assert_eq!(*kept, !wrong.contains(&k), "edge {k}");
        }
    }

    #[test]
    fn disconnected_views_get_no_rotation() {
        let edges = vec![RelativeRotation {
            i: 0,
            j: 1,
            rotation: exp_so3(&Vector3::new(0.1, 0.0, 0.0)),
            weight: 1.0,
        }];
        let estimate = average_rotations(3, &edges, 0, &RotationAveragingParams::default());
        assert!(estimate[0].is_some() && estimate[1].is_some() && estimate[2].is_none());
        assert!((log_so3(&estimate[1].unwrap()) - Vector3::new(0.1, 0.0, 0.0)).norm() < 1e-9);
    }
}
