//! Global positioning: camera centres and points at once from bearings with known rotations, as GLOMAP
//! does after rotation averaging. Each observation of point `p` by camera `c` gives the world-frame unit
//! bearing `d`; the residual `d − s·(X_p − C_c)` with a free scale `s ≥ 0` per observation is linear in
//! each block of unknowns, so the solver alternates closed-form updates of the scales, the points and the
//! centres under Cauchy weights (iteratively reweighted least squares), starting from a linear solution
//! ([`linear_centres`]) rather than GLOMAP's random one.
//! Unlike incremental registration it needs no image to have a dozen 2-D–3-D correspondences on its own:
//! every track ties its cameras together, which is what wide-baseline sets with few matches per pair
//! lack.

use nalgebra::{DMatrix, DVector, Matrix3, Vector3};

/// One bearing: camera `camera` sees point `point` along the unit world-frame `direction`.
#[derive(Clone, Copy, Debug)]
pub struct Bearing {
    pub camera: usize,
    pub point: usize,
    pub direction: Vector3<f64>,
}

/// Settings of [`global_positions`].
#[derive(Clone, Debug)]
pub struct PositioningParams {
    pub iterations: usize,
    /// Scale of the Cauchy weights on the residual (the bearing is a unit vector, so this is about a
    /// chord length; 0.1 ≈ 6°), and the residual below which a bearing counts as fitting.
    pub robust_scale: f64,
}

impl Default for PositioningParams {
    fn default() -> Self {
        PositioningParams {
            iterations: 2000,
            robust_scale: 0.1,
        }
    }
}

/// Camera centres and points, defined up to a similarity (centred on the cameras, unit RMS camera
/// distance), and per bearing its residual norm at the end.
#[derive(Clone, Debug)]
pub struct Positions {
    /// `None` for cameras outside the largest group that shared points connect.
    pub cameras: Vec<Option<Vector3<f64>>>,
    pub points: Vec<Vector3<f64>>,
    pub residuals: Vec<f64>,
}

