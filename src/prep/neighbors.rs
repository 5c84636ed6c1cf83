//! Radius-neighbour and nearest-within-radius index tables.
//!
//! Kept: supports with f32 squared distance (dx²+dy²+dz², in that order) strictly below
//! r², as the reference's nanoflann search. Order: by distance, ties by support index
//! (canonical; the reference's unstable sort orders ties arbitrarily, docs/FORMATS.md).
//!
//! The search is a dense cell grid (points sorted by cell, x fastest; cell = r for radius
//! searches, r / 1.5 for nearest-only ones): a query scans, for each (y, z) cell row that
//! can hold points within r, the one contiguous run of cells overlapping [x - r, x + r].
//! Nearest-only queries scan within r / 4 first and go on to r only when nothing is found
//! that near. The runs' distances are computed 16 (AVX-512F) or 8 (AVX2) at a time where
//! the CPU has it, with the scalar code's operations. On 128x128 RGB-D clouds this is
//! several times faster than KD-tree radius queries (docs/BENCHMARKS.md), and exact.

use crate::cpu::Simd;
use crate::geom::ifloor;
use rayon::prelude::*;

/// A dense index table: `width` columns per query row, padded with `shadow` (= the
/// support count, "no neighbour").
#[derive(Clone, Debug, PartialEq)]
pub struct IndexTable {
    pub width: usize,
    pub shadow: i32,
    pub idx: Vec<i32>,
}

impl IndexTable {
    pub fn row(&self, i: usize) -> &[i32] {
        &self.idx[i * self.width..(i + 1) * self.width]
    }
}

/// Supports bucketed into cubic cells of side `cell` over their bounding box.
pub struct CellGrid {
    cell: f32,
    origin: [f32; 3],
    dims: [usize; 3],
    /// Cell c holds entries start[c]..start[c + 1] of the arrays below.
    start: Vec<u32>,
    /// Support coordinates (one array per axis, so a run's distances vectorise) and
    /// indices, in cell order then index order.
    xyz: [Vec<f32>; 3],
    ids: Vec<u32>,
    /// The scan kernels this CPU runs (detected at run time).
    kernel: Simd,
}

/// The nearest-only search's first, smaller scan radius, relative to r.
const NEAR_FIRST: f32 = 0.25;
/// Cells beyond this per axis fall back to coarser cells (far outliers stretch the box).
const MAX_DIM: usize = 512;
/// Cells per radius for radius searches. Smaller cells scan less volume but more, shorter
/// runs; on 128x128 clouds 1.5 and 2 were 10-30 % slower (docs/BENCHMARKS.md).
const SUB: f32 = 1.0;
/// Cells per radius for nearest-only searches, which stop early: there smaller cells
/// were faster (1.5: up and p2i tables 25 % faster than with 1).
const SUB_NEAREST: f32 = 1.5;

impl CellGrid {
    /// A grid for searches of radius `r`, `sub` cells per radius.
    pub fn new(points: &[[f32; 3]], r: f32, sub: f32) -> Self {
        let mut mn = [f32::INFINITY; 3];
        let mut mx = [f32::NEG_INFINITY; 3];
        for p in points {
            for c in 0..3 {
                mn[c] = mn[c].min(p[c]);
                mx[c] = mx[c].max(p[c]);
            }
        }
        if points.is_empty() {
            mn = [0.0; 3];
            mx = [0.0; 3];
        }
        let extent = (0..3).map(|c| mx[c] - mn[c]).fold(0.0f32, f32::max);
        let cell = (r / sub).max(extent / MAX_DIM as f32).max(f32::MIN_POSITIVE);
        let dims: [usize; 3] = std::array::from_fn(|c| ((mx[c] - mn[c]) / cell) as usize + 1);
        let mut g = CellGrid {
            cell,
            origin: mn,
            dims,
            start: Vec::new(),
            xyz: Default::default(),
            ids: Vec::new(),
            kernel: Simd::detect(),
        };
        let n_cells = dims[0] * dims[1] * dims[2];
        let cells: Vec<usize> = points.iter().map(|p| g.cell_of(p)).collect();
        let mut start = vec![0u32; n_cells + 1];
        for &c in &cells {
            start[c + 1] += 1;
        }
        for c in 0..n_cells {
            start[c + 1] += start[c];
        }
        let mut fill = start.clone();
        let mut xyz = [vec![0.0; points.len()], vec![0.0; points.len()], vec![0.0; points.len()]];
        let mut ids = vec![0u32; points.len()];
        for (i, (&c, p)) in cells.iter().zip(points).enumerate() {
            let at = fill[c] as usize;
            (0..3).for_each(|a| xyz[a][at] = p[a]);
            ids[at] = i as u32;
            fill[c] += 1;
        }
        g.start = start;
        g.xyz = xyz;
        g.ids = ids;
        g
    }

