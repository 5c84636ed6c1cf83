//! Bidirectional fusion (reference.md 3.3). Both directions read the stage's pre-fusion
//! features; the caller adds (or, without the residual, substitutes) their outputs.

use super::batch::{Level, Table};
use super::kpconv::{Linear, Unary};
use super::visual::{BatchNorm, Conv2d, ConvInit};
use super::Ctx;
use crate::kernels::activation::leaky_relu;
use crate::kernels::gather::{gather_max, gather_rows};
use crate::kernels::layout::swap_last;
use crate::kernels::linear_cat::{linear_cat, Arrange};
use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

/// [S, C, H, W] -> [S H W, C] (slot-major pixel rows, as the cross-modal tables index them);
/// f32 or f64, as every op of the network.
pub fn image_rows(x: &Tensor) -> Result<Tensor> {
    let (s, c, h, w) = x.dims4()?;
    swap_last(x, (s, c, h * w), (s * h * w, c))
}

/// Geometric -> visual: gather each pixel's nearest point feature, unary to the image
/// width, concat with the image feature, 1x1 conv + BN + ReLU (the concatenation left implicit).
pub struct G2v {
    unary: Unary,
    conv: Conv2d,
    bn: BatchNorm,
}

impl G2v {
    pub fn new(c_img: usize, c_pt: usize, vb: &VarBuilder) -> Result<Self> {
        Ok(G2v {
            unary: Unary::new(c_pt, c_img, true, &vb.pp(0))?,
            conv: Conv2d::new(2 * c_img, c_img, 1, 1, true, ConvInit::Default, &vb.pp("1.0"))?,
            bn: BatchNorm::new(c_img, &vb.pp("1.1"))?,
        })
    }

    pub fn forward(&self, feat_p: &Tensor, feat_i: &Tensor, lv: &Level, ctx: &Ctx, tag: &str) -> Result<Tensor> {
        let mapped = self.unary.forward(&gather_rows(feat_p, &lv.p2i)?)?;
        ctx.record(&format!("{tag}.p2i.unary"), &mapped);
        // The 1x1 conv of [image, mapped], reading the pixel rows as they are.
        let fused = self.conv.forward_bn_by(&self.bn, Some(0.0), None, ctx, |w, _| {
            linear_cat(feat_i, &mapped, &w.flatten_from(1)?, Arrange::Planes)
        })?;
        ctx.record(&format!("{tag}.p2i.fused"), &fused);
        Ok(fused)
    }
}

/// Visual -> geometric: max over each point's K image neighbours, unary to the point width,
/// concat with the point feature, unary.
pub struct V2g {
    unary: Unary,
    fuse: Unary,
}

impl V2g {
    pub fn new(c_img: usize, c_pt: usize, vb: &VarBuilder) -> Result<Self> {
        Ok(V2g { unary: Unary::new(c_img, c_pt, true, &vb.pp(0))?, fuse: Unary::new(2 * c_pt, c_pt, true, &vb.pp(1))? })
    }

    pub fn forward(&self, feat_p: &Tensor, feat_i: &Tensor, i2p: &Table, ctx: &Ctx, tag: &str) -> Result<Tensor> {
        let pooled = gather_max(&image_rows(feat_i)?, &i2p.idx, i2p.width)?;
        ctx.record(&format!("{tag}.i2p.maxpool"), &pooled);
        let mapped = self.unary.forward(&pooled)?;
        ctx.record(&format!("{tag}.i2p.unary"), &mapped);
        let fused = self.fuse.forward_cat(feat_p, &mapped)?;
        ctx.record(&format!("{tag}.i2p.fused"), &fused);
        Ok(fused)
    }
}

/// Width of [`CrossAttention`]'s single head.
const ATT_DIM: usize = 64;

/// Trans (Table 2): cross-attention from the image into the points, our reading of
/// DeepFusion's LearnableAlign (Li et al., CVPR 2022; the paper names it only). Each point's
/// feature is the query; its K image neighbours (V2G's table) give the keys and values, all
/// through learned projections; a softmax over the neighbours (empty slots masked) weighs
/// the values, the result is projected to the point width, concatenated with the point
/// feature and fused by a unary, as V2G fuses its max-pooled neighbours.
pub struct CrossAttention {
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
    fuse: Unary,
}

