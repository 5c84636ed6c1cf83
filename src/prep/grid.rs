//! Point subsampling: KPConv's barycentre grid subsampling (the reference's C++
//! `grid_subsampling`, float32, output in libstdc++ `unordered_map` iteration order so
//! level-1/2 points match the reference bit for bit) and Open3D-style voxel centroids.

use crate::geom::ifloor;
use std::collections::HashMap;

const NIL: usize = usize::MAX;
/// The list's before-begin sentinel, which buckets may point at.
const BEFORE: usize = usize::MAX - 1;

/// Bucket counts libstdc++'s prime rehash policy picks as a default-constructed
/// `unordered_map` grows, with the size that triggers each (GOLDEN.md, grid subsampling).
const REHASH: [(usize, usize); 15] = [
    (1, 13),
    (14, 29),
    (30, 59),
    (60, 127),
    (128, 257),
    (258, 541),
    (542, 1109),
    (1110, 2357),
    (2358, 5087),
    (5088, 10273),
    (10274, 20753),
    (20754, 42043),
    (42044, 85229),
    (85230, 172933),
    (172934, 351061),
];

/// Links `node` right after `before` (a node, or the before-begin sentinel).
fn link_after(next: &mut [usize], head: &mut usize, before: usize, node: usize) {
    if before == BEFORE {
        next[node] = *head;
        *head = node;
    } else {
        next[node] = next[before];
        next[before] = node;
    }
}

/// The node order of a libstdc++ `unordered_map<size_t, _>` (identity hash) after
/// inserting `keys` (distinct, in first-appearance order): a singly linked list with
/// buckets pointing at the node before their first element.
fn libstdcxx_order(keys: &[u64]) -> Vec<usize> {
    let mut next = vec![NIL; keys.len()];
    let mut head = NIL;
    let mut buckets: Vec<usize> = vec![NIL; 1];
    for (n, &key) in keys.iter().enumerate() {
        if let Some(&(_, count)) = REHASH.iter().find(|(size, _)| *size == n + 1) {
            let mut nb = vec![NIL; count];
            let mut p = head;
            head = NIL;
            let mut front_bucket = 0;
            while p != NIL {
                let following = next[p];
                let b = (keys[p] % count as u64) as usize;
                if nb[b] == NIL {
                    next[p] = head;
                    head = p;
                    nb[b] = BEFORE;
                    if next[p] != NIL {
                        nb[front_bucket] = p;
                    }
                    front_bucket = b;
                } else {
                    link_after(&mut next, &mut head, nb[b], p);
                }
                p = following;
            }
            buckets = nb;
        }
        let count = buckets.len() as u64;
        let b = (key % count) as usize;
        if buckets[b] != NIL {
            link_after(&mut next, &mut head, buckets[b], n);
        } else {
            next[n] = head;
            if head != NIL {
                buckets[(keys[head] % count) as usize] = n;
            }
            head = n;
            buckets[b] = BEFORE;
        }
    }
    let mut order = Vec::with_capacity(keys.len());
    let mut p = head;
    while p != NIL {
        order.push(p);
        p = next[p];
    }
    order
}

/// Barycentres of the occupied `dl` cells, all arithmetic in f32 as the reference.
pub fn grid_subsample(points: &[[f32; 3]], dl: f32) -> Vec<[f32; 3]> {
    if points.is_empty() {
        return Vec::new();
    }
    let mut mn = points[0];
    let mut mx = points[0];
    for p in points {
        for c in 0..3 {
            mn[c] = mn[c].min(p[c]);
            mx[c] = mx[c].max(p[c]);
        }
    }
    let inv = 1.0 / dl;
    let origin: [f32; 3] = std::array::from_fn(|c| (mn[c] * inv).floor() * dl);
    let nx = ((mx[0] - origin[0]) / dl).floor() as u64 + 1;
    let ny = ((mx[1] - origin[1]) / dl).floor() as u64 + 1;
    let mut slot = HashMap::<u64, usize>::new();
    let mut keys = Vec::new();
    let mut sums: Vec<([f32; 3], u32)> = Vec::new();
    for p in points {
        let i: [u64; 3] = std::array::from_fn(|c| ifloor(((p[c] - origin[c]) / dl) as f64).max(0) as u64);
        let key = i[0] + nx * i[1] + nx * ny * i[2];
        let s = *slot.entry(key).or_insert_with(|| {
            keys.push(key);
            sums.push(([0.0; 3], 0));
            sums.len() - 1
        });
        for c in 0..3 {
            sums[s].0[c] += p[c];
        }
        sums[s].1 += 1;
    }
    libstdcxx_order(&keys)
        .into_iter()
        .map(|s| {
            let (sum, n) = sums[s];
            let scale = (1.0f64 / n as f64) as f32;
            std::array::from_fn(|c| sum[c] * scale)
        })
        .collect()
}

