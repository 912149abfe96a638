//! The encoders' dense layer (`y = x·Wᵀ + b` with PyTorch's `[out, in]` weights), LayerNorm
//! and softmax, each with a fast inference path and a differentiable one.
//!
//! On the CPU with the `openblas` feature (default) the product runs as one `sgemm` of
//! the flattened batch through the system OpenBLAS, about twice candle's own CPU GEMM on
//! the 394×768×3072 products of a two-view ViT step; elsewhere it is candle's matmul.
//! Operands that carry a gradient graph (`train-encoder`: the weights are `Var`s) take
//! candle's differentiable ops instead: OpenBLAS and candle 0.11's fused LayerNorm and
//! softmax pass no gradient.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

#[derive(Clone, Debug)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Linear {
        Linear { weight, bias }
    }
}

/// `Linear(in, out)` with a bias, keys `weight` and `bias`.
pub fn linear(input: usize, output: usize, vb: VarBuilder) -> Result<Linear> {
    Ok(Linear::new(
        vb.get((output, input), "weight")?,
        Some(vb.get(output, "bias")?),
    ))
}

/// `Linear(in, out, bias=False)`.
pub fn linear_no_bias(input: usize, output: usize, vb: VarBuilder) -> Result<Linear> {
    Ok(Linear::new(vb.get((output, input), "weight")?, None))
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let (&k, lead) = dims.split_last().expect("a tensor of rank ≥ 1");
        let m: usize = lead.iter().product();
        let n = self.weight.dim(0)?;
        let x2 = x.reshape((m, k))?;
        let y = matmul_wt(&x2, &self.weight)?;
        let y = match &self.bias {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        };
        let mut out = lead.to_vec();
        out.push(n);
        y.reshape(out)
    }
}

/// `x [m, k] · wᵀ` for `w [n, k]`.
fn matmul_wt(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    Ok(batched_matmul(&x.unsqueeze(0)?, &w.unsqueeze(0)?, true)?.squeeze(0)?)
}

/// `a [B, m, k] · b [B, k, n]`, or `· b[i]ᵀ` for `b [B, n, k]` when `transpose_b`:
/// the attention products, one `sgemm` per batch entry through OpenBLAS on the CPU.
#[cfg(feature = "openblas")]
pub fn batched_matmul(a: &Tensor, b: &Tensor, transpose_b: bool) -> Result<Tensor> {
    use candle_core::{DType, Storage};
    if !a.device().is_cpu()
        || a.dtype() != DType::F32
        || b.dtype() != DType::F32
        || a.track_op()
        || b.track_op()
    {
        return fallback(a, b, transpose_b);
    }
    let a = a.contiguous()?;
    let b = b.contiguous()?;
    let (batch, m, k) = a.dims3()?;
    let (bb, b1, b2) = b.dims3()?;
    let n = if transpose_b { b1 } else { b2 };
    let kb = if transpose_b { b2 } else { b1 };
    if bb != batch || kb != k {
        candle_core::bail!(
            "batched_matmul: {:?} · {:?} (transpose_b = {transpose_b})",
            a.dims(),
            b.dims()
        );
    }
    let mut out = vec![0f32; batch * m * n];
    {
        let (as_, al) = a.storage_and_layout();
        let (bs, bl) = b.storage_and_layout();
        let (Storage::Cpu(as_), Storage::Cpu(bs)) = (&*as_, &*bs) else {
            unreachable!("checked: CPU tensors")
        };
        let av = &as_.as_slice::<f32>()?[al.start_offset()..];
        let bv = &bs.as_slice::<f32>()?[bl.start_offset()..];
        let (tb, ldb) = if transpose_b {
            (cblas_sys::CBLAS_TRANSPOSE::CblasTrans, k)
        } else {
            (cblas_sys::CBLAS_TRANSPOSE::CblasNoTrans, n)
        };
        for i in 0..batch {
            // SAFETY: contiguous row-major operands of the checked shapes; each call reads
            // its own a/b slices and writes its own m·n block of out.
            unsafe {
                cblas_sys::cblas_sgemm(
                    cblas_sys::CBLAS_LAYOUT::CblasRowMajor,
                    cblas_sys::CBLAS_TRANSPOSE::CblasNoTrans,
                    tb,
                    m as i32,
                    n as i32,
                    k as i32,
                    1.0,
                    av[i * m * k..].as_ptr(),
                    k as i32,
                    bv[i * k * n..].as_ptr(),
                    ldb as i32,
                    0.0,
                    out[i * m * n..].as_mut_ptr(),
                    n as i32,
                );
            }
        }
    }
    Tensor::from_vec(out, (batch, m, n), a.device())
}

#[cfg(not(feature = "openblas"))]
pub fn batched_matmul(a: &Tensor, b: &Tensor, transpose_b: bool) -> Result<Tensor> {
    fallback(a, b, transpose_b)
}

/// PyTorch's `nn.LayerNorm` over the last dimension: candle's fused kernel at inference,
/// composed ops when a gradient is needed.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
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
            candle_nn::ops::layer_norm_slow(x, &self.weight, &self.bias, self.eps as f32)
        } else {
            candle_nn::ops::layer_norm(&x.contiguous()?, &self.weight, &self.bias, self.eps as f32)
        }
    }
}

/// Softmax over the last dimension (fused unless a gradient is needed).
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if x.track_op() {
        candle_nn::ops::softmax(x, candle_core::D::Minus1)
    } else {
        candle_nn::ops::softmax_last_dim(&x.contiguous()?)
    }
}

fn fallback(a: &Tensor, b: &Tensor, transpose_b: bool) -> Result<Tensor> {
    if transpose_b {
        a.matmul(&b.t()?)
    } else {
        a.matmul(b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn matches_candle_matmul_on_a_batch() {
        let d = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (2, 5, 7), &d).unwrap();
        let w = Tensor::randn(0f32, 1.0, (3, 7), &d).unwrap();
        let b = Tensor::randn(0f32, 1.0, 3, &d).unwrap();
        let ours = Linear::new(w.clone(), Some(b.clone())).forward(&x).unwrap();
        let want = candle_nn::Linear::new(w, Some(b)).forward(&x).unwrap();
        assert_eq!(ours.dims(), &[2, 5, 3]);
        let d = (ours - want)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(d < 1e-5, "{d}");
    }

    #[test]
    fn batched_matmul_matches_candle_both_ways() {
        let d = Device::Cpu;
        let a = Tensor::randn(0f32, 1.0, (3, 4, 6), &d).unwrap();
        let b = Tensor::randn(0f32, 1.0, (3, 6, 5), &d).unwrap();
        let bt = b.transpose(1, 2).unwrap().contiguous().unwrap();
        for (ours, want) in [
            (
                batched_matmul(&a, &b, false).unwrap(),
                a.matmul(&b).unwrap(),
            ),
            (
                batched_matmul(&a, &bt, true).unwrap(),
                a.matmul(&b).unwrap(),
            ),
        ] {
            let d = (ours - want)
                .unwrap()
                .abs()
                .unwrap()
                .flatten_all()
                .unwrap()
                .max(0)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(d < 1e-5, "{d}");
        }
    }
}
