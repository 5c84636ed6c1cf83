//! Global registration: FPFH features on a voxel-downsampled cloud, matched in feature space,
//! RANSAC over 3-point samples, then point-to-plane ICP on the full clouds (Rusu et al. 2009,
//! "Fast Point Feature Histograms"; the pipeline and defaults follow Open3D's tutorial).

use std::cmp::Reverse;
use std::f64::consts::PI;

use nalgebra::Vector3;
use rayon::prelude::*;

use super::cloud::{to_f64, NnIndex};
use crate::geom::Pose;
use crate::prep::grid::voxel_downsample;
use crate::rng::Rng;

use super::icp::{icp_point_to_plane, IcpConfig};
use super::normals::estimate_normals;
use super::procrustes::weighted_procrustes;
use super::ransac::{refined, search, Hypothesis, Refine};
use super::Registration;

/// 11 bins for each of the three Darboux-frame angles.
pub const FPFH_BINS: usize = 33;
const ANGLE_BINS: usize = 11;

#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FpfhConfig {
    /// Voxel edge (m) of the downsampling grid (`prep::grid::voxel_downsample`, Open3D's
    /// grid); each occupied voxel becomes the barycentre of its points. 7.5 cm turns a
    /// 128x128 view (pixel spacing 1-3 cm at 1.5-3.5 m) into about 3000 points; 5 cm barely
    /// thins it (6000) and doubles the feature and matching time.
    pub voxel_size: f64,
    /// Nearest neighbours (the point included) for the PCA normals of the downsampled cloud.
    pub normal_neighbours: usize,
    /// Radius (m) of the FPFH neighbourhood, 5 voxels as in Open3D's tutorial. In indoor
    /// views most neighbourhoods are planar; at 2.5 voxels only about 1% of the feature
    /// matches were correct on the test scene, at 5 voxels 5-12%.
    pub feature_radius: f64,
    /// Keep a feature match only when it is also the nearest in the reverse direction. Off:
    /// it raised the correct fraction but cut the correct matches by half or more.
    pub mutual_filter: bool,
    /// RANSAC sample check: every edge of the 3-point triangle must keep at least this
    /// fraction of its length in the other cloud (and vice versa), as a rigid motion would.
    pub edge_length_ratio: f64,
    /// A correspondence is an inlier when the hypothesis brings its points within this
    /// distance (m), one voxel; the three sampled pairs must be inliers themselves.
    pub inlier_distance: f64,
    /// Hard cap on RANSAC hypotheses.
    pub max_iterations: usize,
    /// Early stop once the best inlier ratio w makes log(1-confidence)/log(1-w³) samples
    /// enough to have drawn an all-inlier sample with this probability.
    pub confidence: f64,
    /// Final point-to-plane ICP on the full clouds from the RANSAC estimate.
    pub refine: IcpConfig,
}

impl Default for FpfhConfig {
    fn default() -> Self {
        FpfhConfig {
            voxel_size: 0.075,
            normal_neighbours: 20,
            feature_radius: 0.375,
            mutual_filter: false,
            edge_length_ratio: 0.9,
            inlier_distance: 0.075,
            max_iterations: 100_000,
            confidence: 0.999,
            refine: IcpConfig::default(),
        }
    }
}

/// The view0->view1 estimate, its fit after the refinement and the RANSAC hypotheses
/// drawn; `seed` fixes the RANSAC samples.
pub fn fpfh_ransac(src: &[[f32; 3]], dst: &[[f32; 3]], cfg: &FpfhConfig, seed: u64) -> Registration {
    let (coarse, drawn) = coarse_alignment(src, dst, cfg, seed).unwrap_or((None, 0));
    let refined = icp_point_to_plane(src, dst, &coarse.unwrap_or_else(Pose::identity), &cfg.refine);
    Registration { iterations: drawn, ..refined }
}

/// Downsampling, features, matching and RANSAC: the winner (`None` when no hypothesis
/// survives) and the hypotheses drawn; `None` when there is nothing to match.
fn coarse_alignment(src: &[[f32; 3]], dst: &[[f32; 3]], cfg: &FpfhConfig, seed: u64) -> Option<(Option<Pose>, usize)> {
    let describe = |points: &[[f32; 3]]| {
        let down = voxel_downsample(points, cfg.voxel_size);
        let index = NnIndex::new(&down)?;
        let normals = estimate_normals(&down, &index, cfg.normal_neighbours);
        let features = fpfh_features(&down, &normals, &index, cfg.feature_radius);
        Some((down, features))
    };
    let ((src_down, src_feat), (dst_down, dst_feat)) = (describe(src)?, describe(dst)?);
    let corr = match_features(&src_feat, &dst_feat, cfg.mutual_filter)?;
    let src_down: Vec<Vector3<f64>> = src_down.iter().map(to_f64).collect();
    let dst_down: Vec<Vector3<f64>> = dst_down.iter().map(to_f64).collect();
    Some(ransac(&src_down, &dst_down, &corr, cfg, seed))
}

