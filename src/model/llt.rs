//! Table 2's "Visual (LLT)": the visual branch of LLT (Wang et al., ECCV 2022, "Improving
//! RGB-D point cloud registration by learning multi-scale local linear transformation"),
//! which the paper names only. Our reading, from LLT's paper and the forward pass of its
//! released encoder (DCNEncoder in LLT:GAVE/models/backbones.py, whose forward runs two of
//! the four dilated stages it defines):
//! - the image stays at full resolution: a 3x3 conv + BN + ReLU to 64 channels, then two
//!   dilated stages (dilation 1, then 2), each conv + BN + ReLU, conv, and a 3x3 max pool
//!   of stride 1;
//! - the depth map gives a gate g in [0, 1] per pixel (conv, BN, ReLU, conv, sigmoid) and,
//!   through three stride-2 convs, 768 channels at 1/8 resolution, refined for each stage by
//!   BN + ReLU + 1x1 conv;
//! - after each stage, those channels (sigmoid, up-sampled to full resolution) are read as
//!   3 depth bins of 16 matrices 4x4 per pixel; the bins are mixed by triangular weights of
//!   3 g, the identity is added, and each matrix maps its group of 4 channels (channel
//!   a 16 + j, a = 0..4, for group j): the "local linear transformation";
//! - the two transformed stages are averaged; a 1x1 conv + BN gives the 32-d descriptor.
//!
//! Where we differ: the up-sampling is nearest (LLT's is bilinear; the bin weights still vary
//! per pixel), and the BatchNorms are affine (LLT's have no affine parameters but the
//! outermost ones). Variable paths follow LLT's module names under `llt.`.

use super::fusion::image_rows;
use super::visual::{BatchNorm, Conv2d, ConvBlock, ConvInit};
use super::Ctx;
use crate::kernels::activation::leaky_relu;
use crate::kernels::gather::gather_max;
use crate::kernels::layout::swap_last;
use candle_core::{DType, Result, Tensor};
use candle_nn::VarBuilder;
use std::sync::Arc;

const WIDTH: usize = 64;
/// Depth bins, the side of each per-pixel matrix, and the depth path's channels at 1/8.
const BINS: usize = 3;
const SIDE: usize = 4;
const DEPTH_CH: usize = BINS * SIDE * WIDTH;

/// One dilated stage and its depth-predicted transform.
struct Stage {
    conv1: Conv2d,
    bn: BatchNorm,
    conv2: Conv2d,
    dbn: BatchNorm,
    dmap: Conv2d,
    dilation: usize,
}

pub struct Llt {
    inconv: ConvBlock,
    gate: (Conv2d, BatchNorm, Conv2d),
    depth: [(Conv2d, BatchNorm); 2],
    depth_out: Conv2d,
    stages: [Stage; 2],
    outconv: ConvBlock,
}

impl Stage {
    fn new(k: usize, dilation: usize, vb: &VarBuilder) -> Result<Stage> {
        let (l, d) = (vb.pp(format!("layer{k}")), vb.pp(format!("dlayer{k}")));
        Ok(Stage {
            conv1: Conv2d::new(WIDTH, WIDTH, 3, 1, true, ConvInit::Default, &l.pp(0))?,
            bn: BatchNorm::new(WIDTH, &l.pp(1))?,
            conv2: Conv2d::new(WIDTH, WIDTH, 3, 1, true, ConvInit::Default, &l.pp(3))?,
            dbn: BatchNorm::new(DEPTH_CH, &d.pp(0))?,
            dmap: Conv2d::new(DEPTH_CH, DEPTH_CH, 1, 1, true, ConvInit::Default, &d.pp(2))?,
            dilation,
        })
    }

    /// The stage's image output and its refined depth channels.
    fn forward(&self, x: &Tensor, d: &Tensor, ctx: &Ctx) -> Result<(Tensor, Tensor)> {
        let y = self.conv1.forward_bn_dilated(x, &self.bn, Some(0.0), self.dilation, ctx)?;
        let y = max_pool3(&self.conv2.forward_dilated(&y, self.dilation)?)?;
        let d = self.dmap.forward(&self.dbn.forward(d, Some(0.0), ctx)?)?;
        Ok((y, d))
    }
}

