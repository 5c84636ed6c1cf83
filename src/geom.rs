//! Camera geometry shared by every stage: pinhole intrinsics and rigid poses.

use nalgebra::{Matrix3, Matrix4, Vector3};

/// Pinhole intrinsics in pixels (x right, y down, pixel centres at +0.5).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    /// Finite, with positive focal lengths: what every reader of intrinsics requires.
    pub fn is_valid(&self) -> bool {
        [self.fx, self.fy, self.cx, self.cy].iter().all(|x| x.is_finite()) && self.fx > 0.0 && self.fy > 0.0
    }

    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// The same camera seen in an image scaled by `s` (both axes).
    pub fn scaled(&self, s: f64) -> Self {
        Intrinsics { fx: self.fx * s, fy: self.fy * s, cx: self.cx * s, cy: self.cy * s }
    }
}

/// `x.floor() as i64` (saturating, NaN to 0) without the libm call that baseline x86-64
/// (no SSE4.1) compiles `floor` to: the grids and texturing call it per point or pixel.
#[inline]
pub fn ifloor(x: f64) -> i64 {
    let i = x as i64;
    i.saturating_sub(((i as f64) > x) as i64)
}

/// A rigid 4x4 camera-to-world transform, f64.
pub type Pose = Matrix4<f64>;

/// The rigid transform x -> R x + t.
pub fn rigid(r: &Matrix3<f64>, t: &Vector3<f64>) -> Pose {
    let mut p = Pose::identity();
    p.fixed_view_mut::<3, 3>(0, 0).copy_from(r);
    p.fixed_view_mut::<3, 1>(0, 3).copy_from(t);
    p
}

/// A rotation of `deg` degrees about `axis` (any length), then translation `t`.
pub fn axis_angle_pose(axis: Vector3<f64>, deg: f64, t: Vector3<f64>) -> Pose {
    let r = nalgebra::Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(axis), deg.to_radians());
    rigid(r.matrix(), &t)
}

/// Relative transform mapping camera-`a` coordinates into camera-`b` coordinates,
/// given both camera-to-world poses: `inv(P_b) * P_a` (reference spec 1.3), with a general
/// inverse as the reference's: real pose files are not exactly rigid (7-Scenes: |RᵀR − I|
/// about 1.5e-4), and a transposed rotation would multiply their scale errors instead of
/// cancelling them.
pub fn relative_pose(p_a: &Pose, p_b: &Pose) -> Pose {
    p_b.try_inverse().unwrap_or_else(|| rigid_inverse(p_b)) * p_a
}

/// The rotation nearest to `m` in the Frobenius norm (U Vᵀ of its SVD, a reflection undone).
pub fn nearest_rotation(m: &Matrix3<f64>) -> Matrix3<f64> {
    let svd = m.svd(true, true);
    let (u, v_t) = (svd.u.expect("computed"), svd.v_t.expect("computed"));
    let d = (u * v_t).determinant().signum();
    u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * v_t
}

/// The angle of rotation `r`, radians: atan2(sin, cos) from its skew part and trace, which
/// stays accurate near 0 and near π where arccos of the trace loses half the digits.
pub fn rotation_angle(r: &Matrix3<f64>) -> f64 {
    let sin = 0.5 * Vector3::new(r[(2, 1)] - r[(1, 2)], r[(0, 2)] - r[(2, 0)], r[(1, 0)] - r[(0, 1)]).norm();
    let cos = 0.5 * (r.trace() - 1.0);
    sin.atan2(cos)
}

/// Inverse of a rigid transform without a general matrix inverse.
pub fn rigid_inverse(p: &Pose) -> Pose {
    let r = p.fixed_view::<3, 3>(0, 0).transpose();
    let t = -(r * p.fixed_view::<3, 1>(0, 3));
    rigid(&r, &t)
}

