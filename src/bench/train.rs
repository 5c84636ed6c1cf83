//! `bench train`: one training step on a synthetic batch of 128x128 view pairs, forward
//! (network + matching + RANSAC + renders + loss) and backward timed apart, with where the
//! step's heap goes.

use super::rate::{sgemm_all_cores, Sample};
use super::{conv_flops, conv_ratios, Runs};
use crate::error::{Error, Result};
use crate::model::net::PointMbf;
use crate::model::params::Params;
use crate::model::Ctx;
use crate::prep::frame::prepared_frames;
use crate::prep::frame::PrepConfig;
use crate::synth::{SynthConfig, SynthLayout};
use crate::train::{backward, batch_loss, net_config, BatchSlice, TrainConfig};
use candle_core::DType;
use std::time::Instant;

pub fn run(batch: usize, runs: usize) -> Result<String> {
    let cfg = SynthConfig { layout: SynthLayout::ThreeDMatch, frames: 20 + batch, ..SynthConfig::default() };
    let ids: Vec<usize> = (0..batch).flat_map(|i| [i, i + 20]).collect();
    let frames = prepared_frames(&cfg, 0, &ids, &PrepConfig::for_dataset(crate::ingest::Dataset::ThreeDMatch));
    let (v0, v1): (Vec<_>, Vec<_>) = frames.chunks(2).map(|c| (c[0].clone(), c[1].clone())).unzip();
    let train = TrainConfig::default();
    let params = Params::seeded(train.seed);
    let candle = |e: candle_core::Error| Error::Invalid(format!("bench train: {e}"));
    let net = PointMbf::new(&net_config(&train)?, &params.var_builder(DType::F32)).map_err(candle)?;
    let (mut fwd, mut bwd, mut rates) = (Vec::new(), Vec::new(), Vec::new());
    let mut memory = String::new();
    // Step 0 warms up (first touch of the buffers) and is not counted.
    for step in 0..runs as u64 + 1 {
        // The rate before, between forward and backward, and after (the host drifts).
        let rate0 = sgemm_all_cores();
        let base = crate::alloc::live();
        crate::alloc::reset_peak();
        let ctx = Ctx::training().profiled();
        let t = Instant::now();
        let (loss, _) = batch_loss(&net, &train.loss, &v0, &v1, &ctx, train.seed, step, BatchSlice::whole(batch))?;
        let f = t.elapsed().as_secs_f64();
        let kept = crate::alloc::live().saturating_sub(base);
        let rate1 = sgemm_all_cores();
        let t = Instant::now();
        backward(&loss).map_err(candle)?;
        let b = t.elapsed().as_secs_f64();
        drop(loss);
        let rate2 = sgemm_all_cores();
        if step > 0 {
            fwd.push(f);
            bwd.push(b);
            // Each half beside the mean of the rates either side of it, weighted by its time.
            rates.push((f * 0.5 * (rate0 + rate1) + b * 0.5 * (rate1 + rate2)) / (f + b));
        }
        memory = memory_profile(&ctx.stages(), kept, crate::alloc::peak().saturating_sub(base));
    }
    let samples: Vec<Sample> =
        fwd.iter().zip(&bwd).zip(&rates).map(|((f, b), &rate)| Sample { secs: f + b, rate }).collect();
    // Both views of each pair: forward once, backward twice (input and weight gradients).
    let flops = conv_flops(128, true).times(3.0 * 2.0 * batch as f64);
    Ok(format!(
        "bench train: one step, batch {batch} pairs at 128x128, {} threads, {runs} steps after a warm-up\n  \
         forward  {}\n  backward {}\n  step     {}\n           {}\n  all-core sgemm rate beside the steps (2048³ f32): {}{memory}",
        rayon::current_num_threads(),
        Runs(fwd).show(1.0, 2, " s"),
        Runs(bwd).show(1.0, 2, " s"),
        Runs(samples.iter().map(|s| s.secs).collect()).show(1.0, 2, " s"),
        conv_ratios(flops, &samples),
        Runs(rates).show(1.0, 0, " GFLOP/s"),
    ))
}

/// Where a step's heap goes: what the network's forward keeps, the largest growths from one
/// named intermediate to the next, what the whole forward keeps for backward, and the peak.
fn memory_profile(stages: &[(String, f64, isize)], kept: usize, peak: usize) -> String {
    const MB: f64 = 1e6;
    let Some(net) = stages.last() else { return String::new() };
    let mut growth: Vec<(&str, isize)> = stages
        .iter()
        .scan(0, |prev, (name, _, live)| Some((name.as_str(), live - std::mem::replace(prev, *live))))
        .collect();
    growth.sort_by_key(|g| -g.1);
    let top: Vec<String> = growth.iter().take(10).map(|(n, b)| format!("{n} {:.0}", *b as f64 / MB)).collect();
    format!(
        "\n  heap: the network's forward keeps {:.0} MB (largest growths, MB: {}); the whole forward keeps {:.0} MB for backward; peak {:.0} MB",
        net.2 as f64 / MB,
        top.join(", "),
        kept as f64 / MB,
        peak as f64 / MB
    )
}
