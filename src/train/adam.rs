//! Adam as the reference trains with it (torch.optim.Adam): L2 weight decay added to the
//! gradient (not decoupled), bias-corrected moments, eps added to the corrected root.

use candle_core::{Result, Tensor, Var};
use std::collections::BTreeMap;

#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdamConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for AdamConfig {
    /// reference.md 7: lr 1e-4, eps 1e-4, weight decay 1e-6, default betas.
    fn default() -> Self {
        AdamConfig { lr: 1e-4, beta1: 0.9, beta2: 0.999, eps: 1e-4, weight_decay: 1e-6 }
    }
}

/// Moments per parameter name and the step count: everything a resumed run needs.
pub struct Adam {
    pub cfg: AdamConfig,
    pub step: u64,
    pub m: BTreeMap<String, Tensor>,
    pub v: BTreeMap<String, Tensor>,
}

impl Adam {
    pub fn new(cfg: AdamConfig) -> Self {
        Adam { cfg, step: 0, m: BTreeMap::new(), v: BTreeMap::new() }
    }

    /// One update of every parameter that has a gradient (others, e.g. the fixed kernel
    /// points and BN statistics, are left alone).
    pub fn update(&mut self, params: &BTreeMap<String, Var>, grads: &candle_core::backprop::GradStore) -> Result<()> {
        self.step += 1;
        let c = &self.cfg;
        let (bc1, bc2) = (1.0 - c.beta1.powi(self.step as i32), 1.0 - c.beta2.powi(self.step as i32));
        for (name, var) in params {
            let Some(g) = grads.get(var) else { continue };
            // Moments hold values, not graphs: without detaching, each step's moments would
            // keep every earlier step's backward graph alive.
            let p = var.as_tensor().detach();
            let g = (g.detach() + (&p * c.weight_decay)?)?;
            let m = match self.m.get(name) {
                Some(m) => ((m * c.beta1)? + (&g * (1.0 - c.beta1))?)?,
                None => (&g * (1.0 - c.beta1))?,
            };
            let v = match self.v.get(name) {
                Some(v) => ((v * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?,
                None => (g.sqr()? * (1.0 - c.beta2))?,
            };
            let denom = ((v.sqrt()? / bc2.sqrt())? + c.eps)?;
            let next = (&p - ((&m / denom)? * (c.lr / bc1))?)?;
            var.set(&next)?;
            self.m.insert(name.clone(), m);
            self.v.insert(name.clone(), v);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn first_steps_match_the_hand_computed_torch_update() {
        let p = Var::new(&[1.0f64, -2.0, 0.5], &Device::Cpu).unwrap();
        let params: BTreeMap<String, Var> = [("w".to_string(), p.clone())].into();
        let mut opt = Adam::new(AdamConfig::default());
        let g0 = [0.3f64, -1e-5, 0.0];
        let loss = |g: &[f64; 3]| (p.as_tensor() * Tensor::new(g, &Device::Cpu).unwrap()).unwrap().sum_all().unwrap();
        opt.update(&params, &loss(&g0).backward().unwrap()).unwrap();
        let got: Vec<f64> = p.as_tensor().to_vec1().unwrap();
        // Step 1 (GOLDEN.md): p - 1e-4 g' / (|g'| + 1e-4), g' = g + 1e-6 p.
        for ((&x, &g), &p0) in got.iter().zip(&g0).zip(&[1.0, -2.0, 0.5]) {
            let gp = g + 1e-6 * p0;
            let want = p0 - 1e-4 * gp / (gp.abs() + 1e-4);
            assert!((x - want).abs() < 1e-15, "{x} vs {want}");
        }
        // Step 2 by the textbook formulas.
        let p1 = got.clone();
        let g1 = [-0.1f64, 2e-5, 0.4];
        opt.update(&params, &loss(&g1).backward().unwrap()).unwrap();
        let got2: Vec<f64> = p.as_tensor().to_vec1().unwrap();
        for i in 0..3 {
            let ga = g0[i] + 1e-6 * [1.0, -2.0, 0.5][i];
            let gb = g1[i] + 1e-6 * p1[i];
            let m = 0.9 * 0.1 * ga + 0.1 * gb;
            let v = 0.999 * 0.001 * ga * ga + 0.001 * gb * gb;
            let want = p1[i] - 1e-4 / (1.0 - 0.81) * m / ((v / (1.0 - 0.999f64.powi(2))).sqrt() + 1e-4);
            assert!((got2[i] - want).abs() < 1e-14, "{} vs {want}", got2[i]);
        }
        assert_eq!(opt.step, 2);
    }
}
