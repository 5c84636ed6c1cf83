//! Row gathers over neighbour tables, where an index equal to the row count (the reference's
//! "shadow" neighbour) reads a zero row. Their backward passes are scatter-adds written
//! here, since candle's scatter_add backward is broken on the CPU.

use super::linear::{weight_grad, Weight};
use super::{
    by_row_pieces, fwd1, fwd2, gemm_to, par_filled, par_zeroed, par_zeroed_with, sum_in_order, Kernel1, Kernel2,
    Kernel3, Mat, Out, Real,
};
use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor, WithDType};
use rayon::prelude::*;
use std::sync::Arc;

fn rows_cols(shape: &Shape, what: &str) -> Result<(usize, usize)> {
    match shape.dims() {
        &[m, c] => Ok((m, c)),
        d => bail!("{what}: expected a [rows, channels] tensor, got {d:?}"),
    }
}

/// Rows per parallel task of [`GatherRows`] and of [`GatherMax`] in forward.
const GATHER_ROWS: usize = 256;
/// Queries per parallel task of [`KpAggregate`]: their output rows (M C each) stay in cache
/// between zeroing and the sums.
const KP_QUERIES: usize = 16;

/// out[i] = x[idx[i]] (zero for the shadow index); x is [M, C], out [len(idx), C].
#[derive(Clone)]
pub struct GatherRows {
    pub idx: Arc<Vec<u32>>,
}

/// The transpose of [`GatherRows`]: out[idx[i]] += g[i], out has `rows` rows; in row ranges
/// ([`scatter_in_row_ranges`]), in index order, so the bits are a serial scatter's (which ran
/// on the calling thread while the workers waited).
#[derive(Clone)]
struct ScatterRows {
    idx: Arc<Vec<u32>>,
    rows: usize,
}

impl Kernel1 for GatherRows {
    fn run<T: Real>(&self, x: &[T], shape: &Shape) -> Result<(Vec<T>, Shape)> {
        let (m, c) = rows_cols(shape, "gather_rows")?;
        if let Some(&j) = self.idx.iter().find(|&&j| j as usize > m) {
            bail!("gather_rows: index {j} beyond the shadow index {m}");
        }
        // Rows of the shadow are zeros.
        let out = par_filled(self.idx.len() * c, GATHER_ROWS * c, |t, o| {
            for &j in &self.idx[t * GATHER_ROWS..][..o.len() / c.max(1)] {
                match (j as usize) < m {
                    true => o.next(x[j as usize * c..][..c].iter().copied()),
                    false => o.repeat(T::zero(), c),
                };
            }
        });
        Ok((out, Shape::from((self.idx.len(), c))))
    }
}

impl Kernel1 for ScatterRows {
    fn run<T: Real>(&self, g: &[T], shape: &Shape) -> Result<(Vec<T>, Shape)> {
        let (_, c) = rows_cols(shape, "scatter_rows")?;
        if g.len() != self.idx.len() * c {
            bail!("scatter_rows: gradient {:?} for {} indices", shape.dims(), self.idx.len());
        }
        let out = scatter_in_row_ranges((self.rows, c), (&self.idx, 1), |range, terms, d| {
            for &i in terms {
                let (i, j) = (i as usize, self.idx[i as usize]);
                if let Some(r) = range.local(j) {
                    for (o, &v) in d[r * c..(r + 1) * c].iter_mut().zip(&g[i * c..(i + 1) * c]) {
                        *o += v;
                    }
                }
            }
        });
        Ok((out, Shape::from((self.rows, c))))
    }
}

impl CustomOp1 for GatherRows {
    fn name(&self) -> &'static str {
        "gather_rows"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        fwd1(self, s, l)
    }
    fn bwd(&self, arg: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let op = ScatterRows { idx: self.idx.clone(), rows: arg.dim(0)? };
        Ok(Some(g.contiguous()?.apply_op1(op)?))
    }
}

impl CustomOp1 for ScatterRows {
    fn name(&self) -> &'static str {
        "scatter_rows"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        fwd1(self, s, l)
    }
    fn bwd(&self, _arg: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(g.contiguous()?.apply_op1(GatherRows { idx: self.idx.clone() })?))
    }
}

/// Rows of `x` [M, C] picked by `idx` (shadow = M gives zeros): [len(idx), C].
pub fn gather_rows(x: &Tensor, idx: &Arc<Vec<u32>>) -> Result<Tensor> {
    x.contiguous()?.apply_op1(GatherRows { idx: idx.clone() })
}

/// out[n, c] = max over the K neighbours j of x[idx[n K + j], c], a shadow neighbour
/// contributing 0 (it takes part in the max, as the reference's zero padding row does).
/// The gradient goes to the first maximal neighbour, as torch's max(dim) picks one.
#[derive(Clone)]
pub struct GatherMax {
    pub idx: Arc<Vec<u32>>,
    pub k: usize,
}

impl GatherMax {
    /// The maxima of x's channels over query i's neighbours into b and, with `a`, the winning
    /// neighbour of each (u32::MAX: a shadow row won).
    fn query_max<T: Real>(&self, x: &[T], mc: (usize, usize), i: usize, b: &mut [T], a: Option<&mut [u32]>) {
        max_over::run(b, a, x, mc, &self.idx[i * self.k..(i + 1) * self.k]);
    }
}

/// The max of x [M, C] over a query's neighbours (a shadow neighbour, index M or more, reads
/// 0): b = the first neighbour's values, replaced by each later neighbour's where greater
/// (kept where equal or NaN, so the first maximal neighbour wins, as torch's max(dim)
/// picks), and a = the winner's index. Each block of channels stays in registers over all
/// the neighbours: a select per neighbour stored back to memory became a masked store
/// (microcoded on AMD Zen, the argmax 4x slower than the max alone).
mod max_over {
    use super::Real;
    use candle_core::DType;