/// The three Darboux-frame angles of a point pair with normals (α, φ, θ), in [-1,1], [-1,1],
/// [-π,π]; `None` for coincident points or a normal along the connecting line. The source
/// is the point whose normal is closer to the line, which makes the features symmetric.
fn pair_features(p1: Vector3<f64>, n1: Vector3<f64>, p2: Vector3<f64>, n2: Vector3<f64>) -> Option<[f64; 3]> {
    let d = p2 - p1;
    let dist = d.norm();
    if dist == 0.0 {
        return None;
    }
    let (c1, c2) = (n1.dot(&d) / dist, n2.dot(&d) / dist);
    let (u, nt, line, phi) = if c1.abs() >= c2.abs() { (n1, n2, d, c1) } else { (n2, n1, -d, -c2) };
    let v = u.cross(&line);
    let vn = v.norm();
    if vn == 0.0 {
        return None;
    }
    let v = v / vn;
    let w = u.cross(&v);
    Some([v.dot(&nt), phi, w.dot(&nt).atan2(u.dot(&nt))])
}

fn bin(x: f64, lo: f64, hi: f64) -> usize {
    (((x - lo) / (hi - lo) * ANGLE_BINS as f64).floor().max(0.0) as usize).min(ANGLE_BINS - 1)
}

/// FPFH of every point: its SPFH (angle histograms against its neighbours within `radius`,
/// each 11-bin block normalised to 100) plus the 1/distance-weighted mean of the neighbours'
/// SPFH, so each block of the result sums to 200 (or 100 for an isolated point).
/// `index` is built on `points`.
pub fn fpfh_features(
    points: &[[f32; 3]],
    normals: &[[f32; 3]],
    index: &NnIndex<3>,
    radius: f64,
) -> Vec<[f32; FPFH_BINS]> {
    let neighbours: Vec<Vec<(usize, f32)>> = points
        .par_iter()
        .enumerate()
        .map(|(i, p)| index.within(p, radius as f32).into_iter().filter(|&(j, d)| j != i && d > 0.0).collect())
        .collect();
    let spfh: Vec<[f64; FPFH_BINS]> = (0..points.len())
        .into_par_iter()
        .map(|i| {
            let mut h = [0.0; FPFH_BINS];
            let mut count = 0usize;
            let (p, n) = (to_f64(&points[i]), to_f64(&normals[i]));
            for &(j, _) in &neighbours[i] {
                if let Some([alpha, phi, theta]) = pair_features(p, n, to_f64(&points[j]), to_f64(&normals[j])) {
                    h[bin(alpha, -1.0, 1.0)] += 1.0;
                    h[ANGLE_BINS + bin(phi, -1.0, 1.0)] += 1.0;
                    h[2 * ANGLE_BINS + bin(theta, -PI, PI)] += 1.0;
                    count += 1;
                }
            }
            if count > 0 {
                h.iter_mut().for_each(|v| *v *= 100.0 / count as f64);
            }
            h
        })
        .collect();
    (0..points.len())
        .into_par_iter()
        .map(|i| {
            let mut acc = [0.0; FPFH_BINS];
            let mut weight = 0.0;
            for &(j, d) in &neighbours[i] {
                let w = 1.0 / (d as f64).sqrt();
                acc.iter_mut().zip(&spfh[j]).for_each(|(a, s)| *a += w * s);
                weight += w;
            }
            std::array::from_fn(|b| (spfh[i][b] + if weight > 0.0 { acc[b] / weight } else { 0.0 }) as f32)
        })
        .collect()
}

/// (src, dst) index pairs: each source feature's nearest destination feature, optionally
/// kept only when mutual. `None` when either side is empty.
fn match_features(src: &[[f32; FPFH_BINS]], dst: &[[f32; FPFH_BINS]], mutual: bool) -> Option<Vec<(usize, usize)>> {
    let forward = NnIndex::new(dst)?.nearest_all(src);
    let backward = if mutual { NnIndex::new(src)?.nearest_all(dst) } else { Vec::new() };
    Some(
        forward
            .into_iter()
            .enumerate()
            .filter(|&(i, (j, _))| !mutual || backward[j].0 == i)
            .map(|(i, (j, _))| (i, j))
            .collect(),
    )
}

