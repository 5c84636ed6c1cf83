//! Activations with torch's derivative at 0: candle's relu passes the gradient where x == 0
//! (its mask is x >= 0) and its leaky_relu, built from maximum/minimum, passes both branches
//! there (1.1 x). Here the masks are x > 0, held constant.

use candle_core::{Result, Tensor};

fn positive(x: &Tensor) -> Result<Tensor> {
    x.gt(0.0)?.to_dtype(x.dtype())
}

pub fn relu(x: &Tensor) -> Result<Tensor> {
    x * positive(x)?
}

pub fn leaky_relu(x: &Tensor, slope: f64) -> Result<Tensor> {
    let m = positive(x)?;
    // 1 where x > 0, `slope` elsewhere.
    x * ((m * (1.0 - slope))? + slope)?
}

/// PReLU with one learnt slope (a 1-element tensor).
pub fn prelu(x: &Tensor, slope: &Tensor) -> Result<Tensor> {
    let m = positive(x)?;
    let neg = (x * (1.0 - &m)?)?;
    (x * m)? + neg.broadcast_mul(slope)?
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::ops::gradcheck::{check, uniform};
    use candle_core::{Device, Var};

    #[test]
    fn values_and_gradients_including_zero() {
        let x = Var::new(&[-2.0f64, 0.0, 3.0], &Device::Cpu).unwrap();
        let a = Var::new(&[0.25f64], &Device::Cpu).unwrap();
        let cases: [(Box<dyn Fn(&Tensor) -> Tensor>, [f64; 3], [f64; 3]); 3] = [
            (Box::new(|t| relu(t).unwrap()), [0.0, 0.0, 3.0], [0.0, 0.0, 1.0]),
            (Box::new(|t| leaky_relu(t, 0.1).unwrap()), [-0.2, 0.0, 3.0], [0.1, 0.1, 1.0]),
            (Box::new(|t| prelu(t, a.as_tensor()).unwrap()), [-0.5, 0.0, 3.0], [0.25, 0.25, 1.0]),
        ];
        for (f, val, grad) in cases {
            let y = f(x.as_tensor());
            assert_eq!(y.to_vec1::<f64>().unwrap(), val);
            let g = y.sum_all().unwrap().backward().unwrap();
            assert_eq!(g.get(&x).unwrap().to_vec1::<f64>().unwrap(), grad);
        }
        // d prelu / d slope = sum of the negative inputs.
        let g = prelu(x.as_tensor(), a.as_tensor()).unwrap().sum_all().unwrap().backward().unwrap();
        assert_eq!(g.get(&a).unwrap().to_vec1::<f64>().unwrap(), vec![-2.0]);
        // Away from 0, against finite differences.
        let x = uniform(&[40], 0.1, 1.0, 4);
        let signs = Tensor::from_vec(
            (0..40).map(|i| if i % 2 == 0 { 1.0 } else { -1.0 }).collect::<Vec<f64>>(),
            40,
            &Device::Cpu,
        )
        .unwrap();
        let x = (x * signs).unwrap();
        check(&[x.clone()], |t| leaky_relu(&t[0], 0.1), 20, 1e-6);
        check(&[x, Tensor::new(&[0.3f64], &Device::Cpu).unwrap()], |t| prelu(&t[0], &t[1]), 20, 1e-6);
    }
}
