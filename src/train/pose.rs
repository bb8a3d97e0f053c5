//! Per-camera pose refinement (gsplat's `CameraOptModule`): a 9-D residual per training camera, a
//! translation `Δt` and a 6-D rotation `Δr` added to the identity (1,0,0,0,1,0) and made a rotation `Rδ` by
//! Gram–Schmidt (rows b1, b2, b3 = b1 × b2), right-multiplied onto camera-to-world:
//! `c2w' = c2w · [Rδ | Δt]`, so world-to-camera becomes `R' = Rδᵀ·R`, `t' = Rδᵀ·(t − Δt)`.
//! The rasterizer's gradient with respect to the world-to-camera `R'`, `t'` is chained to the residual
//! here on the CPU (in f64); each camera has its own Adam state, stepped when the camera is used.

use glam::{Mat3, Vec3};

use super::adam::{AdamHyper, CpuAdam};
use crate::camera::Camera;

pub type Mat = [[f64; 3]; 3];
pub type Residual = [f64; 9];

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn scale(a: [f64; 3], s: f64) -> [f64; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

fn six_d(residual: &Residual) -> ([f64; 3], [f64; 3]) {
    (
        [1.0 + residual[3], residual[4], residual[5]],
        [residual[6], 1.0 + residual[7], residual[8]],
    )
}

/// Gram–Schmidt of the 6-D rotation (identity added): the rows of `Rδ`.
pub fn rotation_6d_to_matrix(a1: [f64; 3], a2: [f64; 3]) -> Mat {
    let b1 = scale(a1, 1.0 / dot(a1, a1).sqrt());
    let u = sub(a2, scale(b1, dot(b1, a2)));
    let b2 = scale(u, 1.0 / dot(u, u).sqrt());
    [b1, b2, cross(b1, b2)]
}

/// The gradient with respect to `(a1, a2)` of a loss whose gradient with respect to the rows of
/// `rotation_6d_to_matrix(a1, a2)` is `g`.
pub fn rotation_6d_backward(a1: [f64; 3], a2: [f64; 3], g: &Mat) -> ([f64; 3], [f64; 3]) {
    let n1 = dot(a1, a1).sqrt();
    let b1 = scale(a1, 1.0 / n1);
    let u = sub(a2, scale(b1, dot(b1, a2)));
    let nu = dot(u, u).sqrt();
    let b2 = scale(u, 1.0 / nu);
    // b3 = b1 × b2.
    let gb1 = add(g[0], cross(b2, g[2]));
    let gb2 = add(g[1], cross(g[2], b1));
    // b2 = u/|u|.
    let gu = scale(sub(gb2, scale(b2, dot(b2, gb2))), 1.0 / nu);
    // u = a2 − (b1·a2)·b1.
    let b1_gu = dot(b1, gu);
    let ga2 = sub(gu, scale(b1, b1_gu));
    let gb1 = sub(gb1, add(scale(a2, b1_gu), scale(gu, dot(b1, a2))));
    // b1 = a1/|a1|.
    let ga1 = scale(sub(gb1, scale(b1, dot(b1, gb1))), 1.0 / n1);
    (ga1, ga2)
}

fn mat_of(m: Mat3) -> Mat {
    // glam is column-major: row i is (col0[i], col1[i], col2[i]).
    std::array::from_fn(|i| std::array::from_fn(|j| f64::from(m.col(j)[i])))
}

/// World-to-camera `(R', t')` of `base` with `residual` applied, in f64 (rows of R').
pub fn refined_world_to_camera(base: &Camera, residual: &Residual) -> (Mat, [f64; 3]) {
    let (a1, a2) = six_d(residual);
    let rd = rotation_6d_to_matrix(a1, a2);
    let r0 = mat_of(base.rotation);
    let t0 = [0, 1, 2].map(|i| f64::from(base.translation[i]));
    let dt = [residual[0], residual[1], residual[2]];
    let shifted = sub(t0, dt);
    // R' = Rδᵀ·R0, t' = Rδᵀ·(t0 − Δt).
    let r: Mat = std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| rd[k][i] * r0[k][j]).sum()));
    let t = std::array::from_fn(|i| (0..3).map(|k| rd[k][i] * shifted[k]).sum());
    (r, t)
}