    pub(super) fn run<T: Real>(b: &mut [T], a: Option<&mut [u32]>, x: &[T], (m, c): (usize, usize), nbrs: &[u32]) {
        assert!(b.len() == c && !nbrs.is_empty() && x.len() >= m * c, "gather_max: row lengths");
        assert!(a.as_ref().is_none_or(|a| a.len() == c), "gather_max: argmax row length");
        #[cfg(target_arch = "x86_64")]
        if T::DTYPE == DType::F32 && std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: T is f32 (its DTYPE says so), so the slices are f32 slices; the CPU has
            // AVX2 (checked just above).
            unsafe {
                let b = std::slice::from_raw_parts_mut(b.as_mut_ptr().cast::<f32>(), b.len());
                let x = std::slice::from_raw_parts(x.as_ptr().cast::<f32>(), x.len());
                return avx2(b, a, x, (m, c), nbrs);
            }
        }
        scalar(b, a, x, (m, c), nbrs, 0)
    }

    /// A winning neighbour's index as the argmax records it.
    fn tag(j: u32, m: usize) -> u32 {
        if (j as usize) < m {
            j
        } else {
            u32::MAX
        }
    }

    /// Channels `from..c` into b and a (which hold those channels only).
    fn scalar<T: Real>(
        b: &mut [T],
        mut a: Option<&mut [u32]>,
        x: &[T],
        (m, c): (usize, usize),
        nbrs: &[u32],
        from: usize,
    ) {
        for (o, ch) in (from..c).enumerate() {
            let val = |j: u32| if (j as usize) < m { x[j as usize * c + ch] } else { T::zero() };
            let (mut bv, mut av) = (val(nbrs[0]), tag(nbrs[0], m));
            for &j in &nbrs[1..] {
                let v = val(j);
                if v > bv {
                    (bv, av) = (v, tag(j, m));
                }
            }
            b[o] = bv;
            if let Some(a) = a.as_deref_mut() {
                a[o] = av;
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn avx2(b: &mut [f32], a: Option<&mut [u32]>, x: &[f32], (m, c): (usize, usize), nbrs: &[u32]) {
        use std::arch::x86_64::*;
        let n = c / 8 * 8;
        // SAFETY: 8 lanes from l < n <= c of a real neighbour's row, inside x (run's assert).
        let load = |j: u32, l: usize| match (j as usize) < m {
            true => unsafe { _mm256_loadu_ps(x.as_ptr().add(j as usize * c + l)) },
            false => _mm256_setzero_ps(),
        };
        match a {
            None => {
                for l in (0..n).step_by(8) {
                    // max_ps(x, b) = x > b ? x : b.
                    let bv = nbrs[1..].iter().fold(load(nbrs[0], l), |bv, &j| _mm256_max_ps(load(j, l), bv));
                    // SAFETY: 8 lanes at l < n <= len of b.
                    unsafe { _mm256_storeu_ps(b.as_mut_ptr().add(l), bv) };
                }
                scalar(&mut b[n..], None, x, (m, c), nbrs, n);
            }
            Some(a) => {
                let lanes = |j: u32| _mm256_castsi256_ps(_mm256_set1_epi32(tag(j, m) as i32));
                for l in (0..n).step_by(8) {
                    let (mut bv, mut av) = (load(nbrs[0], l), lanes(nbrs[0]));
                    for &j in &nbrs[1..] {
                        let xv = load(j, l);
                        let gt = _mm256_cmp_ps::<_CMP_GT_OQ>(xv, bv);
                        (bv, av) = (_mm256_blendv_ps(bv, xv, gt), _mm256_blendv_ps(av, lanes(j), gt));
                    }
                    // SAFETY: 8 lanes at l < n <= len of b and of a (run's assert).
                    unsafe {
                        _mm256_storeu_ps(b.as_mut_ptr().add(l), bv);
                        _mm256_storeu_ps(a.as_mut_ptr().add(l).cast::<f32>(), av);
                    }
                }
                scalar(&mut b[n..], Some(&mut a[n..]), x, (m, c), nbrs, n);
            }
        }
    }
}

impl Kernel1 for GatherMax {
    fn run<T: Real>(&self, x: &[T], shape: &Shape) -> Result<(Vec<T>, Shape)> {
        let (m, c) = rows_cols(shape, "gather_max")?;
        if self.k == 0 || self.idx.len() % self.k != 0 {
            bail!("gather_max: {} indices are not a multiple of K = {}", self.idx.len(), self.k);
        }
        let n = self.idx.len() / self.k;
        let out = par_zeroed(n * c, GATHER_ROWS * c, |t, b| {
            for (r, b) in b.chunks_exact_mut(c.max(1)).enumerate() {
                self.query_max(x, (m, c), t * GATHER_ROWS + r, b, None);
            }
        });
        Ok((out, Shape::from((n, c))))
    }
}

/// Row ranges of dx that [`GatherMaxBwd`] and [`ScatterRows`] scatter into in parallel:
/// enough to balance the threads. The bits do not depend on it (see
/// [`scatter_in_row_ranges`]).
const BWD_ROW_PARTS: usize = 32;

/// One task's rows of a scatter: `rows` rows from `first` on.
#[derive(Clone, Copy)]
struct RowRange {
    first: usize,
    rows: usize,
}

impl RowRange {
    /// Row j's place in the range, if it lies there. Rows before the range wrap to large
    /// offsets, and the shadow index (or u32::MAX) is past every range.
    #[inline(always)]
    fn local(self, j: u32) -> Option<usize> {
        let r = (j as usize).wrapping_sub(self.first);
        (r < self.rows).then_some(r)
    }
}

/// An [M, C] gradient scattered in parallel from groups of `k` indices into its rows (a
/// query's neighbours, or single indices): each of (up to) [`BWD_ROW_PARTS`] row ranges gets its
/// zeroed rows and, in order, the groups with an index there, and `f(range, groups, rows)`
/// adds those groups' terms that land in the range. So every element sums its terms in the
/// order of one serial scatter, whatever the threads or the ranges, and a range reads only
/// its own groups' terms (each range reading every term was most of the V2G backward).
fn scatter_in_row_ranges<T: Real>(
    (m, c): (usize, usize),
    (idx, k): (&[u32], usize),
    f: impl Fn(RowRange, &[u32], &mut [T]) + Sync,
) -> Vec<T> {
    let per = m.div_ceil(BWD_ROW_PARTS).max(1);
    let mut groups = vec![Vec::new(); m.div_ceil(per)];
    for (i, group) in idx.chunks_exact(k.max(1)).enumerate() {
        for &j in group.iter().filter(|&&j| (j as usize) < m) {
            let list: &mut Vec<u32> = &mut groups[j as usize / per];
            if list.last() != Some(&(i as u32)) {
                list.push(i as u32);
            }
        }
    }
    par_zeroed(m * c, per * c.max(1), |p, d| f(RowRange { first: p * per, rows: d.len() / c.max(1) }, &groups[p], d))
}

/// Backward of [`GatherMax`] on (g, x): dx[argmax] += g. Each row range of dx
/// ([`scatter_in_row_ranges`]) finds the argmax again, from the forward's input x read in
/// place, for each query with a neighbour in the range, and adds the terms that land there,
/// in query order, so that every element sums its terms in the order of one serial
/// scatter. (Bands of channels instead, each over all queries, multiplied the random reads
/// of x: slower once x outgrows the cache.)
struct GatherMaxBwd(GatherMax);

impl Kernel2 for GatherMaxBwd {
    fn run<T: Real>(&self, g: &[T], sg: &Shape, x: &[T], sx: &Shape) -> Result<(Vec<T>, Shape)> {
        let (m, c) = rows_cols(sx, "gather_max backward")?;
        let (n, cg) = rows_cols(sg, "gather_max backward")?;
        if cg != c || n * self.0.k != self.0.idx.len() {
            bail!("gather_max backward: gradient {:?} for input {:?} and K = {}", sg.dims(), sx.dims(), self.0.k);
        }
        let dx = scatter_in_row_ranges((m, c), (&self.0.idx, self.0.k), |range, queries, d| {
            let (mut best, mut arg) = (vec![T::zero(); c], vec![u32::MAX; c]);
            for &i in queries {
                self.0.query_max(x, (m, c), i as usize, &mut best, Some(&mut arg));
                for (ch, (&j, &gv)) in arg.iter().zip(&g[i as usize * c..][..c]).enumerate() {
                    if let Some(r) = range.local(j) {
                        d[r * c + ch] += gv;
                    }
                }
            }
        });
        Ok((dx, Shape::from((m, c))))
    }
}

impl CustomOp2 for GatherMaxBwd {
    fn name(&self) -> &'static str {
        "gather_max_bwd"
    }
    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        fwd2(self, s1, l1, s2, l2)
    }
}

