//! Weighted Procrustes exactly as the reference's `paired_svd` (spec 5), in f64.

use crate::geom::Pose;
use nalgebra::{DMatrix, Matrix3, Vector3};

/// The rigid transform taking `p` onto `q` (view 0 -> view 1) under weights `w`:
/// ŵ = w / (Σw + 1e-5); x̄ = Σ ŵ p, ȳ = Σ ŵ q (so slightly shrunk, as in the reference); both
/// centred sets are scaled by ŵ, so H = Σ ŵ² (p − x̄)(q − ȳ)ᵀ; H = U S Vᵀ; R = V Uᵀ, or
/// V diag(1, 1, −1) Uᵀ when that has det < 0; t = ȳ − R x̄. Degenerate or non-finite input
/// (no spread, zero weights, NaN) gives a finite pose: the identity when nothing else is.
pub fn weighted_procrustes(p: &[[f64; 3]], q: &[[f64; 3]], w: &[f64]) -> Pose {
    assert!(p.len() == q.len() && p.len() == w.len(), "{} / {} / {} points / weights", p.len(), q.len(), w.len());
    let denom = w.iter().sum::<f64>() + 1e-5;
    let w: Vec<f64> = w.iter().map(|x| x / denom).collect();
    let centroid = |x: &[[f64; 3]]| x.iter().zip(&w).fold(Vector3::zeros(), |c, (x, &w)| c + Vector3::from(*x) * w);
    let (xm, ym) = (centroid(p), centroid(q));
    let h = p.iter().zip(q).zip(&w).fold(Matrix3::zeros(), |h, ((x, y), &w)| {
        h + ((Vector3::from(*x) - xm) * w) * ((Vector3::from(*y) - ym) * w).transpose()
    });
    let Some(r) = rotation(&h) else { return Pose::identity() };
    let rt = crate::geom::rigid(&r, &(ym - r * xm));
    if rt.iter().all(|v| v.is_finite()) {
        rt
    } else {
        Pose::identity()
    }
}

/// R from the cross-covariance, with the reflection fix.
fn rotation(h: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    signed_svd(h).map(|(u, _, v)| v * u.transpose())
}

/// H = U S Vᵀ with the reflection fix folded in: when V Uᵀ has det < 0, V's last column and the
/// last singular value are negated (H = U S Vᵀ still holds), so that R = V Uᵀ either way; the
/// signed S is what the rotation's derivative needs. nalgebra's fixed-size 3x3 SVD goes
/// through an eigendecomposition of HᵀH (it squares the condition number), so this uses the
/// general bidiagonal SVD, which also sorts the singular values descending like torch.svd.
pub(crate) fn signed_svd(h: &Matrix3<f64>) -> Option<(Matrix3<f64>, Vector3<f64>, Matrix3<f64>)> {
    if !h.iter().all(|v| v.is_finite()) {
        return None;
    }
    let svd = DMatrix::from_column_slice(3, 3, h.as_slice()).try_svd(true, true, f64::EPSILON, 10_000)?;
    let u = Matrix3::from_column_slice(svd.u?.as_slice());
    let mut v = Matrix3::from_column_slice(svd.v_t?.transpose().as_slice());
    let mut s = Vector3::from_column_slice(svd.singular_values.as_slice());
    if (v * u.transpose()).determinant() < 0.0 {
        v.column_mut(2).neg_mut();
        s.z = -s.z;
    }
    Some((u, s, v))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::rng::Rng;
    use nalgebra::{Rotation3, Unit};

    /// A random rigid transform (rotation up to π, translation up to 1 m per axis).
    pub(crate) fn random_pose(rng: &mut Rng) -> Pose {
        let axis = Unit::new_normalize(Vector3::new(rng.normal(), rng.normal(), rng.normal()));
        let r = Rotation3::from_axis_angle(&axis, rng.range(0.0, std::f64::consts::PI));
        // Translation drawn after the rotation, x then y then z.
        let (x, y, z) = (rng.range(-1.0, 1.0), rng.range(-1.0, 1.0), rng.range(-1.0, 1.0));
        crate::geom::rigid(r.matrix(), &Vector3::new(x, y, z))
    }

    pub(crate) fn apply(rt: &Pose, x: &[f64; 3]) -> [f64; 3] {
        let y = rt.fixed_view::<3, 3>(0, 0) * Vector3::from(*x) + rt.fixed_view::<3, 1>(0, 3);
        [y.x, y.y, y.z]
    }

    #[test]
    fn exact_on_noiseless_weighted_matches() {
        let mut rng = Rng::new(21);
        for _ in 0..20 {
            let gt = random_pose(&mut rng);
            let p: Vec<[f64; 3]> =
                (0..30).map(|_| [rng.range(-2.0, 2.0), rng.range(-1.0, 1.0), rng.range(0.5, 4.0)]).collect();
            let q: Vec<[f64; 3]> = p.iter().map(|x| apply(&gt, x)).collect();
            let w: Vec<f64> = (0..30).map(|_| rng.range(0.01, 1.0)).collect();
            let rt = weighted_procrustes(&p, &q, &w);
            // Exact but for the reference's 1e-5 in the weight normaliser (shrunk centroids).
            let err = (rt - gt).abs().max();
            assert!(err < 1e-5, "max error {err}");
        }
    }

    #[test]
    fn reflection_is_fixed_to_the_nearest_rotation() {
        // The corners of a flat box mirrored in z, its direction of least spread: V Uᵀ is the
        // mirror, and the nearest proper rotation is the identity.
        let p: Vec<[f64; 3]> =
            (0..8).map(|c| [[-2.0, 2.0][c & 1], [-1.0, 1.0][c >> 1 & 1], [-0.1, 0.1][c >> 2]]).collect();
        let q: Vec<[f64; 3]> = p.iter().map(|x| [x[0], x[1], -x[2]]).collect();
        let rt = weighted_procrustes(&p, &q, &[1.0; 8]);
        let r = rt.fixed_view::<3, 3>(0, 0);
        assert!((r.determinant() - 1.0).abs() < 1e-9);
        assert!((r - Matrix3::identity()).abs().max() < 1e-9, "{r}");
    }

    #[test]
    fn degenerate_input_gives_a_finite_pose() {
        let one = [[1.0, 2.0, 3.0]];
        let line: Vec<[f64; 3]> = (0..5).map(|i| [i as f64, 0.0, 0.0]).collect();
        type Case<'a> = (&'a [[f64; 3]], &'a [[f64; 3]], &'a [f64]);
        let cases: [Case; 5] = [
            (&[], &[], &[]),
            (&one, &one, &[1.0]),
            (&line, &line, &[0.0; 5]),
            (&line, &line, &[1.0; 5]),
            (&[[f64::NAN, 0.0, 0.0]], &one, &[1.0]),
        ];
        for (p, q, w) in cases {
            let rt = weighted_procrustes(p, q, w);
            assert!(rt.iter().all(|v| v.is_finite()), "{rt}");
            assert!((rt.fixed_view::<3, 3>(0, 0).determinant() - 1.0).abs() < 1e-9);
        }
    }
}
