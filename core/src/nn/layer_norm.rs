//! PyTorch's `nn.LayerNorm` over the last dimension, the one LayerNorm of the encoders and
//! the policy: a vectorised pass at inference, the op with a gradient when one is needed.

use crate::cpu::team::par_rows;
use crate::cpu::with_f32;
use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

/// PyTorch's `nn.LayerNorm` over the last dimension: [`layer_norm_inference`] at inference,
/// [`crate::nn::ops::layer_norm`] when a gradient is needed.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    pub(crate) weight: Tensor,
    pub(crate) bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    /// The inference pass when `fast`, else the op with a gradient whatever the operands
    /// (the policy picks per call: a training step's LayerNorms must be differentiable).
    pub fn apply(&self, x: &Tensor, fast: bool) -> Result<Tensor> {
        if fast {
            layer_norm_inference(x, &self.weight, &self.bias, self.eps as f32)
        } else {
            crate::nn::ops::layer_norm(x, &self.weight, &self.bias, self.eps as f32)
        }
    }
}

/// `nn.LayerNorm(size, eps)`, keys `weight` and `bias`.
pub fn layer_norm(size: usize, eps: f64, vb: VarBuilder) -> Result<LayerNorm> {
    Ok(LayerNorm {
        weight: vb.get_with_hints(size, "weight", candle_nn::Init::Const(1.0))?,
        bias: vb.get_with_hints(size, "bias", candle_nn::Init::Const(0.0))?,
        eps,
    })
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if x.track_op() || self.weight.track_op() {
            crate::nn::ops::layer_norm(x, &self.weight, &self.bias, self.eps as f32)
        } else {
            layer_norm_inference(x, &self.weight, &self.bias, self.eps as f32)
        }
    }
}

/// LayerNorm over the last dimension at inference. On the CPU in f32: two passes per row
/// (mean, then the centred variance) on this thread, in vectorised lanes — candle's kernel
/// runs one serial chain per row on rayon's threads, which at a policy step's 85 rows cost
/// more in hand-offs than the arithmetic (and woke a second thread pool beside MKL's).
pub(crate) fn layer_norm_inference(x: &Tensor, w: &Tensor, b: &Tensor, eps: f32) -> Result<Tensor> {
    let x = x.contiguous()?;
    let plain = |t: &Tensor| t.device().is_cpu() && t.dtype() == candle_core::DType::F32;
    if !(plain(&x) && plain(w) && plain(b)) {
        return candle_nn::ops::layer_norm(&x, w, b, eps);
    }
    let (w, b) = (w.to_vec1::<f32>()?, b.to_vec1::<f32>()?);
    let n = w.len();
    if x.dims().last() != Some(&n) || b.len() != n {
        candle_core::bail!("LayerNorm({n}) on {:?}", x.dims());
    }
    let out = with_f32(&x, |xv| {
        let mut out = crate::cpu::kernels::scratch(xv.len());
        par_rows(&mut out, n, |rows, o| {
            crate::cpu::kernels::layer_norm_rows(&xv[rows.start * n..rows.end * n], &w, &b, eps, o)
        });
        Ok(out)
    })?;
    Tensor::from_vec(out, x.dims(), x.device())
}
