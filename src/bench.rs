//! `mbf-pipe bench`: throughput on synthetic frames (record results in docs/BENCHMARKS.md).

use crate::error::Result;
use crate::ingest::{self, load};
use crate::synth::{SynthConfig, SynthLayout};
use rayon::prelude::*;
use std::time::Instant;

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum Which {
    /// Decode + validate + depth completion of 640x480 frames, all cores.
    Ingest,
}

pub fn run(which: Which, frames: usize) -> Result<String> {
    match which {
        Which::Ingest => bench_ingest(frames),
    }
}

fn bench_ingest(frames: usize) -> Result<String> {
    let dir = std::env::temp_dir().join(format!("mbf-bench-{}", std::process::id()));
    let cfg = SynthConfig { layout: SynthLayout::ThreeDMatch, scenes: 1, frames, seed: 1, ..SynthConfig::default() };
    crate::synth::synthesize(&cfg, &dir)?;
    let scenes = ingest::layout::discover(&dir, ingest::DatasetChoice::Auto)?;
    let t = Instant::now();
    let (recs, rejects) = load::validate_all(&scenes);
    let validate_s = t.elapsed().as_secs_f64();
    let comp = crate::depth::CompletionConfig::default();
    let t = Instant::now();
    recs.par_iter().try_for_each(|r| {
        let f = load::load_frame(r)?;
        std::hint::black_box(crate::depth::complete_depth(&f.depth, &comp));
        Ok::<_, crate::error::Error>(())
    })?;
    let full_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let one = load::load_frame(&recs[0])?;
    let n1 = 20;
    for _ in 0..n1 {
        std::hint::black_box(crate::depth::complete_depth(&one.depth, &comp));
    }
    let comp_ms = t.elapsed().as_secs_f64() * 1e3 / n1 as f64;
    std::fs::remove_dir_all(&dir).ok();
    let n = recs.len() as f64;
    Ok(format!(
        "bench ingest: {} frames 640x480 ({} rejects), {} threads\n  validate (decode colour+depth, parse pose): {:.1} frames/s\n  load + depth completion:                   {:.1} frames/s\n  depth completion alone, one thread:        {:.2} ms/frame",
        recs.len(),
        rejects.len(),
        rayon::current_num_threads(),
        n / validate_s,
        n / full_s,
        comp_ms
    ))
}
