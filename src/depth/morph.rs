//! Max/min filters with OpenCV `dilate`/`erode` semantics on float32: the extreme over the
//! kernel support, pixels outside the image ignored.
//!
//! Edge replication is used to implement "ignored": a replicated edge pixel already lies in
//! the (row- or column-aligned) window, so it can never change a max or a min.

/// The reduction of a morphological filter.
pub(crate) trait Extreme {
    fn pick(a: f32, b: f32) -> f32;
}

/// Dilation.
pub(crate) struct Max;
/// Erosion.
pub(crate) struct Min;

// Plain comparisons rather than f32::max/min: the data hold no NaN, and these lower to
// single SIMD instructions.
impl Extreme for Max {
    #[inline(always)]
    fn pick(a: f32, b: f32) -> f32 {
        if a > b {
            a
        } else {
            b
        }
    }
}

impl Extreme for Min {
    #[inline(always)]
    fn pick(a: f32, b: f32) -> f32 {
        if a < b {
            a
        } else {
            b
        }
    }
}

/// One row of `along_rows`; `pad` is scratch of length w + 2r.
fn filter_row<E: Extreme>(row: &[f32], r: usize, pad: &mut [f32], dst: &mut [f32]) {
    let w = row.len();
    pad[..r].fill(row[0]);
    pad[r..r + w].copy_from_slice(row);
    pad[r + w..].fill(row[w - 1]);
    dst.copy_from_slice(&pad[..w]);
    for d in 1..=2 * r {
        for (o, &v) in dst.iter_mut().zip(&pad[d..d + w]) {
            *o = E::pick(*o, v);
        }
    }
}

/// 1-D filter along rows over x-r..=x+r.
pub(crate) fn along_rows<E: Extreme>(src: &[f32], w: usize, r: usize, out: &mut [f32]) {
    let mut pad = vec![0.0; w + 2 * r];
    for (row, dst) in src.chunks_exact(w).zip(out.chunks_exact_mut(w)) {
        filter_row::<E>(row, r, &mut pad, dst);
    }
}

/// 1-D filter along columns over y-r..=y+r.
pub(crate) fn along_cols<E: Extreme>(src: &[f32], w: usize, r: usize, out: &mut [f32]) {
    let h = src.len() / w;
    let row = |y: usize| &src[y * w..(y + 1) * w];
    for (y, dst) in out.chunks_exact_mut(w).enumerate() {
        let (lo, hi) = (y.saturating_sub(r), (y + r).min(h - 1));
        dst.copy_from_slice(row(lo));
        for yy in lo + 1..=hi {
            for (o, &v) in dst.iter_mut().zip(row(yy)) {
                *o = E::pick(*o, v);
            }
        }
    }
}

/// Full (2r+1)x(2r+1) square kernel, separably (`tmp` holds the row pass).
pub(crate) fn square<E: Extreme>(src: &[f32], w: usize, r: usize, tmp: &mut [f32], out: &mut [f32]) {
    along_rows::<E>(src, w, r, tmp);
    along_cols::<E>(tmp, w, r, out);
}

/// "+"-shaped kernel of arm length `arm` (CROSS_3/5/7 for arm 1/2/3): the max of the
/// horizontal and the vertical 1-D dilations.
pub(crate) fn dilate_cross(src: &[f32], w: usize, arm: usize, tmp: &mut [f32], out: &mut [f32]) {
    along_rows::<Max>(src, w, arm, out);
    along_cols::<Max>(src, w, arm, tmp);
    for (o, &v) in out.iter_mut().zip(tmp.iter()) {
        *o = Max::pick(*o, v);
    }
}

/// MORPH_CLOSE with a full square kernel, in place: dilate, then erode.
pub(crate) fn close_square(s: &mut [f32], w: usize, r: usize, tmp: &mut [f32], tmp2: &mut [f32]) {
    square::<Max>(s, w, r, tmp, tmp2);
    square::<Min>(tmp2, w, r, tmp, s);
}

