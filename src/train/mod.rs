//! `mbf-pipe train`: the unsupervised trainer (reference.md 7) over prepared shards. Every
//! random draw (data order, RANSAC subsets) derives from the seed and the step, so a run
//! resumed from its last checkpoint ends with the same weights as an uninterrupted one.
//! Data-parallel over R ranks ([`train_dist`]): each rank runs its slice of every batch, the
//! norms' batch statistics and the gradients are summed over all ranks (`crate::dist`), and
//! every rank makes the same Adam update; rank 0 validates, logs and writes the checkpoints.

pub mod adam;
pub mod checkpoint;
pub mod log;
pub mod step;

use crate::dist::{Collective, Dist, Single};
use crate::error::{Error, Result};
use crate::model::batch::NetBatch;
use crate::model::net::PointMbf;
use crate::model::params::Params;
use crate::model::{BnMode, Ctx, NetConfig};
use crate::pairs::{self, PairRecord};
use crate::prep::frame::PreparedFrame;
use crate::prep::reader::ShardStore;
use crate::register::diff::ratio_weights_rows;
use crate::register::Matches;
use crate::rng::Rng;
use adam::{Adam, AdamConfig};
use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor, Var};
use checkpoint::TrainState;
use log::MetricRow;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;
use step::{match_views, seeded_subsets, weighted_loss, LossConfig, Terms};

#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Network variant (see `model::config::VARIANTS`).
    pub variant: String,
    /// An explicit network config (a pipeline's `[model.net]` table), in place of `variant`.
    pub net: Option<NetConfig>,
    /// Pairs per batch (the reference: 8).
    pub batch: usize,
    pub epochs: usize,
    /// Stop after this many optimiser steps in all (None: `epochs` full passes).
    pub max_steps: Option<u64>,
    /// The reference trains with seed 8.
    pub seed: u64,
    /// Image neighbours per point in V2G while training (train.py: 16).
    pub k_v2g: usize,
    /// Validate (and checkpoint) every this many steps, and at the end.
    pub val_every: u64,
    /// Write `last.safetensors` every this many steps (None: at each validation).
    pub checkpoint_every: Option<u64>,
    /// Validation pairs used (the first N of the split; None: all).
    pub val_pairs: Option<usize>,
    pub train_split: String,
    pub val_split: String,
    pub adam: AdamConfig,
    pub loss: LossConfig,
    /// Start a new run from these weights (a checkpoint or exported weights) with a fresh
    /// optimiser, instead of the seeded initialisation. Ignored when resuming.
    pub init: Option<PathBuf>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            variant: "full".into(),
            net: None,
            batch: 8,
            epochs: 1,
            max_steps: None,
            seed: 8,
            k_v2g: 16,
            val_every: 5000,
            checkpoint_every: None,
            val_pairs: None,
            train_split: "train".into(),
            val_split: "valid".into(),
            adam: AdamConfig::default(),
            loss: LossConfig::default(),
            init: None,
        }
    }
}

/// The `[train]` table of a TOML file (defaults where it is absent or silent).
pub fn load_config(path: &Path) -> Result<TrainConfig> {
    let text = crate::io::text::read_text(path)?;
    let bad = |e: &dyn std::fmt::Display| Error::format(path, e.to_string());
    let v: toml::Table = toml::from_str(&text).map_err(|e| bad(&e))?;
    match v.get("train") {
        Some(t) => t.clone().try_into().map_err(|e: toml::de::Error| bad(&e)),
        None => Ok(TrainConfig::default()),
    }
}

pub struct TrainSummary {
    pub steps: u64,
    pub resumed_from: Option<u64>,
    pub first_val: Option<f64>,
    pub last_val: Option<f64>,
    pub best_val: Option<f64>,
    pub out: PathBuf,
    /// Ranks, and the bytes this rank gave to the collectives per step (0 for one process).
    pub ranks: usize,
    pub sent_per_step: u64,
}

pub(crate) fn net_config(cfg: &TrainConfig) -> Result<NetConfig> {
    let mut net = match &cfg.net {
        Some(n) => n.clone(),
        None => NetConfig::named(&cfg.variant)?,
    };
    net.k_v2g = Some(cfg.k_v2g);
    Ok(net)
}

fn candle(e: candle_core::Error, what: &str) -> Error {
    Error::Invalid(format!("{what}: {e}"))
}

