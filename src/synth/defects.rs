//! Consumer depth-sensor defects applied to a clean rendered depth map: axial noise that
//! grows with z^2, holes on the far side of occluding edges and at grazing incidence,
//! a maximum range, small random dropout blobs, and millimetre quantisation.

use rayon::prelude::*;

use crate::image::DepthMap;
use crate::rng::Rng;

/// Beyond this (m) the sensor returns nothing.
pub const MAX_RANGE: f32 = 6.5;
/// cos(75 deg): steeper incidence than this returns nothing.
const GRAZING_COS: f32 = 0.258_819;
/// Axial noise sigma = NOISE_K * z^2 (m).
const NOISE_K: f64 = 0.0012;

/// Depth jump (m) to a nearer neighbour that marks an occluding edge, at depth z.
fn edge_jump(z: f32) -> f32 {
    0.02 + 0.03 * z
}

/// The measured depth for `clean` (camera-frame z) given per-pixel |cos| of incidence.
/// `seed` fixes every random choice (rows draw from their own derived streams).
pub fn apply(clean: &DepthMap, cos_incidence: &[f32], seed: u64) -> DepthMap {
    let (w, h) = (clean.width, clean.height);
    let dropped = dropout_mask(w, h, &mut Rng::derive(seed, 0));
    // Edge holes about 2 px wide at 640 px, 1 px at quarter size.
    let band = ((w as f64 / 320.0).round() as usize).max(1);
    let nearest = window_min(clean, band);
    let mut out = DepthMap::new(w, h);
    out.data.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
        let mut rng = Rng::derive(seed, 1 + v as u64);
        for (u, d) in row.iter_mut().enumerate() {
            let i = v * w + u;
            let z = clean.data[i];
            if z <= 0.0
                || z > MAX_RANGE
                || cos_incidence[i] < GRAZING_COS
                || dropped[i]
                // The far side of an occluding edge, where structured-light sensors see
                // the projector's shadow.
                || nearest[i] < z - edge_jump(z)
            {
                continue;
            }
            let noisy = z as f64 + NOISE_K * (z as f64).powi(2) * rng.normal();
            // Whole millimetres (`as` truncates; noisy depth is positive).
            *d = ((noisy * 1000.0 + 0.5) as u32) as f32 / 1000.0;
        }
    });
    out
}

/// Per pixel, the nearest valid (non-zero) depth within a (2 band + 1)^2 window;
/// separable, so the cost does not grow with the window area.
fn window_min(depth: &DepthMap, band: usize) -> Vec<f32> {
    let (w, h) = (depth.width, depth.height);
    let valid = |z: f32| if z > 0.0 { z } else { f32::INFINITY };
    let mut rows = vec![0.0f32; w * h];
    rows.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
        let src = &depth.data[v * w..(v + 1) * w];
        for (u, m) in row.iter_mut().enumerate() {
            let span = &src[u.saturating_sub(band)..(u + band + 1).min(w)];
            *m = span.iter().map(|&z| valid(z)).fold(f32::INFINITY, f32::min);
        }
    });
    let mut out = vec![0.0f32; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
        let (v0, v1) = (v.saturating_sub(band), (v + band + 1).min(h));
        for (u, m) in row.iter_mut().enumerate() {
            *m = (v0..v1).map(|y| rows[y * w + u]).fold(f32::INFINITY, f32::min);
        }
    });
    out
}

/// Random discs of radius 1-3 px covering about 1-2 % of the image.
fn dropout_mask(w: usize, h: usize, rng: &mut Rng) -> Vec<bool> {
    let mut mask = vec![false; w * h];
    let fraction = rng.range(0.01, 0.02);
    // Mean disc area for r ~ U(1, 3) is pi * E[r^2] = pi * 13/3.
    let blobs = (fraction * (w * h) as f64 / (std::f64::consts::PI * 13.0 / 3.0)).round() as usize;
    for _ in 0..blobs {
        let (cx, cy) = (rng.range(0.0, w as f64), rng.range(0.0, h as f64));
        let r = rng.range(1.0, 3.0);
        let (x0, x1) = ((cx - r).floor().max(0.0) as usize, ((cx + r).ceil() as usize).min(w));
        let (y0, y1) = ((cy - r).floor().max(0.0) as usize, ((cy + r).ceil() as usize).min(h));
        for y in y0..y1 {
            for x in x0..x1 {
                let (dx, dy) = (x as f64 + 0.5 - cx, y as f64 + 0.5 - cy);
                if dx * dx + dy * dy <= r * r {
                    mask[y * w + x] = true;
                }
            }
        }
    }
    mask
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plane(w: usize, h: usize, z: f32) -> (DepthMap, Vec<f32>) {
        (DepthMap { width: w, height: h, data: vec![z; w * h] }, vec![1.0; w * h])
    }

    #[test]
    fn noise_grows_with_depth_and_is_quantised() {
        for z in [1.0f32, 3.0] {
            let (clean, cos) = plane(320, 240, z);
            let out = apply(&clean, &cos, 9);
            let valid: Vec<f64> = out.data.iter().filter(|&&d| d > 0.0).map(|&d| d as f64).collect();
            let missing = 1.0 - valid.len() as f64 / out.data.len() as f64;
            assert!((0.007..0.025).contains(&missing), "dropout {missing}");
            let mean = valid.iter().sum::<f64>() / valid.len() as f64;
            let sd = (valid.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / valid.len() as f64).sqrt();
            let expected = 0.0012 * (z as f64).powi(2);
            // At 1 m the 1 mm quantisation adds about 0.29 mm in quadrature.
            let expected = (expected * expected + 1.0 / 12.0e6).sqrt();
            assert!((sd / expected - 1.0).abs() < 0.1, "z {z}: sd {sd} vs {expected}");
            assert!((mean - z as f64).abs() < 1e-3);
            assert!(valid.iter().all(|d| ((d * 1000.0).round() - d * 1000.0).abs() < 1e-3));
        }
    }

    #[test]
    fn holes_at_edges_grazing_and_range() {
        let (w, h) = (64, 48);
        let (mut clean, mut cos) = plane(w, h, 3.0);
        // A near box in the middle: pixels just outside it (the far side) are lost,
        // the box itself is kept.
        for v in 16..32 {
            for u in 20..40 {
                clean.data[v * w + u] = 1.0;
            }
        }
        cos[5] = 0.2; // 78 deg incidence
        clean.data[w * 47] = 7.0;
        let out = apply(&clean, &cos, 1);
        let kept = |u: usize, v: usize| out.data[v * w + u] > 0.0;
        assert!(!kept(19, 20) && !kept(40, 20) && !kept(30, 15) && !kept(30, 32));
        let inside_kept = (17..31).flat_map(|v| (21..39).map(move |u| (u, v))).filter(|&(u, v)| kept(u, v)).count();
        assert!(inside_kept > 200, "{inside_kept} of 252 box pixels kept");
        assert!(!kept(5, 0) && !kept(0, 47));
        assert_eq!(out, apply(&clean, &cos, 1));
        assert_ne!(out, apply(&clean, &cos, 2));
    }
}
