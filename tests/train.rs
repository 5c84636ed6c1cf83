//! The trainer end to end on synthetic shards (32x32 views for speed): a run killed with
//! kill -9 and resumed ends with exactly the weights of an uninterrupted run; a finished run
//! refuses to be overwritten; the log, curve and checkpoints are written; the checkpoint
//! drives `eval --method pointmbf`.

use mbf_pipe::eval::run::{evaluate, EvalOptions, Method};
use mbf_pipe::pairs::Split;
use mbf_pipe::prep::run::{self, PrepareOptions};
use mbf_pipe::synth::{synthesize, SynthConfig, SynthLayout};
use std::path::Path;
use std::process::Command;

fn prepared(dir: &Path) -> std::path::PathBuf {
    let (root, work) = (dir.join("data"), dir.join("work"));
    let cfg = SynthConfig {
        layout: SynthLayout::ThreeDMatch,
        scenes: 3,
        frames: 61,
        seed: 3,
        depth_size: (96, 72),
        ..SynthConfig::default()
    };
    synthesize(&cfg, &root).unwrap();
    let opts =
        PrepareOptions { size: 32, splits: vec![Split::Train, Split::Valid, Split::Test], ..PrepareOptions::default() };
    run::run(&root, &work, &opts).unwrap();
    work
}

fn train_cmd(work: &Path, out: &Path, steps: u64) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_mbf-pipe"));
    c.args(["train", "--work"]).arg(work).arg("--out").arg(out);
    c.args(["--batch", "2", "--val-every", "3", "--val-pairs", "2", "--checkpoint-every", "1"]);
    c.args(["--max-steps", &steps.to_string()]);
    c
}

/// Network tensors of a checkpoint (name -> f32 bits), Adam moments included.
fn tensors(path: &Path) -> Vec<(String, Vec<u32>)> {
    let f = mbf_pipe::io::tensors::TensorFile::open(path).unwrap();
    f.names().into_iter().map(|n| (n.clone(), f.f32(&n).unwrap().data.iter().map(|x| x.to_bits()).collect())).collect()
}

#[test]
fn killed_and_resumed_run_ends_with_the_uninterrupted_weights() {
    let tmp = tempfile::tempdir().unwrap();
    let work = prepared(tmp.path());
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    let st = train_cmd(&work, &a, 5).output().unwrap();
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    for f in ["last.safetensors", "best.safetensors", "metrics.csv", "loss.png"] {
        assert!(a.join(f).exists(), "{f} missing");
    }
    let log = std::fs::read_to_string(a.join("metrics.csv")).unwrap();
    assert_eq!(log.lines().filter(|l| l.contains(",train,")).count(), 5, "{log}");
    assert!(log.lines().any(|l| l.starts_with("0,valid,")), "validation at step 0:\n{log}");
    // Kill the second run once its first checkpoint is on disk, then resume it.
    let mut child = train_cmd(&work, &b, 5).spawn().unwrap();
    let ckpt = b.join("last.safetensors");
    while !ckpt.exists() {
        assert!(child.try_wait().unwrap().is_none(), "the run ended before a checkpoint appeared");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    // As if it died between writing the checkpoint and the log: the log has lost its rows,
    // which the checkpoint carries.
    std::fs::write(b.join("metrics.csv"), "step,split,total,rgb,depth,corr,seconds\n").unwrap();
    let again = train_cmd(&work, &b, 5).output().unwrap();
    assert!(!again.status.success(), "a second run over a finished one must refuse without --resume");
    let resumed = train_cmd(&work, &b, 5).arg("--resume").output().unwrap();
    assert!(resumed.status.success(), "{}", String::from_utf8_lossy(&resumed.stderr));
    assert!(String::from_utf8_lossy(&resumed.stdout).contains("resumed at step"));
    assert_eq!(tensors(&a.join("last.safetensors")), tensors(&ckpt), "resumed weights differ");
    // Whole files too: metadata included, written by different processes.
    assert!(std::fs::read(a.join("last.safetensors")).unwrap() == std::fs::read(&ckpt).unwrap(), "checkpoint bytes");
    assert_eq!(
        std::fs::read_to_string(b.join("metrics.csv")).unwrap().lines().filter(|l| l.contains(",train,")).count(),
        5
    );
    // The trained checkpoint evaluates (the variant comes from its metadata).
    let opts = EvalOptions {
        method: Method::Pointmbf,
        checkpoint: Some(a.join("last.safetensors")),
        ..EvalOptions::default()
    };
    let rows = evaluate(&work, &opts).unwrap();
    assert!(!rows.is_empty() && rows.iter().all(|r| r.n_corr == Some(400) && r.train_set == "last"));
    // Weights only, the form a model ships in: the same registrations, and a new run starts
    // from exactly these weights.
    let model = tmp.path().join("model.safetensors");
    let ex = Command::new(env!("CARGO_BIN_EXE_mbf-pipe"))
        .arg("export-weights")
        .arg(a.join("last.safetensors"))
        .arg(&model)
        .output()
        .unwrap();
    assert!(ex.status.success(), "{}", String::from_utf8_lossy(&ex.stderr));
    let weights = tensors(&model);
    assert!(weights.iter().all(|(n, _)| !n.starts_with("adam.")) && !weights.is_empty());
    let network: Vec<_> =
        tensors(&a.join("last.safetensors")).into_iter().filter(|(n, _)| !n.starts_with("adam.")).collect();
    assert_eq!(weights, network);
    let shipped = evaluate(&work, &EvalOptions { checkpoint: Some(model.clone()), ..opts.clone() }).unwrap();
    let preds = |r: &[mbf_pipe::eval::run::EvalRow]| r.iter().map(|r| r.pred).collect::<Vec<_>>();
    assert_eq!(preds(&shipped), preds(&rows));
    let c = tmp.path().join("c");
    let init = train_cmd(&work, &c, 0).arg("--init").arg(&model).output().unwrap();
    assert!(init.status.success(), "{}", String::from_utf8_lossy(&init.stderr));
    let start: Vec<_> =
        tensors(&c.join("last.safetensors")).into_iter().filter(|(n, _)| !n.starts_with("adam.")).collect();
    assert_eq!(start, weights, "a run from --init starts at the given weights");
    let wrong = train_cmd(&work, &tmp.path().join("d"), 0)
        .args(["--variant", "visual", "--init"])
        .arg(&model)
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&wrong.stderr).contains("model.safetensors"), "another variant is refused");
}

