//! Stages in order: `demo` on freshly synthesised data and `run` from a pipelines/*.toml
//! file call the same library functions as the individual subcommands.

pub mod gate;
pub mod run;

use crate::error::{Error, Result};
use crate::eval::run::Method;
use crate::ingest::{DatasetChoice, IngestSummary};
use crate::pairs::{PairsSummary, ScanNetSplits};
use crate::prep::run::PrepareOptions;
use crate::synth::SynthLayout;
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
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineConfig {
    /// Dataset root; relative paths are relative to the config file. Absent: the
    /// `MBF_DATA_ROOT` environment variable (or `--set data_root=...`).
    #[serde(default)]
    pub data_root: Option<PathBuf>,
    pub work: PathBuf,
    #[serde(default)]
    pub dataset: DatasetChoice,
    /// Stages to run in order: synth, ingest, pairs, prepare, train, eval, report.
    pub stages: Vec<String>,
    #[serde(default)]
    pub synth: Option<SynthSection>,
    #[serde(default)]
    pub pairs: PairsSection,
    #[serde(default)]
    pub prepare: PrepareSection,
    /// The `train` stage's settings.
    #[serde(default)]
    pub train: crate::train::TrainConfig,
    /// The run folder: the trained model, eval tables, report tables, provenance and the
    /// gate's history (default WORK/../run).
    pub run: Option<PathBuf>,
    /// Folders linked into `data_root` before the stages run (real sequences beside the
    /// synthetic scenes), so that one work dir holds several sources; each frame keeps its
    /// own intrinsics and depth scale.
    #[serde(default)]
    pub links: Vec<PathBuf>,
    /// Several models trained with the one `[train]` schedule (the variants of an ablation
    /// table), each into RUN/models/<name>/; without entries `train` trains one into RUN.
    #[serde(default)]
    pub model: Vec<ModelSection>,
    /// The `eval` stage: one eval table per entry.
    #[serde(default)]
    pub eval: Vec<EvalSection>,
    #[serde(default)]
    pub report: ReportSection,
    #[serde(default)]
    pub gate: gate::GateSection,
}

/// One model of the `train` stage: a named variant or an explicit `[model.net]` config.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSection {
    pub name: String,
    #[serde(default)]
    pub variant: Option<String>,
    #[serde(default)]
    pub net: Option<crate::model::NetConfig>,
}

/// One evaluation of the `eval` stage, written to RUN/evals/<name>.parquet.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalSection {
    pub name: String,
    pub method: Method,
    #[serde(default = "default_split")]
    pub split: String,
    /// Learned methods: `best` or `last` of this pipeline's model (`NAME/best` of a
    /// `[[model]]` entry), or a weights file (relative to the config file). Absent: an
    /// untrained, seeded network.
    #[serde(default)]
    pub checkpoint: Option<String>,
    /// The work folder whose manifests and shards are evaluated (default: `work`), e.g. a
    /// ScanNet work folder for models trained on 3DMatch.
    #[serde(default)]
    pub work: Option<PathBuf>,
    /// A named variant (`mbf-pipe eval --variant`), or an explicit `[eval.net]` config.
    #[serde(default)]
    pub variant: Option<String>,
    #[serde(default)]
    pub net: Option<crate::model::NetConfig>,
    #[serde(default)]
    pub k_v2g: Option<usize>,
    #[serde(default)]
    pub limit: Option<usize>,
}

fn default_split() -> String {
    "test".into()
}

/// The `report` stage: the paper's tables beside the eval tables' rows, into RUN/tables/.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReportSection {
    pub tables: Vec<u8>,
    pub formats: Vec<crate::report::Format>,
    /// Also RUN/tables/cdf.png.
    pub cdf: bool,
}

impl Default for ReportSection {
    fn default() -> Self {
        use crate::report::Format;
        ReportSection { tables: vec![1], formats: vec![Format::Md, Format::Csv, Format::Tex], cdf: true }
    }
}

#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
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

#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SynthSection {
    pub layout: SynthLayout,
    pub scenes: usize,
    pub frames: usize,
    pub seed: u64,
    /// Depth image size [width, height] (default 640 x 480).
    #[serde(default)]
    pub size: Option<[u32; 2]>,
}

#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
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
    let ranks = match s.ranks {
        1 => String::new(),
        r => format!(" on {r} ranks ({} bytes all-gathered from each rank per step)", s.sent_per_step),
    };
    format!(
        "train: {} steps{from}{ranks}; validation loss {} -> {} (best {}) -> {}",
        s.steps,
        f(s.first_val),
        f(s.last_val),
        f(s.best_val),
        s.out.display()
    )
}

pub fn load_config(path: &Path) -> Result<PipelineConfig> {
    load_config_with(path, &[])
}

