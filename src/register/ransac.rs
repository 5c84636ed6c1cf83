//! The reference's randomised weighted Procrustes (spec 5): fit one hypothesis per random
//! subset of the matches, score each on all matches, keep the best. Estimation and scoring
//! are separate functions, so either can be swapped (`ransac_with_subsets`).

use super::procrustes::weighted_procrustes;
use super::Estimate;
use crate::geom::Pose;
use crate::rng::Rng;
use nalgebra::Vector3;

/// Optional polish after selection (the reference has none, so it is off by default): re-fit
/// the estimator on the matches whose residual under the current pose is below
/// `inlier_distance` (metres), up to `iterations` times, stopping early when the inlier set is
/// unchanged or has fewer than 3 matches. The re-fit is kept whatever the score says: the
/// reference score sums over outliers too, whose residuals swamp an inlier-level gain.
#[derive(Clone, Debug, PartialEq)]
pub struct Refine {
    pub inlier_distance: f64,
    pub iterations: usize,
}

#[derive(Clone, Debug, PartialEq)]
pub struct RansacConfig {
    pub hypotheses: usize,
    /// Matches per subset, drawn uniformly with replacement.
    pub subset_size: usize,
    pub seed: u64,
    pub refine: Option<Refine>,
}

impl RansacConfig {
    /// test.py's `boost_alignment`: 100 subsets of int(0.05 · 400) = 20.
    pub fn test() -> Self {
        RansacConfig { hypotheses: 100, subset_size: 20, seed: 1234, refine: None }
    }

    /// train.py: 10 subsets of int(0.2 · 400) = 80.
    pub fn train() -> Self {
        RansacConfig { hypotheses: 10, subset_size: 80, ..Self::test() }
    }
}

/// `cfg.hypotheses` subsets of `cfg.subset_size` indices in [0, n), with replacement, from our
/// Rng (so not torch's subsets: replay those with `ransac_with_subsets`).
pub fn draw_subsets(n: usize, cfg: &RansacConfig) -> Vec<Vec<usize>> {
    assert!(n > 0, "no matches to draw from");
    let mut rng = Rng::new(cfg.seed);
    (0..cfg.hypotheses).map(|_| (0..cfg.subset_size).map(|_| rng.below(n as u64) as usize).collect()).collect()
}

/// Default configuration of the whole step: weighted Procrustes hypotheses, the reference score.
pub fn ransac(p: &[[f64; 3]], q: &[[f64; 3]], w: &[f64], cfg: &RansacConfig) -> Estimate {
    let subsets = draw_subsets(p.len(), cfg);
    ransac_with_subsets(p, q, w, &subsets, weighted_procrustes, mean_weighted_residual, cfg.refine.as_ref())
}

/// One hypothesis per subset (e.g. the golden's recorded `align.subsets`) from `estimate`
/// (given the subset's points and raw weights), the lowest `score` wins, then the optional
/// refinement.
pub fn ransac_with_subsets<E, S>(
    p: &[[f64; 3]],
    q: &[[f64; 3]],
    w: &[f64],
    subsets: &[Vec<usize>],
    estimate: E,
    score: S,
    refine: Option<&Refine>,
) -> Estimate
where
    E: Fn(&[[f64; 3]], &[[f64; 3]], &[f64]) -> Pose,
    S: Fn(&Pose, &[[f64; 3]], &[[f64; 3]], &[f64]) -> f64,
{
    let hyps = hypotheses(p, q, w, subsets, &estimate);
    let (best_hypothesis, s) = select(&hyps, |rt| score(rt, p, q, w));
    let mut est = Estimate { rt: hyps[best_hypothesis], best_hypothesis, score: s };
    if let Some(refine) = refine {
        polish(&mut est, p, q, w, refine, &estimate, &score);
    }
    est
}

