//! The encoders' dense layer: `y = x·Wᵀ + b` with PyTorch's `[out, in]` weights.
//!
//! On the CPU with the `openblas` feature (default) the product runs as one `sgemm` of
//! the flattened batch through the system OpenBLAS, about twice candle's own CPU GEMM on
//! the 394×768×3072 products of a two-view ViT step; elsewhere it is candle's matmul.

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
    Ok(Linear::new(vb.get((output, input), "weight")?, Some(vb.get(output, "bias")?)))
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
#[cfg(feature = "openblas")]
fn matmul_wt(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    use candle_core::{DType, Storage};
    if !x.device().is_cpu() || x.dtype() != DType::F32 || w.dtype() != DType::F32 {
        return x.matmul(&w.t()?);
    }
    let x = x.contiguous()?;
    let w = w.contiguous()?;
    let (m, k) = x.dims2()?;
    let n = w.dim(0)?;
    let mut out = vec![0f32; m * n];
    {
        let (xs, xl) = x.storage_and_layout();
        let (ws, wl) = w.storage_and_layout();
        let (Storage::Cpu(xs), Storage::Cpu(ws)) = (&*xs, &*ws) else { unreachable!("checked: CPU tensors") };
        let xv = &xs.as_slice::<f32>()?[xl.start_offset()..];
        let wv = &ws.as_slice::<f32>()?[wl.start_offset()..];
        // SAFETY: row-major x [m,k] and w [n,k], both contiguous and at least that long;
        // out holds m·n floats; OpenBLAS reads x and w and writes only out.
        unsafe {
            cblas_sys::cblas_sgemm(
                cblas_sys::CBLAS_LAYOUT::CblasRowMajor,
                cblas_sys::CBLAS_TRANSPOSE::CblasNoTrans,
                cblas_sys::CBLAS_TRANSPOSE::CblasTrans,
                m as i32,
                n as i32,
                k as i32,
                1.0,
                xv.as_ptr(),
                k as i32,
                wv.as_ptr(),
                k as i32,
                0.0,
                out.as_mut_ptr(),
                n as i32,
            );
        }
    }
    Tensor::from_vec(out, (m, n), x.device())
}

#[cfg(not(feature = "openblas"))]
fn matmul_wt(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    x.matmul(&w.t()?)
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
        let d = (ours - want).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
        assert!(d < 1e-5, "{d}");
    }
}
