//! Analytic ray casting of a `Scene` through a pinhole camera.
//!
//! Rays are cast with the un-normalised camera direction ((u+0.5-cx)/fx, (v+0.5-cy)/fy, 1)
//! rotated into the world, so the ray parameter at a hit *is* the camera-frame depth z,
//! the quantity depth sensors report, with no division afterwards.

use nalgebra::Vector3;
use rayon::prelude::*;

use super::scene::{Scene, Shape};
use super::texture::Material;
use crate::geom::{Intrinsics, Pose};
use crate::image::DepthMap;

/// Hits closer than this along the ray are ignored (self-intersection guard).
const EPS: f64 = 1e-9;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Ray {
    pub origin: Vector3<f64>,
    /// Need not be unit length; hit parameters are in units of this vector.
    pub dir: Vector3<f64>,
}

impl Ray {
    pub fn at(&self, t: f64) -> Vector3<f64> {
        self.origin + self.dir * t
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    pub t: f64,
    /// Unit outward normal of the surface (into the room for room faces).
    pub normal: Vector3<f64>,
    /// Surface texture coordinates in metres.
    pub uv: [f64; 2],
}

/// Where the ray meets the plane `p[axis] = offset`, ahead of the origin.
pub fn plane(ray: &Ray, axis: usize, offset: f64) -> Option<f64> {
    let t = (offset - ray.origin[axis]) / ray.dir[axis];
    (t > EPS && t.is_finite()).then_some(t)
}

/// Exit point of a ray from inside the room [0, size]: the nearest face plane it heads to.
/// Returns the hit and the face index (walls x=0, x=X, y=0, y=Y, floor, ceiling).
pub fn room(ray: &Ray, size: &Vector3<f64>) -> Option<(Hit, usize)> {
    let mut best: Option<(f64, usize)> = None;
    for axis in 0..3 {
        let positive = ray.dir[axis] > 0.0;
        let offset = if positive { size[axis] } else { 0.0 };
        if let Some(t) = plane(ray, axis, offset) {
            if best.is_none_or(|(bt, _)| t < bt) {
                best = Some((t, 2 * axis + positive as usize));
            }
        }
    }
    let (t, face) = best?;
    let p = ray.at(t);
    let axis = face / 2;
    let mut normal = Vector3::zeros();
    normal[axis] = if face % 2 == 1 { -1.0 } else { 1.0 };
    let uv = match axis {
        0 => [p.y, p.z],
        1 => [p.x, p.z],
        _ => [p.x, p.y],
    };
    Some((Hit { t, normal, uv }, face))
}

/// Slab test in the box's yaw-aligned frame; hits from outside only.
pub fn cuboid(ray: &Ray, centre: &Vector3<f64>, half: &Vector3<f64>, cos_yaw: f64, sin_yaw: f64) -> Option<Hit> {
    let to_local = |v: Vector3<f64>| Vector3::new(cos_yaw * v.x + sin_yaw * v.y, -sin_yaw * v.x + cos_yaw * v.y, v.z);
    let o = to_local(ray.origin - centre);
    let d = to_local(ray.dir);
    let (mut near, mut far, mut axis) = (f64::NEG_INFINITY, f64::INFINITY, 0);
    for a in 0..3 {
        let inv = 1.0 / d[a];
        let (t0, t1) = ((-half[a] - o[a]) * inv, (half[a] - o[a]) * inv);
        let (lo, hi) = if t0 < t1 { (t0, t1) } else { (t1, t0) };
        if lo > near {
            near = lo;
            axis = a;
        }
        far = far.min(hi);
    }
    if near > far || near <= EPS {
        return None;
    }
    let p = o + d * near;
    let mut local_n = Vector3::zeros();
    local_n[axis] = p[axis].signum();
    let normal =
        Vector3::new(cos_yaw * local_n.x - sin_yaw * local_n.y, sin_yaw * local_n.x + cos_yaw * local_n.y, local_n.z);
    // Offsetting by the centre keeps look-alike boxes from sharing a texture phase.
    let uv = match axis {
        0 => [p.y + centre.y, p.z],
        1 => [p.x + centre.x, p.z],
        _ => [p.x + centre.x, p.y + centre.y],
    };
    Some(Hit { t: near, normal, uv })
}

/// Vertical cylinder with caps; hits from outside only.
pub fn cylinder(ray: &Ray, base: &Vector3<f64>, radius: f64, height: f64) -> Option<Hit> {
    let o = ray.origin - base;
    let d = ray.dir;
    let mut best: Option<Hit> = None;
    let a = d.x * d.x + d.y * d.y;
    if a > 0.0 {
        let b = o.x * d.x + o.y * d.y;
        let c = o.x * o.x + o.y * o.y - radius * radius;
        let disc = b * b - a * c;
        if disc >= 0.0 {
            let t = (-b - disc.sqrt()) / a;
            let z = o.z + d.z * t;
            if t > EPS && (0.0..=height).contains(&z) {
                let (x, y) = (o.x + d.x * t, o.y + d.y * t);
                let normal = Vector3::new(x / radius, y / radius, 0.0);
                best = Some(Hit { t, normal, uv: [y.atan2(x) * radius, z] });
            }
        }
    }
    for (cap_z, nz) in [(0.0, -1.0), (height, 1.0)] {
        if let Some(t) = plane(&Ray { origin: o, dir: d }, 2, cap_z) {
            let (x, y) = (o.x + d.x * t, o.y + d.y * t);
            if x * x + y * y <= radius * radius && best.is_none_or(|h| t < h.t) {
                let uv = [x + base.x, y + base.y];
                best = Some(Hit { t, normal: Vector3::new(0.0, 0.0, nz), uv });
            }
        }
    }
    best
}

/// Sphere; the nearer intersection ahead of the origin.
pub fn sphere(ray: &Ray, centre: &Vector3<f64>, radius: f64) -> Option<Hit> {
    let oc = ray.origin - centre;
    let a = ray.dir.norm_squared();
    let b = oc.dot(&ray.dir);
    let c = oc.norm_squared() - radius * radius;
    let disc = b * b - a * c;
    if disc < 0.0 {
        return None;
    }
    let t = (-b - disc.sqrt()) / a;
    if t <= EPS {
        return None;
    }
    let normal = (oc + ray.dir * t) / radius;
    let uv = [normal.y.atan2(normal.x) * radius, normal.z.clamp(-1.0, 1.0).acos() * radius];
    Some(Hit { t, normal, uv })
}

pub fn shape(ray: &Ray, s: &Shape) -> Option<Hit> {
    match s {
        Shape::Cuboid { centre, half, cos_yaw, sin_yaw } => cuboid(ray, centre, half, *cos_yaw, *sin_yaw),
        Shape::Cylinder { base, radius, height } => cylinder(ray, base, *radius, *height),
        Shape::Sphere { centre, radius } => sphere(ray, centre, *radius),
    }
}

/// Whether the ray's line passes within the shape's bounding sphere ahead of the origin:
/// a division-free test that skips most objects for most rays.
fn may_hit(ray: &Ray, inv_dd: f64, s: &Shape) -> bool {
    let (centre, r2) = match s {
        Shape::Cuboid { centre, half, .. } => (*centre, half.norm_squared()),
        Shape::Cylinder { base, radius, height } => {
            (base + Vector3::new(0.0, 0.0, height / 2.0), radius * radius + height * height / 4.0)
        }
        Shape::Sphere { centre, radius } => (*centre, radius * radius),
    };
    let oc = centre - ray.origin;
    let along = oc.dot(&ray.dir);
    let oc2 = oc.norm_squared();
    (along > 0.0 || oc2 <= r2) && oc2 - along * along * inv_dd <= r2
}

/// Nearest surface along a ray cast from inside the room.
pub fn trace<'s>(scene: &'s Scene, ray: &Ray) -> Option<(Hit, &'s Material)> {
    let (mut hit, face) = room(ray, &scene.size)?;
    let mut material = &scene.faces[face];
    let inv_dd = 1.0 / ray.dir.norm_squared();
    for o in &scene.objects {
        if !may_hit(ray, inv_dd, &o.shape) {
            continue;
        }
        if let Some(h) = shape(ray, &o.shape) {
            if h.t < hit.t {
                hit = h;
                material = &o.material;
            }
        }
    }
    Some((hit, material))
}

