//! Bilinear x2 up-sampling with align_corners=True on [S, C, H, W] (candle's has no backward,
//! and two interpolation-matrix products are slow for many small planes). Each output pixel
//! blends four input taps; the backward scatters the gradient back along the same taps.

use super::{fwd1, par_zeroed, Kernel1, Real};
use candle_core::{bail, CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};

/// Per output index along one axis: the two input taps and the weight of the second.
fn taps(n: usize) -> Vec<(usize, usize, f64)> {
    let m = 2 * n;
    (0..m)
        .map(|i| {
            let src = if m > 1 { i as f64 * (n - 1) as f64 / (m - 1) as f64 } else { 0.0 };
            let i0 = (src.floor() as usize).min(n - 1);
            (i0, (i0 + 1).min(n - 1), src - i0 as f64)
        })
        .collect()
}

fn dims(shape: &Shape) -> Result<(usize, usize, usize)> {
    match shape.dims() {
        &[s, c, h, w] => Ok((s * c, h, w)),
        d => bail!("bilinear x2: expected [S, C, H, W], got {d:?}"),
    }
}

struct Up2;
struct Up2Bwd {
    h: usize,
    w: usize,
}

impl Kernel1 for Up2 {
    fn run<T: Real>(&self, x: &[T], shape: &Shape) -> Result<(Vec<T>, Shape)> {
        let (planes, h, w) = dims(shape)?;
        let (th, tw) = (taps(h), taps(w));
        let out = par_zeroed(planes * 4 * h * w, 4 * h * w, |plane, o| {
            let p = &x[plane * h * w..][..h * w];
            for (i, &(r0, r1, ly)) in th.iter().enumerate() {
                let (ly, hy) = (T::from_f64(ly), T::from_f64(1.0 - ly));
                for (j, &(c0, c1, lx)) in tw.iter().enumerate() {
                    let (lx, hx) = (T::from_f64(lx), T::from_f64(1.0 - lx));
                    let top = hx * p[r0 * w + c0] + lx * p[r0 * w + c1];
                    let bottom = hx * p[r1 * w + c0] + lx * p[r1 * w + c1];
                    o[i * 2 * w + j] = hy * top + ly * bottom;
                }
            }
        });
        let d = shape.dims();
        Ok((out, Shape::from((d[0], d[1], 2 * h, 2 * w))))
    }
}

impl Kernel1 for Up2Bwd {
    fn run<T: Real>(&self, g: &[T], shape: &Shape) -> Result<(Vec<T>, Shape)> {
        let (h, w) = (self.h, self.w);
        let (planes, _, _) = dims(shape)?;
        let (th, tw) = (taps(h), taps(w));
        let dx = par_zeroed(planes * h * w, h * w, |plane, d| {
            let gp = &g[plane * 4 * h * w..][..4 * h * w];
            for (i, &(r0, r1, ly)) in th.iter().enumerate() {
                let (ly, hy) = (T::from_f64(ly), T::from_f64(1.0 - ly));
                for (j, &(c0, c1, lx)) in tw.iter().enumerate() {
                    let (lx, hx) = (T::from_f64(lx), T::from_f64(1.0 - lx));
                    let v = gp[i * 2 * w + j];
                    d[r0 * w + c0] += hy * hx * v;
                    d[r0 * w + c1] += hy * lx * v;
                    d[r1 * w + c0] += ly * hx * v;
                    d[r1 * w + c1] += ly * lx * v;
                }
            }
        });
        let dd = shape.dims();
        Ok((dx, Shape::from((dd[0], dd[1], h, w))))
    }
}

impl CustomOp1 for Up2Bwd {
    fn name(&self) -> &'static str {
        "upsample_bilinear2x_bwd"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        fwd1(self, s, l)
    }
}

impl CustomOp1 for Up2 {
    fn name(&self) -> &'static str {
        "upsample_bilinear2x"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        fwd1(self, s, l)
    }
    fn bwd(&self, arg: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let (_, _, h, w) = arg.dims4()?;
        Ok(Some(g.contiguous()?.apply_op1_no_bwd(&Up2Bwd { h, w })?))
    }
}

/// [S, C, H, W] -> [S, C, 2H, 2W], bilinear with align_corners=True.
pub fn upsample_bilinear2x(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Up2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::ops::gradcheck::{check, uniform};

    #[test]
    fn corners_are_kept_midpoints_interpolate_and_the_gradient_is_the_transpose() {
        // 1 x 1 x 2 x 2 -> 4 x 4: align_corners maps output 0 and 3 to the input corners,
        // output 1 to input position 1/3.
        let x = Tensor::new(&[[[[0.0f64, 3.0], [6.0, 9.0]]]], &candle_core::Device::Cpu).unwrap();
        let y: Vec<Vec<f64>> =
            upsample_bilinear2x(&x).unwrap().squeeze(0).unwrap().squeeze(0).unwrap().to_vec2().unwrap();
        assert_eq!(y[0][0], 0.0);
        assert_eq!(y[3][3], 9.0);
        assert!((y[0][1] - 1.0).abs() < 1e-12 && (y[1][0] - 2.0).abs() < 1e-12 && (y[1][1] - 3.0).abs() < 1e-12);
        check(&[uniform(&[2, 3, 5, 4], -1.0, 1.0, 8)], |t| upsample_bilinear2x(&t[0]), 30, 1e-6);
    }
}
