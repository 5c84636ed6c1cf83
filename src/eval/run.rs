//! `mbf-pipe eval`: register every pair of a split with one method and write a metrics
//! row per pair. Reads the prepared shards (the pixel point maps), never the raw data.

use super::metrics::{PairMetrics, RotationError};
use crate::error::{Error, Result};
use crate::geom::{pose_3x4_row_major, Pose};
use crate::io::parquet::{read_table, write_table, TableBuilder};
use crate::model::infer::{checkpoint_config, Extractor};
use crate::model::{BnMode, NetConfig};
use crate::pairs::{self, PairRecord};
use crate::prep::frame::MIN_POINTS;
use crate::prep::pyramid::filter_holes;
use crate::prep::reader::ShardStore;
use crate::register::baseline::Baseline;
use crate::register::correspondences::correspondences;
use crate::register::icp::{self, IcpConfig};
use crate::register::ransac::{ransac, RansacConfig};
use crate::register::{depth_mask, matched_points, Registration};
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
    /// Learned methods: weights (None = an untrained, seeded network).
    #[serde(default)]
    pub checkpoint: Option<std::path::PathBuf>,
    /// Learned methods: the network variant (None = the checkpoint's own, else the full model).
    #[serde(default)]
    pub variant: Option<String>,
    /// Learned methods: an explicit network config (a pipeline's `[eval.net]` table), which
    /// takes the place of `variant`.
    #[serde(default)]
    pub net: Option<NetConfig>,
    /// Learned methods: the V2G neighbourhood at test (None = the prepared table's, 32).
    #[serde(default)]
    pub k_v2g: Option<usize>,
    #[serde(default = "default_bn")]
    pub bn: BnMode,
    /// Projected onto SO(3) (default) or the reference's arccos on the matrices as given.
    #[serde(default)]
    pub rotation_error: RotationError,
}

fn default_bn() -> BnMode {
    BnMode::Eval
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions {
            split: "test".into(),
            method: Method::Icp,
            seed: 77,
            limit: None,
            checkpoint: None,
            variant: None,
            net: None,
            k_v2g: None,
            bn: BnMode::Eval,
            rotation_error: RotationError::Projected,
        }
    }
}

/// One pair's result.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalRow {
    pub pair: PairRecord,
    pub method: String,
    pub train_set: String,
    /// The network variant's name ("custom" for an unnamed config; "-" for baselines).
    pub variant: String,
    /// The V2G width asked for at test (None: the prepared table's).
    pub k_v2g: Option<usize>,
    pub pred: Pose,
    pub metrics: PairMetrics,
    pub n_corr: Option<i64>,
    /// The fit at the estimate, measured alike for every method, and the method's loop
    /// count (None for a failed pair).
    pub fit: Option<Fit>,
    /// Why the pair could not be registered (its metrics are then NaN: a failure in every
    /// accuracy); None when it was.
    pub failure: Option<String>,
    pub features_ms: f64,
    pub correspondences_ms: f64,
    pub fitting_ms: f64,
}

/// What a registration method reports of its estimate beside it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Fit {
    pub fitness: f64,
    pub inlier_rmse_m: f64,
    pub iterations: i64,
}

impl From<&Registration> for Fit {
    fn from(r: &Registration) -> Fit {
        Fit { fitness: r.fitness, inlier_rmse_m: r.inlier_rmse, iterations: r.iterations as i64 }
    }
}

/// How a pair is registered: a classical baseline, or the network + ratio-test
/// correspondences + the reference's test RANSAC (100 subsets of 20).
enum Registrar {
    Baseline(Baseline),
    Learned { net: Extractor, train_set: String, variant: String },
}