impl CustomOp1 for GatherMax {
    fn name(&self) -> &'static str {
        "gather_max"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        fwd1(self, s, l)
    }
    fn bwd(&self, arg: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(g.contiguous()?.apply_op2_no_bwd(&arg.contiguous()?, &GatherMaxBwd(self.clone()))?))
    }
}

/// Max over K neighbours per row (see [`GatherMax`]); `idx` is [N * K].
pub fn gather_max(x: &Tensor, idx: &Arc<Vec<u32>>, k: usize) -> Result<Tensor> {
    x.contiguous()?.apply_op1(GatherMax { idx: idx.clone(), k })
}

/// 1 for each row of x [M, C] whose values sum to more than 0 (in f64, in row order), else 0:
/// the reference's test of a non-empty KPConv neighbour, rows in parallel (candle's f64 cast
/// and row sum were two serial passes and a copy of x).
struct PositiveRows;

impl Kernel1 for PositiveRows {
    fn run<T: Real>(&self, x: &[T], shape: &Shape) -> Result<(Vec<T>, Shape)> {
        let (m, c) = rows_cols(shape, "positive_rows")?;
        let out = par_zeroed(m, GATHER_ROWS, |t, o| {
            for (o, row) in o.iter_mut().zip(x[t * GATHER_ROWS * c..].chunks_exact(c.max(1))) {
                let sum: f64 = row.iter().map(|&v| WithDType::to_f64(v)).sum();
                *o = if sum > 0.0 { T::one() } else { T::zero() };
            }
        });
        Ok((out, Shape::from(m)))
    }
}

impl CustomOp1 for PositiveRows {
    fn name(&self) -> &'static str {
        "positive_rows"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        fwd1(self, s, l)
    }
}

/// Whether each row of x [M, C] sums to more than 0 (no gradient).
pub fn positive_rows(x: &Tensor) -> Result<Vec<bool>> {
    let flags = x.detach().contiguous()?.apply_op1_no_bwd(&PositiveRows)?;
    Ok(flags.to_dtype(candle_core::DType::F32)?.to_vec1::<f32>()?.into_iter().map(|v| v > 0.0).collect())
}

/// KPConv's neighbour aggregation: out[n, m C + c] = sum_j h[n, j, m] x[idx[n K + j], c] for
/// the M kernel points, h the (sparse) linear influences. The [N, M C] result times the
/// kernel weights reshaped to [M C, O] is the convolution.
#[derive(Clone)]
pub struct KpAggregate {
    pub idx: Arc<Vec<u32>>,
    pub k: usize,
    /// The [N, K, M] influences, a query's row at a time; most are 0 (a neighbour is near few
    /// kernel points).
    pub infl: Arc<dyn Influences>,
    pub m: usize,
}

/// Where a [`KpAggregate`] gets its influences: a source that computes them, a query at a
/// time, instead of N K M floats held in memory (in forward, and again in backward).
pub trait Influences: Send + Sync {
    /// Fills h [K M] with the influences of query i's neighbours.
    fn row(&self, i: usize, h: &mut [f32]);
}

