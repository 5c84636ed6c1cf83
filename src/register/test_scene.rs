//! A synthetic room corner with boxes, ray cast into two 128x128 depth views, for the
//! baseline tests: realistic partial overlap and resampling, unlike a transformed copy.

use nalgebra::{Rotation3, Vector3};

use crate::geom::{rigid_inverse, Pose};
use crate::rng::Rng;

pub use crate::geom::axis_angle_pose as pose;

/// Rotation (degrees) and translation (cm) errors of `rt` against `gt`.
pub fn errors(rt: &Pose, gt: &Pose) -> (f64, f64) {
    let r = rt.fixed_view::<3, 3>(0, 0).transpose() * gt.fixed_view::<3, 3>(0, 0);
    let cos = ((r.trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
    (cos.acos().to_degrees(), 100.0 * (rt.fixed_view::<3, 1>(0, 3) - gt.fixed_view::<3, 1>(0, 3)).norm())
}

/// An oriented box: centre, half extents, yaw about the vertical (y) axis.
struct Cuboid {
    centre: Vector3<f64>,
    half: Vector3<f64>,
    yaw_deg: f64,
}

/// Entry and exit distances of a ray through an axis-aligned box centred at the origin.
fn slab(o: &Vector3<f64>, d: &Vector3<f64>, half: &Vector3<f64>) -> Option<(f64, f64)> {
    let (mut near, mut far) = (f64::NEG_INFINITY, f64::INFINITY);
    for a in 0..3 {
        let (t0, t1) = ((-half[a] - o[a]) / d[a], (half[a] - o[a]) / d[a]);
        near = near.max(t0.min(t1));
        far = far.min(t0.max(t1));
    }
    (near <= far).then_some((near, far))
}

/// Distance along the ray to the first surface: the room's walls (seen from inside) or a box.
fn cast(o: &Vector3<f64>, d: &Vector3<f64>) -> Option<f64> {
    // Camera frame convention: x right, y down (floor at y = 1.2), z forward.
    let room_centre = Vector3::new(0.0, -0.15, 1.25);
    let room_half = Vector3::new(2.0, 1.35, 2.25);
    let boxes = [
        Cuboid { centre: Vector3::new(0.5, 0.9, 2.0), half: Vector3::new(0.3, 0.3, 0.3), yaw_deg: 30.0 },
        Cuboid { centre: Vector3::new(-1.0, 0.95, 2.8), half: Vector3::new(0.5, 0.25, 0.4), yaw_deg: -15.0 },
        Cuboid { centre: Vector3::new(1.3, 0.5, 3.0), half: Vector3::new(0.4, 0.7, 0.3), yaw_deg: 10.0 },
        Cuboid { centre: Vector3::new(-0.3, -0.6, 3.4), half: Vector3::new(0.6, 0.4, 0.1), yaw_deg: 0.0 },
    ];
    let mut best = slab(&(o - room_centre), d, &room_half)?.1;
    for b in &boxes {
        let r = Rotation3::from_axis_angle(&Vector3::y_axis(), b.yaw_deg.to_radians()).inverse();
        if let Some((near, _)) = slab(&(r * (o - b.centre)), &(r * d), &b.half) {
            if near > 0.0 && near < best {
                best = near;
            }
        }
    }
    Some(best)
}

/// The points (holes none) of a 128x128 view from a camera whose camera-to-world pose is
/// `cam_to_world` (world = camera 0), one ray through a random spot of each pixel, with
/// isotropic Gaussian noise of `noise` m.
pub fn render(cam_to_world: &Pose, noise: f64, seed: u64) -> Vec<[f32; 3]> {
    let (f, c) = (115.0, 64.0);
    let mut rng = Rng::new(seed);
    let r = cam_to_world.fixed_view::<3, 3>(0, 0);
    let o = cam_to_world.fixed_view::<3, 1>(0, 3).into_owned();
    let mut out = Vec::with_capacity(128 * 128);
    for i in 0..128 {
        for j in 0..128 {
            let ray_cam = Vector3::new((j as f64 + rng.uniform() - c) / f, (i as f64 + rng.uniform() - c) / f, 1.0);
            let Some(t) = cast(&o, &(r * ray_cam)) else { continue };
            let p = ray_cam * t + Vector3::new(rng.normal(), rng.normal(), rng.normal()) * noise;
            out.push([p.x as f32, p.y as f32, p.z as f32]);
        }
    }
    out
}

/// Views 0 and 1 of the room for a view0->view1 transform `gt`, 2 mm noise.
pub fn pair(gt: &Pose, seed: u64) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    (render(&Pose::identity(), 0.002, seed), render(&rigid_inverse(gt), 0.002, seed + 1))
}

/// Two independent samplings of view 0, the second moved by `gt`: full overlap, so only the
/// registration (not partial overlap) decides the result.
pub fn resampled_pair(gt: &Pose, seed: u64) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let dst = super::cloud::transform_points(gt, &render(&Pose::identity(), 0.002, seed + 1));
    (render(&Pose::identity(), 0.002, seed), dst)
}
