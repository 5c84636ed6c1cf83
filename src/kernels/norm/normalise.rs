//! The norms: statistics per (g, c) ([`Moments`]), the normalisation holding them with its
//! backward, and BatchNorm2d and InstanceNorm1d on it.

use super::{channel_sums, next_act, Dims};
use crate::kernels::activation::{act_grad, check_output_mask_slope};
use crate::kernels::{fwd1, fwd2, par_filled, Fill, Kernel1, Kernel2, Kernel3, Real};
use candle_core::{bail, CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor, WithDType};
use std::sync::{Arc, OnceLock};

/// out = k0 u + k1 v + k2 (or, `shift_first`, (k0 u + k2) + k1 v: a norm and then a
/// residual, as the separate ops round it), with the coefficients k of the value's (g, c),
/// then a leaky ReLU of slope `act` if one is given (on each value before it is stored).
fn channel_affine<T: Real>(d: Dims, u: &[T], v: &[T], k: &[[f64; 3]], shift_first: bool, act: Option<f64>) -> Vec<T> {
    // One array per coefficient, so that a row of channels is a vector operation.
    let ks: [Vec<T>; 3] = std::array::from_fn(|j| k.iter().map(|k| T::from_f64(k[j])).collect());
    let task_len = d.c * d.i * d.slabs();
    let act = act.map(T::from_f64);
    par_filled(d.len(), task_len, |task, ot| {
        let n = ot.len();
        let (ut, vt) = (&u[task * task_len..][..n], &v[task * task_len..][..n]);
        affine_task(d, task * d.slabs(), ut, vt, &ks, shift_first, act, ot)
    })
}

crate::cpu::avx2_dispatch! {
    /// A task's share of [`channel_affine`], written through `ot`: its slabs of u and v, the
    /// first being slab `first` of the whole. AVX2 takes 8 lanes where SSE2 took 2 to 4.
    fn affine_task<T: Real>(
        d: Dims, first: usize, ut: &[T], vt: &[T], ks: &[Vec<T>; 3], shift_first: bool, act: Option<T>,
        ot: &mut Fill<'_, T>,
    ) {
        match shift_first {
            true => affine_slabs(d, first, [ut, vt], ks, act, ot, |k0, a, k1, b, k2| k0 * a + k2 + k1 * b),
            false => affine_slabs(d, first, [ut, vt], ks, act, ot, |k0, a, k1, b, k2| k0 * a + k1 * b + k2),
        }
    }
}

/// The body of [`affine_task`] for one formula f(k0, u, k1, v, k2).
#[inline(always)]
fn affine_slabs<T: Real>(
    d: Dims,
    first: usize,
    [ut, vt]: [&[T]; 2],
    ks: &[Vec<T>; 3],
    act: Option<T>,
    ot: &mut Fill<'_, T>,
    f: impl Fn(T, T, T, T, T) -> T,
) {
    let slab = d.c * d.i;
    for (j, (us, vs)) in ut.chunks_exact(slab).zip(vt.chunks_exact(slab)).enumerate() {
        let gc0 = (first + j) / d.o * d.c;
        let [k0, k1, k2] = ks.each_ref().map(|k| &k[gc0..gc0 + d.c]);
        if d.i == 1 {
            let ks = k0.iter().zip(k1.iter().zip(k2));
            next_act(ot, us.iter().zip(vs).zip(ks).map(|((&a, &b), (&k0, (&k1, &k2)))| f(k0, a, k1, b, k2)), act);
        } else {
            let planes = us.chunks_exact(d.i).zip(vs.chunks_exact(d.i));
            for ((up, vp), (&k0, (&k1, &k2))) in planes.zip(k0.iter().zip(k1.iter().zip(k2))) {
                next_act(ot, up.iter().zip(vp).map(|(&a, &b)| f(k0, a, k1, b, k2)), act);
            }
        }
    }
}

/// Mean and biased variance per (g, c): [2, G, C]. One pass of sums shifted by the plane's
/// first value, which keeps E[x²] - E[x]² free of cancellation for data far from zero.
/// Inside a distributed step ([`crate::dist::scoped`]) the moments are over every rank's
/// values; `count` receives the number of values they span.
struct Moments {
    d: Dims,
    count: OnceLock<f64>,
}