/// The pairs of step `s`: epoch-wise permutations of the training pairs, batches in order
/// (a last incomplete batch is dropped, as the reference's loader does).
fn batch_of(pairs: &[PairRecord], batch: usize, seed: u64, s: u64) -> Vec<PairRecord> {
    let per_epoch = (pairs.len() / batch).max(1) as u64;
    let (epoch, pos) = (s / per_epoch, (s % per_epoch) as usize);
    let mut order: Vec<usize> = (0..pairs.len()).collect();
    let mut rng = Rng::derive(seed, 1_000_000 + epoch);
    for i in (1..order.len()).rev() {
        order.swap(i, rng.below(i as u64 + 1) as usize);
    }
    order[pos * batch..((pos + 1) * batch).min(order.len())].iter().map(|&i| pairs[i].clone()).collect()
}

struct Trainer<'a> {
    cfg: &'a TrainConfig,
    store: ShardStore,
    net: PointMbf,
}

impl Trainer<'_> {
    fn frames(&self, pairs: &[PairRecord]) -> Result<(Vec<PreparedFrame>, Vec<PreparedFrame>)> {
        let mut v0 = Vec::new();
        let mut v1 = Vec::new();
        for p in pairs {
            v0.push(self.store.get(&p.sequence, p.frame0)?);
            v1.push(self.store.get(&p.sequence, p.frame1)?);
        }
        Ok((v0, v1))
    }

    fn loss(&self, pairs: &[PairRecord], ctx: &Ctx, seed: u64, step: u64, at: BatchSlice) -> Result<(Tensor, Terms)> {
        let (v0, v1) = self.frames(pairs)?;
        batch_loss(&self.net, &self.cfg.loss, &v0, &v1, ctx, seed, step, at)
            .map_err(|e| Error::Invalid(format!("step {step}, pairs {}: {e}", describe(pairs))))
    }

    fn validate(&self, pairs: &[PairRecord]) -> Result<Terms> {
        let mut mean = Terms::default();
        for (i, p) in pairs.iter().enumerate() {
            let ctx = Ctx::inference(BnMode::Eval);
            let one = BatchSlice::whole(1);
            let (_, t) = self.loss(std::slice::from_ref(p), &ctx, self.cfg.seed ^ 0x5eed_0000, i as u64, one)?;
            mean.add(&t, 1.0 / pairs.len() as f64);
        }
        Ok(mean)
    }
}

/// Where a rank's pairs sit in the step's batch: the first one's index there (each pair's
/// RANSAC draws follow it) and the batch's size (the loss is the batch mean).
#[derive(Clone, Copy, Debug)]
pub struct BatchSlice {
    pub first: usize,
    pub whole: usize,
}

impl BatchSlice {
    /// All of a batch of n pairs.
    pub fn whole(n: usize) -> Self {
        BatchSlice { first: 0, whole: n }
    }
}

/// The loss of pairs (v0[b], v1[b]), pairs `at.first..` of a batch of `at.whole`, as their
/// share of the batch mean (a graph to differentiate when `ctx` trains), and its terms. A
/// non-finite loss is an error naming the pair.
pub fn batch_loss(
    net: &PointMbf,
    cfg: &LossConfig,
    v0: &[PreparedFrame],
    v1: &[PreparedFrame],
    ctx: &Ctx,
    seed: u64,
    step: u64,
    at: BatchSlice,
) -> Result<(Tensor, Terms)> {
    let slots: Vec<&PreparedFrame> = v0.iter().chain(v1).collect();
    let batch = NetBatch::from_frames(&slots)?;
    let f = net.forward(&batch, ctx).map_err(|e| candle(e, "network"))?;
    let n = at.whole;
    let matched = match_all(&f, v0, v1, cfg).map_err(|e| candle(e, "matches"))?;
    let mut total: Option<Tensor> = None;
    let mut terms = Terms::default();
    for (b, (m, w)) in matched.iter().enumerate() {
        let pair_seed = Rng::derive(seed, step * 1024 + (at.first + b) as u64).next_u64();
        let (l, t) =
            weighted_loss(w, m, &v0[b], &v1[b], cfg, seeded_subsets(cfg, pair_seed)).map_err(|e| candle(e, "loss"))?;
        if !t.total.is_finite() {
            return Err(Error::Invalid(format!(
                "non-finite loss in pair {} {}/{} ({t:?}); stopping (nothing is skipped)",
                v0[b].sequence, v0[b].frame_id, v1[b].frame_id
            )));
        }
        terms.add(&t, 1.0 / n as f64);
        total = Some(match total {
            Some(s) => (s + l).map_err(|e| candle(e, "loss"))?,
            None => l,
        });
    }
    let total =
        (total.ok_or_else(|| Error::Invalid("an empty batch".into()))? / n as f64).map_err(|e| candle(e, "loss"))?;
    Ok((total, terms))
}

