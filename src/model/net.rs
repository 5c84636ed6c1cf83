//! PCReg_KPURes18_MSF: the two branches, their fusion at s0, s1, s2 and u0, and the final
//! per-pixel concat + Linear(64 -> 32) (reference.md 3.3-3.4). Variable paths are the
//! reference's state_dict keys.

use super::batch::NetBatch;
use super::fusion::{image_rows, CrossAttention, DenseFusion, G2v, V2g};
use super::kpconv::{Linear, Resnetb, Simple, Unary};
use super::llt::Llt;
use super::visual::{ConvBlock, Layer, UpBlock};
use super::{Ctx, NetConfig};
use crate::kernels::gather::gather_rows;
use crate::kernels::layout::cat1;
use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

/// Per-level KPConv radius r_l = 0.025 * 2.5 * 2^l.
const RADII: [f64; 3] = [0.0625, 0.125, 0.25];
/// (image channels, point channels, geometric level) at each fusion stage.
const STAGE_DIMS: [(usize, usize, usize); 4] = [(64, 128, 0), (128, 256, 1), (256, 512, 2), (128, 256, 1)];
const TAGS: [&str; 4] = ["pre", "ds0", "ds1", "up0"];
pub const FEAT_DIM: usize = 32;

/// A branch's stages after s0 are absent where nothing that reaches the descriptor reads
/// them (`NetConfig::live`); an absent stage's output is None from there on.
struct Visual {
    inconv: ConvBlock,
    layer1: Layer,
    layer2: Option<Layer>,
    layer3: Option<Layer>,
    up1: Option<UpBlock>,
    /// Stage u1: the last up block and the output conv.
    head: Option<(UpBlock, ConvBlock)>,
}

struct Geometric {
    pre: (Simple, Resnetb),
    ds0: Option<[Resnetb; 3]>,
    ds1: Option<[Resnetb; 3]>,
    up0: Option<Unary>,
    up1: Option<Linear>,
}

pub struct PointMbf {
    cfg: NetConfig,
    /// LLT's encoder in place of the ResNet U-Net, in a visual-only net.
    llt: Option<Llt>,
    visual: Option<Visual>,
    geometric: Option<Geometric>,
    g2v: [Option<G2v>; 4],
    v2g: [Option<V2g>; 4],
    attention: [Option<CrossAttention>; 4],
    /// The final fusion of the two descriptors: concat + Linear, or DenseFusion's head.
    map: Option<Linear>,
    dense: Option<DenseFusion>,
}

