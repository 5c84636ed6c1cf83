//! Stages in order: `demo` on freshly synthesised data and `run` from a pipelines/*.toml
//! file call the same library functions as the individual subcommands.

use crate::error::{Error, Result};
use crate::eval::run::{EvalOptions, Method};
use crate::ingest::{DatasetChoice, IngestOptions, IngestSummary};
use crate::pairs::{PairsOptions, PairsSummary, ScanNetSplits};
use crate::prep::run::PrepareOptions;
use crate::synth::{SynthConfig, SynthLayout};
use std::path::{Path, PathBuf};

pub fn describe_ingest(s: &IngestSummary, work: &Path) -> String {
    format!(
        "ingest: {} scenes, {} valid frames, {} rejects{} -> {}",
        s.scenes,
        s.frames,
        s.rejects,
        if s.reused { " (reused: inputs unchanged)" } else { "" },
        work.join(crate::ingest::FRAMES_FILE).display()
    )
}

pub fn describe_pairs(s: &PairsSummary, work: &Path) -> String {
    let counts: Vec<String> = s.counts.iter().map(|(k, v)| format!("{k} {v}")).collect();
    format!(
        "pairs: {} (splits from {}), {} rejects in all -> {}",
        counts.join(", "),
        s.split_source,
        s.rejects,
        work.join("manifests").display()
    )
}

pub fn describe_prepare(s: &crate::prep::run::PrepareSummary, work: &Path) -> String {
    let limits: Vec<String> = s.settings.iter().map(|(k, c)| format!("{k} {:?}", c.limits)).collect();
    format!(
        "prepare: {} frames in {} files written, {} files already done, {} rejects, {:.1} frames/s; index {}; limits {} -> {}",
        s.frames_written,
        s.files_written,
        s.files_skipped,
        s.rejects,
        s.frames_per_second,
        if s.index_complete { "complete" } else { "waits for the other shards (--merge-index)" },
        limits.join(", "),
        crate::prep::run::shards_dir(work).display()
    )
}

pub fn describe_eval(rows: &[crate::eval::run::EvalRow], out: &Path) -> String {
    let metrics: Vec<_> = rows.iter().map(|r| r.metrics).collect();
    let t = crate::eval::summary::Table1Row::from_metrics(&metrics);
    let ms = rows.iter().map(|r| r.features_ms + r.correspondences_ms + r.fitting_ms).sum::<f64>()
        / rows.len().max(1) as f64;
    format!(
        "eval {}: {} pairs, rotation acc@5 {:.1} % (median {:.2} deg), translation acc@5 {:.1} % (median {:.2} cm), chamfer median {:.3}; {:.0} ms/pair -> {}",
        rows.first().map(|r| r.method.as_str()).unwrap_or("-"),
        rows.len(),
        t.rot_acc[0],
        t.rot_median,
        t.trans_acc[0],
        t.trans_median,
        t.chamfer_median,
        ms,
        out.display()
    )
}

/// A scheduled reproduction run (see pipelines/README.md).
#[derive(Clone, Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineConfig {
    /// Dataset root; relative paths are relative to the config file.
    pub data_root: PathBuf,
    pub work: PathBuf,
    #[serde(default)]
    pub dataset: DatasetChoice,
    /// Stages to run in order: synth, ingest, pairs, prepare, train.
    pub stages: Vec<String>,
    #[serde(default)]
    pub synth: Option<SynthSection>,
    #[serde(default)]
    pub pairs: PairsSection,
    #[serde(default)]
    pub prepare: PrepareSection,
    /// The `train` stage's settings; its run directory is `run` (default WORK/../run).
    #[serde(default)]
    pub train: crate::train::TrainConfig,
    pub run: Option<PathBuf>,
    /// Folders linked into `data_root` before the stages run (real sequences beside the
    /// synthetic scenes), so that one work dir holds several sources; each frame keeps its
    /// own intrinsics and depth scale.
    #[serde(default)]
    pub links: Vec<PathBuf>,
}

#[derive(Clone, Debug, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PrepareSection {
    pub splits: Vec<crate::pairs::Split>,
    pub k_v2g: usize,
    pub size: usize,
    pub intrinsics: crate::prep::frame::IntrinsicsSource,
}

impl Default for PrepareSection {
    fn default() -> Self {
        let d = PrepareOptions::default();
        PrepareSection { splits: d.splits, k_v2g: d.k_v2g, size: d.size, intrinsics: d.intrinsics }
    }
}

#[derive(Clone, Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SynthSection {
    pub layout: SynthLayout,
    pub scenes: usize,
    pub frames: usize,
    pub seed: u64,
}