/// Every pair's matches on the descriptors f [2B, HW, 32] (views 0 then views 1), each with
/// its differentiable weights, all made by one set of gathers over f for the whole batch (a
/// per-pair narrow of f made a gradient of f's full size for each view in backward).
fn match_all(
    f: &Tensor,
    v0: &[PreparedFrame],
    v1: &[PreparedFrame],
    cfg: &LossConfig,
) -> candle_core::Result<Vec<(Matches, Tensor)>> {
    let (views, hw, dim) = f.dims3()?;
    let raw: Vec<f32> = f.detach().flatten_all()?.to_vec1()?;
    let view = |v: usize| &raw[v * hw * dim..(v + 1) * hw * dim];
    let n = v0.len();
    let found: Vec<_> =
        (0..n).map(|b| match_views(view(b), view(n + b), &v0[b], &v1[b], cfg)).collect::<candle_core::Result<_>>()?;
    let plans: Vec<_> = found.iter().enumerate().map(|(b, (_, p))| (p, [(b * hw, hw), ((n + b) * hw, hw)])).collect();
    let w = ratio_weights_rows(&f.reshape((views * hw, dim))?, &plans)?;
    let mut start = 0;
    found
        .into_iter()
        .map(|(m, p)| {
            start += p.len();
            Ok((m, w.narrow(0, start - p.len(), p.len())?))
        })
        .collect()
}

/// The gradients of `loss`, the accumulators of candle's backward (zeros, then added to)
/// from zero pages (`alloc::with_zero_pages`).
pub(crate) fn backward(loss: &Tensor) -> candle_core::Result<candle_core::backprop::GradStore> {
    crate::alloc::with_zero_pages(true, || loss.backward())
}

fn describe(pairs: &[PairRecord]) -> String {
    pairs.iter().map(|p| format!("{} {}/{}", p.sequence, p.frame0, p.frame1)).collect::<Vec<_>>().join(", ")
}

/// The weights of `path` for a new run of `net`: the same variant (k_v2g may differ).
fn init_params(path: &Path, net: &NetConfig) -> Result<std::sync::Arc<Params>> {
    if let Some(c) = crate::model::infer::checkpoint_config(path)? {
        if (NetConfig { k_v2g: net.k_v2g, ..c.clone() }) != *net {
            return Err(Error::format(path, format!("holds a {c:?} network; this run trains {net:?}")));
        }
    }
    Params::from_file(path)
}

/// The gradients of `vars` in `grads` replaced by their sums over all ranks (f32 on the wire,
/// added in rank order: the same bits on every rank).
fn sum_grads(c: &dyn Collective, vars: &BTreeMap<String, Var>, grads: &mut GradStore) -> Result<()> {
    let fail = |e: candle_core::Error| candle(e, "gradients for the all-reduce");
    let mut flat: Vec<f32> = Vec::new();
    let mut held = Vec::new();
    for var in vars.values() {
        let g = grads.get(var);
        held.push(g.is_some());
        match g {
            Some(g) => {
                flat.extend(g.to_dtype(DType::F32).and_then(|g| g.flatten_all()?.to_vec1::<f32>()).map_err(fail)?)
            }
            None => flat.resize(flat.len() + var.elem_count(), 0.0),
        }
    }
    let sum = crate::dist::sum_f32(c, &flat)?;
    let mut at = 0;
    for (var, held) in vars.values().zip(held) {
        let n = var.elem_count();
        if held {
            let g =
                Tensor::from_slice(&sum[at..at + n], var.shape(), var.device()).and_then(|g| g.to_dtype(var.dtype()));
            grads.insert(var, g.map_err(fail)?);
        }
        at += n;
    }
    Ok(())
}

/// The batch's loss terms from each rank's share of them.
fn sum_terms(c: &dyn Collective, t: &Terms) -> Result<Terms> {
    let s = crate::dist::sum_f64(c, &[t.total, t.rgb, t.depth, t.corr])?;
    Ok(Terms { total: s[0], rgb: s[1], depth: s[2], corr: s[3] })
}