/// The fitted pose of every subset.
pub fn hypotheses<E>(p: &[[f64; 3]], q: &[[f64; 3]], w: &[f64], subsets: &[Vec<usize>], estimate: E) -> Vec<Pose>
where
    E: Fn(&[[f64; 3]], &[[f64; 3]], &[f64]) -> Pose,
{
    subsets.iter().map(|s| fit_on(p, q, w, s.iter().copied(), &estimate)).collect()
}

fn fit_on<E>(p: &[[f64; 3]], q: &[[f64; 3]], w: &[f64], idx: impl Iterator<Item = usize>, estimate: &E) -> Pose
where
    E: Fn(&[[f64; 3]], &[[f64; 3]], &[f64]) -> Pose,
{
    let (mut ps, mut qs, mut ws) = (Vec::new(), Vec::new(), Vec::new());
    for i in idx {
        ps.push(p[i]);
        qs.push(q[i]);
        ws.push(w[i]);
    }
    estimate(&ps, &qs, &ws)
}

/// Index and score of the first hypothesis with the strictly smallest score (a NaN score
/// never wins unless all are NaN). Panics on no hypotheses.
pub fn select(hyps: &[Pose], mut score: impl FnMut(&Pose) -> f64) -> (usize, f64) {
    assert!(!hyps.is_empty(), "no hypotheses");
    let mut best = (0, score(&hyps[0]));
    for (i, h) in hyps.iter().enumerate().skip(1) {
        let s = score(h);
        if s < best.1 || (best.1.is_nan() && !s.is_nan()) {
            best = (i, s);
        }
    }
    best
}

fn residual(rt: &Pose, p: &[f64; 3], q: &[f64; 3]) -> f64 {
    (rt.fixed_view::<3, 3>(0, 0) * Vector3::from(*p) + rt.fixed_view::<3, 1>(0, 3) - Vector3::from(*q)).norm()
}

/// The reference score: mean over all matches of w·‖R p + t − q‖ (raw weights, unsquared).
pub fn mean_weighted_residual(rt: &Pose, p: &[[f64; 3]], q: &[[f64; 3]], w: &[f64]) -> f64 {
    p.iter().zip(q).zip(w).map(|((p, q), w)| w * residual(rt, p, q)).sum::<f64>() / p.len() as f64
}

/// The reference's correspondence loss: Σ (w / Σw)·‖R p + t − q‖.
pub fn corr_loss(rt: &Pose, p: &[[f64; 3]], q: &[[f64; 3]], w: &[f64]) -> f64 {
    let total: f64 = w.iter().sum();
    p.iter().zip(q).zip(w).map(|((p, q), w)| w / total * residual(rt, p, q)).sum()
}

fn polish<E, S>(est: &mut Estimate, p: &[[f64; 3]], q: &[[f64; 3]], w: &[f64], refine: &Refine, estimate: &E, score: &S)
where
    E: Fn(&[[f64; 3]], &[[f64; 3]], &[f64]) -> Pose,
    S: Fn(&Pose, &[[f64; 3]], &[[f64; 3]], &[f64]) -> f64,
{
    let inliers = |rt: &Pose| -> Vec<usize> {
        (0..p.len()).filter(|&i| residual(rt, &p[i], &q[i]) < refine.inlier_distance).collect()
    };
    let mut set = inliers(&est.rt);
    for _ in 0..refine.iterations {
        if set.len() < 3 {
            break;
        }
        est.rt = fit_on(p, q, w, set.iter().copied(), estimate);
        est.score = score(&est.rt, p, q, w);
        let next = inliers(&est.rt);
        if next == set {
            break;
        }
        set = next;
    }
}

#[cfg(test)]
mod tests {
    use super::super::procrustes::tests::{apply, random_pose};
    use super::*;

