//! The PointMBF network (reference.md section 3) in candle: a struct per block built from a
//! VarBuilder whose paths are the reference's state_dict keys.

pub mod batch;
pub mod config;
pub mod fusion;
pub mod infer;
pub mod kpconv;
pub mod llt;
pub mod net;
pub mod params;
pub mod visual;

pub use config::{BnMode, NetConfig};

use candle_core::Tensor;
use std::cell::RefCell;
use std::collections::BTreeMap;

/// What one forward pass does besides computing: the BatchNorm mode, whether it trains
/// (queuing running-statistics updates), and an optional record of intermediates by the
/// golden files' names.
pub struct Ctx {
    pub bn: BnMode,
    pub training: bool,
    /// Views per pair: BatchNorm batch statistics are taken per view group.
    pub views_per_pair: usize,
    record: Option<RefCell<BTreeMap<String, Tensor>>>,
    /// When profiling: the time each named intermediate became ready (ops are eager) and the
    /// heap bytes live then (`crate::alloc`).
    times: Option<RefCell<Vec<(String, std::time::Instant, usize)>>>,
    pub bn_updates: RefCell<Vec<(String, Tensor)>>,
}

impl Ctx {
    pub fn inference(bn: BnMode) -> Self {
        Ctx { bn, training: false, views_per_pair: 2, record: None, times: None, bn_updates: RefCell::new(Vec::new()) }
    }

    pub fn training() -> Self {
        Ctx { training: true, ..Ctx::inference(BnMode::Batch) }
    }

    /// Inference that keeps every named intermediate.
    pub fn recording(bn: BnMode) -> Self {
        Ctx { record: Some(RefCell::new(BTreeMap::new())), ..Ctx::inference(bn) }
    }

    /// The same context, also noting when each stage ends and the heap then (`bench`).
    pub fn profiled(self) -> Self {
        let start = vec![("start".to_string(), std::time::Instant::now(), crate::alloc::live())];
        Ctx { times: Some(RefCell::new(start)), ..self }
    }

    /// Per named intermediate, in forward order: milliseconds since the previous one, and the
    /// heap bytes it and everything kept before it hold (live bytes then minus at the start).
    pub fn stages(&self) -> Vec<(String, f64, isize)> {
        let Some(t) = &self.times else { return Vec::new() };
        let t = t.borrow();
        let base = t[0].2 as isize;
        t.windows(2).map(|w| (w[1].0.clone(), (w[1].1 - w[0].1).as_secs_f64() * 1e3, w[1].2 as isize - base)).collect()
    }

    pub fn record(&self, name: &str, t: &Tensor) {
        if let Some(times) = &self.times {
            times.borrow_mut().push((name.to_string(), std::time::Instant::now(), crate::alloc::live()));
        }
        if let Some(r) = &self.record {
            r.borrow_mut().insert(name.to_string(), t.clone());
        }
    }

    pub fn recorded(&self) -> BTreeMap<String, Tensor> {
        self.record.as_ref().map(|r| r.borrow().clone()).unwrap_or_default()
    }
}
