//! Essential matrices: Nistér's five-point solver (in Stewénius' action-matrix form), the linear eight-point
//! solver for non-minimal refits, decomposition into the four (R, t), the cheirality test, and the Sampson error.
//!
//! Conventions: points are normalised image coordinates `K⁻¹ [u v 1]ᵀ` (first two entries); the essential
//! matrix satisfies `x_bᵀ E x_a = 0` with `E = [t]ₓ R` for the pose `x_b = R x_a + t`.

use nalgebra::{Matrix3, SMatrix, SVector, Vector2, Vector3};

use super::rotation::skew;

/// The essential matrix `[t]ₓ R` of the relative pose `x_b = R x_a + t`.
pub fn essential_from_pose(rotation: &Matrix3<f64>, translation: &Vector3<f64>) -> Matrix3<f64> {
    skew(translation) * rotation
}

/// The fundamental matrix `K_b⁻ᵀ E K_a⁻¹` for pinhole intrinsics `[fx, fy, cx, cy]`.
pub fn fundamental_from_essential(
    essential: &Matrix3<f64>,
    intrinsics_a: [f64; 4],
    intrinsics_b: [f64; 4],
) -> Matrix3<f64> {
    let k_inv = |k: [f64; 4]| {
        Matrix3::new(
            1.0 / k[0],
            0.0,
            -k[2] / k[0],
            0.0,
            1.0 / k[1],
            -k[3] / k[1],
            0.0,
            0.0,
            1.0,
        )
    };
    k_inv(intrinsics_b).transpose() * essential * k_inv(intrinsics_a)
}

/// Squared Sampson distance of the correspondence `a ↔ b` to the epipolar geometry `bᵀ F a = 0`, in the units
/// of the points (pixels for a fundamental matrix, normalised units for an essential matrix).
#[inline]
pub fn sampson_error_sq(f: &Matrix3<f64>, a: &Vector2<f64>, b: &Vector2<f64>) -> f64 {
    let ha = Vector3::new(a.x, a.y, 1.0);
    let hb = Vector3::new(b.x, b.y, 1.0);
    let fa = f * ha;
    let ftb = f.transpose() * hb;
    let num = hb.dot(&fa);
    let den = fa.x * fa.x + fa.y * fa.y + ftb.x * ftb.x + ftb.y * ftb.y;
    if den <= f64::MIN_POSITIVE {
        f64::INFINITY
    } else {
        num * num / den
    }
}

// ---- polynomials in (x, y, z) of degree ≤ 3 for the five-point constraints ----

/// Monomial exponents (x, y, z). Columns 0..10 are the cubic monomials eliminated by Gauss–Jordan; 10..20
/// are the basis of the quotient ring: xx xy yy xz yz zz x y z 1.
const MONOMIALS: [(u8, u8, u8); 20] = [
    (3, 0, 0),
    (2, 1, 0),
    (1, 2, 0),
    (0, 3, 0),
    (2, 0, 1),
    (1, 1, 1),
    (0, 2, 1),
    (1, 0, 2),
    (0, 1, 2),
    (0, 0, 3),
    (2, 0, 0),
    (1, 1, 0),
    (0, 2, 0),
    (1, 0, 1),
    (0, 1, 1),
    (0, 0, 2),
    (1, 0, 0),
    (0, 1, 0),
    (0, 0, 1),
    (0, 0, 0),
];

const fn monomial_index(e: (u8, u8, u8)) -> usize {
    let mut i = 0;
    while i < 20 {
        let m = MONOMIALS[i];
        if m.0 == e.0 && m.1 == e.1 && m.2 == e.2 {
            return i;
        }
        i += 1;
    }
    panic!("monomial of degree > 3")
}

/// Indices of x, y, z, 1 (the linear polynomials' support).
const LINEAR: [usize; 4] = [16, 17, 18, 19];
/// Indices of the quadratic-or-lower monomials.
const QUADRATIC: [usize; 10] = [10, 11, 12, 13, 14, 15, 16, 17, 18, 19];

