//! Differentiable ops for training on the CPU whose forward and backward passes are the
//! vectorised kernels of [`super::kernels`]: candle composes these from elementwise ops (nine
//! for a LayerNorm forward, more for its backward), each a pass over the whole batch.
//! Elsewhere (a GPU) they fall back to candle's composed ops.

use super::kernels::{
    bias_gelu_inplace, gelu_backward_inplace, layer_norm_backward_rows, layer_norm_rows, scratch,
    softmax_backward_rows, softmax_rows_inplace,
};
use super::linear::with_f32;
use candle_core::{CpuStorage, CustomOp1, CustomOp3, DType, Layout, Result, Shape, Tensor};

/// PyTorch's LayerNorm over the last dimension with gradients for `x`, `w` and `b`.
pub fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f32) -> Result<Tensor> {
    let cpu_f32 = |t: &Tensor| t.device().is_cpu() && t.dtype() == DType::F32;
    if cpu_f32(x) && cpu_f32(w) && cpu_f32(b) {
        x.contiguous()?
            .apply_op3(&w.contiguous()?, &b.contiguous()?, LayerNormOp { eps })
    } else {
        candle_nn::ops::layer_norm_slow(x, w, b, eps)
    }
}

struct LayerNormOp {
    eps: f32,
}

/// The contiguous f32 values behind a storage and layout.
fn values<'a>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
    let (CpuStorage::F32(v), Some((a, b))) = (s, l.contiguous_offsets()) else {
        candle_core::bail!("layer-norm: contiguous f32 operands only");
    };
    Ok(&v[a..b])
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, w, b) = (values(s1, l1)?, values(s2, l2)?, values(s3, l3)?);
        if l1.dims().last() != Some(&w.len()) || b.len() != w.len() {
            candle_core::bail!("LayerNorm({}) on {:?}", w.len(), l1.dims());
        }
        let mut out = scratch(x.len());
        layer_norm_rows(x, w, b, self.eps, &mut out);
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let n = w.elem_count();
        let (x, w, g) = (x.detach(), w.detach(), g.detach().contiguous()?);
        let mut dx = scratch(x.elem_count());
        let (mut dw, mut db) = (vec![0f32; n], vec![0f32; n]);
        with_f32(&x, |xv| {
            with_f32(&w, |wv| {
                with_f32(&g, |gv| {
                    layer_norm_backward_rows(xv, gv, wv, self.eps, (&mut dx, &mut dw, &mut db));
                    Ok(())
                })
            })
        })?;
        let dev = x.device();
        Ok((
            Some(Tensor::from_vec(dx, x.shape(), dev)?),
            Some(Tensor::from_vec(dw, n, dev)?),
            Some(Tensor::from_vec(db, n, dev)?),
        ))
    }
}

/// Softmax over the last dimension, each row's keys after its own position masked (exactly 0)
/// when `causal` (square `[.., t, t]` scores: the GPT's token-level mask), with a gradient.
pub fn softmax(x: &Tensor, causal: bool) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == DType::F32 {
        return x.contiguous()?.apply_op1(SoftmaxOp { causal });
    }
    let x = if causal {
        let t = x.dim(candle_core::D::Minus1)?;
        let mask: Vec<f32> = (0..t * t)
            .map(|i| {
                if i % t > i / t {
                    f32::NEG_INFINITY
                } else {
                    0.0
                }
            })
            .collect();
        let mask = Tensor::from_vec(mask, (t, t), x.device())?.to_dtype(x.dtype())?;
        x.broadcast_add(&mask)?
    } else {
        x.clone()
    };
    candle_nn::ops::softmax(&x, candle_core::D::Minus1)
}

struct SoftmaxOp {
    causal: bool,
}

impl CustomOp1 for SoftmaxOp {
    fn name(&self) -> &'static str {
        "softmax"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = values(s, l)?;
        let row = *l.dims().last().unwrap_or(&1);
        if self.causal && l.dims().len() < 2 {
            candle_core::bail!("causal softmax on {:?}: square scores only", l.dims());
        }
        let t = if self.causal {
            l.dims()[l.dims().len() - 2]
        } else {
            1
        };
        if self.causal && t != row {
            candle_core::bail!("causal softmax on {:?}: square scores only", l.dims());
        }
        let mut y = x.to_vec();
        let causal = self.causal;
        softmax_rows_inplace(&mut y, row, |i| if causal { i % t + 1 } else { row });
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, y: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let (y, g) = (y.detach(), g.detach().contiguous()?);
        let row = y.dim(candle_core::D::Minus1)?;
        let mut dx = g.flatten_all()?.to_vec1::<f32>()?;
        with_f32(&y, |yv| {
            softmax_backward_rows(yv, &mut dx, row);
            Ok(())
        })?;
        Ok(Some(Tensor::from_vec(dx, y.shape(), y.device())?))
    }
}

