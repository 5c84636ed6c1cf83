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
        let tensors = candle_core::safetensors::load(path, &Device::Cpu)
            .map_err(|e| crate::error::Error::format(path, format!("cannot read weights: {e}")))?;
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

    pub fn var_builder(self: &Arc<Params>, dtype: DType) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(Backend(self.clone())), dtype, Device::Cpu)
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

struct Backend(Arc<Params>);

impl candle_nn::var_builder::SimpleBackend for Backend {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, _dev: &Device) -> Result<Tensor> {
        if let Some(v) = self.0.var(name) {
            if v.shape() != &s {
                candle_core::bail!("tensor `{name}` is {:?}, asked for {:?}", v.dims(), s.dims());
            }
            return Ok(v.as_tensor().clone());
        }
        let t = self.0.create(&s, name, &h, dtype)?;
        let v = Var::from_tensor(&t)?;
        let out = v.as_tensor().clone();
        self.0.vars.lock().expect("params lock").insert(name.to_string(), v);
        Ok(out)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, _dev: &Device) -> Result<Tensor> {
        match (&self.0.source, self.0.var(name)) {
            (_, Some(v)) => Ok(v.as_tensor().clone()),
            (Source::Tensors(ts), None) => ts
                .get(name)
                .ok_or_else(|| candle_core::Error::CannotFindTensor { path: name.to_string() })?
                .to_dtype(dtype),
            (Source::Seeded(_), None) => Err(candle_core::Error::CannotFindTensor { path: name.to_string() }),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.0.var(name).is_some() || matches!(&self.0.source, Source::Tensors(ts) if ts.contains_key(name))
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