/// The config file with `key=value` overrides (`--set`; dotted keys reach into tables, and
/// a value that is not TOML is taken as a string), paths resolved against the file's folder.
pub fn load_config_with(path: &Path, sets: &[String]) -> Result<PipelineConfig> {
    let text = crate::io::text::read_text(path)?;
    let mut doc: toml::Table = toml::from_str(&text).map_err(|e| Error::format(path, e.to_string()))?;
    for s in sets {
        set_key(&mut doc, s).map_err(|e| Error::Invalid(format!("--set {s}: {e}")))?;
    }
    let mut cfg: PipelineConfig = doc.try_into().map_err(|e: toml::de::Error| Error::format(path, e.to_string()))?;
    let base = path.parent().unwrap_or(Path::new("."));
    let rel = |p: &Path| if p.is_absolute() { p.to_owned() } else { base.join(p) };
    cfg.data_root = cfg.data_root.as_deref().map(rel).or_else(|| std::env::var_os("MBF_DATA_ROOT").map(PathBuf::from));
    cfg.work = rel(&cfg.work);
    cfg.run = Some(cfg.run.as_deref().map(rel).unwrap_or_else(|| cfg.work.with_file_name("run")));
    cfg.pairs.split_file = cfg.pairs.split_file.as_deref().map(rel);
    cfg.pairs.pair_lists = cfg.pairs.pair_lists.iter().map(|p| rel(p)).collect();
    cfg.train.init = cfg.train.init.as_deref().map(rel);
    cfg.links = cfg.links.iter().map(|p| rel(p)).collect();
    let names: Vec<String> = cfg.model.iter().map(|m| m.name.clone()).collect();
    for e in &mut cfg.eval {
        e.work = e.work.as_deref().map(rel);
        if let Some(c) = e.checkpoint.as_mut().filter(|c| model_checkpoint(c, &names).is_none()) {
            *c = rel(Path::new(c)).display().to_string();
        }
    }
    Ok(cfg)
}

fn set_key(doc: &mut toml::Table, kv: &str) -> std::result::Result<(), String> {
    let (key, value) = kv.split_once('=').ok_or("expected key=value")?;
    let value: toml::Value = toml::from_str::<toml::Table>(&format!("v = {value}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(value.to_owned()));
    let mut parts: Vec<&str> = key.trim().split('.').collect();
    let last = parts.pop().filter(|k| !k.is_empty()).ok_or("empty key")?;
    let mut table = doc;
    for p in parts {
        let next = table.entry(p).or_insert_with(|| toml::Value::Table(toml::Table::new()));
        table = next.as_table_mut().ok_or_else(|| format!("`{p}` is not a table"))?;
    }
    table.insert(last.to_owned(), value);
    Ok(())
}

/// `best`, `last`, `NAME/best` or `NAME/last` for a `[[model]]` NAME: (model, file stem).
pub fn model_checkpoint<'a>(c: &'a str, models: &[String]) -> Option<(Option<&'a str>, &'a str)> {
    let (model, which) = match c.split_once('/') {
        Some((m, w)) if models.iter().any(|n| n == m) => (Some(m), w),
        _ => (None, c),
    };
    matches!(which, "best" | "last").then_some((model, which))
}

impl PipelineConfig {
    pub fn data_root(&self) -> Result<&Path> {
        self.data_root.as_deref().ok_or_else(|| {
            Error::Invalid("no data_root: set it in the file, by --set data_root=PATH or MBF_DATA_ROOT".into())
        })
    }

    pub fn run_dir(&self) -> &Path {
        self.run.as_deref().expect("resolved by load_config")
    }

    /// The eval stage's table for the `[[eval]]` entry `name`.
    pub fn eval_path(&self, name: &str) -> PathBuf {
        self.run_dir().join("evals").join(format!("{name}.parquet"))
    }

    /// Where a model trains: RUN for the single one, RUN/models/NAME for a `[[model]]` entry.
    pub fn model_dir(&self, model: Option<&str>) -> PathBuf {
        match model {
            Some(m) => self.run_dir().join("models").join(m),
            None => self.run_dir().to_owned(),
        }
    }

    /// The `[train]` schedule for a `[[model]]` entry's network (or the single model's).
    pub fn train_config(&self, model: Option<&str>) -> crate::train::TrainConfig {
        let mut t = self.train.clone();
        if let Some(m) = self.model.iter().find(|m| Some(m.name.as_str()) == model) {
            t.variant = m.variant.clone().unwrap_or(t.variant);
            t.net = m.net.clone().or(t.net);
        }
        t
    }
}

/// `data_root/<name>` -> each linked folder: made once, kept when it already points there;
/// anything else of that name is an error naming it.
pub(crate) fn link_sources(root: &Path, links: &[PathBuf]) -> Result<()> {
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

/// The demo's pipeline, embedded so that the binary runs it anywhere.
const DEMO: &str = include_str!("../../pipelines/demo.toml");

/// `mbf-pipe demo`: pipelines/demo.toml in `out` (synth, ingest, pairs, prepare, a short
/// training run, eval of the classical methods and the network, report), then Table 1.
pub fn demo(out: &Path, seed: u64) -> Result<()> {
    let file = out.join("demo.toml");
    crate::io::write_bytes_atomic(&file, DEMO.as_bytes())?;
    let sets =
        vec!["data_root=\"data\"".into(), "work=\"work\"".into(), "run=\"run\"".into(), format!("synth.seed={seed}")];
    let opts = run::RunOptions { sets, ..Default::default() };
    let s = run::run(&file, &opts)?;
    if let Some(g) = s.gate {
        println!("{g}");
    }
    let table = out.join("run/tables/table1.md");
    print!("\n{}", crate::io::text::read_text(&table)?);
    println!(
        "\ndemo: the pointmbf row is a 2-step model; train for real with `mbf-pipe train --work {} --out RUN`",
        out.join("work").display()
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
                // Every variant a file names builds.
                for v in cfg
                    .model
                    .iter()
                    .filter_map(|m| m.variant.as_ref())
                    .chain(cfg.eval.iter().filter_map(|e| e.variant.as_ref()))
                {
                    crate::model::NetConfig::named(v).unwrap_or_else(|e| panic!("{p:?}: {e}"));
                }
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