/// Voxel centroids as Open3D's `voxel_down_sample` computes them (grid origin at
/// min_bound − voxel/2, centroid accumulated in f64). Open3D emits its hash-map order;
/// we emit voxels sorted by (z, y, x) index, which is deterministic and documented.
pub fn voxel_downsample(points: &[[f32; 3]], voxel: f64) -> Vec<[f32; 3]> {
    if points.is_empty() {
        return Vec::new();
    }
    let mut mn = [f64::INFINITY; 3];
    for p in points {
        for c in 0..3 {
            mn[c] = mn[c].min(p[c] as f64);
        }
    }
    let origin: [f64; 3] = std::array::from_fn(|c| mn[c] - voxel * 0.5);
    let mut cells = std::collections::BTreeMap::<[i64; 3], ([f64; 3], u32)>::new();
    for p in points {
        let idx: [i64; 3] = std::array::from_fn(|c| ((p[c] as f64 - origin[c]) / voxel).floor() as i64);
        let e = cells.entry([idx[2], idx[1], idx[0]]).or_insert(([0.0; 3], 0));
        for c in 0..3 {
            e.0[c] += p[c] as f64;
        }
        e.1 += 1;
    }
    cells.values().map(|(s, n)| std::array::from_fn(|c| (s[c] / *n as f64) as f32)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Hand-traced cases; the bit-exact check against the reference's output order is
    /// the golden test (tests/golden_prep.rs).
    #[test]
    fn order_is_a_permutation_and_small_maps_are_reverse_insertion() {
        // 13 buckets from the first insert on; keys in distinct empty buckets each go to
        // the list front: reverse insertion order.
        assert_eq!(libstdcxx_order(&[0, 1, 2, 3]), vec![3, 2, 1, 0]);
        // Same bucket (mod 13): the newcomer goes to the front of its bucket.
        assert_eq!(libstdcxx_order(&[1, 14, 2]), vec![2, 1, 0]);
        assert_eq!(libstdcxx_order(&[1, 2, 14]), vec![1, 2, 0]);
        let keys: Vec<u64> = (0..5000u64).map(|i| (i * 7919) % 100_003).collect();
        let mut o = libstdcxx_order(&keys);
        o.sort();
        assert_eq!(o, (0..5000).collect::<Vec<_>>());
    }

    #[test]
    fn barycentres_match_a_direct_computation() {
        let mut rng = crate::rng::Rng::new(3);
        let pts: Vec<[f32; 3]> = (0..3000).map(|_| std::array::from_fn(|_| rng.range(-1.0, 1.5) as f32)).collect();
        let dl = 0.25f32;
        let out = grid_subsample(&pts, dl);
        // Direct: group by floor((p - origin)/dl) and average in f64.
        let origin: [f32; 3] =
            std::array::from_fn(|c| (pts.iter().map(|p| p[c]).fold(f32::INFINITY, f32::min) / dl).floor() * dl);
        let mut cells = std::collections::BTreeMap::<[i64; 3], ([f64; 3], f64)>::new();
        for p in &pts {
            let i: [i64; 3] = std::array::from_fn(|c| ((p[c] - origin[c]) / dl).floor() as i64);
            let e = cells.entry(i).or_default();
            for c in 0..3 {
                e.0[c] += p[c] as f64;
            }
            e.1 += 1.0;
        }
        assert_eq!(out.len(), cells.len());
        let mut want: Vec<[f32; 3]> = cells.values().map(|(s, n)| std::array::from_fn(|c| (s[c] / n) as f32)).collect();
        let mut got = out.clone();
        want.sort_by(|a, b| a.partial_cmp(b).unwrap());
        got.sort_by(|a, b| a.partial_cmp(b).unwrap());
        for (g, w) in got.iter().zip(&want) {
            for c in 0..3 {
                assert!((g[c] - w[c]).abs() < 1e-5, "{g:?} vs {w:?}");
            }
        }
    }

    #[test]
    fn voxel_centroids() {
        let pts = vec![[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.1, 0.0, 0.0]];
        let v = voxel_downsample(&pts, 0.025);
        assert_eq!(v.len(), 2);
        assert!((v[0][0] - 0.005).abs() < 1e-7 && v[1][0] == 0.1);
    }
}