/// A stored [N, K, M] buffer, for tests.
#[cfg(test)]
impl Influences for Vec<f32> {
    fn row(&self, i: usize, h: &mut [f32]) {
        assert_eq!(self.len() % h.len().max(1), 0, "influences of {} values for rows of {}", self.len(), h.len());
        h.copy_from_slice(&self[i * h.len()..(i + 1) * h.len()]);
    }
}

/// Query ranges of [`KpConv`]'s input gradient, each scattering into a buffer of its own: a
/// fixed count, so that the sums, and hence the gradients, do not depend on the thread count.
const BWD_PARTS: usize = 4;

/// Elements of the aggregation gradient [`KpConvBwd`] makes at a time (a few queries' rows):
/// they stay in cache between the product that makes them and the scatter that reads them.
const DAGG_CHUNK: usize = 1 << 16;

impl KpAggregate {
    /// Calls f(mi, h, s) for every non-zero influence h of one of query i's neighbours (support
    /// row s < rows) on kernel point mi, in (neighbour, mi) order; `h` is scratch of K M. Only
    /// a few of a neighbour's M influences are non-zero, at unpredictable places: a bit mask of
    /// them is walked instead of a branch per influence, which cost more than the channel loop
    /// it guarded.
    #[inline(always)]
    fn each<T: Real>(&self, i: usize, rows: usize, h: &mut [f32], mut f: impl FnMut(usize, T, usize)) {
        let (k, m) = (self.k, self.m);
        self.infl.row(i, h);
        for (&j, hj) in self.idx[i * k..(i + 1) * k].iter().zip(h.chunks_exact(m)) {
            if j as usize >= rows {
                continue;
            }
            let mut mask = hj.iter().enumerate().fold(0u32, |acc, (mi, &hv)| acc | (u32::from(hv != 0.0) << mi));
            while mask != 0 {
                let mi = mask.trailing_zeros() as usize;
                mask &= mask - 1;
                f(mi, T::from_f64(hj[mi] as f64), j as usize);
            }
        }
    }

    fn check(&self, n: usize) -> Result<()> {
        if !(1..=32).contains(&self.m) {
            bail!("kp_aggregate: {} kernel points (1 to 32 supported)", self.m);
        }
        if self.k == 0 || self.idx.len() != n * self.k {
            bail!("kp_aggregate: {} indices for {n} queries of {} neighbours", self.idx.len(), self.k);
        }
        Ok(())
    }
}

impl Kernel1 for KpAggregate {
    fn run<T: Real>(&self, x: &[T], shape: &Shape) -> Result<(Vec<T>, Shape)> {
        let (rows, c) = rows_cols(shape, "kp_aggregate")?;
        let (k, m) = (self.k, self.m);
        let n = self.idx.len() / k.max(1);
        self.check(n)?;
        let out = par_zeroed_with(
            n * m * c,
            KP_QUERIES * m * c,
            || vec![0f32; k * m],
            |h, t, o| {
                for (i, o) in o.chunks_exact_mut((m * c).max(1)).enumerate() {
                    kernels::gather_query(self, t * KP_QUERIES + i, x, rows, c, h, o);
                }
            },
        );
        Ok((out, Shape::from((n, m * c))))
    }
}

/// KPConv's dense half: y = (agg W) / counts, row by row, for agg = the [`KpAggregate`] of x.
/// One graph node over (x, agg, W) in which agg is a plain input, not a node: its backward
/// makes dAgg = (dy / counts) W^T a few queries at a time and scatters each piece into dx at
/// once ([`KpConvBwd`]), so neither the [N, M C] gradient (the largest of a training step,
/// 0.5 GB at level 0) nor candle's zeroed accumulator for it is ever held.
struct KpConv {
    agg: KpAggregate,
    counts: Arc<Vec<f32>>,
}

impl Kernel3 for KpConv {
    fn run<T: Real>(
        &self,
        _x: (&[T], &Shape),
        (a, sa): (&[T], &Shape),
        (w, sw): (&[T], &Shape),
    ) -> Result<(Vec<T>, Shape)> {
        let (n, mc) = rows_cols(sa, "kp_conv")?;
        let (wmc, o) = rows_cols(sw, "kp_conv weights")?;
        if wmc != mc || self.counts.len() != n {
            bail!("kp_conv: aggregation {:?}, weights {:?} and {} counts", sa.dims(), sw.dims(), self.counts.len());
        }
        if n * o * mc == 0 {
            return Ok((vec![T::zero(); n * o], Shape::from((n, o))));
        }
        let (a, w) = (Mat { data: a, rs: mc, cs: 1 }, Mat { data: w, rs: o, cs: 1 });
        assert!(a.fits(n, mc) && w.fits(mc, o), "kp_conv: operands out of bounds");
        let mut y: Vec<T> = Vec::with_capacity(n * o);
        let out = Out(y.as_mut_ptr());
        by_row_pieces(n, |r0, rows, par| {
            // SAFETY: rows r0.. of y (row stride o) belong to this piece alone and lie in its
            // capacity; a's rows from r0 on lie in its slice; gemm writes every element of the
            // piece without reading it, before the division reads it.
            let piece = unsafe {
                gemm_to(out.at(r0 * o), o, false, a.skip(r0 * mc), w, (rows, o, mc), par);
                std::slice::from_raw_parts_mut(out.at(r0 * o), rows * o)
            };
            for (row, &d) in piece.chunks_exact_mut(o).zip(&self.counts[r0..]) {
                let d = T::from_f64(d as f64);
                row.iter_mut().for_each(|v| *v = *v / d);
            }
        });
        // SAFETY: the pieces cover all n rows, each written in full above.
        unsafe { y.set_len(n * o) };
        Ok((y, Shape::from((n, o))))
    }
}

