//! A Sim(3) pose graph over sessions.
//!
//! **Generic solver** ([`optimise_pose_graph`]). Nodes are similarities `T_i` (local → world, e.g. a
//! camera-to-world pose with the scale of its session); an edge `(i, j, Z)` measures `Z ≈ T_i⁻¹·T_j`. Its
//! residual lives in the Lie algebra of the error `E = Z⁻¹·T_i⁻¹·T_j`: `(w_r·log(R_E), w_t·t_E, w_s·ln s_E)`
//! (rotation vector, translation and log-scale, the first-order sim(3) coordinates). The cost
//! `Σ ρ(|r|²)` with the Huber loss `ρ` (threshold [`PoseGraphParams::huber`] in whitened units) is
//! minimised by Levenberg–Marquardt over right perturbations `T ← T·(e^σ, exp(ω), v)`, one node fixed
//! (the gauge). Jacobians are central differences of the residual (7 × 7 per node and edge, exact to
//! ~1e-9 and free of algebra errors). The normal equations are solved densely (Cholesky) up to
//! [`PoseGraphParams::dense_limit`] unknowns, else by block-Jacobi preconditioned conjugate gradients.
//!
//! **Sessions** ([`optimise_sessions`]). Every occurrence of an image in a session is a node, so each
//! session keeps its own scale: inside a session, edges between cameras up to
//! [`SessionGraphParams::neighbours`] apart measure their relative pose (scale 1); between two sessions that
//! share images, a link per shared image ties its two copies (same rotation and centre) with the relative
//! scale of the sessions measured by [`super::join_session`] on the shared cameras. Consecutive sessions
//! and any later revisit (a loop) are linked alike. The first camera of the first session is fixed. Each
//! image's pose is then the mean of its copies.

use crate::geometry::Pose;
use std::collections::HashMap;

use anyhow::{Result, bail, ensure};
use nalgebra::{DMatrix, DVector, Matrix3, SMatrix, SVector, Vector3};

use super::join::{JoinParams, join_session};
use super::{Similarity3, compose, inverse};
use crate::geometry::rotation::{exp_so3, orthonormalize};

type Matrix7 = SMatrix<f64, 7, 7>;
type Vector7 = SVector<f64, 7>;

/// A relative-pose measurement `measurement ≈ T_from⁻¹·T_to`, whitened by `weights` (rotation per radian,
/// translation per unit of the `from` node's frame, log-scale).
#[derive(Clone, Debug)]
pub struct PoseGraphEdge {
    pub from: usize,
    pub to: usize,
    pub measurement: Similarity3,
    pub weights: [f64; 3],
}

/// Settings of [`optimise_pose_graph`].
#[derive(Clone, Debug)]
pub struct PoseGraphParams {
    pub max_iterations: usize,
    /// Huber threshold on the whitened residual norm.
    pub huber: f64,
    /// The node held fixed.
    pub fixed: usize,
    /// Largest number of unknowns solved densely; above it, conjugate gradients. The dense system
    /// takes 8·n² bytes and its factor as much again, so the default keeps both under 16 MB each (200
    /// nodes; 3500 unknowns would take 196 MB).
    pub dense_limit: usize,
    /// Stop when an accepted step lowers the cost by less than this fraction.
    pub tolerance: f64,
}

impl Default for PoseGraphParams {
    fn default() -> Self {
        PoseGraphParams {
            max_iterations: 50,
            huber: 3.0,
            fixed: 0,
            dense_limit: 1400,
            tolerance: 1e-10,
        }
    }
}

/// What [`optimise_pose_graph`] did.
#[derive(Clone, Debug)]
pub struct PoseGraphReport {
    pub initial_cost: f64,
    pub final_cost: f64,
    pub iterations: usize,
    /// Whether conjugate gradients solved the steps (else dense Cholesky).
    pub iterative_solver: bool,
}

fn log_rotation(r: &Matrix3<f64>) -> Vector3<f64> {
    // Re-orthonormalised first: products of many rotations drift off SO(3) and `acos` of a trace above 3
    // would give NaN.
    crate::geometry::rotation::log_so3(r)
}

fn residual(edge: &PoseGraphEdge, ti: &Similarity3, tj: &Similarity3) -> Vector7 {
    let e = compose(&inverse(&edge.measurement), &compose(&inverse(ti), tj));
    let w = edge.weights;
    let r = log_rotation(&e.rotation) * w[0];
    let t = e.translation * w[1];
    Vector7::from_column_slice(&[r.x, r.y, r.z, t.x, t.y, t.z, e.scale.ln() * w[2]])
}