impl Llt {
    pub fn new(vb: &VarBuilder) -> Result<Self> {
        let vb = vb.pp("llt");
        let (g, d) = (vb.pp("gconv"), vb.pp("dconv"));
        let conv =
            |cin, cout, k, stride, vb: &VarBuilder| Conv2d::new(cin, cout, k, stride, true, ConvInit::Default, vb);
        Ok(Llt {
            inconv: ConvBlock::new(3, WIDTH, 3, true, &vb.pp("inconv"))?,
            gate: (conv(1, 3, 3, 1, &g.pp(0))?, BatchNorm::new(3, &g.pp(1))?, conv(3, 1, 3, 1, &g.pp(3))?),
            depth: [
                (conv(1, 32, 3, 2, &d.pp(0))?, BatchNorm::new(32, &d.pp(1))?),
                (conv(32, 256, 3, 2, &d.pp(3))?, BatchNorm::new(256, &d.pp(4))?),
            ],
            depth_out: conv(256, DEPTH_CH, 3, 2, &d.pp(6))?,
            stages: [Stage::new(1, 1, &vb)?, Stage::new(2, 2, &vb)?],
            outconv: ConvBlock::new(WIDTH, super::net::FEAT_DIM, 1, false, &vb.pp("outconv"))?,
        })
    }

    /// Descriptors [S, 32, H, W] of colour [S, 3, H, W] and depth [S, 1, H, W] (H, W
    /// multiples of 8).
    pub fn forward(&self, rgb: &Tensor, depth: &Tensor, ctx: &Ctx) -> Result<Tensor> {
        let (_, _, h, w) = rgb.dims4()?;
        if h % 8 != 0 || w % 8 != 0 {
            candle_core::bail!("LLT's depth path works at 1/8: {h}x{w} is not a multiple of 8");
        }
        let (g1, gbn, g2) = &self.gate;
        let gate = candle_nn::ops::sigmoid(&g2.forward(&g1.forward_bn(depth, gbn, Some(0.0), ctx)?)?)?;
        let mut d = depth.clone();
        for (c, bn) in &self.depth {
            d = c.forward_bn(&d, bn, Some(0.0), ctx)?;
        }
        let mut d = self.depth_out.forward(&d)?;
        let mut x = self.inconv.forward(rgb, ctx)?;
        let mut sum: Option<Tensor> = None;
        for (k, stage) in self.stages.iter().enumerate() {
            (x, d) = stage.forward(&x, &d, ctx)?;
            let t = transform(&x, &d, &gate)?;
            ctx.record(&format!("llt.stage{k}"), &t);
            sum = Some(match sum {
                Some(s) => (s + t)?,
                None => t,
            });
        }
        let mean = (sum.expect("two stages") / self.stages.len() as f64)?;
        self.outconv.forward(&mean, ctx)
    }
}

/// The local linear transformation of x [S, 64, H, W] by depth channels d [S, 768, H/8, W/8]
/// and the gate g [S, 1, H, W] (see the module's notes).
fn transform(x: &Tensor, d: &Tensor, gate: &Tensor) -> Result<Tensor> {
    let (s, c, h, w) = x.dims4()?;
    let groups = c / SIDE;
    let m = candle_nn::ops::sigmoid(d)?.upsample_nearest2d(h, w)?.reshape((s, BINS, SIDE * SIDE * groups, h, w))?;
    // Bin b weighs 1 - |b - 3 g|, clipped at 0.
    let at = (gate * BINS as f64)?;
    let bins = Tensor::arange(0u32, BINS as u32, x.device())?.to_dtype(x.dtype())?.reshape((1, BINS, 1, 1))?;
    let weights = leaky_relu(&(1.0 - at.broadcast_sub(&bins)?.abs()?)?, 0.0)?.unsqueeze(2)?;
    let mix = m.broadcast_mul(&weights)?.sum(1)?.reshape((s, SIDE, SIDE, groups, h, w))?;
    let eye = Tensor::eye(SIDE, DType::F64, x.device())?.to_dtype(x.dtype())?.reshape((1, SIDE, SIDE, 1, 1, 1))?;
    let mat = mix.broadcast_add(&eye)?;
    let y = mat.broadcast_mul(&x.reshape((s, 1, SIDE, groups, h, w))?)?.sum(2)?;
    y.reshape((s, c, h, w))
}

