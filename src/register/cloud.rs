//! Point-cloud helpers shared by the classical baselines and the metrics: one kd-tree
//! nearest-neighbour index (over 3-D points or FPFH features) and rigid transforms.

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::Vector3;
use rayon::prelude::*;

use crate::geom::Pose;

/// Exact nearest-neighbour queries over a fixed, non-empty set of `K`-dimensional points.
/// Immutable tree: kiddo's mutable one cannot split buckets of grid-aligned pixel points.
pub struct NnIndex<const K: usize> {
    tree: ImmutableKdTree<f32, K>,
}

impl<const K: usize> NnIndex<K> {
    /// `None` for an empty set, so callers decide once what "no neighbour" means.
    pub fn new(points: &[[f32; K]]) -> Option<Self> {
        if points.is_empty() {
            return None;
        }
        let tree = ImmutableKdTree::new_from_slice(points).expect("kd-tree over fewer than 2^32 points");
        Some(NnIndex { tree })
    }

    /// Index and squared distance of the nearest point.
    pub fn nearest(&self, q: &[f32; K]) -> (usize, f32) {
        let nn = self.tree.query(q).nearest_one::<SquaredEuclidean<f32>>().execute();
        (nn.item as usize, nn.distance)
    }

    /// The nearest point if one lies within `radius` (inclusive). Far queries, as ICP's
    /// misaligned points, then stop early instead of searching the whole tree.
    pub fn nearest_within(&self, q: &[f32; K], radius: f32) -> Option<(usize, f32)> {
        let one = NonZeroUsize::new(1).expect("1 > 0");
        let found = self.tree.query(q).nearest_n::<SquaredEuclidean<f32>>(one).within(radius * radius).execute();
        found.first().map(|r| (r.item as usize, r.distance))
    }

    /// `nearest` for every query, in parallel, in query order.
    pub fn nearest_all(&self, queries: &[[f32; K]]) -> Vec<(usize, f32)> {
        queries.par_iter().map(|q| self.nearest(q)).collect()
    }

    /// Indices of the `k` nearest points (fewer if the set is smaller), the query's own
    /// point included when it is in the set.
    pub fn knn(&self, q: &[f32; K], k: usize) -> Vec<usize> {
        let k = NonZeroUsize::new(k.max(1)).expect("k >= 1");
        let found = self.tree.query(q).nearest_n::<SquaredEuclidean<f32>>(k).execute();
        found.iter().map(|r| r.item as usize).collect()
    }

    /// Index and squared distance of every point within `radius` (inclusive), unordered.
    pub fn within(&self, q: &[f32; K], radius: f32) -> Vec<(usize, f32)> {
        let found = self.tree.query(q).within::<SquaredEuclidean<f32>>(radius * radius).unsorted().execute();
        found.iter().map(|r| (r.item as usize, r.distance)).collect()
    }
}

/// `pose · p`, computed in f64.
pub fn transform_point(pose: &Pose, p: &[f32; 3]) -> [f32; 3] {
    let q = pose.fixed_view::<3, 3>(0, 0) * to_f64(p) + pose.fixed_view::<3, 1>(0, 3);
    [q.x as f32, q.y as f32, q.z as f32]
}

pub fn transform_points(pose: &Pose, points: &[[f32; 3]]) -> Vec<[f32; 3]> {
    points.iter().map(|p| transform_point(pose, p)).collect()
}

pub fn to_f64(p: &[f32; 3]) -> Vector3<f64> {
    Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn queries_match_brute_force_with_duplicates_and_high_dimension() {
        let mut rng = crate::rng::Rng::new(5);
        // Many exact duplicates, as pixel-point holes give.
        let mut pts: Vec<[f32; 3]> = (0..500).map(|_| [0.0; 3]).collect();
        pts.extend((0..2000).map(|_| [rng.uniform() as f32, rng.uniform() as f32, rng.uniform() as f32]));
        let index = NnIndex::new(&pts).unwrap();
        let d2 = |a: &[f32; 3], b: &[f32; 3]| (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f32>();
        for _ in 0..50 {
            let q = [rng.uniform() as f32, rng.uniform() as f32, rng.uniform() as f32];
            let best = pts.iter().map(|p| d2(p, &q)).fold(f32::INFINITY, f32::min);
            assert_eq!(index.nearest(&q).1, best);
            let r = 0.1;
            let want = pts.iter().filter(|p| d2(p, &q) <= r * r).count();
            assert_eq!(index.within(&q, r).len(), want);
            assert_eq!(index.nearest_within(&q, r).map(|n| n.1), (best <= r * r).then_some(best));
            let k = index.knn(&q, 7);
            assert_eq!(k.len(), 7);
            assert_eq!(d2(&pts[k[0]], &q), best);
        }
        assert_eq!(index.nearest(&[0.0; 3]), (index.nearest(&[0.0; 3]).0, 0.0));
        assert!(NnIndex::<3>::new(&[]).is_none());

        let feats: Vec<[f32; 33]> = (0..300).map(|_| std::array::from_fn(|_| rng.uniform() as f32)).collect();
        let findex = NnIndex::new(&feats).unwrap();
        for (i, f) in feats.iter().enumerate().take(20) {
            assert_eq!(findex.nearest(f), (i, 0.0));
        }
    }
}
