//! Depth completion (IP-Basic, indoor constants): the reference's modified
//! `fill_in_multiscale` (reference 2.4) with `extrapolate=False` and the bilateral blur,
//! on OpenCV's float32 operator semantics. The max/min filters and medians are exact; the
//! bilateral blur agrees with the reference to a few float32 ulps (see `bilateral`).
//!
//! The output follows the reference's on-the-fly (test) path: float metres, no rounding, and
//! raw depths beyond `max_depth` that are never filled stay negative.

mod bilateral;
mod lanes;
mod median;
mod morph;

use crate::image::DepthMap;

/// Constants of the completion; `Default` is the reference's indoor setting.
#[derive(Clone, Debug, PartialEq)]
pub struct CompletionConfig {
    /// Inversion offset: valid depths d become `max_depth - d` while filling.
    pub max_depth: f32,
    /// A value counts as valid above this threshold (before and after inversion).
    pub valid_min: f32,
    /// Upper edges (inclusive) of the near and medium dilation bins, metres.
    pub near_max: f32,
    pub med_max: f32,
    /// `cv2.bilateralFilter` sigmas (diameter fixed at 5).
    pub sigma_color: f64,
    pub sigma_space: f64,
}

impl Default for CompletionConfig {
    fn default() -> Self {
        CompletionConfig {
            max_depth: 8.0,
            valid_min: 0.01,
            near_max: 1.0,
            med_max: 2.0,
            sigma_color: 0.5,
            sigma_space: 2.0,
        }
    }
}

/// Per column, the first row holding a value above `t` (0 for a column with none, as
/// numpy's argmax gives): rows above it are outside the "top mask".
fn top_rows(s: &[f32], w: usize, t: f32) -> Vec<usize> {
    let mut top = vec![usize::MAX; w];
    for (y, row) in s.chunks_exact(w).enumerate() {
        for (tp, &v) in top.iter_mut().zip(row) {
            if *tp == usize::MAX && v > t {
                *tp = y;
            }
        }
    }
    top.iter().map(|&y| if y == usize::MAX { 0 } else { y }).collect()
}

/// `s[i] = src[i]` wherever `pick(s[i], src[i])`.
fn take_where(s: &mut [f32], src: &[f32], pick: impl Fn(f32, f32) -> bool) {
    for (v, &n) in s.iter_mut().zip(src) {
        // A select rather than a branch, so that the loop vectorises.
        *v = if pick(*v, n) { n } else { *v };
    }
}

/// `s[i] = src[i]` wherever `mask[i]`.
fn take_masked(s: &mut [f32], src: &[f32], mask: &[bool]) {
    for ((v, &n), &m) in s.iter_mut().zip(src).zip(mask) {
        *v = if m { n } else { *v };
    }
}

/// Indices of the pixels inside the top mask whose value satisfies `pred`.
fn in_mask_where(s: &[f32], w: usize, top: &[usize], pred: impl Fn(f32) -> bool) -> Vec<usize> {
    let mut out = Vec::new();
    for (y, row) in s.chunks_exact(w).enumerate() {
        for (x, (&v, &tp)) in row.iter().zip(top).enumerate() {
            if y >= tp && pred(v) {
                out.push(y * w + x);
            }
        }
    }
    out
}