impl CustomOp3 for KpConv {
    fn name(&self) -> &'static str {
        "kp_conv"
    }

    cpu_fwd3!();

    fn bwd(
        &self,
        x: &Tensor,
        agg: &Tensor,
        w: &Tensor,
        _y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dyc = super::norm::div_rows(&dy.contiguous()?, &self.counts)?;
        let dx = match x.track_op() {
            true => Some(dyc.apply_op2_no_bwd(w, &KpConvBwd { agg: self.agg.clone(), rows: x.dim(0)? })?),
            false => None,
        };
        let dw = match w.track_op() {
            true => Some(weight_grad(agg, &dyc, Weight::InOut)?),
            false => None,
        };
        Ok((dx, None, dw))
    }
}

/// The input gradient of [`KpConv`] on (dy / counts [N, O], W [M C, O]): dx [rows, C].
struct KpConvBwd {
    agg: KpAggregate,
    rows: usize,
}

impl Kernel2 for KpConvBwd {
    fn run<T: Real>(&self, g: &[T], sg: &Shape, w: &[T], sw: &Shape) -> Result<(Vec<T>, Shape)> {
        let (n, o) = rows_cols(sg, "kp_conv backward")?;
        let (mc, wo) = rows_cols(sw, "kp_conv backward")?;
        let (k, m) = (self.agg.k, self.agg.m);
        let c = mc / m.max(1);
        self.agg.check(n)?;
        if wo != o || mc != m * c {
            bail!("kp_conv backward: gradient {:?} for weights {:?} of {m} kernel points", sg.dims(), sw.dims());
        }
        if n * o * self.rows * c == 0 {
            return Ok((vec![T::zero(); self.rows * c], Shape::from((self.rows, c))));
        }
        // dAgg's rows for queries q0.. are g's rows times W^T, read as [O, M C] from W.
        let (g, wt) = (Mat { data: g, rs: o, cs: 1 }, Mat { data: w, rs: 1, cs: o });
        assert!(g.fits(n, o) && wt.fits(o, mc), "kp_conv backward: operands out of bounds");
        let chunk = (DAGG_CHUNK / mc).max(1);
        let per = n.div_ceil(BWD_PARTS).max(1);
        let parts: Vec<Vec<T>> = (0..BWD_PARTS)
            .into_par_iter()
            .map(|p| {
                let mut dx = vec![T::zero(); self.rows * c];
                let mut h = vec![0f32; k * m];
                let mut dagg = vec![T::zero(); chunk * mc];
                let (first, end) = ((p * per).min(n), ((p + 1) * per).min(n));
                for q0 in (first..end).step_by(chunk) {
                    let q1 = (q0 + chunk).min(end);
                    // SAFETY: dagg holds chunk >= q1 - q0 rows of mc, written without being
                    // read; g's rows q0..q1 and W^T fit their slices (asserted above).
                    unsafe {
                        gemm_to(
                            dagg.as_mut_ptr(),
                            mc,
                            false,
                            g.skip(q0 * o),
                            wt,
                            (q1 - q0, mc, o),
                            gemm::Parallelism::None,
                        )
                    };
                    kernels::scatter_queries(&self.agg, q0..q1, &dagg, self.rows, &mut h, &mut dx);
                }
                dx
            })
            .collect();
        // Summed into the first range's buffer, the others in range order.
        let mut parts = parts;
        let mut dx = parts.remove(0);
        sum_in_order(&parts, &mut dx);
        Ok((dx, Shape::from((self.rows, c))))
    }
}

impl CustomOp2 for KpConvBwd {
    fn name(&self) -> &'static str {
        "kp_conv_bwd"
    }
    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        fwd2(self, s1, l1, s2, l2)
    }
}

/// KPConv of x [rows, C]: (the aggregation `agg` of x, times the kernel weights w [M C, O])
/// with row i divided by counts[i] ([`KpConv`]).
pub fn kp_conv(x: &Tensor, agg: KpAggregate, w: &Tensor, counts: Vec<f32>) -> Result<Tensor> {
    let x = x.contiguous()?;
    let a = x.apply_op1_no_bwd(&agg)?;
    x.apply_op3(&a, &w.contiguous()?, KpConv { agg, counts: Arc::new(counts) })
}

/// The aggregation's loops, compiled for AVX2 too and run so where the CPU has it (the
/// same floating-point operations in the same order: the results are the same bits).
mod kernels {
    use super::{KpAggregate, Real};
    use std::ops::Range;

    crate::cpu::avx2_dispatch! {
        /// Query i's output rows o [M, C]: the influence-weighted sum of its neighbours' rows
        /// of x.
        pub(super) fn gather_query<T: Real>(
            op: &KpAggregate, i: usize, x: &[T], rows: usize, c: usize, h: &mut [f32], o: &mut [T],
        ) {
            if c == 1 {
                // One channel (the first KPConv's constant input): a neighbour's M products
                // are one vector operation, cheaper than walking its non-zero influences. The
                // zero influences add +-0, which leaves every sum's bits as they were (finite x).
                op.infl.row(i, h);
                for (&j, hj) in op.idx[i * op.k..(i + 1) * op.k].iter().zip(h.chunks_exact(op.m)) {
                    if let Some(&xv) = x.get(j as usize) {
                        for (oc, &hv) in o.iter_mut().zip(hj) {
                            *oc += T::from_f64(hv as f64) * xv;
                        }
                    }
                }
                return;
            }
            op.each(i, rows, h, |mi, h: T, s| {
                for (oc, &xv) in o[mi * c..(mi + 1) * c].iter_mut().zip(&x[s * c..(s + 1) * c]) {
                    *oc += h * xv;
                }
            })
        }
    }

    crate::cpu::avx2_dispatch! {
        /// Scatters the aggregation gradients g [len(range), M C] of queries `range` back to
        /// the `rows` support rows of dx [rows, C].
        pub(super) fn scatter_queries<T: Real>(
            op: &KpAggregate, range: Range<usize>, g: &[T], rows: usize, h: &mut [f32], dx: &mut [T],
        ) {
            let (m, c) = (op.m, dx.len() / rows.max(1));
            for (i, gi) in range.zip(g.chunks_exact(m * c)) {
                op.each(i, rows, h, |mi, h: T, s| {
                    for (dv, &gv) in dx[s * c..(s + 1) * c].iter_mut().zip(&gi[mi * c..(mi + 1) * c]) {
                        *dv += h * gv;
                    }
                });
            }
        }
    }
}