type Poly = [f64; 20];

/// Product table: `PRODUCT[i][j]` is the index of `QUADRATIC[i] * LINEAR[j]`.
const PRODUCT: [[usize; 4]; 10] = {
    let mut table = [[0usize; 4]; 10];
    let mut i = 0;
    while i < 10 {
        let mut j = 0;
        while j < 4 {
            let a = MONOMIALS[QUADRATIC[i]];
            let b = MONOMIALS[LINEAR[j]];
            table[i][j] = monomial_index((a.0 + b.0, a.1 + b.1, a.2 + b.2));
            j += 1;
        }
        i += 1;
    }
    table
};

/// `p * q` where `p` has degree ≤ 2 and `q` degree ≤ 1.
fn poly_mul(p: &Poly, q: &Poly) -> Poly {
    let mut out = [0.0; 20];
    for (qi, &i) in QUADRATIC.iter().enumerate() {
        let pi = p[i];
        if pi == 0.0 {
            continue;
        }
        let row = &PRODUCT[qi];
        out[row[0]] += pi * q[16];
        out[row[1]] += pi * q[17];
        out[row[2]] += pi * q[18];
        out[row[3]] += pi * q[19];
    }
    out
}

fn poly_add(p: &mut Poly, q: &Poly, scale: f64) {
    for (a, b) in p.iter_mut().zip(q) {
        *a += scale * b;
    }
}

/// Null space of the 5×9 epipolar constraint matrix by Gauss–Jordan elimination with partial pivoting.
/// Returns the four basis vectors, or `None` for degenerate samples.
fn five_point_nullspace(a: &[Vector2<f64>], b: &[Vector2<f64>]) -> Option<[[f64; 9]; 4]> {
    let mut m = [[0.0f64; 9]; 5];
    for k in 0..5 {
        let (xa, ya) = (a[k].x, a[k].y);
        let (xb, yb) = (b[k].x, b[k].y);
        m[k] = [xb * xa, xb * ya, xb, yb * xa, yb * ya, yb, xa, ya, 1.0];
    }
    // Full pivoting over columns keeps the elimination stable; track the column order.
    let mut cols: [usize; 9] = [0, 1, 2, 3, 4, 5, 6, 7, 8];
    for r in 0..5 {
        let (mut pr, mut pc, mut best) = (r, r, 0.0);
        for (i, row) in m.iter().enumerate().skip(r) {
            for (j, v) in row.iter().enumerate().skip(r) {
                if v.abs() > best {
                    best = v.abs();
                    pr = i;
                    pc = j;
                }
            }
        }
        if best < 1e-12 {
            return None;
        }
        m.swap(r, pr);
        for row in m.iter_mut() {
            row.swap(r, pc);
        }
        cols.swap(r, pc);
        let inv = 1.0 / m[r][r];
        for v in m[r].iter_mut() {
            *v *= inv;
        }
        for i in 0..5 {
            if i != r {
                let f = m[i][r];
                if f != 0.0 {
                    let pivot_row = m[r];
                    for (v, p) in m[i].iter_mut().zip(pivot_row) {
                        *v -= f * p;
                    }
                }
            }
        }
    }
    // m = [I | C] in permuted columns; null vectors: free column k = 1, pivots = -C[:, k].
    let mut basis = [[0.0f64; 9]; 4];
    for (k, v) in basis.iter_mut().enumerate() {
        let free = 5 + k;
        v[cols[free]] = 1.0;
        for r in 0..5 {
            v[cols[r]] = -m[r][free];
        }
        let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        v.iter_mut().for_each(|x| *x /= norm);
    }
    Some(basis)
}

