//! The visual branch (reference.md 3.1): a ResNet18 encoder without max pooling and a
//! bilinear U-Net decoder, on the stacked views [S, C, H, W].

use super::{BnMode, Ctx};
use crate::kernels::activation::{leaky_relu, prelu};
use crate::kernels::bilinear::upsample_bilinear2x_cat;
use crate::kernels::conv::{conv2d, conv2d_prepared, Prepared};
use crate::kernels::kept;
use crate::kernels::norm::{batch_norm_train, channel_bias, channel_bias_act};
use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{Init, VarBuilder};
use std::sync::{Arc, OnceLock};

/// 2-D convolution weights (+ optional bias), PyTorch layout [out, in, kh, kw].
pub struct Conv2d {
    w: Tensor,
    b: Option<Tensor>,
    stride: usize,
    pad: usize,
    /// For a layer of constants (a frozen builder's, for inference; none of its tensors a
    /// variable): its eval-mode weights and shift, BatchNorm folded in, and their conv
    /// transform, kept from the first eval pass (see `Params::frozen_builder`).
    frozen: Option<Frozen>,
}

#[derive(Default)]
struct Frozen {
    /// The folded weights and shift, and the name of the norm folded in: with any other norm
    /// (a caller's mistake) the layer folds afresh and keeps nothing.
    eval: OnceLock<(String, Tensor, Tensor)>,
    prepared: Arc<Prepared>,
}

/// y, then a leaky ReLU of slope `act` if given.
fn with_act(y: Tensor, act: Option<f64>) -> Result<Tensor> {
    match act {
        Some(s) => leaky_relu(&y, s),
        None => Ok(y),
    }
}

/// How a conv layer was initialised in the reference: torchvision's ResNet layers use
/// kaiming_normal(fan_out, relu), everything else PyTorch's default U(+-1/sqrt(fan_in)).
#[derive(Clone, Copy)]
pub enum ConvInit {
    ResNet,
    Default,
}

impl Conv2d {
    pub fn new(
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        bias: bool,
        init: ConvInit,
        vb: &VarBuilder,
    ) -> Result<Self> {
        let fan_in = (cin * k * k) as f64;
        let hint = match init {
            ConvInit::ResNet => Init::Randn { mean: 0.0, stdev: (2.0 / (cout * k * k) as f64).sqrt() },
            ConvInit::Default => Init::Uniform { lo: -fan_in.powf(-0.5), up: fan_in.powf(-0.5) },
        };
        let w = vb.get_with_hints((cout, cin, k, k), "weight", hint)?;
        let b = match bias {
            true => Some(vb.get_with_hints(
                cout,
                "bias",
                Init::Uniform { lo: -fan_in.powf(-0.5), up: fan_in.powf(-0.5) },
            )?),
            false => None,
        };
        let frozen = (!w.is_variable() && b.as_ref().is_none_or(|b| !b.is_variable())).then(Frozen::default);
        Ok(Conv2d { w, b, stride, pad: k / 2, frozen })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.biased(conv2d(x, &self.w, self.stride, self.pad)?)
    }

    fn biased(&self, y: Tensor) -> Result<Tensor> {
        match &self.b {
            Some(b) => channel_bias(&y, b),
            None => Ok(y),
        }
    }

    /// This conv, then `bn`, then a leaky ReLU of slope `act` if given (0: ReLU). With
    /// running statistics the norm is an affine map per channel: its scale goes into the
    /// weights and its shift into the bias, so that the output is passed over once (the bias)
    /// instead of twice or, with a conv bias, three times.
    pub fn forward_bn(&self, x: &Tensor, bn: &BatchNorm, act: Option<f64>, ctx: &Ctx) -> Result<Tensor> {
        self.forward_bn_by(bn, act, None, ctx, |w, p| conv2d_prepared(x, w, self.stride, self.pad, p))
    }

    /// act(bn(conv x) + r): a ResNet block's join (with running statistics in the same pass
    /// as the folded norm's shift).
    pub fn forward_bn_add(&self, x: &Tensor, bn: &BatchNorm, r: &Tensor, act: f64, ctx: &Ctx) -> Result<Tensor> {
        self.forward_bn_by(bn, Some(act), Some(r), ctx, |w, p| conv2d_prepared(x, w, self.stride, self.pad, p))
    }

