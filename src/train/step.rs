//! One pair's unsupervised loss (reference.md 5-6): ratio-test matches on the network's
//! descriptors, the weighted-Procrustes RANSAC of train.py (10 subsets of 80), the rendering
//! of each view from the other through the estimated pose, photometric and depth L1, and
//! 0.1 x the weighted correspondence error. Differentiable in the descriptors.

use crate::model::net::FEAT_DIM;
use crate::prep::frame::PreparedFrame;
use crate::register::diff::{align_t, ratio_weights_t, MatchPlan};
use crate::register::ransac::{draw_subsets, RansacConfig};
use crate::register::{depth_mask, matched_points, Matches};
use crate::render::loss::{depth_loss, rgb_loss};
use crate::render::{points_to_ndc, render, transform_points, RenderConfig};
use candle_core::{DType, Device, Result, Tensor};

/// Training subsets drawn from `seed` (train.py: 10 of 80).
pub fn seeded_subsets(cfg: &LossConfig, seed: u64) -> impl FnOnce(usize) -> Vec<Vec<usize>> {
    let rc = RansacConfig { hypotheses: cfg.hypotheses, subset_size: cfg.subset, seed, refine: None };
    move |n| draw_subsets(n, &rc)
}

/// Loss weights and the training alignment (reference.md 5-7).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LossConfig {
    pub rgb: f64,
    pub depth: f64,
    pub corr: f64,
    /// Matches kept per direction.
    pub matches: usize,
    pub hypotheses: usize,
    pub subset: usize,
    pub radius_px: f32,
}

impl Default for LossConfig {
    fn default() -> Self {
        LossConfig { rgb: 1.0, depth: 1.0, corr: 0.1, matches: 200, hypotheses: 10, subset: 80, radius_px: 2.0 }
    }
}

/// The loss terms of one pair (or their batch mean), as plain numbers for logging.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct Terms {
    pub total: f64,
    pub rgb: f64,
    pub depth: f64,
    pub corr: f64,
}

impl Terms {
    pub fn add(&mut self, o: &Terms, scale: f64) {
        self.total += o.total * scale;
        self.rgb += o.rgb * scale;
        self.depth += o.depth * scale;
        self.corr += o.corr * scale;
    }
}

fn scalar(t: &Tensor) -> Result<f64> {
    t.to_dtype(DType::F64)?.to_scalar::<f64>()
}

/// A view's tensors: pixel points [HW, 3], colour [3, H, W] in [-1, 1] and as rows [HW, 3],
/// depth [1, H, W], K [3, 3].
struct View {
    pts: Tensor,
    rgb: Tensor,
    rgb_rows: Tensor,
    depth: Tensor,
    k: Tensor,
    size: usize,
}

impl View {
    fn new(f: &PreparedFrame) -> Result<View> {
        let dev = Device::Cpu;
        let size = (f.depth.len() as f64).sqrt() as usize;
        let pts: Vec<f32> = f.img_pts[0].iter().flatten().copied().collect();
        let rows: Vec<f32> = f.rgb.iter().map(|&v| v as f32 / 255.0 * 2.0 - 1.0).collect();
        let rgb_rows = Tensor::from_vec(rows, (size * size, 3), &dev)?;
        let k = f.k;
        let kv = [k.fx as f32, 0.0, k.cx as f32, 0.0, k.fy as f32, k.cy as f32, 0.0, 0.0, 1.0];
        Ok(View {
            pts: Tensor::from_vec(pts, (size * size, 3), &dev)?,
            rgb: rgb_rows.t()?.contiguous()?.reshape((3, size, size))?,
            rgb_rows,
            depth: Tensor::from_vec(f.depth.clone(), (1, size, size), &dev)?,
            k: Tensor::from_vec(kv.to_vec(), (3, 3), &dev)?,
            size,
        })
    }
}