/// All essential matrices (up to 10) consistent with five correspondences in normalised coordinates
/// (Nistér 2004; action-matrix formulation of Stewénius et al. 2006). Each is scaled to unit Frobenius norm.
pub fn five_point(a: &[Vector2<f64>], b: &[Vector2<f64>]) -> Vec<Matrix3<f64>> {
    assert!(
        a.len() == 5 && b.len() == 5,
        "five_point needs exactly five correspondences"
    );
    let Some(basis) = five_point_nullspace(a, b) else {
        return Vec::new();
    };
    // E = x X + y Y + z Z + W, entries as linear polynomials.
    let mut e: [[Poly; 3]; 3] = [[[0.0; 20]; 3]; 3];
    for (r, row) in e.iter_mut().enumerate() {
        for (c, p) in row.iter_mut().enumerate() {
            let k = 3 * r + c;
            p[16] = basis[0][k];
            p[17] = basis[1][k];
            p[18] = basis[2][k];
            p[19] = basis[3][k];
        }
    }
    let mut constraints = [[0.0f64; 20]; 10];
    // det(E) = 0.
    let minor = |r1: usize, c1: usize, r2: usize, c2: usize| {
        let mut m = poly_mul(&e[r1][c1], &e[r2][c2]);
        poly_add(&mut m, &poly_mul(&e[r1][c2], &e[r2][c1]), -1.0);
        m
    };
    let mut det = poly_mul(&minor(1, 1, 2, 2), &e[0][0]);
    poly_add(&mut det, &poly_mul(&minor(1, 0, 2, 2), &e[0][1]), -1.0);
    poly_add(&mut det, &poly_mul(&minor(1, 0, 2, 1), &e[0][2]), 1.0);
    constraints[0] = det;
    // 2 E Eᵀ E - tr(E Eᵀ) E = 0.
    let mut eet: [[Poly; 3]; 3] = [[[0.0; 20]; 3]; 3];
    for i in 0..3 {
        for j in i..3 {
            let mut s = [0.0; 20];
            for (eik, ejk) in e[i].iter().zip(&e[j]) {
                poly_add(&mut s, &poly_mul(eik, ejk), 1.0);
            }
            eet[i][j] = s;
            eet[j][i] = s;
        }
    }
    let mut trace = eet[0][0];
    poly_add(&mut trace, &eet[1][1], 1.0);
    poly_add(&mut trace, &eet[2][2], 1.0);
    for i in 0..3 {
        for j in 0..3 {
            let mut s = [0.0; 20];
            for k in 0..3 {
                poly_add(&mut s, &poly_mul(&eet[i][k], &e[k][j]), 2.0);
            }
            poly_add(&mut s, &poly_mul(&trace, &e[i][j]), -1.0);
            constraints[1 + 3 * i + j] = s;
        }
    }
    // Gauss–Jordan on the 10 cubic columns: cubic_k = -Σ B[k][l] basis_l.
    let mut m = constraints;
    for col in 0..10 {
        let pivot = (col..10)
            .max_by(|&i, &j| m[i][col].abs().total_cmp(&m[j][col].abs()))
            .unwrap_or(col);
        if m[pivot][col].abs() < 1e-14 {
            return Vec::new();
        }
        m.swap(col, pivot);
        let inv = 1.0 / m[col][col];
        for v in m[col].iter_mut() {
            *v *= inv;
        }
        let pivot_row = m[col];
        for (i, row) in m.iter_mut().enumerate() {
            if i != col {
                let f = row[col];
                if f != 0.0 {
                    for (v, p) in row.iter_mut().zip(pivot_row) {
                        *v -= f * p;
                    }
                }
            }
        }
    }
    // Action matrix of multiplication by x on the basis [xx xy yy xz yz zz x y z 1].
    let mut action = SMatrix::<f64, 10, 10>::zeros();
    let reduced_row = |cubic: (u8, u8, u8)| {
        let k = monomial_index(cubic);
        let mut r = [0.0; 10];
        for l in 0..10 {
            r[l] = -m[k][10 + l];
        }
        r
    };
    let rows_from_cubic: [(usize, (u8, u8, u8)); 6] = [
        (0, (3, 0, 0)),
        (1, (2, 1, 0)),
        (2, (1, 2, 0)),
        (3, (2, 0, 1)),
        (4, (1, 1, 1)),
        (5, (1, 0, 2)),
    ];
    for (row, cubic) in rows_from_cubic {
        let r = reduced_row(cubic);
        for l in 0..10 {
            action[(row, l)] = r[l];
        }
    }
    // x·x = xx, x·y = xy, x·z = xz, x·1 = x.
    action[(6, 0)] = 1.0;
    action[(7, 1)] = 1.0;
    action[(8, 3)] = 1.0;
    action[(9, 6)] = 1.0;
    if action.iter().any(|v| !v.is_finite()) {
        return Vec::new();
    }
    let Some(schur) = nalgebra::Schur::try_new(action, 1e-14, 500) else {
        return Vec::new();
    };
    let eigenvalues = schur.complex_eigenvalues();
    let mut solutions = Vec::new();
    for lambda in eigenvalues.iter() {
        if lambda.im.abs() > 1e-8 * (1.0 + lambda.re.abs()) {
            continue;
        }
        let x = lambda.re;
        // With basis vector v (v_9 = 1): v_6 = x, v_0 = x², v_1 = x y, v_3 = x z; the six reduced cubic rows
        // are then linear in (y, z, yy, yz, zz) = (v_7, v_8, v_2, v_4, v_5).
        let mut lhs = SMatrix::<f64, 6, 5>::zeros();
        let mut rhs = SVector::<f64, 6>::zeros();
        for (eq, (row, _)) in rows_from_cubic.iter().enumerate() {
            // Σ_l action[row][l] v_l = x v_row.
            let a = |l: usize| action[(*row, l)];
            let mut coeff = [0.0f64; 5];
            let mut constant = a(6) * x + a(9) + a(0) * x * x;
            coeff[0] = a(7) + a(1) * x; // y
            coeff[1] = a(8) + a(3) * x; // z
            coeff[2] = a(2); // yy
            coeff[3] = a(4); // yz
            coeff[4] = a(5); // zz
            // Move x v_row to the left-hand side.
            match row {
                0 => constant -= x * x * x,
                1 => coeff[0] -= x * x,
                2 => coeff[2] -= x,
                3 => coeff[1] -= x * x,
                4 => coeff[3] -= x,
                5 => coeff[4] -= x,
                _ => unreachable!(),
            }
            for (k, c) in coeff.iter().enumerate() {
                lhs[(eq, k)] = *c;
            }
            rhs[eq] = -constant;
        }
        // Least squares by QR (cheaper than an SVD per root, and accurate).
        let qr = lhs.qr();
        let Some(sol) = qr.r().solve_upper_triangular(&(qr.q().transpose() * rhs)) else {
            continue;
        };
        let (y, z) = (sol[0], sol[1]);
        let mut em = Matrix3::zeros();
        for r in 0..3 {
            for c in 0..3 {
                let k = 3 * r + c;
                em[(r, c)] = x * basis[0][k] + y * basis[1][k] + z * basis[2][k] + basis[3][k];
            }
        }
        let norm = em.norm();
        if norm.is_finite() && norm > 0.0 {
            solutions.push(em / norm);
        }
    }
    solutions
}