/// `base` with `residual` applied.
pub fn refined_camera(base: &Camera, residual: &Residual) -> Camera {
    let (r, t) = refined_world_to_camera(base, residual);
    let col = |j: usize| Vec3::new(r[0][j] as f32, r[1][j] as f32, r[2][j] as f32);
    Camera {
        rotation: Mat3::from_cols(col(0), col(1), col(2)),
        translation: Vec3::new(t[0] as f32, t[1] as f32, t[2] as f32),
        ..*base
    }
}

/// Chains `∂L/∂R'` (row-major) and `∂L/∂t'` of the refined world-to-camera to the 9-D residual.
pub fn residual_gradient(base: &Camera, residual: &Residual, grad_r: &Mat, grad_t: [f64; 3]) -> Residual {
    let (a1, a2) = six_d(residual);
    let rd = rotation_6d_to_matrix(a1, a2);
    let r0 = mat_of(base.rotation);
    let t0 = [0, 1, 2].map(|i| f64::from(base.translation[i]));
    let shifted = sub(t0, [residual[0], residual[1], residual[2]]);
    // With P = Rδᵀ: ∂L/∂P = G_R·R0ᵀ + G_t·(t0 − Δt)ᵀ, and ∂L/∂Rδ = (∂L/∂P)ᵀ.
    let g_p: Mat = std::array::from_fn(|i| {
        std::array::from_fn(|j| (0..3).map(|k| grad_r[i][k] * r0[j][k]).sum::<f64>() + grad_t[i] * shifted[j])
    });
    let g_rd: Mat = std::array::from_fn(|i| std::array::from_fn(|j| g_p[j][i]));
    // ∂L/∂Δt = −Rδ·G_t.
    let g_dt: [f64; 3] = std::array::from_fn(|i| -(0..3).map(|k| rd[i][k] * grad_t[k]).sum::<f64>());
    let (ga1, ga2) = rotation_6d_backward(a1, a2, &g_rd);
    [
        g_dt[0], g_dt[1], g_dt[2], ga1[0], ga1[1], ga1[2], ga2[0], ga2[1], ga2[2],
    ]
}

/// The residuals of every training camera with their Adam state.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PoseRefiner {
    pub residuals: Vec<Residual>,
    pub adam: Vec<CpuAdam>,
    /// Adam steps taken per camera.
    pub steps: Vec<u64>,
}

impl PoseRefiner {
    pub fn new(cameras: usize) -> PoseRefiner {
        PoseRefiner {
            residuals: vec![[0.0; 9]; cameras],
            adam: vec![CpuAdam::new(9); cameras],
            steps: vec![0; cameras],
        }
    }

    /// One Adam step of camera `index` from the world-to-camera gradient (12 floats: ∂L/∂R row-major,
    /// then ∂L/∂t). The translation's rate is `lr` in units of `length` (the scene's length unit,
    /// [`crate::train::init::scene_length`]), so it moves cameras alike whatever the scene's units.
    pub fn step(
        &mut self,
        index: usize,
        base: &Camera,
        camera_grad: &[f32; 12],
        lr: f64,
        length: f64,
        hyper: AdamHyper,
    ) {
        let g = |k: usize| f64::from(camera_grad[k]);
        let grad_r: Mat = std::array::from_fn(|i| std::array::from_fn(|j| g(3 * i + j)));
        let grad = residual_gradient(base, &self.residuals[index], &grad_r, [g(9), g(10), g(11)]);
        if grad.iter().any(|v| !v.is_finite()) {
            return;
        }
        self.steps[index] += 1;
        let step = self.steps[index];
        let rate = |i: usize| if i < 3 { lr * length } else { lr };
        self.adam[index].step(&mut self.residuals[index], &grad, rate, hyper, step);
    }

    pub fn camera(&self, index: usize, base: &Camera) -> Camera {
        refined_camera(base, &self.residuals[index])
    }
}

