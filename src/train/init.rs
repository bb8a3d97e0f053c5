//! Initial Gaussians: from the scene's points (COLMAP points3D, a PLY, or those `nvs train` triangulates
//! with a posed scene's cameras, [`crate::sfm::known_cameras`]) when it has them, else uniformly random
//! inside the cube the cameras look at, or the bounding box of the camera centres when they do not face a
//! common point (3DGS-MCMC's random initialisation). As in
//! 3DGS-MCMC: scales from the 3 nearest neighbours (`√(mean squared distance)`, graphdeco's `distCUDA2`)
//! times `init_scale` (0.1 in gsplat's MCMC preset, 1 in graphdeco's and ubc-vision's code), identity
//! rotations, opacity 0.5, SH DC from the point colours and zero higher bands.

use rand::RngExt;
use rayon::prelude::*;

use crate::camera::Camera;
use crate::point_cloud::PointCloud;
use crate::render::{Gaussians, gaussians::rgb_to_sh_dc, sh_coeffs};

/// The two scales of a scene, fixed when training starts and read from this one place: 3DGS's camera
/// `extent` (the position learning rate is multiplied by it) and the `length` unit of the MCMC noise,
/// the scale regulariser, the footprint bounds and the pose translation rates ([`scene_length`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SceneScale {
    pub extent: f32,
    pub length: f32,
}

impl SceneScale {
    /// The scales of training `cameras` starting from Gaussians at `means`; a `saved_length` (from the
    /// config or a checkpoint) is kept so that a resumed run continues in its own unit.
    pub fn measure(cameras: &[Camera], means: &[[f32; 3]], saved_length: Option<f32>) -> SceneScale {
        SceneScale {
            extent: camera_extent(cameras).1,
            length: saved_length.unwrap_or_else(|| scene_length(cameras, means)),
        }
    }
}

/// The SH degree of every trained scene's buffers (the active degree grows during training).
pub const TRAIN_SH_DEGREE: u32 = 3;

/// The scene's length unit: the median distance of the camera centres to the per-axis median of `means`
/// (the initial Gaussians), 1 when either is empty. gsplat normalises its world so that the cameras'
/// median distance to the scene's focus is 1, and 3DGS-MCMC's constants (the noise `Σ·ε·lr`, the scale
/// regulariser on `exp(s)`) and gsplat's pose rate hold in that unit. Expressed in this length, they act
/// alike whatever units the poses are in (metres, millimetres, an SfM's arbitrary scale).
pub fn scene_length(cameras: &[Camera], means: &[[f32; 3]]) -> f32 {
    if cameras.is_empty() || means.is_empty() {
        return 1.0;
    }
    let median = |mut v: Vec<f32>| {
        v.sort_by(f32::total_cmp);
        v[v.len() / 2]
    };
    let focus = glam::Vec3::from_array(std::array::from_fn(|axis| {
        median(means.iter().map(|m| m[axis]).collect())
    }));
    let length = median(cameras.iter().map(|c| (c.centre() - focus).length()).collect());
    if length.is_finite() && length > 0.0 {
        length
    } else {
        1.0
    }
}

/// Centre and radius of the cameras, as 3DGS's `getNerfppNorm`: the centroid of the camera centres and
/// 1.1 × the largest distance from it (the "scene extent" the position learning rate is scaled by).
pub fn camera_extent(cameras: &[Camera]) -> ([f32; 3], f32) {
    if cameras.is_empty() {
        return ([0.0; 3], 1.0);
    }
    let centres: Vec<glam::Vec3> = cameras.iter().map(Camera::centre).collect();
    let mean = centres.iter().copied().sum::<glam::Vec3>() / centres.len() as f32;
    let far = centres
        .iter()
        .map(|c| (*c - mean).length())
        .fold(0.0f32, f32::max);
    let radius = if far > 0.0 { 1.1 * far } else { 1.0 };
    (mean.to_array(), radius)
}

/// A 3-D tree over point indices, stored implicitly: each slice's median (on the axis of its depth) is
/// the node, the halves its children.
struct KdTree<'a> {
    points: &'a [[f32; 3]],
    order: Vec<u32>,
}