/// Photometric + depth loss of `target` rendered from `source`'s pixel points moved into
/// `target`'s camera by `rt` (or its inverse).
fn render_loss(target: &View, source: &View, rt: &Tensor, inverse: bool, cfg: &LossConfig) -> Result<(Tensor, Tensor)> {
    let moved = transform_points(&source.pts, rt, inverse)?;
    let ndc = points_to_ndc(&moved, &target.k, target.size, target.size)?;
    let rc = RenderConfig { radius_px: cfg.radius_px, ..RenderConfig::reference(target.size) };
    let r = render(&ndc, &source.rgb_rows, &rc)?;
    Ok((rgb_loss(&r.feats, &target.rgb, &r.cover)?, depth_loss(&r.depth, &target.depth, &r.cover)?))
}

/// The loss of one pair from its descriptors f0, f1 ([HW, 32] rows of the network output);
/// `draw` gives the RANSAC subsets for the number of matches.
pub fn pair_loss(
    f0: &Tensor,
    f1: &Tensor,
    v0: &PreparedFrame,
    v1: &PreparedFrame,
    cfg: &LossConfig,
    draw: impl FnOnce(usize) -> Vec<Vec<usize>>,
) -> Result<(Tensor, Terms)> {
    let d0: Vec<f32> = f0.detach().flatten_all()?.to_vec1()?;
    let d1: Vec<f32> = f1.detach().flatten_all()?.to_vec1()?;
    let (m, plan) = match_views(&d0, &d1, v0, v1, cfg)?;
    let w = ratio_weights_t(f0, f1, &plan)?;
    weighted_loss(&w, &m, v0, v1, cfg, draw)
}

/// The ratio-test matches of two views' raw descriptors d0, d1 ([HW, 32] row-major), pixels
/// without depth left out, and their plan for the differentiable weights.
pub fn match_views(
    d0: &[f32],
    d1: &[f32],
    v0: &PreparedFrame,
    v1: &PreparedFrame,
    cfg: &LossConfig,
) -> Result<(Matches, MatchPlan)> {
    let (px0, px1) = (&v0.img_pts[0], &v1.img_pts[0]);
    MatchPlan::search(d0, d1, FEAT_DIM, &depth_mask(px0), &depth_mask(px1), cfg.matches)
}

/// [`pair_loss`] from the matches `m` and their differentiable weights `w`.
pub fn weighted_loss(
    w: &Tensor,
    m: &Matches,
    v0: &PreparedFrame,
    v1: &PreparedFrame,
    cfg: &LossConfig,
    draw: impl FnOnce(usize) -> Vec<Vec<usize>>,
) -> Result<(Tensor, Terms)> {
    let (a, b) = (View::new(v0)?, View::new(v1)?);
    let w = w.to_dtype(DType::F64)?;
    let pick = |f: &PreparedFrame, idx: &[u32]| -> Result<Tensor> {
        let v: Vec<f64> = matched_points(&f.img_pts[0], idx).into_iter().flatten().collect();
        Tensor::from_vec(v, (idx.len(), 3), &Device::Cpu)
    };
    let (p, q) = (pick(v0, &m.idx0)?, pick(v1, &m.idx1)?);
    let al = align_t(&p, &q, &w, &draw(m.weight.len()))?;
    let rt = al.rt.to_dtype(DType::F32)?;
    // View 0 from view 1's points mapped back by the inverse; view 1 from view 0's by rt.
    let (rgb0, dep0) = render_loss(&a, &b, &rt, true, cfg)?;
    let (rgb1, dep1) = render_loss(&b, &a, &rt, false, cfg)?;
    let corr = al.corr_loss.to_dtype(DType::F32)?;
    let rgb = (rgb0 + rgb1)?;
    let depth = (dep0 + dep1)?;
    let total = (((&rgb * cfg.rgb)? + (&depth * cfg.depth)?)? + (&corr * cfg.corr)?)?;
    let terms = Terms { total: scalar(&total)?, rgb: scalar(&rgb)?, depth: scalar(&depth)?, corr: scalar(&corr)? };
    Ok((total, terms))
}
