//! Hypothesise-and-verify registration. [`search`] is the one RANSAC loop (parallel,
//! deterministic, with an optional adaptive stop), shared by the learned method and FPFH.
//! The learned method's is the reference's randomised weighted Procrustes (spec 5): fit one
//! hypothesis per random subset of the matches, score each on all matches, keep the best.
//! Estimation and scoring are separate functions, so either can be swapped
//! (`ransac_with_subsets`).

use super::procrustes::weighted_procrustes;
use super::Estimate;
use crate::geom::Pose;
use crate::rng::Rng;
use nalgebra::Vector3;
use rayon::prelude::*;
use std::cmp::Ordering;

/// Hypotheses are fitted and scored in parallel batches of this many (the winner does not
/// depend on it, nor on the thread count).
const BATCH: usize = 1024;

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
    E: Fn(&[[f64; 3]], &[[f64; 3]], &[f64]) -> Pose + Sync,
    S: Fn(&Pose, &[[f64; 3]], &[[f64; 3]], &[f64]) -> f64 + Sync,
{
    let fit = |i: usize| Some(fit_on(p, q, w, subsets[i].iter().copied(), &estimate));
    let (best, _) = search(subsets.len(), fit, |rt| score(rt, p, q, w), |_| usize::MAX);
    let best = best.expect("no hypotheses");
    match refine {
        Some(refine) => {
            let rt = refined(&best.rt, p, q, w, refine, &estimate);
            Estimate { rt, best_hypothesis: best.index, score: score(&rt, p, q, w) }
        }
        None => Estimate { rt: best.rt, best_hypothesis: best.index, score: best.score },
    }
}

/// A fitted hypothesis of [`search`] and its score.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hypothesis<S> {
    pub index: usize,
    pub rt: Pose,
    pub score: S,
}

impl<S: PartialOrd> Hypothesis<S> {
    /// The lower score, then the earlier hypothesis: a total order, so the parallel reduction
    /// picks what a sequential scan for the first strict minimum would. A score that does not
    /// compare with itself (NaN) loses to any that does.
    fn better(self, other: Self) -> Self {
        let (early, late) = if self.index <= other.index { (self, other) } else { (other, self) };
        let comparable = |h: &Self| h.score.partial_cmp(&h.score).is_some();
        match late.score.partial_cmp(&early.score) {
            Some(Ordering::Less) => late,
            Some(_) => early,
            None if comparable(&early) || !comparable(&late) => early,
            None => late,
        }
    }
}

