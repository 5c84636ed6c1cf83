//! Random rooms: an axis-aligned box (world z up, floor at z = 0, corner at the origin)
//! with boxes, cylinders and spheres standing on the floor, mostly against the walls,
//! around a central walkway kept free for the camera.

use nalgebra::Vector3;

use super::texture::Material;
use crate::rng::Rng;

/// Horizontal gap between any object and the walkway: the camera never comes closer.
pub const CAMERA_CLEARANCE: f64 = 0.4;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rect {
    pub min: [f64; 2],
    pub max: [f64; 2],
}

impl Rect {
    fn centred(c: [f64; 2], half: [f64; 2]) -> Self {
        Rect { min: [c[0] - half[0], c[1] - half[1]], max: [c[0] + half[0], c[1] + half[1]] }
    }

    /// Whether the two rectangles come closer than `gap`.
    fn near(&self, o: &Rect, gap: f64) -> bool {
        (0..2).all(|a| self.min[a] < o.max[a] + gap && o.min[a] < self.max[a] + gap)
    }

    fn within(&self, o: &Rect) -> bool {
        (0..2).all(|a| self.min[a] >= o.min[a] && self.max[a] <= o.max[a])
    }
}

#[derive(Clone, Debug, PartialEq)]
pub enum Shape {
    /// A box rotated by yaw about the vertical axis (cos, sin stored: it is used per ray).
    Cuboid {
        centre: Vector3<f64>,
        half: Vector3<f64>,
        cos_yaw: f64,
        sin_yaw: f64,
    },
    /// Vertical axis, bottom cap centred at `base`.
    Cylinder {
        base: Vector3<f64>,
        radius: f64,
        height: f64,
    },
    Sphere {
        centre: Vector3<f64>,
        radius: f64,
    },
}

impl Shape {
    /// Horizontal bounding rectangle.
    pub fn footprint(&self) -> Rect {
        match self {
            Shape::Cuboid { centre, half, cos_yaw, sin_yaw } => {
                let (c, s) = (cos_yaw.abs(), sin_yaw.abs());
                Rect::centred([centre.x, centre.y], [c * half.x + s * half.y, s * half.x + c * half.y])
            }
            Shape::Cylinder { base, radius, .. } => Rect::centred([base.x, base.y], [*radius, *radius]),
            Shape::Sphere { centre, radius } => Rect::centred([centre.x, centre.y], [*radius, *radius]),
        }
    }