impl Registrar {
    fn new(opts: &EvalOptions) -> Result<Registrar> {
        if let Some(b) = opts.method.baseline() {
            return Ok(Registrar::Baseline(b));
        }
        let saved = match &opts.checkpoint {
            Some(p) => checkpoint_config(p)?,
            None => None,
        };
        let mut cfg = match (&opts.net, &opts.variant) {
            (Some(net), _) => net.clone(),
            (None, Some(v)) => NetConfig::named(v)?,
            (None, None) => saved.unwrap_or_default(),
        };
        let variant = cfg.name().unwrap_or("custom").to_owned();
        cfg.k_v2g = opts.k_v2g;
        let net = Extractor::load(opts.checkpoint.as_deref(), &cfg, opts.bn, opts.seed)?;
        let train_set = match &opts.checkpoint {
            Some(p) => p.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default(),
            None => "untrained".into(),
        };
        Ok(Registrar::Learned { net, train_set, variant })
    }

    fn train_set(&self) -> &str {
        match self {
            Registrar::Baseline(_) => "-",
            Registrar::Learned { train_set, .. } => train_set,
        }
    }

    fn variant(&self) -> &str {
        match self {
            Registrar::Baseline(_) => "-",
            Registrar::Learned { variant, .. } => variant,
        }
    }
}