/// `T·(e^σ, exp(ω), v)` for `δ = (ω, v, σ)`.
fn retract(t: &Similarity3, delta: &Vector7) -> Similarity3 {
    let step = Similarity3 {
        scale: delta[6].exp(),
        rotation: exp_so3(&Vector3::new(delta[0], delta[1], delta[2])),
        translation: Vector3::new(delta[3], delta[4], delta[5]),
    };
    let mut out = compose(t, &step);
    out.rotation = orthonormalize(&out.rotation);
    out
}

fn huber(e2: f64, delta: f64) -> (f64, f64) {
    let e = e2.sqrt();
    if e <= delta {
        (e2, 1.0)
    } else {
        (2.0 * delta * e - delta * delta, delta / e)
    }
}

fn total_cost(nodes: &[Similarity3], edges: &[PoseGraphEdge], delta: f64) -> f64 {
    edges
        .iter()
        .map(|e| huber(residual(e, &nodes[e.from], &nodes[e.to]).norm_squared(), delta).0)
        .sum()
}

/// The normal equations in 7 × 7 blocks: `diagonal[k]`, `upper[(a, b)]` for `a < b` (unknown indices).
struct BlockSystem {
    diagonal: Vec<Matrix7>,
    upper: HashMap<(usize, usize), Matrix7>,
    gradient: Vec<Vector7>,
}

impl BlockSystem {
    fn multiply(&self, x: &[Vector7]) -> Vec<Vector7> {
        let mut y: Vec<Vector7> = self.diagonal.iter().zip(x).map(|(d, v)| d * v).collect();
        for (&(a, b), block) in &self.upper {
            y[a] += block * x[b];
            y[b] += block.transpose() * x[a];
        }
        y
    }
}

fn dot(a: &[Vector7], b: &[Vector7]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x.dot(y)).sum()
}

/// Preconditioned conjugate gradients on the damped system, block-Jacobi preconditioner.
fn solve_cg(system: &BlockSystem, rhs: &[Vector7]) -> Option<Vec<Vector7>> {
    let preconditioner: Vec<Matrix7> = system
        .diagonal
        .iter()
        .map(|d| d.try_inverse())
        .collect::<Option<_>>()?;
    let mut x = vec![Vector7::zeros(); rhs.len()];
    let mut r = rhs.to_vec();
    let mut z: Vec<Vector7> = preconditioner.iter().zip(&r).map(|(p, v)| p * v).collect();
    let mut p = z.clone();
    let mut rz = dot(&r, &z);
    let norm0 = dot(rhs, rhs).sqrt();
    for _ in 0..(10 * rhs.len()).clamp(100, 5000) {
        let ap = system.multiply(&p);
        let alpha = rz / dot(&p, &ap);
        if !alpha.is_finite() {
            break;
        }
        for k in 0..x.len() {
            x[k] += alpha * p[k];
            r[k] -= alpha * ap[k];
        }
        if dot(&r, &r).sqrt() <= 1e-12 * norm0.max(1e-300) {
            break;
        }
        z = preconditioner.iter().zip(&r).map(|(m, v)| m * v).collect();
        let rz_next = dot(&r, &z);
        let beta = rz_next / rz;
        rz = rz_next;
        for k in 0..p.len() {
            p[k] = z[k] + beta * p[k];
        }
    }
    Some(x)
}

fn solve_dense(system: &BlockSystem, rhs: &[Vector7]) -> Option<Vec<Vector7>> {
    let n = rhs.len();
    let mut h = DMatrix::<f64>::zeros(7 * n, 7 * n);
    for (k, d) in system.diagonal.iter().enumerate() {
        h.fixed_view_mut::<7, 7>(7 * k, 7 * k).copy_from(d);
    }
    for (&(a, b), block) in &system.upper {
        h.fixed_view_mut::<7, 7>(7 * a, 7 * b).copy_from(block);
        h.fixed_view_mut::<7, 7>(7 * b, 7 * a)
            .copy_from(&block.transpose());
    }
    let g = DVector::from_iterator(7 * n, rhs.iter().flat_map(|v| v.iter().copied()));
    let x = h.cholesky()?.solve(&g);
    Some(
        (0..n)
            .map(|k| Vector7::from_column_slice(&x.as_slice()[7 * k..7 * k + 7]))
            .collect(),
    )
}

