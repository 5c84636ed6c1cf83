//! Where the network's tensors come from: reference-named safetensors (the golden weights, a
//! converted official checkpoint, our own checkpoints) or a seeded initialisation, held as
//! candle `Var`s so that the trainer can differentiate and update them by name.

use crate::io::Fnv;
use crate::rng::Rng;
use candle_core::{DType, Device, Result, Shape, Tensor, Var};
use candle_nn::{Init, VarBuilder};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::{Arc, Mutex};

/// Names ending so are KPConv kernel dispositions: a request for one carries its radius as
/// `Init::Const(radius)` so that a seeded initialisation can build it.
pub const KERNEL_POINTS: &str = "kernel_points";

enum Source {
    Tensors(HashMap<String, Tensor>),
    Seeded(u64),
}

/// The store behind a model's VarBuilder: every tensor the model asked for, by full name.
pub struct Params {
    vars: Mutex<BTreeMap<String, Var>>,
    source: Source,
}

impl Params {
    /// Tensors read from a safetensors file with the reference's state_dict names.
    pub fn from_file(path: &Path) -> crate::error::Result<Arc<Params>> {
        let bad = |what: String| crate::error::Error::format(path, what);
        let tensors =
            candle_core::safetensors::load(path, &Device::Cpu).map_err(|e| bad(format!("cannot read weights: {e}")))?;
        // A diverged or damaged file: refused here, not met later as NaN descriptors.
        let mut names: Vec<&String> = tensors.keys().collect();
        names.sort();
        for name in names {
            let finite = tensors[name]
                .to_dtype(DType::F32)
                .and_then(|t| t.flatten_all()?.to_vec1::<f32>())
                .map_err(|e| bad(format!("tensor `{name}`: {e}")))?
                .iter()
                .all(|x| x.is_finite());
            if !finite {
                return Err(bad(format!("tensor `{name}` holds NaN or infinite values")));
            }
        }
        Ok(Self::from_tensors(tensors))
    }

    pub fn from_tensors(tensors: HashMap<String, Tensor>) -> Arc<Params> {
        Arc::new(Params { vars: Mutex::new(BTreeMap::new()), source: Source::Tensors(tensors) })
    }

    /// PyTorch's default initialisation for each layer, drawn from our seeded generator (one
    /// stream per tensor name, so the values do not depend on construction order).
    pub fn seeded(seed: u64) -> Arc<Params> {
        Arc::new(Params { vars: Mutex::new(BTreeMap::new()), source: Source::Seeded(seed) })
    }

    /// A builder of trainable tensors: each is a variable, so ops on them build the graph.
    pub fn var_builder(self: &Arc<Params>, dtype: DType) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(Backend { params: self.clone(), frozen: false }), dtype, Device::Cpu)
    }

    /// A builder for inference: the same tensors, detached, so that no op records a graph and
    /// each intermediate is freed as soon as the forward moves past it (with variables, the
    /// whole forward stays alive until its output is dropped). The detached tensors share the
    /// variables' storage, and a network built from them keeps values derived from them (its
    /// conv layers' folded weights and transforms): do not train these params while it lives.
    pub fn frozen_builder(self: &Arc<Params>, dtype: DType) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(Backend { params: self.clone(), frozen: true }), dtype, Device::Cpu)
    }

    /// Every tensor the model holds, by name (sorted).
    pub fn vars(&self) -> BTreeMap<String, Var> {
        self.vars.lock().expect("params lock").clone()
    }

    pub fn var(&self, name: &str) -> Option<Var> {
        self.vars.lock().expect("params lock").get(name).cloned()
    }

    fn create(&self, shape: &Shape, name: &str, hint: &Init, dtype: DType) -> Result<Tensor> {
        match &self.source {
            Source::Tensors(ts) => {
                let t = ts.get(name).ok_or_else(|| candle_core::Error::CannotFindTensor { path: name.to_string() })?;
                if t.shape() != shape {
                    candle_core::bail!("tensor `{name}` is {:?}, the model needs {:?}", t.dims(), shape.dims());
                }
                t.to_dtype(dtype)
            }
            Source::Seeded(seed) => {
                let mut h = Fnv::default();
                h.bytes(name.as_bytes());
                let mut rng = Rng::derive(*seed, h.value());
                let n = shape.elem_count();
                let v: Vec<f64> = if name.ends_with(KERNEL_POINTS) {
                    let Init::Const(radius) = hint else { candle_core::bail!("`{name}` needs its radius") };
                    kernel_disposition(n / 3, *radius, &mut rng)?
                } else {
                    match *hint {
                        Init::Const(c) => vec![c; n],
                        Init::Uniform { lo, up } => (0..n).map(|_| rng.range(lo, up)).collect(),
                        Init::Randn { mean, stdev } => (0..n).map(|_| mean + stdev * rng.normal()).collect(),
                        Init::Kaiming { .. } => candle_core::bail!("`{name}`: give explicit bounds, not Kaiming"),
                    }
                };
                Tensor::from_vec(v, shape, &Device::Cpu)?.to_dtype(dtype)
            }
        }
    }
}