#[test]
fn visual_only_variant_trains_its_visual_weights_only() {
    let tmp = tempfile::tempdir().unwrap();
    let work = prepared(tmp.path());
    let cfg = mbf_pipe::train::TrainConfig {
        variant: "visual".into(),
        batch: 2,
        max_steps: Some(3),
        val_every: 100,
        val_pairs: Some(2),
        train_split: "train".into(),
        adam: mbf_pipe::train::adam::AdamConfig { lr: 1e-3, ..Default::default() },
        ..Default::default()
    };
    let s = mbf_pipe::train::train(&work, &tmp.path().join("run"), &cfg, false).unwrap();
    assert_eq!(s.steps, 3);
    let log = std::fs::read_to_string(tmp.path().join("run/metrics.csv")).unwrap();
    let train: Vec<f64> =
        log.lines().filter(|l| l.contains(",train,")).map(|l| l.split(',').nth(2).unwrap().parse().unwrap()).collect();
    assert!(train.iter().all(|x| x.is_finite() && *x > 0.0), "{train:?}");
    // Its weights moved from the seeded initialisation; it holds no geometric branch.
    let init = mbf_pipe::model::params::Params::seeded(cfg.seed);
    let net = mbf_pipe::model::NetConfig::variant("visual").unwrap();
    mbf_pipe::model::net::PointMbf::new(&net, &init.var_builder(candle_core::DType::F32)).unwrap();
    let last = tensors(&tmp.path().join("run/last.safetensors"));
    assert!(last.iter().all(|(n, _)| !n.starts_with("pcd_") && !n.starts_with("fuse_")));
    let name = "cnn_pre_stages.0.conv.weight";
    let before: Vec<u32> = init
        .var(name)
        .unwrap()
        .as_tensor()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .map(|x| x.to_bits())
        .collect();
    let after = &last.iter().find(|(n, _)| n == name).unwrap().1;
    assert_ne!(&before, after, "training did not change {name}");
}