/// Levenberg–Marquardt on the pose graph (see the module documentation); `nodes` are updated in place.
pub fn optimise_pose_graph(
    nodes: &mut [Similarity3],
    edges: &[PoseGraphEdge],
    params: &PoseGraphParams,
) -> Result<PoseGraphReport> {
    let n = nodes.len();
    ensure!(
        params.fixed < n,
        "pose graph: fixed node {} of {n} nodes",
        params.fixed
    );
    for (k, e) in edges.iter().enumerate() {
        ensure!(
            e.from < n && e.to < n && e.from != e.to,
            "pose graph: edge {k} joins nodes {} and {} of {n}",
            e.from,
            e.to
        );
        ensure!(
            e.measurement.scale > 0.0 && e.weights.iter().all(|w| w.is_finite() && *w >= 0.0),
            "pose graph: edge {k} has a non-positive scale or an invalid weight"
        );
    }
    // Unknown index of each node (the fixed one has none).
    let unknown: Vec<Option<usize>> = (0..n)
        .map(|v| (v != params.fixed).then(|| if v < params.fixed { v } else { v - 1 }))
        .collect();
    let count = n - 1;
    let iterative = 7 * count > params.dense_limit;
    let initial_cost = total_cost(nodes, edges, params.huber);
    let mut cost = initial_cost;
    let mut lambda = 1e-4;
    let mut iterations = 0;
    let h = 1e-6;
    while iterations < params.max_iterations && count > 0 {
        iterations += 1;
        let mut system = BlockSystem {
            diagonal: vec![Matrix7::zeros(); count],
            upper: HashMap::new(),
            gradient: vec![Vector7::zeros(); count],
        };
        for e in edges {
            let (ti, tj) = (nodes[e.from], nodes[e.to]);
            let r = residual(e, &ti, &tj);
            let (_, w) = huber(r.norm_squared(), params.huber);
            let mut jacobians = [Matrix7::zeros(), Matrix7::zeros()];
            for (side, node) in [(0, e.from), (1, e.to)] {
                if unknown[node].is_none() {
                    continue;
                }
                for k in 0..7 {
                    let mut d = Vector7::zeros();
                    d[k] = h;
                    let (plus, minus) = if side == 0 {
                        (
                            residual(e, &retract(&ti, &d), &tj),
                            residual(e, &retract(&ti, &-d), &tj),
                        )
                    } else {
                        (
                            residual(e, &ti, &retract(&tj, &d)),
                            residual(e, &ti, &retract(&tj, &-d)),
                        )
                    };
                    jacobians[side].set_column(k, &((plus - minus) / (2.0 * h)));
                }
            }
            let ids = [unknown[e.from], unknown[e.to]];
            for a in 0..2 {
                let Some(ia) = ids[a] else { continue };
                system.gradient[ia] += w * jacobians[a].transpose() * r;
                system.diagonal[ia] += w * jacobians[a].transpose() * jacobians[a];
                if let (0, Some(ib)) = (a, ids[1]) {
                    let block = w * jacobians[0].transpose() * jacobians[1];
                    if ia < ib {
                        *system.upper.entry((ia, ib)).or_insert_with(Matrix7::zeros) += block;
                    } else {
                        *system.upper.entry((ib, ia)).or_insert_with(Matrix7::zeros) += block.transpose();
                    }
                }
            }
        }
        let rhs: Vec<Vector7> = system.gradient.iter().map(|g| -g).collect();
        let undamped = system.diagonal.clone();
        let mut accepted = false;
        for _ in 0..12 {
            for (d, u) in system.diagonal.iter_mut().zip(&undamped) {
                *d = u + Matrix7::from_diagonal(&u.diagonal()) * lambda + Matrix7::identity() * 1e-12;
            }
            let step = if iterative {
                solve_cg(&system, &rhs)
            } else {
                solve_dense(&system, &rhs)
            };
            let Some(step) = step else {
                lambda *= 10.0;
                continue;
            };
            let candidate: Vec<Similarity3> = (0..n)
                .map(|v| match unknown[v] {
                    Some(k) => retract(&nodes[v], &step[k]),
                    None => nodes[v],
                })
                .collect();
            let candidate_cost = total_cost(&candidate, edges, params.huber);
            if candidate_cost.is_finite() && candidate_cost < cost {
                nodes.copy_from_slice(&candidate);
                let decrease = (cost - candidate_cost) / cost.max(1e-300);
                cost = candidate_cost;
                lambda = (lambda / 3.0).max(1e-12);
                accepted = decrease >= params.tolerance;
                break;
            }
            lambda *= 4.0;
        }
        if !accepted {
            break;
        }
    }
    Ok(PoseGraphReport {
        initial_cost,
        final_cost: cost,
        iterations,
        iterative_solver: iterative,
    })
}

