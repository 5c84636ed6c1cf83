//! Procedural surface textures, evaluated in surface coordinates (metres) so feature size
//! is physical and independent of image resolution.

use crate::geom::ifloor;
use crate::rng::Rng;

pub type Rgb = [f64; 3];

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pattern {
    Checker,
    Stripes,
    Marble,
    Tiles,
    Blobs,
}

const PATTERNS: [Pattern; 5] = [Pattern::Checker, Pattern::Stripes, Pattern::Marble, Pattern::Tiles, Pattern::Blobs];

/// Grain period (m): a fine multiplicative noise on every surface so that even the inside
/// of a checker cell or tile has colour structure for descriptors to match.
const GRAIN: f64 = 0.04;
const GRAIN_AMPLITUDE: f64 = 0.12;

#[derive(Clone, Debug, PartialEq)]
pub struct Material {
    pub pattern: Pattern,
    pub colors: [Rgb; 3],
    /// Feature size of the pattern in metres.
    pub scale: f64,
    /// (cos, sin) of the pattern's rotation, so patterns are not all axis-aligned.
    pub rot: [f64; 2],
    pub seed: u32,
}

impl Material {
    pub fn random(rng: &mut Rng) -> Self {
        let pattern = PATTERNS[rng.below(PATTERNS.len() as u64) as usize];
        let scale = match pattern {
            Pattern::Checker => rng.range(0.1, 0.5),
            Pattern::Stripes => rng.range(0.05, 0.3),
            Pattern::Marble => rng.range(0.3, 1.0),
            Pattern::Tiles => rng.range(0.15, 0.6),
            Pattern::Blobs => rng.range(0.2, 0.8),
        };
        let hue = rng.uniform();
        let value = rng.range(0.35, 0.9);
        // The second colour differs clearly in brightness so the pattern survives shading.
        let value2 = if value > 0.6 { value - rng.range(0.25, 0.35) } else { value + rng.range(0.25, 0.35) };
        let colors = [
            hsv(hue, rng.range(0.15, 0.7), value),
            hsv(hue + rng.range(0.08, 0.5), rng.range(0.15, 0.7), value2),
            hsv(rng.uniform(), rng.range(0.0, 0.4), rng.range(0.2, 0.95)),
        ];
        let angle = rng.range(0.0, std::f64::consts::PI);
        Material { pattern, colors, scale, rot: [angle.cos(), angle.sin()], seed: rng.next_u64() as u32 }
    }

    /// Reflectance in [0, 1] at surface coordinates (u, v) in metres.
    pub fn albedo(&self, u: f64, v: f64) -> Rgb {
        let [c, s] = self.rot;
        let x = (c * u - s * v) / self.scale;
        let y = (s * u + c * v) / self.scale;
        let [c0, c1, c2] = self.colors;
        let base = match self.pattern {
            Pattern::Checker => {
                if (ifloor(x) + ifloor(y)).rem_euclid(2) == 0 {
                    c0
                } else {
                    c1
                }
            }
            Pattern::Stripes => self.colors[ifloor(x).rem_euclid(3) as usize],
            Pattern::Marble => {
                let t = 0.5 + 0.5 * (std::f64::consts::TAU * x + 5.0 * fbm(x, y, self.seed)).sin();
                let m = mix(c0, c1, t);
                if t > 0.93 {
                    mix(m, c2, (t - 0.93) / 0.07)
                } else {
                    m
                }
            }
            Pattern::Tiles => {
                // Running-bond rows so grout lines are not one global grid.
                let row = ifloor(y);
                let xs = x + 0.5 * row.rem_euclid(2) as f64;
                let col = ifloor(xs);
                let (fx, fy) = (xs - col as f64, y - row as f64);
                let edge = fx.min(1.0 - fx).min(fy.min(1.0 - fy));
                if edge < 0.06 {
                    c2
                } else {
                    mix(c0, c1, hash01(col, row, self.seed))
                }
            }
            Pattern::Blobs => {
                let t = smoothstep(0.42, 0.58, fbm(x, y, self.seed));
                let m = mix(c0, c1, t);
                let spots = value_noise(0.7 * x + 17.3, 0.7 * y + 5.1, self.seed ^ 0x5bd1_e995);
                mix(m, c2, smoothstep(0.66, 0.74, spots))
            }
        };
        let g =
            1.0 - GRAIN_AMPLITUDE + 2.0 * GRAIN_AMPLITUDE * value_noise(u / GRAIN, v / GRAIN, self.seed ^ 0x9e37_79b9);
        base.map(|ch| (ch * g).clamp(0.0, 1.0))
    }
}