pub fn evaluate(work: &Path, opts: &EvalOptions) -> Result<Vec<EvalRow>> {
    if let Some(k) = opts.k_v2g {
        crate::prep::frame::check_k_v2g(k).map_err(Error::Invalid)?;
    }
    let registrar = Registrar::new(opts)?;
    let mut pairs = pairs::read_manifest(work, &opts.split)?;
    if let Some(n) = opts.limit {
        pairs.truncate(n);
    }
    let store = ShardStore::open(work)?;
    let unprepared = |p: &&PairRecord| !store.contains(&p.sequence, p.frame0) || !store.contains(&p.sequence, p.frame1);
    // Frames that prepare rejected (too few points, a file gone bad) are failed pairs;
    // frames never prepared at all mean the split still needs preparing.
    let rejected = if pairs.iter().any(|p| unprepared(&p)) { prepare_rejects(work)? } else { Default::default() };
    let why_rejected = |p: &PairRecord| -> Option<String> {
        [p.frame0, p.frame1].into_iter().find_map(|f| {
            let why = rejected.get(&(p.sequence.clone(), f))?;
            Some(format!("frame {f} was rejected at prepare: {why}"))
        })
    };
    let missing: Vec<&PairRecord> = pairs.iter().filter(unprepared).filter(|p| why_rejected(p).is_none()).collect();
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
    let failed = |p: &PairRecord, why: String| EvalRow {
        pair: p.clone(),
        method: opts.method.name().into(),
        train_set: registrar.train_set().into(),
        variant: registrar.variant().into(),
        k_v2g: opts.k_v2g,
        pred: Pose::from_element(f64::NAN),
        metrics: PairMetrics::failed(),
        n_corr: None,
        fit: None,
        failure: Some(why),
        features_ms: 0.0,
        correspondences_ms: 0.0,
        fitting_ms: 0.0,
    };
    let one = |p: &PairRecord| -> Result<EvalRow> {
        if let Some(why) = why_rejected(p) {
            progress.inc(1);
            return Ok(failed(p, why));
        }
        let f0 = store.get(&p.sequence, p.frame0)?;
        let f1 = store.get(&p.sequence, p.frame1)?;
        // A per-pair stream: results do not depend on scheduling.
        let seed = Rng::derive(opts.seed, p.pair_id).next_u64();
        let (mut features_ms, mut correspondences_ms, mut n_corr) = (0.0, 0.0, None);
        let (pred, fitting_ms, fit);
        match &registrar {
            Registrar::Baseline(b) => {
                let (src, dst) = (filter_holes(&f0.img_pts[0]), filter_holes(&f1.img_pts[0]));
                if src.len().min(dst.len()) < MIN_POINTS {
                    progress.inc(1);
                    let n = (src.len(), dst.len());
                    return Ok(failed(p, format!("too few valid depth points to register: {n:?}")));
                }
                let t = Instant::now();
                let r = b.register(&src, &dst, &p.gt, seed);
                fitting_ms = t.elapsed().as_secs_f64() * 1e3;
                (pred, fit) = (r.rt, Fit::from(&r));
            }
            Registrar::Learned { net, .. } => {
                let t = Instant::now();
                let (d0, d1) = net.features(&f0, &f1)?;
                features_ms = t.elapsed().as_secs_f64() * 1e3;
                if !d0.iter().chain(&d1).all(|x| x.is_finite()) {
                    // Finite weights can still overflow; the nearest-neighbour search has no
                    // answer for NaN, so this is the model's fault, not the pair's.
                    let model =
                        opts.checkpoint.as_ref().map_or("the untrained network".into(), |p| p.display().to_string());
                    return Err(Error::Invalid(format!(
                        "{model}: non-finite descriptors for pair {} {}/{}",
                        p.sequence, p.frame0, p.frame1
                    )));
                }
                let t = Instant::now();
                let (p0, p1) = (&f0.img_pts[0], &f1.img_pts[0]);
                let m = correspondences(
                    &d0,
                    &d1,
                    crate::model::net::FEAT_DIM,
                    &depth_mask(p0),
                    &depth_mask(p1),
                    MATCHES_PER_SIDE,
                );
                correspondences_ms = t.elapsed().as_secs_f64() * 1e3;
                let t = Instant::now();
                let w: Vec<f64> = m.weight.iter().map(|&x| x as f64).collect();
                if m.weight.len() < MIN_POINTS {
                    progress.inc(1);
                    let why = format!("{} correspondences; a rigid fit needs {MIN_POINTS}", m.weight.len());
                    return Ok(EvalRow { n_corr: Some(m.weight.len() as i64), ..failed(p, why) });
                }
                let cfg = RansacConfig { seed, ..RansacConfig::test() };
                pred = ransac(&matched_points(p0, &m.idx0), &matched_points(p1, &m.idx1), &w, &cfg).rt;
                fitting_ms = t.elapsed().as_secs_f64() * 1e3;
                n_corr = Some(m.weight.len() as i64);
                // Fitness and inlier RMSE as the classical methods report them.
                let r = icp::evaluate(&filter_holes(p0), &filter_holes(p1), &pred, &IcpConfig::default());
                fit = Fit::from(&Registration { iterations: cfg.hypotheses, ..r });
            }
        }
        progress.inc(1);
        Ok(EvalRow {
            pair: p.clone(),
            method: opts.method.name().into(),
            train_set: registrar.train_set().into(),
            variant: registrar.variant().into(),
            k_v2g: opts.k_v2g,
            metrics: PairMetrics::new(&f0.img_pts[0], &f1.img_pts[0], &pred, &p.gt, opts.rotation_error),
            pred,
            n_corr,
            fit: Some(fit),
            failure: None,
            features_ms,
            correspondences_ms,
            fitting_ms,
        })
    };
    // The network parallelises inside a pair; the baselines across pairs.
    let rows = match &registrar {
        Registrar::Baseline(_) => pairs.par_iter().map(one).collect::<Result<Vec<_>>>(),
        Registrar::Learned { .. } => pairs.iter().map(one).collect::<Result<Vec<_>>>(),
    };
    progress.finish_and_clear();
    rows
}

/// (sequence, frame id) -> reason of every frame that prepare rejected, from the shards'
/// reject table (which names files) and the frame table (which maps files to frames).
fn prepare_rejects(work: &Path) -> Result<std::collections::HashMap<(String, i64), String>> {
    let path = crate::prep::run::shards_dir(work).join("rejects.parquet");
    let rejects = if path.is_file() { crate::ingest::table::read_rejects(&path)? } else { Vec::new() };
    let by_file: std::collections::HashMap<(&str, i64), &str> =
        rejects.iter().filter_map(|r| Some(((r.path.as_str(), r.frame?), r.reason.as_str()))).collect();
    let mut out = std::collections::HashMap::new();
    if by_file.is_empty() {
        return Ok(out);
    }
    for f in crate::ingest::table::read_frames(&work.join(crate::ingest::FRAMES_FILE))? {
        if let Some(why) = f.files().iter().find_map(|p| by_file.get(&(p.to_str()?, f.frame_id))) {
            out.insert((f.sequence.clone(), f.frame_id), why.to_string());
        }
    }
    Ok(out)
}