/// One session's cameras: `images[k]` (a global image index) has `poses[k]` in the session's own frame.
#[derive(Clone, Debug)]
pub struct Session {
    pub images: Vec<usize>,
    pub poses: Vec<Pose>,
}

/// Settings of [`optimise_sessions`].
#[derive(Clone, Debug)]
pub struct SessionGraphParams {
    /// Inside a session, cameras up to this many places apart get a relative-pose edge.
    pub neighbours: usize,
    /// Standard deviation of a relative rotation inside a session, radians.
    pub rotation_sigma: f64,
    /// Standard deviation of a relative translation inside a session, as a fraction of the session's median
    /// distance between consecutive cameras.
    pub translation_sigma: f64,
    /// Standard deviation of the log-scale of intra-session edges and links.
    pub scale_sigma: f64,
    /// Links between copies of an image are this many times tighter than intra-session edges.
    pub link_tightness: f64,
    pub graph: PoseGraphParams,
    pub join: JoinParams,
}

impl Default for SessionGraphParams {
    fn default() -> Self {
        SessionGraphParams {
            neighbours: 3,
            rotation_sigma: 0.01,
            translation_sigma: 0.05,
            scale_sigma: 0.02,
            link_tightness: 10.0,
            graph: PoseGraphParams::default(),
            join: JoinParams::default(),
        }
    }
}

/// The result of [`optimise_sessions`].
#[derive(Clone, Debug)]
pub struct SessionGraphResult {
    /// Per global image index (up to the largest one seen), its pose in the world; `None` for images in no
    /// session.
    pub poses: Vec<Option<Pose>>,
    pub report: PoseGraphReport,
    /// Pairs of sessions linked through shared images (consecutive ones and loops).
    pub linked_sessions: Vec<(usize, usize)>,
}

