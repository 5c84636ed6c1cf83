//! 5x5 median blur with OpenCV `medianBlur(ksize=5)` semantics on float32 (replicated border).
//! A median is an exact order statistic, so any exact method reproduces OpenCV bit for bit.
//!
//! Work is shared between neighbouring windows:
//! * each output row first sorts every 5-tall column once (a column serves five windows);
//! * the windows of pixels 2k and 2k+1 share four sorted columns; from those 20 values a
//!   comparator network (51 compare-exchanges) selects the order statistics 7..=12, and each
//!   pixel's median then follows from its fifth column with 11 min/max operations:
//!   rank 12 of the union of a sorted 20 (A) and a sorted 5 (E) is
//!   `min(A12, max(A11, E0), max(A10, E1), ..., max(A7, E4))`.
//!
//! The network comes from Batcher's odd-even merge sort on 32 wires, dropping comparators
//! whose outcome the column order (or the +inf padding) already implies and those that cannot
//! reach the wanted ranks; the test-only `derive_merge4` does that and a test checks that it
//! reproduces the literal list below, which is spelled out so that the compiler keeps the 20
//! values in registers. Everything runs on several pairs at once (SIMD lanes: 4, or 8 where
//! the CPU has AVX2).

use super::lanes::{LaneOps, Lanes};
/// An optimal 9-comparator sorting network for 5 values.
const SORT5: [(usize, usize); 9] = [(0, 1), (3, 4), (2, 4), (2, 3), (0, 3), (0, 2), (1, 4), (1, 3), (1, 2)];
/// Slots (`column * 5 + rank`) holding order statistics 7..=12 of four sorted columns after
/// `merge4`.
const RANK_SLOTS: [usize; 6] = [8, 5, 9, 12, 13, 14];

#[inline(always)]
fn exchange<L: LaneOps, const K: usize>(v: &mut [L; K], lo: usize, hi: usize) {
    (v[lo], v[hi]) = (v[lo].min(v[hi]), v[lo].max(v[hi]));
}

/// Defines `merge4` from a literal comparator list (also kept as `MERGE4` for the tests).
macro_rules! merge4_network {
    ($(($lo:literal, $hi:literal)),* $(,)?) => {
        #[cfg(test)]
        const MERGE4: &[(usize, usize)] = &[$(($lo, $hi)),*];
        #[inline(always)]
        fn merge4<L: LaneOps>(v: &mut [L; 20]) {
            $(exchange(v, $lo, $hi);)*
        }
    };
}

merge4_network!(
    (0, 5),
    (1, 6),
    (2, 7),
    (3, 8),
    (4, 9),
    (10, 15),
    (11, 16),
    (12, 17),
    (13, 18),
    (14, 19),
    (4, 5),
    (14, 15),
    (2, 4),
    (3, 6),
    (7, 5),
    (12, 14),
    (13, 16),
    (17, 15),
    (1, 2),
    (3, 4),
    (6, 7),
    (8, 5),
    (11, 12),
    (13, 14),
    (16, 17),
    (18, 15),
    (0, 10),
    (1, 11),
    (2, 12),
    (3, 13),
    (4, 14),
    (6, 16),
    (7, 17),
    (8, 18),
    (5, 15),
    (9, 19),
    (5, 10),
    (9, 11),
    (4, 5),
    (6, 9),
    (7, 12),
    (8, 13),
    (14, 10),
    (16, 11),
    (7, 5),
    (8, 9),
    (12, 14),
    (13, 16),
    (8, 5),
    (9, 12),
    (13, 14),
);

/// Median of a window made of the shared columns (after `merge4`) and one more sorted column.
#[inline(always)]
fn median_with<L: LaneOps>(ranks: &[L; 6], extra: &[L; 5]) -> L {
    let mut m = ranks[5];
    for i in 0..5 {
        m = m.min(ranks[4 - i].max(extra[i]));
    }
    m
}

/// `cv::medianBlur(src, 5)` for a row-major float image of width `w`.
pub(crate) fn median5(src: &[f32], w: usize, out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked just above).
        return unsafe { median5_avx2(src, w, out) };
    }
    median5_in::<Lanes>(src, w, out)
}