/// The exact-erf GELU with a gradient.
pub fn gelu(x: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == DType::F32 {
        x.contiguous()?.apply_op1(GeluOp)
    } else {
        x.gelu_erf()
    }
}

struct GeluOp;

impl CustomOp1 for GeluOp {
    fn name(&self) -> &'static str {
        "gelu-erf"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let mut y = values(s, l)?.to_vec();
        bias_gelu_inplace(&mut y, &[]);
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _y: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let (x, g) = (x.detach(), g.detach().contiguous()?);
        let mut dx = x.flatten_all()?.to_vec1::<f32>()?;
        with_f32(&g, |gv| {
            gelu_backward_inplace(&mut dx, gv);
            Ok(())
        })?;
        Ok(Some(Tensor::from_vec(dx, x.shape(), x.device())?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// Values and all three gradients against candle's composed LayerNorm.
    #[test]
    fn layer_norm_gradients_match_the_composed_ops() {
        let d = Device::Cpu;
        let x = Var::randn(0f32, 2.0, (3, 5, 37), &d).unwrap(); // rows with a 5-value tail
        let w = Var::randn(1f32, 0.3, 37, &d).unwrap();
        let b = Var::randn(0f32, 0.3, 37, &d).unwrap();
        let m = Tensor::randn(0f32, 1.0, (3, 5, 37), &d).unwrap();
        let ours = layer_norm(&x, &w, &b, 1e-5).unwrap();
        let want = candle_nn::ops::layer_norm_slow(&x, &w, &b, 1e-5).unwrap();
        let diff = |a: &Tensor, b: &Tensor| {
            (a - b)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        assert!(diff(&ours, &want) < 1e-5);
        let g1 = (ours * &m).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (want * &m).unwrap().sum_all().unwrap().backward().unwrap();
        for (name, v) in [("x", &x), ("w", &w), ("b", &b)] {
            let (a, b) = (g1.get(v).unwrap(), g2.get(v).unwrap());
            assert_eq!(a.dims(), b.dims());
            let dd = diff(a, b);
            assert!(dd < 1e-4, "d{name}: max |Δ| = {dd}");
        }
    }

    fn grads_match(ours: &Tensor, want: &Tensor, x: &Var, what: &str) {
        let m = Tensor::randn(0f32, 1.0, ours.shape(), ours.device()).unwrap();
        let diff = |a: &Tensor, b: &Tensor| {
            (a - b)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        let dv = diff(ours, want);
        assert!(dv < 1e-5, "{what}: values max |Δ| = {dv}");
        let g1 = (ours * &m).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (want * &m).unwrap().sum_all().unwrap().backward().unwrap();
        let dg = diff(g1.get(x).unwrap(), g2.get(x).unwrap());
        assert!(dg < 1e-5, "{what}: gradient max |Δ| = {dg}");
    }

    #[test]
    fn softmax_values_and_gradients_match_the_composed_ops() {
        let d = Device::Cpu;
        let x = Var::randn(0f32, 2.0, (2, 3, 19, 19), &d).unwrap();
        let t = 19;
        let mask: Vec<f32> = (0..t * t)
            .map(|i| {
                if i % t > i / t {
                    f32::NEG_INFINITY
                } else {
                    0.0
                }
            })
            .collect();
        let mask = Tensor::from_vec(mask, (t, t), &d).unwrap();
        let composed =
            candle_nn::ops::softmax(&x.broadcast_add(&mask).unwrap(), candle_core::D::Minus1)
                .unwrap();
        grads_match(&softmax(&x, true).unwrap(), &composed, &x, "causal");
        let plain = candle_nn::ops::softmax(&x, candle_core::D::Minus1).unwrap();
        grads_match(&softmax(&x, false).unwrap(), &plain, &x, "full");
    }

    #[test]
    fn gelu_values_and_gradients_match_candle() {
        let d = Device::Cpu;
        let x = Var::randn(0f32, 2.0, (4, 301), &d).unwrap();
        grads_match(&gelu(&x).unwrap(), &x.gelu_erf().unwrap(), &x, "gelu");
    }
}