/// Forward only: KPConv differentiates the aggregation itself ([`KpConv`]).
impl CustomOp1 for KpAggregate {
    fn name(&self) -> &'static str {
        "kp_aggregate"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        fwd1(self, s, l)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::ops::gradcheck::{bits, check, uniform};
    use crate::model::ops::linear::linear;
    use crate::model::ops::SUM_CHUNK;
    use candle_core::Var;

    fn idx(v: &[u32]) -> Arc<Vec<u32>> {
        Arc::new(v.to_vec())
    }

    /// A random neighbour table of n queries with k neighbours among `rows` supports (the
    /// shadow index included), and influences on m kernel points, a third of them zero.
    fn random_table(rng: &mut crate::rng::Rng, (n, k, m): (usize, usize, usize), rows: usize) -> (Vec<u32>, Vec<f32>) {
        let ids = (0..n * k).map(|_| rng.below(rows as u64 + 1) as u32).collect();
        let infl = (0..n * k * m).map(|i| if i % 3 == 0 { 0.0 } else { rng.range(0.0, 1.0) as f32 }).collect();
        (ids, infl)
    }

    /// The rows' signs as candle's f64 cast and row sum give them, across parallel tasks, with
    /// zero rows and a row whose values cancel to exactly 0.
    #[test]
    fn positive_rows_match_the_candle_row_sums() {
        let (m, c) = (3 * GATHER_ROWS + 11, 5);
        let mut v: Vec<f32> = uniform(&[m, c], -1.0, 1.0, 230)
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap()
            .into_iter()
            .map(|x| x as f32)
            .collect();
        v[..c].fill(0.0);
        v[c..2 * c].copy_from_slice(&[0.5, -0.25, -0.25, 1.0, -1.0]);
        let x = Tensor::from_vec(v, (m, c), &candle_core::Device::Cpu).unwrap();
        let sums: Vec<f64> = x.to_dtype(candle_core::DType::F64).unwrap().sum(1).unwrap().to_vec1().unwrap();
        let want: Vec<bool> = sums.iter().map(|&s| s > 0.0).collect();
        let got = positive_rows(&x).unwrap();
        assert_eq!(got, want);
        assert!(!got[0] && !got[1], "zero and cancelling rows are empty");
        assert!(got.iter().filter(|&&p| p).count() > m / 4, "too few positive rows to test anything");
    }

    /// The f32 max (AVX2 where the CPU has it) is the chain of selects `x > b ? x : b` over
    /// the neighbours, bit for bit, with its argmax: ties keep the earlier neighbour (also +0
    /// against -0), NaN never wins (and a NaN first neighbour stays), a shadow neighbour
    /// reads 0 and records u32::MAX, repeated neighbours, a tail shorter than 8 lanes.
    #[test]
    fn max_over_in_f32_is_the_chain_of_selects() {
        let vals = [1.0, -0.0, 0.0, f32::NAN, 2.0, -3.0, 5.0, 0.5, 7.0, -0.0, 4.0, 1.0, 9.0, f32::NAN, -1.0, 2.5];
        let (m, c) = (5, 19);
        let x: Vec<f32> = vals.iter().cycle().skip(3).step_by(3).take(m * c).copied().collect();
        for nbrs in [&[2u32, 5, 0, 2, 4, 1, 3][..], &[3, 0, 9, 1], &[5, 4], &[1]] {
            let (mut b, mut a, mut b_only) = (vec![0f32; c], vec![7u32; c], vec![0f32; c]);
            max_over::run(&mut b, Some(&mut a), &x, (m, c), nbrs);
            max_over::run(&mut b_only, None, &x, (m, c), nbrs);
            for ch in 0..c {
                let val = |j: u32| if (j as usize) < m { x[j as usize * c + ch] } else { 0.0 };
                let tag = |j: u32| if (j as usize) < m { j } else { u32::MAX };
                let (mut want, mut arg) = (val(nbrs[0]), tag(nbrs[0]));
                for &j in &nbrs[1..] {
                    (want, arg) = if val(j) > want { (val(j), tag(j)) } else { (want, arg) };
                }
                assert_eq!(b[ch].to_bits(), want.to_bits(), "{nbrs:?} channel {ch}");
                assert_eq!(b_only[ch].to_bits(), want.to_bits(), "{nbrs:?} channel {ch}");
                assert_eq!(a[ch], arg, "{nbrs:?} channel {ch}");
            }
        }
        assert!(x.iter().any(|v| v.is_nan()) && x.iter().any(|v| v.to_bits() == (-0.0f32).to_bits()));
    }

    #[test]
    fn gather_rows_reads_zero_for_shadow_and_its_gradient_adds_duplicates() {
        let x = uniform(&[4, 3], -1.0, 1.0, 1);
        let ids = idx(&[2, 4, 2, 0, 3]);
        let y: Vec<Vec<f64>> = gather_rows(&x, &ids).unwrap().to_vec2().unwrap();
        let xv: Vec<Vec<f64>> = x.to_vec2().unwrap();
        assert_eq!(y[0], xv[2]);
        assert_eq!(y[1], vec![0.0; 3]);
        assert_eq!(y[4], xv[3]);
        check(&[x], |t| gather_rows(&t[0], &ids), 12, 1e-6);
    }

