//! `cv::bilateralFilter(src, 5, sigmaColor, sigmaSpace)` on single-channel float32 with
//! OpenCV's float-path weights (bilateral_filter.dispatch.cpp / .simd.hpp):
//! * BORDER_REFLECT_101 padding (the default border);
//! * radius 2 and a disc-shaped support (offsets with distance <= 2, centre excluded and
//!   added afterwards with weight 1);
//! * range weights from a 4096-bin table of exp over the image's max - min value range,
//!   linearly interpolated between bins;
//! * `(sum w*v + centre) / (sum w + 1)`.
//!
//! Only the rounding of that weighted mean differs. OpenCV's own kernel accumulates in
//! float32 with fused multiply-adds, but the reference's output (OpenCV 4.10 pip build, whose
//! float bilateral is presumably served by IPP, closed source) sits closer to the exact mean:
//! against the dataset golden, a replica of OpenCV's float32/FMA order agrees bit for bit at
//! only ~37 % of pixels (within 5 ulp), a near-exact mean at 56-60 % (within 3 ulp). So the mean
//! is formed near-exactly, as `centre + sum w*(v - centre) / (sum w + 1)`: the float32 sums
//! then carry errors relative to the small differences only.

const RADIUS: usize = 2;
const BINS: usize = 4096;

/// REFLECT_101 index into 0..n (OpenCV's `borderInterpolate`).
fn reflect101(mut i: isize, n: usize) -> usize {
    if n == 1 {
        return 0;
    }
    let n = n as isize;
    loop {
        if i < 0 {
            i = -i;
        } else if i >= n {
            i = 2 * n - 2 - i;
        } else {
            return i as usize;
        }
    }
}

/// floor(x) for 0 <= x < 2^22, in a form that vectorises (`as i32` saturates lane by lane):
/// adding 1.5 * 2^23 rounds x - 0.5 to an integer in the low mantissa bits (0 for x = 0).
/// At an exact integer x = k the tie may give k - 1 with fraction 1, which interpolates to
/// the same table value as (k, 0).
#[inline(always)]
fn floor_small(x: f32) -> i32 {
    const MAGIC: f32 = 12_582_912.0;
    ((x - 0.5) + MAGIC).to_bits() as i32 - MAGIC.to_bits() as i32
}