impl Kernel1 for Moments {
    fn run<T: Real>(&self, x: &[T], shape: &Shape) -> Result<(Vec<T>, Shape)> {
        let d = self.d;
        d.check(shape, "channel moments")?;
        let shift: Vec<f64> =
            (0..d.g * d.c).map(|gc| WithDType::to_f64(x[(gc / d.c * d.o * d.c + gc % d.c) * d.i])).collect();
        let sums = channel_sums(d, x, x, |gc| {
            let k = shift[gc];
            move |a: T, _| {
                let t = WithDType::to_f64(a) - k;
                [t, t * t]
            }
        });
        let n = d.count();
        let (mean, var, total): (Vec<T>, Vec<T>, f64) = match crate::dist::current() {
            None => {
                let mean = sums.iter().zip(&shift).map(|(s, k)| T::from_f64(k + s[0] / n));
                let var = sums.iter().map(|s| T::from_f64((s[1] / n - (s[0] / n).powi(2)).max(0.0)));
                (mean.collect(), var.collect(), n)
            }
            Some(c) => {
                let (mean, var, total) = across_ranks(c.as_ref(), n, &shift, &sums)?;
                (mean.into_iter().map(T::from_f64).collect(), var.into_iter().map(T::from_f64).collect(), total)
            }
        };
        self.count.get_or_init(|| total);
        Ok((mean.into_iter().chain(var).collect(), Shape::from((2, d.g, d.c))))
    }
}

/// Mean and biased variance over all ranks from each rank's count n, shifts and shifted sums
/// (Chan et al.'s pairwise update, in rank order: each rank's own mean and squared deviations
/// first, so that no rank's shift enters another's sums), and the total count.
fn across_ranks(
    c: &dyn crate::dist::Collective,
    n: f64,
    shift: &[f64],
    sums: &[[f64; 2]],
) -> Result<(Vec<f64>, Vec<f64>, f64)> {
    let own: Vec<f64> = std::iter::once(n)
        .chain(sums.iter().zip(shift).flat_map(|(s, k)| [k + s[0] / n, (s[1] - s[0] * s[0] / n).max(0.0)]))
        .collect();
    let ranks = crate::dist::gather_f64(c, &own).map_err(|e| candle_core::Error::Msg(format!("norm moments: {e}")))?;
    let (mut total, mut mean, mut m2) = (0f64, vec![0f64; shift.len()], vec![0f64; shift.len()]);
    for r in &ranks {
        let nr = r[0];
        let after = total + nr;
        for (gc, (m, q)) in mean.iter_mut().zip(&mut m2).enumerate() {
            let delta = r[1 + 2 * gc] - *m;
            *m += delta * nr / after;
            *q += r[2 + 2 * gc] + delta * delta * total * nr / after;
        }
        total = after;
    }
    Ok((mean, m2.iter().map(|q| (q / total).max(0.0)).collect(), total))
}

impl candle_core::CustomOp1 for Moments {
    fn name(&self) -> &'static str {
        "channel_moments"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        fwd1(self, s, l)
    }
}

/// The backward sums per (g, c) on (dy, x): [sum dy, sum dy (x - mean)] as [2, G, C]; in a
/// distributed step over all ranks, added in f64 before the one rounding to x's dtype that
/// the single process makes, so both round the same sum (up to the f64 order of its parts).
struct GradSums {
    d: Dims,
    mean: Arc<Vec<f64>>,
}

impl Kernel2 for GradSums {
    fn run<T: Real>(&self, dy: &[T], sdy: &Shape, x: &[T], sx: &Shape) -> Result<(Vec<T>, Shape)> {
        self.d.check(sdy, "channel norm backward")?;
        self.d.check(sx, "channel norm backward")?;
        let sums = channel_sums(self.d, dy, x, |gc| {
            let m = self.mean[gc];
            move |g: T, v: T| {
                let g = WithDType::to_f64(g);
                [g, g * (WithDType::to_f64(v) - m)]
            }
        });
        let flat: Vec<f64> = sums.iter().map(|s| s[0]).chain(sums.iter().map(|s| s[1])).collect();
        let flat = match crate::dist::current() {
            None => flat,
            Some(c) => crate::dist::sum_f64(c.as_ref(), &flat)
                .map_err(|e| candle_core::Error::Msg(format!("norm backward sums: {e}")))?,
        };
        Ok((flat.into_iter().map(T::from_f64).collect(), Shape::from((2, self.d.g, self.d.c))))
    }
}

impl candle_core::CustomOp2 for GradSums {
    fn name(&self) -> &'static str {
        "channel_norm_grad_sums"
    }
    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        fwd2(self, s1, l1, s2, l2)
    }
}

/// `channel_affine` as an op on (u, v), for the backward pass's dx.
struct Affine {
    d: Dims,
    k: Vec<[f64; 3]>,
}

impl Kernel2 for Affine {
    fn run<T: Real>(&self, u: &[T], su: &Shape, v: &[T], sv: &Shape) -> Result<(Vec<T>, Shape)> {
        self.d.check(su, "channel affine")?;
        self.d.check(sv, "channel affine")?;
        Ok((channel_affine(self.d, u, v, &self.k, false, None), su.clone()))
    }
}

impl candle_core::CustomOp2 for Affine {
    fn name(&self) -> &'static str {
        "channel_affine"
    }
    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        fwd2(self, s1, l1, s2, l2)
    }
}

