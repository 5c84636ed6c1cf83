//! Iterative closest point, point-to-point and point-to-plane, from an initial guess.

use nalgebra::{Matrix6, Rotation3, Vector3, Vector6};
use rayon::prelude::*;

use super::cloud::{to_f64, transform_points, NnIndex};
use crate::geom::Pose;
use crate::register::procrustes::weighted_procrustes;

use super::normals::estimate_normals;
use super::Registration;

/// ICP parameters. The reference releases no ICP code, so these follow Open3D's conventions.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct IcpConfig {
    /// Iteration cap, 50 (Open3D's default is 30). Point-to-plane converges in about 5-15;
    /// point-to-point slides along planes by a fraction of the offset per iteration and needs
    /// about 150-250 from a 5° / 10 cm offset, so at this cap it stops short, a limit of the
    /// classical baseline kept rather than tuned away (and a bound on its cost per pair).
    pub max_iterations: usize,
    /// Pairs farther apart than this (m) under the current estimate are ignored: 5 cm,
    /// above the pixel spacing of a 128x128 view at 3-4 m (about 3 cm) plus depth noise,
    /// while non-overlapping and occluded parts mostly drop out.
    pub max_correspondence_distance: f64,
    /// Stop once both the fitness (inlier fraction) and the inlier RMSE (m) change by less
    /// than this between iterations (Open3D's relative_fitness / relative_rmse default).
    pub tolerance: f64,
    /// Nearest neighbours (the point included) for the PCA normals of the point-to-plane
    /// variant: 20, about a 5x4-pixel patch of a 128x128 view.
    pub normal_neighbours: usize,
}

impl Default for IcpConfig {
    fn default() -> Self {
        IcpConfig { max_iterations: 50, max_correspondence_distance: 0.05, tolerance: 1e-6, normal_neighbours: 20 }
    }
}

/// ICP minimising point-to-point distances with the closed-form (SVD) update.
pub fn icp_point_to_point(src: &[[f32; 3]], dst: &[[f32; 3]], init: &Pose, cfg: &IcpConfig) -> Registration {
    let Some(index) = NnIndex::new(dst) else { return unmatched(init) };
    run(src, &index, init, cfg, |moved, pairs| {
        if pairs.len() < 3 {
            return None;
        }
        let p: Vec<[f64; 3]> = pairs.iter().map(|&(i, _)| moved[i].map(f64::from)).collect();
        let q: Vec<[f64; 3]> = pairs.iter().map(|&(_, j)| dst[j].map(f64::from)).collect();
        // Unit weights: the reference's 1e-5 in the weight normaliser is negligible here.
        Some(weighted_procrustes(&p, &q, &vec![1.0; p.len()]))
    })
}

/// ICP minimising point-to-plane distances to `dst`'s PCA normals, each update the
/// linearised (small-angle) 6x6 least-squares step, applied as the exact rotation of ω.
pub fn icp_point_to_plane(src: &[[f32; 3]], dst: &[[f32; 3]], init: &Pose, cfg: &IcpConfig) -> Registration {
    let Some(index) = NnIndex::new(dst) else { return unmatched(init) };
    let normals = estimate_normals(dst, &index, cfg.normal_neighbours);
    run(src, &index, init, cfg, |moved, pairs| {
        // Residual (p + ω×p + v − q)·n; Jacobian in (ω, v) is (p×n, n).
        let (mut a, mut b) = (Matrix6::<f64>::zeros(), Vector6::<f64>::zeros());
        for &(i, j) in pairs {
            let (p, q, n) = (to_f64(&moved[i]), to_f64(&dst[j]), to_f64(&normals[j]));
            let jac = Vector6::from_iterator(p.cross(&n).iter().chain(n.iter()).copied());
            a += jac * jac.transpose();
            b += jac * (p - q).dot(&n);
        }
        let x = a.cholesky()?.solve(&(-b));
        let omega = Vector3::new(x[0], x[1], x[2]);
        Some(crate::geom::rigid(Rotation3::new(omega).matrix(), &Vector3::new(x[3], x[4], x[5])))
    })
}

fn unmatched(init: &Pose) -> Registration {
    Registration { rt: *init, iterations: 0, fitness: 0.0, inlier_rmse: 0.0 }
}

/// The fitness and inlier RMSE of `rt` (as ICP measures them), for an estimate made
/// without ICP; no iterations.
pub fn evaluate(src: &[[f32; 3]], dst: &[[f32; 3]], rt: &Pose, cfg: &IcpConfig) -> Registration {
    let Some(index) = NnIndex::new(dst) else { return unmatched(rt) };
    let (_, fitness, inlier_rmse) = correspond(&transform_points(rt, src), &index, cfg);
    Registration { rt: *rt, iterations: 0, fitness, inlier_rmse }
}

