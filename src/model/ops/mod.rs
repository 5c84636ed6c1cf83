//! Custom candle ops with analytic backward passes, for what candle 0.11 lacks or gets wrong on
//! the CPU (shared/spec/candle-notes.md): neighbour gathers and reductions, bilinear
//! up-sampling, im2col and Winograd convolution, dense layers (with candle matmul's bits but
//! no serial zeroing), norms, biases and activations (fused where one op can replace two or
//! three with the same bits), and parallel transposes and concatenations. Every
//! kernel is generic over f32 and f64, so that each op's gradient test runs in f64 against
//! central differences (`gradcheck`).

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

/// A three-argument kernel; all arguments share one float type.
pub(crate) trait Kernel3 {
    fn run<T: Real>(&self, a: (&[T], &Shape), b: (&[T], &Shape), c: (&[T], &Shape)) -> Result<(Vec<T>, Shape)>;
}

/// A `len`-long output made in parallel: chunk t (`chunk` values, at least 1; the last may
/// be shorter) is zeroed and handed to f(t, chunk). Zeroing inside the task, instead of a
/// `vec![0; len]` up front, spreads it over the threads and leaves the chunk in cache for f:
/// the serial memset of large outputs was ~8 % of a features run (docs/BENCHMARKS.md).
pub(crate) fn par_zeroed<T: Real>(len: usize, chunk: usize, f: impl Fn(usize, &mut [T]) + Sync) -> Vec<T> {
    par_zeroed_with(len, chunk, || (), |_, t, c| f(t, c))
}

/// [`par_zeroed`] with per-worker scratch from `init` (rayon's `for_each_init`).
pub(crate) fn par_zeroed_with<T: Real, S>(
    len: usize,
    chunk: usize,
    init: impl Fn() -> S + Sync + Send,
    f: impl Fn(&mut S, usize, &mut [T]) + Sync,
) -> Vec<T> {
    use rayon::prelude::*;
    use std::mem::MaybeUninit;
    let mut v: Vec<T> = Vec::with_capacity(len);
    v.spare_capacity_mut()[..len].par_chunks_mut(chunk.max(1)).enumerate().for_each_init(init, |s, (t, c)| {
        c.fill(MaybeUninit::new(T::zero()));
        // SAFETY: every element of c was initialised just above; MaybeUninit<T> has T's layout.
        f(s, t, unsafe { &mut *(c as *mut [MaybeUninit<T>] as *mut [T]) });
    });
    // SAFETY: the chunks cover 0..len and each was initialised (a panic in f unwinds past
    // this, leaving the length 0).
    unsafe { v.set_len(len) };
    v
}

/// A read-only strided matrix: element (r, c) at data[r rs + c cs].
#[derive(Clone, Copy)]
pub(crate) struct Mat<'a, T> {
    pub data: &'a [T],
    pub rs: usize,
    pub cs: usize,
}

impl<T> Mat<'_, T> {
    /// Whether a non-empty rows x cols matrix lies inside the slice.
    pub fn fits(&self, rows: usize, cols: usize) -> bool {
        rows > 0 && cols > 0 && (rows - 1) * self.rs + (cols - 1) * self.cs < self.data.len()
    }
}

/// gemm's threading for a product on its own: the pool's threads, which follow `--jobs`
/// (candle's count reads /proc and /sys on every call and ignores it). gemm does not split
/// k across threads, so the bits do not depend on the count.
pub(crate) fn gemm_par() -> gemm::Parallelism {
    match rayon::current_num_threads() {
        1 => gemm::Parallelism::None,
        n => gemm::Parallelism::Rayon(n),
    }
}

/// dst[m, n] (row stride `rs`, unit column stride) = a[m, k] b[k, n], plus dst when `acc`:
/// the gemm crate's call, alpha and beta 1 (gemm takes alpha as 0 without `acc`, so dst is
/// then only written, never read).
///
/// # Safety
/// dst must hold every element of the m x n result and alias neither operand; a and b must
/// fit their slices ([`Mat::fits`]); with `acc` every result element must be initialised.
pub(crate) unsafe fn gemm_to<T: Real>(
    dst: *mut T,
    rs: usize,
    acc: bool,
    a: Mat<T>,
    b: Mat<T>,
    (m, n, k): (usize, usize, usize),
    par: gemm::Parallelism,
) {
    // SAFETY: the caller's contract; T is f32 or f64, which gemm supports.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            rs as isize,
            acc,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            T::one(),
            T::one(),
            false,
            false,
            false,
            par,
        )
    }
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

pub(crate) fn fwd3<K: Kernel3>(k: &K, args: [(&CpuStorage, &Layout); 3]) -> Result<(CpuStorage, Shape)> {
    let [(s1, l1), (s2, l2), (s3, l3)] = args;
    match (s1, s2, s3) {
        (CpuStorage::F32(_), CpuStorage::F32(_), CpuStorage::F32(_)) => k
            .run(
                (slice::<f32>(s1, l1)?, l1.shape()),
                (slice::<f32>(s2, l2)?, l2.shape()),
                (slice::<f32>(s3, l3)?, l3.shape()),
            )
            .map(|(v, sh)| (CpuStorage::F32(v), sh)),
        (CpuStorage::F64(_), CpuStorage::F64(_), CpuStorage::F64(_)) => k
            .run(
                (slice::<f64>(s1, l1)?, l1.shape()),
                (slice::<f64>(s2, l2)?, l2.shape()),
                (slice::<f64>(s3, l3)?, l3.shape()),
            )
            .map(|(v, sh)| (CpuStorage::F64(v), sh)),
        _ => bail!("custom op: arguments must all be f32 or all f64, got {:?}", [s1.dtype(), s2.dtype(), s3.dtype()]),
    }
}

/// `CustomOp3::cpu_fwd` for a [`Kernel3`]: the trait's signature, written once.
macro_rules! cpu_fwd3 {
    () => {
        fn cpu_fwd(
            &self,
            s1: &candle_core::CpuStorage,
            l1: &candle_core::Layout,
            s2: &candle_core::CpuStorage,
            l2: &candle_core::Layout,
            s3: &candle_core::CpuStorage,
            l3: &candle_core::Layout,
        ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
            super::fwd3(self, [(s1, l1), (s2, l2), (s3, l3)])
        }
    };
}

pub mod act;
pub mod bilinear;
pub mod conv;
pub mod gather;
#[cfg(test)]
pub(crate) mod gradcheck;
pub mod layout;
pub mod linear;
pub mod linear_cat;
pub mod norm;

#[cfg(test)]
mod tests {
    /// Every chunk arrives zeroed, the last one short, and the output holds what f wrote.
    #[test]
    fn par_zeroed_hands_out_zeroed_chunks_covering_the_output() {
        let v: Vec<f64> = super::par_zeroed(10, 4, |t, c| {
            assert!(c.iter().all(|&x| x == 0.0), "chunk {t} not zeroed");
            assert_eq!(c.len(), if t == 2 { 2 } else { 4 }, "chunk {t}");
            for (i, x) in c.iter_mut().enumerate() {
                *x = (t * 4 + i) as f64;
            }
        });
        assert_eq!(v, (0..10).map(|i| i as f64).collect::<Vec<_>>());
        assert!(super::par_zeroed::<f32>(0, 4, |_, _| panic!("no chunk of an empty output")).is_empty());
    }
}
