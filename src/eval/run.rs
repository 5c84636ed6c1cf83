//! `mbf-pipe eval`: register every pair of a split with one method and write a metrics
//! row per pair. Reads the prepared shards (the pixel point maps), never the raw data.

use super::baselines::Baseline;
use super::metrics::PairMetrics;
use crate::error::{Error, Result};
use crate::geom::{pose_3x4_row_major, Pose};
use crate::io::parquet::{read_table, write_table, TableBuilder};
use crate::pairs::{self, PairRecord};
use crate::prep::pyramid::filter_holes;
use crate::prep::reader::ShardStore;
use crate::rng::Rng;
use rayon::prelude::*;
use std::path::Path;
use std::time::Instant;

/// The methods `eval` knows; learned ones arrive with the network.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    Identity,
    Gt,
    Icp,
    IcpPlane,
    Fpfh,
    Pointmbf,
}

impl Method {
    pub fn name(&self) -> &'static str {
        match self {
            Method::Identity => "identity",
            Method::Gt => "gt",
            Method::Icp => "icp",
            Method::IcpPlane => "icp-plane",
            Method::Fpfh => "fpfh",
            Method::Pointmbf => "pointmbf",
        }
    }
    fn baseline(&self) -> Option<Baseline> {
        match self {
            Method::Identity => Some(Baseline::Identity),
            Method::Gt => Some(Baseline::Gt),
            Method::Icp => Some(Baseline::Icp),
            Method::IcpPlane => Some(Baseline::IcpPlane),
            Method::Fpfh => Some(Baseline::Fpfh),
            Method::Pointmbf => None,
        }
    }
}

#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct EvalOptions {
    pub split: String,
    pub method: Method,
    /// The reference's test seed.
    pub seed: u64,
    /// Evaluate only the first N pairs (None = all).
    pub limit: Option<usize>,
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions { split: "test".into(), method: Method::Icp, seed: 77, limit: None }
    }
}

/// One pair's result.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalRow {
    pub pair: PairRecord,
    pub method: String,
    pub train_set: String,
    pub pred: Pose,
    pub metrics: PairMetrics,
    pub n_corr: Option<i64>,
    pub features_ms: f64,
    pub correspondences_ms: f64,
    pub fitting_ms: f64,
}

pub fn evaluate(work: &Path, opts: &EvalOptions) -> Result<Vec<EvalRow>> {
    let Some(baseline) = opts.method.baseline() else {
        return Err(Error::Invalid(format!("method `{}` is not built yet in this version", opts.method.name())));
    };
    let mut pairs = pairs::read_manifest(work, &opts.split)?;
    if let Some(n) = opts.limit {
        pairs.truncate(n);
    }
    let store = ShardStore::open(work)?;
    let missing: Vec<&PairRecord> = pairs
        .iter()
        .filter(|p| !store.contains(&p.sequence, p.frame0) || !store.contains(&p.sequence, p.frame1))
        .collect();
    if let Some(p) = missing.first() {
        return Err(Error::Invalid(format!(
            "{} of {} `{}` pairs have unprepared frames (first: {} {}/{}); run `mbf-pipe prepare --splits {}`",
            missing.len(),
            pairs.len(),
            opts.split,
            p.scene,
            p.frame0,
            p.frame1,
            opts.split
        )));
    }
    let progress = crate::progress::bar(pairs.len() as u64, "eval");
    let rows = pairs
        .par_iter()
        .map(|p| {
            let f0 = store.get(&p.sequence, p.frame0)?;
            let f1 = store.get(&p.sequence, p.frame1)?;
            let (src, dst) = (filter_holes(&f0.img_pts[0]), filter_holes(&f1.img_pts[0]));
            // A per-pair stream: results do not depend on scheduling.
            let seed = Rng::derive(opts.seed, p.pair_id).next_u64();
            let t = Instant::now();
            let pred = baseline.register(&src, &dst, &p.gt, seed);
            let fitting_ms = t.elapsed().as_secs_f64() * 1e3;
            let metrics = PairMetrics::new(&f0.img_pts[0], &f1.img_pts[0], &pred, &p.gt);
            progress.inc(1);
            Ok(EvalRow {
                pair: p.clone(),
                method: opts.method.name().into(),
                train_set: "-".into(),
                pred,
                metrics,
                n_corr: None,
                features_ms: 0.0,
                correspondences_ms: 0.0,
                fitting_ms,
            })
        })
        .collect::<Result<Vec<_>>>();
    progress.finish_and_clear();
    rows
}

const R_COLS: [&str; 12] = ["r00", "r01", "r02", "t0", "r10", "r11", "r12", "t1", "r20", "r21", "r22", "t2"];

pub fn write_rows(path: &Path, rows: &[EvalRow]) -> Result<()> {
    let mut b = TableBuilder::new()
        .i64("pair_id", rows.iter().map(|r| r.pair.pair_id as i64))
        .str("dataset", rows.iter().map(|r| r.pair.dataset.as_str()))
        .str("scene", rows.iter().map(|r| r.pair.scene.as_str()))
        .i64("frame0", rows.iter().map(|r| r.pair.frame0))
        .i64("frame1", rows.iter().map(|r| r.pair.frame1))
        .str("method", rows.iter().map(|r| r.method.as_str()))
        .str("train_set", rows.iter().map(|r| r.train_set.as_str()));
    let preds: Vec<[f64; 12]> = rows.iter().map(|r| pose_3x4_row_major(&r.pred)).collect();
    for (j, name) in R_COLS.iter().enumerate() {
        b = b.f64(name, preds.iter().map(|p| p[j]));
    }
    let b = b
        .f64("rot_err_deg", rows.iter().map(|r| r.metrics.rot_err_deg))
        .f64("trans_err_cm", rows.iter().map(|r| r.metrics.trans_err_cm))
        .f64("chamfer", rows.iter().map(|r| r.metrics.chamfer))
        .f64("chamfer_mm", rows.iter().map(|r| r.metrics.chamfer_mm))
        .opt_i64("n_corr", rows.iter().map(|r| r.n_corr))
        .f64("features_ms", rows.iter().map(|r| r.features_ms))
        .f64("correspondences_ms", rows.iter().map(|r| r.correspondences_ms))
        .f64("fitting_ms", rows.iter().map(|r| r.fitting_ms));
    write_table(path, &b.finish()?, 65536)
}

/// (method, train set) and the metrics of every row of an eval table.
pub fn read_metrics(path: &Path) -> Result<Vec<(String, String, PairMetrics)>> {
    let t = read_table(path)?;
    let (m, ts) = (t.str("method")?, t.str("train_set")?);
    let (r, tr, c, cm) = (t.f64("rot_err_deg")?, t.f64("trans_err_cm")?, t.f64("chamfer")?, t.f64("chamfer_mm")?);
    Ok((0..t.num_rows())
        .map(|i| {
            let metrics = PairMetrics {
                rot_err_deg: r.value(i),
                trans_err_cm: tr.value(i),
                chamfer: c.value(i),
                chamfer_mm: cm.value(i),
            };
            (m.value(i).to_owned(), ts.value(i).to_owned(), metrics)
        })
        .collect())
}