/// Closest-point pairs (src index, dst index) within the correspondence distance of
/// `moved` (= src under the current estimate), with their fitness and RMSE.
fn correspond(moved: &[[f32; 3]], index: &NnIndex<3>, cfg: &IcpConfig) -> (Vec<(usize, usize)>, f64, f64) {
    let found: Vec<Option<(usize, f32)>> =
        moved.par_iter().map(|q| index.nearest_within(q, cfg.max_correspondence_distance as f32)).collect();
    let sum_sq: f64 = found.iter().flatten().map(|&(_, d)| d as f64).sum();
    let pairs: Vec<(usize, usize)> = found.iter().enumerate().filter_map(|(i, f)| f.map(|(j, _)| (i, j))).collect();
    let rmse = if pairs.is_empty() { 0.0 } else { (sum_sq / pairs.len() as f64).sqrt() };
    let fitness = pairs.len() as f64 / moved.len().max(1) as f64;
    (pairs, fitness, rmse)
}

/// The ICP loop shared by both variants: `step` maps the moved source and its pairs to an
/// incremental transform (applied on the left), `None` when the pairs cannot determine one.
fn run(
    src: &[[f32; 3]],
    index: &NnIndex<3>,
    init: &Pose,
    cfg: &IcpConfig,
    step: impl Fn(&[[f32; 3]], &[(usize, usize)]) -> Option<Pose>,
) -> Registration {
    let mut rt = *init;
    let mut moved = transform_points(&rt, src);
    let (mut pairs, mut fitness, mut rmse) = correspond(&moved, index, cfg);
    let mut iterations = 0;
    while iterations < cfg.max_iterations {
        let Some(update) = step(&moved, &pairs) else { break };
        rt = update * rt;
        iterations += 1;
        moved = transform_points(&rt, src);
        let (next_pairs, next_fitness, next_rmse) = correspond(&moved, index, cfg);
        let converged = (next_fitness - fitness).abs() < cfg.tolerance && (next_rmse - rmse).abs() < cfg.tolerance;
        (pairs, fitness, rmse) = (next_pairs, next_fitness, next_rmse);
        if converged {
            break;
        }
    }
    Registration { rt, iterations, fitness, inlier_rmse: rmse }
}

#[cfg(test)]
mod tests {
    use super::super::test_scene::{self, errors};
    use super::*;

    #[test]
    fn point_to_plane_recovers_a_small_motion_between_two_views() {
        let gt = test_scene::pose(Vector3::new(0.3, 1.0, -0.2), 5.0, Vector3::new(0.06, -0.03, 0.07));
        let (src, dst) = test_scene::pair(&gt, 11);
        let res = icp_point_to_plane(&src, &dst, &Pose::identity(), &IcpConfig::default());
        let (r, t) = errors(&res.rt, &gt);
        assert!(r < 0.5 && t < 1.0, "{r} deg {t} cm");
        assert!(
            res.iterations < IcpConfig::default().max_iterations && res.fitness > 0.8 && res.inlier_rmse < 0.03,
            "{res:?}"
        );
    }

    #[test]
    fn point_to_point_recovers_a_small_motion_given_the_iterations() {
        // Point-to-point slides along planes by a fraction of the remaining offset per
        // iteration: a 5° / 10 cm offset takes about 150-250 iterations at a 5 cm gate.
        // Full overlap, as partial overlap biases it by about 1 cm even from the truth.
        let gt = test_scene::pose(Vector3::new(0.3, 1.0, -0.2), 5.0, Vector3::new(0.06, -0.03, 0.07));
        let (src, dst) = test_scene::resampled_pair(&gt, 11);
        let cfg = IcpConfig { max_iterations: 400, ..IcpConfig::default() };
        let res = icp_point_to_point(&src, &dst, &Pose::identity(), &cfg);
        let (r, t) = errors(&res.rt, &gt);
        assert!(r < 0.5 && t < 1.0, "{r} deg {t} cm");
        assert!(res.iterations < cfg.max_iterations, "{res:?}");
    }

    #[test]
    fn empty_destination_returns_the_initial_guess() {
        let init = test_scene::pose(Vector3::z(), 3.0, Vector3::new(0.1, 0.0, 0.0));
        let res = icp_point_to_plane(&[[0.0, 0.0, 1.0]], &[], &init, &IcpConfig::default());
        assert_eq!((res.rt, res.iterations), (init, 0));
    }
}
