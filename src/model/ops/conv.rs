//! 2-D convolution, NCHW, square kernels, symmetric zero padding.

use candle_core::{Result, Tensor};

/// conv2d(x [B, Ci, H, W], w [Co, Ci, k, k]) with `stride` and `pad`.
pub fn conv2d(x: &Tensor, w: &Tensor, stride: usize, pad: usize) -> Result<Tensor> {
    x.conv2d(w, pad, stride, 1, 1)
}
