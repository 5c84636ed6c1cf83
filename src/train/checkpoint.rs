//! Checkpoints: every network tensor under its reference name (so `eval --checkpoint` and the
//! reference tooling read them), the Adam moments under `adam.m.` / `adam.v.`, and the run's
//! state as metadata. Written to a temporary file and renamed.

use super::adam::{Adam, AdamConfig};
use crate::error::{Error, Result};
use crate::model::infer::CONFIG_KEY;
use crate::model::NetConfig;
use candle_core::{DType, Device, Tensor, Var};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

const STATE_KEY: &str = "mbf_pipe.train_state";
const M: &str = "adam.m.";
const V: &str = "adam.v.";

/// Where a run stands: enough, with the weights and moments, to continue it exactly (every
/// random draw derives from the seed and the step, so no generator state is needed).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainState {
    /// Optimiser steps taken.
    pub step: u64,
    pub best_val: Option<f64>,
    pub best_step: Option<u64>,
}

fn bytes(t: &Tensor) -> candle_core::Result<Vec<u8>> {
    let v: Vec<f32> = t.flatten_all()?.to_dtype(DType::F32)?.to_vec1()?;
    Ok(v.iter().flat_map(|x| x.to_le_bytes()).collect())
}

pub fn save(path: &Path, vars: &BTreeMap<String, Var>, adam: &Adam, net: &NetConfig, state: &TrainState) -> Result<()> {
    let fail = |e: &dyn std::fmt::Display| Error::format(path, format!("cannot write checkpoint: {e}"));
    let mut data: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for (name, var) in vars {
        data.push((name.clone(), var.dims().to_vec(), bytes(var.as_tensor()).map_err(|e| fail(&e))?));
    }
    for (prefix, moments) in [(M, &adam.m), (V, &adam.v)] {
        for (name, t) in moments {
            data.push((format!("{prefix}{name}"), t.dims().to_vec(), bytes(t).map_err(|e| fail(&e))?));
        }
    }
    let views: Vec<(String, safetensors::tensor::TensorView)> = data
        .iter()
        .map(|(n, s, b)| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b).map(|v| (n.clone(), v))
        })
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| fail(&e))?;
    let mut meta = HashMap::new();
    meta.insert(CONFIG_KEY.to_string(), serde_json::to_string(net).map_err(|e| fail(&e))?);
    meta.insert(STATE_KEY.to_string(), serde_json::to_string(state).map_err(|e| fail(&e))?);
    meta.insert("mbf_pipe.adam".to_string(), serde_json::to_string(&(&adam.cfg, adam.step)).map_err(|e| fail(&e))?);
    let buf = safetensors::tensor::serialize(views, Some(meta)).map_err(|e| fail(&e))?;
    crate::io::write_bytes_atomic(path, &sorted_metadata(buf).map_err(|e| fail(&e))?)
}

/// safetensors writes its metadata in HashMap order, which changes from process to process:
/// the header is rewritten with sorted keys, so that the same run gives the same bytes. The
/// text keeps its length (only entries move), and readers locate tensors by their offsets,
/// not by their order. The explicit sort keeps the metadata sorted even if serde_json's
/// `preserve_order` were enabled; its default map sorts every object anyway.
fn sorted_metadata(mut buf: Vec<u8>) -> std::result::Result<Vec<u8>, String> {
    let n = buf.get(..8).map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")) as usize);
    let n = n.filter(|&n| 8 + n <= buf.len()).ok_or("truncated header")?;
    let mut header: serde_json::Value = serde_json::from_slice(&buf[8..8 + n]).map_err(|e| e.to_string())?;
    if let Some(serde_json::Value::Object(m)) = header.get_mut("__metadata__") {
        let sorted: BTreeMap<String, serde_json::Value> = std::mem::take(m).into_iter().collect();
        *m = sorted.into_iter().collect();
    }
    let text = serde_json::to_string(&header).map_err(|e| e.to_string())?;
    if text.len() > n {
        return Err(format!("rewritten header is {} bytes, the original {n}", text.len()));
    }
    buf[8..8 + text.len()].copy_from_slice(text.as_bytes());
    buf[8 + text.len()..8 + n].fill(b' ');
    Ok(buf)
}

/// A checkpoint's network tensors (by reference name), Adam state and run state.
pub struct Loaded {
    pub tensors: HashMap<String, Tensor>,
    pub adam: Adam,
    pub net: NetConfig,
    pub state: TrainState,
}

pub fn load(path: &Path) -> Result<Loaded> {
    let bad = |what: String| Error::format(path, what);
    let buf = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let (_, header) =
        safetensors::SafeTensors::read_metadata(&buf).map_err(|e| bad(format!("not a safetensors file: {e}")))?;
    let meta = header.metadata().clone().unwrap_or_default();
    let get = |k: &str| meta.get(k).ok_or_else(|| bad(format!("not a training checkpoint (no `{k}` metadata)")));
    let net: NetConfig = serde_json::from_str(get(CONFIG_KEY)?).map_err(|e| bad(e.to_string()))?;
    let state: TrainState = serde_json::from_str(get(STATE_KEY)?).map_err(|e| bad(e.to_string()))?;
    let (cfg, step): (AdamConfig, u64) = serde_json::from_str(get("mbf_pipe.adam")?).map_err(|e| bad(e.to_string()))?;
    let all = candle_core::safetensors::load_buffer(&buf, &Device::Cpu).map_err(|e| bad(e.to_string()))?;
    let mut adam = Adam::new(cfg);
    adam.step = step;
    let mut tensors = HashMap::new();
    for (name, t) in all {
        if let Some(n) = name.strip_prefix(M) {
            adam.m.insert(n.to_string(), t);
        } else if let Some(n) = name.strip_prefix(V) {
            adam.v.insert(n.to_string(), t);
        } else {
            tensors.insert(name, t);
        }
    }
    Ok(Loaded { tensors, adam, net, state })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_same_state_gives_the_same_bytes_and_loads_back() {
        let dir = tempfile::tempdir().unwrap();
        let w = Var::from_vec(vec![1f32, -2.0, 3.5], 3, &Device::Cpu).unwrap();
        let vars: BTreeMap<String, Var> = [("a.weight".to_string(), w)].into_iter().collect();
        let adam = Adam::new(AdamConfig::default());
        let state = TrainState { step: 7, best_val: Some(0.25), best_step: Some(5) };
        // Each save builds a new metadata HashMap, with its own random order.
        let files: Vec<Vec<u8>> = (0..6)
            .map(|i| {
                let p = dir.path().join(format!("c{i}.safetensors"));
                save(&p, &vars, &adam, &NetConfig::default(), &state).unwrap();
                std::fs::read(p).unwrap()
            })
            .collect();
        assert!(files.iter().all(|f| *f == files[0]), "bytes differ between saves");
        let head = String::from_utf8_lossy(&files[0][8..]).into_owned();
        let at = |k: &str| head.find(k).unwrap();
        assert!(at("mbf_pipe.adam") < at(CONFIG_KEY) && at(CONFIG_KEY) < at(STATE_KEY), "sorted keys");
        let back = load(&dir.path().join("c0.safetensors")).unwrap();
        assert_eq!(back.state, state);
        assert_eq!(back.tensors["a.weight"].to_vec1::<f32>().unwrap(), vec![1.0, -2.0, 3.5]);
    }
}
