//! The `mbf-pipe` command line: parses flags into configs and calls one library
//! function per subcommand.

use clap::{Parser, Subcommand};
use mbf_pipe::eval::metrics::RotationError;
use mbf_pipe::eval::run::{EvalOptions, Method};
use mbf_pipe::geom::Intrinsics;
use mbf_pipe::ingest::{tum::TumIntrinsics, DatasetChoice, IngestOptions};
use mbf_pipe::model::BnMode;
use mbf_pipe::pairs::{PairsOptions, ScanNetSplits, Split};
use mbf_pipe::prep::{self, frame::IntrinsicsSource, run::PrepareOptions};
use mbf_pipe::report::Format;
use mbf_pipe::synth::{SynthConfig, SynthLayout};
use std::path::PathBuf;

#[global_allocator]
static ALLOC: mbf_pipe::alloc::Counting = mbf_pipe::alloc::Counting;

#[derive(Parser)]
#[command(
    name = "mbf-pipe",
    version,
    about = "PointMBF reproduction: RGB-D data -> shards -> model -> registration tables"
)]
struct Cli {
    /// Worker threads (default: all cores).
    #[arg(long, global = true, value_parser = positive)]
    jobs: Option<usize>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(clap::Args, Clone)]
struct DataArgs {
    /// Dataset root (3DMatch RGB-D, ScanNet export or raw .sens scenes, TUM RGB-D sequences).
    data_root: PathBuf,
    /// Work directory for tables, shards and manifests.
    #[arg(long, default_value = "work")]
    out: PathBuf,
    #[command(flatten)]
    ingest: IngestArgs,
}

#[derive(clap::Args, Clone)]
struct IngestArgs {
    /// Which layout to accept.
    #[arg(long, value_enum, default_value_t = DatasetChoice::Auto)]
    dataset: DatasetChoice,
    /// TUM sequences without a camera.txt: the registered depth's K (525, 319.5, 239.5) or the
    /// calibration page's colour K of the freiburg camera the folder names.
    #[arg(long, value_enum, default_value_t = TumIntrinsics::Registered)]
    tum_intrinsics: TumIntrinsics,
    /// `fx,fy,cx,cy` for every TUM sequence (overrides camera.txt and --tum-intrinsics).
    #[arg(long, value_parser = parse_camera)]
    camera: Option<Intrinsics>,
}

impl IngestArgs {
    fn options(&self) -> IngestOptions {
        IngestOptions { dataset: self.dataset, tum_intrinsics: self.tum_intrinsics, camera: self.camera }
    }
}

#[derive(clap::Args, Clone)]
struct PairsArgs {
    /// A `TAG, scene` split file (TAG = TRAIN, VALID or TEST).
    #[arg(long)]
    split_file: Option<PathBuf>,
    /// ScanNet benchmark lists used when no split file is given.
    #[arg(long, value_enum, default_value_t = ScanNetSplits::V1)]
    scannet_splits: ScanNetSplits,
    /// Explicit pair list(s) in the SuperGlue ScanNet format, imported as extra manifests.
    #[arg(long)]
    pair_list: Vec<PathBuf>,
    /// Valid frames between the two views of a pair (the reference's --view_spacing).
    #[arg(long, default_value_t = mbf_pipe::pairs::VIEW_SPACING, value_parser = positive)]
    spacing: usize,
    /// Valid frames between consecutive valid/test pairs (default: the spacing, as the reference).
    #[arg(long, value_parser = positive)]
    stride: Option<usize>,
}

impl PairsArgs {
    fn options(self, ingest: &IngestArgs) -> PairsOptions {
        PairsOptions {
            ingest: ingest.options(),
            split_file: self.split_file,
            scannet_splits: self.scannet_splits,
            pair_lists: self.pair_list,
            spacing: self.spacing,
            stride: self.stride,
        }
    }
}