    /// Signed Euclidean distance from `p` to the surface (negative inside).
    pub fn distance(&self, p: &Vector3<f64>) -> f64 {
        match self {
            Shape::Cuboid { centre, half, cos_yaw, sin_yaw } => {
                let d = p - centre;
                let local = Vector3::new(cos_yaw * d.x + sin_yaw * d.y, -sin_yaw * d.x + cos_yaw * d.y, d.z);
                let q = local.abs() - half;
                q.sup(&Vector3::zeros()).norm() + q.max().min(0.0)
            }
            Shape::Cylinder { base, radius, height } => {
                let radial = ((p.x - base.x).powi(2) + (p.y - base.y).powi(2)).sqrt() - radius;
                let axial = (p.z - base.z - height / 2.0).abs() - height / 2.0;
                (radial.max(0.0).powi(2) + axial.max(0.0).powi(2)).sqrt() + radial.max(axial).min(0.0)
            }
            Shape::Sphere { centre, radius } => (p - centre).norm() - radius,
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Object {
    pub shape: Shape,
    pub material: Material,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Scene {
    /// Room extent; the room spans [0, size] on each axis.
    pub size: Vector3<f64>,
    /// Walls x = 0, x = X, y = 0, y = Y, then floor, ceiling (`raycast::room`'s order).
    pub faces: [Material; 6],
    pub objects: Vec<Object>,
    /// Point light position (fixed per scene).
    pub light: Vector3<f64>,
    /// Ambient fraction of the shading, in (0, 1).
    pub ambient: f64,
    /// Horizontal region kept free of objects, where the camera moves.
    pub walkway: Rect,
}

impl Scene {
    /// Horizontal distance from `p` to the nearest wall (negative outside the room).
    pub fn wall_distance(&self, p: &Vector3<f64>) -> f64 {
        p.x.min(self.size.x - p.x).min(p.y).min(self.size.y - p.y)
    }

    /// Distance from `p` to the nearest object surface (infinite in an empty room).
    pub fn object_distance(&self, p: &Vector3<f64>) -> f64 {
        self.objects.iter().map(|o| o.shape.distance(p)).fold(f64::INFINITY, f64::min)
    }
}

pub fn generate(rng: &mut Rng) -> Scene {
    let size = Vector3::new(rng.range(4.0, 7.0), rng.range(3.0, 6.0), rng.range(2.5, 3.0));
    let faces = std::array::from_fn(|_| Material::random(rng));
    // At most 2 m x 2 m, so large rooms keep open floor for free-standing furniture.
    let inset = rng.range(1.0, 1.3);
    let walkway_half = |extent: f64| (extent / 2.0 - inset).clamp(0.35, 1.0);
    let walkway = Rect::centred([size.x / 2.0, size.y / 2.0], [walkway_half(size.x), walkway_half(size.y)]);
    let room = Rect { min: [0.0, 0.0], max: [size.x, size.y] };
    let target = 3 + rng.below(6) as usize;
    let mut objects: Vec<Object> = Vec::with_capacity(target);
    for attempt in 0..2000 {
        if objects.len() == target {
            break;
        }
        // Late attempts use smaller objects so even a crowded small room gets at least 3.
        let shrink = if attempt < 1000 { 1.0 } else { 0.6 };
        let shape = random_shape(rng, &size, shrink);
        let fp = shape.footprint();
        if fp.within(&room)
            && !fp.near(&walkway, CAMERA_CLEARANCE)
            && objects.iter().all(|o| !fp.near(&o.shape.footprint(), 0.05))
        {
            objects.push(Object { shape, material: Material::random(rng) });
        }
    }
    let light = Vector3::new(size.x * rng.range(0.3, 0.7), size.y * rng.range(0.3, 0.7), size.z - 0.15);
    Scene { size, faces, objects, light, ambient: rng.range(0.25, 0.4), walkway }
}

/// One object resting on the floor: 60 % pushed against a random wall, else anywhere
/// (placement is checked by the caller).
fn random_shape(rng: &mut Rng, room: &Vector3<f64>, shrink: f64) -> Shape {
    let against_wall = rng.uniform() < 0.6;
    let kind = rng.below(4); // boxes twice as likely: most indoor furniture is boxy
                             // Footprint half extents across and along the wall it may stand against, and height.
    let (across, along, height) = match kind {
        0 | 1 => {
            let (deepest, tallest) = if against_wall { (0.4, 2.0_f64.min(room.z - 0.3)) } else { (0.5, 1.2) };
            let height = rng.range(0.3, tallest);
            (rng.range(0.12, deepest) * shrink, rng.range(0.15, 0.75) * shrink, height)
        }
        2 => {
            let r = rng.range(0.1, 0.3) * shrink;
            (r, r, rng.range(0.3, 1.2))
        }
        _ => {
            let r = rng.range(0.12, 0.35) * shrink;
            (r, r, 2.0 * r)
        }
    };
    let (hx, hy, x, y, yaw) = if against_wall {
        let wall = rng.below(4);
        let gap = rng.range(0.0, 0.05);
        let (hx, hy) = if wall < 2 { (across, along) } else { (along, across) };
        let (px, py) = (rng.range(hx, room.x - hx), rng.range(hy, room.y - hy));
        let (x, y) = match wall {
            0 => (hx + gap, py),
            1 => (room.x - hx - gap, py),
            2 => (px, hy + gap),
            _ => (px, room.y - hy - gap),
        };
        (hx, hy, x, y, 0.0)
    } else {
        let yaw = rng.range(0.0, std::f64::consts::PI);
        (across, along, rng.range(0.0, room.x), rng.range(0.0, room.y), yaw)
    };
    match kind {
        0 | 1 => Shape::Cuboid {
            centre: Vector3::new(x, y, height / 2.0),
            half: Vector3::new(hx, hy, height / 2.0),
            cos_yaw: yaw.cos(),
            sin_yaw: yaw.sin(),
        },
        2 => Shape::Cylinder { base: Vector3::new(x, y, 0.0), radius: hx, height },
        _ => Shape::Sphere { centre: Vector3::new(x, y, hx), radius: hx },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rooms_and_objects_within_bands() {
        for seed in 0..40 {
            let s = generate(&mut Rng::new(seed));
            assert!((4.0..7.0).contains(&s.size.x) && (3.0..6.0).contains(&s.size.y));
            assert!((2.5..3.0).contains(&s.size.z));
            assert!((3..=8).contains(&s.objects.len()), "seed {seed}: {}", s.objects.len());
            let room = Rect { min: [0.0, 0.0], max: [s.size.x, s.size.y] };
            for o in &s.objects {
                let fp = o.shape.footprint();
                assert!(fp.within(&room) && !fp.near(&s.walkway, CAMERA_CLEARANCE));
            }
        }
    }

    #[test]
    fn signed_distances() {
        let cube = Shape::Cuboid {
            centre: Vector3::new(1.0, 1.0, 0.5),
            half: Vector3::new(0.5, 0.5, 0.5),
            cos_yaw: 1.0,
            sin_yaw: 0.0,
        };
        assert!((cube.distance(&Vector3::new(3.0, 1.0, 0.5)) - 1.5).abs() < 1e-12);
        assert!((cube.distance(&Vector3::new(1.0, 1.0, 0.5)) + 0.5).abs() < 1e-12);
        // Rotated 45 degrees: the corner now points along +x.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let diamond =
            Shape::Cuboid { centre: Vector3::zeros(), half: Vector3::new(1.0, 1.0, 1.0), cos_yaw: h, sin_yaw: h };
        assert!((diamond.distance(&Vector3::new(2.0, 0.0, 0.0)) - (2.0 - 2f64.sqrt())).abs() < 1e-12);
        let cyl = Shape::Cylinder { base: Vector3::zeros(), radius: 0.5, height: 1.0 };
        assert!((cyl.distance(&Vector3::new(0.0, 2.0, 0.5)) - 1.5).abs() < 1e-12);
        assert!((cyl.distance(&Vector3::new(0.0, 0.0, 3.0)) - 2.0).abs() < 1e-12);
        let ball = Shape::Sphere { centre: Vector3::new(0.0, 0.0, 1.0), radius: 1.0 };
        assert!((ball.distance(&Vector3::new(0.0, 3.0, 1.0)) - 2.0).abs() < 1e-12);
    }
}
