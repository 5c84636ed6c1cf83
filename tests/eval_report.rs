//! eval and report end to end: `gt` scores zero, `identity` scores exactly the true
//! motion, ICP and FPFH give a Table 1 report on synthetic data and the real fixtures.

use mbf_pipe::eval::metrics::{rotation_error_deg, translation_error_cm};
use mbf_pipe::eval::run::{evaluate, write_rows, EvalOptions, Method};
use mbf_pipe::geom::Pose;
use mbf_pipe::pairs::{PairsOptions, Split};
use mbf_pipe::prep::run::{self, PrepareOptions};
use mbf_pipe::synth::{synthesize, SynthConfig};
use std::path::Path;

fn prepare_test_split(root: &Path, work: &Path, split_file: Option<std::path::PathBuf>) {
    let pairs = PairsOptions { split_file, ..PairsOptions::default() };
    run::run(root, work, &PrepareOptions { pairs, splits: vec![Split::Test], size: 48, ..PrepareOptions::default() })
        .unwrap();
}

fn eval(work: &Path, method: Method) -> Vec<mbf_pipe::eval::run::EvalRow> {
    evaluate(work, &EvalOptions { method, ..EvalOptions::default() }).unwrap()
}

fn report(evals: &[std::path::PathBuf]) -> String {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_mbf-pipe"))
        .arg("report")
        .args(evals)
        .args(["--table1", "--format", "csv"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

#[test]
fn gt_is_exact_identity_is_the_true_motion_and_baselines_report() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, work) = (tmp.path().join("data"), tmp.path().join("work"));
    let cfg = SynthConfig { scenes: 3, frames: 61, seed: 4, depth_size: (160, 120), ..SynthConfig::default() };
    synthesize(&cfg, &root).unwrap();
    prepare_test_split(&root, &work, None);
    let gt = eval(&work, Method::Gt);
    assert_eq!(gt.len(), 2, "61 frames: G = 4 strided frames -> 2 test pairs");
    for r in &gt {
        // Rotations projected onto SO(3) and an atan2 angle: the 1e-8 non-orthonormality of
        // poses printed with %.8e costs nothing (the reference's arccos made it ~2e-3 deg).
        assert!(
            r.metrics.rot_err_deg < 1e-6 && r.metrics.trans_err_cm < 1e-9 && r.metrics.chamfer < 1e-9,
            "{:?}",
            r.metrics
        );
        assert!(r.metrics.chamfer_mm < 1e-6);
        // The typed result: the truth aligns most points, with no loop of its own.
        let fit = r.fit.expect("classical methods report their fit");
        assert!(fit.fitness > 0.5 && fit.inlier_rmse_m < 0.05 && fit.iterations == 0, "{fit:?}");
    }
    for (r, g) in eval(&work, Method::Identity).iter().zip(&gt) {
        assert_eq!(r.pred, Pose::identity());
        assert!(r.fit.unwrap().fitness < g.fit.unwrap().fitness, "no motion fits worse than the truth");
        let (rot, trans) =
            (rotation_error_deg(&Pose::identity(), &r.pair.gt), translation_error_cm(&Pose::identity(), &r.pair.gt));
        assert!((r.metrics.rot_err_deg - rot).abs() < 1e-9 && (r.metrics.trans_err_cm - trans).abs() < 1e-9);
        // Synthetic motion over 20 frames is 10-30 cm and 2-8 degrees, so identity is off by that.
        assert!(trans > 5.0 && rot > 1.0, "{trans} cm {rot} deg");
    }
    let mut files = Vec::new();
    for m in [Method::Icp, Method::IcpPlane, Method::Fpfh] {
        let rows = eval(&work, m);
        assert!(rows.iter().all(|r| r.metrics.rot_err_deg.is_finite() && r.fitting_ms > 0.0));
        // Each ran its loop: ICP updates, FPFH's RANSAC hypotheses.
        assert!(rows.iter().all(|r| r.fit.is_some_and(|f| f.iterations > 0 && f.fitness > 0.0)), "{m:?}");
        let p = tmp.path().join(format!("{}.parquet", m.name()));
        write_rows(&p, &rows).unwrap();
        files.push(p);
    }
    // The network (untrained: seeded weights) through correspondences and RANSAC, full and a variant.
    for variant in ["full", "visual"] {
        let opts = EvalOptions { method: Method::Pointmbf, variant: Some(variant.into()), ..EvalOptions::default() };
        let rows = evaluate(&work, &opts).unwrap();
        assert_eq!(rows.len(), gt.len());
        for r in &rows {
            // Measured as the classical methods' fit; the loop is the test RANSAC's 100 subsets.
            let fit = r.fit.expect("every registered pair reports its fit");
            assert_eq!((r.n_corr, fit.iterations), (Some(400), 100), "{variant}");
            assert!((0.0..=1.0).contains(&fit.fitness) && fit.inlier_rmse_m < 0.05, "{fit:?}");
            assert!(r.features_ms > 0.0 && r.metrics.rot_err_deg.is_finite() && r.train_set == "untrained");
        }
        let again = evaluate(&work, &opts).unwrap();
        assert_eq!(rows.iter().map(|r| r.pred).collect::<Vec<_>>(), again.iter().map(|r| r.pred).collect::<Vec<_>>());
        if variant == "full" {
            let p = tmp.path().join("pointmbf.parquet");
            write_rows(&p, &rows).unwrap();
            files.push(p);
        }
    }
    let bad = EvalOptions { method: Method::Pointmbf, variant: Some("bogus".into()), ..EvalOptions::default() };
    assert!(evaluate(&work, &bad).unwrap_err().to_string().contains("unknown variant `bogus`"));
    let csv = report(&files);
    for m in ["icp,", "icp-plane,", "fpfh,", "pointmbf,", "Ours,ScanNet,paper"] {
        assert!(csv.lines().any(|l| l.starts_with(m)), "no `{m}` row in\n{csv}");
    }
}

#[test]
fn real_fixture_pairs_register_end_to_end() {
    let Some(root) = mbf_pipe::parity::shared::shared_path("fixtures/3dmatch") else { return };
    let tmp = tempfile::tempdir().unwrap();
    let work = tmp.path().join("work");
    let split = tmp.path().join("split.txt");
    std::fs::write(&split, "TEST, sun3d-studyroom-demo\n").unwrap();
    prepare_test_split(&root, &work, Some(split));
    let mut files = Vec::new();
    for m in [Method::Identity, Method::IcpPlane, Method::Fpfh] {
        let rows = eval(&work, m);
        assert_eq!(rows.len(), 1);
        let p = tmp.path().join(format!("{}.parquet", m.name()));
        write_rows(&p, &rows).unwrap();
        files.push(p);
    }
    let csv = report(&files);
    assert_eq!(csv.lines().filter(|l| l.contains(",measured,")).count(), 3, "{csv}");
}

#[test]
fn the_shipped_model_is_weights_only_and_registers_through_eval() {
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/pointmbf-cpu.safetensors");
    let bytes = std::fs::read(&model).unwrap_or_else(|e| panic!("{}: {e}", model.display()));
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    assert!(st.len() > 100, "{} tensors", st.len());
    for (name, t) in st.tensors() {
        assert!(!name.starts_with("adam.") && t.dtype() == safetensors::Dtype::F32, "{name}: {:?}", t.dtype());
    }
    let cfg = mbf_pipe::model::infer::checkpoint_config(&model).unwrap().expect("the network config is recorded");
    assert_eq!(mbf_pipe::model::NetConfig { k_v2g: None, ..cfg }, mbf_pipe::model::NetConfig::named("full").unwrap());
    let tmp = tempfile::tempdir().unwrap();
    let (root, work) = (tmp.path().join("data"), tmp.path().join("work"));
    let cfg = SynthConfig { scenes: 1, frames: 61, seed: 9, depth_size: (160, 120), ..SynthConfig::default() };
    synthesize(&cfg, &root).unwrap();
    let split = tmp.path().join("split.txt");
    std::fs::write(&split, "TEST, scene0000_00\n").unwrap();
    prepare_test_split(&root, &work, Some(split));
    let opts = EvalOptions { method: Method::Pointmbf, checkpoint: Some(model), ..EvalOptions::default() };
    let rows = evaluate(&work, &opts).unwrap();
    assert_eq!(rows.len(), 2);
    for r in &rows {
        assert!(r.train_set == "pointmbf-cpu" && r.n_corr == Some(400) && r.metrics.rot_err_deg.is_finite(), "{r:?}");
    }
}

#[test]
fn an_imported_pair_list_is_prepared_with_the_test_split_and_evaluates() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, work) = (tmp.path().join("data"), tmp.path().join("work"));
    let cfg = SynthConfig { scenes: 1, frames: 61, seed: 6, depth_size: (160, 120), ..SynthConfig::default() };
    synthesize(&cfg, &root).unwrap();
    // SuperGlue's format: two frames far apart (not on the 20-frame stride), K twice, T.
    let k = "100 0 80 0 100 60 0 0 1";
    let t = "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1";
    let line = |a: i64, b: i64| {
        format!("scans_test/scene0000_00/sens/frame-{a:06}.color.jpg scans_test/scene0000_00/sens/frame-{b:06}.color.jpg 0 0 {k} {k} {t}\n")
    };
    let list = tmp.path().join("far_pairs.txt");
    std::fs::write(&list, line(3, 57) + &line(11, 48)).unwrap();
    let split = tmp.path().join("split.txt");
    std::fs::write(&split, "TEST, scene0000_00\n").unwrap();
    let pairs = PairsOptions { split_file: Some(split), pair_lists: vec![list], ..PairsOptions::default() };
    run::run(&root, &work, &PrepareOptions { pairs, splits: vec![Split::Test], size: 48, ..PrepareOptions::default() })
        .unwrap();
    let rows =
        evaluate(&work, &EvalOptions { method: Method::Gt, split: "far_pairs".into(), ..EvalOptions::default() })
            .unwrap();
    let ids: Vec<(i64, i64)> = rows.iter().map(|r| (r.pair.frame0, r.pair.frame1)).collect();
    assert_eq!(ids, [(3, 57), (11, 48)]);
    assert!(rows.iter().all(|r| r.failure.is_none() && r.metrics.rot_err_deg.is_finite()));
}
