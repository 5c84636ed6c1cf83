//! Parity with recorded reference passes (a directory laid out like shared/golden/: weights in
//! `pointmbf_weights.safetensors`, each case a `<case>_io.safetensors` with optional
//! `<case>_stages` / `<case>_detail` files): run the network on the recorded index tables and
//! compare every recorded tensor it produces.

use super::batch::{from_golden, NetBatch};
use super::net::PointMbf;
use super::params::Params;
use super::{BnMode, Ctx, NetConfig};
use crate::error::{Error, Result};
use crate::io::tensors::TensorFile;
use candle_core::{DType, Tensor};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Agreement of one recorded tensor.
#[derive(Clone, Debug)]
pub struct Diff {
    pub name: String,
    pub shape: Vec<usize>,
    pub max_abs: f64,
    /// max_abs relative to the recorded tensor's largest magnitude.
    pub rel: f64,
}

/// The default tolerance: max abs difference <= 1e-4 of the tensor's scale.
pub const TOLERANCE: f64 = 1e-4;

pub fn weights_path(dir: &Path) -> PathBuf {
    dir.join("pointmbf_weights.safetensors")
}

/// Cases of a golden directory: `<case>_io.safetensors` files holding a full input.
pub fn cases(dir: &Path) -> Result<Vec<String>> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
        let name = e.map_err(|e| Error::io(dir, e))?.file_name().to_string_lossy().to_string();
        if let Some(case) = name.strip_suffix("_io.safetensors") {
            out.push(case.to_string());
        }
    }
    out.sort();
    Ok(out)
}

fn to_err(path: &Path) -> impl Fn(candle_core::Error) -> Error + '_ {
    move |e| Error::format(path, e.to_string())
}

/// Runs the recorded case with the given weights and BN mode; returns what was recorded.
pub fn run_case(weights: &Path, io: &TensorFile, io_path: &Path, bn: BnMode) -> Result<BTreeMap<String, Tensor>> {
    let batch: NetBatch = from_golden(io, io)?;
    let params = Params::from_file(weights)?;
    let net = PointMbf::new(&NetConfig::default(), &params.var_builder(DType::F32)).map_err(to_err(weights))?;
    let ctx = Ctx::recording(bn);
    net.forward(&batch, &ctx).map_err(to_err(io_path))?;
    Ok(ctx.recorded())
}

/// Our tensor for a recorded name: the same name, or for per-view names (`..._0`, `..._1`)
/// that view's slot of the stacked tensor.
fn ours(rec: &BTreeMap<String, Tensor>, name: &str) -> Option<Tensor> {
    if let Some(t) = rec.get(name) {
        return Some(t.clone());
    }
    let (base, v) = name.rsplit_once('_')?;
    let v: usize = v.parse().ok()?;
    rec.get(base)?.narrow(0, v, 1).ok()
}

fn compare(name: &str, got: &Tensor, want: &crate::io::tensors::Tensor<f32>) -> Option<Diff> {
    let g: Vec<f32> = got.flatten_all().ok()?.to_dtype(DType::F32).ok()?.to_vec1().ok()?;
    if g.len() != want.data.len() {
        return Some(Diff {
            name: name.to_string(),
            shape: want.shape.clone(),
            max_abs: f64::INFINITY,
            rel: f64::INFINITY,
        });
    }
    let scale = want.data.iter().fold(0f64, |m, &x| m.max((x as f64).abs())).max(1e-30);
    let max_abs = g.iter().zip(&want.data).fold(0f64, |m, (&a, &b)| m.max(((a - b) as f64).abs()));
    let max_abs = if g.iter().any(|x| !x.is_finite()) { f64::INFINITY } else { max_abs };
    Some(Diff { name: name.to_string(), shape: want.shape.clone(), max_abs, rel: max_abs / scale })
}

/// Every recorded network tensor of a case, against our forward pass on its tables: eval-mode
/// tensors, and the `trainbn.final.*` ones against a batch-statistics pass.
pub fn check_case(dir: &Path, case: &str) -> Result<Vec<Diff>> {
    let io_path = dir.join(format!("{case}_io.safetensors"));
    let io = TensorFile::open(&io_path)?;
    if !io.contains("input.rgb_0") {
        return Err(Error::format(&io_path, "no `input.rgb_0`: not a forward case (an overlay?)"));
    }
    let weights = weights_path(dir);
    let mut files = vec![io_path.clone()];
    for extra in ["stages", "detail"] {
        let p = dir.join(format!("{case}_{extra}.safetensors"));
        if p.exists() {
            files.push(p);
        }
    }
    let eval = run_case(&weights, &io, &io_path, BnMode::Eval)?;
    let batch_bn = run_case(&weights, &io, &io_path, BnMode::Batch)?;
    let mut out = Vec::new();
    for p in &files {
        let f = TensorFile::open(p)?;
        for name in f.names() {
            let (rec, key) = match name.strip_prefix("trainbn.") {
                Some(rest) => (&batch_bn, rest),
                None => (&eval, name.as_str()),
            };
            if let Some(got) = ours(rec, key) {
                if let Some(d) = compare(&name, &got, &f.f32(&name)?) {
                    out.push(d);
                }
            }
        }
    }
    Ok(out)
}
