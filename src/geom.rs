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
/// given both camera-to-world poses: `inv(P_b) * P_a` (reference spec 1.3).
pub fn relative_pose(p_a: &Pose, p_b: &Pose) -> Pose {
    rigid_inverse(p_b) * p_a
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
mod tests {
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

    #[test]
    fn row_major_layout() {
        let p = pose(Vector3::z(), std::f64::consts::FRAC_PI_2, Vector3::new(1.0, 2.0, 3.0));
        let v = pose_3x4_row_major(&p);
        assert!((v[1] + 1.0).abs() < 1e-12); // R[0][1] = -sin 90
        assert_eq!([v[3], v[7], v[11]], [1.0, 2.0, 3.0]);
    }
}
