//! Radius-neighbour and nearest-within-radius index tables on kiddo KD-trees.
//! Kept: supports with f32 squared distance (dx²+dy²+dz²) strictly below r², as the
//! reference's nanoflann search. Order: by distance, ties by support index (canonical;
//! the reference's unstable sort orders ties arbitrarily, see docs/FORMATS.md).

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;
use std::num::NonZeroUsize;

pub type Tree = ImmutableKdTree<f32, 3>;

/// A dense index table: `width` columns per query row, padded with `shadow` (= the
/// support count, "no neighbour").
#[derive(Clone, Debug, PartialEq)]
pub struct IndexTable {
    pub width: usize,
    pub shadow: i32,
    pub idx: Vec<i32>,
}

impl IndexTable {
    pub fn rows(&self) -> usize {
        if self.width == 0 {
            0
        } else {
            self.idx.len() / self.width
        }
    }
    pub fn row(&self, i: usize) -> &[i32] {
        &self.idx[i * self.width..(i + 1) * self.width]
    }
}

pub fn build_tree(points: &[[f32; 3]]) -> Tree {
    // new_from_slice only fails on more than u32::MAX points.
    Tree::new_from_slice(points).expect("point count fits in u32")
}

#[inline]
fn sq_dist(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    let (dx, dy, dz) = (a[0] - b[0], a[1] - b[1], a[2] - b[2]);
    dx * dx + dy * dy + dz * dz
}

/// Every support strictly within `r` of `q`, sorted by (distance, index).
fn sorted_within(tree: &Tree, supports: &[[f32; 3]], q: &[f32; 3], r2: f32) -> Vec<(f32, u32)> {
    let mut v: Vec<(f32, u32)> = tree
        .query(q)
        .within::<SquaredEuclidean<f32>>(r2)
        .unsorted()
        .execute()
        .into_iter()
        .map(|n| (sq_dist(&supports[n.item as usize], q), n.item as u32))
        .filter(|&(d, _)| d < r2)
        .collect();
    v.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    v
}

/// Radius neighbours of every query, truncated to `limit` columns; the table has
/// min(limit, largest count) columns, as the reference. Also returns the untruncated
/// counts (for limit calibration).
pub fn radius_table(supports: &[[f32; 3]], tree: &Tree, queries: &[[f32; 3]], r: f32, limit: usize) -> (IndexTable, Vec<u32>) {
    let r2 = r * r;
    let rows: Vec<Vec<(f32, u32)>> = queries.par_iter().map(|q| sorted_within(tree, supports, q, r2)).collect();
    let counts: Vec<u32> = rows.iter().map(|r| r.len() as u32).collect();
    let width = rows.iter().map(Vec::len).max().unwrap_or(0).min(limit);
    let shadow = supports.len() as i32;
    let mut idx = vec![shadow; queries.len() * width];
    for (i, row) in rows.iter().enumerate() {
        for (j, &(_, s)) in row.iter().take(width).enumerate() {
            idx[i * width + j] = s as i32;
        }
    }
    (IndexTable { width, shadow, idx }, counts)
}

/// Up to `k` nearest supports strictly within `r` of each query, by (distance, index).
/// Ties exactly at the k-th place resolve as kiddo returns them.
pub fn knn_within(supports: &[[f32; 3]], tree: &Tree, queries: &[[f32; 3]], r: f32, k: usize) -> IndexTable {
    let r2 = r * r;
    let shadow = supports.len() as i32;
    let Some(kk) = NonZeroUsize::new(k.min(supports.len())) else {
        return IndexTable { width: k, shadow, idx: vec![shadow; queries.len() * k] };
    };
    let rows: Vec<Vec<i32>> = queries
        .par_iter()
        .map(|q| {
            let mut v: Vec<(f32, u32)> = tree
                .query(q)
                .nearest_n::<SquaredEuclidean<f32>>(kk)
                .within(r2)
                .unsorted()
                .execute()
                .into_iter()
                .map(|n| (sq_dist(&supports[n.item as usize], q), n.item as u32))
                .filter(|&(d, _)| d < r2)
                .collect();
            v.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            let mut row: Vec<i32> = v.into_iter().map(|(_, s)| s as i32).collect();
            row.resize(k, shadow);
            row
        })
        .collect();
    IndexTable { width: k, shadow, idx: rows.concat() }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute(supports: &[[f32; 3]], q: &[f32; 3], r: f32) -> Vec<(f32, u32)> {
        let mut v: Vec<(f32, u32)> = supports
            .iter()
            .enumerate()
            .map(|(i, s)| (sq_dist(s, q), i as u32))
            .filter(|&(d, _)| d < r * r)
            .collect();
        v.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        v
    }

    #[test]
    fn tables_match_brute_force_including_grid_ties() {
        // A mm-quantised pixel-like grid has many exactly equal distances.
        let mut pts = Vec::new();
        for i in 0..40 {
            for j in 0..40 {
                pts.push([i as f32 * 0.01, j as f32 * 0.01, 1.0 + ((i * j) % 3) as f32 * 0.001]);
            }
        }
        let tree = build_tree(&pts);
        let queries: Vec<[f32; 3]> = pts.iter().step_by(7).copied().collect();
        let (t, counts) = radius_table(&pts, &tree, &queries, 0.035, 30);
        assert!(t.width == 30 && counts.iter().any(|&c| c > 30));
        let knn = knn_within(&pts, &tree, &queries, 0.035, 5);
        for (i, q) in queries.iter().enumerate() {
            let b = brute(&pts, q, 0.035);
            assert_eq!(counts[i] as usize, b.len());
            let want: Vec<i32> = b.iter().take(30).map(|x| x.1 as i32).chain(std::iter::repeat(pts.len() as i32)).take(30).collect();
            assert_eq!(t.row(i), &want[..], "query {i}");
            // kNN: same distances as brute force (ties at the cut may pick other indices).
            for (j, &s) in knn.row(i).iter().enumerate() {
                if j < b.len() {
                    assert_eq!(sq_dist(&pts[s as usize], q), b[j].0);
                } else {
                    assert_eq!(s, pts.len() as i32);
                }
            }
        }
        // Nothing within range gives a row of shadows.
        let far = knn_within(&pts, &tree, &[[9.0, 9.0, 9.0]], 0.1, 1);
        assert_eq!(far.idx, vec![pts.len() as i32]);
    }
}