/// The unit-norm 3×3 matrix `M` minimising `Σ (bᵀ M a)²` over the correspondences `(a, b)` (homogeneous
/// with a third coordinate of 1): the smallest eigenvector of the 9×9 normal matrix, accumulated instead of
/// the n×9 design matrix so thousands of points stay cheap. No rank or singular-value constraint.
pub fn epipolar_least_squares(
    correspondences: impl Iterator<Item = (Vector2<f64>, Vector2<f64>)>,
) -> Option<Matrix3<f64>> {
    let mut ata = SMatrix::<f64, 9, 9>::zeros();
    for (pa, pb) in correspondences {
        let row = SVector::<f64, 9>::from([
            pb.x * pa.x,
            pb.x * pa.y,
            pb.x,
            pb.y * pa.x,
            pb.y * pa.y,
            pb.y,
            pa.x,
            pa.y,
            1.0,
        ]);
        ata += row * row.transpose();
    }
    let eig = ata.symmetric_eigen();
    let (min_index, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|x, y| x.1.total_cmp(y.1))?;
    let v = eig.eigenvectors.column(min_index);
    Some(Matrix3::new(v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8]))
}

/// Least-squares essential matrix from eight or more correspondences (normalised coordinates), projected onto
/// the essential manifold (two equal singular values, one zero). `None` when underdetermined or degenerate.
pub fn eight_point(a: &[Vector2<f64>], b: &[Vector2<f64>]) -> Option<Matrix3<f64>> {
    if a.len() < 8 || a.len() != b.len() {
        return None;
    }
    let e = epipolar_least_squares(a.iter().copied().zip(b.iter().copied()))?;
    let svd = e.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let s = (svd.singular_values[0] + svd.singular_values[1]) / 2.0;
    if !(s.is_finite() && s > 0.0) {
        return None;
    }
    let projected = u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, 0.0)) * vt;
    Some(projected / projected.norm())
}

