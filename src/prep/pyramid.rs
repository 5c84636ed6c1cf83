//! Pixel point maps and their multi-scale pyramid (reference spec 2.6): level l+1 is a
//! 2x2 mean pool of the homogeneous (d·u, d·v, d) maps, then the full-resolution K⁻¹ —
//! the mean 3-D point of each block, holes counted as zeros, as the reference does.

use crate::geom::Intrinsics;
use crate::image::DepthMap;

/// Homogeneous (d·(u+.5), d·(v+.5), d) per pixel, row-major, f32 as the reference.
fn homogeneous(depth: &DepthMap) -> Vec<[f32; 3]> {
    let mut out = Vec::with_capacity(depth.width * depth.height);
    for v in 0..depth.height {
        for u in 0..depth.width {
            let d = depth.at(u, v);
            out.push([d * (u as f32 + 0.5), d * (v as f32 + 0.5), d]);
        }
    }
    out
}

fn unproject(h: &[[f32; 3]], k: &Intrinsics) -> Vec<[f32; 3]> {
    // K⁻¹ applied row by row, with K⁻¹'s entries in f32 like the reference's tensor.
    let (ifx, ify) = (1.0 / k.fx as f32, 1.0 / k.fy as f32);
    let (a, b) = (-(k.cx / k.fx) as f32, -(k.cy / k.fy) as f32);
    h.iter().map(|p| [ifx * p[0] + a * p[2], ify * p[1] + b * p[2], p[2]]).collect()
}

fn pool2(h: &[[f32; 3]], w: usize, hh: usize) -> Vec<[f32; 3]> {
    let (w2, h2) = (w / 2, hh / 2);
    let mut out = Vec::with_capacity(w2 * h2);
    for y in 0..h2 {
        for x in 0..w2 {
            let at = |dy: usize, dx: usize| h[(2 * y + dy) * w + 2 * x + dx];
            let (p, q, r, s) = (at(0, 0), at(0, 1), at(1, 0), at(1, 1));
            out.push(std::array::from_fn(|c| (p[c] + q[c] + r[c] + s[c]) / 4.0));
        }
    }
    out
}

/// Point maps at `levels` scales (128², 64², 32² for 3 levels), each row-major xyz.
pub fn point_pyramid(depth: &DepthMap, k: &Intrinsics, levels: usize) -> Vec<Vec<[f32; 3]>> {
    let mut h = homogeneous(depth);
    let (mut w, mut hh) = (depth.width, depth.height);
    let mut out = Vec::with_capacity(levels);
    for l in 0..levels {
        if l > 0 {
            h = pool2(&h, w, hh);
            w /= 2;
            hh /= 2;
        }
        out.push(unproject(&h, k));
    }
    out
}

/// Whether a pixel point is kept by [`filter_holes`]: all three coordinates non-zero.
pub fn is_point(p: &[f32; 3]) -> bool {
    p.iter().all(|&c| c != 0.0)
}

/// The geometric branch's input: pixel points with all three coordinates non-zero
/// (the reference's `filter_holes`), in pixel order.
pub fn filter_holes(points: &[[f32; 3]]) -> Vec<[f32; 3]> {
    points.iter().copied().filter(is_point).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pooling_averages_points_with_holes_as_zeros() {
        let k = Intrinsics { fx: 2.0, fy: 2.0, cx: 1.0, cy: 1.0 };
        let mut d = DepthMap::new(2, 2);
        d.data = vec![1.0, 2.0, 0.0, 4.0];
        let pyr = point_pyramid(&d, &k, 2);
        // Level 0, pixel (1,0): u+.5 = 1.5, z = 2 -> x = (1.5*2 - 1*2)/2 = 0.5, y = (0.5*2 - 2)/2 = -0.5.
        assert_eq!(pyr[0][1], [0.5, -0.5, 2.0]);
        assert_eq!(pyr[0][2], [0.0, 0.0, 0.0], "hole");
        // Level 1 = mean of the four level-0 points (hole included as zero).
        let mean: [f32; 3] = std::array::from_fn(|c| pyr[0].iter().map(|p| p[c]).sum::<f32>() / 4.0);
        for c in 0..3 {
            assert!((pyr[1][0][c] - mean[c]).abs() < 1e-6);
        }
        assert_eq!(filter_holes(&pyr[0]).len(), 3);
    }
}