#[test]
fn a_checkpoint_that_cannot_be_written_leaves_no_log_row_behind() {
    let tmp = tempfile::tempdir().unwrap();
    let work = prepared(tmp.path());
    let out = tmp.path().join("run");
    // The checkpoint's temporary sibling is taken by a folder (as a full disk would refuse
    // the file): the first save fails, and the log must not claim the step.
    let blocker = out.join(format!("{}.tmp-{}", mbf_pipe::train::checkpoint::LAST, std::process::id()));
    std::fs::create_dir_all(&blocker).unwrap();
    let cfg = mbf_pipe::train::TrainConfig {
        batch: 2,
        max_steps: Some(2),
        checkpoint_every: Some(1),
        val_pairs: Some(2),
        ..Default::default()
    };
    let Err(err) = mbf_pipe::train::train(&work, &out, &cfg, false) else { panic!("the save cannot succeed") };
    assert!(err.to_string().contains("last.safetensors"), "{err}");
    assert!(!out.join("metrics.csv").exists(), "a metrics row without its checkpoint");
}

#[test]
fn every_variant_trains_a_step_and_evaluates() {
    let tmp = tempfile::tempdir().unwrap();
    let work = prepared(tmp.path());
    for name in mbf_pipe::model::config::VARIANTS {
        let out = tmp.path().join(format!("run-{name}"));
        let cfg = mbf_pipe::train::TrainConfig {
            variant: name.into(),
            batch: 1,
            max_steps: Some(1),
            val_pairs: Some(1),
            ..Default::default()
        };
        let s = mbf_pipe::train::train(&work, &out, &cfg, false).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(s.steps, 1, "{name}");
        assert!(s.last_val.is_some_and(f64::is_finite), "{name}: {:?}", s.last_val);
        let opts = EvalOptions {
            method: Method::Pointmbf,
            checkpoint: Some(out.join("last.safetensors")),
            limit: Some(1),
            ..EvalOptions::default()
        };
        let rows = evaluate(&work, &opts).unwrap_or_else(|e| panic!("{name}: {e}"));
        // The checkpoint names its own variant; the row says which.
        assert!(rows.len() == 1 && rows[0].variant == name && rows[0].failure.is_none(), "{name}: {:?}", rows[0]);
        assert!(rows[0].metrics.rot_err_deg.is_finite(), "{name}");
    }
}

/// Runs `cfg` as `ranks` ranks, threads of this process (`dist::local`), and returns rank 0's.
fn train_ranks(work: &Path, out: &Path, cfg: &mbf_pipe::train::TrainConfig, resume: bool, ranks: usize) {
    let dist = mbf_pipe::dist::local(ranks);
    std::thread::scope(|s| {
        let runs: Vec<_> =
            dist.iter().map(|d| s.spawn(move || mbf_pipe::train::train_dist(work, out, cfg, resume, d))).collect();
        for (rank, r) in runs.into_iter().enumerate() {
            r.join().unwrap().unwrap_or_else(|e| panic!("rank {rank}: {e}"));
        }
    });
}