/// y = (x - mean) / sqrt(var + eps) weight + bias on (x, weight [C], bias [C]), the
/// statistics given (from [`Moments`], as mean then var per (g, c)); then, with `act`, a
/// leaky ReLU of that slope (>= 0), so that the graph holds one tensor instead of two.
pub(super) struct Normalise {
    pub(super) d: Dims,
    eps: f64,
    stats: Arc<Vec<f64>>,
    /// The number of values the statistics span (all ranks' in a distributed step).
    count: f64,
    pub(super) act: Option<f64>,
}

impl Normalise {
    fn mean(&self) -> &[f64] {
        &self.stats[..self.stats.len() / 2]
    }

    fn inv_std(&self) -> Vec<f64> {
        self.stats[self.stats.len() / 2..].iter().map(|v| 1.0 / (v + self.eps).sqrt()).collect()
    }

    pub(super) fn apply<T: Real>(&self, x: &[T], sx: &Shape, w: &[T], b: &[T]) -> Result<(Vec<T>, Shape)> {
        self.apply_add(x, sx, w, b, None, false)
    }

    /// The norm of x, plus the residual r (x's shape) when given, then the activation; the
    /// residual is added after the norm's shift if `shift_first`, else before it.
    pub(super) fn apply_add<T: Real>(
        &self,
        x: &[T],
        sx: &Shape,
        w: &[T],
        b: &[T],
        r: Option<&[T]>,
        shift_first: bool,
    ) -> Result<(Vec<T>, Shape)> {
        self.d.check(sx, "channel norm")?;
        if w.len() != self.d.c || b.len() != self.d.c {
            bail!("channel norm: weight/bias of {}/{} for {} channels", w.len(), b.len(), self.d.c);
        }
        if r.is_some_and(|r| r.len() != x.len()) {
            bail!("channel norm: a residual of {} values for {:?}", r.map_or(0, |r| r.len()), sx.dims());
        }
        let (mean, inv) = (self.mean(), self.inv_std());
        let k: Vec<[f64; 3]> = (0..self.d.g * self.d.c)
            .map(|gc| {
                let scale = WithDType::to_f64(w[gc % self.d.c]) * inv[gc];
                [scale, r.map_or(0.0, |_| 1.0), WithDType::to_f64(b[gc % self.d.c]) - mean[gc] * scale]
            })
            .collect();
        let y = channel_affine(self.d, x, r.unwrap_or(x), &k, shift_first, self.act);
        Ok((y, sx.clone()))
    }
}

impl Kernel3 for Normalise {
    fn run<T: Real>(&self, x: (&[T], &Shape), w: (&[T], &Shape), b: (&[T], &Shape)) -> Result<(Vec<T>, Shape)> {
        self.apply(x.0, x.1, w.0, b.0)
    }
}

impl CustomOp3 for Normalise {
    fn name(&self) -> &'static str {
        "channel_norm"
    }

    cpu_fwd3!();

    /// With xhat = (x - m) inv: dx = w inv (dy - S0 / n) - w inv³ (x - m) S1 / n, where
    /// S0 = sum dy and S1 = sum dy (x - m); dweight = sum_g inv S1, dbias = sum_g S0.
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let wv: Vec<f64> = w.to_dtype(DType::F64)?.to_vec1()?;
        let (dx, sums) = self.input_grad(x, &wv, y, dy)?;
        let (dw, db) = self.param_grads(&sums, x)?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// BatchNorm's part of a ResNet block's join: act(norm(x) weight + bias + r) as one node
/// on (x, [weight, bias], r), the parameters concatenated since an op takes three inputs;
/// the norm's output before the join is never a tensor. The residual is added after the
/// norm's shift, so the values are the separate ops' bits.
struct NormaliseAdd(Normalise);

impl Kernel3 for NormaliseAdd {
    fn run<T: Real>(&self, x: (&[T], &Shape), wb: (&[T], &Shape), r: (&[T], &Shape)) -> Result<(Vec<T>, Shape)> {
        let c = self.0.d.c;
        if wb.0.len() != 2 * c {
            bail!("channel norm: {} parameters for {c} channels", wb.0.len());
        }
        let (w, b) = wb.0.split_at(c);
        self.0.apply_add(x.0, x.1, w, b, Some(r.0), true)
    }
}

impl CustomOp3 for NormaliseAdd {
    fn name(&self) -> &'static str {
        "channel_norm_add"
    }

    cpu_fwd3!();

    fn bwd(
        &self,
        x: &Tensor,
        wb: &Tensor,
        _r: &Tensor,
        y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let wv: Vec<f64> = wb.narrow(0, 0, self.0.d.c)?.to_dtype(DType::F64)?.to_vec1()?;
        let g = act_grad(dy, y, self.0.act)?;
        let (dx, sums) = self.0.input_grad_masked(x, &wv, &g)?;
        let (dw, db) = self.0.param_grads(&sums, x)?;
        Ok((Some(dx), Some(Tensor::cat(&[dw, db], 0)?), Some(g)))
    }
}