/// An error unless every rank holds the same weights (they make the same updates from the
/// same sums, so a difference is a bug, caught at each checkpoint).
fn check_same_weights(c: &dyn Collective, vars: &BTreeMap<String, Var>, step: u64) -> Result<()> {
    use std::hash::Hasher;
    // DefaultHasher::new has fixed keys: the same bits hash alike in every process.
    let mut h = std::hash::DefaultHasher::new();
    for (name, var) in vars {
        let v: Vec<f32> = var.as_tensor().flatten_all().and_then(|t| t.to_vec1()).map_err(|e| candle(e, name))?;
        h.write(name.as_bytes());
        v.iter().for_each(|x| h.write_u32(x.to_bits()));
    }
    let h = h.finish();
    let all = crate::dist::gather_f64(c, &[(h >> 32) as f64, (h & 0xffff_ffff) as f64])?;
    match all.iter().position(|r| *r != all[0]) {
        Some(r) => Err(Error::Invalid(format!("at step {step} rank {r}'s weights differ from rank 0's"))),
        None => Ok(()),
    }
}

/// Trains in one process: [`train_dist`] with one rank.
pub fn train(work: &Path, out: &Path, cfg: &TrainConfig, resume: bool) -> Result<TrainSummary> {
    train_dist(work, out, cfg, resume, &(Arc::new(Single) as Dist))
}

/// Trains as rank `dist.rank()` of `dist.size()`, each taking an equal slice of every batch
/// from the shared shards; R ranks with B / R pairs each make the steps of one process with
/// B, up to the rounding of sums split over ranks. A rank that fails stops every rank, and
/// its error names it.
pub fn train_dist(work: &Path, out: &Path, cfg: &TrainConfig, resume: bool, dist: &Dist) -> Result<TrainSummary> {
    let r = train_ranks(work, out, cfg, resume, dist);
    match r {
        Err(e) if dist.size() > 1 => {
            dist.abort(&e.to_string());
            Err(Error::Invalid(format!("rank {} of {}: {e}", dist.rank(), dist.size())))
        }
        r => r,
    }
}

