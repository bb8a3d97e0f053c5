//! Umeyama's closed-form similarity (or rigid) alignment of two point sets (Umeyama 1991): the
//! `s, R, t` minimising `Σ |dst_i − (s·R·src_i + t)|²`, with the reflection fix so `R` is a rotation.

use nalgebra::{Matrix3, Vector3};

/// A similarity transform `x ↦ scale · rotation · x + translation`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Similarity3 {
    pub scale: f64,
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
}

impl Similarity3 {
    pub fn identity() -> Similarity3 {
        Similarity3 {
            scale: 1.0,
            rotation: Matrix3::identity(),
            translation: Vector3::zeros(),
        }
    }

    /// Applies the transform to a point.
    pub fn transform_point(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.scale * (self.rotation * p) + self.translation
    }
}

/// The similarity (`with_scale`) or rigid transform taking `src` onto `dst` in the least-squares sense.
/// `None` when the sets differ in length, have fewer than three points, or are degenerate (all points
/// coincide, or are collinear so the rotation is not determined).
pub fn umeyama(src: &[Vector3<f64>], dst: &[Vector3<f64>], with_scale: bool) -> Option<Similarity3> {
    if src.len() != dst.len() || src.len() < 3 {
        return None;
    }
    let n = src.len() as f64;
    let mean_src = src.iter().sum::<Vector3<f64>>() / n;
    let mean_dst = dst.iter().sum::<Vector3<f64>>() / n;
    let mut covariance = Matrix3::zeros();
    let mut var_src = 0.0;
    for (a, b) in src.iter().zip(dst) {
        let da = a - mean_src;
        let db = b - mean_dst;
        covariance += db * da.transpose();
        var_src += da.norm_squared();
    }
    covariance /= n;
    var_src /= n;
    if var_src.is_nan() || var_src <= 1e-300 {
        return None;
    }
    let svd = covariance.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut singular = svd.singular_values;
    // Sort descending so the reflection fix flips the smallest singular direction.
    let mut order = [0usize, 1, 2];
    order.sort_by(|&i, &j| singular[j].total_cmp(&singular[i]));
    let u = Matrix3::from_columns(&[u.column(order[0]), u.column(order[1]), u.column(order[2])]);
    let v_t = Matrix3::from_rows(&[v_t.row(order[0]), v_t.row(order[1]), v_t.row(order[2])]);
    singular = Vector3::new(singular[order[0]], singular[order[1]], singular[order[2]]);
    // Rank < 2 leaves the rotation undetermined.
    if singular[1] <= 1e-12 * singular[0].max(1e-300) {
        return None;
    }
    let mut sign = Vector3::new(1.0, 1.0, 1.0);
    if (u.determinant() * v_t.determinant()) < 0.0 {
        sign[2] = -1.0;
    }
    let rotation = u * Matrix3::from_diagonal(&sign) * v_t;
    let scale = if with_scale {
        singular.dot(&sign) / var_src
    } else {
        1.0
    };
    if !scale.is_finite() || scale <= 0.0 {
        return None;
    }
    let translation = mean_dst - scale * rotation * mean_src;
    Some(Similarity3 {
        scale,
        rotation,
        translation,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Unit};
    use rand::{RngExt, SeedableRng};

    fn random_points(rng: &mut impl RngExt, n: usize) -> Vec<Vector3<f64>> {
        (0..n)
            .map(|_| {
                Vector3::new(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                )
            })
            .collect()
    }

    #[test]
    fn recovers_a_similarity_exactly_and_under_noise() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let axis = Unit::new_normalize(Vector3::new(0.3, -1.0, 0.5));
        let truth = Similarity3 {
            scale: 2.5,
            rotation: *Rotation3::from_axis_angle(&axis, 2.0).matrix(),
            translation: Vector3::new(1.0, -3.0, 0.25),
        };
        let src = random_points(&mut rng, 50);
        let dst: Vec<_> = src.iter().map(|p| truth.transform_point(p)).collect();
        let est = umeyama(&src, &dst, true).unwrap();
        assert!((est.scale - 2.5).abs() < 1e-10);
        assert!((est.rotation - truth.rotation).norm() < 1e-10);
        assert!((est.translation - truth.translation).norm() < 1e-10);
        assert!((est.rotation.determinant() - 1.0).abs() < 1e-12);

        let noisy: Vec<_> = dst
            .iter()
            .map(|p| p + Vector3::new(rng.random_range(-0.01..0.01), rng.random_range(-0.01..0.01), 0.0))
            .collect();
        let est = umeyama(&src, &noisy, true).unwrap();
        assert!((est.scale - 2.5).abs() < 0.01);
        assert!((est.rotation - truth.rotation).norm() < 0.01);

        // Without scale the rotation is still right and the scale is reported as 1.
        let rigid_dst: Vec<_> = src
            .iter()
            .map(|p| truth.rotation * p + truth.translation)
            .collect();
        let est = umeyama(&src, &rigid_dst, false).unwrap();
        assert_eq!(est.scale, 1.0);
        assert!((est.rotation - truth.rotation).norm() < 1e-10);
    }

    #[test]
    fn reflections_are_not_returned_and_degenerate_sets_are_refused() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let src = random_points(&mut rng, 20);
        let mirrored: Vec<_> = src.iter().map(|p| Vector3::new(-p.x, p.y, p.z)).collect();
        let est = umeyama(&src, &mirrored, true).unwrap();
        assert!((est.rotation.determinant() - 1.0).abs() < 1e-10);
        assert!(umeyama(&src[..2], &mirrored[..2], true).is_none());
        assert!(umeyama(&src, &mirrored[..5], true).is_none());
        let same = vec![Vector3::new(1.0, 2.0, 3.0); 5];
        assert!(umeyama(&same, &same, true).is_none());
        let line: Vec<_> = (0..5).map(|i| Vector3::new(i as f64, 0.0, 0.0)).collect();
        assert!(umeyama(&line, &line, true).is_none());
    }
}