/// A 3x3 max pool of stride 1 whose border neighbours outside the image are left out (as
/// torch's -inf padding does): each pixel's 9 neighbours, the pixel itself standing in for
/// the missing ones, through the gather max (candle's pooling has no such backward).
fn max_pool3(x: &Tensor) -> Result<Tensor> {
    let (s, c, h, w) = x.dims4()?;
    let mut idx = Vec::with_capacity(s * h * w * 9);
    for v in 0..s {
        for y in 0..h {
            for xx in 0..w {
                for (dy, dx) in (-1i64..=1).flat_map(|dy| (-1i64..=1).map(move |dx| (dy, dx))) {
                    let (ny, nx) = (y as i64 + dy, xx as i64 + dx);
                    let inside = ny >= 0 && nx >= 0 && ny < h as i64 && nx < w as i64;
                    let (ny, nx) = if inside { (ny as usize, nx as usize) } else { (y, xx) };
                    idx.push(((v * h + ny) * w + nx) as u32);
                }
            }
        }
    }
    let pooled = gather_max(&image_rows(x)?, &Arc::new(idx), 9)?;
    swap_last(&pooled, (s, h * w, c), (s, c, h, w))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::gradcheck::{check, uniform};
    use crate::model::params::Params;
    use crate::model::BnMode;

    #[test]
    fn max_pool_takes_the_neighbourhood_maximum_inside_the_image() {
        // One view, one channel, 3x3: every value negative, so zero padding would show.
        let x =
            Tensor::from_vec((1..=9).map(|v| -(v as f64)).collect::<Vec<_>>(), (1, 1, 3, 3), &candle_core::Device::Cpu)
                .unwrap();
        let y: Vec<f64> = max_pool3(&x).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(y, [-1.0, -1.0, -2.0, -1.0, -1.0, -2.0, -4.0, -4.0, -5.0]);
    }

    #[test]
    fn the_transform_is_the_identity_plus_the_mixed_bins_and_gradients_match_differences() {
        // Depth channels that saturate the sigmoid at 0 leave x unchanged.
        let x = uniform(&[2, 64, 8, 8], -1.0, 1.0, 1);
        let (g, off) = (
            uniform(&[2, 1, 8, 8], 0.0, 1.0, 2),
            (Tensor::ones((2, DEPTH_CH, 1, 1), DType::F64, x.device()).unwrap() * -60.0).unwrap(),
        );
        let same = transform(&x, &off, &g).unwrap();
        let diff = (same - &x).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f64>().unwrap();
        assert!(diff < 1e-20, "{diff}");
        // A gate at bin 1 exactly picks bin 1: only that bin's matrices act.
        let d = uniform(&[2, DEPTH_CH, 1, 1], -2.0, 2.0, 3);
        let third = (Tensor::ones((2, 1, 8, 8), DType::F64, x.device()).unwrap() / 3.0).unwrap();
        let saturated = Tensor::full(-60.0, (2, 256, 1, 1), x.device()).unwrap();
        let masked = Tensor::cat(&[&saturated, &d.narrow(1, 256, 256).unwrap(), &saturated], 1).unwrap();
        let a = transform(&x, &d, &third).unwrap();
        let b = transform(&x, &masked, &third).unwrap();
        let diff = (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f64>().unwrap();
        assert!(diff < 1e-12, "bins other than 1 leaked in: {diff}");
        check(&[x, d, g], |t| transform(&t[0], &t[1], &t[2]), 25, 1e-5);
    }

    #[test]
    fn dilated_convolution_and_pool_gradients_match_differences() {
        let vb = Params::seeded(2).var_builder(DType::F64);
        let conv = Conv2d::new(3, 4, 3, 1, true, ConvInit::Default, &vb.pp("c")).unwrap();
        check(&[uniform(&[2, 3, 6, 6], -1.0, 1.0, 4)], |t| conv.forward_dilated(&t[0], 2), 25, 1e-5);
        check(&[uniform(&[2, 3, 5, 4], -1.0, 1.0, 5)], |t| max_pool3(&t[0]), 25, 1e-5);
    }

    #[test]
    fn forward_gives_descriptors_at_full_resolution() {
        let llt = Llt::new(&Params::seeded(3).var_builder(DType::F32)).unwrap();
        let rgb = uniform(&[2, 3, 16, 16], -1.0, 1.0, 6).to_dtype(DType::F32).unwrap();
        let depth = uniform(&[2, 1, 16, 16], 0.5, 4.0, 7).to_dtype(DType::F32).unwrap();
        let f = llt.forward(&rgb, &depth, &Ctx::inference(BnMode::Batch)).unwrap();
        assert_eq!(f.dims(), &[2, 32, 16, 16]);
        assert!(llt
            .forward(&rgb.narrow(2, 0, 12).unwrap(), &depth.narrow(2, 0, 12).unwrap(), &Ctx::training())
            .is_err());
    }
}