    /// The partitioned backward against a serial scatter, bit for bit: rows in several ranges
    /// (the last one short), repeated indices and the shadow.
    #[test]
    fn gather_rows_backward_matches_a_serial_scatter() {
        let (m, c, n) = (4 * BWD_ROW_PARTS + 3, 5, 900);
        let mut rng = crate::rng::Rng::new(37);
        let ids: Vec<u32> = (0..n).map(|_| rng.below(m as u64 + 1) as u32).collect();
        let gv: Vec<f32> = (0..n * c).map(|_| rng.range(-1.0, 1.0) as f32).collect();
        let mut want = vec![0f32; m * c];
        for (i, &j) in ids.iter().enumerate() {
            if (j as usize) < m {
                for ch in 0..c {
                    want[j as usize * c + ch] += gv[i * c + ch];
                }
            }
        }
        let dev = &candle_core::Device::Cpu;
        let x = Var::from_tensor(&Tensor::zeros((m, c), candle_core::DType::F32, dev).unwrap()).unwrap();
        let g = Tensor::from_vec(gv, (n, c), dev).unwrap();
        let y = gather_rows(x.as_tensor(), &idx(&ids)).unwrap();
        let grads = (y * g).unwrap().sum_all().unwrap().backward().unwrap();
        let got: Vec<f32> = grads.get(&x).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let bits = |v: &[f32]| v.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&got), bits(&want));
    }

    #[test]
    fn gather_max_matches_hand_computed_maxima_and_gradient() {
        // 3 rows, K = 2: row 1 has a shadow neighbour, so its max is at least 0.
        let x = Tensor::new(&[[1.0f64, -2.0], [-3.0, -4.0], [0.5, 5.0]], &candle_core::Device::Cpu).unwrap();
        let ids = idx(&[0, 2, 1, 3, 2, 2]);
        let y: Vec<Vec<f64>> = gather_max(&x, &ids, 2).unwrap().to_vec2().unwrap();
        assert_eq!(y, vec![vec![1.0, 5.0], vec![0.0, 0.0], vec![0.5, 5.0]]);
        // Random data has no ties, so the max is differentiable there.
        let x = uniform(&[6, 4], -1.0, 1.0, 2);
        let ids = idx(&[0, 1, 2, 3, 4, 5, 6, 1, 5, 2, 0, 3]);
        check(&[x], |t| gather_max(&t[0], &ids, 3), 24, 1e-6);
    }

    /// The partitioned backward against one serial scatter to the first maximal neighbour, bit
    /// for bit: rows in several ranges (the last one short), shadow neighbours that win where
    /// all real ones are negative, and repeated neighbours.
    #[test]
    fn gather_max_backward_matches_a_serial_scatter() {
        let (m, c, n, k) = (GATHER_ROWS + 41, 37, 700, 6);
        let mut rng = crate::rng::Rng::new(31);
        let ids: Vec<u32> = (0..n * k).map(|_| rng.below(m as u64 + 1) as u32).collect();
        let xv: Vec<f32> = (0..m * c).map(|_| rng.range(-1.0, 0.3) as f32).collect();
        let gv: Vec<f32> = (0..n * c).map(|_| rng.range(-1.0, 1.0) as f32).collect();
        let mut want = vec![0f32; m * c];
        let mut shadow_won = 0;
        for i in 0..n {
            for ch in 0..c {
                let val = |j: u32| if (j as usize) < m { xv[j as usize * c + ch] } else { 0.0 };
                let row = &ids[i * k..(i + 1) * k];
                let best = row.iter().skip(1).fold(row[0], |b, &j| if val(j) > val(b) { j } else { b });
                match (best as usize) < m {
                    true => want[best as usize * c + ch] += gv[i * c + ch],
                    false => shadow_won += 1,
                }
            }
        }
        assert!(shadow_won > 100, "the shadow neighbour won only {shadow_won} times");
        let dev = &candle_core::Device::Cpu;
        let x = Var::from_tensor(&Tensor::from_vec(xv, (m, c), dev).unwrap()).unwrap();
        let g = Tensor::from_vec(gv, (n, c), dev).unwrap();
        let y = gather_max(x.as_tensor(), &idx(&ids), k).unwrap();
        let grads = (y * g).unwrap().sum_all().unwrap().backward().unwrap();
        let got: Vec<f32> = grads.get(&x).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(
            got.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            want.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
    }

    #[test]
    fn kp_aggregate_is_the_weighted_neighbour_sum() {
        // c = 1 takes the dense path over the kernel points.
        for c in [1usize, 2] {
            let (n, k, m) = (3usize, 2usize, 3usize);
            let x = uniform(&[4, c], -1.0, 1.0, 3);
            let ids = idx(&[0, 1, 3, 4, 2, 2]);
            let infl: Vec<f32> = (0..n * k * m).map(|i| if i % 4 == 0 { 0.0 } else { 0.1 * i as f32 }).collect();
            let op = KpAggregate { idx: ids.clone(), k, infl: Arc::new(infl.clone()), m };
            let y: Vec<Vec<f64>> = x.apply_op1_no_bwd(&op).unwrap().to_vec2().unwrap();
            let xv: Vec<Vec<f64>> = x.to_vec2().unwrap();
            for i in 0..n {
                for mi in 0..m {
                    for ch in 0..c {
                        let want: f64 = (0..k)
                            .filter(|&j| (ids[i * k + j] as usize) < 4)
                            .map(|j| infl[(i * k + j) * m + mi] as f64 * xv[ids[i * k + j] as usize][ch])
                            .sum();
                        assert!((y[i][mi * c + ch] - want).abs() < 1e-12, "c {c}");
                    }
                }
            }
        }
    }

    /// KPConv's op is the aggregation times the weights over the counts: in f32 the bits of
    /// `linear` and a broadcast division over several row pieces, and in f64 its gradients
    /// against finite differences (one channel, the first layer's, and two).
    #[test]
    fn kp_conv_is_the_aggregation_times_the_weights_over_the_counts() {
        let (n, k, m, c, o, rows) = (2500usize, 4usize, 3usize, 5usize, 7usize, 40usize);
        let mut rng = crate::rng::Rng::new(21);
        let (ids, infl) = random_table(&mut rng, (n, k, m), rows);
        let counts: Vec<f32> = (0..n).map(|i| (i % 5 + 1) as f32).collect();
        let op = KpAggregate { idx: idx(&ids), k, infl: Arc::new(infl), m };
        let f32_of = |t: Tensor| t.to_dtype(candle_core::DType::F32).unwrap();
        let (x, w) = (f32_of(uniform(&[rows, c], -1.0, 1.0, 22)), f32_of(uniform(&[m * c, o], -1.0, 1.0, 23)));
        let ours = kp_conv(&x, op.clone(), &w, counts.clone()).unwrap();
        let agg = x.apply_op1_no_bwd(&op).unwrap();
        let ct = Tensor::from_vec(counts, (n, 1), x.device()).unwrap();
        let want = linear(&agg, &w, Weight::InOut).unwrap().broadcast_div(&ct).unwrap();
        assert_eq!(bits(&[ours]), bits(&[want]));
        for c in [1usize, 2] {
            let (n, k, m, o) = (3usize, 2usize, 3usize, 2usize);
            let ids = idx(&[0, 1, 3, 4, 2, 2]);
            let infl: Vec<f32> = (0..n * k * m).map(|i| if i % 4 == 0 { 0.0 } else { 0.1 * i as f32 }).collect();
            let op = KpAggregate { idx: ids, k, infl: Arc::new(infl), m };
            let (x, w) = (uniform(&[4, c], -1.0, 1.0, 24), uniform(&[m * c, o], -1.0, 1.0, 25));
            check(&[x, w], |t| kp_conv(&t[0], op.clone(), &t[1], vec![1.0, 2.0, 3.0]), 12, 1e-6);
        }
    }

    /// In f32 the dense one-channel path gives the bits of the sparse sum, which skips the
    /// zero influences: many queries, neighbours and zeros, a shadow neighbour among them.
    #[test]
    fn kp_aggregate_of_one_channel_has_the_bits_of_the_sparse_sum() {
        let (n, k, m, rows) = (300usize, 9usize, 15usize, 50usize);
        let mut rng = crate::rng::Rng::new(12);
        let (ids, infl) = random_table(&mut rng, (n, k, m), rows);
        let xv: Vec<f32> = (0..rows).map(|_| rng.range(-1.0, 1.0) as f32).collect();
        let op = KpAggregate { idx: idx(&ids), k, infl: Arc::new(infl.clone()), m };
        let x = Tensor::from_vec(xv.clone(), (rows, 1), &candle_core::Device::Cpu).unwrap();
        let y: Vec<f32> = x.apply_op1(op).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        for i in 0..n {
            for mi in 0..m {
                let mut want = 0f32;
                for j in 0..k {
                    let (s, h) = (ids[i * k + j] as usize, infl[(i * k + j) * m + mi]);
                    if s < rows && h != 0.0 {
                        want += h * xv[s];
                    }
                }
                assert_eq!(y[i * m + mi].to_bits(), want.to_bits(), "query {i} kernel point {mi}");
            }
        }
    }

    /// Enough queries that every backward range takes two chunks of the aggregation
    /// gradient and the final sum spans several pieces: both gradients against sequential
    /// f64 sums; and without a gradient for x (the first layer's constant input), the same
    /// weight gradient.
    #[test]
    fn kp_conv_backward_over_ranges_and_chunks_matches_sequential_sums() {
        let (n, k, m, c, o, rows) = (2000usize, 5usize, 3usize, 64usize, 4usize, 300usize);
        let mut rng = crate::rng::Rng::new(9);
        let (ids, infl) = random_table(&mut rng, (n, k, m), rows);
        let counts: Vec<f32> = (0..n).map(|i| (i % 3 + 1) as f32).collect();
        let op = KpAggregate { idx: idx(&ids), k, infl: Arc::new(infl.clone()), m };
        let (x, w) = (
            Var::from_tensor(&uniform(&[rows, c], -1.0, 1.0, 10)).unwrap(),
            Var::from_tensor(&uniform(&[m * c, o], -1.0, 1.0, 12)).unwrap(),
        );
        let g = uniform(&[n, o], -1.0, 1.0, 11);
        let grads = |x: &Tensor| {
            (kp_conv(x, op.clone(), &w, counts.clone()).unwrap() * &g).unwrap().sum_all().unwrap().backward().unwrap()
        };
        let flat = |t: &Tensor| -> Vec<f64> { t.flatten_all().unwrap().to_vec1().unwrap() };
        let both = grads(x.as_tensor());
        let (dx, dw) = (flat(both.get(&x).unwrap()), flat(both.get(&w).unwrap()));
        let (gv, wv, xv) = (flat(&g), flat(&w), flat(&x));
        let mut want_dx = vec![0f64; rows * c];
        let mut want_dw = vec![0f64; m * c * o];
        for i in 0..n {
            let dyc: Vec<f64> = (0..o).map(|q| gv[i * o + q] / counts[i] as f64).collect();
            for j in 0..k {
                let s = ids[i * k + j] as usize;
                for mi in 0..m {
                    let h = infl[(i * k + j) * m + mi] as f64;
                    if s >= rows || h == 0.0 {
                        continue;
                    }
                    for ch in 0..c {
                        let r = mi * c + ch;
                        let dagg: f64 = (0..o).map(|q| dyc[q] * wv[r * o + q]).sum();
                        want_dx[s * c + ch] += h * dagg;
                        for q in 0..o {
                            want_dw[r * o + q] += h * xv[s * c + ch] * dyc[q];
                        }
                    }
                }
            }
        }
        assert!(rows * c > SUM_CHUNK && n / BWD_PARTS > DAGG_CHUNK / (m * c), "a range in one chunk");
        for (what, got, want) in [("dx", &dx, &want_dx), ("dw", &dw, &want_dw)] {
            let err = got.iter().zip(want).fold(0f64, |e, (a, b)| e.max((a - b).abs()));
            assert!(err < 1e-9, "{what}: max abs difference {err:e}");
        }
        let constant = grads(&x.as_tensor().detach());
        assert_eq!(flat(constant.get(&w).unwrap()), dw, "the weight gradient without one for x");
    }
}