/// One rendered view. Pixels whose ray hits nothing have depth 0 and black colour.
#[derive(Clone, Debug, PartialEq)]
pub struct View {
    /// Noise-free camera-frame z in metres.
    pub depth: DepthMap,
    /// |cos| of the angle between the viewing ray and the surface normal.
    pub cos_incidence: Vec<f32>,
    /// 8-bit RGB, row-major.
    pub rgb: Vec<u8>,
}

pub fn render(scene: &Scene, k: &Intrinsics, pose: &Pose, width: usize, height: usize) -> View {
    let rot = pose.fixed_view::<3, 3>(0, 0).into_owned();
    let origin = pose.fixed_view::<3, 1>(0, 3).into_owned();
    let mut depth = DepthMap::new(width, height);
    let mut cos_incidence = vec![0.0f32; width * height];
    let mut rgb = vec![0u8; width * height * 3];
    depth
        .data
        .par_chunks_mut(width)
        .zip(cos_incidence.par_chunks_mut(width))
        .zip(rgb.par_chunks_mut(width * 3))
        .enumerate()
        .for_each(|(v, ((depth_row, cos_row), rgb_row))| {
            let y = (v as f64 + 0.5 - k.cy) / k.fy;
            for u in 0..width {
                let x = (u as f64 + 0.5 - k.cx) / k.fx;
                let ray = Ray { origin, dir: rot * Vector3::new(x, y, 1.0) };
                let Some((hit, material)) = trace(scene, &ray) else { continue };
                let p = ray.at(hit.t);
                let n_dot_d = hit.normal.dot(&ray.dir);
                // Shade the side facing the camera whichever way the normal points.
                let facing = if n_dot_d > 0.0 { -hit.normal } else { hit.normal };
                let diffuse = facing.dot(&(scene.light - p).normalize()).max(0.0);
                let light = scene.ambient + (1.0 - scene.ambient) * diffuse;
                let albedo = material.albedo(hit.uv[0], hit.uv[1]);
                depth_row[u] = hit.t as f32;
                cos_row[u] = (n_dot_d.abs() / ray.dir.norm()) as f32;
                for (c, a) in rgb_row[3 * u..3 * u + 3].iter_mut().zip(albedo) {
                    // Rounds (the value is non-negative); `as` saturates at 255.
                    *c = (a * light * 255.0 + 0.5) as u8;
                }
            }
        });
    View { depth, cos_incidence, rgb }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use crate::synth::scene::Rect;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn ray_hits_box_face_at_known_depth() {
        // Unit cube at x in [2, 3]; a ray along +x from the origin level with its centre.
        let centre = Vector3::new(2.5, 0.0, 0.0);
        let half = Vector3::new(0.5, 0.5, 0.5);
        let ray = Ray { origin: Vector3::zeros(), dir: Vector3::new(1.0, 0.0, 0.0) };
        let h = cuboid(&ray, &centre, &half, 1.0, 0.0).unwrap();
        assert!(close(h.t, 2.0) && h.normal == Vector3::new(-1.0, 0.0, 0.0));
        // Un-normalised direction (1, 0.2, 0): the parameter is the x distance, 2,
        // while the Euclidean distance is 2*sqrt(1.04); y at the hit is 0.4 (inside).
        let oblique = Ray { origin: Vector3::zeros(), dir: Vector3::new(1.0, 0.2, 0.0) };
        let h = cuboid(&oblique, &centre, &half, 1.0, 0.0).unwrap();
        assert!(close(h.t, 2.0) && close((oblique.at(h.t)).norm(), 2.0 * 1.04f64.sqrt()));
        // Rotated 45 degrees, the nearest edge sits at x = 2.5 - sqrt(0.5).
        let s = std::f64::consts::FRAC_1_SQRT_2;
        let h = cuboid(&ray, &centre, &half, s, s).unwrap();
        assert!(close(h.t, 2.5 - 0.5f64.sqrt()));
        // A miss above, and no hit from a box behind the ray.
        let above = Ray { origin: Vector3::new(0.0, 0.0, 0.6), dir: ray.dir };
        assert!(cuboid(&above, &centre, &half, 1.0, 0.0).is_none());
        let back = Ray { origin: Vector3::zeros(), dir: -ray.dir };
        assert!(cuboid(&back, &centre, &half, 1.0, 0.0).is_none());
    }

    #[test]
    fn ray_hits_sphere_and_cylinder() {
        // Sphere radius 1 at (0, 0, 5); a ray along +z offset by 0.6 in x meets it at
        // z = 5 - sqrt(1 - 0.36) = 4.2.
        let ray = Ray { origin: Vector3::new(0.6, 0.0, 0.0), dir: Vector3::new(0.0, 0.0, 1.0) };
        let h = sphere(&ray, &Vector3::new(0.0, 0.0, 5.0), 1.0).unwrap();
        assert!(close(h.t, 4.2));
        assert!((h.normal - Vector3::new(0.6, 0.0, -0.8)).norm() < 1e-9);
        // Same with the direction scaled by 2: the parameter halves.
        let fast = Ray { dir: ray.dir * 2.0, ..ray };
        assert!(close(sphere(&fast, &Vector3::new(0.0, 0.0, 5.0), 1.0).unwrap().t, 2.1));
        assert!(sphere(&ray, &Vector3::new(0.0, 2.0, 5.0), 1.0).is_none());
        // Cylinder radius 0.5, height 1 at the origin: side hit from +x, top cap from above.
        let side = Ray { origin: Vector3::new(3.0, 0.0, 0.5), dir: Vector3::new(-1.0, 0.0, 0.0) };
        let h = cylinder(&side, &Vector3::zeros(), 0.5, 1.0).unwrap();
        assert!(close(h.t, 2.5) && (h.normal - Vector3::x()).norm() < 1e-12);
        let down = Ray { origin: Vector3::new(0.1, 0.1, 4.0), dir: Vector3::new(0.0, 0.0, -1.0) };
        let h = cylinder(&down, &Vector3::zeros(), 0.5, 1.0).unwrap();
        assert!(close(h.t, 3.0) && h.normal == Vector3::z());
        let over = Ray { origin: Vector3::new(3.0, 0.0, 1.5), ..side };
        assert!(cylinder(&over, &Vector3::zeros(), 0.5, 1.0).is_none());
    }

    #[test]
    fn room_exit_face_and_plane() {
        let size = Vector3::new(4.0, 3.0, 2.5);
        let ray = Ray { origin: Vector3::new(1.0, 1.0, 1.0), dir: Vector3::new(0.0, 0.0, -1.0) };
        let (h, face) = room(&ray, &size).unwrap();
        assert!(close(h.t, 1.0) && face == 4 && h.normal == Vector3::z());
        let ray = Ray { origin: Vector3::new(1.0, 1.0, 1.0), dir: Vector3::new(1.0, 0.1, 0.0) };
        let (h, face) = room(&ray, &size).unwrap();
        assert!(close(h.t, 3.0) && face == 1 && h.normal == -Vector3::x());
        assert!(plane(&ray, 2, 5.0).is_none(), "parallel to the plane");
    }

    /// An empty 10 x 20 x 20 room with the camera 2 m in front of the x = 10 wall.
    fn wall_view(pose_yaw: f64) -> (Scene, Pose) {
        let mut rng = Rng::new(5);
        let scene = Scene {
            size: Vector3::new(10.0, 20.0, 20.0),
            faces: std::array::from_fn(|_| Material::random(&mut rng)),
            objects: vec![],
            light: Vector3::new(5.0, 10.0, 19.0),
            ambient: 0.3,
            walkway: Rect { min: [0.0, 0.0], max: [10.0, 20.0] },
        };
        // Camera z (forward) = world +x, camera x (right) = world -y, camera y (down) = -z,
        // then yawed about the forward axis (a roll), which must not change z-depth.
        let (c, s) = (pose_yaw.cos(), pose_yaw.sin());
        let right = Vector3::new(0.0, -c, -s);
        let down = Vector3::new(0.0, s, -c);
        let mut pose = Pose::identity();
        pose.fixed_view_mut::<3, 1>(0, 0).copy_from(&right);
        pose.fixed_view_mut::<3, 1>(0, 1).copy_from(&down);
        pose.fixed_view_mut::<3, 1>(0, 2).copy_from(&Vector3::x());
        pose.fixed_view_mut::<3, 1>(0, 3).copy_from(&Vector3::new(8.0, 10.0, 10.0));
        (scene, pose)
    }

    #[test]
    fn flat_wall_renders_at_constant_z_depth() {
        let k = Intrinsics { fx: 142.6, fy: 142.6, cx: 80.0, cy: 60.0 };
        for roll in [0.0, 0.4] {
            let (scene, pose) = wall_view(roll);
            let view = render(&scene, &k, &pose, 160, 120);
            for (i, &z) in view.depth.data.iter().enumerate() {
                assert!((z - 2.0).abs() < 1e-6, "pixel {i}: {z}");
            }
            // Off-axis, the cosine of incidence drops as the ray length grows.
            let corner = view.cos_incidence[0] as f64;
            let expected = 1.0 / (1.0 + (79.5f64 / 142.6).powi(2) + (59.5f64 / 142.6).powi(2)).sqrt();
            assert!((corner - expected).abs() < 1e-6, "{corner} vs {expected}");
            assert!(view.rgb.iter().any(|&c| c > 0));
        }
    }
}