    fn cell_of(&self, p: &[f32; 3]) -> usize {
        let i: [usize; 3] = std::array::from_fn(|c| {
            (ifloor(((p[c] - self.origin[c]) / self.cell) as f64) as isize).clamp(0, self.dims[c] as isize - 1) as usize
        });
        i[0] + self.dims[0] * (i[1] + self.dims[1] * i[2])
    }

    /// Appends every support strictly within r of q as packed (distance bits, index)
    /// keys: positive f32 bits order like the values, so sorting the u64 sorts by
    /// (distance, index).
    fn within(&self, q: &[f32; 3], r: f32, out: &mut Vec<u64>) {
        let r2 = r * r;
        self.scan(
            q,
            r,
            |_| r2 * (1.0 + MARGIN),
            |a, b| {
                let run = self.run(a, b);
                // SAFETY: `kernel` names only instruction sets detected at run time.
                match self.kernel {
                    #[cfg(target_arch = "x86_64")]
                    Simd::Avx512 => unsafe { run.within_avx512(q, r2, out) },
                    #[cfg(target_arch = "x86_64")]
                    Simd::Avx2 => unsafe { run.within_avx2(q, r2, out) },
                    Simd::Portable => run.within(q, r2, out),
                }
            },
        );
    }

    /// Supports a..b of the cell order.
    fn run(&self, a: usize, b: usize) -> Run<'_> {
        let [xs, ys, zs] = &self.xyz;
        Run { xs: &xs[a..b], ys: &ys[a..b], zs: &zs[a..b], ids: &self.ids[a..b] }
    }

    /// The packed key of the nearest support strictly within r. Rows are visited own row
    /// first and skipped once farther than the best so far (ties kept, so the lowest index
    /// among equal distances still wins).
    fn nearest(&self, q: &[f32; 3], r: f32) -> Option<u64> {
        let r2 = r * r;
        let best = std::cell::Cell::new(u64::MAX);
        let bound = |_: ()| {
            let b = best.get();
            if b == u64::MAX {
                r2 * (1.0 + MARGIN)
            } else {
                f32::from_bits((b >> 32) as u32) * (1.0 + MARGIN) + f32::MIN_POSITIVE
            }
        };
        let visit = |a, b| {
            let run = self.run(a, b);
            // SAFETY: `kernel` names only instruction sets detected at run time.
            let found = match self.kernel {
                #[cfg(target_arch = "x86_64")]
                Simd::Avx512 => unsafe { run.nearest_avx512(q, r2) },
                #[cfg(target_arch = "x86_64")]
                Simd::Avx2 => unsafe { run.nearest_avx2(q, r2) },
                Simd::Portable => run.nearest(q, r2),
            };
            best.set(best.get().min(found))
        };
        // The nearest support usually lies well inside r: first scan only the cells
        // within r·NEAR_FIRST of q. A support found nearer than that is the nearest of
        // all, ties included (any support as near lies in those cells too).
        let near = r * NEAR_FIRST;
        self.scan(q, near, &bound, &visit);
        let b = best.get();
        if b != u64::MAX && f32::from_bits((b >> 32) as u32) < near * near * (1.0 - MARGIN) {
            return Some(b);
        }
        self.scan(q, r, bound, visit);
        (best.get() != u64::MAX).then(|| best.get())
    }

    /// Calls `visit(a, b)` with the run of supports of every (y, z) cell row whose
    /// squared gap to q is below `bound(())` (re-evaluated per row), the query's own row
    /// first; x is limited to the cells overlapping [q - r, q + r].
    fn scan(&self, q: &[f32; 3], r: f32, bound: impl Fn(()) -> f32, mut visit: impl FnMut(usize, usize)) {
        let d = self.dims.map(|x| x as isize);
        // Cell ranges overlapping [q - r, q + r] per axis (clamped to the grid), with a
        // margin far above f32 rounding so that no support within r is skipped.
        let span = |c: usize| {
            let lo = ifloor(((q[c] - r - self.origin[c]) / self.cell - MARGIN) as f64) as isize;
            let hi = ifloor(((q[c] + r - self.origin[c]) / self.cell + MARGIN) as f64) as isize;
            (lo.max(0), hi.min(d[c] - 1))
        };
        let ((x0, x1), (y0, y1), (z0, z1)) = (span(0), span(1), span(2));
        if x0 > x1 {
            return;
        }
        // Squared distance from q to a cell's slab along one axis.
        let gap = |c: usize, i: isize| {
            let lo = self.origin[c] + i as f32 * self.cell;
            let g = (lo - q[c]).max(q[c] - (lo + self.cell)).max(0.0);
            g * g
        };
        let own = |c: usize| (ifloor(((q[c] - self.origin[c]) / self.cell) as f64) as isize).clamp(0, d[c] - 1);
        let (yq, zq) = (own(1), own(2));
        let own_row = [(yq, zq)].into_iter().filter(|&(y, z)| (y0..=y1).contains(&y) && (z0..=z1).contains(&z));
        let others = (z0..=z1).flat_map(|z| (y0..=y1).map(move |y| (y, z))).filter(|&(y, z)| (y, z) != (yq, zq));
        for (y, z) in own_row.chain(others) {
            if gap(2, z) + gap(1, y) >= bound(()) {
                continue;
            }
            let row = (d[0] * (y + d[1] * z)) as usize;
            visit(self.start[row + x0 as usize] as usize, self.start[row + x1 as usize + 1] as usize);
        }
    }
}