impl Normalise {
    /// dweight = sum_g inv S1 and dbias = sum_g S0 per channel, from the sums of
    /// [`Normalise::input_grad`], in x's dtype.
    fn param_grads(&self, sums: &[f64], x: &Tensor) -> Result<(Tensor, Tensor)> {
        let d = self.d;
        let (s0, s1) = sums.split_at(d.g * d.c);
        let inv = self.inv_std();
        let per_channel = |f: &dyn Fn(usize) -> f64| -> Result<Tensor> {
            let v: Vec<f64> = (0..d.c).map(|c| (0..d.g).map(|g| f(g * d.c + c)).sum()).collect();
            Tensor::new(v, x.device())?.to_dtype(x.dtype())
        };
        Ok((per_channel(&|gc| inv[gc] * s1[gc])?, per_channel(&|gc| s0[gc])?))
    }

    /// dx of [`Normalise::bwd`] at input x and weight values wv (output y, output gradient
    /// dy), with the sums [S0 per (g, c), then S1 per (g, c)] it was made from.
    fn input_grad(&self, x: &Tensor, wv: &[f64], y: &Tensor, dy: &Tensor) -> Result<(Tensor, Vec<f64>)> {
        self.input_grad_masked(x, wv, &act_grad(dy, y, self.act)?)
    }

    /// [`Normalise::input_grad`] from dy already through the activation ([`act_grad`]). In a
    /// distributed step the sums are all ranks', and those returned for the parameters'
    /// gradients are rank 0's alone, zeros elsewhere: the trainer's sum over ranks is then
    /// the single process's value exactly.
    pub(super) fn input_grad_masked(&self, x: &Tensor, wv: &[f64], dy: &Tensor) -> Result<(Tensor, Vec<f64>)> {
        let d = self.d;
        let mean = Arc::new(self.mean().to_vec());
        let sums: Vec<f64> = dy
            .apply_op2_no_bwd(x, &GradSums { d, mean: mean.clone() })?
            .to_dtype(DType::F64)?
            .flatten_all()?
            .to_vec1()?;
        let (s0, s1) = sums.split_at(d.g * d.c);
        let (inv, n) = (self.inv_std(), self.count);
        let k: Vec<[f64; 3]> = (0..d.g * d.c)
            .map(|gc| {
                let a = wv[gc % d.c] * inv[gc];
                let bx = -a * inv[gc] * inv[gc] * s1[gc] / n;
                [a, bx, -a * s0[gc] / n - bx * mean[gc]]
            })
            .collect();
        let dx = dy.apply_op2_no_bwd(x, &Affine { d, k })?;
        match crate::dist::current() {
            Some(c) if c.rank() != 0 => Ok((dx, vec![0.0; sums.len()])),
            _ => Ok((dx, sums)),
        }
    }
}

impl Normalise {
    /// The op for contiguous x, holding its statistics (also returned, as [2, G, C]); `what`
    /// names the caller in the error for a slope below 0.
    pub(super) fn of(x: &Tensor, d: Dims, eps: f64, act: Option<f64>, what: &str) -> Result<(Self, Tensor)> {
        if let Some(s) = act {
            check_output_mask_slope(what, s)?;
        }
        let moments = Moments { d, count: OnceLock::new() };
        let stats = x.apply_op1_no_bwd(&moments)?;
        let count = moments.count.get().copied().unwrap_or(d.count());
        let op =
            Normalise { d, eps, stats: Arc::new(stats.to_dtype(DType::F64)?.flatten_all()?.to_vec1()?), count, act };
        Ok((op, stats))
    }
}

/// Statistics, then the normalisation op holding them ([`NormaliseAdd`] with a residual r).
fn normalise(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    r: Option<&Tensor>,
    d: Dims,
    eps: f64,
    act: Option<f64>,
) -> Result<(Tensor, Tensor)> {
    let x = x.contiguous()?;
    let (op, stats) = Normalise::of(&x, d, eps, act, "channel norm")?;
    let y = match r {
        None => x.apply_op3(&w.contiguous()?, &b.contiguous()?, op)?,
        Some(r) => x.apply_op3(&Tensor::cat(&[w, b], 0)?, &r.contiguous()?, NormaliseAdd(op))?,
    };
    Ok((y, stats))
}

/// Per-channel normalisation of x [N, C] over all N rows (biased variance, no affine): the
/// reference's InstanceNorm1d applied to the stacked point batch; then, with `act`, a leaky
/// ReLU of that slope (>= 0), bit for bit as the separate op.
pub fn instance_norm_rows(x: &Tensor, eps: f64, act: Option<f64>) -> Result<Tensor> {
    let (n, c) = x.dims2()?;
    let (ones, zeros) = (Tensor::ones(c, x.dtype(), x.device())?, Tensor::zeros(c, x.dtype(), x.device())?);
    Ok(normalise(x, &ones, &zeros, None, Dims { g: 1, o: n, c, i: 1 }, eps, act)?.0)
}