    /// Rotation error (degrees) and translation error (metres).
    fn pose_error(a: &Pose, b: &Pose) -> (f64, f64) {
        let r = a.fixed_view::<3, 3>(0, 0).transpose() * b.fixed_view::<3, 3>(0, 0);
        let cos = ((r.trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
        (cos.acos().to_degrees(), (a.fixed_view::<3, 1>(0, 3) - b.fixed_view::<3, 1>(0, 3)).norm())
    }

    /// 400 matches, the first half inliers (1 mm noise), the rest random.
    fn half_outliers(rng: &mut Rng, gt: &Pose) -> (Vec<[f64; 3]>, Vec<[f64; 3]>) {
        let p: Vec<[f64; 3]> =
            (0..400).map(|_| [rng.range(-2.0, 2.0), rng.range(-1.5, 1.5), rng.range(0.5, 4.0)]).collect();
        let q = p
            .iter()
            .enumerate()
            .map(|(i, x)| {
                if i < 200 {
                    let y = apply(gt, x);
                    [y[0] + 1e-3 * rng.normal(), y[1] + 1e-3 * rng.normal(), y[2] + 1e-3 * rng.normal()]
                } else {
                    [rng.range(-2.0, 2.0), rng.range(-1.5, 1.5), rng.range(0.5, 4.0)]
                }
            })
            .collect();
        (p, q)
    }

    #[test]
    fn recovers_the_pose_with_half_outliers() {
        let mut rng = Rng::new(9);
        for trial in 0..5 {
            let gt = random_pose(&mut rng);
            let (p, q) = half_outliers(&mut rng, &gt);
            // Equal weights: small subsets, so that some are outlier-free.
            let equal = vec![1.0; 400];
            let small = RansacConfig { hypotheses: 300, subset_size: 3, seed: trial, refine: None };
            // Down-weighted outliers (as the ratio test does): the reference setting as is. The
            // centroids weigh linearly, so a weight of 0.01 would still pull t by ~1 cm.
            let low: Vec<f64> = (0..400).map(|i| if i < 200 { 1.0 } else { 1e-3 }).collect();
            for (w, cfg) in [(&equal, &small), (&low, &RansacConfig::test())] {
                let plain = ransac(&p, &q, w, cfg);
                let (dr, dt) = pose_error(&plain.rt, &gt);
                assert!(dr < 1.0 && dt < 0.01, "trial {trial} {cfg:?}: {dr} deg, {dt} m");
                let refine = Refine { inlier_distance: 0.01, iterations: 5 };
                let polished = ransac(&p, &q, w, &RansacConfig { refine: Some(refine), ..cfg.clone() });
                let (pr, pt) = pose_error(&polished.rt, &gt);
                assert!(pr < 0.05 && pt < 5e-4, "refined: {pr} deg, {pt} m");
            }
        }
    }

    #[test]
    fn deterministic_per_seed() {
        let mut rng = Rng::new(2);
        let gt = random_pose(&mut rng);
        let (p, q) = half_outliers(&mut rng, &gt);
        let w: Vec<f64> = (0..400).map(|_| rng.uniform()).collect();
        let cfg = RansacConfig::train();
        assert_eq!(ransac(&p, &q, &w, &cfg), ransac(&p, &q, &w, &cfg));
        assert_ne!(draw_subsets(400, &cfg), draw_subsets(400, &RansacConfig { seed: 7, ..cfg.clone() }));
        assert!(draw_subsets(400, &cfg).iter().all(|s| s.len() == 80 && s.iter().all(|&i| i < 400)));
    }

    #[test]
    fn selection_takes_the_first_strict_minimum_and_losses_follow_the_reference() {
        let hyps = vec![Pose::identity(); 4];
        let scores = [2.0, f64::NAN, 1.0, 1.0];
        let mut k = 0;
        assert_eq!(
            select(&hyps, |_| {
                k += 1;
                scores[k - 1]
            }),
            (2, 1.0)
        );
        let (p, q) = ([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], [[0.0, 0.0, 1.0], [1.0, 0.0, 3.0]]);
        assert_eq!(mean_weighted_residual(&Pose::identity(), &p, &q, &[2.0, 1.0]), 2.5);
        assert!((corr_loss(&Pose::identity(), &p, &q, &[2.0, 1.0]) - 5.0 / 3.0).abs() < 1e-12);
    }
}