impl PointMbf {
    pub fn new(cfg: &NetConfig, vb: &VarBuilder) -> Result<Self> {
        if !cfg.visual && !cfg.geometric {
            candle_core::bail!("a network needs the visual or the geometric branch");
        }
        if cfg.llt && (cfg.geometric || cfg.rgbd_input || !cfg.visual) {
            candle_core::bail!("LLT's encoder is a visual-only network (depth is its own input)");
        }
        let live = cfg.live();
        for (on, reached, name) in
            [(cfg.visual, live.visual[0], "visual"), (cfg.geometric, live.geometric[0], "geometric")]
        {
            if on && !reached {
                candle_core::bail!(
                    "the {name} branch cannot reach the descriptor (no fusion out of it, no final concat): switch it off"
                );
            }
        }
        let r = RADII;
        let resnetbs = |vb: VarBuilder, dims: [(usize, usize, f64, bool); 3]| -> Result<[Resnetb; 3]> {
            let b = |i: usize| Resnetb::new(dims[i].0, dims[i].1, dims[i].2, dims[i].3, &vb.pp(i));
            Ok([b(0)?, b(1)?, b(2)?])
        };
        let (lv, lg) = (&live.visual, &live.geometric);
        let llt = cfg.llt.then(|| Llt::new(vb)).transpose()?;
        let visual = match cfg.visual && !cfg.llt {
            true => Some(Visual {
                inconv: ConvBlock::new(if cfg.rgbd_input { 4 } else { 3 }, 64, 3, true, &vb.pp("cnn_pre_stages.0"))?,
                layer1: Layer::new(64, 64, 1, &vb.pp("cnn_pre_stages.1"))?,
                layer2: lv[1].then(|| Layer::new(64, 128, 2, &vb.pp("cnn_ds_0"))).transpose()?,
                layer3: lv[2].then(|| Layer::new(128, 256, 2, &vb.pp("cnn_ds_1"))).transpose()?,
                up1: lv[3].then(|| UpBlock::new(384, 128, &vb.pp("cnn_up_0"))).transpose()?,
                head: match lv[4] {
                    true => Some((
                        UpBlock::new(192, 64, &vb.pp("cnn_up_1.0"))?,
                        ConvBlock::new(64, FEAT_DIM, 1, false, &vb.pp("cnn_up_1.1"))?,
                    )),
                    false => None,
                },
            }),
            false => None,
        };
        let geometric = match cfg.geometric {
            true => {
                let p = vb.pp("pcd_pre_stages");
                Some(Geometric {
                    pre: (Simple::new(1, 64, r[0], &p.pp(0))?, Resnetb::new(64, 128, r[0], false, &p.pp(1))?),
                    ds0: lg[1]
                        .then(|| {
                            let dims = [(128, 128, r[0], true), (128, 256, r[1], false), (256, 256, r[1], false)];
                            resnetbs(vb.pp("pcd_ds_0"), dims)
                        })
                        .transpose()?,
                    ds1: lg[2]
                        .then(|| {
                            let dims = [(256, 256, r[1], true), (256, 512, r[2], false), (512, 512, r[2], false)];
                            resnetbs(vb.pp("pcd_ds_1"), dims)
                        })
                        .transpose()?,
                    up0: lg[3].then(|| Unary::new(768, 256, true, &vb.pp("pcd_up_0.1"))).transpose()?,
                    up1: lg[4].then(|| Linear::new(384, FEAT_DIM, false, &vb.pp("pcd_up_1.1.mlp"))).transpose()?,
                })
            }
            false => None,
        };
        let mut g2v: [Option<G2v>; 4] = Default::default();
        let mut v2g: [Option<V2g>; 4] = Default::default();
        let mut attention: [Option<CrossAttention>; 4] = Default::default();
        for (s, &(ci, cp, _)) in STAGE_DIMS.iter().enumerate() {
            let name = super::config::STAGES[s];
            if live.g2v[s] {
                g2v[s] = Some(G2v::new(ci, cp, &vb.pp(format!("fuse_p2i_{name}")))?);
            }
            if live.v2g[s] {
                v2g[s] = Some(V2g::new(ci, cp, &vb.pp(format!("fuse_i2p_{name}")))?);
            }
            if live.attention[s] {
                attention[s] = Some(CrossAttention::new(ci, cp, &vb.pp(format!("attend_i2p_{name}")))?);
            }
        }
        let both = cfg.image_descriptor() && cfg.point_descriptor();
        if cfg.dense_fusion && !both {
            candle_core::bail!("DF fuses the two branches' descriptors: it needs both and the final concat");
        }
        let map = match both && !cfg.dense_fusion {
            true => Some(Linear::new(2 * FEAT_DIM, FEAT_DIM, true, &vb.pp("map.map"))?),
            false => None,
        };
        let dense = cfg.dense_fusion.then(|| DenseFusion::new(FEAT_DIM, &vb.pp("dense_fusion"))).transpose()?;
        Ok(PointMbf { cfg: cfg.clone(), llt, visual, geometric, g2v, v2g, attention, map, dense })
    }

    pub fn config(&self) -> &NetConfig {
        &self.cfg
    }

