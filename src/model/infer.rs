//! Feature extraction for registration: a loaded network turning a pair of prepared views
//! into per-pixel descriptors. Each pair is its own batch, so the whole-batch instance norm
//! never mixes pairs and a pair's result does not depend on what else is evaluated.

use super::batch::NetBatch;
use super::net::{PointMbf, FEAT_DIM};
use super::params::Params;
use super::{BnMode, Ctx, NetConfig};
use crate::error::{Error, Result};
use crate::prep::frame::PreparedFrame;
use candle_core::DType;
use std::path::Path;

/// Metadata key of our checkpoints holding the network config (JSON).
pub const CONFIG_KEY: &str = "mbf_pipe.net_config";

pub struct Extractor {
    net: PointMbf,
    bn: BnMode,
}

/// The network config a checkpoint was trained with, when it says (ours do; converted
/// reference checkpoints are the full model).
pub fn checkpoint_config(path: &Path) -> Result<Option<NetConfig>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| Error::format(path, format!("not a safetensors file: {e}")))?;
    match meta.metadata().as_ref().and_then(|m| m.get(CONFIG_KEY)) {
        Some(js) => serde_json::from_str(js).map(Some).map_err(|e| Error::format(path, format!("bad net config: {e}"))),
        None => Ok(None),
    }
}

impl Extractor {
    /// A network from a checkpoint, or (none given) a seeded untrained one.
    pub fn load(checkpoint: Option<&Path>, cfg: &NetConfig, bn: BnMode, seed: u64) -> Result<Self> {
        let params = match checkpoint {
            Some(p) => Params::from_file(p)?,
            None => Params::seeded(seed),
        };
        let what = checkpoint.map(|p| p.display().to_string()).unwrap_or_else(|| "seeded init".into());
        let net = PointMbf::new(cfg, &params.frozen_builder(DType::F32))
            .map_err(|e| Error::Invalid(format!("{what}: cannot build the network: {e}")))?;
        Ok(Extractor { net, bn })
    }

    /// Descriptors of both views, row-major [H W, 32] each.
    pub fn features(&self, f0: &PreparedFrame, f1: &PreparedFrame) -> Result<(Vec<f32>, Vec<f32>)> {
        let batch = NetBatch::from_frames(&[f0, f1])?;
        let fail = |e: candle_core::Error| {
            Error::Invalid(format!("network on {} frames {}/{}: {e}", f0.sequence, f0.frame_id, f1.frame_id))
        };
        let f = self.net.forward(&batch, &Ctx::inference(self.bn)).map_err(fail)?;
        let view = |v: usize| -> Result<Vec<f32>> { f.get(v).and_then(|t| t.flatten_all()?.to_vec1()).map_err(fail) };
        let (a, b) = (view(0)?, view(1)?);
        debug_assert_eq!(a.len(), batch.size * batch.size * FEAT_DIM);
        Ok((a, b))
    }
}

/// Multiply-adds x 2 of the visual branch's 2-D convolutions for one view at `size`, with
/// or without the fusion modules' 1x1 convolutions.
pub fn conv_flops(size: usize, with_fusion: bool) -> f64 {
    let px = |l: u32| ((size >> l) * (size >> l)) as f64;
    let conv = |co: usize, ci: usize, k: usize, l: u32| 2.0 * (co * ci * k * k) as f64 * px(l);
    let layer = |ci: usize, co: usize, l: u32| {
        let down = if ci != co { conv(co, ci, 1, l) } else { 0.0 };
        conv(co, ci, 3, l) + 3.0 * conv(co, co, 3, l) + down
    };
    let fusion = conv(64, 128, 1, 0) + conv(128, 256, 1, 1) + conv(256, 512, 1, 2) + conv(128, 256, 1, 1);
    conv(64, 3, 3, 0)
        + layer(64, 64, 0)
        + layer(64, 128, 1)
        + layer(128, 256, 2)
        + conv(128, 384, 3, 1)
        + conv(64, 192, 3, 0)
        + conv(32, 64, 1, 0)
        + if with_fusion { fusion } else { 0.0 }
}