/// One contiguous run of supports (a cell row's x range).
struct Run<'a> {
    xs: &'a [f32],
    ys: &'a [f32],
    zs: &'a [f32],
    ids: &'a [u32],
}

impl Run<'_> {
    /// Appends the key of every support with squared distance below r2, in run order.
    fn within(&self, q: &[f32; 3], r2: f32, out: &mut Vec<u64>) {
        // Branch-free compaction: about half the candidates are kept, at random.
        let mut n = out.len();
        out.resize(n + self.ids.len(), 0);
        for (((&x, &y), &z), &id) in self.xs.iter().zip(self.ys).zip(self.zs).zip(self.ids) {
            let (dx, dy, dz) = (x - q[0], y - q[1], z - q[2]);
            let dist = dx * dx + dy * dy + dz * dz;
            out[n] = key(dist, id);
            n += (dist < r2) as usize;
        }
        out.truncate(n);
    }

    /// The smallest key with squared distance below r2 (u64::MAX if none).
    fn nearest(&self, q: &[f32; 3], r2: f32) -> u64 {
        let mut best = u64::MAX;
        for (((&x, &y), &z), &id) in self.xs.iter().zip(self.ys).zip(self.zs).zip(self.ids) {
            let (dx, dy, dz) = (x - q[0], y - q[1], z - q[2]);
            let dist = dx * dx + dy * dy + dz * dz;
            if dist < r2 {
                best = best.min(key(dist, id));
            }
        }
        best
    }

    /// Keys of supports j..j + 16 (lanes past the run masked off) as two halves of 8, and
    /// the mask of those below r2 — the same f32 operations in the same order as the
    /// scalar code (no FMA), so the same distances.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    fn keys16(&self, j: usize, q: &[f32; 3], r2: f32) -> ([std::arch::x86_64::__m512i; 2], u16) {
        use std::arch::x86_64::*;
        let n = self.ids.len();
        assert!(j < n && self.xs.len() == n && self.ys.len() == n && self.zs.len() == n);
        let m: __mmask16 = if n - j >= 16 { 0xffff } else { (1u16 << (n - j)) - 1 };
        // SAFETY: the masked loads read only lanes j..min(j + 16, n), all in bounds.
        let (x, y, z, id) = unsafe {
            (
                _mm512_maskz_loadu_ps(m, self.xs.as_ptr().add(j)),
                _mm512_maskz_loadu_ps(m, self.ys.as_ptr().add(j)),
                _mm512_maskz_loadu_ps(m, self.zs.as_ptr().add(j)),
                _mm512_maskz_loadu_epi32(m, self.ids.as_ptr().add(j) as *const i32),
            )
        };
        let (dx, dy, dz) = (
            _mm512_sub_ps(x, _mm512_set1_ps(q[0])),
            _mm512_sub_ps(y, _mm512_set1_ps(q[1])),
            _mm512_sub_ps(z, _mm512_set1_ps(q[2])),
        );
        let d = _mm512_add_ps(_mm512_add_ps(_mm512_mul_ps(dx, dx), _mm512_mul_ps(dy, dy)), _mm512_mul_ps(dz, dz));
        let keep = _mm512_mask_cmp_ps_mask::<_CMP_LT_OQ>(m, d, _mm512_set1_ps(r2));
        let bits = _mm512_castps_si512(d);
        let join = |id8: __m256i, d8: __m256i| {
            _mm512_or_si512(_mm512_slli_epi64::<32>(_mm512_cvtepu32_epi64(d8)), _mm512_cvtepu32_epi64(id8))
        };
        let lo = join(_mm512_castsi512_si256(id), _mm512_castsi512_si256(bits));
        let hi = join(_mm512_extracti64x4_epi64::<1>(id), _mm512_extracti64x4_epi64::<1>(bits));
        ([lo, hi], keep)
    }

    /// [`Run::within`] 16 supports at a time: the same keys, in some other order (callers sort).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    fn within_avx512(&self, q: &[f32; 3], r2: f32, out: &mut Vec<u64>) {
        use std::arch::x86_64::*;
        // Room for every key plus one full 8-key store past the last.
        out.reserve(self.ids.len() + 8);
        for j in (0..self.ids.len()).step_by(16) {
            let (keys, keep) = self.keys16(j, q, r2);
            for (half, keys) in keys.into_iter().enumerate() {
                let k8 = (keep >> (8 * half)) as u8;
                // SAFETY: the store writes 8 keys at len <= (length on entry) + j, inside
                // the reserve; set_len covers only the keys compressed to the front.
                unsafe {
                    let at = out.as_mut_ptr().add(out.len()) as *mut __m512i;
                    _mm512_storeu_si512(at, _mm512_maskz_compress_epi64(k8, keys));
                    out.set_len(out.len() + k8.count_ones() as usize);
                }
            }
        }
    }

    /// [`Run::nearest`] 16 supports at a time.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    fn nearest_avx512(&self, q: &[f32; 3], r2: f32) -> u64 {
        use std::arch::x86_64::*;
        let mut best = u64::MAX;
        for j in (0..self.ids.len()).step_by(16) {
            let ([lo, hi], keep) = self.keys16(j, q, r2);
            // Unselected lanes count as u64::MAX.
            best = best
                .min(_mm512_mask_reduce_min_epu64(keep as u8, lo))
                .min(_mm512_mask_reduce_min_epu64((keep >> 8) as u8, hi));
        }
        best
    }

    /// Keys of supports j..j + 8 (lanes past the run masked off) as two halves of 4, and
    /// the mask of those below r2, as [`Run::keys16`] does with AVX2 only.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn keys8(&self, j: usize, q: &[f32; 3], r2: f32) -> ([std::arch::x86_64::__m256i; 2], u8) {
        use std::arch::x86_64::*;
        let n = self.ids.len();
        assert!(j < n && self.xs.len() == n && self.ys.len() == n && self.zs.len() == n);
        let live = (n - j).min(8);
        let lanes = _mm256_cmpgt_epi32(_mm256_set1_epi32(live as i32), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
        // SAFETY: the masked loads read only lanes j..j + live, all in bounds (the others
        // read as zero and are dropped from the mask below).
        let (x, y, z, id) = unsafe {
            (
                _mm256_maskload_ps(self.xs.as_ptr().add(j), lanes),
                _mm256_maskload_ps(self.ys.as_ptr().add(j), lanes),
                _mm256_maskload_ps(self.zs.as_ptr().add(j), lanes),
                _mm256_maskload_epi32(self.ids.as_ptr().add(j) as *const i32, lanes),
            )
        };
        let (dx, dy, dz) = (
            _mm256_sub_ps(x, _mm256_set1_ps(q[0])),
            _mm256_sub_ps(y, _mm256_set1_ps(q[1])),
            _mm256_sub_ps(z, _mm256_set1_ps(q[2])),
        );
        let d = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(dx, dx), _mm256_mul_ps(dy, dy)), _mm256_mul_ps(dz, dz));
        let below = _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_LT_OQ>(d, _mm256_set1_ps(r2))) as u8;
        let keep = below & ((1u16 << live) - 1) as u8;
        let bits = _mm256_castps_si256(d);
        let join = |id4: __m128i, d4: __m128i| {
            _mm256_or_si256(_mm256_slli_epi64::<32>(_mm256_cvtepu32_epi64(d4)), _mm256_cvtepu32_epi64(id4))
        };
        let lo = join(_mm256_castsi256_si128(id), _mm256_castsi256_si128(bits));
        let hi = join(_mm256_extracti128_si256::<1>(id), _mm256_extracti128_si256::<1>(bits));
        ([lo, hi], keep)
    }

    /// [`Run::within`] 8 supports at a time with AVX2: the same keys, in some other order.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn within_avx2(&self, q: &[f32; 3], r2: f32, out: &mut Vec<u64>) {
        use std::arch::x86_64::*;
        // Room for every key plus one full 4-key store past the last.
        out.reserve(self.ids.len() + 4);
        for j in (0..self.ids.len()).step_by(8) {
            let (keys, keep) = self.keys8(j, q, r2);
            for (half, keys) in keys.into_iter().enumerate() {
                let k4 = (keep >> (4 * half)) & 0xf;
                // SAFETY: the load reads one table row (eight u32). The store writes 4 keys
                // at len <= (length on entry) + (supports scanned before this half) <=
                // (length on entry) + run length, so inside the reserve of run length + 4;
                // set_len covers only the keys packed to the front.
                unsafe {
                    let perm = _mm256_loadu_si256(COMPRESS4[k4 as usize].as_ptr().cast());
                    let packed = _mm256_permutevar8x32_epi32(keys, perm);
                    _mm256_storeu_si256(out.as_mut_ptr().add(out.len()).cast(), packed);
                    out.set_len(out.len() + k4.count_ones() as usize);
                }
            }
        }
    }

    /// [`Run::nearest`] 8 supports at a time with AVX2. Keys are below 2^63 (a distance's
    /// sign bit is clear), so signed 64-bit comparisons order them.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn nearest_avx2(&self, q: &[f32; 3], r2: f32) -> u64 {
        use std::arch::x86_64::*;
        let none = _mm256_set1_epi64x(i64::MAX);
        let mut best = none;
        for j in (0..self.ids.len()).step_by(8) {
            let (keys, keep) = self.keys8(j, q, r2);
            for (half, keys) in keys.into_iter().enumerate() {
                let k4 = (keep >> (4 * half)) & 0xf;
                let sel =
                    _mm256_cmpgt_epi64(_mm256_and_si256(_mm256_set1_epi64x(k4 as i64), BIT4), _mm256_setzero_si256());
                let k = _mm256_blendv_epi8(none, keys, sel);
                best = _mm256_blendv_epi8(best, k, _mm256_cmpgt_epi64(best, k));
            }
        }
        let mut lanes = [0i64; 4];
        // SAFETY: `lanes` holds four i64.
        unsafe { _mm256_storeu_si256(lanes.as_mut_ptr().cast(), best) };
        let m = lanes.into_iter().min().expect("four lanes");
        if m == i64::MAX {
            u64::MAX
        } else {
            m as u64
        }
    }
}