#[derive(Clone, Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PairsSection {
    pub split_file: Option<PathBuf>,
    #[serde(default)]
    pub scannet_splits: ScanNetSplits,
    #[serde(default)]
    pub pair_lists: Vec<PathBuf>,
    #[serde(default = "default_spacing")]
    pub spacing: usize,
    #[serde(default)]
    pub stride: Option<usize>,
}

impl Default for PairsSection {
    fn default() -> Self {
        PairsSection {
            split_file: None,
            scannet_splits: ScanNetSplits::default(),
            pair_lists: Vec::new(),
            spacing: default_spacing(),
            stride: None,
        }
    }
}

fn default_spacing() -> usize {
    crate::pairs::VIEW_SPACING
}

pub fn describe_train(s: &crate::train::TrainSummary) -> String {
    let f = |v: Option<f64>| v.map(|x| format!("{x:.4}")).unwrap_or_else(|| "-".into());
    let from = s.resumed_from.map(|k| format!(" (resumed at step {k})")).unwrap_or_default();
    format!(
        "train: {} steps{from}; validation loss {} -> {} (best {}) -> {}",
        s.steps,
        f(s.first_val),
        f(s.last_val),
        f(s.best_val),
        s.out.display()
    )
}

pub fn load_config(path: &Path) -> Result<PipelineConfig> {
    let text = crate::io::text::read_text(path)?;
    let mut cfg: PipelineConfig = toml::from_str(&text).map_err(|e| Error::format(path, e.to_string()))?;
    let base = path.parent().unwrap_or(Path::new("."));
    let rel = |p: &Path| if p.is_absolute() { p.to_owned() } else { base.join(p) };
    cfg.data_root = rel(&cfg.data_root);
    cfg.work = rel(&cfg.work);
    cfg.run = cfg.run.as_deref().map(rel);
    cfg.pairs.split_file = cfg.pairs.split_file.as_deref().map(rel);
    cfg.pairs.pair_lists = cfg.pairs.pair_lists.iter().map(|p| rel(p)).collect();
    cfg.train.init = cfg.train.init.as_deref().map(rel);
    cfg.links = cfg.links.iter().map(|p| rel(p)).collect();
    Ok(cfg)
}

/// `data_root/<name>` -> each linked folder: made once, kept when it already points there;
/// anything else of that name is an error naming it.
fn link_sources(root: &Path, links: &[PathBuf]) -> Result<()> {
    for src in links {
        let target = src.canonicalize().map_err(|e| Error::io(src, e))?;
        let name = target.file_name().ok_or_else(|| Error::format(src, "a linked folder needs a name"))?;
        std::fs::create_dir_all(root).map_err(|e| Error::io(root, e))?;
        let at = root.join(name);
        match std::fs::read_link(&at) {
            Ok(t) if t == target => continue,
            _ if at.symlink_metadata().is_ok() => {
                return Err(Error::format(&at, format!("exists, and is not a link to {}", target.display())))
            }
            _ => std::os::unix::fs::symlink(&target, &at).map_err(|e| Error::io(&at, e))?,
        }
    }
    Ok(())
}

pub fn run_config(path: &Path) -> Result<()> {
    let cfg = load_config(path)?;
    let ingest = IngestOptions { dataset: cfg.dataset, ..IngestOptions::default() };
    let pairs = PairsOptions {
        ingest: ingest.clone(),
        split_file: cfg.pairs.split_file.clone(),
        scannet_splits: cfg.pairs.scannet_splits,
        pair_lists: cfg.pairs.pair_lists.clone(),
        spacing: cfg.pairs.spacing,
        stride: cfg.pairs.stride,
    };
    link_sources(&cfg.data_root, &cfg.links)?;
    for stage in &cfg.stages {
        match stage.as_str() {
            "synth" => {
                let s =
                    cfg.synth.as_ref().ok_or_else(|| Error::format(path, "stage `synth` needs a [synth] section"))?;
                let sc = SynthConfig {
                    layout: s.layout,
                    scenes: s.scenes,
                    frames: s.frames,
                    seed: s.seed,
                    ..SynthConfig::default()
                };
                let out = crate::synth::synthesize(&sc, &cfg.data_root)?;
                println!("synth: {} scenes, {} frames -> {}", out.scenes.len(), out.frames_written, out.out.display());
            }
            "ingest" => {
                println!("{}", describe_ingest(&crate::ingest::run(&cfg.data_root, &cfg.work, &ingest)?, &cfg.work))
            }
            "pairs" => {
                println!("{}", describe_pairs(&crate::pairs::run(&cfg.data_root, &cfg.work, &pairs)?, &cfg.work))
            }
            "prepare" => {
                let p = &cfg.prepare;
                let opts = PrepareOptions {
                    pairs: pairs.clone(),
                    splits: p.splits.clone(),
                    k_v2g: p.k_v2g,
                    size: p.size,
                    intrinsics: p.intrinsics,
                    ..PrepareOptions::default()
                };
                println!("{}", describe_prepare(&crate::prep::run::run(&cfg.data_root, &cfg.work, &opts)?, &cfg.work));
            }
            "train" => {
                let run = cfg.run.clone().unwrap_or_else(|| cfg.work.with_file_name("run"));
                // Scheduled runs pick up where an interrupted one stopped.
                println!("{}", describe_train(&crate::train::train(&cfg.work, &run, &cfg.train, true)?));
            }
            other => return Err(Error::format(path, format!("stage `{other}` is unknown or not built yet"))),
        }
    }
    Ok(())
}