impl CrossAttention {
    pub fn new(c_img: usize, c_pt: usize, vb: &VarBuilder) -> Result<Self> {
        Ok(CrossAttention {
            q: Linear::new(c_pt, ATT_DIM, false, &vb.pp("q"))?,
            k: Linear::new(c_img, ATT_DIM, false, &vb.pp("k"))?,
            v: Linear::new(c_img, ATT_DIM, false, &vb.pp("v"))?,
            out: Linear::new(ATT_DIM, c_pt, true, &vb.pp("out"))?,
            fuse: Unary::new(2 * c_pt, c_pt, true, &vb.pp("fuse"))?,
        })
    }

    pub fn forward(&self, feat_p: &Tensor, feat_i: &Tensor, i2p: &Table, ctx: &Ctx, tag: &str) -> Result<Tensor> {
        let rows = image_rows(feat_i)?;
        let (n, k, m) = (i2p.rows(), i2p.width, rows.dim(0)?);
        // Empty slots hold the shadow index m: they read zeros and get no weight.
        let near = gather_rows(&rows, &i2p.idx)?;
        let keys = self.k.forward(&near)?.reshape((n, k, ATT_DIM))?;
        let values = self.v.forward(&near)?.reshape((n, k, ATT_DIM))?;
        let query = self.q.forward(feat_p)?.reshape((n, 1, ATT_DIM))?;
        let scores = (keys.broadcast_mul(&query)?.sum(2)? / (ATT_DIM as f64).sqrt())?;
        let empty: Vec<f32> = i2p.idx.iter().map(|&j| if j as usize >= m { -1e4 } else { 0.0 }).collect();
        let empty = Tensor::from_vec(empty, (n, k), feat_p.device())?.to_dtype(scores.dtype())?;
        let weights = candle_nn::ops::softmax(&(scores + empty)?, 1)?;
        ctx.record(&format!("{tag}.att.weights"), &weights);
        let attended = weights.unsqueeze(2)?.broadcast_mul(&values)?.sum(1)?;
        let fused = self.fuse.forward_cat(feat_p, &self.out.forward(&attended)?)?;
        ctx.record(&format!("{tag}.att.fused"), &fused);
        Ok(fused)
    }
}

/// DF (Table 2): DenseFusion's pixel-wise fusion (Wang et al., CVPR 2019; the paper names it
/// only) in place of the final concat + Linear. Our reading: each pixel's image and point
/// descriptors are concatenated and lifted by shared MLPs (64 -> 128 -> 256, ReLU); the
/// 256-wide features are averaged over every pixel of both views of the pair into one global
/// feature, appended to each pixel's 128-wide feature; a last shared MLP (384 -> 128 -> 32)
/// gives the descriptor.
pub struct DenseFusion {
    lift1: Linear,
    lift2: Linear,
    out1: Linear,
    out2: Linear,
}

impl DenseFusion {
    pub fn new(dim: usize, vb: &VarBuilder) -> Result<Self> {
        Ok(DenseFusion {
            lift1: Linear::new(2 * dim, 128, true, &vb.pp("lift.0"))?,
            lift2: Linear::new(128, 256, true, &vb.pp("lift.1"))?,
            out1: Linear::new(128 + 256, 128, true, &vb.pp("out.0"))?,
            out2: Linear::new(128, dim, true, &vb.pp("out.1"))?,
        })
    }

