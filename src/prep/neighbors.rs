//! Radius-neighbour and nearest-within-radius index tables.
//!
//! Kept: supports with f32 squared distance (dx²+dy²+dz², in that order) strictly below
//! r², as the reference's nanoflann search. Order: by distance, ties by support index
//! (canonical; the reference's unstable sort orders ties arbitrarily, docs/FORMATS.md).
//!
//! The search is a dense cell grid with cell = r (points sorted by cell, x fastest): a
//! query scans, for each (y, z) cell row that can hold points within r, the one
//! contiguous run of cells overlapping [x - r, x + r]. On 128x128 RGB-D clouds this is
//! several times faster than KD-tree radius queries (docs/BENCHMARKS.md), and exact.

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
    /// Cell c holds sorted[start[c]..start[c + 1]].
    start: Vec<u32>,
    /// (support point, support index), in cell order then index order.
    sorted: Vec<([f32; 3], u32)>,
}

/// Cells beyond this per axis fall back to coarser cells (far outliers stretch the box).
const MAX_DIM: usize = 512;
/// Cells per radius. Halving the cells scans less volume but more, shorter runs; on
/// 128x128 clouds that was not faster (docs/BENCHMARKS.md).
const SUB: f32 = 1.0;

impl CellGrid {
    pub fn new(points: &[[f32; 3]], r: f32) -> Self {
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
        let cell = (r / SUB).max(extent / MAX_DIM as f32).max(f32::MIN_POSITIVE);
        let dims: [usize; 3] = std::array::from_fn(|c| ((mx[c] - mn[c]) / cell) as usize + 1);
        let mut g = CellGrid { cell, origin: mn, dims, start: Vec::new(), sorted: Vec::new() };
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
        let mut sorted = vec![([0.0; 3], 0u32); points.len()];
        for (i, (&c, p)) in cells.iter().zip(points).enumerate() {
            sorted[fill[c] as usize] = (*p, i as u32);
            fill[c] += 1;
        }
        g.start = start;
        g.sorted = sorted;
        g
    }

    fn cell_of(&self, p: &[f32; 3]) -> usize {
        let i: [usize; 3] = std::array::from_fn(|c| {
            (((p[c] - self.origin[c]) / self.cell).floor() as isize).clamp(0, self.dims[c] as isize - 1) as usize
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
            |key, dist| {
                if dist < r2 {
                    out.push(key);
                }
            },
        );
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
        self.scan(q, r, bound, |key, dist| {
            if dist < r2 && key < best.get() {
                best.set(key);
            }
        });
        (best.get() != u64::MAX).then(|| best.get())
    }

    /// Calls `visit(key, dist)` for the supports of every (y, z) cell row whose squared
    /// gap to q is below `bound(())` (re-evaluated per row), the query's own row first;
    /// x is limited to the cells overlapping [q - r, q + r].
    fn scan(&self, q: &[f32; 3], r: f32, bound: impl Fn(()) -> f32, mut visit: impl FnMut(u64, f32)) {
        let d = self.dims.map(|x| x as isize);
        // Cell ranges overlapping [q - r, q + r] per axis (clamped to the grid), with a
        // margin far above f32 rounding so that no support within r is skipped.
        let span = |c: usize| {
            let lo = ((q[c] - r - self.origin[c]) / self.cell - MARGIN).floor() as isize;
            let hi = ((q[c] + r - self.origin[c]) / self.cell + MARGIN).floor() as isize;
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
        let own = |c: usize| (((q[c] - self.origin[c]) / self.cell).floor() as isize).clamp(0, d[c] - 1);
        let (yq, zq) = (own(1), own(2));
        let own_row = [(yq, zq)].into_iter().filter(|&(y, z)| (y0..=y1).contains(&y) && (z0..=z1).contains(&z));
        let others = (z0..=z1).flat_map(|z| (y0..=y1).map(move |y| (y, z))).filter(|&(y, z)| (y, z) != (yq, zq));
        for (y, z) in own_row.chain(others) {
            if gap(2, z) + gap(1, y) >= bound(()) {
                continue;
            }
            let row = (d[0] * (y + d[1] * z)) as usize;
            let (a, b) = (self.start[row + x0 as usize] as usize, self.start[row + x1 as usize + 1] as usize);
            for (s, idx) in &self.sorted[a..b] {
                let (dx, dy, dz) = (s[0] - q[0], s[1] - q[1], s[2] - q[2]);
                let dist = dx * dx + dy * dy + dz * dz;
                visit(((dist.to_bits() as u64) << 32) | *idx as u64, dist);
            }
        }
    }
}

/// Margin far above f32 rounding in the cell bounds: no support within r is skipped.
const MARGIN: f32 = 1e-3;

/// For each query: the untruncated count within r and the first `keep` supports by
/// (distance, index), padded with the shadow.
fn search(supports: &[[f32; 3]], queries: &[[f32; 3]], r: f32, keep: usize) -> (Vec<i32>, Vec<u32>) {
    let grid = CellGrid::new(supports, r);
    let shadow = supports.len() as i32;
    let chunks: Vec<(Vec<i32>, Vec<u32>)> = queries
        .par_chunks(256)
        .map_init(Vec::new, |buf, chunk| {
            let mut idx = Vec::with_capacity(chunk.len() * keep);
            let mut counts = Vec::with_capacity(chunk.len());
            for q in chunk {
                buf.clear();
                grid.within(q, r, buf);
                let n = buf.len();
                if n > keep {
                    buf.select_nth_unstable(keep);
                    buf.truncate(keep);
                }
                buf.sort_unstable();
                idx.extend(buf.iter().map(|&k| (k & 0xffff_ffff) as i32));
                idx.extend(std::iter::repeat_n(shadow, keep - buf.len()));
                counts.push(n as u32);
            }
            (idx, counts)
        })
        .collect();
    let mut idx = Vec::with_capacity(queries.len() * keep);
    let mut counts = Vec::with_capacity(queries.len());
    for (i, c) in chunks {
        idx.extend(i);
        counts.extend(c);
    }
    (idx, counts)
}

/// How many supports lie strictly within r of each query (for limit calibration).
pub fn radius_counts(supports: &[[f32; 3]], queries: &[[f32; 3]], r: f32) -> Vec<u32> {
    let grid = CellGrid::new(supports, r);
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
    let idx = if width == keep {
        idx
    } else {
        idx.chunks(keep.max(1)).flat_map(|row| row[..width].iter().copied()).collect()
    };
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
        let grid = CellGrid::new(supports, r);
        let idx = queries.par_iter().map(|q| grid.nearest(q, r).map_or(shadow, |k| (k & 0xffff_ffff) as i32)).collect();
        return IndexTable { width: 1, shadow, idx };
    }
    // As the reference's collate: the table is as wide as the largest neighbourhood (at
    // most k), so a row that fills it has no shadow entry to join a max.
    radius_table(supports, queries, r, k).0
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
}