impl<'a> KdTree<'a> {
    fn new(points: &'a [[f32; 3]]) -> KdTree<'a> {
        let mut order: Vec<u32> = (0..points.len() as u32).collect();
        Self::build(points, &mut order, 0);
        KdTree { points, order }
    }

    fn build(points: &[[f32; 3]], idx: &mut [u32], depth: usize) {
        if idx.len() <= 1 {
            return;
        }
        let axis = depth % 3;
        let mid = idx.len() / 2;
        idx.select_nth_unstable_by(mid, |&a, &b| {
            points[a as usize][axis].total_cmp(&points[b as usize][axis])
        });
        let (left, right) = idx.split_at_mut(mid);
        Self::build(points, left, depth + 1);
        Self::build(points, &mut right[1..], depth + 1);
    }

    /// Squared distances of the `K` nearest points other than `skip`, ascending (∞ where fewer exist).
    fn nearest<const K: usize>(&self, query: [f32; 3], skip: u32) -> [f32; K] {
        let mut best = [f32::INFINITY; K];
        self.search(&self.order, 0, query, skip, &mut best);
        best
    }

    fn search<const K: usize>(&self, idx: &[u32], depth: usize, q: [f32; 3], skip: u32, best: &mut [f32; K]) {
        if idx.is_empty() {
            return;
        }
        let mid = idx.len() / 2;
        let i = idx[mid];
        let p = self.points[i as usize];
        if i != skip {
            let d = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
            if d < best[K - 1] {
                let mut k = K - 1;
                while k > 0 && best[k - 1] > d {
                    best[k] = best[k - 1];
                    k -= 1;
                }
                best[k] = d;
            }
        }
        let axis = depth % 3;
        let diff = q[axis] - p[axis];
        let (near, far) = if diff < 0.0 {
            (&idx[..mid], &idx[mid + 1..])
        } else {
            (&idx[mid + 1..], &idx[..mid])
        };
        self.search(near, depth + 1, q, skip, best);
        if diff * diff < best[K - 1] {
            self.search(far, depth + 1, q, skip, best);
        }
    }
}

/// Mean squared distance of each point to its 3 nearest neighbours (fewer when there are fewer points;
/// 0 for a single point).
pub fn knn3_mean_squared_distance(points: &[[f32; 3]]) -> Vec<f32> {
    let tree = KdTree::new(points);
    (0..points.len() as u32)
        .into_par_iter()
        .map(|i| {
            let best: [f32; 3] = tree.nearest(points[i as usize], i);
            let found: Vec<f32> = best.into_iter().filter(|d| d.is_finite()).collect();
            if found.is_empty() {
                0.0
            } else {
                found.iter().sum::<f32>() / found.len() as f32
            }
        })
        .collect()
}

/// Gaussians at `positions` with `colors` (RGB in [0, 1]), in the 3DGS-MCMC initial state, their scales
/// `init_scale` × the neighbour distance.
pub fn gaussians_at(positions: &[[f32; 3]], colors: &[[f32; 3]], init_scale: f32) -> Gaussians {
    let n = positions.len();
    let k = sh_coeffs(TRAIN_SH_DEGREE);
    let dist2 = knn3_mean_squared_distance(positions);
    let mut sh = vec![0.0f32; n * k * 3];
    for (i, c) in colors.iter().enumerate() {
        for ch in 0..3 {
            sh[i * k * 3 + ch] = rgb_to_sh_dc(c[ch]);
        }
    }
    Gaussians {
        sh_degree: TRAIN_SH_DEGREE,
        means: positions.to_vec(),
        // graphdeco clamps the squared distance at 1e-7 before the square root.
        log_scales: dist2
            .iter()
            .map(|&d| [0.5 * d.max(1e-7).ln() + init_scale.ln(); 3])
            .collect(),
        quats: vec![[1.0, 0.0, 0.0, 0.0]; n],
        raw_opacities: vec![0.0; n],
        sh,
    }
}

/// Gaussians from a point cloud (8-bit colours).
pub fn from_points(points: &PointCloud, init_scale: f32) -> Gaussians {
    let colors: Vec<[f32; 3]> = points
        .colors
        .iter()
        .map(|c| [c[0] as f32 / 255.0, c[1] as f32 / 255.0, c[2] as f32 / 255.0])
        .collect();
    gaussians_at(&points.positions, &colors, init_scale)
}

/// The cube the cameras look at, for cameras that face a common point (object-centric captures): the
/// least-squares meeting point of the optical axes, and as half-width the median distance to it times
/// the tangent of half the narrower field of view (what a camera at that distance sees). `None` when the
/// axes do not meet in front of the cameras (forward-facing captures, a single camera). For the
/// NeRF-synthetic scenes this is the cube of about ±1.4 that graphdeco fills with random points.
pub fn looked_at_cube(cameras: &[Camera]) -> Option<([f32; 3], f32)> {
    if cameras.len() < 2 {
        return None;
    }
    let mut a = nalgebra::Matrix3::<f64>::zeros();
    let mut b = nalgebra::Vector3::<f64>::zeros();
    let axes: Vec<(nalgebra::Vector3<f64>, nalgebra::Vector3<f64>)> = cameras
        .iter()
        .map(|c| {
            let centre = c.centre().as_dvec3();
            let forward = (c.rotation.transpose() * glam::Vec3::Z).as_dvec3().normalize();
            (
                nalgebra::Vector3::new(centre.x, centre.y, centre.z),
                nalgebra::Vector3::new(forward.x, forward.y, forward.z),
            )
        })
        .collect();
    for (c, d) in &axes {
        let m = nalgebra::Matrix3::identity() - d * d.transpose();
        a += m;
        b += m * c;
    }
    // Near-parallel axes leave one direction unconstrained: no meeting point.
    let eigen = a.symmetric_eigen();
    if eigen.eigenvalues.min() < 0.05 * cameras.len() as f64 {
        return None;
    }
    let p = a.try_inverse()? * b;
    let mut distances = Vec::with_capacity(axes.len());
    for (c, d) in &axes {
        let along = (p - c).dot(d);
        if along <= 0.0 {
            return None;
        }
        distances.push((p - c).norm());
    }
    distances.sort_by(f64::total_cmp);
    let median = distances[distances.len() / 2];
    let half_fov_tan = cameras
        .iter()
        .map(|c| {
            (f64::from(c.width) / (2.0 * f64::from(c.fx))).min(f64::from(c.height) / (2.0 * f64::from(c.fy)))
        })
        .fold(f64::INFINITY, f64::min);
    let half = median * half_fov_tan;
    (half.is_finite() && half > 0.0).then(|| ([p.x as f32, p.y as f32, p.z as f32], half as f32))
}

/// `count` Gaussians uniformly inside the cube the cameras look at ([`looked_at_cube`]), else inside the
/// bounding box of the camera centres, with random colours. A box that is flat along an axis (cameras on
/// a plane) is given the largest side's extent there.
pub fn random_in_camera_bounds(
    cameras: &[Camera],
    count: usize,
    init_scale: f32,
    rng: &mut impl rand::Rng,
) -> Gaussians {
    let (mut lo, mut hi) = match looked_at_cube(cameras) {
        Some((centre, half)) => (centre.map(|v| v - half), centre.map(|v| v + half)),
        None if cameras.is_empty() => ([-1.0; 3], [1.0; 3]),
        None => {
            let mut lo = [f32::INFINITY; 3];
            let mut hi = [f32::NEG_INFINITY; 3];
            for c in cameras {
                let p = c.centre();
                for a in 0..3 {
                    lo[a] = lo[a].min(p[a]);
                    hi[a] = hi[a].max(p[a]);
                }
            }
            (lo, hi)
        }
    };
    let side = (0..3).map(|a| hi[a] - lo[a]).fold(0.0f32, f32::max).max(1e-3);
    for a in 0..3 {
        if hi[a] - lo[a] < 0.1 * side {
            let mid = 0.5 * (hi[a] + lo[a]);
            (lo[a], hi[a]) = (mid - 0.5 * side, mid + 0.5 * side);
        }
    }
    let positions: Vec<[f32; 3]> = (0..count)
        .map(|_| std::array::from_fn(|a| lo[a] + (hi[a] - lo[a]) * rng.random::<f32>()))
        .collect();
    let colors: Vec<[f32; 3]> = (0..count)
        .map(|_| std::array::from_fn(|_| rng.random::<f32>()))
        .collect();
    gaussians_at(&positions, &colors, init_scale)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn knn_matches_brute_force() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let pts: Vec<[f32; 3]> = (0..700)
            .map(|_| std::array::from_fn(|_| rng.random::<f32>() * 4.0 - 2.0))
            .collect();
        let fast = knn3_mean_squared_distance(&pts);
        for (i, p) in pts.iter().enumerate() {
            let mut d: Vec<f32> = pts
                .iter()
                .enumerate()
                .filter(|&(j, _)| j != i)
                .map(|(_, q)| (0..3).map(|a| (p[a] - q[a]).powi(2)).sum())
                .collect();
            d.sort_by(f32::total_cmp);
            let want = (d[0] + d[1] + d[2]) / 3.0;
            assert!(
                (fast[i] - want).abs() <= 1e-6 * want.max(1e-6),
                "point {i}: {} vs {want}",
                fast[i]
            );
        }
        // Duplicates and tiny inputs.
        assert_eq!(knn3_mean_squared_distance(&[[1.0, 2.0, 3.0]]), vec![0.0]);
        assert_eq!(knn3_mean_squared_distance(&[[0.0; 3], [0.0; 3]]), vec![0.0, 0.0]);
    }