    /// Fusion at stage `s`, in place on both branches' features.
    fn fuse(&self, s: usize, b: &NetBatch, fp: &mut Option<Tensor>, fi: &mut Option<Tensor>, ctx: &Ctx) -> Result<()> {
        let tag = TAGS[s];
        if let (Some(p), Some(i)) = (fp.as_ref(), fi.as_ref()) {
            let lv = &b.levels[STAGE_DIMS[s].2];
            let di = self.g2v[s].as_ref().map(|m| m.forward(p, i, lv, ctx, tag)).transpose()?;
            let i2p = match self.cfg.k_v2g {
                Some(k) => lv.i2p.truncate(k),
                None => lv.i2p.clone(),
            };
            let dp = self.v2g[s].as_ref().map(|m| m.forward(p, i, &i2p, ctx, tag)).transpose()?;
            let da = self.attention[s].as_ref().map(|m| m.forward(p, i, &i2p, ctx, tag)).transpose()?;
            let dp = match (dp, da) {
                (Some(d), Some(a)) => Some((d + a)?),
                (d, a) => d.or(a),
            };
            let merge = |x: &Tensor, d: Option<Tensor>| -> Result<Tensor> {
                match (d, self.cfg.residual) {
                    (Some(d), true) => x + d,
                    (Some(d), false) => Ok(d),
                    (None, _) => Ok(x.clone()),
                }
            };
            *fi = Some(merge(i, di)?);
            *fp = Some(merge(p, dp)?);
        }
        if let Some(p) = fp.as_ref() {
            ctx.record(&format!("{tag}.out.feat_p"), p);
        }
        if let Some(i) = fi.as_ref() {
            ctx.record(&format!("{tag}.out.feat_i"), i);
        }
        Ok(())
    }

    /// Per-pixel descriptors [2B, H W, 32] (slot-major, pixel v W + u), not normalised.
    pub fn forward(&self, b: &NetBatch, ctx: &Ctx) -> Result<Tensor> {
        if let Some(llt) = &self.llt {
            let f =
                image_rows(&llt.forward(&b.rgb, &b.depth, ctx)?)?.reshape((b.views(), b.size * b.size, FEAT_DIM))?;
            ctx.record("final.pcs_F", &f);
            return Ok(f);
        }
        let lv = &b.levels;
        let input = match self.cfg.rgbd_input {
            true => cat1(&b.rgb, &b.depth)?,
            false => b.rgb.clone(),
        };
        // Stage s0.
        let mut fi = match &self.visual {
            Some(v) => {
                let x = v.inconv.forward(&input, ctx)?;
                ctx.record("pre.cnn.inconv", &x);
                let x = v.layer1.forward(&x, ctx)?;
                ctx.record("pre.cnn.layer1", &x);
                Some(x)
            }
            None => None,
        };
        let mut fp = match &self.geometric {
            Some(g) => {
                let ones = Tensor::ones((lv[0].points.len(), 1), b.rgb.dtype(), b.rgb.device())?;
                let x = g.pre.0.forward(&ones, &lv[0])?;
                ctx.record("pre.pcd.block0", &x);
                let x = g.pre.1.forward(&x, &lv[0], None)?;
                ctx.record("pre.pcd.block1", &x);
                Some(x)
            }
            None => None,
        };
        self.fuse(0, b, &mut fp, &mut fi, ctx)?;
        let (skip_i0, skip_p0) = (fi.clone(), fp.clone());
        self.down(1, b, &mut fp, &mut fi, ctx)?;
        // Decoder skips are the fused encoder features.
        let (skip_i1, skip_p1) = (fi.clone(), fp.clone());
        self.down(2, b, &mut fp, &mut fi, ctx)?;
        // Stage u0.
        fi = match (self.visual.as_ref().and_then(|v| v.up1.as_ref()), fi.as_ref(), skip_i1.as_ref()) {
            (Some(up1), Some(x), Some(skip)) => {
                let (y, up) = up1.forward(x, skip, ctx)?;
                ctx.record("up0.cnn.interp", &up);
                ctx.record("up0.cnn.up1", &y);
                Some(y)
            }
            _ => None,
        };
        fp = match (self.geometric.as_ref().and_then(|g| g.up0.as_ref()), fp.as_ref(), skip_p1.as_ref()) {
            (Some(up0), Some(x), Some(skip)) => {
                let y = up0.forward_up_cat(x, &lv[1], skip)?;
                ctx.record("up0.pcd.dec1", &y);
                Some(y)
            }
            _ => None,
        };
        self.fuse(3, b, &mut fp, &mut fi, ctx)?;
        // Stage u1 (no fusion) and the final per-pixel descriptor.
        let img = match (self.visual.as_ref().and_then(|v| v.head.as_ref()), fi.as_ref(), skip_i0.as_ref()) {
            (Some((up2, outconv)), Some(x), Some(skip)) => {
                let (y, _) = up2.forward(x, skip, ctx)?;
                ctx.record("up1.cnn.up2", &y);
                let y = outconv.forward(&y, ctx)?;
                ctx.record("up1.cnn.outconv", &y);
                Some(y)
            }
            _ => None,
        };
        let pix = match (self.geometric.as_ref().and_then(|g| g.up1.as_ref()), fp.as_ref(), skip_p0.as_ref()) {
            (Some(up1), Some(x), Some(skip)) => {
                let y = up1.forward_up_cat(x, &lv[0], skip)?;
                ctx.record("up1.pcd.dec3", &y);
                Some(gather_rows(&y, &lv[0].p2i)?)
            }
            _ => None,
        };
        // The image descriptor stays in planes: the final map reads them as pixel rows.
        let f = match (img, pix, &self.map, &self.dense) {
            (Some(i), Some(p), _, Some(dense)) => dense.forward(&i, &p, ctx)?,
            (Some(i), Some(p), Some(map), _) => map.forward_cat(&i, &p)?,
            (Some(i), _, _, _) => image_rows(&i)?,
            (None, Some(p), _, _) => p,
            (None, None, _, _) => candle_core::bail!("no branch produced features"),
        };
        let f = f.reshape((b.views(), b.size * b.size, FEAT_DIM))?;
        ctx.record("final.pcs_F", &f);
        Ok(f)
    }

