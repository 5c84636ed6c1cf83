//! Exact 2-nearest neighbours of L2-normalised descriptors in both directions, with the
//! reference's numbers (pytorch3d `knn_points`, CPU): squared distances summed over the
//! dimensions in order in f32, and the two smallest by (distance, index).
//!
//! The brute force is O(N0·N1·D), so it runs in two passes:
//! 1. One blocked dot-product scan of all pairs (a register-tiled micro-kernel, AVX-512 where
//!    the CPU has it) keeps, for every row of view 0 and every column of view 1, the 3
//!    largest dot products. Tiles fold into running thresholds and only the rare lanes above
//!    a threshold leave the registers, so the N0 x N1 matrix never exists.
//! 2. Per query, the exact reference distance of the 3 candidates picks the 2 nearest. A
//!    rounding bound on the dot products then certifies that no other point can beat the
//!    second one; when it cannot (near ties), that query falls back to an exact scan.
//!
//! So the output equals the reference brute force whatever the kernel's summation order.

use rayon::prelude::*;

/// Rows per micro-tile (register blocking of the dot-product kernel).
const MR: usize = 8;
/// Columns per micro-tile and per packed panel: two AVX-512 registers.
const NR: usize = 32;
/// Rows per cache block: the block (16 KB at D = 32) stays in L1 while the panels stream by.
const RB: usize = 16 * MR;

/// The two nearest neighbours of every query, nearest first.
#[derive(Clone, Debug, PartialEq)]
pub struct Knn2 {
    pub idx: Vec<[u32; 2]>,
    pub sqdist: Vec<[f32; 2]>,
}

/// kNN (K = 2) of view 0's descriptors among view 1's and of view 1's among view 0's, from
/// one scan. `f0`, `f1`: row-major N x `dim`, normalised here as the reference does.
/// Descriptors are assumed finite. Panics unless both views have at least 2 points.
pub fn knn2_both(f0: &[f32], f1: &[f32], dim: usize) -> (Knn2, Knn2) {
    knn2_both_with(Kernel::detect(), f0, f1, dim)
}

fn knn2_both_with(kernel: Kernel, f0: &[f32], f1: &[f32], dim: usize) -> (Knn2, Knn2) {
    assert!(
        dim > 0 && f0.len().is_multiple_of(dim) && f1.len().is_multiple_of(dim),
        "descriptor buffers are not N x {dim}"
    );
    let (a, b) = (Side::new(f0, dim), Side::new(f1, dim));
    assert!(a.n >= 2 && b.n >= 2, "kNN with K = 2 needs 2 points per view ({} and {})", a.n, b.n);
    let (rows, cols) = scan(kernel, &a, &b);
    (finish(&a, &b, &rows), finish(&b, &a, &cols))
}

/// torch's `norm(dim=-1)` on its AVX2 CPU path (the golden's): 8 lane accumulators of fused
/// multiply-adds, the lanes then summed in order. Matched bit for bit on the golden at D = 32;
/// the tail (D not a multiple of 8) follows the same scheme unverified.
fn torch_norm(x: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let chunks = x.chunks_exact(8);
    let tail = chunks.remainder();
    for ch in chunks {
        for l in 0..8 {
            acc[l] = ch[l].mul_add(ch[l], acc[l]);
        }
    }
    let mut s = acc.iter().skip(1).fold(acc[0], |s, &v| s + v);
    for &v in tail {
        s = v.mul_add(v, s);
    }
    s.sqrt()
}

/// One view's normalised descriptors in the two layouts the scans read.
struct Side {
    n: usize,
    dim: usize,
    /// Row-major, padded to a multiple of RB rows with NaN (NaN lanes never pass a threshold).
    rows: Vec<f32>,
    /// Panels of NR points, dimension-major inside a panel (`[k * NR + c]`), NaN-padded.
    panels: Vec<f32>,
    /// Squared norms (f64) and their range, for the certificate.
    norm2: Vec<f64>,
    norm2_min: f64,
    norm2_max: f64,
}

