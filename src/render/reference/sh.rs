//! graphdeco's real spherical-harmonics basis up to degree 3 (`eval_sh`) and its derivatives with
//! respect to the (already normalised) view direction, written out term by term.

use nalgebra::Vector3;

const C0: f64 = 0.28209479177387814;
const C1: f64 = 0.4886025119029199;
const C2: [f64; 5] = [
    1.0925484305920792,
    -1.0925484305920792,
    0.31539156525252005,
    -1.0925484305920792,
    0.5462742152960396,
];
const C3: [f64; 7] = [
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
];

/// `Y_k(d)` for the 16 coefficients of degrees 0 to 3.
pub(super) fn basis(d: &Vector3<f64>) -> [f64; 16] {
    let (x, y, z) = (d.x, d.y, d.z);
    let (xx, yy, zz) = (x * x, y * y, z * z);
    [
        C0,
        -C1 * y,
        C1 * z,
        -C1 * x,
        C2[0] * x * y,
        C2[1] * y * z,
        C2[2] * (2.0 * zz - xx - yy),
        C2[3] * x * z,
        C2[4] * (xx - yy),
        C3[0] * y * (3.0 * xx - yy),
        C3[1] * x * y * z,
        C3[2] * y * (4.0 * zz - xx - yy),
        C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy),
        C3[4] * x * (4.0 * zz - xx - yy),
        C3[5] * z * (xx - yy),
        C3[6] * x * (xx - 3.0 * yy),
    ]
}

/// `∂Y_k/∂d` (x, y, z partials) for the 16 coefficients, `d` treated as a free vector.
pub(super) fn basis_gradient(d: &Vector3<f64>) -> [Vector3<f64>; 16] {
    let (x, y, z) = (d.x, d.y, d.z);
    let (xx, yy, zz) = (x * x, y * y, z * z);
    let v = Vector3::new;
    [
        v(0.0, 0.0, 0.0),
        v(0.0, -C1, 0.0),
        v(0.0, 0.0, C1),
        v(-C1, 0.0, 0.0),
        C2[0] * v(y, x, 0.0),
        C2[1] * v(0.0, z, y),
        C2[2] * v(-2.0 * x, -2.0 * y, 4.0 * z),
        C2[3] * v(z, 0.0, x),
        C2[4] * v(2.0 * x, -2.0 * y, 0.0),
        C3[0] * v(6.0 * x * y, 3.0 * xx - 3.0 * yy, 0.0),
        C3[1] * v(y * z, x * z, x * y),
        C3[2] * v(-2.0 * x * y, 4.0 * zz - xx - 3.0 * yy, 8.0 * y * z),
        C3[3] * v(-6.0 * x * z, -6.0 * y * z, 6.0 * zz - 3.0 * xx - 3.0 * yy),
        C3[4] * v(4.0 * zz - 3.0 * xx - yy, -2.0 * x * y, 8.0 * x * z),
        C3[5] * v(2.0 * x * z, -2.0 * y * z, xx - yy),
        C3[6] * v(3.0 * xx - 3.0 * yy, -6.0 * x * y, 0.0),
    ]
}