/// Per 4-bit lane mask: the permutation of eight u32 that packs the selected u64 lanes
/// to the front, in order.
#[cfg(target_arch = "x86_64")]
static COMPRESS4: [[u32; 8]; 16] = {
    let mut t = [[0u32; 8]; 16];
    let mut m = 0;
    while m < 16 {
        let (mut lane, mut at) = (0, 0);
        while lane < 4 {
            if m & (1 << lane) != 0 {
                t[m][2 * at] = 2 * lane as u32;
                t[m][2 * at + 1] = 2 * lane as u32 + 1;
                at += 1;
            }
            lane += 1;
        }
        m += 1;
    }
    t
};

/// Lane i of four u64 holds bit i: tests a 4-bit mask lane by lane.
#[cfg(target_arch = "x86_64")]
const BIT4: std::arch::x86_64::__m256i = unsafe { std::mem::transmute([1i64, 2, 4, 8]) };

/// (distance bits, index): positive f32 bits order like the values.
fn key(dist: f32, idx: u32) -> u64 {
    ((dist.to_bits() as u64) << 32) | idx as u64
}

/// Margin far above f32 rounding in the cell bounds: no support within r is skipped.
const MARGIN: f32 = 1e-3;

/// For each query: the untruncated count within r and the first `keep` supports by
/// (distance, index), padded with the shadow.
fn search(supports: &[[f32; 3]], queries: &[[f32; 3]], r: f32, keep: usize) -> (Vec<i32>, Vec<u32>) {
    if keep == 0 {
        // No table to fill (and no rows to pair the queries with): the counts alone.
        return (Vec::new(), radius_counts(supports, queries, r));
    }
    let grid = CellGrid::new(supports, r, SUB);
    let shadow = supports.len() as i32;
    const CHUNK: usize = 256;
    // Every chunk fills its own slice of the final tables: no per-chunk buffers to join.
    let mut idx = vec![shadow; queries.len() * keep];
    let mut counts = vec![0u32; queries.len()];
    queries.par_chunks(CHUNK).zip(idx.par_chunks_mut(CHUNK * keep)).zip(counts.par_chunks_mut(CHUNK)).for_each_init(
        Vec::new,
        |buf, ((chunk, idx), counts)| {
            for ((q, row), count) in chunk.iter().zip(idx.chunks_mut(keep)).zip(counts) {
                buf.clear();
                grid.within(q, r, buf);
                *count = buf.len() as u32;
                buf.sort_unstable();
                buf.truncate(keep);
                for (dst, &k) in row.iter_mut().zip(buf.iter()) {
                    *dst = (k & 0xffff_ffff) as i32;
                }
            }
        },
    );
    (idx, counts)
}