/// BatchNorm2d of x [S, C, H, W] with batch statistics taken separately for each of `groups`
/// consecutive groups of S / groups images, then weight [C] and bias [C], then with a
/// residual r (x's shape) + r ([`NormaliseAdd`]), then with `act` a leaky ReLU of that slope
/// (>= 0; 0 is relu). Returns y and the statistics used, mean and biased variance, each
/// [groups, C] (no gradient).
pub fn batch_norm_train(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    r: Option<&Tensor>,
    groups: usize,
    eps: f64,
    act: Option<f64>,
) -> Result<(Tensor, Tensor, Tensor)> {
    let (s, c, h, w) = x.dims4()?;
    if groups == 0 || s % groups != 0 {
        bail!("batch_norm_train: {s} images do not split into {groups} groups");
    }
    if let Some(r) = r {
        if r.dims() != x.dims() {
            bail!("batch_norm_train: a residual of {:?} for {:?}", r.dims(), x.dims());
        }
        // Concatenated, a weight and bias of the wrong sizes would split at the wrong place.
        if weight.dims() != [c] || bias.dims() != [c] {
            bail!("batch_norm_train: weight {:?} and bias {:?} for {c} channels", weight.dims(), bias.dims());
        }
    }
    let d = Dims { g: groups, o: s / groups, c, i: h * w };
    let (y, stats) = normalise(x, weight, bias, r, d, eps, act)?;
    Ok((y, stats.get(0)?, stats.get(1)?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::conv::tests::{rel, vjp};
    use crate::kernels::gradcheck::{bits, check, uniform};
    use candle_core::D;

    /// The composed candle formula the fused op replaces (model/visual.rs before it).
    fn bn_composed(x: &Tensor, w: &Tensor, b: &Tensor, g: usize, eps: f64) -> Result<[Tensor; 3]> {
        let (s, c, h, wd) = x.dims4()?;
        let xg = x.reshape((g, s / g, c, h * wd))?.transpose(1, 2)?.contiguous()?.reshape((g, c, ()))?;
        let mu = xg.mean_keepdim(D::Minus1)?;
        let xc = xg.broadcast_sub(&mu)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        let y = xc.broadcast_div(&(&var + eps)?.sqrt()?)?;
        let y = y.broadcast_mul(&w.reshape((1, c, 1))?)?.broadcast_add(&b.reshape((1, c, 1))?)?;
        let y = y.reshape((g, c, s / g, h * wd))?.transpose(1, 2)?.contiguous()?.reshape((s, c, h, wd))?;
        Ok([y, mu.squeeze(2)?, var.squeeze(2)?])
    }

    /// The composed formula of model/kpconv.rs.
    fn in_composed(x: &Tensor, eps: f64) -> Result<Tensor> {
        let xt = x.t()?.contiguous()?;
        let mu = xt.mean_keepdim(D::Minus1)?;
        let xc = xt.broadcast_sub(&mu)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        xc.broadcast_div(&(var + eps)?.sqrt()?)?.t()?.contiguous()
    }

    #[test]
    fn batch_norm_gradients_match_finite_differences() {
        for (i, &(shape, groups)) in [([4, 3, 5, 6], 2), ([3, 2, 3, 5], 1), ([6, 4, 1, 1], 3)].iter().enumerate() {
            let x = uniform(&shape, -1.0, 2.0, 70 + i as u64);
            let w = uniform(&[shape[1]], 0.5, 1.5, 80 + i as u64);
            let b = uniform(&[shape[1]], -0.5, 0.5, 90 + i as u64);
            check(&[x, w, b], |t| Ok(batch_norm_train(&t[0], &t[1], &t[2], None, groups, 1e-5, None)?.0), 25, 1e-6);
        }
    }

    #[test]
    fn instance_norm_gradients_match_finite_differences() {
        for (i, shape) in [[7, 5], [40, 3], [3, 1]].iter().enumerate() {
            let x = uniform(shape, -1.0, 2.0, 100 + i as u64);
            check(&[x], |t| instance_norm_rows(&t[0], 1e-5, None), 25, 1e-6);
        }
    }

    /// Large enough that parallel tasks span several groups and a task boundary falls inside a
    /// group: forward, statistics and every gradient against the composed candle ops.
    #[test]
    fn batch_norm_agrees_with_the_composed_candle_ops() {
        let (shape, groups) = ([4, 8, 32, 40], 2);
        let x = uniform(&shape, -1.0, 3.0, 110);
        let w = uniform(&[8], 0.5, 1.5, 111);
        let b = uniform(&[8], -0.5, 0.5, 112);
        for (dtype, tol) in [(DType::F64, 1e-12), (DType::F32, 1e-5)] {
            let inputs: Vec<Tensor> = [&x, &w, &b].iter().map(|t| t.to_dtype(dtype).unwrap()).collect();
            let (_, mean, var) =
                batch_norm_train(&inputs[0], &inputs[1], &inputs[2], None, groups, 1e-5, None).unwrap();
            let [_, mean_c, var_c] = bn_composed(&inputs[0], &inputs[1], &inputs[2], groups, 1e-5).unwrap();
            let ours = vjp(&inputs, |t| Ok(batch_norm_train(&t[0], &t[1], &t[2], None, groups, 1e-5, None)?.0));
            let comp = vjp(&inputs, |t| Ok(bn_composed(&t[0], &t[1], &t[2], groups, 1e-5)?[0].clone()));
            let e = rel(&[&ours[..], &[mean, var]].concat(), &[&comp[..], &[mean_c, var_c]].concat());
            eprintln!(
                "batch norm {dtype:?}: rel err y {:.1e} dx {:.1e} dw {:.1e} db {:.1e} mean {:.1e} var {:.1e}",
                e[0], e[1], e[2], e[3], e[4], e[5]
            );
            assert!(e.iter().all(|&e| e < tol), "{dtype:?}: {e:?}");
        }
    }

    #[test]
    fn instance_norm_agrees_with_the_composed_candle_ops() {
        let x = uniform(&[5000, 16], -1.0, 3.0, 120);
        for (dtype, tol) in [(DType::F64, 1e-12), (DType::F32, 1e-5)] {
            let x = x.to_dtype(dtype).unwrap();
            let e = rel(
                &vjp(std::slice::from_ref(&x), |t| instance_norm_rows(&t[0], 1e-5, None)),
                &vjp(&[x], |t| in_composed(&t[0], 1e-5)),
            );
            eprintln!("instance norm {dtype:?}: rel err y {:.1e} dx {:.1e}", e[0], e[1]);
            assert!(e.iter().all(|&e| e < tol), "{dtype:?}: {e:?}");
        }
    }

    /// f32 data far from zero: the shifted sums keep the variance exact to f32 rounding,
    /// where a plain E[x²] - E[x]² in f32 would lose it entirely.
    #[test]
    fn statistics_of_offset_data_match_a_two_pass_f64_computation() {
        let x = (uniform(&[3000, 2], -1.0, 1.0, 130) + 1e4).unwrap().to_dtype(DType::F32).unwrap();
        let (_, mean, var) = batch_norm_train(
            &x.reshape((3000, 2, 1, 1)).unwrap(),
            &Tensor::ones(2, DType::F32, x.device()).unwrap(),
            &Tensor::zeros(2, DType::F32, x.device()).unwrap(),
            None,
            1,
            1e-5,
            None,
        )
        .unwrap();
        let xv: Vec<Vec<f32>> = x.to_vec2().unwrap();
        let (mean, var): (Vec<Vec<f32>>, Vec<Vec<f32>>) = (mean.to_vec2().unwrap(), var.to_vec2().unwrap());
        for c in 0..2 {
            let m = xv.iter().map(|r| r[c] as f64).sum::<f64>() / 3000.0;
            let v = xv.iter().map(|r| (r[c] as f64 - m).powi(2)).sum::<f64>() / 3000.0;
            assert!((mean[0][c] as f64 - m).abs() < 1e-3, "mean {} vs {m}", mean[0][c]);
            assert!((var[0][c] as f64 / v - 1.0).abs() < 1e-6, "var {} vs {v}", var[0][c]);
        }
    }

    /// The activation inside the norm gives the bits of the norm followed by the activation,
    /// forward and every gradient (its mask comes from the output).
    #[test]
    fn norm_with_activation_equals_the_two_ops_bit_for_bit() {
        use crate::kernels::activation::leaky_relu;
        // 8 slabs of 6 x 1600 in tasks of 3 (the last of 2); 10000 rows in tasks of 4096.
        let x = uniform(&[8, 6, 40, 40], -1.0, 3.0, 150).to_dtype(DType::F32).unwrap();
        let w = uniform(&[6], 0.5, 1.5, 151).to_dtype(DType::F32).unwrap();
        let b = uniform(&[6], -0.5, 0.5, 152).to_dtype(DType::F32).unwrap();
        let rows = uniform(&[10000, 8], -1.0, 3.0, 153).to_dtype(DType::F32).unwrap();
        for slope in [0.0, 0.1] {
            let inputs = [x.clone(), w.clone(), b.clone()];
            let fused = vjp(&inputs, |t| Ok(batch_norm_train(&t[0], &t[1], &t[2], None, 2, 1e-5, Some(slope))?.0));
            let apart =
                vjp(&inputs, |t| leaky_relu(&batch_norm_train(&t[0], &t[1], &t[2], None, 2, 1e-5, None)?.0, slope));
            assert_eq!(bits(&fused), bits(&apart), "batch norm, slope {slope}");
            let negative = fused[0].le(0f32).unwrap().to_dtype(DType::F32).unwrap().sum_all().unwrap();
            assert!(negative.to_scalar::<f32>().unwrap() > 100.0, "too few masked values to test the mask");
            let rows = std::slice::from_ref(&rows);
            let fused = vjp(rows, |t| instance_norm_rows(&t[0], 1e-5, Some(slope)));
            let apart = vjp(rows, |t| leaky_relu(&instance_norm_rows(&t[0], 1e-5, None)?, slope));
            assert_eq!(bits(&fused), bits(&apart), "instance norm, slope {slope}");
        }
        check(&[uniform(&[40, 3], -1.0, 2.0, 154)], |t| instance_norm_rows(&t[0], 1e-5, Some(0.1)), 25, 1e-6);
        assert!(instance_norm_rows(&rows, 1e-5, Some(-0.1)).is_err());
    }

    /// With a residual, train-mode BatchNorm gives the bits of the norm, the add and the
    /// activation, value and every gradient, across parallel tasks and groups; finite
    /// differences; a residual of another shape is refused.
    #[test]
    fn batch_norm_with_a_residual_equals_the_norm_then_the_join() {
        use crate::kernels::activation::leaky_relu;
        let f32 = |t: Tensor| t.to_dtype(DType::F32).unwrap();
        let (x, r) = (f32(uniform(&[8, 6, 40, 40], -1.0, 3.0, 200)), f32(uniform(&[8, 6, 40, 40], -2.0, 2.0, 201)));
        let (w, b) = (f32(uniform(&[6], 0.5, 1.5, 202)), f32(uniform(&[6], -0.5, 0.5, 203)));
        let inputs = [x, w, b, r];
        for slope in [0.0, 0.1] {
            let fused =
                vjp(&inputs, |t| Ok(batch_norm_train(&t[0], &t[1], &t[2], Some(&t[3]), 2, 1e-5, Some(slope))?.0));
            let apart = vjp(&inputs, |t| {
                leaky_relu(&(batch_norm_train(&t[0], &t[1], &t[2], None, 2, 1e-5, None)?.0 + &t[3])?, slope)
            });
            assert_eq!(bits(&fused), bits(&apart), "slope {slope}");
        }
        let small = |seed| uniform(&[4, 3, 2, 5], -1.0, 1.0, seed);
        let (w, b) = (uniform(&[3], 0.5, 1.5, 204), uniform(&[3], -0.5, 0.5, 205));
        check(
            &[small(206), w, b, small(207)],
            |t| Ok(batch_norm_train(&t[0], &t[1], &t[2], Some(&t[3]), 2, 1e-5, Some(0.1))?.0),
            30,
            1e-6,
        );
        let short = inputs[3].narrow(1, 0, 5).unwrap();
        assert!(batch_norm_train(&inputs[0], &inputs[1], &inputs[2], Some(&short), 2, 1e-5, Some(0.0)).is_err());
    }

    /// Each rank's y = f(inputs) and gradients of sum(y c), the ranks threads of one process
    /// whose norms take their statistics over all of them (one rank: the plain op).
    fn ranks_vjp(
        parts: &[Vec<Tensor>],
        cs: &[Tensor],
        f: impl Fn(&[Tensor]) -> Result<Tensor> + Sync,
    ) -> Vec<Vec<Tensor>> {
        use candle_core::Var;
        let dist = crate::dist::local(parts.len());
        std::thread::scope(|s| {
            let runs: Vec<_> = parts
                .iter()
                .zip(cs)
                .zip(&dist)
                .map(|((inputs, c), d)| {
                    let f = &f;
                    s.spawn(move || {
                        crate::dist::scoped(d, || {
                            let vars: Vec<Var> = inputs.iter().map(|t| Var::from_tensor(t).unwrap()).collect();
                            let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
                            let y = f(&ts).unwrap();
                            let g = (&y * c).unwrap().sum_all().unwrap().backward().unwrap();
                            std::iter::once(y).chain(vars.iter().map(|v| g.get(v).unwrap().clone())).collect()
                        })
                    })
                })
                .collect();
            runs.into_iter().map(|h| h.join().unwrap()).collect()
        })
    }

    /// Split over ranks (unevenly, for the rows), the norms equal the whole batch's: values,
    /// input gradients, and parameter gradients once summed over ranks; each rank alone
    /// (statistics of its own slice) is far off, so the comparison can fail.
    #[test]
    fn norms_split_over_ranks_equal_the_whole_batch() {
        let cat = |ts: Vec<Tensor>, dim| Tensor::cat(&ts, dim).unwrap();
        let sum = |ts: Vec<Tensor>| ts.into_iter().reduce(|a, b| (a + b).unwrap()).unwrap();
        let (n, split) = (50, 20);
        let rows = uniform(&[n, 6], -1.0, 3.0, 300);
        let (w, r) = (uniform(&[5, 6], -0.5, 0.5, 301), uniform(&[n, 5], -1.0, 1.0, 302));
        let c = uniform(&[n, 5], -1.0, 1.0, 303);
        let by_rows = |t: &Tensor| [t.narrow(0, 0, split).unwrap(), t.narrow(0, split, n - split).unwrap()];
        let check_rows = |whole: &[Tensor], f: &(dyn Fn(&[Tensor]) -> Result<Tensor> + Sync), shared: &[bool]| {
            // Both ops below give 5 channels, c's.
            let want = &ranks_vjp(&[whole.to_vec()], std::slice::from_ref(&c), f)[0];
            let parts: Vec<Vec<Tensor>> = (0..2)
                .map(|k| {
                    whole.iter().zip(shared).map(|(t, &s)| if s { t.clone() } else { by_rows(t)[k].clone() }).collect()
                })
                .collect();
            let cs = by_rows(&c);
            let got = ranks_vjp(&parts, &cs, f);
            let alone: Vec<Vec<Tensor>> =
                (0..2).map(|k| ranks_vjp(&parts[k..k + 1], &cs[k..k + 1], f).remove(0)).collect();
            let join = |rs: &[Vec<Tensor>]| -> Vec<Tensor> {
                (0..want.len())
                    .map(|i| {
                        let each: Vec<Tensor> = rs.iter().map(|r| r[i].clone()).collect();
                        if i > 0 && shared[i - 1] {
                            sum(each)
                        } else {
                            cat(each, 0)
                        }
                    })
                    .collect()
            };
            let (e, off) = (rel(&join(&got), want), rel(&join(&alone), want));
            assert!(e.iter().all(|&e| e < 1e-12), "split over ranks: {e:?}");
            assert!(off[0] > 1e-3, "each rank alone should differ: {off:?}");
        };
        check_rows(
            std::slice::from_ref(&rows.narrow(1, 0, 5).unwrap()),
            &|t| instance_norm_rows(&t[0], 1e-5, Some(0.1)),
            &[false],
        );
        check_rows(
            &[rows.clone(), w.clone(), r.clone()],
            &|t| crate::kernels::norm::linear_instance_norm_add(&t[0], &t[1], &t[2], 1e-5, Some(0.1)),
            &[false, true, false],
        );
        // BatchNorm over 2 view groups of 4 images: rank k holds images 2k, 2k + 1 of each.
        let x = uniform(&[8, 3, 4, 5], -1.0, 3.0, 310);
        let (bw, bb) = (uniform(&[3], 0.5, 1.5, 311), uniform(&[3], -0.5, 0.5, 312));
        let cx = uniform(&[8, 3, 4, 5], -1.0, 1.0, 313);
        let f = |t: &[Tensor]| Ok(batch_norm_train(&t[0], &t[1], &t[2], None, 2, 1e-5, Some(0.0))?.0);
        let want = &ranks_vjp(&[vec![x.clone(), bw.clone(), bb.clone()]], std::slice::from_ref(&cx), f)[0];
        let mine =
            |t: &Tensor, k: usize| cat(vec![t.narrow(0, 2 * k, 2).unwrap(), t.narrow(0, 4 + 2 * k, 2).unwrap()], 0);
        let parts: Vec<Vec<Tensor>> = (0..2).map(|k| vec![mine(&x, k), bw.clone(), bb.clone()]).collect();
        let got = ranks_vjp(&parts, &[mine(&cx, 0), mine(&cx, 1)], f);
        let back = |i: usize| {
            let [a, b] = [&got[0][i], &got[1][i]].map(|t| [t.narrow(0, 0, 2).unwrap(), t.narrow(0, 2, 2).unwrap()]);
            cat(vec![a[0].clone(), b[0].clone(), a[1].clone(), b[1].clone()], 0)
        };
        let joined = [
            back(0),
            back(1),
            sum(vec![got[0][2].clone(), got[1][2].clone()]),
            sum(vec![got[0][3].clone(), got[1][3].clone()]),
        ];
        let e = rel(&joined, want);
        assert!(e.iter().all(|&e| e < 1e-12), "batch norm split over ranks: {e:?}");
    }

    #[test]
    fn batch_norm_rejects_groups_that_do_not_divide_the_batch() {
        let x = uniform(&[3, 2, 2, 2], -1.0, 1.0, 140);
        let (w, b) = (uniform(&[2], 0.5, 1.5, 141), uniform(&[2], -0.5, 0.5, 142));
        assert!(batch_norm_train(&x, &w, &b, None, 2, 1e-5, None).is_err());
        assert!(batch_norm_train(&x, &w, &b, None, 0, 1e-5, None).is_err());
        assert!(batch_norm_train(&x, &uniform(&[3], 0.5, 1.5, 143), &b, None, 1, 1e-5, None).is_err());
    }
}