impl Side {
    fn new(f: &[f32], dim: usize) -> Self {
        let n = f.len() / dim;
        let mut rows = vec![f32::NAN; n.div_ceil(RB) * RB * dim];
        rows.par_chunks_mut(dim).zip(f.par_chunks(dim)).for_each(|(out, x)| {
            let norm = torch_norm(x).max(1e-9);
            for (o, &v) in out.iter_mut().zip(x) {
                *o = v / norm;
            }
        });
        let mut panels = vec![f32::NAN; n.div_ceil(NR) * NR * dim];
        for (p, panel) in panels.chunks_exact_mut(dim * NR).enumerate() {
            for c in 0..NR.min(n - p * NR) {
                let x = &rows[(p * NR + c) * dim..][..dim];
                for (k, &v) in x.iter().enumerate() {
                    panel[k * NR + c] = v;
                }
            }
        }
        let norm2: Vec<f64> =
            rows[..n * dim].chunks_exact(dim).map(|x| x.iter().map(|&v| v as f64 * v as f64).sum()).collect();
        let norm2_min = norm2.iter().copied().fold(f64::INFINITY, f64::min);
        let norm2_max = norm2.iter().copied().fold(0.0, f64::max);
        Side { n, dim, rows, panels, norm2, norm2_min, norm2_max }
    }

    fn row(&self, i: usize) -> &[f32] {
        &self.rows[i * self.dim..][..self.dim]
    }
}

/// The 3 largest dot products seen for one point, descending; empty slots hold -inf.
#[derive(Clone, Copy, Debug)]
struct Top3 {
    dot: [f32; 3],
    idx: [u32; 3],
}

impl Top3 {
    const EMPTY: Top3 = Top3 { dot: [f32::NEG_INFINITY; 3], idx: [u32::MAX; 3] };

    /// Inserts `v` if it beats the third (ties keep the incumbent): a compare-exchange chain
    /// down the list. Branch-free, since whether a flagged lane enters a list is unpredictable
    /// and mispredictions dominated the fold.
    #[inline(always)]
    fn offer(&mut self, v: f32, j: u32) {
        use std::hint::select_unpredictable as pick;
        let (mut v, mut j) = (v, j);
        for s in 0..3 {
            let beats = v > self.dot[s];
            let (d, i) = (self.dot[s], self.idx[s]);
            self.dot[s] = pick(beats, v, d);
            self.idx[s] = pick(beats, j, i);
            v = pick(beats, d, v);
            j = pick(beats, i, j);
        }
    }
}

/// Per-column candidates of one scan worker, with the thresholds the kernel compares against
/// kept contiguous for vector loads.
struct Columns {
    thr: Vec<f32>,
    top: Vec<Top3>,
}

impl Columns {
    fn new(n_padded: usize) -> Self {
        Columns { thr: vec![f32::NEG_INFINITY; n_padded], top: vec![Top3::EMPTY; n_padded] }
    }

    #[inline(always)]
    fn offer(&mut self, j: usize, v: f32, i: u32) {
        self.top[j].offer(v, i);
        self.thr[j] = self.top[j].dot[2];
    }

    /// Union of two workers' lists: whatever either list dropped has a dot product at or below
    /// the merged third, which is all the certificate needs.
    fn merge(mut self, other: Columns) -> Columns {
        for (j, t) in other.top.iter().enumerate() {
            for s in 0..3 {
                self.offer(j, t.dot[s], t.idx[s]);
            }
        }
        self
    }
}

/// Computes the MR x NR dot products of `a` (MR rows, row-major) with one panel, flags per row
/// the lanes above min(row threshold, column threshold) and, for rows with a flag, writes the
/// dots to `out`. Returns whether anything was flagged. Unsafe: the CPU must have the
/// kernel's features (guaranteed by `Kernel::tile`).
type TileFn = unsafe fn(&[f32], usize, &[f32], &[f32; MR], &[f32; NR], &mut [[f32; NR]; MR], &mut [u32; MR]) -> bool;

/// Which dot-product micro-kernel the CPU can run.
type Kernel = crate::cpu::Simd;