/// Data parallel: 2 ranks of 4 pairs make the steps of one process with batches of 8, the
/// norms' statistics and the gradients summed over the ranks. Where the summation order
/// allows, the bits are the same: the first step's forward (its loss is compared exactly),
/// the norms' statistics and backward sums (rounded once from f64, as the single process
/// does), the BatchNorm parameters' gradients (rank 0's, plus zeros). The weights' gradients
/// are sums split at another place, and before a norm they cancel heavily: after one step
/// each weight is within 3 % of its own movement plus 1e-7 (1.0 % worst when written, the
/// first KPConv, whose gradient feeds an instance norm). After that the runs part through
/// the loss's discrete choices (a match crossing the ratio-test cut reorders every RANSAC
/// subset drawn by index), as any change of summation order would: the second step's loss
/// agrees within 2 % (0.07 % when written), the third within 10 % (5.7 %), a coarse bound.
/// Ranks that skipped a sum fail by far: their own statistics change the first loss,
/// unsummed gradients leave ranks with different weights (an error at the checkpoint). A
/// 2-rank run resumed from its checkpoint ends with exactly the bits of an uninterrupted one.
#[test]
fn two_ranks_of_four_pairs_train_like_one_process_with_eight() {
    let tmp = tempfile::tempdir().unwrap();
    let work = prepared(tmp.path());
    let cfg = |steps| mbf_pipe::train::TrainConfig {
        batch: 8,
        max_steps: Some(steps),
        val_every: 100,
        val_pairs: Some(1),
        ..Default::default()
    };
    let dir = |name: &str| tmp.path().join(name);
    for (name, steps) in [("init", 0), ("one-1", 1), ("one-3", 3)] {
        mbf_pipe::train::train(&work, &dir(name), &cfg(steps), false).unwrap();
    }
    for (name, steps) in [("two-1", 1), ("two-3", 3)] {
        train_ranks(&work, &dir(name), &cfg(steps), false, 2);
    }
    let network = |name: &str| -> Vec<(String, Vec<f32>)> {
        let f = mbf_pipe::io::tensors::TensorFile::open(&dir(name).join("last.safetensors")).unwrap();
        f.names()
            .into_iter()
            .filter(|n| !n.starts_with("adam."))
            .map(|n| (n.clone(), f.f32(&n).unwrap().data))
            .collect()
    };
    let (init, one, two) = (network("init"), network("one-1"), network("two-1"));
    let mut worst = (0f64, String::new());
    for (((name, w0), (_, w1)), (_, w2)) in init.iter().zip(&one).zip(&two) {
        let moved = w0.iter().zip(w1).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max) as f64;
        let off = w1.iter().zip(w2).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max) as f64;
        assert!(off <= 0.03 * moved + 1e-7, "{name}: 2 ranks off by {off:e} after a step that moved it {moved:e}");
        if off > 1e-7 && off / moved > worst.0 {
            worst = (off / moved, name.clone());
        }
    }
    let same = one.iter().zip(&two).filter(|(a, b)| a.1.iter().zip(&b.1).all(|(x, y)| x.to_bits() == y.to_bits()));
    eprintln!(
        "after a step, 2 ranks vs 1 process: {} of {} tensors the same bits; worst weight off by {:.2e} of its movement ({})",
        same.count(),
        one.len(),
        worst.0,
        worst.1
    );
    let losses = |name: &str| -> Vec<f64> {
        let log = std::fs::read_to_string(dir(name).join("metrics.csv")).unwrap();
        log.lines().filter(|l| l.contains(",train,")).map(|l| l.split(',').nth(2).unwrap().parse().unwrap()).collect()
    };
    let (l1, l2) = (losses("one-3"), losses("two-3"));
    eprintln!("losses: 1 process {l1:?}, 2 ranks {l2:?}");
    assert!(l1.len() == 3 && l1[0] == l2[0], "first losses {l1:?} vs {l2:?}");
    for (k, within) in [(1, 0.02), (2, 0.1)] {
        assert!((l1[k] - l2[k]).abs() <= within * l1[k], "step {}: losses {l1:?} vs {l2:?}", k + 1);
    }
    // The 1-step run resumed to 3 steps.
    let two1 = tensors(&dir("two-1").join("last.safetensors"));
    train_ranks(&work, &dir("two-1"), &cfg(3), true, 2);
    assert_ne!(tensors(&dir("two-1").join("last.safetensors")), two1);
    assert_eq!(
        tensors(&dir("two-1").join("last.safetensors")),
        tensors(&dir("two-3").join("last.safetensors")),
        "a resumed 2-rank run ends elsewhere"
    );
}

/// A rank that fails stops the others with its error instead of leaving them waiting in a
/// collective: here rank 1 cannot read its split while rank 0 has started training.
#[test]
fn a_failing_rank_stops_the_others_with_its_error() {
    let tmp = tempfile::tempdir().unwrap();
    let work = prepared(tmp.path());
    let out = tmp.path().join("run");
    let good = mbf_pipe::train::TrainConfig { batch: 2, max_steps: Some(2), val_pairs: Some(1), ..Default::default() };
    let bad = mbf_pipe::train::TrainConfig { train_split: "nosuch".into(), ..good.clone() };
    let dist = mbf_pipe::dist::local(2);
    let errors: Vec<String> = std::thread::scope(|s| {
        let runs: Vec<_> = dist
            .iter()
            .zip([&good, &bad])
            .map(|(d, cfg)| {
                let (work, out) = (&work, &out);
                s.spawn(move || mbf_pipe::train::train_dist(work, out, cfg, false, d).err().map(|e| e.to_string()))
            })
            .collect();
        runs.into_iter().map(|h| h.join().unwrap().expect("every rank must fail")).collect()
    });
    assert!(errors[1].starts_with("rank 1 of 2: ") && errors[1].contains("nosuch"), "{}", errors[1]);
    assert!(errors[0].starts_with("rank 0 of 2: ") && errors[0].contains("rank 1 failed: "), "{}", errors[0]);
    assert!(errors[0].contains("nosuch.parquet: no such manifest"), "{}", errors[0]);
}