/// Open3D's correspondence RANSAC on the shared search (`ransac::search`): hypothesis i fits
/// three distinct correspondences drawn from `Rng::derive(seed, i)`, refused when an edge of
/// the triangle changes length by more than `edge_length_ratio` or a sampled pair misses by
/// more than `inlier_distance`; the most inliers win, then the lower squared-error sum; the
/// adaptive stop follows `confidence`. The winner is re-fitted on all its inliers, as the
/// three-point fit is noisy. Returns it (None when no sample passed) and the samples drawn.
fn ransac(
    src: &[Vector3<f64>],
    dst: &[Vector3<f64>],
    corr: &[(usize, usize)],
    cfg: &FpfhConfig,
    seed: u64,
) -> (Option<Pose>, usize) {
    if corr.len() < 3 {
        return (None, 0);
    }
    let (p, q): (Vec<[f64; 3]>, Vec<[f64; 3]>) =
        corr.iter().map(|&(i, j)| (<[f64; 3]>::from(src[i]), <[f64; 3]>::from(dst[j]))).unzip();
    let max_sq = cfg.inlier_distance * cfg.inlier_distance;
    let residual_sq = |rt: &Pose, (i, j): (usize, usize)| {
        (rt.fixed_view::<3, 3>(0, 0) * src[i] + rt.fixed_view::<3, 1>(0, 3) - dst[j]).norm_squared()
    };
    let fit = |iteration: usize| -> Option<Pose> {
        let mut rng = Rng::derive(seed, iteration as u64);
        let sample: [usize; 3] = std::array::from_fn(|_| rng.below(corr.len() as u64) as usize);
        if sample[0] == sample[1] || sample[0] == sample[2] || sample[1] == sample[2] {
            return None;
        }
        let pairs = sample.map(|k| corr[k]);
        for (a, b) in [(0, 1), (0, 2), (1, 2)] {
            let ls = (src[pairs[a].0] - src[pairs[b].0]).norm();
            let ld = (dst[pairs[a].1] - dst[pairs[b].1]).norm();
            if ls < cfg.edge_length_ratio * ld || ld < cfg.edge_length_ratio * ls {
                return None;
            }
        }
        let rt = weighted_procrustes(&sample.map(|k| p[k]), &sample.map(|k| q[k]), &[1.0; 3]);
        pairs.iter().all(|&c| residual_sq(&rt, c) <= max_sq).then_some(rt)
    };
    // Lower is better: more inliers first (Reverse), then a lower squared-error sum.
    let score = |rt: &Pose| {
        let (mut inliers, mut sum_sq) = (0, 0.0);
        for &c in corr {
            let r = residual_sq(rt, c);
            if r <= max_sq {
                inliers += 1;
                sum_sq += r;
            }
        }
        (Reverse(inliers), sum_sq)
    };
    let needed = |best: &Hypothesis<(Reverse<usize>, f64)>| {
        let w3 = (best.score.0 .0 as f64 / corr.len() as f64).powi(3);
        if w3 >= 1.0 {
            1
        } else {
            ((1.0 - cfg.confidence).ln() / (1.0 - w3).ln()).ceil() as usize
        }
    };
    let (best, drawn) = search(cfg.max_iterations, fit, score, needed);
    let refit = Refine { inlier_distance: cfg.inlier_distance, iterations: 1 };
    (best.map(|b| refined(&b.rt, &p, &q, &vec![1.0; p.len()], &refit, &weighted_procrustes)), drawn)
}

#[cfg(test)]
mod tests {
    use super::super::test_scene::{self, errors};
    use super::*;

    #[test]
    fn pair_features_are_symmetric_and_bounded() {
        let (p1, n1) = (Vector3::new(0.0, 0.0, 1.0), Vector3::new(0.0, 0.3, -1.0).normalize());
        let (p2, n2) = (Vector3::new(0.1, 0.05, 1.1), Vector3::new(0.5, -0.2, -1.0).normalize());
        let (a, b) = (pair_features(p1, n1, p2, n2).unwrap(), pair_features(p2, n2, p1, n1).unwrap());
        assert!((0..3).all(|k| (a[k] - b[k]).abs() < 1e-12), "{a:?} {b:?}");
        assert!(a[0].abs() <= 1.0 && a[1].abs() <= 1.0 && a[2].abs() <= PI);
        assert!(pair_features(p1, n1, p1, n1).is_none());
    }

    #[test]
    fn recovers_large_motions_deterministically() {
        let cases = [
            test_scene::pose(Vector3::new(0.2, 1.0, 0.1), 30.0, Vector3::new(0.25, -0.1, 0.3)),
            test_scene::pose(Vector3::new(0.2, 1.0, 0.1), -25.0, Vector3::new(-0.3, 0.0, 0.25)),
            test_scene::pose(Vector3::new(1.0, 0.3, 0.1), 15.0, Vector3::new(0.1, -0.2, 0.3)),
        ];
        for (k, gt) in cases.iter().enumerate() {
            let (src, dst) = test_scene::pair(gt, 21);
            let reg = fpfh_ransac(&src, &dst, &FpfhConfig::default(), 7);
            // Its estimate fits the views better than no motion does (the overlap is partial).
            let still = super::super::icp::evaluate(&src, &dst, &Pose::identity(), &FpfhConfig::default().refine);
            assert!(reg.iterations > 0 && reg.fitness > 2.0 * still.fitness, "{reg:?} against {still:?}");
            let rt = reg.rt;
            let (r, t) = errors(&rt, gt);
            assert!(r < 0.5 && t < 1.0, "case {k}: {r} deg {t} cm");
            if k == 0 {
                assert_eq!(fpfh_ransac(&src, &dst, &FpfhConfig::default(), 7).rt, rt);
                // Without the ICP refinement RANSAC alone is already close.
                let (coarse, drawn) = coarse_alignment(&src, &dst, &FpfhConfig::default(), 7).unwrap();
                let coarse = coarse.expect("a hypothesis survives");
                assert_eq!(drawn, reg.iterations);
                let (r, t) = errors(&coarse, gt);
                assert!(r < 5.0 && t < 20.0, "coarse: {r} deg {t} cm");
            }
        }
    }
}