struct Backend {
    params: Arc<Params>,
    frozen: bool,
}

impl Backend {
    fn out(&self, v: &Var) -> Tensor {
        match self.frozen {
            true => v.as_tensor().detach(),
            false => v.as_tensor().clone(),
        }
    }
}

impl candle_nn::var_builder::SimpleBackend for Backend {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, _dev: &Device) -> Result<Tensor> {
        if let Some(v) = self.params.var(name) {
            if v.shape() != &s {
                candle_core::bail!("tensor `{name}` is {:?}, asked for {:?}", v.dims(), s.dims());
            }
            return Ok(self.out(&v));
        }
        let t = self.params.create(&s, name, &h, dtype)?;
        let v = Var::from_tensor(&t)?;
        let out = self.out(&v);
        self.params.vars.lock().expect("params lock").insert(name.to_string(), v);
        Ok(out)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, _dev: &Device) -> Result<Tensor> {
        match (&self.params.source, self.params.var(name)) {
            (_, Some(v)) => Ok(self.out(&v)),
            (Source::Tensors(ts), None) => ts
                .get(name)
                .ok_or_else(|| candle_core::Error::CannotFindTensor { path: name.to_string() })?
                .to_dtype(dtype),
            (Source::Seeded(_), None) => Err(candle_core::Error::CannotFindTensor { path: name.to_string() }),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.params.var(name).is_some() || matches!(&self.params.source, Source::Tensors(ts) if ts.contains_key(name))
    }
}

/// KPConv's "center" disposition for a fresh network: one point at the origin and the others
/// spread over a sphere of radius 0.66 (the reference loads an optimised layout from a .ply we do
/// not ship; here a Fibonacci sphere), rotated randomly about z, jittered by N(0, 0.01) and
/// scaled by the layer radius, as the reference's load_kernels does.
fn kernel_disposition(m: usize, radius: f64, rng: &mut Rng) -> Result<Vec<f64>> {
    if m < 2 {
        candle_core::bail!("a kernel disposition needs at least 2 points, got {m}");
    }
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    let theta = rng.range(0.0, 2.0 * std::f64::consts::PI);
    let (s, c) = theta.sin_cos();
    let mut out = vec![0.0; 3];
    let k = m - 1;
    for i in 0..k {
        let z = 1.0 - 2.0 * (i as f64 + 0.5) / k as f64;
        let rxy = (1.0 - z * z).sqrt();
        let (y, x) = (golden * i as f64).sin_cos();
        let p = [0.66 * rxy * x, 0.66 * rxy * y, 0.66 * z];
        out.extend([c * p[0] - s * p[1], s * p[0] + c * p[1], p[2]]);
    }
    for v in &mut out {
        *v = (*v + 0.01 * rng.normal()) * radius;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_with_nan_or_inf_are_refused_naming_file_and_tensor() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("w.safetensors");
        for (bad, value) in [(false, 1.0f32), (true, f32::NAN), (true, f32::INFINITY)] {
            let t = Tensor::new(&[0.5f32, value], &Device::Cpu).unwrap();
            let ok = Tensor::new(&[1f32], &Device::Cpu).unwrap();
            let map: HashMap<String, Tensor> = [("b.weight".to_string(), t), ("a.bias".to_string(), ok)].into();
            candle_core::safetensors::save(&map, &path).unwrap();
            match Params::from_file(&path) {
                Ok(_) => assert!(!bad),
                Err(e) => {
                    let e = e.to_string();
                    assert!(bad && e.contains("w.safetensors") && e.contains("`b.weight`"), "{e}");
                }
            }
        }
    }

    /// Frozen tensors are the trainable ones' values, and ops on them record no graph (so an
    /// inference forward frees each intermediate as it goes); trainable ones do record.
    #[test]
    fn frozen_builder_gives_the_same_values_without_a_graph() {
        let params = Params::seeded(5);
        let shape = (3, 4);
        let hint = Init::Uniform { lo: -1.0, up: 1.0 };
        let w = params.var_builder(DType::F32).get_with_hints(shape, "a.weight", hint).unwrap();
        let f = params.frozen_builder(DType::F32).get_with_hints(shape, "a.weight", hint).unwrap();
        assert_eq!(w.to_vec2::<f32>().unwrap(), f.to_vec2::<f32>().unwrap());
        assert!((&w * 2.0).unwrap().track_op());
        assert!(!(&f * 2.0).unwrap().track_op());
        // A tensor asked for first through the frozen builder is still registered for training.
        params.frozen_builder(DType::F32).get_with_hints(2, "b.bias", hint).unwrap();
        assert!(params.var("b.bias").is_some());
    }
}