/// The four (R, t) of an essential matrix: `R ∈ {U W Vᵀ, U Wᵀ Vᵀ}`, `t = ±u₃` (unit length).
pub fn decompose_essential(essential: &Matrix3<f64>) -> Option<[(Matrix3<f64>, Vector3<f64>); 4]> {
    let svd = essential.svd(true, true);
    let (mut u, mut vt) = (svd.u?, svd.v_t?);
    if u.determinant() < 0.0 {
        u = -u;
    }
    if vt.determinant() < 0.0 {
        vt = -vt;
    }
    let w = Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
    let r1 = u * w * vt;
    let r2 = u * w.transpose() * vt;
    let t: Vector3<f64> = u.column(2).into_owned().normalize();
    Some([(r1, t), (r1, -t), (r2, t), (r2, -t)])
}

/// Two-view triangulation by the midpoint of the rays: depths `(λ_a, λ_b)` with `X_a = λ_a a` and
/// `X_b = λ_b b = R X_a + t` closest in the least-squares sense, and the angle between the rays in radians.
/// `None` when the rays are parallel (no parallax).
pub fn triangulate_depths(
    rotation: &Matrix3<f64>,
    translation: &Vector3<f64>,
    a: &Vector2<f64>,
    b: &Vector2<f64>,
) -> Option<(f64, f64, f64)> {
    // In frame b: λ_a (R a) + t = λ_b b  ⇒  [R a, -b] [λ_a; λ_b] = -t.
    let ra = rotation * Vector3::new(a.x, a.y, 1.0);
    let hb = Vector3::new(b.x, b.y, 1.0);
    let (aa, ab, bb) = (ra.dot(&ra), -ra.dot(&hb), hb.dot(&hb));
    let (ta, tb) = (-ra.dot(translation), hb.dot(translation));
    let det = aa * bb - ab * ab;
    if det <= 1e-14 * aa * bb {
        return None;
    }
    let lambda_a = (ta * bb - ab * tb) / det;
    let lambda_b = (aa * tb - ab * ta) / det;
    let cos = (ra.dot(&hb) / (aa * bb).sqrt()).clamp(-1.0, 1.0);
    Some((lambda_a, lambda_b, cos.acos()))
}