    /// This layer's convolution of x by weights w with dilation d (the padding scaled alike,
    /// so the size is kept); candle's own convolution where d > 1 (LLT's dilated stages:
    /// `llt`'s tests check its gradient).
    fn conv_dilated(&self, x: &Tensor, w: &Tensor, d: usize) -> Result<Tensor> {
        match d {
            1 => conv2d(x, w, self.stride, self.pad),
            _ => x.conv2d(w, self.pad * d, self.stride, d, 1),
        }
    }

    pub fn forward_dilated(&self, x: &Tensor, d: usize) -> Result<Tensor> {
        self.biased(self.conv_dilated(x, &self.w, d)?)
    }

    /// [`Conv2d::forward_bn`] with dilation d.
    pub fn forward_bn_dilated(
        &self,
        x: &Tensor,
        bn: &BatchNorm,
        act: Option<f64>,
        d: usize,
        ctx: &Ctx,
    ) -> Result<Tensor> {
        self.forward_bn_by(bn, act, None, ctx, |w, _| self.conv_dilated(x, w, d))
    }

    /// [`Conv2d::forward_bn`] with the convolution done by `conv` on the weights it is given
    /// (this layer's, or BN-scaled ones: for a 1x1 conv of a concatenation never built) and,
    /// for a frozen layer in eval mode, the place to keep their transform; the residual r,
    /// when given, added before the activation.
    pub(crate) fn forward_bn_by(
        &self,
        bn: &BatchNorm,
        act: Option<f64>,
        r: Option<&Tensor>,
        ctx: &Ctx,
        conv: impl Fn(&Tensor, Option<&Arc<Prepared>>) -> Result<Tensor>,
    ) -> Result<Tensor> {
        match ctx.bn {
            BnMode::Eval => {
                let fold = || -> Result<(Tensor, Tensor)> {
                    let (scale, shift) = bn.eval_affine()?;
                    let w = self.w.broadcast_mul(&scale.reshape(((), 1, 1, 1))?)?;
                    let shift = match &self.b {
                        Some(b) => ((b * &scale)? + shift)?,
                        None => shift,
                    };
                    Ok((w, shift))
                };
                let mut keeps = None;
                if let Some(f) = self.frozen.as_ref().filter(|_| bn.is_frozen()) {
                    let (name, w, shift) = kept(&f.eval, || fold().map(|(w, shift)| (bn.name.clone(), w, shift)))?;
                    keeps = (*name == bn.name).then(|| ((w.clone(), shift.clone()), &f.prepared));
                }
                let ((w, shift), prepared) = match keeps {
                    Some((ws, p)) => (ws, Some(p)),
                    None => (fold()?, None),
                };
                channel_bias_act(&conv(&w, prepared)?, &shift, r, act)
            }
            BnMode::Batch => {
                let y = self.biased(conv(&self.w, None)?)?;
                match (r, act) {
                    (Some(_), None) => candle_core::bail!("a residual join needs its activation"),
                    _ => bn.forward_batch(&y, r, act, ctx),
                }
            }
        }
    }
}

/// BatchNorm2d. In batch mode the statistics are taken per view group (the reference runs
/// each view's [B, C, H, W] tensor through the branch on its own), and the running
/// statistics updates are queued on the context in view order.
pub struct BatchNorm {
    name: String,
    weight: Tensor,
    bias: Tensor,
    mean: Tensor,
    var: Tensor,
}

const BN_EPS: f64 = 1e-5;
const BN_MOMENTUM: f64 = 0.1;