#[derive(Subcommand)]
enum Cmd {
    /// Render synthetic indoor RGB-D sequences with exact poses (the embedded default data).
    Synth {
        #[arg(long)]
        out: PathBuf,
        #[arg(long, value_enum, default_value_t = SynthLayout::ThreeDMatch)]
        layout: SynthLayout,
        #[arg(long, default_value_t = 3, value_parser = positive)]
        scenes: usize,
        #[arg(long, default_value_t = 100, value_parser = positive)]
        frames: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Depth image size WxH (colour follows the layout's camera).
        #[arg(long, default_value = "640x480", value_parser = parse_size)]
        size: (u32, u32),
    },
    /// Read and validate every frame; write frames.parquet and rejects.parquet.
    Ingest {
        #[command(flatten)]
        data: DataArgs,
    },
    /// Write view-pair manifests (20 frames apart) per split; runs ingest first when needed.
    Pairs {
        #[command(flatten)]
        data: DataArgs,
        #[command(flatten)]
        pairs: PairsArgs,
    },
    /// Multi-scale pyramids, KPConv point levels and index tables into Parquet shards
    /// (runs ingest and pairs first when needed). Also `--verify` and `--merge-index`.
    Prepare {
        /// Dataset root (not needed with --verify or --merge-index).
        data_root: Option<PathBuf>,
        #[arg(long, default_value = "work")]
        out: PathBuf,
        #[command(flatten)]
        ingest: IngestArgs,
        #[command(flatten)]
        pairs: PairsArgs,
        /// Splits to prepare, comma-separated.
        #[arg(long, value_enum, value_delimiter = ',', default_values_t = Split::ALL.to_vec())]
        splits: Vec<Split>,
        /// This runner's part I/N of the scenes (1-based), for cluster job arrays.
        #[arg(long, default_value = "1/1", value_parser = parse_shard)]
        shard: (usize, usize),
        /// Image points kept per geometric point (training reads the first 16).
        #[arg(long, default_value_t = 32, value_parser = k_v2g)]
        k_v2g: usize,
        /// Frames per shard file.
        #[arg(long, default_value_t = 256, value_parser = positive)]
        frames_per_file: usize,
        /// Network input size in pixels (the reference's img_dim; a multiple of 4).
        #[arg(long, default_value_t = 128, value_parser = net_size)]
        size: usize,
        /// Camera model for back-projection: depth (default) or color (the reference's).
        #[arg(long, value_enum, default_value_t = IntrinsicsSource::Depth)]
        intrinsics: IntrinsicsSource,
        /// Keep the reference's negative depths (raw depth beyond 8 m never refilled).
        #[arg(long)]
        keep_negative_depth: bool,
        /// Check every shard against its marker and the index, then exit.
        #[arg(long)]
        verify: bool,
        /// Join the per-runner results in WORK into shards/index.parquet, then exit.
        #[arg(long, value_name = "WORK")]
        merge_index: Option<PathBuf>,
    },
    /// Train PointMBF without labels through the differentiable renderer.
    Train {
        #[arg(long, default_value = "work")]
        work: PathBuf,
        /// Run directory: last.safetensors, best.safetensors, metrics.csv, loss.png.
        #[arg(long)]
        out: PathBuf,
        /// A TOML file with a [train] table (a pipelines/*.toml or a standalone one).
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long)]
        variant: Option<String>,
        #[arg(long, value_parser = positive)]
        epochs: Option<usize>,
        /// Stop after this many optimiser steps in all (0: write the starting checkpoint only).
        #[arg(long)]
        max_steps: Option<u64>,
        /// Pairs per batch (the reference: 8).
        #[arg(long, value_parser = positive)]
        batch: Option<usize>,
        #[arg(long)]
        seed: Option<u64>,
        /// Validate and checkpoint every N steps.
        #[arg(long, value_parser = positive_u64)]
        val_every: Option<u64>,
        /// Also write OUT/last.safetensors every N steps.
        #[arg(long, value_parser = positive_u64)]
        checkpoint_every: Option<u64>,
        /// Validate on the first N pairs of the validation split only (0: no validation).
        #[arg(long)]
        val_pairs: Option<usize>,
        /// Continue from OUT/last.safetensors (same data order and random draws).
        #[arg(long)]
        resume: bool,
        /// Start a new run from these weights (e.g. models/pointmbf-cpu.safetensors) with a
        /// fresh optimiser.
        #[arg(long)]
        init: Option<PathBuf>,
        /// Adam's learning rate (the reference: 1e-4).
        #[arg(long, value_parser = learning_rate)]
        lr: Option<f64>,
    },
    /// Write a checkpoint's network weights alone (f32, with the network config; no optimiser
    /// state): the form a model is shipped in.
    ExportWeights {
        /// A training checkpoint (RUN/best.safetensors or RUN/last.safetensors).
        checkpoint: PathBuf,
        /// Where to write the weights.
        out: PathBuf,
    },
    /// Register the pairs of a split and write a per-pair metrics table (reads the shards).
    Eval {
        #[arg(long, default_value = "work")]
        work: PathBuf,
        #[arg(long, default_value = "test")]
        split: String,
        #[arg(long, value_enum)]
        method: Method,
        /// Model weights (safetensors, reference state_dict names) for learned methods; without
        /// it the network is untrained (seeded).
        #[arg(long)]
        checkpoint: Option<PathBuf>,
        /// Network variant (full, visual, geometric, rgbd, llt, cat, df, trans, no-residual,
        /// encoder, decoder, no-concat, encoder-no-concat, decoder-no-concat, v2g, g2v,
        /// v2g-no-concat, g2v-no-concat); default: the checkpoint's own, else full.
        #[arg(long)]
        variant: Option<String>,
        /// Image neighbours per point in V2G at test (1..32; default the prepared table's 32).
        #[arg(long, value_parser = k_v2g)]
        k_v2g: Option<usize>,
        /// BatchNorm statistics: running (eval) or per-batch as the reference's test.py.
        #[arg(long, value_enum, default_value_t = BnMode::Eval)]
        bn_mode: BnMode,
        /// Rotation error on rotations projected onto SO(3) (default), or the reference's
        /// arccos of the trace on the matrices as given (`reference`).
        #[arg(long, value_enum, default_value_t = RotationError::Projected)]
        rotation_error: RotationError,
        #[arg(long, default_value_t = 77)]
        seed: u64,
        /// Only the first N pairs.
        #[arg(long, value_parser = positive)]
        limit: Option<usize>,
        #[arg(long)]
        out: PathBuf,
    },
    /// Network parity against recorded reference passes, for every case of a directory laid
    /// out like shared/golden/ (pointmbf_weights.safetensors + <case>_io / _stages / _detail).
    CheckGolden {
        dir: PathBuf,
        /// Largest accepted max-abs difference relative to each tensor's largest magnitude.
        #[arg(long, default_value_t = mbf_pipe::parity::TOLERANCE)]
        tol: f64,
    },
    /// The paper's tables beside measured rows (from eval tables), and error CDF plots.
    Report {
        /// Eval tables (from `mbf-pipe eval`).
        evals: Vec<PathBuf>,
        /// Print the paper's Table N (1, 2, 3, 4, 6 or 8) with our rows; repeatable.
        #[arg(long = "table", value_name = "N")]
        tables: Vec<u8>,
        /// The same as `--table 1`.
        #[arg(long)]
        table1: bool,
        #[arg(long, value_enum, default_value_t = Format::Md)]
        format: Format,
        /// Write the table here instead of standard output (with several tables: a folder
        /// that receives tableN.md / .csv / .tex).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Also draw error CDFs per method into this PNG.
        #[arg(long)]
        cdf: Option<PathBuf>,
    },
    /// Run a pipelines/*.toml file from data to tables: each stage is skipped when its
    /// inputs, settings and binary are unchanged; the report's figures go through the gate.
    Run {
        config: PathBuf,
        /// Override a setting of the file (`data_root=/data/scannet`, `train.max_steps=10`).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// Print the plan (what would run, what would be reused) and stop.
        #[arg(long)]
        dry_run: bool,
        /// Redo this stage and every later one.
        #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(mbf_pipe::pipeline::run::STAGES))]
        from: Option<String>,
        /// Redo every stage.
        #[arg(long)]
        force: bool,
        /// Make this run's figures the gate's baseline.
        #[arg(long)]
        accept: bool,
    },
    /// Every stage on freshly synthesised data: synth, ingest, pairs, prepare, a short train, eval, report.
    Demo {
        #[arg(long, default_value = "demo-work")]
        out: PathBuf,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Throughput benchmarks (results belong in docs/BENCHMARKS.md).
    Bench {
        #[arg(value_enum, default_value_t = mbf_pipe::bench::Which::Ingest)]
        which: mbf_pipe::bench::Which,
        #[arg(long, default_value_t = 120, value_parser = positive)]
        frames: usize,
        /// Pairs per step (`bench train`), or images (`bench conv`).
        #[arg(long, default_value_t = 2, value_parser = positive)]
        batch: usize,
        /// Timed runs (corr, features, train), or rounds with --against.
        #[arg(long, default_value_t = 5)]
        runs: usize,
        /// An interleaved A/B of this bench against another binary (an older build).
        #[arg(long)]
        against: Option<PathBuf>,
    },
}