crate::cpu::avx2_dispatch! {
/// Filters a row-major image of width `w` into `out`.
pub(crate) fn bilateral(src: &[f32], w: usize, sigma_color: f64, sigma_space: f64, out: &mut [f32]) {
    let (lo, hi) = src.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| (lo.min(v), hi.max(v)));
    if (hi as f64 - lo as f64).abs() < f32::EPSILON as f64 {
        out.copy_from_slice(src);
        return;
    }
    let color_coeff = -0.5 / (sigma_color * sigma_color);
    let space_coeff = -0.5 / (sigma_space * sigma_space);
    let len = (hi as f64 - lo as f64) as f32;
    let scale_index = BINS as f32 / len;
    // Bin i and i+1 side by side, so one load fetches both interpolation ends. Once a weight
    // underflows to 0 the rest of the table stays 0, as in OpenCV.
    let mut lut = Box::new([[0.0f32; 2]; BINS + 1]);
    let mut last = 1.0f32;
    for i in 0..BINS + 2 {
        let mut e = 0.0;
        if last > 0.0 {
            let v = (i as f32 / scale_index) as f64;
            e = (v * v * color_coeff).exp() as f32;
            last = e;
        }
        if i <= BINS {
            lut[i][0] = e;
        }
        if i > 0 {
            lut[i - 1][1] = e;
        }
    }
    // Half of the disc: the range weight depends only on the two values and the space weight
    // on |offset|, so the weight of pixel p towards p + o also serves p + o towards p.
    let r = RADIUS as isize;
    let mut half = Vec::new(); // (row offset >= 0, column offset, space weight)
    for dy in 0..=r {
        for dx in -r..=r {
            let d = ((dy * dy + dx * dx) as f64).sqrt();
            if d <= RADIUS as f64 && (dy > 0 || dx > 0) {
                half.push((dy as usize, dx, (d * d * space_coeff).exp() as f32));
            }
        }
    }
    let h = src.len() / w;
    let pw = w + 2 * RADIUS;
    let mut padded = vec![0.0; pw * (h + 2 * RADIUS)];
    for (py, prow) in padded.chunks_exact_mut(pw).enumerate() {
        let row = &src[reflect101(py as isize - r, h) * w..][..w];
        prow[RADIUS..RADIUS + w].copy_from_slice(row);
        for e in (0..RADIUS).chain(RADIUS + w..pw) {
            prow[e] = row[reflect101(e as isize - r, w)];
        }
    }
    let prow = |py: usize| &padded[py * pw..][..pw];
    // ring[k][py % 3][px]: weight of padded pixel (py, px) towards (py, px) + half[k], for the
    // last three rows (row offsets are at most 2). Scratch split so that all but the table
    // look-up vectorises.
    let mut ring = vec![[vec![0.0f32; pw], vec![0.0f32; pw], vec![0.0f32; pw]]; half.len()];
    let (mut bin, mut frac, mut ends) = (vec![0u32; pw], vec![0.0f32; pw], vec![[0.0f32; 2]; pw]);
    let (mut sum, mut wsum) = (vec![0.0f32; w], vec![0.0f32; w]);
    // Row py's weights are made just before the output row they complete needs them. In
    // the loop, not in a closure: this one, called three times, was not inlined and so was
    // compiled once, without AVX2, for both versions of this function (it ran on SSE2).
    for py in 0..h + RADIUS {
        for (k, &(dy, dx, space)) in half.iter().enumerate() {
            // Anchors whose partner column stays inside the padded row.
            let (a0, a1) = ((-dx).max(0) as usize, (pw as isize - dx.max(0)) as usize);
            let anchor = &prow(py)[a0..a1];
            let partner = &prow(py + dy)[a0.wrapping_add_signed(dx)..][..a1 - a0];
            let n = a1 - a0;
            for (((b, f), &p), &c) in bin[..n].iter_mut().zip(&mut frac[..n]).zip(partner).zip(anchor) {
                let alpha = (p - c).abs() * scale_index;
                let i = floor_small(alpha);
                *b = i as u32;
                *f = alpha - i as f32;
            }
            for (e, &b) in ends[..n].iter_mut().zip(&bin[..n]) {
                // min(): the index never exceeds BINS; this lets the bounds check go.
                *e = lut[(b as usize).min(BINS)];
            }
            for (wt, (&[l0, l1], &f)) in ring[k][py % 3][a0..a1].iter_mut().zip(ends.iter().zip(&frac)) {
                *wt = space * (l1 * f + l0 * (1.0 - f));
            }
        }
        let Some(y) = py.checked_sub(RADIUS) else { continue };
        let dst = &mut out[y * w..][..w];
        let centre = &prow(py)[RADIUS..][..w];
        sum.fill(0.0);
        wsum.fill(0.0);
        let mut add = |weights: &[f32], values: &[f32]| {
            for (((s, ws), (&wt, &v)), &c) in
                sum.iter_mut().zip(wsum.iter_mut()).zip(weights.iter().zip(values)).zip(centre)
            {
                *ws += wt;
                *s += wt * (v - c);
            }
        };
        for (k, &(dy, dx, _)) in half.iter().enumerate() {
            let fwd = (RADIUS as isize + dx) as usize;
            let back = (RADIUS as isize - dx) as usize;
            add(&ring[k][py % 3][RADIUS..][..w], &prow(py + dy)[fwd..][..w]);
            add(&ring[k][(py - dy) % 3][back..][..w], &prow(py - dy)[back..][..w]);
        }
        for (((d, &s), &ws), &c) in dst.iter_mut().zip(&sum).zip(&wsum).zip(centre) {
            *d = c + s / (ws + 1.0);
        }
    }
}
}

#[cfg(test)]
mod tests {
    use super::*;

    fn filter(src: &[f32], w: usize) -> Vec<f32> {
        let mut out = vec![0.0; src.len()];
        bilateral(src, w, 0.5, 2.0, &mut out);
        out
    }

    #[test]
    fn reflect101_matches_opencv() {
        let idx: Vec<usize> = (-3..8).map(|i| reflect101(i, 5)).collect();
        assert_eq!(idx, [3, 2, 1, 0, 1, 2, 3, 4, 3, 2, 1]);
    }