impl BatchNorm {
    pub fn new(c: usize, vb: &VarBuilder) -> Result<Self> {
        Ok(BatchNorm {
            name: vb.prefix(),
            weight: vb.get_with_hints(c, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(c, "bias", Init::Const(0.0))?,
            mean: vb.get_with_hints(c, "running_mean", Init::Const(0.0))?.detach(),
            var: vb.get_with_hints(c, "running_var", Init::Const(1.0))?.detach(),
        })
    }

    /// Whether its parameters are constants (see [`Conv2d`]'s `frozen`).
    fn is_frozen(&self) -> bool {
        !self.weight.is_variable() && !self.bias.is_variable()
    }

    /// Eval mode's per-channel scale and shift: y = x scale + shift.
    fn eval_affine(&self) -> Result<(Tensor, Tensor)> {
        let scale = (&self.weight / (&self.var + BN_EPS)?.sqrt()?)?;
        let shift = (&self.bias - (&self.mean * &scale)?)?;
        Ok((scale, shift))
    }

    /// The norm, then a leaky ReLU of slope `act` if given (in batch mode one fused op).
    pub fn forward(&self, x: &Tensor, act: Option<f64>, ctx: &Ctx) -> Result<Tensor> {
        let c = x.dim(1)?;
        let per = |t: &Tensor| t.reshape((1, c, 1, 1));
        match ctx.bn {
            BnMode::Eval => {
                let (scale, shift) = self.eval_affine()?;
                let y = x.broadcast_mul(&per(&scale)?)?.broadcast_add(&per(&shift)?)?;
                with_act(y, act)
            }
            BnMode::Batch => self.forward_batch(x, None, act, ctx),
        }
    }

    /// With batch statistics: act(bn(x) + r), r given, as one node ([`batch_norm_train`]).
    fn forward_batch(&self, x: &Tensor, r: Option<&Tensor>, act: Option<f64>, ctx: &Ctx) -> Result<Tensor> {
        let (s, _, h, w) = x.dims4()?;
        let g = ctx.views_per_pair;
        let (y, mu, var) = batch_norm_train(x, &self.weight, &self.bias, r, g, BN_EPS, act)?;
        if ctx.training {
            // In a distributed step the statistics span every rank's slice, each of s images
            // (the trainer splits batches evenly).
            let n = (s / g * h * w * crate::dist::ranks()) as f64;
            self.queue_running_update(&mu, &var, n, ctx)?;
        }
        Ok(y)
    }

    /// Running statistics after each view group in turn (momentum 0.1, unbiased variance).
    fn queue_running_update(&self, mu: &Tensor, var: &Tensor, n: f64, ctx: &Ctx) -> Result<()> {
        let mu: Vec<Vec<f32>> = mu.to_dtype(DType::F32)?.to_vec2()?;
        let var: Vec<Vec<f32>> = var.to_dtype(DType::F32)?.to_vec2()?;
        let mut m: Vec<f32> = self.mean.to_dtype(DType::F32)?.to_vec1()?;
        let mut v: Vec<f32> = self.var.to_dtype(DType::F32)?.to_vec1()?;
        let unbias = (n / (n - 1.0).max(1.0)) as f32;
        for (gm, gv) in mu.iter().zip(&var) {
            for ch in 0..m.len() {
                m[ch] = (1.0 - BN_MOMENTUM as f32) * m[ch] + BN_MOMENTUM as f32 * gm[ch];
                v[ch] = (1.0 - BN_MOMENTUM as f32) * v[ch] + BN_MOMENTUM as f32 * gv[ch] * unbias;
            }
        }
        let dev = Device::Cpu;
        let mut q = ctx.bn_updates.borrow_mut();
        q.push((format!("{}.running_mean", self.name), Tensor::new(m, &dev)?));
        q.push((format!("{}.running_var", self.name), Tensor::new(v, &dev)?));
        Ok(())
    }
}

/// conv + BN (+ ReLU): the reference's ConvBlock (inconv, outconv).
pub struct ConvBlock {
    conv: Conv2d,
    bn: BatchNorm,
    relu: bool,
}

impl ConvBlock {
    pub fn new(cin: usize, cout: usize, k: usize, relu: bool, vb: &VarBuilder) -> Result<Self> {
        Ok(ConvBlock {
            conv: Conv2d::new(cin, cout, k, 1, false, ConvInit::Default, &vb.pp("conv"))?,
            bn: BatchNorm::new(cout, &vb.pp("bn"))?,
            relu,
        })
    }