/// How many supports lie strictly within r of each query (for limit calibration).
pub fn radius_counts(supports: &[[f32; 3]], queries: &[[f32; 3]], r: f32) -> Vec<u32> {
    let grid = CellGrid::new(supports, r, SUB);
    queries
        .par_iter()
        .map_init(Vec::new, |buf, q| {
            buf.clear();
            grid.within(q, r, buf);
            buf.len() as u32
        })
        .collect()
}

/// Radius neighbours of every query, truncated to `limit` columns; the table has
/// min(limit, largest count) columns, as the reference. Also returns the untruncated
/// counts.
pub fn radius_table(supports: &[[f32; 3]], queries: &[[f32; 3]], r: f32, limit: usize) -> (IndexTable, Vec<u32>) {
    let keep = limit.min(supports.len());
    let (idx, counts) = search(supports, queries, r, keep);
    let width = counts.iter().copied().max().unwrap_or(0) as usize;
    let width = width.min(keep);
    let shadow = supports.len() as i32;
    let idx = if width == keep { idx } else { narrow(&idx, keep, width, |i| i) };
    (IndexTable { width, shadow, idx }, counts)
}

/// Up to `k` nearest supports strictly within `r` of each query, by (distance, index);
/// as many columns as the largest neighbourhood, at most `k`.
pub fn knn_within(supports: &[[f32; 3]], queries: &[[f32; 3]], r: f32, k: usize) -> IndexTable {
    let shadow = supports.len() as i32;
    if supports.is_empty() {
        return IndexTable { width: k, shadow, idx: vec![shadow; queries.len() * k] };
    }
    if k == 1 {
        // Nearest only (p2i, up): a pruned scan.
        let grid = CellGrid::new(supports, r, SUB_NEAREST);
        let idx = queries.par_iter().map(|q| grid.nearest(q, r).map_or(shadow, |k| (k & 0xffff_ffff) as i32)).collect();
        return IndexTable { width: 1, shadow, idx };
    }
    // As the reference's collate: the table is as wide as the largest neighbourhood (at
    // most k), so a row that fills it has no shadow entry to join a max.
    radius_table(supports, queries, r, k).0
}