    /// Encoder stage s (1 or 2): a strided ResNet layer and three KPFCN blocks, then fusion.
    fn down(&self, s: usize, b: &NetBatch, fp: &mut Option<Tensor>, fi: &mut Option<Tensor>, ctx: &Ctx) -> Result<()> {
        let tag = TAGS[s];
        let layer = self.visual.as_ref().and_then(|v| if s == 1 { v.layer2.as_ref() } else { v.layer3.as_ref() });
        *fi = match (layer, fi.as_ref()) {
            (Some(layer), Some(x)) => {
                let y = layer.forward(x, ctx)?;
                ctx.record(&format!("{tag}.cnn.layer{}", s + 1), &y);
                Some(y)
            }
            _ => None,
        };
        let blocks = self.geometric.as_ref().and_then(|g| if s == 1 { g.ds0.as_ref() } else { g.ds1.as_ref() });
        *fp = match (blocks, fp.as_ref()) {
            (Some(blocks), Some(x)) => {
                let mut y = blocks[0].forward(x, &b.levels[s - 1], Some(&b.levels[s]))?;
                ctx.record(&format!("{tag}.pcd.block{}", 3 * s - 1), &y);
                for (j, blk) in blocks[1..].iter().enumerate() {
                    y = blk.forward(&y, &b.levels[s], None)?;
                    ctx.record(&format!("{tag}.pcd.block{}", 3 * s + j), &y);
                }
                Some(y)
            }
            _ => None,
        };
        self.fuse(s, b, fp, fi, ctx)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::model::batch::NetBatch;
    use crate::model::config::VARIANTS;
    use crate::model::params::Params;
    use crate::model::{BnMode, Ctx};
    use crate::prep::frame::prepared_frames;
    use crate::prep::frame::{PrepConfig, PreparedFrame};
    use crate::synth::{SynthConfig, SynthLayout};
    use candle_core::DType;

    /// Two views 20 frames apart of a synthetic room at 32x32.
    pub fn tiny_pair() -> Vec<PreparedFrame> {
        let cfg = SynthConfig {
            layout: SynthLayout::ThreeDMatch,
            depth_size: (64, 48),
            frames: 21,
            ..SynthConfig::default()
        };
        let prep = PrepConfig { size: 32, ..PrepConfig::for_dataset(crate::ingest::Dataset::ThreeDMatch) };
        prepared_frames(&cfg, 0, &[0, 20], &prep)
    }

    fn run(cfg: &NetConfig, frames: &[PreparedFrame], seed: u64) -> (Tensor, std::sync::Arc<Params>) {
        let params = Params::seeded(seed);
        let net = PointMbf::new(cfg, &params.var_builder(DType::F32)).unwrap();
        let b = NetBatch::from_frames(&frames.iter().collect::<Vec<_>>()).unwrap();
        (net.forward(&b, &Ctx::training()).unwrap(), params)
    }

    #[test]
    fn every_variant_runs_forward_and_backward_and_uses_exactly_its_modules() {
        let frames = tiny_pair();
        let (full, _) = run(&NetConfig::default(), &frames, 5);
        for name in VARIANTS {
            let cfg = NetConfig::variant(name).unwrap();
            let (f, params) = run(&cfg, &frames, 5);
            assert_eq!(f.dims(), &[2, 32 * 32, FEAT_DIM], "{name}");
            let v: Vec<f32> = f.flatten_all().unwrap().to_vec1().unwrap();
            assert!(v.iter().all(|x| x.is_finite()) && v.iter().any(|&x| x != 0.0), "{name}: bad features");
            let grads = f.sqr().unwrap().sum_all().unwrap().backward().unwrap();
            let vars = params.vars();
            let trainable = vars.iter().filter(|(n, _)| !n.ends_with("kernel_points") && !n.contains("running_"));
            for (n, var) in trainable {
                let g = grads.get(var).unwrap_or_else(|| panic!("{name}: {n} has no gradient"));
                let g = g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
                assert!(g.is_finite(), "{name}: {n} gradient {g}");
            }
            let has = |p: &str| vars.keys().any(|k| k.starts_with(p));
            assert_eq!(has("cnn_"), cfg.visual && !cfg.llt, "{name}");
            assert_eq!(has("llt."), cfg.llt, "{name}");
            assert_eq!(has("pcd_"), cfg.geometric, "{name}");
            let live = cfg.live();
            for (s, stage) in crate::model::config::STAGES.iter().enumerate() {
                assert_eq!(has(&format!("fuse_p2i_{stage}")), live.g2v[s], "{name} {stage}");
                assert_eq!(has(&format!("fuse_i2p_{stage}")), live.v2g[s], "{name} {stage}");
                assert_eq!(has(&format!("attend_i2p_{stage}")), name == "trans" && (s == 1 || s == 2), "{name}");
            }
            assert_eq!(has("dense_fusion"), name == "df", "{name}");
            // The variants where part of the network cannot reach the descriptor, and the
            // modules left out of each by hand from the data flow.
            let cut: &[&str] = match name {
                "no-concat" => &["pcd_up_1", "fuse_i2p_up_0", "map."],
                "encoder-no-concat" => {
                    &["pcd_up_0", "pcd_up_1", "fuse_i2p_ds_2", "fuse_i2p_up_0", "fuse_p2i_up_0", "map."]
                }
                "decoder-no-concat" => &[
                    "pcd_up_1",
                    "fuse_i2p_ds_0",
                    "fuse_i2p_ds_1",
                    "fuse_i2p_ds_2",
                    "fuse_i2p_up_0",
                    "map.",
                    "fuse_p2i_ds",
                ],
                "v2g-no-concat" => &["cnn_up_1", "fuse_p2i", "map."],
                "g2v-no-concat" => &["pcd_up_1", "fuse_i2p", "map."],
                _ => &[],
            };
            if !cut.is_empty() {
                let branches = ["cnn_pre_stages", "cnn_ds_0", "cnn_ds_1", "cnn_up_0", "cnn_up_1", "pcd_pre_stages"];
                for m in branches.iter().chain(&["pcd_ds_0", "pcd_ds_1", "pcd_up_0", "pcd_up_1", "map."]) {
                    assert_eq!(has(m), !cut.contains(m), "{name}: {m}");
                }
                for c in cut {
                    assert!(!has(c), "{name} builds {c}, which cannot reach its descriptor");
                }
                assert!(has("fuse_"), "{name} fuses");
            } else if cfg.visual && cfg.geometric {
                assert!(cfg.image_descriptor() && cfg.point_descriptor(), "{name}: both branches give the descriptor");
                assert!(has("cnn_up_1") && has("pcd_up_1") && has("map.") != cfg.dense_fusion, "{name}");
            }
            if name != "full" {
                let d = (&f - &full).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
                assert!(d > 1e-4, "{name} computes the same features as the full model");
            }
        }
        assert!(NetConfig::variant("nonsense").is_none());
    }

    /// The baseline build of every `avx2_dispatch!` kernel on the way gives the bits of its
    /// AVX2 build, which is what runs where the CPU has AVX2: depth completion and the point
    /// levels while preparing, the shards' index lists, and the network's KPConv, norms,
    /// biases and Winograd layers, forward and backward (`crate::cpu::BASELINE_ONLY`).
    #[test]
    fn baseline_and_avx2_builds_give_the_same_bits() {
        use std::sync::atomic::Ordering::Relaxed;
        let bits = |t: &Tensor| -> Vec<u32> {
            t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|v| v.to_bits()).collect()
        };
        let everything = || {
            let frames = tiny_pair();
            let dir = tempfile::tempdir().unwrap();
            let (path, mut w) = (dir.path().join("f.parquet"), None);
            crate::prep::shard::write_frames(&mut w, &path, 2, frames.clone()).unwrap();
            w.expect("frames").finish().unwrap();
            let (f, params) = run(&NetConfig::default(), &frames, 5);
            let grads = f.sqr().unwrap().sum_all().unwrap().backward().unwrap();
            let mut out = vec![bits(&f)];
            out.extend(params.vars().values().filter_map(|v| grads.get(v)).map(bits));
            out.push(frames.iter().flat_map(|f| f.depth.iter().map(|v| v.to_bits())).collect());
            (out, std::fs::read(&path).unwrap())
        };
        let native = everything();
        crate::cpu::BASELINE_ONLY.store(true, Relaxed);
        let baseline = everything();
        crate::cpu::BASELINE_ONLY.store(false, Relaxed);
        assert!(native.0.len() > 50, "features, gradients and depth compared");
        assert!(native == baseline, "the baseline and AVX2 builds differ");
    }