fn parse_size(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s.split_once('x').ok_or("expected WxH, e.g. 640x480")?;
    let p = |v: &str| match v.parse::<u32>() {
        Ok(n) if (8..=8192).contains(&n) => Ok(n),
        Ok(n) => Err(format!("{n}: need 8 to 8192 pixels")),
        Err(e) => Err(format!("{v}: {e}")),
    };
    Ok((p(w)?, p(h)?))
}

fn positive(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(0) => Err("must be at least 1".into()),
        Ok(n) => Ok(n),
        Err(e) => Err(format!("{s}: {e}")),
    }
}

fn positive_u64(s: &str) -> Result<u64, String> {
    positive(s).map(|n| n as u64)
}

fn k_v2g(s: &str) -> Result<usize, String> {
    mbf_pipe::prep::frame::check_k_v2g(positive(s)?)
}

fn net_size(s: &str) -> Result<usize, String> {
    mbf_pipe::prep::frame::check_size(s.parse::<usize>().map_err(|e| format!("{s}: {e}"))?)
}

fn learning_rate(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        Ok(v) => Err(format!("{v}: need a finite rate above 0")),
        Err(e) => Err(format!("{s}: {e}")),
    }
}

fn parse_camera(s: &str) -> Result<Intrinsics, String> {
    let v: Vec<f64> =
        s.split(',').map(|x| x.trim().parse::<f64>().map_err(|e| format!("{x}: {e}"))).collect::<Result<_, _>>()?;
    match v[..] {
        [fx, fy, cx, cy] if (Intrinsics { fx, fy, cx, cy }).is_valid() => Ok(Intrinsics { fx, fy, cx, cy }),
        _ => Err("expected fx,fy,cx,cy: four finite numbers, positive focal lengths".into()),
    }
}