/// Whether a correspondence triangulates in front of both cameras, with a depth under `max_depth` times the
/// baseline (points at near-infinite depth carry no information about `t` and flip sign easily).
pub fn in_front(
    rotation: &Matrix3<f64>,
    translation: &Vector3<f64>,
    a: &Vector2<f64>,
    b: &Vector2<f64>,
) -> bool {
    const MAX_DEPTH_OVER_BASELINE: f64 = 1000.0;
    let baseline = translation.norm();
    match triangulate_depths(rotation, translation, a, b) {
        Some((da, db, _)) => {
            da > 0.0
                && db > 0.0
                && da < MAX_DEPTH_OVER_BASELINE * baseline
                && db < MAX_DEPTH_OVER_BASELINE * baseline
        }
        None => false,
    }
}

/// Chooses among the four decompositions of `essential` the one with most correspondences in front of both
/// cameras (cheirality). Returns `(R, t, mask)` with `mask[k]` for `indices[k]`.
pub fn pose_from_essential(
    essential: &Matrix3<f64>,
    a: &[Vector2<f64>],
    b: &[Vector2<f64>],
    indices: &[usize],
) -> Option<(Matrix3<f64>, Vector3<f64>, Vec<bool>)> {
    let candidates = decompose_essential(essential)?;
    type Scored = (usize, Matrix3<f64>, Vector3<f64>, Vec<bool>);
    let mut best: Option<Scored> = None;
    for (r, t) in candidates {
        let mask: Vec<bool> = indices.iter().map(|&i| in_front(&r, &t, &a[i], &b[i])).collect();
        let count = mask.iter().filter(|&&m| m).count();
        if best.as_ref().is_none_or(|(c, ..)| count > *c) {
            best = Some((count, r, t, mask));
        }
    }
    best.map(|(_, r, t, mask)| (r, t, mask))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    /// Deterministic scene: points in front of camera a, a known pose, their normalised projections.
    type Scene = (
        Matrix3<f64>,
        Vector3<f64>,
        Vec<Vector3<f64>>,
        Vec<Vector2<f64>>,
        Vec<Vector2<f64>>,
    );

    pub(crate) fn synthetic_pair(n: usize, seed: u64) -> Scene {
        let mut s = seed;
        let mut next = move || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64) / ((1u64 << 53) as f64)
        };
        let rotation = *Rotation3::from_euler_angles(0.1 + 0.2 * next(), -0.3 * next(), 0.15).matrix();
        let translation = Vector3::new(1.0 + next(), 0.2 * next() - 0.1, 0.3 * next()).normalize();
        let mut points = Vec::new();
        let (mut pa, mut pb) = (Vec::new(), Vec::new());
        while points.len() < n {
            let p = Vector3::new(next() * 4.0 - 2.0, next() * 4.0 - 2.0, 3.0 + next() * 5.0);
            let q = rotation * p + translation;
            if q.z <= 0.5 {
                continue;
            }
            pa.push(Vector2::new(p.x / p.z, p.y / p.z));
            pb.push(Vector2::new(q.x / q.z, q.y / q.z));
            points.push(p);
        }
        (rotation, translation, points, pa, pb)
    }

    fn rotation_error_deg(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
        let c = ((a.transpose() * b).trace() - 1.0) / 2.0;
        c.clamp(-1.0, 1.0).acos().to_degrees()
    }

    #[test]
    fn five_point_recovers_the_true_essential_matrix() {
        for seed in 0..20u64 {
            let (r, t, _, pa, pb) = synthetic_pair(5, seed);
            let truth = essential_from_pose(&r, &t);
            let truth = truth / truth.norm();
            let solutions = five_point(&pa, &pb);
            assert!(!solutions.is_empty(), "seed {seed}: no solution");
            assert!(solutions.len() <= 10);
            // Every solution satisfies the five constraints and is an essential matrix.
            for e in &solutions {
                for k in 0..5 {
                    let res =
                        Vector3::new(pb[k].x, pb[k].y, 1.0).dot(&(e * Vector3::new(pa[k].x, pa[k].y, 1.0)));
                    assert!(res.abs() < 1e-8, "seed {seed}: epipolar residual {res}");
                }
                assert!(e.determinant().abs() < 1e-8);
                let constraint = 2.0 * e * e.transpose() * e - (e * e.transpose()).trace() * e;
                assert!(
                    constraint.norm() < 1e-7,
                    "seed {seed}: trace constraint {}",
                    constraint.norm()
                );
            }
            let best = solutions
                .iter()
                .map(|e| (e - truth).norm().min((e + truth).norm()))
                .fold(f64::MAX, f64::min);
            assert!(best < 1e-6, "seed {seed}: closest solution off by {best}");
        }
    }

    #[test]
    fn eight_point_recovers_pose_and_cheirality_picks_the_true_decomposition() {
        let (r, t, _, pa, pb) = synthetic_pair(50, 7);
        let e = eight_point(&pa, &pb).expect("eight-point");
        let indices: Vec<usize> = (0..pa.len()).collect();
        let (re, te, mask) = pose_from_essential(&e, &pa, &pb, &indices).expect("pose");
        assert!(mask.iter().all(|&m| m), "all points must be in front");
        assert!(rotation_error_deg(&re, &r) < 1e-6);
        assert!((te - t).norm() < 1e-6, "translation {te} vs {t}");
        // The other three decompositions put points behind a camera.
        let all = decompose_essential(&e).unwrap();
        let in_front_counts: Vec<usize> = all
            .iter()
            .map(|(r, t)| (0..pa.len()).filter(|&i| in_front(r, t, &pa[i], &pb[i])).count())
            .collect();
        assert_eq!(
            in_front_counts.iter().filter(|&&c| c == pa.len()).count(),
            1,
            "{in_front_counts:?}"
        );
    }

    #[test]
    fn triangulated_depths_match_the_scene() {
        let (r, t, points, pa, pb) = synthetic_pair(20, 3);
        for i in 0..points.len() {
            let (da, db, angle) = triangulate_depths(&r, &t, &pa[i], &pb[i]).unwrap();
            assert!((da - points[i].z).abs() < 1e-9);
            assert!((db - (r * points[i] + t).z).abs() < 1e-9);
            assert!(angle > 0.0);
        }
        // No baseline: parallel rays give no depth.
        assert!(triangulate_depths(&Matrix3::identity(), &Vector3::zeros(), &pa[0], &pa[0]).is_none());
    }

    #[test]
    fn sampson_error_is_zero_on_exact_and_positive_off_the_epipolar_line() {
        let (r, t, _, pa, pb) = synthetic_pair(10, 11);
        let k = [500.0, 510.0, 320.0, 240.0];
        let e = essential_from_pose(&r, &t);
        let f = fundamental_from_essential(&e, k, k);
        let to_px = |p: &Vector2<f64>| Vector2::new(p.x * k[0] + k[2], p.y * k[1] + k[3]);
        for i in 0..pa.len() {
            assert!(sampson_error_sq(&f, &to_px(&pa[i]), &to_px(&pb[i])) < 1e-16);
            // Moving b by 3 px perpendicular to its epipolar line gives a Sampson distance of about 3 px
            // (the Sampson error also spreads part of the offset onto a, so it is at most 3 px).
            let line = f * Vector3::new(to_px(&pa[i]).x, to_px(&pa[i]).y, 1.0);
            let normal = Vector2::new(line.x, line.y).normalize();
            let moved = to_px(&pb[i]) + 3.0 * normal;
            let d = sampson_error_sq(&f, &to_px(&pa[i]), &moved).sqrt();
            assert!(d > 1.5 && d <= 3.0 + 1e-9, "sampson {d}");
        }
    }

    #[test]
    fn degenerate_samples_give_no_solution_and_no_panic() {
        let p = vec![Vector2::new(0.1, 0.2); 5];
        assert!(five_point(&p, &p).is_empty());
        assert!(eight_point(&p[..4], &p[..4]).is_none());
    }
}