/// [`median5`] on eight lanes: twice the pairs per instruction.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn median5_avx2(src: &[f32], w: usize, out: &mut [f32]) {
    median5_in::<super::lanes::Lanes8>(src, w, out)
}

/// [`median5`] on `L`'s lanes (at most 8).
#[inline(always)]
fn median5_in<L: LaneOps>(src: &[f32], w: usize, out: &mut [f32]) {
    const MAX_LANES: usize = 8;
    let lanes = L::N;
    debug_assert!(lanes <= MAX_LANES);
    let h = src.len() / w;
    let pairs = w.div_ceil(2);
    // Pair chunks read up to index k + 2 + lanes - 1 of the even/odd halves.
    let half = pairs.next_multiple_of(lanes) + lanes;
    // cols[r][2 + x]: r-th smallest of column x over rows y-2..=y+2 (clamped), edge-padded;
    // even/odd: its even and odd positions, so that pair k reads index k + offset.
    let mut cols = vec![vec![0.0f32; 2 * half]; 5];
    let (mut even, mut odd) = (vec![vec![0.0f32; half]; 5], vec![vec![0.0f32; half]; 5]);
    let mut tail = [0.0f32; 2 * MAX_LANES];
    for (y, dst) in out.chunks_exact_mut(w).enumerate() {
        for (r, col) in cols.iter_mut().enumerate() {
            let yy = (y + r).saturating_sub(2).min(h - 1);
            col[2..w + 2].copy_from_slice(&src[yy * w..(yy + 1) * w]);
        }
        // Sorting the stale padding too is harmless: it is overwritten next.
        for x in (0..2 * half).step_by(lanes) {
            let mut v: [L; 5] = std::array::from_fn(|r| L::load(&cols[r], x));
            for (lo, hi) in SORT5 {
                exchange(&mut v, lo, hi);
            }
            for (col, l) in cols.iter_mut().zip(v) {
                l.store(col, x);
            }
        }
        for ((col, ev), od) in cols.iter_mut().zip(even.iter_mut()).zip(odd.iter_mut()) {
            let (first, last) = (col[2], col[w + 1]);
            col[..2].fill(first);
            col[w + 2..].fill(last);
            for m in (0..half).step_by(lanes) {
                let (e, o) = L::deinterleave(L::load(col, 2 * m), L::load(col, 2 * m + lanes));
                e.store(ev, m);
                o.store(od, m);
            }
        }
        let ev: [&[f32]; 5] = std::array::from_fn(|r| &even[r][..]);
        let od: [&[f32]; 5] = std::array::from_fn(|r| &odd[r][..]);
        for k0 in (0..pairs).step_by(lanes) {
            // Pair k covers padded columns 2k..2k+5; 2k+1..2k+4 are shared.
            let mut v = [L::load(&[0.0; MAX_LANES], 0); 20];
            for r in 0..5 {
                v[r] = L::load(od[r], k0);
                v[5 + r] = L::load(ev[r], k0 + 1);
                v[10 + r] = L::load(od[r], k0 + 1);
                v[15 + r] = L::load(ev[r], k0 + 2);
            }
            merge4(&mut v);
            let ranks = RANK_SLOTS.map(|s| v[s]);
            let left = median_with(&ranks, &std::array::from_fn(|r| L::load(ev[r], k0)));
            let right = median_with(&ranks, &std::array::from_fn(|r| L::load(od[r], k0 + 2)));
            let (lo, hi) = L::interleave(left, right);
            let x0 = 2 * k0;
            if x0 + 2 * lanes <= w {
                lo.store(dst, x0);
                hi.store(dst, x0 + lanes);
            } else {
                lo.store(&mut tail, 0);
                hi.store(&mut tail, lanes);
                dst[x0..].copy_from_slice(&tail[..w - x0]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Comparators of Batcher's odd-even merge sort on `n` wires (`n` a power of two).
    fn batcher(n: usize) -> Vec<(usize, usize)> {
        let mut out = Vec::new();
        let mut p = 1;
        while p < n {
            let mut k = p;
            while k >= 1 {
                let mut j = k % p;
                while j + k < n {
                    for i in 0..k.min(n - j - k) {
                        if (i + j) / (2 * p) == (i + j + k) / (2 * p) {
                            out.push((i + j, i + j + k));
                        }
                    }
                    j += 2 * k;
                }
                k /= 2;
            }
            p *= 2;
        }
        out
    }

    /// The network selecting order statistics 7..=12 of four sorted 5-columns (slot
    /// `column * 5 + rank`), and the slots holding them afterwards.
    fn derive_merge4() -> (Vec<(usize, usize)>, Vec<usize>) {
        const W: usize = 32;
        // Column c sits on wires 8c..8c+5; the other wires carry +inf padding.
        let mut holder: [Option<usize>; W] = [None; W];
        for c in 0..4 {
            for r in 0..5 {
                holder[8 * c + r] = Some(c * 5 + r);
            }
        }
        // le[a][b]: the value on wire a is <= the value on wire b for every admissible input.
        let mut le = [[false; W]; W];
        for a in 0..W {
            for b in 0..W {
                le[a][b] = a == b
                    || match (holder[a], holder[b]) {
                        (_, None) => true,
                        (Some(sa), Some(sb)) => sa / 5 == sb / 5 && sa < sb,
                        (None, Some(_)) => false,
                    };
            }
        }
        let mut pairs = Vec::new();
        for (i, j) in batcher(W) {
            if le[i][j] {
                continue;
            }
            if le[j][i] {
                // A certain exchange: relabel instead of computing.
                holder.swap(i, j);
                le.swap(i, j);
                for row in le.iter_mut() {
                    row.swap(i, j);
                }
                continue;
            }
            let (a, b) = (le[i], le[j]);
            for c in 0..W {
                let (ca, cb) = (le[c][i], le[c][j]);
                le[c][i] = ca && cb;
                le[c][j] = ca || cb;
                le[i][c] = a[c] || b[c];
                le[j][c] = a[c] && b[c];
            }
            le[i][i] = true;
            le[j][j] = true;
            le[i][j] = true;
            le[j][i] = false;
            // Keep the relation transitively closed so later implications are found.
            for k in 0..W {
                for x in 0..W {
                    if le[x][k] {
                        let row_k = le[k];
                        for (y, v) in le[x].iter_mut().enumerate() {
                            *v |= row_k[y];
                        }
                    }
                }
            }
            pairs.push((holder[i].unwrap(), holder[j].unwrap()));
        }
        // The padding sorts last, so rank r of the 20 real values ends on wire r.
        let slots: Vec<usize> = (7..=12).map(|r| holder[r].unwrap()).collect();
        let mut needed = [false; 20];
        for &s in &slots {
            needed[s] = true;
        }
        let mut kept = Vec::new();
        for &(lo, hi) in pairs.iter().rev() {
            if needed[lo] || needed[hi] {
                needed[lo] = true;
                needed[hi] = true;
                kept.push((lo, hi));
            }
        }
        kept.reverse();
        (kept, slots)
    }

    /// Runs a comparator list on scalar values.
    fn run(pairs: impl IntoIterator<Item = (usize, usize)>, v: &mut [u32]) {
        for (lo, hi) in pairs {
            if v[lo] > v[hi] {
                v.swap(lo, hi);
            }
        }
    }

    #[test]
    fn batcher_sorts_all_binary_inputs() {
        let net = batcher(16);
        for bits in 0u32..1 << 16 {
            let mut v: Vec<u32> = (0..16).map(|i| bits >> i & 1).collect();
            run(net.iter().copied(), &mut v);
            assert!(v.windows(2).all(|p| p[0] <= p[1]), "{bits:#x}");
        }
    }

    #[test]
    fn sort5_sorts_all_binary_inputs() {
        for bits in 0u32..32 {
            let mut v: Vec<u32> = (0..5).map(|i| bits >> i & 1).collect();
            run(SORT5, &mut v);
            assert!(v.windows(2).all(|p| p[0] <= p[1]), "{bits:#x}");
        }
    }

    /// 0-1 principle: the network is a median selector for all inputs with sorted columns
    /// iff it is one for all 0/1 inputs with sorted columns (6^5 cases: ones per column).
    #[test]
    fn spelled_out_network_is_the_derived_one() {
        assert_eq!(derive_merge4(), (MERGE4.to_vec(), RANK_SLOTS.to_vec()));
    }

    /// A sorted 0/1 column holding `ones` ones, in every lane.
    fn column(ones: usize) -> [Lanes; 5] {
        std::array::from_fn(|r| Lanes::load(&[(r >= 5 - ones) as u8 as f32; 4], 0))
    }

    fn lane0(l: Lanes) -> f32 {
        let mut v = [0.0; 4];
        l.store(&mut v, 0);
        v[0]
    }

    /// 0-1 principle: a min/max network computes an order statistic of all inputs with
    /// sorted columns iff it does so for all 0/1 inputs with sorted columns, which are
    /// given by the number of ones per column. Six columns: both pixels of a pair.
    #[test]
    fn pair_medians_are_exact_for_all_binary_inputs() {
        for case in 0..6usize.pow(6) {
            let ones: [usize; 6] = std::array::from_fn(|c| case / 6usize.pow(c as u32) % 6);
            let mut v = [Lanes::load(&[0.0; 4], 0); 20];
            for c in 0..4 {
                v[c * 5..c * 5 + 5].copy_from_slice(&column(ones[c + 1]));
            }
            merge4(&mut v);
            let shared: usize = ones[1..5].iter().sum();
            for (i, &s) in RANK_SLOTS.iter().enumerate() {
                assert_eq!(lane0(v[s]), (7 + i >= 20 - shared) as u8 as f32, "{ones:?} rank {}", 7 + i);
            }
            let ranks = RANK_SLOTS.map(|s| v[s]);
            let left = lane0(median_with(&ranks, &column(ones[0])));
            let right = lane0(median_with(&ranks, &column(ones[5])));
            assert_eq!(left, (shared + ones[0] >= 13) as u8 as f32, "{ones:?}");
            assert_eq!(right, (shared + ones[5] >= 13) as u8 as f32, "{ones:?}");
        }
    }

    /// The dispatched version: 8 lanes on a machine with AVX2.
    fn median(src: &[f32], w: usize) -> Vec<f32> {
        let mut out = vec![0.0; src.len()];
        median5(src, w, &mut out);
        out
    }

    fn brute_median(src: &[f32], w: usize) -> Vec<f32> {
        let h = src.len() / w;
        let mut out = vec![0.0; src.len()];
        for y in 0..h {
            for x in 0..w {
                let mut win = Vec::with_capacity(25);
                for dy in -2..=2isize {
                    for dx in -2..=2isize {
                        let yy = (y as isize + dy).clamp(0, h as isize - 1) as usize;
                        let xx = (x as isize + dx).clamp(0, w as isize - 1) as usize;
                        win.push(src[yy * w + xx]);
                    }
                }
                win.sort_by(f32::total_cmp);
                out[y * w + x] = win[12];
            }
        }
        out
    }

    #[test]
    fn median_of_a_known_window() {
        // Centre pixel of a 5x5 image holding 0..25 shuffled: the median is 12 wherever
        // the window is the whole image, i.e. at the centre.
        let src: Vec<f32> = (0..25).map(|i| ((i * 7) % 25) as f32).collect();
        assert_eq!(median(&src, 5)[12], 12.0);
    }

    #[test]
    fn matches_brute_force_with_replicated_border() {
        // Widths around both lane counts' chunk of 8 and 16 pixels, to exercise the tails.
        for (w, h) in [(37, 9), (1, 4), (2, 2), (8, 5), (70, 3), (15, 4), (16, 3), (17, 6), (33, 2)] {
            let src: Vec<f32> = (0..w * h).map(|i| ((i * 2654435761usize) % 1000) as f32 * 0.01 - 2.0).collect();
            let want = brute_median(&src, w);
            assert_eq!(median(&src, w), want, "{w}x{h}");
            let mut four = vec![0.0; src.len()];
            median5_in::<Lanes>(&src, w, &mut four);
            assert_eq!(four, want, "{w}x{h}, 4 lanes");
        }
    }
}
