//! Per-camera pose refinement (gsplat's `CameraOptModule`): a 9-D residual per training camera, a
//! translation `Δt` and a 6-D rotation `Δr` added to the identity (1,0,0,0,1,0) and made a rotation `Rδ` by
//! Gram–Schmidt (rows b1, b2, b3 = b1 × b2), right-multiplied onto camera-to-world:
//! `c2w' = c2w · [Rδ | Δt]`, so world-to-camera becomes `R' = Rδᵀ·R`, `t' = Rδᵀ·(t − Δt)`.
//! The rasterizer's gradient with respect to the world-to-camera `R'`, `t'` is chained to the residual
//! here on the CPU (in f64); each camera has its own Adam state, stepped when the camera is used.

use nalgebra::{Matrix3, Vector3};

use super::adam::{AdamHyper, CpuAdam};
use crate::camera::Camera;
use crate::geometry::Pose;
use crate::geometry::rotation::rotation_angle;

pub type Residual = [f64; 9];

fn six_d(residual: &Residual) -> (Vector3<f64>, Vector3<f64>) {
    (
        Vector3::new(1.0 + residual[3], residual[4], residual[5]),
        Vector3::new(residual[6], 1.0 + residual[7], residual[8]),
    )
}

/// Gram–Schmidt of the 6-D rotation (identity added): `Rδ`, whose rows are b1, b2, b3 = b1 × b2.
pub fn rotation_6d_to_matrix(a1: Vector3<f64>, a2: Vector3<f64>) -> Matrix3<f64> {
    let b1 = a1 / a1.norm();
    let u = a2 - b1 * b1.dot(&a2);
    let b2 = u / u.norm();
    Matrix3::from_rows(&[b1.transpose(), b2.transpose(), b1.cross(&b2).transpose()])
}

/// The gradient with respect to `(a1, a2)` of a loss whose gradient with respect to
/// `rotation_6d_to_matrix(a1, a2)` is `g`.
pub fn rotation_6d_backward(
    a1: Vector3<f64>,
    a2: Vector3<f64>,
    g: &Matrix3<f64>,
) -> (Vector3<f64>, Vector3<f64>) {
    let row = |i: usize| -> Vector3<f64> { g.row(i).transpose() };
    let n1 = a1.norm();
    let b1 = a1 / n1;
    let u = a2 - b1 * b1.dot(&a2);
    let nu = u.norm();
    let b2 = u / nu;
    // b3 = b1 × b2.
    let gb1 = row(0) + b2.cross(&row(2));
    let gb2 = row(1) + row(2).cross(&b1);
    // b2 = u/|u|.
    let gu = (gb2 - b2 * b2.dot(&gb2)) / nu;
    // u = a2 − (b1·a2)·b1.
    let b1_gu = b1.dot(&gu);
    let ga2 = gu - b1 * b1_gu;
    let gb1 = gb1 - (a2 * b1_gu + gu * b1.dot(&a2));
    // b1 = a1/|a1|.
    let ga1 = (gb1 - b1 * b1.dot(&gb1)) / n1;
    (ga1, ga2)
}

/// The world-to-camera pose of `base` with `residual` applied, in f64.
pub fn refined_world_to_camera(base: &Camera, residual: &Residual) -> Pose {
    let (a1, a2) = six_d(residual);
    let rd = rotation_6d_to_matrix(a1, a2);
    let start = Pose::from_camera(base);
    let dt = Vector3::new(residual[0], residual[1], residual[2]);
    // R' = Rδᵀ·R0, t' = Rδᵀ·(t0 − Δt).
    Pose {
        rotation: rd.transpose() * start.rotation,
        translation: rd.transpose() * (start.translation - dt),
    }
}

/// `base` with `residual` applied.
pub fn refined_camera(base: &Camera, residual: &Residual) -> Camera {
    refined_world_to_camera(base, residual).to_camera(base)
}

/// Chains `∂L/∂R'` and `∂L/∂t'` of the refined world-to-camera to the 9-D residual.
pub fn residual_gradient(
    base: &Camera,
    residual: &Residual,
    grad_r: &Matrix3<f64>,
    grad_t: Vector3<f64>,
) -> Residual {
    let (a1, a2) = six_d(residual);
    let rd = rotation_6d_to_matrix(a1, a2);
    let start = Pose::from_camera(base);
    let shifted = start.translation - Vector3::new(residual[0], residual[1], residual[2]);
    // With P = Rδᵀ: ∂L/∂P = G_R·R0ᵀ + G_t·(t0 − Δt)ᵀ, and ∂L/∂Rδ = (∂L/∂P)ᵀ.
    let g_p = grad_r * start.rotation.transpose() + grad_t * shifted.transpose();
    // ∂L/∂Δt = −Rδ·G_t.
    let g_dt = -(rd * grad_t);
    let (ga1, ga2) = rotation_6d_backward(a1, a2, &g_p.transpose());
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
        let grad_r = Matrix3::from_fn(|i, j| g(3 * i + j));
        let grad = residual_gradient(
            base,
            &self.residuals[index],
            &grad_r,
            Vector3::new(g(9), g(10), g(11)),
        );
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
    let (ra, rb) = (Pose::from_camera(a).rotation, Pose::from_camera(b).rotation);
    let angle = rotation_angle(&ra, &rb).to_degrees();
    (angle, f64::from((a.centre() - b.centre()).length()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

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
        let col = |j: usize| Vec3::new(rd[(0, j)] as f32, rd[(1, j)] as f32, rd[(2, j)] as f32);
        let t = glam::Mat4::from_cols(
            col(0).extend(0.0),
            col(1).extend(0.0),
            col(2).extend(0.0),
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
        let w = Matrix3::new(0.3, -1.2, 0.5, 0.7, 0.1, -0.4, -0.9, 0.6, 0.2);
        let wt = Vector3::new(0.4, -0.8, 1.1);
        let loss = |res: &Residual| {
            let Pose {
                rotation: r,
                translation: t,
            } = refined_world_to_camera(&cam, res);
            w.component_mul(&r).sum() + wt.dot(&t) + 0.5 * t.norm_squared()
        };
        let res = [0.1, -0.2, 0.05, 0.02, -0.03, 0.01, 0.04, 0.02, -0.05];
        let t = refined_world_to_camera(&cam, &res).translation;
        let grad_t = wt + t;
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