    #[test]
    fn initial_state_is_mcmc_s() {
        let cloud = PointCloud {
            positions: vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            colors: vec![[255, 0, 0], [0, 255, 0], [0, 0, 255], [128, 128, 128]],
        };
        let g = from_points(&cloud, 1.0);
        g.validate().unwrap();
        assert_eq!(g.sh_degree, 3);
        // Point 0's neighbours are all at distance 1: scale 1, or 0.1 with gsplat's factor.
        assert!(g.log_scales[0].iter().all(|s| s.abs() < 1e-6));
        let small = from_points(&cloud, 0.1);
        assert!(small.log_scales[0].iter().all(|s| (s - 0.1f32.ln()).abs() < 1e-6));
        assert!(g.raw_opacities.iter().all(|&o| o == 0.0));
        let dc_red = g.sh[0] * 0.282_094_8 + 0.5;
        assert!((dc_red - 1.0).abs() < 1e-5 && g.sh[3..48].iter().all(|&v| v == 0.0));

        let cams: Vec<Camera> = (0..4)
            .map(|i| {
                let c = glam::Vec3::new(i as f32, (i * i) as f32, 2.0 - i as f32);
                Camera::from_camera_to_world(8, 8, [8.0, 8.0, 4.0, 4.0], glam::Mat4::from_translation(c))
            })
            .collect();
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let r = random_in_camera_bounds(&cams, 500, 1.0, &mut rng);
        assert_eq!(r.len(), 500);
        assert!(r.means.iter().all(|m| (0.0..=3.0).contains(&m[0])
            && (0.0..=9.0).contains(&m[1])
            && (-1.0..=2.0).contains(&m[2])));
        let (centre, radius) = camera_extent(&cams);
        assert!((centre[0] - 1.5).abs() < 1e-6 && radius > 0.0);
    }