/// Rotation angle in degrees between two world-to-camera rotations, and the distance between centres.
pub fn pose_error(a: &Camera, b: &Camera) -> (f64, f64) {
    let ra = mat_of(a.rotation);
    let rb = mat_of(b.rotation);
    let trace: f64 = (0..3)
        .map(|i| (0..3).map(|k| ra[i][k] * rb[i][k]).sum::<f64>())
        .sum();
    let angle = ((trace - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees();
    (angle, f64::from((a.centre() - b.centre()).length()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn base() -> Camera {
        let c2w = glam::Mat4::from_rotation_translation(
            glam::Quat::from_euler(glam::EulerRot::XYZ, 0.4, -0.9, 0.2),
            Vec3::new(0.5, -1.0, 2.0),
        );
        Camera::from_camera_to_world(64, 48, [50.0, 50.0, 32.0, 24.0], c2w)
    }

    #[test]
    fn zero_residual_is_identity_and_matches_c2w_product() {
        let cam = base();
        let same = refined_camera(&cam, &[0.0; 9]);
        assert!(
            same.rotation.abs_diff_eq(cam.rotation, 1e-6)
                && same.translation.abs_diff_eq(cam.translation, 1e-6)
        );
        let res = [0.1, -0.2, 0.05, 0.02, -0.03, 0.01, 0.04, 0.02, -0.05];
        let (a1, a2) = six_d(&res);
        let rd = rotation_6d_to_matrix(a1, a2);
        let t = glam::Mat4::from_cols(
            Vec3::new(rd[0][0] as f32, rd[1][0] as f32, rd[2][0] as f32).extend(0.0),
            Vec3::new(rd[0][1] as f32, rd[1][1] as f32, rd[2][1] as f32).extend(0.0),
            Vec3::new(rd[0][2] as f32, rd[1][2] as f32, rd[2][2] as f32).extend(0.0),
            glam::Vec4::new(res[0] as f32, res[1] as f32, res[2] as f32, 1.0),
        );
        let want = cam.camera_to_world() * t;
        let got = refined_camera(&cam, &res).camera_to_world();
        assert!(got.abs_diff_eq(want, 1e-5), "{got} vs {want}");
    }

    #[test]
    fn residual_gradient_matches_finite_differences() {
        let cam = base();
        // A smooth scalar function of (R', t') with known gradient: L = Σ W∘R' + w·t' + ½|t'|².
        let w: Mat = [[0.3, -1.2, 0.5], [0.7, 0.1, -0.4], [-0.9, 0.6, 0.2]];
        let wt = [0.4, -0.8, 1.1];
        let loss = |res: &Residual| {
            let (r, t) = refined_world_to_camera(&cam, res);
            let mut l = 0.0;
            for i in 0..3 {
                for j in 0..3 {
                    l += w[i][j] * r[i][j];
                }
                l += wt[i] * t[i] + 0.5 * t[i] * t[i];
            }
            l
        };
        let res = [0.1, -0.2, 0.05, 0.02, -0.03, 0.01, 0.04, 0.02, -0.05];
        let (_, t) = refined_world_to_camera(&cam, &res);
        let grad_t = [wt[0] + t[0], wt[1] + t[1], wt[2] + t[2]];
        let g = residual_gradient(&cam, &res, &w, grad_t);
        for k in 0..9 {
            let h = 1e-6;
            let (mut a, mut b) = (res, res);
            a[k] += h;
            b[k] -= h;
            let fd = (loss(&a) - loss(&b)) / (2.0 * h);
            assert!(
                (g[k] - fd).abs() < 1e-6 * (1.0 + fd.abs()),
                "component {k}: {} vs {fd}",
                g[k]
            );
        }
    }

    #[test]
    fn pose_error_measures_rotation_and_centre() {
        let cam = base();
        let moved = refined_camera(&cam, &[0.3, 0.0, 0.4, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let (angle, dist) = pose_error(&cam, &moved);
        // The rotations are f32: acos near 1 turns their rounding into a few hundredths of a degree.
        assert!(angle < 0.05 && (dist - 0.5).abs() < 1e-5, "{angle} {dist}");
        let s = 5f64.to_radians().tan();
        let turned = refined_camera(&cam, &[0.0, 0.0, 0.0, 0.0, s, 0.0, 0.0, 0.0, 0.0]);
        let (angle, dist) = pose_error(&cam, &turned);
        assert!((angle - 5.0).abs() < 1e-2 && dist < 1e-5, "{angle} {dist}");
    }
}
