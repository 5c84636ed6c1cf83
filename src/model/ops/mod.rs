//! Custom candle ops with analytic backward passes, for what candle 0.11 lacks or gets wrong on
//! the CPU (shared/spec/candle-notes.md): neighbour gathers and reductions, bilinear
//! up-sampling, im2col convolution. Every kernel is generic over f32 and f64, so that each
//! op's gradient test runs in f64 against central differences (`gradcheck`).

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, Layout, Result, Shape, WithDType};

/// The float types the kernels run on.
pub trait Real: WithDType + num_traits::Float + std::iter::Sum {}
impl Real for f32 {}
impl Real for f64 {}

/// The values of a contiguous CPU argument.
pub(crate) fn slice<'a, T: WithDType>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [T]> {
    let data = s.as_slice::<T>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => bail!("custom op: argument is not contiguous (call .contiguous() first)"),
    }
}

/// A one-argument kernel, run on f32 or f64 storage.
pub(crate) trait Kernel1 {
    fn run<T: Real>(&self, x: &[T], shape: &Shape) -> Result<(Vec<T>, Shape)>;
}

/// A two-argument kernel; both arguments share one float type.
pub(crate) trait Kernel2 {
    fn run<T: Real>(&self, a: &[T], sa: &Shape, b: &[T], sb: &Shape) -> Result<(Vec<T>, Shape)>;
}

pub(crate) fn fwd1<K: Kernel1>(k: &K, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
    match s {
        CpuStorage::F32(_) => k.run(slice::<f32>(s, l)?, l.shape()).map(|(v, sh)| (CpuStorage::F32(v), sh)),
        CpuStorage::F64(_) => k.run(slice::<f64>(s, l)?, l.shape()).map(|(v, sh)| (CpuStorage::F64(v), sh)),
        _ => bail!("custom op: only f32 and f64 are supported, got {:?}", s.dtype()),
    }
}

pub(crate) fn fwd2<K: Kernel2>(
    k: &K,
    s1: &CpuStorage,
    l1: &Layout,
    s2: &CpuStorage,
    l2: &Layout,
) -> Result<(CpuStorage, Shape)> {
    match (s1, s2) {
        (CpuStorage::F32(_), CpuStorage::F32(_)) => k
            .run(slice::<f32>(s1, l1)?, l1.shape(), slice::<f32>(s2, l2)?, l2.shape())
            .map(|(v, sh)| (CpuStorage::F32(v), sh)),
        (CpuStorage::F64(_), CpuStorage::F64(_)) => k
            .run(slice::<f64>(s1, l1)?, l1.shape(), slice::<f64>(s2, l2)?, l2.shape())
            .map(|(v, sh)| (CpuStorage::F64(v), sh)),
        _ => bail!("custom op: arguments must both be f32 or both f64, got {:?}/{:?}", s1.dtype(), s2.dtype()),
    }
}

pub mod act;
pub mod bilinear;
pub mod conv;
pub mod gather;
#[cfg(test)]
pub(crate) mod gradcheck;
pub mod norm;
