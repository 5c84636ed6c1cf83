//! The training step's network backward against the reference (shared/golden/train48_*):
//! train-mode forward on the recorded tables with train.py's 16-column i2p tables, then the
//! vector-Jacobian product at the recorded d loss / d features (GOLDEN.md stage (f)) gives
//! every parameter's gradient; the BatchNorm running statistics after the step too.

use candle_core::{DType, Tensor};
use mbf_pipe::io::tensors::TensorFile;
use mbf_pipe::model::batch::from_golden;
use mbf_pipe::model::net::PointMbf;
use mbf_pipe::model::params::Params;
use mbf_pipe::model::{Ctx, NetConfig};

fn open(name: &str) -> Option<TensorFile> {
    mbf_pipe::shared::shared_path(&format!("golden/{name}.safetensors")).map(|p| TensorFile::open(&p).unwrap())
}

/// Biases right before a train-mode BatchNorm: their true gradient is 0 (GOLDEN.md).
const BN_CANCELLED: [&str; 6] = [
    "cnn_up_0.0.bias",
    "cnn_up_1.0.0.bias",
    "fuse_p2i_ds_0.1.0.bias",
    "fuse_p2i_ds_1.1.0.bias",
    "fuse_p2i_ds_2.1.0.bias",
    "fuse_p2i_up_0.1.0.bias",
];

#[test]
fn train48_network_gradients_and_running_stats_match() {
    let (Some(io), Some(tr), Some(grads)) = (open("mini48_io"), open("train48_io"), open("train48_grads")) else {
        return;
    };
    let weights = mbf_pipe::shared::shared_path("golden/pointmbf_weights.safetensors").unwrap();
    let batch = from_golden(&io, &tr).unwrap();
    let params = Params::from_file(&weights).unwrap();
    let net = PointMbf::new(&NetConfig::default(), &params.var_builder(DType::F32)).unwrap();
    let ctx = Ctx::training();
    let f = net.forward(&batch, &ctx).unwrap();
    // Forward: the train-mode features.
    for v in 0..2 {
        let want = tr.f32(&format!("train.final.pcs_F_{v}")).unwrap().data;
        let got: Vec<f32> = f.get(v).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let scale = want.iter().fold(0f32, |m, x| m.max(x.abs()));
        let err = got.iter().zip(&want).fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        println!("train.final.pcs_F_{v}: max abs {err:.3e} (scale {scale:.3})");
        assert!(err <= 1e-4 * scale);
    }
    let cot: Vec<f32> =
        [0, 1].iter().flat_map(|v| grads.f32(&format!("dloss.final.pcs_F_{v}")).unwrap().data).collect();
    let cot = Tensor::from_vec(cot, f.dims(), f.device()).unwrap();
    let g = (f * cot).unwrap().sum_all().unwrap().backward().unwrap();
    let mut worst = (0f64, String::new());
    let mut n = 0;
    for (name, var) in params.vars() {
        let key = format!("grad.{name}");
        if !grads.contains(&key) {
            assert!(name.ends_with("kernel_points") || name.contains("running_"), "{name} has no recorded gradient");
            continue;
        }
        let want = grads.f32(&key).unwrap().data;
        let got: Vec<f32> = g.get(&var).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let err = got.iter().zip(&want).map(|(a, b)| ((a - b) as f64).powi(2)).sum::<f64>().sqrt();
        let norm = want.iter().map(|b| (*b as f64).powi(2)).sum::<f64>().sqrt();
        n += 1;
        if BN_CANCELLED.contains(&name.as_str()) {
            let max = got.iter().fold(0f32, |m, x| m.max(x.abs()));
            assert!(max < 1e-5, "{name}: a BN-cancelled bias has gradient {max}");
            continue;
        }
        let rel = err / norm.max(1e-30);
        if rel > worst.0 {
            worst = (rel, name.clone());
        }
        assert!(rel < 1e-4, "{name}: gradient relative L2 error {rel:.3e}");
    }
    println!("{n} parameter gradients; worst relative L2 error {:.3e} ({})", worst.0, worst.1);
    assert_eq!(n, 115);
    // The running statistics after the step (both views, in order).
    let updates = ctx.bn_updates.borrow();
    assert_eq!(updates.len(), 22 * 2, "22 BatchNorms x (mean, var), each after both views");
    let mut last = std::collections::BTreeMap::new();
    for (name, t) in updates.iter() {
        last.insert(name.clone(), t.clone());
    }
    let mut worst = 0f32;
    for (name, t) in &last {
        let want = grads.f32(&format!("step1.{name}")).unwrap().data;
        let got: Vec<f32> = t.to_vec1().unwrap();
        let err = got.iter().zip(&want).fold(0f32, |m, (a, b)| m.max((a - b).abs() / b.abs().max(1e-3)));
        worst = worst.max(err);
    }
    println!("{} running statistics; worst relative error {worst:.3e}", last.len());
    assert!(worst < 1e-4);
}