/// A `keep`-wide table cut to its first `width` columns, entries mapped by `map`.
fn narrow(idx: &[i32], keep: usize, width: usize, map: impl Fn(i32) -> i32) -> Vec<i32> {
    let rows = idx.chunks(keep.max(1));
    // Sized up front: a flat_map's collect grows (and re-copies) a table of ~10^6 entries.
    let mut out = Vec::with_capacity(rows.len() * width);
    for row in rows {
        out.extend(row[..width].iter().map(|&i| map(i)));
    }
    out
}

/// The level-0 conv (`limit`), p2i and i2p (`k`) tables from one search, when the
/// level-0 cloud is exactly the image's non-hole pixels in pixel order (3DMatch): then
/// an image point within r of a level-0 point is that level-0 point's pixel, so all
/// three tables are cuts of the conv search (same f32 distances, and the pixel map keeps
/// index order, hence tie order). None when that does not hold exactly — level 0 is
/// not the pixels (ScanNet's voxels), a dropped pixel is not at the origin, or the
/// origin lies within r of a point — and the caller searches separately.
pub fn pixel_level_tables(
    img: &[[f32; 3]],
    pts: &[[f32; 3]],
    r: f32,
    limit: usize,
    k: usize,
) -> Option<(IndexTable, IndexTable, IndexTable)> {
    let mut pixel_of = Vec::with_capacity(pts.len());
    let mut level_of = vec![-1i32; img.len()];
    for (i, p) in img.iter().enumerate() {
        if super::pyramid::is_point(p) {
            if pts.get(pixel_of.len()) != Some(p) {
                return None;
            }
            level_of[i] = pixel_of.len() as i32;
            pixel_of.push(i as i32);
        } else if p.iter().any(|&c| c != 0.0) {
            return None;
        }
    }
    let near_origin = pts.iter().any(|p| p[0] * p[0] + p[1] * p[1] + p[2] * p[2] < r * r * (1.0 + MARGIN));
    // r² must be positive for every point to be its own neighbour (p2i and the widths rely on it).
    if pixel_of.len() != pts.len() || pts.is_empty() || near_origin || limit.max(k) == 0 || !(r * r > 0.0) {
        return None;
    }
    let keep = limit.max(k).min(pts.len());
    let (idx, counts) = search(pts, pts, r, keep);
    let most = counts.iter().copied().max().unwrap_or(0) as usize;
    let (n, shadow_img) = (pts.len() as i32, img.len() as i32);
    let (wc, wi) = (limit.min(most).min(keep), k.min(most).min(keep));
    let i2p = IndexTable {
        width: wi,
        shadow: shadow_img,
        idx: narrow(&idx, keep, wi, |i| if i == n { shadow_img } else { pixel_of[i as usize] }),
    };
    // A point's own pixel: its nearest level-0 point is its conv row's first entry.
    let p2i = IndexTable {
        width: 1,
        shadow: n,
        idx: level_of.iter().map(|&j| if j < 0 { n } else { idx[j as usize * keep] }).collect(),
    };
    let conv = IndexTable { width: wc, shadow: n, idx: if wc == keep { idx } else { narrow(&idx, keep, wc, |i| i) } };
    Some((conv, p2i, i2p))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sq(a: &[f32; 3], b: &[f32; 3]) -> f32 {
        let (dx, dy, dz) = (a[0] - b[0], a[1] - b[1], a[2] - b[2]);
        dx * dx + dy * dy + dz * dz
    }

    fn brute(supports: &[[f32; 3]], q: &[f32; 3], r: f32) -> Vec<i32> {
        let mut v: Vec<(f32, i32)> =
            supports.iter().enumerate().map(|(i, s)| (sq(s, q), i as i32)).filter(|&(d, _)| d < r * r).collect();
        v.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        v.into_iter().map(|x| x.1).collect()
    }

    #[test]
    fn nearest_matches_brute_force_inside_and_beyond_the_first_scan() {
        // Quantised coordinates make ties; queries off the supports put the nearest at
        // every distance up to r, so both the first (r / 4) scan and the full one answer.
        let mut rng = crate::rng::Rng::new(11);
        let mut q = |n: usize, step: f64| -> Vec<[f32; 3]> {
            (0..n).map(|_| std::array::from_fn(|_| ((rng.range(0.0, 0.5) / step).round() * step) as f32)).collect()
        };
        let supports = q(2000, 0.01);
        let queries = q(3000, 0.0025);
        for r in [0.05f32, 0.1] {
            let got = knn_within(&supports, &queries, r, 1);
            let (mut first, mut second) = (0, 0);
            for (i, p) in queries.iter().enumerate() {
                let b = brute(&supports, p, r);
                let want = b.first().copied().unwrap_or(supports.len() as i32);
                assert_eq!(got.idx[i], want, "r {r} query {i}");
                match b.first() {
                    Some(&j) if sq(&supports[j as usize], p) < (r * NEAR_FIRST).powi(2) => first += 1,
                    Some(_) => second += 1,
                    None => {}
                }
            }
            assert!(first > 100 && second > 100, "both scans exercised at r {r}: {first} / {second}");
        }
    }

    #[test]
    fn tables_match_brute_force_including_grid_ties_and_outliers() {
        // A mm-quantised pixel-like grid has many exactly equal distances; the far point
        // and the points at the origin (holes) stretch the box.
        let mut pts = vec![[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [40.0, -3.0, 9.0]];
        for i in 0..40 {
            for j in 0..40 {
                pts.push([i as f32 * 0.01, j as f32 * 0.01, 1.0 + ((i * j) % 3) as f32 * 0.001]);
            }
        }
        let queries: Vec<[f32; 3]> = pts.iter().step_by(7).copied().chain([[0.2, 0.2, 0.97]]).collect();
        let (t, counts) = radius_table(&pts, &queries, 0.035, 30);
        assert!(t.width == 30 && counts.iter().any(|&c| c > 30));
        let knn = knn_within(&pts, &queries, 0.035, 5);
        let nearest = knn_within(&pts, &queries, 0.035, 1);
        for (i, q) in queries.iter().enumerate() {
            let b = brute(&pts, q, 0.035);
            assert_eq!(counts[i] as usize, b.len());
            let pad =
                |n: usize| b.iter().copied().chain(std::iter::repeat(pts.len() as i32)).take(n).collect::<Vec<_>>();
            assert_eq!(t.row(i), &pad(30)[..], "query {i}");
            assert_eq!(knn.row(i), &pad(5)[..], "knn query {i}");
            assert_eq!(nearest.row(i), &pad(1)[..], "nearest query {i}");
        }
        let far = knn_within(&pts, &[[9.0, 9.0, 9.0]], 0.1, 1);
        assert_eq!(far.idx, vec![pts.len() as i32]);
        // The table is only as wide as the largest neighbourhood.
        let (narrow, _) = radius_table(&pts[3..6], &pts[3..6], 0.015, 30);
        assert_eq!(narrow.width, 3, "the middle point: itself and two at 1 cm");
    }

    #[test]
    fn simd_scans_keep_the_keys_of_the_scalar_scan() {
        #[cfg(target_arch = "x86_64")]
        {
            type Within = fn(&Run, &[f32; 3], f32, &mut Vec<u64>);
            type Nearest = fn(&Run, &[f32; 3], f32) -> u64;
            // SAFETY (every closure): the kernel's instruction set is detected before it is listed.
            let mut kernels: Vec<(&str, Within, Nearest)> = Vec::new();
            if std::arch::is_x86_feature_detected!("avx512f") {
                kernels.push((
                    "avx512",
                    |r, q, r2, out| unsafe { r.within_avx512(q, r2, out) },
                    |r, q, r2| unsafe { r.nearest_avx512(q, r2) },
                ));
            }
            if std::arch::is_x86_feature_detected!("avx2") {
                kernels.push((
                    "avx2",
                    |r, q, r2, out| unsafe { r.within_avx2(q, r2, out) },
                    |r, q, r2| unsafe { r.nearest_avx2(q, r2) },
                ));
            }
            if kernels.is_empty() {
                eprintln!("skipped: neither AVX2 nor AVX-512F on this machine");
            }
            let mut rng = crate::rng::Rng::new(3);
            for n in [0usize, 1, 3, 4, 5, 7, 8, 9, 15, 16, 17, 40, 100] {
                let v = |rng: &mut crate::rng::Rng| (0..n).map(|_| rng.uniform() as f32).collect::<Vec<f32>>();
                let (xs, ys, zs) = (v(&mut rng), v(&mut rng), v(&mut rng));
                let ids: Vec<u32> = (0..n as u32).map(|i| i * 7 + 1).collect();
                let run = Run { xs: &xs, ys: &ys, zs: &zs, ids: &ids };
                // The second query lies near the origin, where masked-off lanes read as 0.
                for q in [[0.5, 0.4, 0.6], [0.05, 0.1, 0.0]] {
                    let mut a = vec![9u64];
                    run.within(&q, 0.2, &mut a);
                    a.sort_unstable();
                    assert!(n < 40 || a.len() > 2, "some kept, n = {n}");
                    for (name, within, nearest) in &kernels {
                        let mut b = vec![9u64];
                        within(&run, &q, 0.2, &mut b);
                        assert_eq!(b[0], 9, "{name}: appended after what was there");
                        b.sort_unstable();
                        assert_eq!(a, b, "{name}, n = {n}");
                        let near = nearest(&run, &q, 0.2);
                        assert_eq!(near, run.nearest(&q, 0.2), "{name}, n = {n}");
                        assert_eq!(near, a.get(1).copied().unwrap_or(u64::MAX), "{name}, n = {n}");
                    }
                }
            }
        }
    }

    #[test]
    fn pixel_level_tables_equal_the_three_separate_searches() {
        // A 30x30 pixel-like cloud on a tilted plane, quantised so that ties occur, with holes.
        let mut img = Vec::new();
        for v in 0..30 {
            for u in 0..30 {
                let hole = (u * 7 + v * 3) % 11 == 0;
                let z = 1.0 + ((u + 2 * v) / 4) as f32 * 0.004;
                img.push(if hole { [0.0; 3] } else { [(u as f32 - 14.5) * 0.01 * z, (v as f32 - 14.5) * 0.01 * z, z] });
            }
        }
        let pts = crate::prep::pyramid::filter_holes(&img);
        let (r, limit, k) = (0.035, 20, 9);
        let (conv, p2i, i2p) = pixel_level_tables(&img, &pts, r, limit, k).expect("level 0 is the pixels");
        assert_eq!(conv, radius_table(&pts, &pts, r, limit).0);
        assert_eq!(p2i, knn_within(&pts, &img, r, 1));
        assert_eq!(i2p, knn_within(&img, &pts, r, k));
        assert!(conv.width == limit && i2p.width == k && p2i.idx.contains(&(pts.len() as i32)));
        // Not exact, so not taken: a dropped pixel away from the origin (x = 0 exactly),
        // a point within r of the origin (holes would be its neighbours), other points.
        let mut on_axis = img.clone();
        on_axis[31] = [0.0, 0.2, 1.0];
        assert!(pixel_level_tables(&on_axis, &pts, r, limit, k).is_none());
        let mut close = img.clone();
        close[31] = [0.01, 0.01, 0.02];
        let close_pts = crate::prep::pyramid::filter_holes(&close);
        assert!(pixel_level_tables(&close, &close_pts, r, limit, k).is_none());
        assert!(pixel_level_tables(&img, &pts[1..], r, limit, k).is_none());
        assert!(pixel_level_tables(&img, &pts, 0.0, limit, 1).is_none(), "no point is its own neighbour");
    }
}