/// Top-k matches per direction (the reference's num_correspodances).
const MATCHES_PER_SIDE: usize = 200;

const R_COLS: [&str; 12] = ["r00", "r01", "r02", "t0", "r10", "r11", "r12", "t1", "r20", "r21", "r22", "t2"];

pub fn write_rows(path: &Path, rows: &[EvalRow]) -> Result<()> {
    let mut b = TableBuilder::new()
        .i64("pair_id", rows.iter().map(|r| r.pair.pair_id as i64))
        .str("dataset", rows.iter().map(|r| r.pair.dataset.as_str()))
        .str("scene", rows.iter().map(|r| r.pair.scene.as_str()))
        .i64("frame0", rows.iter().map(|r| r.pair.frame0))
        .i64("frame1", rows.iter().map(|r| r.pair.frame1))
        .str("method", rows.iter().map(|r| r.method.as_str()))
        .str("train_set", rows.iter().map(|r| r.train_set.as_str()))
        .str("variant", rows.iter().map(|r| r.variant.as_str()))
        .opt_i64("k_v2g", rows.iter().map(|r| r.k_v2g.map(|k| k as i64)));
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
        .opt_str("failure", rows.iter().map(|r| r.failure.as_deref()))
        .f64("fitness", rows.iter().map(|r| r.fit.map_or(f64::NAN, |f| f.fitness)))
        .f64("inlier_rmse_m", rows.iter().map(|r| r.fit.map_or(f64::NAN, |f| f.inlier_rmse_m)))
        .opt_i64("iterations", rows.iter().map(|r| r.fit.map(|f| f.iterations)))
        .f64("features_ms", rows.iter().map(|r| r.features_ms))
        .f64("correspondences_ms", rows.iter().map(|r| r.correspondences_ms))
        .f64("fitting_ms", rows.iter().map(|r| r.fitting_ms));
    write_table(path, &b.finish()?, 65536)
}

/// How a report names an eval row: the method, then the network variant unless it is the
/// full model, then a V2G width asked for at test (`pointmbf`, `pointmbf:v2g`,
/// `pointmbf@k4`).
pub fn row_label(method: &str, variant: &str, k_v2g: Option<i64>) -> String {
    let mut s = method.to_owned();
    if !matches!(variant, "-" | "full") {
        s.push_str(&format!(":{variant}"));
    }
    if let Some(k) = k_v2g {
        s.push_str(&format!("@k{k}"));
    }
    s
}

/// (row label, train set) and the metrics of every row of an eval table. Tables written
/// before the variant columns existed label by method alone.
pub fn read_metrics(path: &Path) -> Result<Vec<(String, String, PairMetrics)>> {
    let t = read_table(path)?;
    let (m, ts) = (t.str("method")?, t.str("train_set")?);
    let (variant, k) = (t.str("variant").ok(), t.i64("k_v2g").ok());
    let (r, tr, c, cm) = (t.f64("rot_err_deg")?, t.f64("trans_err_cm")?, t.f64("chamfer")?, t.f64("chamfer_mm")?);
    Ok((0..t.num_rows())
        .map(|i| {
            let metrics = PairMetrics {
                rot_err_deg: r.value(i),
                trans_err_cm: tr.value(i),
                chamfer: c.value(i),
                chamfer_mm: cm.value(i),
            };
            let v = variant.map_or("-", |v| v.value(i));
            let k = k.and_then(|k| (!arrow::array::Array::is_null(k, i)).then(|| k.value(i)));
            (row_label(m.value(i), v, k), ts.value(i).to_owned(), metrics)
        })
        .collect())
}
