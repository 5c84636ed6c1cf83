//! Swapping the last two dims of a [S, A, B] tensor in parallel: the fusions' moves between
//! NCHW maps and pixel rows. candle's strided copy does this one element at a time on one
//! thread (about 2 % of a features run).

use super::{fwd1, par_zeroed, Kernel1, Real};
use candle_core::{bail, CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};

/// Output rows (of A values each) per parallel task: the task reads its input in runs of up
/// to this many consecutive values of a row of B.
const ROWS: usize = 32;

/// [S, A, B] -> [S, B, A]; its backward is the same op with A and B swapped.
struct SwapLast;

impl Kernel1 for SwapLast {
    fn run<T: Real>(&self, x: &[T], shape: &Shape) -> Result<(Vec<T>, Shape)> {
        let &[s, a, b] = shape.dims() else { bail!("swap_last: expected [S, A, B], got {:?}", shape.dims()) };
        let out = par_zeroed(s * a * b, ROWS * a, |t, o| {
            // Output row r is (plane, column) = divmod(t ROWS + r, B); it reads x[plane, :, column].
            let mut base = [0usize; ROWS];
            let rows = o.len() / a;
            for (r, at) in base[..rows].iter_mut().enumerate() {
                let g = t * ROWS + r;
                *at = g / b * a * b + g % b;
            }
            for ai in 0..a {
                for (r, &at) in base[..rows].iter().enumerate() {
                    o[r * a + ai] = x[at + ai * b];
                }
            }
        });
        Ok((out, Shape::from((s, b, a))))
    }
}

impl CustomOp1 for SwapLast {
    fn name(&self) -> &'static str {
        "swap_last"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        fwd1(self, s, l)
    }
    fn bwd(&self, _arg: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(g.contiguous()?.apply_op1(SwapLast)?))
    }
}

/// x [S, A, B] as [S, B, A], contiguous (`transpose(1, 2)` then `contiguous`); f32 or f64.
pub fn swap_last(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(SwapLast)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::ops::gradcheck::{check, uniform};

    /// Against candle's transpose, with planes whose B is no multiple of a task's rows (tasks
    /// straddle planes), and the gradient.
    #[test]
    fn equals_the_transpose_across_task_and_plane_boundaries() {
        for dims in [[3, 5, 7], [2, 64, 45], [1, 1, 100], [4, 33, 1]] {
            let x = uniform(&dims, -1.0, 1.0, 5);
            let want: Vec<f64> = x.transpose(1, 2).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            let got = swap_last(&x).unwrap();
            assert_eq!(got.dims(), &[dims[0], dims[2], dims[1]]);
            assert_eq!(got.flatten_all().unwrap().to_vec1::<f64>().unwrap(), want, "{dims:?}");
        }
        check(&[uniform(&[2, 6, 37], -1.0, 1.0, 9)], |t| swap_last(&t[0]), 30, 1e-6);
    }
}