    pub fn forward(&self, x: &Tensor, ctx: &Ctx) -> Result<Tensor> {
        self.conv.forward_bn(x, &self.bn, self.relu.then_some(0.0), ctx)
    }
}

/// torchvision's BasicBlock.
pub struct BasicBlock {
    conv1: Conv2d,
    bn1: BatchNorm,
    conv2: Conv2d,
    bn2: BatchNorm,
    downsample: Option<(Conv2d, BatchNorm)>,
}

impl BasicBlock {
    pub fn new(cin: usize, cout: usize, stride: usize, vb: &VarBuilder) -> Result<Self> {
        let downsample = match stride != 1 || cin != cout {
            true => Some((
                Conv2d::new(cin, cout, 1, stride, false, ConvInit::ResNet, &vb.pp("downsample.0"))?,
                BatchNorm::new(cout, &vb.pp("downsample.1"))?,
            )),
            false => None,
        };
        Ok(BasicBlock {
            conv1: Conv2d::new(cin, cout, 3, stride, false, ConvInit::ResNet, &vb.pp("conv1"))?,
            bn1: BatchNorm::new(cout, &vb.pp("bn1"))?,
            conv2: Conv2d::new(cout, cout, 3, 1, false, ConvInit::ResNet, &vb.pp("conv2"))?,
            bn2: BatchNorm::new(cout, &vb.pp("bn2"))?,
            downsample,
        })
    }

    pub fn forward(&self, x: &Tensor, ctx: &Ctx) -> Result<Tensor> {
        let y = self.conv1.forward_bn(x, &self.bn1, Some(0.0), ctx)?;
        let short = match &self.downsample {
            Some((conv, bn)) => conv.forward_bn(x, bn, None, ctx)?,
            None => x.clone(),
        };
        self.conv2.forward_bn_add(&y, &self.bn2, &short, 0.0, ctx)
    }
}

/// A ResNet layer: two BasicBlocks, the first possibly strided.
pub struct Layer(Vec<BasicBlock>);

impl Layer {
    pub fn new(cin: usize, cout: usize, stride: usize, vb: &VarBuilder) -> Result<Self> {
        Ok(Layer(vec![BasicBlock::new(cin, cout, stride, &vb.pp(0))?, BasicBlock::new(cout, cout, 1, &vb.pp(1))?]))
    }

    pub fn forward(&self, x: &Tensor, ctx: &Ctx) -> Result<Tensor> {
        self.0.iter().try_fold(x.clone(), |x, b| b.forward(&x, ctx))
    }
}

/// Decoder step: bilinear x2 (align_corners) of the coarse map, concat with the skip, then
/// conv3x3 (bias) + BN + PReLU with one shared slope.
pub struct UpBlock {
    conv: Conv2d,
    bn: BatchNorm,
    slope: Tensor,
}

impl UpBlock {
    pub fn new(cin: usize, cout: usize, vb: &VarBuilder) -> Result<Self> {
        Ok(UpBlock {
            conv: Conv2d::new(cin, cout, 3, 1, true, ConvInit::Default, &vb.pp(0))?,
            bn: BatchNorm::new(cout, &vb.pp(1))?,
            slope: vb.pp(2).get_with_hints(1, "weight", Init::Const(0.25))?,
        })
    }