/// Pose-graph optimisation over sessions (see the module documentation). `session_to_world[k]` is the
/// initial transform of session `k` (e.g. from [`super::chain_sessions`]).
pub fn optimise_sessions(
    sessions: &[Session],
    session_to_world: &[Similarity3],
    params: &SessionGraphParams,
) -> Result<SessionGraphResult> {
    ensure!(!sessions.is_empty(), "pose graph: no sessions");
    ensure!(
        sessions.len() == session_to_world.len(),
        "pose graph: {} sessions but {} session transforms",
        sessions.len(),
        session_to_world.len()
    );
    let mut nodes = Vec::new();
    let mut node_of: Vec<HashMap<usize, usize>> = Vec::new();
    let mut edges = Vec::new();
    let mut unit = Vec::new();
    for (k, (session, s2w)) in sessions.iter().zip(session_to_world).enumerate() {
        ensure!(
            session.images.len() == session.poses.len() && !session.images.is_empty(),
            "pose graph: session {k} has {} images and {} poses",
            session.images.len(),
            session.poses.len()
        );
        let mut steps: Vec<f64> = session
            .poses
            .windows(2)
            .map(|w| (w[1].centre() - w[0].centre()).norm())
            .collect();
        steps.retain(|d| *d > 0.0 && d.is_finite());
        steps.sort_by(f64::total_cmp);
        let step = steps.get(steps.len() / 2).copied().unwrap_or(1.0);
        unit.push(step);
        let first = nodes.len();
        let mut map = HashMap::new();
        for (image, pose) in session.images.iter().zip(&session.poses) {
            if map.insert(*image, nodes.len()).is_some() {
                bail!("pose graph: image {image} appears twice in session {k}");
            }
            nodes.push(compose(s2w, &pose.to_similarity(1.0)));
        }
        let weights = [
            1.0 / params.rotation_sigma,
            1.0 / (params.translation_sigma * step),
            1.0 / params.scale_sigma,
        ];
        for a in 0..session.poses.len() {
            for b in a + 1..(a + 1 + params.neighbours).min(session.poses.len()) {
                let (pa, pb) = (
                    session.poses[a].to_similarity(1.0),
                    session.poses[b].to_similarity(1.0),
                );
                edges.push(PoseGraphEdge {
                    from: first + a,
                    to: first + b,
                    measurement: compose(&inverse(&pa), &pb),
                    weights,
                });
            }
        }
        node_of.push(map);
    }
    let mut linked = Vec::new();
    for k in 0..sessions.len() {
        for l in k + 1..sessions.len() {
            let shared: Vec<usize> = sessions[l]
                .images
                .iter()
                .copied()
                .filter(|i| node_of[k].contains_key(i))
                .collect();
            if shared.len() < 2 {
                continue;
            }
            let pose_in = |s: usize, image: usize| {
                let position = sessions[s].images.iter().position(|&i| i == image).unwrap();
                sessions[s].poses[position]
            };
            let in_k: Vec<Pose> = shared.iter().map(|&i| pose_in(k, i)).collect();
            let in_l: Vec<Pose> = shared.iter().map(|&i| pose_in(l, i)).collect();
            // Session l → session k; its scale is the ratio of their units.
            let join = join_session(&in_k, &in_l, &params.join)
                .map_err(|e| e.context(format!("linking sessions {k} and {l}")))?;
            let t = params.link_tightness;
            let weights = [
                t / params.rotation_sigma,
                t / (params.translation_sigma * unit[k]),
                1.0 / params.scale_sigma,
            ];
            for (&image, inlier) in shared.iter().zip(&join.inlier_cameras) {
                if !inlier {
                    continue;
                }
                edges.push(PoseGraphEdge {
                    from: node_of[k][&image],
                    to: node_of[l][&image],
                    measurement: Similarity3 {
                        scale: join.transform.scale,
                        ..Similarity3::identity()
                    },
                    weights,
                });
            }
            linked.push((k, l));
        }
    }
    let graph = PoseGraphParams {
        fixed: 0,
        ..params.graph.clone()
    };
    let report = optimise_pose_graph(&mut nodes, &edges, &graph)?;
    let images = sessions
        .iter()
        .flat_map(|s| s.images.iter().copied())
        .max()
        .map_or(0, |m| m + 1);
    // Per image: the sum of its copies' camera-to-world rotations and centres, and their count.
    type CopySum = (Matrix3<f64>, Vector3<f64>, f64);
    let mut sums: Vec<Option<CopySum>> = vec![None; images];
    for map in &node_of {
        for (&image, &node) in map {
            let pose = Pose::from_similarity(&nodes[node]);
            let entry = sums[image].get_or_insert((Matrix3::zeros(), Vector3::zeros(), 0.0));
            entry.0 += pose.camera_to_world_rotation();
            entry.1 += pose.centre();
            entry.2 += 1.0;
        }
    }
    let poses = sums
        .into_iter()
        .map(|s| s.map(|(r, c, n)| Pose::from_centre(orthonormalize(&r).transpose(), c / n)))
        .collect();
    Ok(SessionGraphResult {
        poses,
        report,
        linked_sessions: linked,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    fn random_sim(rng: &mut impl RngExt, spread: f64) -> Similarity3 {
        let mut v = || {
            Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            )
        };
        Similarity3 {
            scale: (0.3 * spread * v().x).exp(),
            rotation: exp_so3(&(v() * spread)),
            translation: v() * spread,
        }
    }

    #[test]
    fn numeric_jacobian_step_and_both_solvers_recover_a_perturbed_graph() {
        // Exact relative measurements of a random graph; perturbed nodes go back to the truth (up to the
        // fixed node) with the dense and with the iterative solver.
        let mut rng = rand::rngs::StdRng::seed_from_u64(21);
        let truth: Vec<Similarity3> = (0..12).map(|_| random_sim(&mut rng, 1.0)).collect();
        let mut edges = Vec::new();
        for i in 0..12 {
            for j in [i + 1, i + 3] {
                if j < 12 {
                    let measurement = compose(&inverse(&truth[i]), &truth[j]);
                    edges.push(PoseGraphEdge {
                        from: i,
                        to: j,
                        measurement,
                        weights: [1.0, 1.0, 1.0],
                    });
                }
            }
        }
        for dense_limit in [10_000, 0] {
            let mut nodes: Vec<Similarity3> = truth.clone();
            for node in nodes.iter_mut().skip(1) {
                *node = compose(node, &random_sim(&mut rng, 0.1));
            }
            let params = PoseGraphParams {
                dense_limit,
                ..Default::default()
            };
            let report = optimise_pose_graph(&mut nodes, &edges, &params).unwrap();
            assert_eq!(report.iterative_solver, dense_limit == 0);
            assert!(report.final_cost < 1e-16, "{report:?}");
            for (n, t) in nodes.iter().zip(&truth) {
                assert!((n.rotation - t.rotation).norm() < 1e-7);
                assert!((n.translation - t.translation).norm() < 1e-7);
                assert!((n.scale - t.scale).abs() < 1e-7);
            }
        }
        let mut nodes = truth.clone();
        let bad = PoseGraphEdge {
            from: 0,
            to: 99,
            measurement: Similarity3::identity(),
            weights: [1.0; 3],
        };
        assert!(optimise_pose_graph(&mut nodes, &[bad], &PoseGraphParams::default()).is_err());
    }
}