    #[test]
    fn looked_at_cube_is_where_inward_cameras_meet() {
        // Eight cameras on a circle of radius 4 around (1, 2, 3), looking at it, 90° field of view.
        let target = glam::Vec3::new(1.0, 2.0, 3.0);
        let cams: Vec<Camera> = (0..8)
            .map(|i| {
                let a = i as f32 * std::f32::consts::TAU / 8.0;
                let centre = target + 4.0 * glam::Vec3::new(a.cos(), 0.3, a.sin()).normalize();
                let forward = (target - centre).normalize();
                let right = forward.cross(glam::Vec3::Y).normalize();
                let down = forward.cross(right);
                let c2w = glam::Mat4::from_cols(
                    right.extend(0.0),
                    down.extend(0.0),
                    forward.extend(0.0),
                    centre.extend(1.0),
                );
                Camera::from_camera_to_world(100, 80, [50.0, 50.0, 50.0, 40.0], c2w)
            })
            .collect();
        let (centre, half) = looked_at_cube(&cams).unwrap();
        assert!((glam::Vec3::from(centre) - target).length() < 1e-3, "{centre:?}");
        // tan of half the narrower field of view: 40/50.
        assert!((half - 4.0 * 0.8).abs() < 1e-3, "{half}");
        let mut rng = rand::rngs::StdRng::seed_from_u64(2);
        let g = random_in_camera_bounds(&cams, 300, 1.0, &mut rng);
        assert!(
            g.means
                .iter()
                .all(|m| (0..3).all(|a| (m[a] - centre[a]).abs() <= half + 1e-4))
        );
        // Cameras side by side looking the same way (forward-facing): no meeting point.
        let parallel: Vec<Camera> = (0..4)
            .map(|i| {
                let c2w = glam::Mat4::from_translation(glam::Vec3::new(i as f32 * 0.1, 0.0, 0.0));
                Camera::from_camera_to_world(100, 80, [50.0, 50.0, 50.0, 40.0], c2w)
            })
            .collect();
        assert!(looked_at_cube(&parallel).is_none());
    }
}