impl Kernel {
    fn tile(self) -> TileFn {
        match self {
            Kernel::Portable => tile_portable,
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2 => {
                assert!(std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma"));
                tile_avx2
            }
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx512 => {
                assert!(std::arch::is_x86_feature_detected!("avx512f"));
                tile_avx512
            }
        }
    }
}

/// Plain Rust; the compiler vectorises it for the target at hand (SSE2 by default, AVX2 in
/// `tile_avx2`). `FUSED` only where FMA is enabled: elsewhere `mul_add` is a library call.
#[inline(always)]
fn tile_generic<const FUSED: bool>(
    a: &[f32],
    dim: usize,
    panel: &[f32],
    row_thr: &[f32; MR],
    col_thr: &[f32; NR],
    out: &mut [[f32; NR]; MR],
    masks: &mut [u32; MR],
) -> bool {
    let mut any = 0;
    for r in 0..MR {
        let mut acc = [0f32; NR];
        for (&av, b) in a[r * dim..][..dim].iter().zip(panel.chunks_exact(NR)) {
            for c in 0..NR {
                acc[c] = if FUSED { av.mul_add(b[c], acc[c]) } else { acc[c] + av * b[c] };
            }
        }
        let mut m = 0u32;
        for c in 0..NR {
            m |= ((acc[c] > row_thr[r].min(col_thr[c])) as u32) << c;
        }
        masks[r] = m;
        any |= m;
        out[r] = acc;
    }
    any != 0
}

unsafe fn tile_portable(
    a: &[f32],
    dim: usize,
    panel: &[f32],
    row_thr: &[f32; MR],
    col_thr: &[f32; NR],
    out: &mut [[f32; NR]; MR],
    masks: &mut [u32; MR],
) -> bool {
    tile_generic::<false>(a, dim, panel, row_thr, col_thr, out, masks)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn tile_avx2(
    a: &[f32],
    dim: usize,
    panel: &[f32],
    row_thr: &[f32; MR],
    col_thr: &[f32; NR],
    out: &mut [[f32; NR]; MR],
    masks: &mut [u32; MR],
) -> bool {
    tile_generic::<true>(a, dim, panel, row_thr, col_thr, out, masks)
}

/// 8 rows x 32 columns in 16 zmm accumulators; the row values are broadcast from memory.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn tile_avx512(
    a: &[f32],
    dim: usize,
    panel: &[f32],
    row_thr: &[f32; MR],
    col_thr: &[f32; NR],
    out: &mut [[f32; NR]; MR],
    masks: &mut [u32; MR],
) -> bool {
    use std::arch::x86_64::*;
    assert!(a.len() >= MR * dim && panel.len() >= NR * dim);
    let (a, panel) = (a.as_ptr(), panel.as_ptr());
    let mut acc = [[_mm512_setzero_ps(); 2]; MR];
    for k in 0..dim {
        let b0 = _mm512_loadu_ps(panel.add(k * NR));
        let b1 = _mm512_loadu_ps(panel.add(k * NR + 16));
        for (r, acc) in acc.iter_mut().enumerate() {
            let av = _mm512_set1_ps(*a.add(r * dim + k));
            acc[0] = _mm512_fmadd_ps(av, b0, acc[0]);
            acc[1] = _mm512_fmadd_ps(av, b1, acc[1]);
        }
    }
    let u0 = _mm512_loadu_ps(col_thr.as_ptr());
    let u1 = _mm512_loadu_ps(col_thr.as_ptr().add(16));
    let mut any = 0;
    for r in 0..MR {
        let t = _mm512_set1_ps(row_thr[r]);
        let m0 = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(acc[r][0], _mm512_min_ps(t, u0)) as u32;
        let m1 = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(acc[r][1], _mm512_min_ps(t, u1)) as u32;
        let m = m0 | (m1 << 16);
        masks[r] = m;
        any |= m;
        if m != 0 {
            _mm512_storeu_ps(out[r].as_mut_ptr(), acc[r][0]);
            _mm512_storeu_ps(out[r].as_mut_ptr().add(16), acc[r][1]);
        }
    }
    any != 0
}

/// Pass 1: row candidates (view 0 -> 1) and column candidates (view 1 -> 0) of all pairs.
/// Parallel over contiguous row ranges; each worker keeps its own column lists, merged after.
fn scan(kernel: Kernel, a: &Side, b: &Side) -> (Vec<Top3>, Vec<Top3>) {
    let tile = kernel.tile();
    let n_padded = a.rows.len() / a.dim;
    let blocks = n_padded / RB;
    // A few ranges per thread balance the load; each extra one costs a column-list warm-up.
    let per_range = blocks.div_ceil(2 * rayon::current_num_threads()).max(1) * RB;
    let mut rows = vec![Top3::EMPTY; n_padded];
    let cols = rows
        .par_chunks_mut(per_range)
        .enumerate()
        .map(|(part, rows)| {
            let mut cols = Columns::new(b.panels.len() / b.dim);
            for (blk, rows) in rows.chunks_mut(RB).enumerate() {
                scan_block(tile, a, b, part * per_range + blk * RB, rows, &mut cols);
            }
            cols
        })
        .reduce_with(Columns::merge)
        .expect("at least one row block");
    rows.truncate(a.n);
    let mut cols = cols.top;
    cols.truncate(b.n);
    (rows, cols)
}

/// One RB-row block against every panel of `b`, panel-major so each panel is reused by all
/// the block's tiles while it is in L1.
fn scan_block(tile: TileFn, a: &Side, b: &Side, i0: usize, rows: &mut [Top3], cols: &mut Columns) {
    let dim = a.dim;
    let mut row_thr: Vec<f32> = rows.iter().map(|t| t.dot[2]).collect();
    let mut out = [[0f32; NR]; MR];
    let mut masks = [0u32; MR];
    for (p, panel) in b.panels.chunks_exact(dim * NR).enumerate() {
        let j0 = p * NR;
        for t in (0..rows.len()).step_by(MR) {
            let a_tile = &a.rows[(i0 + t) * dim..][..MR * dim];
            let thr: &[f32; MR] = row_thr[t..t + MR].try_into().unwrap();
            let col_thr: &[f32; NR] = cols.thr[j0..j0 + NR].try_into().unwrap();
            // SAFETY: `tile` comes from `Kernel::tile`, which checked the CPU features.
            if !unsafe { tile(a_tile, dim, panel, thr, col_thr, &mut out, &mut masks) } {
                continue;
            }
            for r in (0..MR).filter(|&r| masks[r] != 0) {
                // The row's list stays in registers across its lanes.
                let (mut row, i) = (rows[t + r], (i0 + t + r) as u32);
                let mut m = masks[r];
                while m != 0 {
                    let c = m.trailing_zeros() as usize;
                    m &= m - 1;
                    row.offer(out[r][c], (j0 + c) as u32);
                    cols.offer(j0 + c, out[r][c], i);
                }
                rows[t + r] = row;
                row_thr[t + r] = row.dot[2];
            }
        }
    }
}

/// The reference's distance: differences squared and summed in dimension order, f32, unfused.
fn sqdist(x: &[f32], y: &[f32]) -> f32 {
    x.iter().zip(y).fold(0.0, |s, (&a, &b)| {
        let d = a - b;
        s + d * d
    })
}

/// Pass 2 for every query of `q` among the points of `t`.
fn finish(q: &Side, t: &Side, cands: &[Top3]) -> Knn2 {
    let (idx, sqdist) = (0..q.n).into_par_iter().map(|i| nearest2(q, i, t, &cands[i])).unzip();
    Knn2 { idx, sqdist }
}

fn nearest2(q: &Side, i: usize, t: &Side, c: &Top3) -> ([u32; 2], [f32; 2]) {
    let x = q.row(i);
    if c.dot[2] > f32::NEG_INFINITY {
        let mut e = c.idx.map(|j| (sqdist(x, t.row(j as usize)), j));
        e.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        if certified(q.norm2[i], t, c.dot[2], e[1].0) {
            return ([e[0].1, e[1].1], [e[0].0, e[1].0]);
        }
    }
    exact_scan(x, t)
}

/// Whether every point outside the 3 candidates (all with a computed dot product <= `dot3`)
/// has a computed distance strictly above `second`. Standard error bounds (u = 2^-24):
/// a computed dot product is within γ_D·‖x‖‖y‖ of the true one in any summation order, and
/// the reference's computed distance is at least (1 − γ_{D+2}) times the true one.
fn certified(x_norm2: f64, t: &Side, dot3: f32, second: f32) -> bool {
    let u = f32::EPSILON as f64 / 2.0;
    let gamma = |n: f64| n * u / (1.0 - n * u);
    let d = t.dim as f64;
    let dot_max = dot3 as f64 + gamma(d) * (x_norm2 * t.norm2_max).sqrt();
    let lower = (x_norm2 + t.norm2_min - 2.0 * dot_max) * (1.0 - gamma(d + 2.0));
    lower > second as f64
}

/// The reference brute force for one query: the two smallest (distance, index), scanning the
/// points in order (a later point must be strictly nearer to replace one).
fn exact_scan(x: &[f32], t: &Side) -> ([u32; 2], [f32; 2]) {
    let mut best = [(f32::INFINITY, u32::MAX); 2];
    for (p, panel) in t.panels.chunks_exact(t.dim * NR).enumerate() {
        // Lanes are points, each summing its dimensions in order: the reference's rounding.
        let mut d2 = [0f32; NR];
        for (&xv, y) in x.iter().zip(panel.chunks_exact(NR)) {
            for c in 0..NR {
                let d = xv - y[c];
                d2[c] += d * d;
            }
        }
        for (c, &d) in d2.iter().enumerate().take(t.n - p * NR) {
            if d < best[1].0 {
                let j = (p * NR + c) as u32;
                best[1] = if d < best[0].0 { std::mem::replace(&mut best[0], (d, j)) } else { (d, j) };
            }
        }
    }
    ([best[0].1, best[1].1], [best[0].0, best[1].0])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    fn gaussian(rng: &mut Rng, n: usize, dim: usize) -> Vec<f32> {
        (0..n * dim).map(|_| rng.normal() as f32).collect()
    }

    fn brute_force(q: &Side, t: &Side) -> Knn2 {
        let (idx, sqdist) = (0..q.n).map(|i| exact_scan(q.row(i), t)).unzip();
        Knn2 { idx, sqdist }
    }

    fn kernels() -> Vec<Kernel> {
        let mut k = vec![Kernel::Portable];
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                k.push(Kernel::Avx2);
            }
            if std::arch::is_x86_feature_detected!("avx512f") {
                k.push(Kernel::Avx512);
            }
        }
        k
    }

    #[test]
    fn equals_brute_force_with_ragged_sizes_duplicates_and_every_kernel() {
        let mut rng = Rng::new(11);
        for (n0, n1, dim) in [(2, 3, 5), (37, 300, 32), (300, 129, 16), (257, 260, 32)] {
            let f0 = gaussian(&mut rng, n0, dim);
            let mut f1 = gaussian(&mut rng, n1, dim);
            // Exact duplicates and near-duplicates create tied and certificate-failing queries.
            for r in 0..n1 / 4 {
                let src = rng.below(n0 as u64) as usize;
                let scale = if r % 2 == 0 { 1.0 } else { 1.0 + 1e-7 };
                for k in 0..dim {
                    f1[r * dim + k] = f0[src * dim + k] * scale;
                }
            }
            f1.copy_within(0..dim, (n1 - 1) * dim);
            let want = (
                brute_force(&Side::new(&f0, dim), &Side::new(&f1, dim)),
                brute_force(&Side::new(&f1, dim), &Side::new(&f0, dim)),
            );
            for k in kernels() {
                assert_eq!(knn2_both_with(k, &f0, &f1, dim), want, "{k:?} n0 {n0} n1 {n1} dim {dim}");
            }
        }
    }

    #[test]
    fn ties_keep_the_lower_index_like_the_reference() {
        // Points 1, 2 and 4 are the same vector: the nearest two are 1 and 2, in that order.
        let f1 = [0.0, 1.0, 1.0, 0.0, 1.0, 0.0, -1.0, 0.0, 1.0, 0.0];
        let f0 = [1.0, 0.0, 0.0, 1.0];
        let (fwd, bwd) = knn2_both(&f0, &f1, 2);
        assert_eq!(fwd.idx[0], [1, 2]);
        assert_eq!(fwd.sqdist[0], [0.0, 0.0]);
        assert_eq!(fwd.idx[1], [0, 1]);
        assert_eq!(bwd.idx[4], [0, 1]);
    }

    #[test]
    fn norm_follows_torch_lane_order() {
        let x: Vec<f32> = (0..32).map(|i| 0.1 + i as f32 * 0.37).collect();
        let mut acc = [0f32; 8];
        for (i, v) in x.iter().enumerate() {
            acc[i % 8] = v.mul_add(*v, acc[i % 8]);
        }
        assert_eq!(torch_norm(&x), acc.iter().skip(1).fold(acc[0], |s, v| s + v).sqrt());
        assert_eq!(torch_norm(&[3.0, 4.0, 12.0]), 13.0);
    }
}