/// The 12 numbers of the upper 3x4 block, row-major (R|t).
pub fn pose_3x4_row_major(p: &Pose) -> [f64; 12] {
    let mut out = [0.0; 12];
    for r in 0..3 {
        for c in 0..4 {
            out[r * 4 + c] = p[(r, c)];
        }
    }
    out
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn ifloor_is_floor_then_a_saturating_cast() {
        let xs = [0.0, -0.0, 0.5, -0.5, -1.0, 2.999_999, -2.000_001, 1e300, -1e300, f64::INFINITY, f64::NAN, -9.3e18];
        for x in xs {
            assert_eq!(ifloor(x), x.floor() as i64, "{x}");
        }
        for x in [0.3f32, -0.3, 7.0, -7.0, 1e-30, -1e-30] {
            assert_eq!(ifloor(x as f64), x.floor() as i64, "{x}");
        }
    }

    /// Axis-angle in radians, as these cases were written.
    fn pose(axis: Vector3<f64>, angle: f64, t: Vector3<f64>) -> Pose {
        axis_angle_pose(axis, angle.to_degrees(), t)
    }

    #[test]
    fn relative_pose_maps_camera_a_points_to_camera_b() {
        let pa = pose(Vector3::new(0.2, 1.0, 0.1), 0.3, Vector3::new(1.0, 0.5, -0.2));
        let pb = pose(Vector3::new(-0.4, 0.3, 1.0), -0.7, Vector3::new(-0.3, 2.0, 0.4));
        let x_a = nalgebra::Vector4::new(0.3, -0.2, 2.5, 1.0);
        let world = pa * x_a;
        let x_b_expected = pb.try_inverse().unwrap() * world;
        let x_b = relative_pose(&pa, &pb) * x_a;
        assert!((x_b - x_b_expected).norm() < 1e-12);
        assert!((rigid_inverse(&pa) * pa - Pose::identity()).norm() < 1e-12);
    }

    /// A pose whose rotation is scaled by 1 + `e` (as real pose files drift from rigid).
    pub(crate) fn scaled(p: &Pose, e: f64) -> Pose {
        let mut q = *p;
        q.fixed_view_mut::<3, 3>(0, 0).scale_mut(1.0 + e);
        q
    }

    #[test]
    fn relative_pose_cancels_a_common_scale_error() {
        let pa = pose(Vector3::new(0.2, 1.0, 0.1), 0.3, Vector3::new(1.0, 0.5, -0.2));
        let pb = pose(Vector3::new(-0.4, 0.3, 1.0), -0.7, Vector3::new(-0.3, 2.0, 0.4));
        let exact = relative_pose(&pa, &pb);
        let rel = relative_pose(&scaled(&pa, 1.2e-4), &scaled(&pb, 1.2e-4));
        // The general inverse cancels the scale in the rotation (a transposed rotation squares
        // it, 2.4e-4); the translation keeps a relative 1/(1 + e), as the reference's.
        let rot = |p: &Pose| p.fixed_view::<3, 3>(0, 0).into_owned();
        assert!((rot(&rel) - rot(&exact)).abs().max() < 1e-12, "{}", (rot(&rel) - rot(&exact)).abs().max());
        let t = |p: &Pose| p.fixed_view::<3, 1>(0, 3).into_owned();
        assert!((t(&rel) * (1.0 + 1.2e-4) - t(&exact)).abs().max() < 1e-12);
        let transposed = rigid_inverse(&scaled(&pb, 1.2e-4)) * scaled(&pa, 1.2e-4);
        assert!((rot(&transposed) - rot(&exact)).abs().max() > 1e-4);
    }

    #[test]
    fn nearest_rotation_and_angle() {
        let r: Matrix3<f64> = pose(Vector3::new(1.0, -2.0, 0.5), 0.4, Vector3::zeros()).fixed_view::<3, 3>(0, 0).into();
        assert!((nearest_rotation(&(r * 1.0002)) - r).abs().max() < 1e-12);
        assert!((rotation_angle(&r) - 0.4).abs() < 1e-14);
        // Near zero: arccos of the trace gives ~1e-8 rad of noise; atan2 keeps 1e-12 rad.
        let tiny: Matrix3<f64> = pose(Vector3::z(), 1e-12, Vector3::zeros()).fixed_view::<3, 3>(0, 0).into();
        assert!((rotation_angle(&tiny) - 1e-12).abs() < 1e-20);
        let pi: Matrix3<f64> =
            pose(Vector3::x(), std::f64::consts::PI, Vector3::zeros()).fixed_view::<3, 3>(0, 0).into();
        assert!((rotation_angle(&pi) - std::f64::consts::PI).abs() < 1e-12);
        // A reflection is undone, not kept.
        let m = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0)) * r;
        assert!((nearest_rotation(&m).determinant() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn row_major_layout() {
        let p = pose(Vector3::z(), std::f64::consts::FRAC_PI_2, Vector3::new(1.0, 2.0, 3.0));
        let v = pose_3x4_row_major(&p);
        assert!((v[1] + 1.0).abs() < 1e-12); // R[0][1] = -sin 90
        assert_eq!([v[3], v[7], v[11]], [1.0, 2.0, 3.0]);
    }
}