/// Solves for `cameras` centres and `points` positions from `bearings`: a linear start, then the
/// robust scaled-bearing refinement. Cameras or points without bearings are left at the origin.
pub fn global_positions(
    cameras: usize,
    points: usize,
    bearings: &[Bearing],
    params: &PositioningParams,
) -> Positions {
    // Only the cameras of the largest group tied together by shared points have a determined
    // position; the others (and their bearings) are left out of the solve.
    let mut parent: Vec<usize> = (0..cameras).collect();
    fn root(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    let mut first_camera = vec![usize::MAX; points];
    for b in bearings {
        if first_camera[b.point] == usize::MAX {
            first_camera[b.point] = b.camera;
        } else {
            let (a, c) = (
                root(&mut parent, first_camera[b.point]),
                root(&mut parent, b.camera),
            );
            parent[a] = c;
        }
    }
    let mut size = vec![0usize; cameras];
    let mut has_bearing = vec![false; cameras];
    for b in bearings {
        has_bearing[b.camera] = true;
    }
    for (i, &has) in has_bearing.iter().enumerate() {
        if has {
            let r = root(&mut parent, i);
            size[r] += 1;
        }
    }
    let Some(main) = (0..cameras).filter(|&i| size[i] > 0).max_by_key(|&i| size[i]) else {
        return Positions {
            cameras: vec![None; cameras],
            points: vec![Vector3::zeros(); points],
            residuals: vec![f64::INFINITY; bearings.len()],
        };
    };
    let mut compact = vec![usize::MAX; cameras];
    let mut kept_cameras = Vec::new();
    for i in 0..cameras {
        if has_bearing[i] && root(&mut parent, i) == main {
            compact[i] = kept_cameras.len();
            kept_cameras.push(i);
        }
    }
    let kept: Vec<usize> = (0..bearings.len())
        .filter(|&k| compact[bearings[k].camera] != usize::MAX)
        .collect();
    let local: Vec<Bearing> = kept
        .iter()
        .map(|&k| Bearing {
            camera: compact[bearings[k].camera],
            ..bearings[k]
        })
        .collect();
    let solved = solve_connected(kept_cameras.len(), points, &local, params);
    let mut out_cameras = vec![None; cameras];
    for (k, &i) in kept_cameras.iter().enumerate() {
        out_cameras[i] = Some(solved.cameras[k]);
    }
    let mut residuals = vec![f64::INFINITY; bearings.len()];
    for (r, &k) in solved.residuals.iter().zip(&kept) {
        residuals[k] = *r;
    }
    Positions {
        cameras: out_cameras,
        points: solved.points,
        residuals,
    }
}

struct Solved {
    cameras: Vec<Vector3<f64>>,
    points: Vec<Vector3<f64>>,
    residuals: Vec<f64>,
}

/// [`global_positions`] for cameras that shared points tie into one group.
fn solve_connected(
    cameras: usize,
    points: usize,
    bearings: &[Bearing],
    params: &PositioningParams,
) -> Solved {
    let mut c = linear_centres(cameras, points, bearings, params);
    let mut x = triangulate_all(points, bearings, &c, &vec![1.0; bearings.len()]);
    normalize_gauge(&mut c, &mut x);
    let mut s = vec![1.0f64; bearings.len()];
    let mut w = vec![1.0f64; bearings.len()];
    let robust_scale = params.robust_scale;
    // The scale (with the weight it implies) that best fits each bearing to the current positions.
    let update_scales = |c: &[Vector3<f64>], x: &[Vector3<f64>], s: &mut [f64], w: &mut [f64]| {
        for (k, b) in bearings.iter().enumerate() {
            let diff = x[b.point] - c[b.camera];
            let nn = diff.norm_squared();
            s[k] = if nn > 1e-24 {
                (b.direction.dot(&diff) / nn).max(0.0)
            } else {
                0.0
            };
            let r = (b.direction - s[k] * diff).norm();
            w[k] = 1.0 / (1.0 + (r / robust_scale).powi(2));
        }
    };
    for _ in 0..params.iterations {
        update_scales(&c, &x, &mut s, &mut w);
        // X = Σ w s² C + w s d over Σ w s².
        let mut num = vec![Vector3::zeros(); points];
        let mut den = vec![0.0; points];
        for (k, b) in bearings.iter().enumerate() {
            let ws = w[k] * s[k];
            num[b.point] += ws * s[k] * c[b.camera] + ws * b.direction;
            den[b.point] += ws * s[k];
        }
        for p in 0..points {
            if den[p] > 1e-18 {
                x[p] = num[p] / den[p];
            }
        }
        update_scales(&c, &x, &mut s, &mut w);
        // C = Σ w s² X − w s d over Σ w s².
        let mut num = vec![Vector3::zeros(); cameras];
        let mut den = vec![0.0; cameras];
        for (k, b) in bearings.iter().enumerate() {
            let ws = w[k] * s[k];
            num[b.camera] += ws * s[k] * x[b.point] - ws * b.direction;
            den[b.camera] += ws * s[k];
        }
        for i in 0..cameras {
            if den[i] > 1e-18 {
                c[i] = num[i] / den[i];
            }
        }
        normalize_gauge(&mut c, &mut x);
    }
    update_scales(&c, &x, &mut s, &mut w);
    let residuals = bearings
        .iter()
        .zip(&s)
        .map(|(b, &sk)| (b.direction - sk * (x[b.point] - c[b.camera])).norm())
        .collect();
    Solved {
        cameras: c,
        points: x,
        residuals,
    }
}

/// Each point at the weighted least-squares intersection of its rays from the given centres (the
/// origin when its rays are parallel or it has fewer than two).
fn triangulate_all(
    points: usize,
    bearings: &[Bearing],
    c: &[Vector3<f64>],
    weight: &[f64],
) -> Vec<Vector3<f64>> {
    let mut m = vec![Matrix3::zeros(); points];
    let mut r = vec![Vector3::zeros(); points];
    for (b, &w) in bearings.iter().zip(weight) {
        let proj = w * (Matrix3::identity() - b.direction * b.direction.transpose());
        m[b.point] += proj;
        r[b.point] += proj * c[b.camera];
    }
    m.iter()
        .zip(&r)
        .map(|(m, r)| m.try_inverse().map(|inv| inv * r).unwrap_or_else(Vector3::zeros))
        .collect()
}

/// Centres minimising the squared distances of the points from their rays (`(I − d dᵀ)(X − C)`, linear
/// in both), with the points eliminated in closed form: the smallest eigenvector of the reduced
/// 3n×3n matrix that is not a common translation, reweighted ([`ROUNDS`] times, Cauchy on the angle) against
/// outliers. Its sign puts most points in front of the cameras.
const ROUNDS: usize = 10;

fn linear_centres(
    cameras: usize,
    points: usize,
    bearings: &[Bearing],
    params: &PositioningParams,
) -> Vec<Vector3<f64>> {
    let n = 3 * cameras;
    if cameras < 2 {
        return vec![Vector3::zeros(); cameras];
    }
    let mut by_point: Vec<Vec<usize>> = vec![Vec::new(); points];
    for (k, b) in bearings.iter().enumerate() {
        by_point[b.point].push(k);
    }
    // Orthonormal basis of the complement of the common translations.
    let mut basis = DMatrix::<f64>::zeros(n, n - 3);
    {
        let mut full = DMatrix::<f64>::identity(n, n);
        for axis in 0..3 {
            let mut t = DVector::<f64>::zeros(n);
            for i in 0..cameras {
                t[3 * i + axis] = 1.0 / (cameras as f64).sqrt();
            }
            full -= &t * t.transpose();
        }
        let eig = full.symmetric_eigen();
        let mut col = 0;
        for k in 0..n {
            if eig.eigenvalues[k] > 0.5 && col < n - 3 {
                basis.set_column(col, &eig.eigenvectors.column(k));
                col += 1;
            }
        }
    }
    let mut weight = vec![1.0; bearings.len()];
    let mut centres = vec![Vector3::zeros(); cameras];
    for _round in 0..ROUNDS {
        let mut a = DMatrix::<f64>::zeros(n, n);
        for obs in &by_point {
            if obs.len() < 2 {
                continue;
            }
            let projs: Vec<Matrix3<f64>> = obs
                .iter()
                .map(|&k| {
                    weight[k]
                        * (Matrix3::identity() - bearings[k].direction * bearings[k].direction.transpose())
                })
                .collect();
            let Some(inv) = projs.iter().sum::<Matrix3<f64>>().try_inverse() else {
                continue;
            };
            for (u, &ku) in obs.iter().enumerate() {
                let cu = bearings[ku].camera;
                let mut block = a.fixed_view_mut::<3, 3>(3 * cu, 3 * cu);
                block += projs[u];
                for (v, &kv) in obs.iter().enumerate() {
                    let cv = bearings[kv].camera;
                    let cross = projs[u] * inv * projs[v];
                    let mut block = a.fixed_view_mut::<3, 3>(3 * cu, 3 * cv);
                    block -= cross;
                }
            }
        }
        let reduced = basis.transpose() * &a * &basis;
        let eig = reduced.symmetric_eigen();
        let k = eig.eigenvalues.imin();
        let v = &basis * eig.eigenvectors.column(k);
        centres = (0..cameras)
            .map(|i| Vector3::new(v[3 * i], v[3 * i + 1], v[3 * i + 2]))
            .collect();
        let x = triangulate_all(points, bearings, &centres, &weight);
        let front = bearings
            .iter()
            .filter(|b| by_point[b.point].len() >= 2)
            .map(|b| b.direction.dot(&(x[b.point] - centres[b.camera])).signum())
            .sum::<f64>();
        if front < 0.0 {
            centres.iter_mut().for_each(|c| *c = -*c);
        }
        let x = triangulate_all(points, bearings, &centres, &weight);
        // Cauchy weights on the angle between each ray and its point, at twice the median angle (at
        // least `robust_scale`), so a first solution spoiled by outliers still ranks them last.
        let angles: Vec<f64> = bearings
            .iter()
            .map(|b| match (x[b.point] - centres[b.camera]).try_normalize(1e-15) {
                Some(u) => u.dot(&b.direction).clamp(-1.0, 1.0).acos(),
                None => std::f64::consts::PI,
            })
            .collect();
        let mut sorted = angles.clone();
        sorted.sort_by(f64::total_cmp);
        let sigma = (2.0 * sorted[sorted.len() / 2]).max(params.robust_scale);
        for (w, a) in weight.iter_mut().zip(&angles) {
            *w = 1.0 / (1.0 + (a / sigma).powi(2));
        }
    }
    centres
}

/// The solution is defined up to translation and scale: centre the cameras and give them unit RMS
/// distance, so the iterations neither drift nor shrink (the scales absorb the factor).
fn normalize_gauge(c: &mut [Vector3<f64>], x: &mut [Vector3<f64>]) {
    if c.is_empty() {
        return;
    }
    let mean = c.iter().sum::<Vector3<f64>>() / c.len() as f64;
    let rms = (c.iter().map(|v| (v - mean).norm_squared()).sum::<f64>() / c.len() as f64).sqrt();
    if rms < 1e-12 {
        return;
    }
    for v in c.iter_mut().chain(x.iter_mut()) {
        *v = (*v - mean) / rms;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::umeyama::umeyama;
    use rand::{RngExt, SeedableRng};

    /// 20 cameras on a wavy ring around 300 points, each point seen by three cameras three apart,
    /// bearings with 1e-3 noise; `outliers` of them replaced by random directions.
    fn ring(outliers: usize) -> (Vec<Vector3<f64>>, Vec<Bearing>, Vec<usize>) {
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let cams: Vec<Vector3<f64>> = (0..20)
            .map(|k| {
                let a = k as f64 * 0.31;
                Vector3::new(4.0 * a.cos(), 4.0 * a.sin(), 1.0 + 0.3 * (k as f64 * 1.7).sin())
            })
            .collect();
        let mut unit = |scale: f64| {
            Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            ) * scale
        };
        let pts: Vec<Vector3<f64>> = (0..300).map(|_| unit(1.0)).collect();
        let mut bearings = Vec::new();
        for (p, x) in pts.iter().enumerate() {
            let first = p % cams.len();
            for k in 0..3 {
                let camera = (first + k * 3) % cams.len();
                let d = (x - cams[camera]).normalize() + unit(1e-3);
                bearings.push(Bearing {
                    camera,
                    point: p,
                    direction: d.normalize(),
                });
            }
        }
        let wrong: Vec<usize> = (0..bearings.len())
            .step_by(bearings.len() / outliers.max(1))
            .take(outliers)
            .collect();
        for &k in &wrong {
            bearings[k].direction = unit(1.0).normalize();
        }
        (cams, bearings, wrong)
    }

    /// Largest camera error after the best similarity onto the truth, as a fraction of the ring's 8 units.
    fn worst_camera_error(found: &Positions, cams: &[Vector3<f64>]) -> f64 {
        let placed: Vec<Vector3<f64>> = found
            .cameras
            .iter()
            .map(|c| c.expect("every camera placed"))
            .collect();
        let sim = umeyama(&placed, cams, true).expect("alignment");
        placed
            .iter()
            .zip(cams)
            .map(|(f, c)| (sim.transform_point(f) - c).norm())
            .fold(0.0, f64::max)
            / 8.0
    }

    #[test]
    fn recovers_cameras_up_to_similarity() {
        let (cams, bearings, _) = ring(0);
        let found = global_positions(cams.len(), 300, &bearings, &PositioningParams::default());
        let e = worst_camera_error(&found, &cams);
        assert!(e < 0.002, "worst camera error {e}");
    }

    #[test]
    fn outlying_bearings_are_outvoted() {
        // 3 % of the bearings point anywhere.
        let (cams, bearings, wrong) = ring(27);
        let found = global_positions(cams.len(), 300, &bearings, &PositioningParams::default());
        let e = worst_camera_error(&found, &cams);
        assert!(e < 0.03, "worst camera error {e}");
        let flagged = wrong.iter().filter(|&&k| found.residuals[k] > 0.1).count();
        assert!(
            flagged * 10 >= wrong.len() * 8,
            "{flagged} of {} outliers stand out",
            wrong.len()
        );
    }

    #[test]
    fn cameras_without_shared_points_are_left_unplaced() {
        let (cams, mut bearings, _) = ring(0);
        // Camera 20 sees only a point nobody else sees.
        bearings.push(Bearing {
            camera: 20,
            point: 300,
            direction: Vector3::x(),
        });
        let found = global_positions(cams.len() + 1, 301, &bearings, &PositioningParams::default());
        assert!(found.cameras[20].is_none());
        assert!(found.cameras[..20].iter().all(|c| c.is_some()));
    }
}