fn mix(a: Rgb, b: Rgb, t: f64) -> Rgb {
    [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t]
}

fn smoothstep(e0: f64, e1: f64, x: f64) -> f64 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// HSV (all in [0, 1], hue wraps) to RGB.
fn hsv(h: f64, s: f64, v: f64) -> Rgb {
    let h6 = (h - h.floor()) * 6.0;
    let sector = h6.floor();
    let f = h6 - sector;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f)));
    match sector as u32 {
        0 => [v, t, p],
        1 => [q, v, p],
        2 => [p, v, t],
        3 => [p, q, v],
        4 => [t, p, v],
        _ => [v, p, q],
    }
}

/// Integer lattice hash to [0, 1): a multiply-xorshift mix of the cell and seed.
fn hash01(ix: i64, iy: i64, seed: u32) -> f64 {
    let mut h = (ix as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (iy as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ (seed as u64).wrapping_mul(0x1656_67B1_9E37_79F9);
    h ^= h >> 32;
    h = h.wrapping_mul(0xD6E8_FEB8_6659_FD93);
    h ^= h >> 32;
    (h >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Smoothly interpolated lattice noise in [0, 1].
fn value_noise(x: f64, y: f64, seed: u32) -> f64 {
    let (ix, iy) = (ifloor(x), ifloor(y));
    let (tx, ty) = (smoothstep(0.0, 1.0, x - ix as f64), smoothstep(0.0, 1.0, y - iy as f64));
    let a = hash01(ix, iy, seed);
    let b = hash01(ix + 1, iy, seed);
    let c = hash01(ix, iy + 1, seed);
    let d = hash01(ix + 1, iy + 1, seed);
    let top = a + (b - a) * tx;
    let bottom = c + (d - c) * tx;
    top + (bottom - top) * ty
}

/// Four octaves of value noise, normalised to [0, 1].
fn fbm(x: f64, y: f64, seed: u32) -> f64 {
    let (mut sum, mut amp, mut freq) = (0.0, 0.5, 1.0);
    for octave in 0..4u32 {
        sum += amp * value_noise(x * freq, y * freq, seed.wrapping_add(octave));
        amp *= 0.5;
        freq *= 2.0;
    }
    sum / 0.9375
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_pattern_varies_and_stays_in_range() {
        let mut rng = Rng::new(11);
        for &pattern in &PATTERNS {
            let mut m = Material::random(&mut rng);
            m.pattern = pattern;
            let samples: Vec<Rgb> =
                (0..400).map(|i| m.albedo((i % 20) as f64 * 0.137, (i / 20) as f64 * 0.091)).collect();
            assert!(samples.iter().flatten().all(|c| (0.0..=1.0).contains(c)));
            let lum: Vec<f64> = samples.iter().map(|c| c.iter().sum::<f64>() / 3.0).collect();
            let mean = lum.iter().sum::<f64>() / lum.len() as f64;
            let var = lum.iter().map(|l| (l - mean).powi(2)).sum::<f64>() / lum.len() as f64;
            assert!(var.sqrt() > 0.02, "{pattern:?} too flat: sd {}", var.sqrt());
        }
    }

    #[test]
    fn noise_is_bounded_and_continuous() {
        for i in 0..1000 {
            let x = i as f64 * 0.0173 - 5.0;
            let n = fbm(x, 0.3 * x, 7);
            assert!((0.0..=1.0).contains(&n));
            assert!((value_noise(x, 1.5, 3) - value_noise(x + 1e-6, 1.5, 3)).abs() < 1e-4);
        }
    }
}