/// Replaces `s` at the listed pixels (ascending) by the max over their (2r+1)x(2r+1) windows
/// (outside ignored), all windows read before any replacement: `s[m] = cv2.dilate(s, FULL)[m]`.
/// Separable, but only the rows near listed pixels get a row pass (into `row_max`) and only
/// the listed pixels a column pass. Returns whether any value changed.
pub(crate) fn fill_from_dilation(s: &mut [f32], w: usize, r: usize, row_max: &mut [f32], at: &[usize]) -> bool {
    let h = s.len() / w;
    let window = |i: usize| (i / w).saturating_sub(r)..=(i / w + r).min(h - 1);
    let mut pad = vec![0.0; w + 2 * r];
    let mut next_row = 0; // rows before this one already have their row pass
    for &i in at {
        for y in (*window(i).start()).max(next_row)..=*window(i).end() {
            filter_row::<Max>(&s[y * w..][..w], r, &mut pad, &mut row_max[y * w..][..w]);
            next_row = y + 1;
        }
    }
    let mut changed = false;
    for &i in at {
        let m = window(i).map(|y| row_max[y * w + i % w]).fold(f32::NEG_INFINITY, Max::pick);
        changed |= m != s[i];
        s[i] = m;
    }
    changed
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Brute-force reference: extreme over an arbitrary kernel mask, outside ignored.
    fn brute(src: &[f32], w: usize, kernel: &[&str], max: bool) -> Vec<f32> {
        let h = src.len() / w;
        let (kh, kw) = (kernel.len() as isize, kernel[0].len() as isize);
        let mut out = vec![0.0; src.len()];
        for y in 0..h as isize {
            for x in 0..w as isize {
                let mut best = if max { f32::NEG_INFINITY } else { f32::INFINITY };
                for (ky, krow) in kernel.iter().enumerate() {
                    for (kx, c) in krow.bytes().enumerate() {
                        let (yy, xx) = (y + ky as isize - kh / 2, x + kx as isize - kw / 2);
                        if c == b'1' && yy >= 0 && xx >= 0 && yy < h as isize && xx < w as isize {
                            let v = src[yy as usize * w + xx as usize];
                            best = if max { best.max(v) } else { best.min(v) };
                        }
                    }
                }
                out[y as usize * w + x as usize] = best;
            }
        }
        out
    }

    fn noise(n: usize) -> Vec<f32> {
        (0..n).map(|i| ((i * 7919 + 13) % 101) as f32 * 0.1 - 3.0).collect()
    }

    fn cross(src: &[f32], w: usize, arm: usize) -> Vec<f32> {
        let (mut tmp, mut out) = (vec![0.0; src.len()], vec![0.0; src.len()]);
        dilate_cross(src, w, arm, &mut tmp, &mut out);
        out
    }

    fn sq<E: Extreme>(src: &[f32], w: usize, r: usize) -> Vec<f32> {
        let (mut tmp, mut out) = (vec![0.0; src.len()], vec![0.0; src.len()]);
        square::<E>(src, w, r, &mut tmp, &mut out);
        out
    }

    #[test]
    fn single_pixel_dilated_by_cross5_is_the_cross() {
        let (w, h) = (9, 8);
        let mut src = vec![0.0; w * h];
        src[4 * w + 4] = 2.5;
        let out = cross(&src, w, 2);
        for y in 0..h {
            for x in 0..w {
                let on_cross = (y == 4 && x.abs_diff(4) <= 2) || (x == 4 && y.abs_diff(4) <= 2);
                assert_eq!(out[y * w + x], if on_cross { 2.5 } else { 0.0 }, "({x},{y})");
            }
        }
    }

    #[test]
    fn filters_match_brute_force_including_borders() {
        let w = 13;
        let src = noise(w * 11);
        let cross7 = ["0001000", "0001000", "0001000", "1111111", "0001000", "0001000", "0001000"];
        assert_eq!(cross(&src, w, 3), brute(&src, w, &cross7, true));
        let full5 = ["11111"; 5];
        assert_eq!(sq::<Max>(&src, w, 2), brute(&src, w, &full5, true));
        assert_eq!(sq::<Min>(&src, w, 2), brute(&src, w, &full5, false));
        let full9 = ["111111111"; 9];
        assert_eq!(sq::<Max>(&src, w, 4), brute(&src, w, &full9, true));
        let dilated = brute(&src, w, &full5, true);
        let mut closed = src.clone();
        let (mut t1, mut t2) = (vec![0.0; src.len()], vec![0.0; src.len()]);
        close_square(&mut closed, w, 2, &mut t1, &mut t2);
        assert_eq!(closed, brute(&dilated, w, &full5, false));
        // Kernels larger than the image.
        assert_eq!(sq::<Max>(&src[..3 * w], w, 4), brute(&src[..3 * w], w, &full9, true));
    }

    #[test]
    fn masked_fill_reads_the_unfilled_image() {
        let w = 13;
        let src = noise(w * 11);
        let full9 = ["111111111"; 9];
        let dilated = brute(&src, w, &full9, true);
        let mut s = src.clone();
        let mut row_max = vec![0.0; src.len()];
        let at: Vec<usize> = (0..src.len()).filter(|i| (i % w + i / w) % 3 == 0 && src[*i] < 1.0).collect();
        assert!(fill_from_dilation(&mut s, w, 4, &mut row_max, &at));
        for i in 0..src.len() {
            let expect = if at.contains(&i) { dilated[i] } else { src[i] };
            assert_eq!(s[i], expect, "{i}");
        }
        assert!(!fill_from_dilation(&mut s, w, 4, &mut row_max, &[]));
    }
}