    #[test]
    fn v2g_neighbourhood_size_changes_the_features_and_the_full_width_is_the_default() {
        let frames = tiny_pair();
        let (all, _) = run(&NetConfig::default(), &frames, 9);
        let (k32, _) = run(&NetConfig { k_v2g: Some(32), ..NetConfig::default() }, &frames, 9);
        let (k1, _) = run(&NetConfig { k_v2g: Some(1), ..NetConfig::default() }, &frames, 9);
        let diff =
            |a: &Tensor, b: &Tensor| (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert_eq!(diff(&all, &k32), 0.0);
        assert!(diff(&all, &k1) > 1e-4);
    }

    #[test]
    fn seeded_init_is_reproducible_and_depends_on_the_seed() {
        let frames = tiny_pair();
        let params = Params::seeded(3);
        let net = PointMbf::new(&NetConfig::default(), &params.var_builder(DType::F32)).unwrap();
        let b = NetBatch::from_frames(&frames.iter().collect::<Vec<_>>()).unwrap();
        let a = net.forward(&b, &Ctx::inference(BnMode::Eval)).unwrap();
        let again = PointMbf::new(&NetConfig::default(), &Params::seeded(3).var_builder(DType::F32)).unwrap();
        let b2 = again.forward(&b, &Ctx::inference(BnMode::Eval)).unwrap();
        let (va, vb): (Vec<f32>, Vec<f32>) =
            (a.flatten_all().unwrap().to_vec1().unwrap(), b2.flatten_all().unwrap().to_vec1().unwrap());
        assert_eq!(va, vb, "same seed, same features");
        let other = PointMbf::new(&NetConfig::default(), &Params::seeded(4).var_builder(DType::F32)).unwrap();
        let c = other.forward(&b, &Ctx::inference(BnMode::Eval)).unwrap();
        assert_ne!(va, c.flatten_all().unwrap().to_vec1::<f32>().unwrap());
    }
}