/// The RANSAC loop: hypothesis i is `fit(i)` (None: a degenerate sample, or one a pre-check
/// refuses), scored by `score` (lower is better); the best by [`Hypothesis::better`] wins.
/// Up to `max` hypotheses, fewer once `needed(best so far)` says more are pointless (an
/// adaptive stop, checked after each batch). Returns the winner (None when nothing was
/// fitted) and the number of hypotheses drawn.
pub fn search<S, F, C, N>(max: usize, fit: F, score: C, needed: N) -> (Option<Hypothesis<S>>, usize)
where
    S: PartialOrd + Copy + Send,
    F: Fn(usize) -> Option<Pose> + Sync,
    C: Fn(&Pose) -> S + Sync,
    N: Fn(&Hypothesis<S>) -> usize,
{
    let mut best: Option<Hypothesis<S>> = None;
    let (mut done, mut required) = (0, max);
    while done < required {
        let end = (done + BATCH).min(required);
        let batch = (done..end)
            .into_par_iter()
            .filter_map(|index| fit(index).map(|rt| Hypothesis { index, score: score(&rt), rt }))
            .reduce_with(Hypothesis::better);
        best = match (best, batch) {
            (Some(a), Some(b)) => Some(a.better(b)),
            (a, b) => a.or(b),
        };
        done = end;
        if let Some(b) = &best {
            required = required.min(needed(b));
        }
    }
    (best, done)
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

/// `rt` polished by [`Refine`]: re-fit `estimate` on the matches within `inlier_distance`
/// of the current pose, until the set stops changing or falls below 3.
pub fn refined<E>(rt: &Pose, p: &[[f64; 3]], q: &[[f64; 3]], w: &[f64], refine: &Refine, estimate: &E) -> Pose
where
    E: Fn(&[[f64; 3]], &[[f64; 3]], &[f64]) -> Pose,
{
    let inliers = |rt: &Pose| -> Vec<usize> {
        (0..p.len()).filter(|&i| residual(rt, &p[i], &q[i]) < refine.inlier_distance).collect()
    };
    let mut rt = *rt;
    let mut set = inliers(&rt);
    for _ in 0..refine.iterations {
        if set.len() < 3 {
            break;
        }
        rt = fit_on(p, q, w, set.iter().copied(), estimate);
        let next = inliers(&rt);
        if next == set {
            break;
        }
        set = next;
    }
    rt
}

#[cfg(test)]
mod tests {
    use super::super::procrustes::tests::{apply, random_pose};
    use super::super::test_scene::errors;
    use super::*;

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
                let (dr, dt) = errors(&plain.rt, &gt);
                assert!(dr < 1.0 && dt < 1.0, "trial {trial} {cfg:?}: {dr} deg, {dt} cm");
                let refine = Refine { inlier_distance: 0.01, iterations: 5 };
                let polished = ransac(&p, &q, w, &RansacConfig { refine: Some(refine), ..cfg.clone() });
                let (pr, pt) = errors(&polished.rt, &gt);
                assert!(pr < 0.05 && pt < 0.05, "refined: {pr} deg, {pt} cm");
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

    /// Hypothesis i of a search whose pose carries i as its x translation.
    fn numbered(i: usize) -> Pose {
        crate::geom::rigid(&nalgebra::Matrix3::identity(), &Vector3::new(i as f64, 0.0, 0.0))
    }

    #[test]
    fn search_takes_the_first_strict_minimum_skips_refusals_and_stops_early() {
        let scores = [2.0, f64::NAN, 1.0, 1.0];
        let score = |rt: &Pose| scores[rt[(0, 3)] as usize];
        let (best, drawn) = search(4, |i| Some(numbered(i)), score, |_| usize::MAX);
        assert_eq!((best.map(|b| (b.index, b.score)), drawn), (Some((2, 1.0)), 4));
        // All NaN: the first; none fitted: no winner.
        let (best, _) = search(3, |i| Some(numbered(i)), |_| f64::NAN, |_| usize::MAX);
        assert_eq!(best.map(|b| b.index), Some(0));
        assert_eq!(search(3, |_| None, |_| 0.0, |_| usize::MAX), (None, 3));
        // Across batches the same order holds (ties go to the earlier), odd hypotheses are
        // refused, and the adaptive stop ends the search at `needed` (2040 is never drawn).
        let (best, drawn) = search(
            100_000,
            |i| (i % 2 == 0).then(|| numbered(i)),
            |rt: &Pose| if [1030.0, 2040.0].contains(&rt[(0, 3)]) { 0 } else { 1 },
            |_| BATCH + 20,
        );
        assert_eq!((best.map(|b| (b.index, b.score)), drawn), (Some((1030, 0)), BATCH + 20));
        let (best, _) =
            search(3000, |i| (i % 2 == 1).then(|| numbered(i)), |rt: &Pose| 3000 - rt[(0, 3)] as usize, |_| usize::MAX);
        assert_eq!(best.map(|b| b.index), Some(2999));
    }

    #[test]
    fn losses_follow_the_reference() {
        let (p, q) = ([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], [[0.0, 0.0, 1.0], [1.0, 0.0, 3.0]]);
        assert_eq!(mean_weighted_residual(&Pose::identity(), &p, &q, &[2.0, 1.0]), 2.5);
        assert!((corr_loss(&Pose::identity(), &p, &q, &[2.0, 1.0]) - 5.0 / 3.0).abs() < 1e-12);
    }
}