/// `bench features`: descriptor extraction for one synthetic pair of 128x128 views (eval
/// mode), the full model and each branch alone; medians of `runs`.
pub fn bench_features(runs: usize) -> Result<String> {
    use crate::prep::frame::PrepConfig;
    use crate::synth::{prepared_frames, SynthConfig, SynthLayout};
    use std::fmt::Write;
    let cfg = SynthConfig { layout: SynthLayout::ThreeDMatch, frames: 21, ..SynthConfig::default() };
    let frames = prepared_frames(&cfg, 0, &[0, 20], &PrepConfig::for_dataset(crate::ingest::Dataset::ThreeDMatch));
    let n: Vec<usize> = frames[0].pts.iter().map(|p| p.len()).collect();
    let mut out = format!(
        "bench features: one pair, 128x128, level sizes {n:?} per view, {} threads, median of {runs}\n",
        rayon::current_num_threads()
    );
    let mut rates = Vec::new();
    for variant in ["full", "visual", "geometric"] {
        let cfg = NetConfig::variant(variant).expect("known variant");
        let net = Extractor::load(None, &cfg, BnMode::Eval, 1)?;
        net.features(&frames[0], &frames[1])?;
        // Each run beside the host's sgemm rate, the mean of one just before and one just
        // after it (the host drifts).
        let (t, rate): (Vec<f64>, Vec<f64>) = (0..runs.max(1))
            .map(|_| {
                let rate = crate::bench::sgemm_rate();
                let s = std::time::Instant::now();
                net.features(&frames[0], &frames[1])?;
                Ok((s.elapsed().as_secs_f64(), 0.5 * (rate + crate::bench::sgemm_rate())))
            })
            .collect::<Result<Vec<_>>>()?
            .into_iter()
            .unzip();
        let scaled: Vec<f64> = t.iter().zip(&rate).map(|(&t, &r)| crate::bench::scaled_to_target(t, r)).collect();
        // In order too: on a shared VM the runs can drift (allocator and page warm-up, noise).
        let order: Vec<String> = t.iter().map(|s| format!("{:.0}", s * 1e3)).collect();
        let med = crate::bench::median(&t);
        write!(
            out,
            "  {variant:<10} {:8.1} ms (scaled to the target machine: {:6.1} ms)",
            med * 1e3,
            crate::bench::median(&scaled) * 1e3
        )
        .unwrap();
        if variant == "visual" {
            let (flops, cores) = (2.0 * conv_flops(128, false), rayon::current_num_threads() as f64);
            let conv = flops / med / 1e9;
            let of_sgemm = 100.0 * conv / (cores * crate::bench::median(&rate));
            write!(
                out,
                "   ({:.1} GFLOP of convolutions: {conv:.1} GFLOP/s, {of_sgemm:.0} % of {cores} x the sgemm rate per core)",
                flops / 1e9
            )
            .unwrap();
        }
        writeln!(out, "   runs (ms, in order): {}", order.join(" ")).unwrap();
        rates.extend(rate);
    }
    let (lo, hi) = rates.iter().fold((f64::INFINITY, 0f64), |(lo, hi), &r| (lo.min(r), hi.max(r)));
    let target = crate::bench::TARGET_SGEMM_PER_CORE;
    writeln!(
        out,
        "  sgemm per core beside the runs (2048³, one thread): {lo:.0}-{hi:.0} GFLOP/s; target machine {target:.0}; scaled = time x rate / {target:.0}"
    )
    .unwrap();
    // Where the full model's time goes: from one named intermediate to the next.
    let net = PointMbf::new(&NetConfig::default(), &Params::seeded(1).frozen_builder(DType::F32))
        .map_err(|e| Error::Invalid(e.to_string()))?;
    let batch = NetBatch::from_frames(&[&frames[0], &frames[1]])?;
    // The second of two passes, so that first-touch costs do not count.
    let mut stages = Vec::new();
    for _ in 0..2 {
        let ctx = Ctx::inference(BnMode::Eval).profiled();
        net.forward(&batch, &ctx).map_err(|e| Error::Invalid(e.to_string()))?;
        stages = ctx.stages();
    }
    stages.sort_by(|a, b| b.1.total_cmp(&a.1));
    out.push_str("  full model, slowest steps (ms until each named intermediate):");
    for (name, ms, _) in stages.iter().take(12) {
        write!(out, " {name} {ms:.0};").unwrap();
    }
    out.push('\n');
    Ok(out)
}