fn train_ranks(work: &Path, out: &Path, cfg: &TrainConfig, resume: bool, dist: &Dist) -> Result<TrainSummary> {
    let net_cfg = net_config(cfg)?;
    let (rank, ranks) = (dist.rank(), dist.size());
    if cfg.batch == 0 {
        return Err(Error::Invalid("batch must be at least 1".into()));
    }
    if cfg.batch % ranks != 0 {
        // Equal slices: BatchNorm's running statistics count each rank's images alike.
        return Err(Error::Invalid(format!("a batch of {} does not split evenly over {ranks} ranks", cfg.batch)));
    }
    let lead = rank == 0;
    let train_pairs = pairs::read_manifest(work, &cfg.train_split)?;
    if train_pairs.len() < cfg.batch {
        return Err(Error::Invalid(format!(
            "{} `{}` pairs for batches of {}: prepare more data or use a smaller --batch",
            train_pairs.len(),
            cfg.train_split,
            cfg.batch
        )));
    }
    let mut val_pairs = pairs::read_manifest(work, &cfg.val_split).unwrap_or_default();
    if let Some(n) = cfg.val_pairs {
        val_pairs.truncate(n);
    }
    let store = ShardStore::open(work)?;
    if let Some(p) = train_pairs
        .iter()
        .chain(&val_pairs)
        .find(|p| !store.contains(&p.sequence, p.frame0) || !store.contains(&p.sequence, p.frame1))
    {
        return Err(Error::Invalid(format!(
            "pair {} {}/{} is not prepared; run `mbf-pipe prepare --splits {},{}`",
            p.sequence, p.frame0, p.frame1, cfg.train_split, cfg.val_split
        )));
    }
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let last = out.join(checkpoint::LAST);
    let (params, mut adam, mut state, mut rows) = if resume && last.exists() {
        let c = checkpoint::load(&last)?;
        if c.net != net_cfg {
            return Err(Error::format(
                &last,
                format!("was trained as {:?}, asked to continue as {:?}", c.net, net_cfg),
            ));
        }
        let rows = log::resume(&out.join("metrics.csv"), c.log.as_deref(), c.state.step)?;
        (Params::from_tensors(c.tensors), c.adam, c.state, rows)
    } else if last.exists() {
        return Err(Error::Invalid(format!(
            "{} holds a run already: pass --resume, or choose another --out",
            out.display()
        )));
    } else {
        let params = match &cfg.init {
            Some(p) => init_params(p, &net_cfg)?,
            None => Params::seeded(cfg.seed),
        };
        (params, Adam::new(cfg.adam.clone()), TrainState { step: 0, best_val: None, best_step: None }, Vec::new())
    };
    adam.cfg = cfg.adam.clone();
    let resumed_from = (state.step > 0).then_some(state.step);
    let net =
        PointMbf::new(&net_cfg, &params.var_builder(DType::F32)).map_err(|e| candle(e, "building the network"))?;
    let tr = Trainer { cfg, store, net };
    let per_epoch = (train_pairs.len() / cfg.batch) as u64;
    let total = cfg.max_steps.unwrap_or(per_epoch * cfg.epochs as u64);
    let ckpt_every = cfg.checkpoint_every.unwrap_or(cfg.val_every).max(1);
    let progress = if lead { crate::progress::bar(total, "train") } else { crate::progress::Progress::hidden() };
    progress.set_position(state.step);
    let mut first_val = rows.iter().find(|r| r.split == "valid").map(|r| r.total);
    let mut last_val = rows.iter().rev().find(|r| r.split == "valid").map(|r| r.total);
    if state.step == 0 && !val_pairs.is_empty() && lead {
        // Validation at step 0 (as the reference): the untrained network's loss.
        let v = tr.validate(&val_pairs)?;
        rows.push(MetricRow::new(0, "valid", &v, 0.0));
        first_val = Some(v.total);
        last_val = first_val;
    }
    let started = Instant::now();
    let start_step = state.step;
    let sent_before = crate::dist::bytes_sent();
    while state.step < total {
        let s = state.step;
        let pairs = batch_of(&train_pairs, cfg.batch, cfg.seed, s);
        let per = cfg.batch / ranks;
        let at = BatchSlice { first: rank * per, whole: cfg.batch };
        let ctx = Ctx::training();
        let t = Instant::now();
        let mine = &pairs[at.first..at.first + per];
        let (loss, mut terms) = crate::dist::scoped(dist, || tr.loss(mine, &ctx, cfg.seed, s, at))?;
        let mut grads =
            crate::dist::scoped(dist, || backward(&loss)).map_err(|e| candle(e, &format!("backward at step {s}")))?;
        let vars = params.vars();
        if ranks > 1 {
            sum_grads(dist.as_ref(), &vars, &mut grads)?;
            terms = sum_terms(dist.as_ref(), &terms)?;
        }
        adam.update(&vars, &grads).map_err(|e| candle(e, &format!("Adam at step {s}")))?;
        for (name, value) in ctx.bn_updates.borrow().iter() {
            let var = params.var(name).ok_or_else(|| Error::Invalid(format!("no running statistic `{name}`")))?;
            var.set(value).map_err(|e| candle(e, name))?;
        }
        state.step += 1;
        let secs = t.elapsed().as_secs_f64();
        rows.push(MetricRow::new(state.step, "train", &terms, secs));
        let rate = (state.step - start_step) as f64 / started.elapsed().as_secs_f64();
        progress.set_message(format!("loss {:.4} ({:.2} steps/s)", terms.total, rate));
        progress.set_position(state.step);
        let end = state.step == total;
        if (state.step % cfg.val_every.max(1) == 0 || end) && !val_pairs.is_empty() && lead {
            let v = tr.validate(&val_pairs)?;
            rows.push(MetricRow::new(state.step, "valid", &v, 0.0));
            last_val = Some(v.total);
            if state.best_val.is_none_or(|b| v.total < b) {
                state.best_val = Some(v.total);
                state.best_step = Some(state.step);
                checkpoint::save(&out.join(checkpoint::BEST), &params.vars(), &adam, &net_cfg, &state, &rows)?;
            }
        }
        let checkpoint = state.step % ckpt_every == 0 || state.step % cfg.val_every.max(1) == 0 || end;
        if checkpoint && ranks > 1 {
            check_same_weights(dist.as_ref(), &params.vars(), state.step)?;
        }
        if checkpoint && lead {
            // The checkpoint first: every logged row is backed by one (a failed save, say
            // on a full disk, leaves the log at the previous checkpoint). A crash between
            // the two writes costs the log one interval's rows, never the weights.
            checkpoint::save(&last, &params.vars(), &adam, &net_cfg, &state, &rows)?;
            log::write(&out.join("metrics.csv"), &rows)?;
        }
    }
    progress.finish_and_clear();
    if lead {
        if state.step == start_step {
            checkpoint::save(&last, &params.vars(), &adam, &net_cfg, &state, &rows)?;
        }
        log::write(&out.join("metrics.csv"), &rows)?;
        log::plot(&rows, &out.join("loss.png"))?;
    }
    Ok(TrainSummary {
        steps: state.step,
        resumed_from,
        first_val,
        last_val,
        best_val: state.best_val,
        out: out.to_owned(),
        ranks,
        sent_per_step: (crate::dist::bytes_sent() - sent_before) / (state.step - start_step).max(1),
    })
}