    /// img [S, dim, H, W] planes and pix [S H W, dim] rows of S views, view b and S/2 + b a
    /// pair (as `NetBatch` stacks them); [S H W, dim] rows.
    pub fn forward(&self, img: &Tensor, pix: &Tensor, ctx: &Ctx) -> Result<Tensor> {
        let views = img.dim(0)?;
        if views % 2 != 0 {
            candle_core::bail!("DF pools over pairs of views; the batch holds {views}");
        }
        let h1 = leaky_relu(&self.lift1.forward_cat(img, pix)?, 0.0)?;
        let h2 = leaky_relu(&self.lift2.forward(&h1)?, 0.0)?;
        let (hw, c) = (h2.dim(0)? / views, h2.dim(1)?);
        let shape = (2, views / 2, hw, c);
        let global = h2.reshape(shape)?.mean_keepdim(2)?.mean_keepdim(0)?;
        ctx.record("final.df.global", &global);
        let global = global.broadcast_as(shape)?.reshape((views * hw, c))?;
        self.out2.forward(&leaky_relu(&self.out1.forward_cat(&h1, &global)?, 0.0)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::gradcheck::{check, uniform};
    use crate::model::params::Params;
    use crate::model::BnMode;
    use candle_core::DType;
    use std::sync::Arc;

    fn builder(seed: u64) -> VarBuilder<'static> {
        Params::seeded(seed).var_builder(DType::F64)
    }

    /// 5 points over 2 views of 3x3 pixels (18 rows, shadow 18): point 3 has no neighbour.
    fn table() -> Table {
        let idx = vec![0, 4, 18, 1, 2, 3, 9, 10, 17, 18, 18, 18, 5, 13, 18];
        Table { idx: Arc::new(idx), width: 3 }
    }

    #[test]
    fn cross_attention_weighs_only_real_neighbours_and_its_gradient_matches_differences() {
        let att = CrossAttention::new(4, 6, &builder(3)).unwrap();
        let (p, i, t) = (uniform(&[5, 6], -1.0, 1.0, 1), uniform(&[2, 4, 3, 3], -1.0, 1.0, 2), table());
        let ctx = Ctx::recording(BnMode::Batch);
        att.forward(&p, &i, &t, &ctx, "s").unwrap();
        let w: Vec<Vec<f64>> = ctx.recorded()["s.att.weights"].to_vec2().unwrap();
        for (r, row) in w.iter().enumerate() {
            let real: Vec<bool> = t.idx[r * 3..r * 3 + 3].iter().map(|&j| j < 18).collect();
            let sum: f64 = row.iter().sum();
            assert!((sum - 1.0).abs() < 1e-9, "row {r} sums to {sum}");
            if real.iter().any(|&x| x) {
                assert!(row.iter().zip(&real).all(|(w, &ok)| ok || *w < 1e-12), "row {r}: {row:?}");
            }
        }
        check(&[p, i], |x| att.forward(&x[0], &x[1], &t, &Ctx::training(), "s"), 25, 1e-5);
    }

    #[test]
    fn dense_fusion_pools_within_each_pair_and_its_gradient_matches_differences() {
        let df = DenseFusion::new(4, &builder(4)).unwrap();
        // Two pairs: views 0 and 2, 1 and 3; 2x2 pixels each.
        let (img, pix) = (uniform(&[4, 4, 2, 2], -1.0, 1.0, 5), uniform(&[16, 4], -1.0, 1.0, 6));
        let ctx = Ctx::training();
        let out = df.forward(&img, &pix, &ctx).unwrap();
        assert_eq!(out.dims(), &[16, 4]);
        // Changing view 3 (pair 1) changes view 1's descriptors, not pair 0's (views 0, 2).
        let rows =
            |t: &Tensor, v: usize| t.narrow(0, 4 * v, 4).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let pix2 = pix.slice_assign(&[12..16, 0..4], &uniform(&[4, 4], -1.0, 1.0, 7)).unwrap();
        let out2 = df.forward(&img, &pix2, &ctx).unwrap();
        assert_eq!((rows(&out, 0), rows(&out, 2)), (rows(&out2, 0), rows(&out2, 2)));
        assert_ne!(rows(&out, 1), rows(&out2, 1));
        assert!(df.forward(&img.narrow(0, 0, 3).unwrap(), &pix.narrow(0, 0, 12).unwrap(), &ctx).is_err());
        check(&[img, pix], |x| df.forward(&x[0], &x[1], &Ctx::training()), 25, 1e-5);
    }
}