    #[test]
    fn floor_small_is_floor_up_to_ties() {
        for x in [0.0f32, 1e-9, 0.25, 0.5, 0.999_999_9, 1.0, 1.5, 2.0, 3.0, 4095.999, 4096.0, 4096.5] {
            let i = floor_small(x);
            let f = x - i as f32;
            let exact = x.floor();
            assert!(i as f32 == exact || (x == exact && i as f32 == exact - 1.0), "{x}: {i}");
            assert!((0.0..=1.0).contains(&f), "{x}: {f}");
        }
    }

    /// OpenCV's formulation written directly: per pixel, the 12 disc taps in row-major
    /// order, weights from the interpolated table, sums in f64.
    fn direct(src: &[f32], w: usize) -> Vec<f32> {
        let h = src.len() / w;
        let (lo, hi) = src.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), &v| (l.min(v), h.max(v)));
        let si = BINS as f32 / (hi - lo);
        let lut: Vec<f32> = (0..BINS + 2)
            .map(|i| {
                let v = (i as f32 / si) as f64;
                (-2.0 * v * v).exp() as f32
            })
            .collect();
        let at = |y: isize, x: isize| src[reflect101(y, h) * w + reflect101(x, w)];
        let mut out = vec![0.0; src.len()];
        for y in 0..h as isize {
            for x in 0..w as isize {
                let c = at(y, x);
                let (mut s, mut ws) = (c as f64, 1.0f64);
                for dy in -2isize..=2 {
                    for dx in -2isize..=2 {
                        let d2 = dy * dy + dx * dx;
                        if d2 == 0 || d2 > 4 {
                            continue;
                        }
                        let v = at(y + dy, x + dx);
                        let alpha = (v - c).abs() * si;
                        let i = alpha as usize;
                        let f = alpha - i as f32;
                        let range = lut[i + 1] * f + lut[i] * (1.0 - f);
                        let wt = ((d2 as f64 * -0.125).exp() as f32 * range) as f64;
                        s += wt * v as f64;
                        ws += wt;
                    }
                }
                out[y as usize * w + x as usize] = (s / ws) as f32;
            }
        }
        out
    }

    #[test]
    fn matches_direct_formulation() {
        // Noisy steps and a ramp, odd sizes; the borders exercise REFLECT_101.
        for (w, h) in [(23, 17), (3, 3), (40, 5)] {
            let src: Vec<f32> = (0..w * h)
                .map(|i| {
                    let (x, y) = (i % w, i / w);
                    let step = if (x + 2 * y) % 11 < 5 { 1.0 } else { 1.6 };
                    step + 0.01 * x as f32 + ((i * 7919) % 13) as f32 * 0.02
                })
                .collect();
            let got = filter(&src, w);
            let want = direct(&src, w);
            for (i, (g, d)) in got.iter().zip(&want).enumerate() {
                assert!((g - d).abs() <= 2e-6, "{w}x{h} pixel {i}: {g} vs {d}");
            }
        }
    }

    #[test]
    fn constant_image_stays_constant() {
        let src = vec![3.25f32; 40 * 30];
        assert_eq!(filter(&src, 40), src);
    }

    #[test]
    fn smooths_ripples_without_crossing_a_step() {
        // A step of 4 (8 sigma_color) with ripples in 0..0.06: each side stays in its own
        // value range (cross-step weights are ~e^-32) and the ripples lose energy.
        let w = 20;
        let ripple = |i: usize| ((i * 37) % 7) as f32 * 0.01;
        let base = |i: usize| if i % w < 10 { 1.0 } else { 5.0 };
        let src: Vec<f32> = (0..w * 20).map(|i| base(i) + ripple(i)).collect();
        let out = filter(&src, w);
        let energy = |v: &[f32]| -> f32 { v.iter().enumerate().map(|(i, &x)| (x - base(i) - 0.03).powi(2)).sum() };
        for (i, &o) in out.iter().enumerate() {
            assert!((base(i)..=base(i) + 0.06).contains(&o), "{i}: {o}");
        }
        assert!(energy(&out) < 0.5 * energy(&src));
    }
}
