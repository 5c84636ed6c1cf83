//! A smooth hand-held camera path inside the scene's walkway, looking across the room.
//!
//! Built from sinusoids with random phases, arranged so that no motion component ever
//! stops (a hand-held sweep rarely holds still, and a stop would make some 20-frame
//! windows move less than real scans do):
//! * the heading turns steadily one way (0.16-0.2 degrees per frame) with a small sway
//!   of yaw and pitch on top, and the camera sits on the far side of the walkway from
//!   where it looks, so it sees the room's interior (floor, furniture, far walls) rather
//!   than the nearest wall;
//! * the position circles in a vertical plane (radius 0.2 m, ~1 cm per frame) on top of
//!   the slow drift that follows the heading.
//!
//! Per 20 frames this gives about 12-26 cm of translation and 2.3-5.2 degrees of rotation.

use std::f64::consts::TAU;

use nalgebra::{Matrix3, Vector3};

use super::scene::Scene;
use crate::geom::Pose;
use crate::rng::Rng;

/// Radius (m) of the circle the position travels on top of the slow drift.
const LOOP_RADIUS: f64 = 0.2;

/// Camera-to-world rotation for a camera looking along heading `yaw` (about world +z),
/// tilted by `pitch` (positive up) and rolled about its optical axis; camera axes
/// x right, y down, z forward.
pub fn look_rotation(yaw: f64, pitch: f64, roll: f64) -> Matrix3<f64> {
    let forward = Vector3::new(pitch.cos() * yaw.cos(), pitch.cos() * yaw.sin(), pitch.sin());
    let right0 = Vector3::new(yaw.sin(), -yaw.cos(), 0.0); // forward x up, already unit
    let down0 = forward.cross(&right0);
    let (s, c) = roll.sin_cos();
    let right = right0 * c + down0 * s;
    let down = down0 * c - right0 * s;
    Matrix3::from_columns(&[right, down, forward])
}

/// A sinusoid of frame index: amplitude, angular frequency per frame, phase.
#[derive(Clone, Copy)]
struct Wave {
    amp: f64,
    freq: f64,
    phase: f64,
}

impl Wave {
    /// The amplitude follows from the peak rate of change per frame, the quantity that
    /// bounds the motion per window.
    fn with_rate(peak_rate: f64, period: f64, phase: f64) -> Self {
        let freq = TAU / period;
        Wave { amp: peak_rate / freq, freq, phase }
    }

    fn sin(&self, i: f64) -> f64 {
        self.amp * (self.freq * i + self.phase).sin()
    }

    fn cos(&self, i: f64) -> f64 {
        self.amp * (self.freq * i + self.phase).cos()
    }
}