fn parse_shard(s: &str) -> Result<(usize, usize), String> {
    let (i, n) = s.split_once('/').ok_or("expected I/N, e.g. 2/8")?;
    let p = |v: &str| v.parse::<usize>().map_err(|e| format!("{v}: {e}"));
    let (i, n) = (p(i)?, p(n)?);
    if i == 0 || i > n {
        return Err(format!("need 1 <= I <= N, got {i}/{n}"));
    }
    Ok((i - 1, n))
}

fn main() -> std::process::ExitCode {
    match run(Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    mbf_pipe::alloc::retain_freed_memory();
    mbf_pipe::alloc::probe_zero_pages();
    if let Some(j) = cli.jobs {
        rayon::ThreadPoolBuilder::new().num_threads(j).build_global()?;
    }
    match cli.cmd {
        Cmd::Synth { out, layout, scenes, frames, seed, size } => {
            let cfg = SynthConfig { layout, scenes, frames, seed, depth_size: size, ..SynthConfig::default() };
            let s = mbf_pipe::synth::synthesize(&cfg, &out)?;
            println!("synth: {} scenes, {} frames -> {}", s.scenes.len(), s.frames_written, s.out.display());
        }
        Cmd::Ingest { data } => {
            let s = mbf_pipe::ingest::run(&data.data_root, &data.out, &data.ingest.options())?;
            println!("{}", mbf_pipe::pipeline::describe_ingest(&s, &data.out));
        }
        Cmd::Pairs { data, pairs } => {
            let s = mbf_pipe::pairs::run(&data.data_root, &data.out, &pairs.options(&data.ingest))?;
            println!("{}", mbf_pipe::pipeline::describe_pairs(&s, &data.out));
        }
        Cmd::Prepare {
            data_root,
            out,
            ingest,
            pairs,
            splits,
            shard,
            k_v2g,
            frames_per_file,
            size,
            intrinsics,
            keep_negative_depth,
            verify,
            merge_index,
        } => {
            if let Some(work) = merge_index {
                match prep::run::merge_index(&work)? {
                    prep::run::IndexState::Complete(n) => println!(
                        "prepare: index of {n} frames -> {}",
                        prep::run::shards_dir(&work).join(prep::run::INDEX_FILE).display()
                    ),
                    prep::run::IndexState::Waiting { missing, planned, first } => anyhow::bail!(
                        "{missing} of {planned} planned shard files are not finished yet (first: {first}); \
                         rerun the missing shards, then merge again"
                    ),
                }
            } else if verify {
                println!("{}", prep::run::verify(&out)?);
            } else {
                let root = data_root
                    .ok_or_else(|| anyhow::anyhow!("prepare needs DATA_ROOT (or --verify / --merge-index)"))?;
                let opts = PrepareOptions {
                    pairs: pairs.options(&ingest),
                    splits,
                    shard,
                    frames_per_file,
                    size,
                    k_v2g,
                    intrinsics,
                    keep_negative_depth,
                    ..PrepareOptions::default()
                };
                let s = prep::run::run(&root, &out, &opts)?;
                println!("{}", mbf_pipe::pipeline::describe_prepare(&s, &out));
            }
        }
        Cmd::Train {
            work,
            out,
            config,
            variant,
            epochs,
            max_steps,
            batch,
            seed,
            val_every,
            checkpoint_every,
            val_pairs,
            resume,
            init,
            lr,
        } => {
            let mut cfg = match config {
                Some(p) => mbf_pipe::train::load_config(&p)?,
                None => mbf_pipe::train::TrainConfig::default(),
            };
            cfg.variant = variant.unwrap_or(cfg.variant);
            cfg.epochs = epochs.unwrap_or(cfg.epochs);
            cfg.max_steps = max_steps.or(cfg.max_steps);
            cfg.batch = batch.unwrap_or(cfg.batch);
            cfg.seed = seed.unwrap_or(cfg.seed);
            cfg.val_every = val_every.unwrap_or(cfg.val_every);
            cfg.checkpoint_every = checkpoint_every.or(cfg.checkpoint_every);
            cfg.val_pairs = val_pairs.or(cfg.val_pairs);
            cfg.init = init.or(cfg.init);
            cfg.adam.lr = lr.unwrap_or(cfg.adam.lr);
            let last = out.join(mbf_pipe::train::checkpoint::LAST);
            if resume && !last.is_file() {
                anyhow::bail!(
                    "--resume: there is no checkpoint {} to continue; leave --resume out to start",
                    last.display()
                );
            }
            let dist = mbf_pipe::dist::launched()?;
            let s = mbf_pipe::train::train_dist(&work, &out, &cfg, resume, &dist)?;
            if dist.rank() == 0 {
                println!("{}", mbf_pipe::pipeline::describe_train(&s));
            }
        }
        Cmd::Eval { work, split, method, checkpoint, variant, k_v2g, bn_mode, rotation_error, seed, limit, out } => {
            let opts = EvalOptions {
                split,
                method,
                seed,
                limit,
                checkpoint,
                variant,
                net: None,
                k_v2g,
                bn: bn_mode,
                rotation_error,
            };
            let rows = mbf_pipe::eval::run::evaluate(&work, &opts)?;
            mbf_pipe::eval::run::write_rows(&out, &rows)?;
            println!("{}", mbf_pipe::pipeline::describe_eval(&rows, &out));
        }
        Cmd::ExportWeights { checkpoint, out } => {
            let n = mbf_pipe::train::checkpoint::export_weights(&checkpoint, &out)?;
            println!("export-weights: {n} tensors of {} -> {}", checkpoint.display(), out.display());
        }
        Cmd::CheckGolden { dir, tol } => {
            let (report, bad) = mbf_pipe::parity::check_dir(&dir, tol)?;
            print!("{report}");
            if bad > 0 {
                anyhow::bail!(
                    "{bad} recorded tensors differ by more than {tol:e} of their scale ({:e} for the ratio weights)",
                    mbf_pipe::parity::tolerance("corr.weight", tol)
                );
            }
        }
        Cmd::Report { evals, mut tables, table1, format, out, cdf } => {
            if table1 && !tables.contains(&1) {
                tables.insert(0, 1);
            }
            if tables.is_empty() && cdf.is_none() {
                anyhow::bail!("say what to report: --table N (1, 2, 3, 4, 6, 8) and/or --cdf FILE.png");
            }
            if evals.is_empty() {
                anyhow::bail!("report needs at least one eval table (from `mbf-pipe eval`)");
            }
            for &n in &tables {
                let text = mbf_pipe::report::table(n, &evals, format)?;
                let several = tables.len() > 1;
                match out.as_ref().map(|p| {
                    if several {
                        p.join(format!("table{n}.{}", format.extension()))
                    } else {
                        p.clone()
                    }
                }) {
                    Some(p) => {
                        mbf_pipe::io::write_bytes_atomic(&p, text.as_bytes())?;
                        println!("report: Table {n} -> {}", p.display());
                    }
                    None if several => print!("Table {n}\n\n{text}\n"),
                    None => print!("{text}"),
                }
            }
            if let Some(p) = cdf {
                mbf_pipe::report::cdf::cdf_from_evals(&evals, &p)?;
                println!("report: CDF plot -> {}", p.display());
            }
        }
        Cmd::Run { config, sets, dry_run, from, force, accept } => {
            let opts = mbf_pipe::pipeline::run::RunOptions { sets, dry_run, from, force, accept };
            let s = mbf_pipe::pipeline::run::run(&config, &opts)?;
            if let Some(g) = s.gate {
                println!("{g}");
            }
        }
        Cmd::Demo { out, seed } => mbf_pipe::pipeline::demo(&out, seed)?,
        Cmd::Bench { which, frames, batch, runs, against } => match against {
            Some(other) => {
                let args: Vec<std::ffi::OsString> = std::env::args_os().skip(1).collect();
                let child = mbf_pipe::bench::against::child_args(&args);
                println!("{}", mbf_pipe::bench::against::run(&other, runs, &child)?)
            }
            None => println!("{}", mbf_pipe::bench::run(which, mbf_pipe::bench::BenchArgs { frames, batch, runs })?),
        },
    }
    Ok(())
}