    /// Returns the interpolated map too (a recorded intermediate of the reference).
    pub fn forward(&self, coarse: &Tensor, skip: &Tensor, ctx: &Ctx) -> Result<(Tensor, Tensor)> {
        let cat = upsample_bilinear2x_cat(coarse, skip)?;
        let y = self.conv.forward_bn(&cat, &self.bn, None, ctx)?;
        Ok((prelu(&y, &self.slope)?, cat.narrow(1, 0, coarse.dim(1)?)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::gradcheck::uniform;
    use crate::model::params::Params;

    /// A BatchNorm's four tensors of `c` channels under `prefix`, drawn with seeds `seed`..`seed + 3`.
    fn norm_params(prefix: &str, c: usize, seed: u64) -> [(String, Tensor); 4] {
        [("weight", 0.5, 2.0), ("bias", -1.0, 1.0), ("running_mean", -1.0, 1.0), ("running_var", 0.1, 3.0)]
            .into_iter()
            .zip(seed..)
            .map(|((name, lo, hi), s)| (format!("{prefix}.{name}"), uniform(&[c], lo, hi, s)))
            .collect::<Vec<_>>()
            .try_into()
            .expect("four tensors")
    }

    /// With running statistics, the folded conv + norm is the conv followed by the norm, in
    /// value and in the gradients of the conv's and the norm's parameters, with and without a
    /// conv bias.
    #[test]
    fn folded_eval_norm_equals_conv_then_norm() {
        let mut named = vec![
            ("c.weight".to_string(), uniform(&[5, 3, 3, 3], -1.0, 1.0, 1)),
            ("c.bias".into(), uniform(&[5], -1.0, 1.0, 2)),
        ];
        named.extend(norm_params("n", 5, 3));
        let params = Params::from_tensors(named.into_iter().collect());
        let vb = params.var_builder(DType::F64);
        let bn = BatchNorm::new(5, &vb.pp("n")).unwrap();
        let (x, cot) = (uniform(&[2, 3, 6, 7], -1.0, 1.0, 7), uniform(&[2, 5, 6, 7], -1.0, 1.0, 8));
        let ctx = Ctx::inference(BnMode::Eval);
        let max = |t: Tensor| t.abs().unwrap().max_all().unwrap().to_scalar::<f64>().unwrap();
        for bias in [true, false] {
            let conv = Conv2d::new(3, 5, 3, 1, bias, ConvInit::Default, &vb.pp("c")).unwrap();
            let ways = [
                conv.forward_bn(&x, &bn, None, &ctx).unwrap(),
                bn.forward(&conv.forward(&x).unwrap(), None, &ctx).unwrap(),
            ];
            assert!(max((&ways[0] - &ways[1]).unwrap()) < 1e-12 * max(ways[1].clone()), "bias {bias}");
            let grads: Vec<_> =
                ways.iter().map(|y| (y * &cot).unwrap().sum_all().unwrap().backward().unwrap()).collect();
            let names: &[&str] =
                if bias { &["c.weight", "c.bias", "n.weight", "n.bias"] } else { &["c.weight", "n.weight", "n.bias"] };
            for name in names {
                let v = params.var(name).unwrap();
                let (a, b) = (grads[0].get(&v).unwrap(), grads[1].get(&v).unwrap());
                assert!(max((a - b).unwrap()) < 1e-12 * max(b.clone()), "{name}, bias {bias}");
            }
        }
    }

    /// A layer of constants keeps its folded weights and their Winograd transform from the
    /// first eval pass, and every pass gives the bits of the same layer of variables, which
    /// keeps nothing; the cache follows no other input, and a norm other than the one folded
    /// in is folded afresh.
    #[test]
    fn frozen_layers_keep_their_eval_weights_with_the_same_bits() {
        let mut named = vec![
            ("c.weight".to_string(), uniform(&[4, 3, 3, 3], -1.0, 1.0, 11)),
            ("c.bias".into(), uniform(&[4], -1.0, 1.0, 18)),
        ];
        named.extend(norm_params("n", 4, 12));
        named.extend(norm_params("m", 4, 19));
        let params = Params::from_tensors(named.into_iter().collect());
        let ctx = Ctx::inference(BnMode::Eval);
        let bits = |t: Tensor| {
            t.flatten_all().unwrap().to_vec1::<f64>().unwrap().iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        };
        for bias in [true, false] {
            let layer = |vb: VarBuilder| {
                let conv = Conv2d::new(3, 4, 3, 1, bias, ConvInit::Default, &vb.pp("c")).unwrap();
                (conv, BatchNorm::new(4, &vb.pp("n")).unwrap(), BatchNorm::new(4, &vb.pp("m")).unwrap())
            };
            let (frozen, free) = (layer(params.frozen_builder(DType::F64)), layer(params.var_builder(DType::F64)));
            let kept = frozen.0.frozen.as_ref().expect("a layer of constants");
            assert!(free.0.frozen.is_none(), "a layer of variables keeps nothing");
            for seed in [16, 17] {
                // 8 x 8: a 3x3 stride-1 layer of that size takes the Winograd path.
                let x = uniform(&[2, 3, 8, 8], -1.0, 1.0, seed);
                let want = bits(free.0.forward_bn(&x, &free.1, Some(0.0), &ctx).unwrap());
                assert_eq!(bits(frozen.0.forward_bn(&x, &frozen.1, Some(0.0), &ctx).unwrap()), want, "input {seed}");
                assert!(kept.eval.get().is_some() && kept.prepared.is_kept(), "kept after the first pass");
                let other = bits(free.0.forward_bn(&x, &free.2, Some(0.0), &ctx).unwrap());
                assert_ne!(other, want, "the other norm changes the output");
                assert_eq!(bits(frozen.0.forward_bn(&x, &frozen.2, Some(0.0), &ctx).unwrap()), other, "other norm");
            }
        }
    }
}