/// `frames` camera-to-world poses inside `scene.walkway`.
pub fn generate(scene: &Scene, frames: usize, rng: &mut Rng) -> Vec<Pose> {
    let w = &scene.walkway;
    let centre = [(w.min[0] + w.max[0]) / 2.0, (w.min[1] + w.max[1]) / 2.0];
    let half = [(w.max[0] - w.min[0]) / 2.0, (w.max[1] - w.min[1]) / 2.0];
    let across = rng.range(0.0, TAU);
    let across = [across.cos(), across.sin()];
    // The drift ellipse leaves room for the loop so the camera stays in the walkway.
    let axes = [(half[0] - LOOP_RADIUS * across[0].abs()).max(0.0), (half[1] - LOOP_RADIUS * across[1].abs()).max(0.0)];
    let height = rng.range(1.3, 1.5);
    let sense = if rng.uniform() < 0.5 { -1.0 } else { 1.0 };
    // The heading turns steadily one way; the sway on top is too small to reverse it.
    let drift = sense * rng.range(0.16, 0.2_f64).to_radians();
    let heading0 = rng.range(0.0, TAU);
    let speed = rng.range(0.009, 0.011);
    let circle = Wave { amp: LOOP_RADIUS, freq: speed / LOOP_RADIUS, phase: rng.range(0.0, TAU) };
    let sweep = rng.range(200.0, 260.0);
    let yaw = Wave::with_rate(rng.range(0.02, 0.035_f64).to_radians(), sweep, rng.range(0.0, TAU));
    // Same period and phase as the yaw sway, used as cosine: the view traces an ellipse.
    let pitch = Wave { amp: rng.range(0.08, 0.14_f64).to_radians() / yaw.freq, ..yaw };
    let pitch0 = rng.range(-36.0, -22.0_f64).to_radians();
    let roll = Wave::with_rate(0.03_f64.to_radians(), rng.range(200.0, 320.0), rng.range(0.0, TAU));

    (0..frames)
        .map(|i| {
            let f = i as f64;
            let heading = heading0 + drift * f;
            let (c, s) = (circle.cos(f), circle.sin(f));
            let position = Vector3::new(
                centre[0] - axes[0] * heading.cos() + across[0] * c,
                centre[1] - axes[1] * heading.sin() + across[1] * c,
                height + s,
            );
            let r = look_rotation(heading + yaw.sin(f), pitch0 + pitch.cos(f), roll.sin(f));
            crate::geom::rigid(&r, &position)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::scene;

    fn rotation_angle_deg(a: &Pose, b: &Pose) -> f64 {
        let ra = a.fixed_view::<3, 3>(0, 0);
        let rb = b.fixed_view::<3, 3>(0, 0);
        let rel = ra.transpose() * rb;
        ((rel.trace() - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees()
    }

    #[test]
    fn motion_per_20_frames_is_scan_like_and_poses_are_rigid() {
        for seed in 0..12 {
            let s = scene::generate(&mut Rng::new(seed));
            let poses = generate(&s, 400, &mut Rng::new(1000 + seed));
            for p in &poses {
                let r = p.fixed_view::<3, 3>(0, 0);
                assert!((r.transpose() * r - Matrix3::identity()).norm() < 1e-12);
                assert!((r.determinant() - 1.0).abs() < 1e-12);
                assert_eq!(p.fixed_view::<1, 4>(3, 0), nalgebra::Matrix1x4::new(0.0, 0.0, 0.0, 1.0));
                let c = p.fixed_view::<3, 1>(0, 3).into_owned();
                assert!(s.wall_distance(&c) >= 0.5, "seed {seed}: near a wall at {c}");
                assert!(s.object_distance(&c) >= 0.3, "seed {seed}: near an object at {c}");
                // It looks across the room: the wall straight ahead is well away.
                let level = Vector3::new(r[(0, 2)], r[(1, 2)], 0.0);
                let ray = crate::synth::raycast::Ray { origin: c, dir: level.normalize() };
                let (ahead, _) = crate::synth::raycast::room(&ray, &s.size).unwrap();
                assert!(ahead.t >= 1.4, "seed {seed}: wall {} m ahead", ahead.t);
            }
            let (mut t_lo, mut t_hi, mut r_lo, mut r_hi) = (f64::MAX, 0.0f64, f64::MAX, 0.0f64);
            for w in poses.windows(21) {
                let (a, b) = (&w[0], &w[20]);
                let t = (b.fixed_view::<3, 1>(0, 3) - a.fixed_view::<3, 1>(0, 3)).norm();
                let deg = rotation_angle_deg(a, b);
                (t_lo, t_hi, r_lo, r_hi) = (t_lo.min(t), t_hi.max(t), r_lo.min(deg), r_hi.max(deg));
            }
            let bands = format!("seed {seed}: {t_lo:.3}-{t_hi:.3} m, {r_lo:.2}-{r_hi:.2} deg per 20 frames");
            assert!(t_lo >= 0.10 && t_hi <= 0.30 && r_lo >= 2.0 && r_hi <= 8.0, "{bands}");
        }
    }

    #[test]
    fn look_rotation_axes() {
        // Heading +y, level: forward +y, right +x, down -z.
        let r = look_rotation(std::f64::consts::FRAC_PI_2, 0.0, 0.0);
        assert!((r.column(2) - Vector3::y()).norm() < 1e-12);
        assert!((r.column(0) - Vector3::x()).norm() < 1e-12);
        assert!((r.column(1) + Vector3::z()).norm() < 1e-12);
        // Pitched down: forward points below the horizon.
        assert!(look_rotation(0.3, -0.2, 0.05).column(2).z < 0.0);
    }
}