/// Fills holes in a depth map (metres, 0 = missing) as the reference does.
pub fn complete_depth(depth: &DepthMap, cfg: &CompletionConfig) -> DepthMap {
    let (w, h) = (depth.width, depth.height);
    let t = cfg.valid_min;
    if w == 0 || h == 0 {
        return depth.clone();
    }
    let raw = &depth.data;
    let (mut a, mut b, mut c) = (vec![0.0; w * h], vec![0.0; w * h], vec![0.0; w * h]);
    // 1-2. Invert valid depths so that nearer surfaces win the max filters below.
    let mut s: Vec<f32> = raw.iter().map(|&d| if d > t { cfg.max_depth - d } else { d }).collect();
    // 3. Dilate each depth bin with its own cross; compose far, then med, then near.
    let bins = [(cfg.med_max, f32::INFINITY, 1), (cfg.near_max, cfg.med_max, 2), (t, cfg.near_max, 3)];
    for (lo, hi, arm) in bins {
        let mut any = false;
        for (bv, &d) in a.iter_mut().zip(raw) {
            let inside = d > lo && d <= hi;
            *bv = if inside { cfg.max_depth - d } else { 0.0 };
            any |= inside;
        }
        // An empty bin dilates to zeros, which never pass the threshold.
        if any {
            morph::dilate_cross(&a, w, arm, &mut b, &mut c);
            take_where(&mut s, &c, |_, n| n > t);
        }
    }
    // 4. Small hole closure.
    morph::close_square(&mut s, w, 2, &mut a, &mut b);
    // 5. Median at valid pixels.
    median::median5(&s, w, &mut a);
    take_where(&mut s, &a, |v, _| v > t);
    // 6-7. Fill empty pixels below each column's first valid one from a 9x9 dilation.
    let top = top_rows(&s, w, t);
    let empty = in_mask_where(&s, w, &top, |v| v <= t);
    morph::fill_from_dilation(&mut s, w, 4, &mut a, &empty);
    // 8-9. New top mask (no extrapolation), then six masked 5x5 dilations of empty pixels.
    // Only the empty pixels change, so their list is kept and shrunk; once an iteration
    // changes nothing, the remaining ones would not either.
    let top = top_rows(&s, w, t);
    let mut empty = in_mask_where(&s, w, &top, |v| v < t);
    for _ in 0..6 {
        if empty.is_empty() || !morph::fill_from_dilation(&mut s, w, 2, &mut a, &empty) {
            break;
        }
        empty.retain(|&i| s[i] < t);
    }
    // 10-11. Median, then bilateral blur, both written at the valid in-mask pixels.
    let mut mask = vec![false; w * h];
    for (y, (mrow, row)) in mask.chunks_exact_mut(w).zip(s.chunks_exact(w)).enumerate() {
        for ((m, &v), &tp) in mrow.iter_mut().zip(row).zip(&top) {
            *m = y >= tp && v > t;
        }
    }
    median::median5(&s, w, &mut a);
    take_masked(&mut s, &a, &mask);
    bilateral::bilateral(&s, w, cfg.sigma_color, cfg.sigma_space, &mut a);
    take_masked(&mut s, &a, &mask);
    // 12. Back to depth.
    for v in s.iter_mut() {
        if *v > t {
            *v = cfg.max_depth - *v;
        }
    }
    DepthMap { width: w, height: h, data: s }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map(w: usize, h: usize, f: impl Fn(usize, usize) -> f32) -> DepthMap {
        DepthMap { width: w, height: h, data: (0..w * h).map(|i| f(i % w, i / w)).collect() }
    }

    #[test]
    fn single_hole_in_flat_patch_is_filled_with_the_patch_value() {
        let d = map(24, 20, |x, y| if (x, y) == (11, 9) { 0.0 } else { 1.5 });
        let out = complete_depth(&d, &CompletionConfig::default());
        assert!(out.data.iter().all(|&v| v == 1.5), "{:?}", out.data.iter().find(|&&v| v != 1.5));
    }

    #[test]
    fn rows_above_the_first_valid_pixel_stay_empty() {
        // Nothing in the top 6 rows. The far-bin cross (arm 1) fills row 5, the closing does
        // not reach further up, and the top mask then keeps rows 0-4 out of every later fill.
        let d = map(16, 16, |_, y| if y < 6 { 0.0 } else { 2.5 });
        let out = complete_depth(&d, &CompletionConfig::default());
        for (i, &v) in out.data.iter().enumerate() {
            let y = i / 16;
            if y < 5 {
                assert_eq!(v, 0.0, "row {y}");
            } else {
                // The bilateral blur sees the empty rows, so the value is not bit-exact.
                assert!((v - 2.5).abs() < 1e-6, "row {y}: {v}");
            }
        }
    }

    #[test]
    fn top_mask_uses_argmax_semantics() {
        let (w, t) = (3, 0.01);
        let s = [0.0, 5.0, 0.0, 0.0, 5.0, 0.0, 5.0, 0.0, 0.0];
        assert_eq!(top_rows(&s, w, t), [2, 0, 0]);
    }

    #[test]
    fn depth_beyond_max_depth_counts_as_empty() {
        // An isolated 9 m reading inverts to -1 m: no dilation picks it up, the hole around
        // it is filled from the surrounding 3 m wall, and the pixel itself is overwritten.
        let d = map(20, 20, |x, y| match (x, y) {
            (10, 10) => 9.0,
            (9..=11, 9..=11) => 0.0,
            _ => 3.0,
        });
        let out = complete_depth(&d, &CompletionConfig::default());
        assert!(out.data.iter().all(|&v| v == 3.0));
        // A map with only far readings stays untouched (and negative) in the on-the-fly path.
        let far = map(8, 8, |_, _| 9.0);
        let out = complete_depth(&far, &CompletionConfig::default());
        assert!(out.data.iter().all(|&v| v == -1.0));
    }

    /// Property: on a hole-free map every stage is a local order statistic (dilation,
    /// closing, medians) or a convex combination (bilateral) over a window; for a map in the
    /// medium bin the supports add up to Chebyshev radius 2 (cross) + 4 (closing) + 2 + 2
    /// (medians) + 2 (bilateral) = 12. So each output lies within the input's value range over
    /// that window (up to float rounding of the bilateral, 1e-6), and on a gentle surface
    /// (slopes 2 and 1.5 mm/px, 1.6 mm ripple) no value moves by more than
    /// 12 * 3.5 mm + 1.6 mm = 43.6 mm, the typical change being a few mm.
    #[test]
    fn smooth_valid_map_keeps_its_values() {
        let (w, h) = (64, 48);
        let d = map(w, h, |x, y| 1.2 + 0.002 * x as f32 + 0.0015 * y as f32 + 0.0004 * ((x * 13 + y * 7) % 5) as f32);
        let out = complete_depth(&d, &CompletionConfig::default());
        let r = 12;
        let mut changes = Vec::new();
        for y in 0..h {
            for x in 0..w {
                let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
                for yy in y.saturating_sub(r)..(y + r + 1).min(h) {
                    for xx in x.saturating_sub(r)..(x + r + 1).min(w) {
                        lo = lo.min(d.at(xx, yy));
                        hi = hi.max(d.at(xx, yy));
                    }
                }
                let v = out.at(x, y);
                assert!(v >= lo - 1e-6 && v <= hi + 1e-6, "({x},{y}): {v} not in [{lo}, {hi}]");
                changes.push((v - d.at(x, y)).abs());
            }
        }
        changes.sort_by(f32::total_cmp);
        assert!(changes[changes.len() - 1] < 0.0436, "max change {}", changes[changes.len() - 1]);
        assert!(changes[changes.len() / 2] < 0.005, "median change {}", changes[changes.len() / 2]);
    }
}