/// Training steps in the demo (each a batch of 2 pairs at 128x128).
const DEMO_STEPS: u64 = 2;

/// Every stage on freshly synthesised data, printing what each produced: synth, ingest,
/// pairs, prepare, a short training run, eval of the classical methods and the network, report.
pub fn demo(out: &Path, seed: u64) -> Result<()> {
    let data = out.join("data");
    let work = out.join("work");
    let sc = SynthConfig { seed, ..SynthConfig::default() };
    let s = crate::synth::synthesize(&sc, &data)?;
    println!("synth: {} scenes x {} frames ({:?} layout) -> {}", s.scenes.len(), sc.frames, sc.layout, data.display());
    let i = crate::ingest::run(&data, &work, &IngestOptions::default())?;
    println!("{}", describe_ingest(&i, &work));
    let p = crate::pairs::run(&data, &work, &PairsOptions::default())?;
    println!("{}", describe_pairs(&p, &work));
    let s = crate::prep::run::run(&data, &work, &PrepareOptions::default())?;
    println!("{}", describe_prepare(&s, &work));
    // A short training run: enough to exercise the whole loop, far from a trained model.
    let run = out.join("run");
    let tc =
        crate::train::TrainConfig { batch: 2, max_steps: Some(DEMO_STEPS), val_pairs: Some(2), ..Default::default() };
    println!("{}", describe_train(&crate::train::train(&work, &run, &tc, true)?));
    let mut evals = Vec::new();
    let learned = EvalOptions {
        method: Method::Pointmbf,
        checkpoint: Some(run.join("last.safetensors")),
        ..EvalOptions::default()
    };
    for method in [Method::Identity, Method::Icp, Method::IcpPlane, Method::Fpfh, Method::Gt, Method::Pointmbf] {
        let opts =
            if method == Method::Pointmbf { learned.clone() } else { EvalOptions { method, ..EvalOptions::default() } };
        let rows = crate::eval::run::evaluate(&work, &opts)?;
        let path = out.join(format!("eval-{}.parquet", method.name()));
        crate::eval::run::write_rows(&path, &rows)?;
        println!("{}", describe_eval(&rows, &path));
        evals.push(path);
    }
    let table = crate::report::table1(&evals, crate::report::Format::Md)?;
    let table_path = out.join("table1.md");
    crate::io::write_bytes_atomic(&table_path, table.as_bytes())?;
    let cdf_path = out.join("cdf.png");
    crate::report::cdf::cdf_from_evals(&evals, &cdf_path)?;
    println!("report: Table 1 -> {}, error CDFs -> {}\n", table_path.display(), cdf_path.display());
    print!("{table}");
    println!(
        "\ndemo: the pointmbf row is a {DEMO_STEPS}-step model; train for real with `mbf-pipe train --work {} --out RUN`",
        work.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_pipeline_configs_parse_and_resolve_paths() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines");
        let mut n = 0;
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "toml") {
                let cfg = load_config(&p).unwrap_or_else(|e| panic!("{e}"));
                assert!(!cfg.stages.is_empty() && cfg.work.is_absolute() || cfg.work.starts_with(&dir), "{p:?}");
                n += 1;
            }
        }
        assert!(n >= 3);
        let bad = std::env::temp_dir().join(format!("mbf-bad-{}.toml", std::process::id()));
        std::fs::write(&bad, "data_root = 'x'\nwork = 'y'\nstages = []\nbogus = 1\n").unwrap();
        let e = load_config(&bad).unwrap_err().to_string();
        std::fs::remove_file(&bad).unwrap();
        assert!(e.contains("bogus") && e.contains("mbf-bad"), "{e}");
    }
}
