//! The dense layer (`y = x·Wᵀ + b` with PyTorch's `[out, in]` weights) of the encoders and
//! the policy, with a fast inference path (packed weights, bf16) and a differentiable one.
//!
//! On the CPU with the `mkl` feature (default) the product runs as one `sgemm` of the
//! flattened batch through Intel MKL (~3× candle's own CPU GEMM, ~1.5× OpenBLAS on the
//! 394×768×3072 products of a two-view ViT step; `openblas` links the system OpenBLAS
//! instead); elsewhere it is candle's matmul. Operands that carry a gradient graph
//! (`train`, `train-encoder`: the weights are `Var`s) take the same BLAS products as a custom
//! op with a backward pass ([`super::matmul::batched_matmul`]), and the dense layer with a bias, LayerNorm,
//! softmax and GELU take [`super::ops`] (candle 0.11's fused LayerNorm and softmax
//! pass no gradient).

use crate::cpu::team::par_rows;
use crate::cpu::with_f32;
use crate::nn::matmul::matmul_wt;
use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

/// The arithmetic of the dense products at inference.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// fp32 throughout (the reference; what training uses).
    #[default]
    F32,
    /// Dense layers in bf16 with f32 accumulation, on the CPU's AMX units through MKL (the
    /// `mkl` feature); everything else, attention products included, stays fp32 — like
    /// PyTorch's bf16 autocast, within bf16 tolerance of the fp32 outputs.
    Bf16,
}

#[derive(Clone, Debug)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
    /// The weights rounded to bf16 once, when built for [`Precision::Bf16`].
    #[cfg(feature = "mkl")]
    weight_bf16: Option<std::sync::Arc<Vec<u16>>>,
    /// The weights packed for MKL, one per row count met at inference (at most
    /// [`MAX_PACKED`]; other row counts take the unpacked product).
    #[cfg(feature = "mkl")]
    packed: std::sync::Arc<std::sync::Mutex<Vec<std::sync::Arc<crate::cpu::mkl::PackedB>>>>,
}

/// Row counts a layer keeps packed weights for (a model meets one or two: 394 rows for a
/// two-view ViT step, 85 for a policy step, and a last short batch).
#[cfg(feature = "mkl")]
const MAX_PACKED: usize = 4;

impl Linear {
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Linear {
        Linear {
            weight,
            bias,
            #[cfg(feature = "mkl")]
            weight_bf16: None,
            #[cfg(feature = "mkl")]
            packed: Default::default(),
        }
    }

    /// This layer at `precision` (bf16 needs the `mkl` feature and a CPU tensor).
    pub fn with_precision(self, precision: Precision) -> Result<Linear> {
        match precision {
            Precision::F32 => Ok(self),
            #[cfg(feature = "mkl")]
            Precision::Bf16 => {
                if !self.weight.device().is_cpu() {
                    candle_core::bail!("bf16 dense layers run on the CPU only (use --precision f32)");
                }
                let w = self.weight.flatten_all()?.to_vec1::<f32>()?;
                let mut b = Vec::new();
                crate::cpu::mkl::to_bf16(&w, &mut b);
                Ok(Linear {
                    weight_bf16: Some(std::sync::Arc::new(b)),
                    packed: Default::default(),
                    ..self
                })
            }
            #[cfg(not(feature = "mkl"))]
            Precision::Bf16 => candle_core::bail!(
                "bf16 dense layers need Intel MKL: build slotscope-core with its default `mkl` feature"
            ),
        }
    }

    /// The layer of output rows `start..start + len` (views of the weights and bias, so a
    /// gradient flows back to this layer's).
    pub fn rows(&self, start: usize, len: usize) -> Result<Linear> {
        Ok(Linear::new(
            self.weight.narrow(0, start, len)?,
            self.bias
                .as_ref()
                .map(|b| b.narrow(0, start, len))
                .transpose()?,
        ))
    }

    /// `gelu_erf(self(x))`, fused into the product's output on the fast path.
    pub fn forward_gelu(&self, x: &Tensor) -> Result<Tensor> {
        #[cfg(feature = "mkl")]
        if let Some(y) = self.forward_mkl(x, true, None)? {
            return Ok(y);
        }
        crate::nn::ops::gelu(&self.forward(x)?)
    }

    /// `residual + self(x)` (a pre-norm block's skip connection), the residual preloaded
    /// into the product's output on the fast path instead of a separate addition.
    pub fn forward_add(&self, x: &Tensor, residual: &Tensor) -> Result<Tensor> {
        #[cfg(feature = "mkl")]
        if let Some(y) = self.forward_mkl(x, false, Some(residual))? {
            return Ok(y);
        }
        residual + self.forward(x)?
    }

    /// The inference path through MKL: the bias preloaded into the output (`beta = 1`), the
    /// product in f32 or bf16, the GELU applied in place. `None` where it does not apply
    /// (another device or dtype, or a gradient to keep).
    #[cfg(feature = "mkl")]
    fn forward_mkl(
        &self,
        x: &Tensor,
        gelu: bool,
        residual: Option<&Tensor>,
    ) -> Result<Option<Tensor>> {
        let plain = |t: &Tensor| {
            t.device().is_cpu() && t.dtype() == candle_core::DType::F32 && !t.track_op()
        };
        if !plain(x) || !self.is_plain() || residual.is_some_and(|r| !plain(r)) {
            return Ok(None);
        }
        let dims = x.dims().to_vec();
        let (&k, lead) = dims.split_last().expect("a tensor of rank ≥ 1");
        let m: usize = lead.iter().product();
        let (n, kw) = self.weight.dims2()?;
        if kw != k {
            candle_core::bail!("Linear: input {:?} for weight [{n}, {kw}]", x.dims());
        }
        let mut shape = lead.to_vec();
        shape.push(n);
        let bias = self.bias_values()?;
        let bias = bias.as_slice();
        // The output starts as what the product adds to (`beta = 1`): the residual and the
        // bias, except that with GELU the bias goes into the GELU pass instead.
        let pre_bias = if gelu { &[][..] } else { bias };
        let mut out = match residual {
            Some(r) => {
                if r.dims() != shape.as_slice() {
                    candle_core::bail!("Linear: residual {:?} for output {shape:?}", r.dims());
                }
                with_f32(&r.contiguous()?, |rv| {
                    let mut o = crate::cpu::kernels::scratch(rv.len());
                    par_rows(&mut o, n, |rows, o| {
                        o.copy_from_slice(&rv[rows.start * n..rows.end * n]);
                        if !pre_bias.is_empty() {
                            crate::cpu::kernels::add_rows_inplace(o, pre_bias);
                        }
                    });
                    Ok(o)
                })?
            }
            None if pre_bias.is_empty() => crate::cpu::kernels::scratch(m * n),
            None => {
                let mut o = Vec::with_capacity(m * n);
                (0..m).for_each(|_| o.extend_from_slice(pre_bias));
                o
            }
        };
        let beta = if residual.is_some() || !pre_bias.is_empty() {
            1.0
        } else {
            0.0
        };
        let x = x.contiguous()?;
        with_f32(&x, |xv| self.product_into(xv, m, beta, &mut out))?;
        if gelu {
            par_rows(&mut out, n, |_, o| {
                crate::cpu::kernels::bias_gelu_inplace(o, bias)
            });
        }
        Ok(Some(Tensor::from_vec(out, shape, x.device())?))
    }
}

#[cfg(feature = "mkl")]
impl Linear {
    /// Whether [`Self::product_into`] applies: plain f32 CPU weights (no gradient to keep).
    pub(crate) fn is_plain(&self) -> bool {
        let plain = |t: &Tensor| {
            t.device().is_cpu() && t.dtype() == candle_core::DType::F32 && !t.track_op()
        };
        plain(&self.weight) && self.bias.as_ref().is_none_or(plain)
    }

    /// `(out, in)`.
    pub(crate) fn dims(&self) -> Result<(usize, usize)> {
        self.weight.dims2()
    }

    /// The bias values (empty without one).
    pub(crate) fn bias_values(&self) -> Result<Vec<f32>> {
        Ok(self
            .bias
            .as_ref()
            .map(|b| b.to_vec1())
            .transpose()?
            .unwrap_or_default())
    }

    /// `out = x·Wᵀ + beta·out` for `m` rows of `x [m, in]` into `out [m, out]`: the packed
    /// MKL product in f32 or bf16 (plain weights: see [`Self::is_plain`]).
    pub(crate) fn product_into(
        &self,
        x: &[f32],
        m: usize,
        beta: f32,
        out: &mut [f32],
    ) -> Result<()> {
        use crate::cpu::blas::{sgemm, Mat};
        use crate::cpu::mkl;
        let (n, k) = self.weight.dims2()?;
        if x.len() != m * k || out.len() != m * n {
            candle_core::bail!(
                "Linear [{n}, {k}]: {} inputs, {} outputs for {m} rows",
                x.len(),
                out.len()
            );
        }
        let packed = self.packed_for(m, n, k)?;
        let mut xb = Vec::new();
        if self.weight_bf16.is_some() {
            mkl::to_bf16(x, &mut xb);
        }
        match (&packed, &self.weight_bf16) {
            (Some(p), _) => p.compute(x, &xb, beta, out),
            (None, Some(wb)) => mkl::gemm_bf16_wt(m, n, k, &xb, wb, beta, out),
            (None, None) => with_f32(&self.weight.contiguous()?, |wv| {
                let (a, b) = (Mat { data: x, ld: k }, Mat { data: wv, ld: k });
                sgemm(m, n, k, 1.0, a, b, true, beta, out, n);
                Ok(())
            })?,
        }
        Ok(())
    }

    /// Whether the products run in bf16 ([`Precision::Bf16`]).
    pub(crate) fn is_bf16(&self) -> bool {
        self.weight_bf16.is_some()
    }

    /// The weights of the output rows in `rows` (ranges, in order) and the input columns
    /// `cols`, packed for `m`-row products at this layer's precision: one thread's share
    /// when a team splits the layer (the policy step, `policy::gpt::cpu`).
    pub(crate) fn packed_part(
        &self,
        m: usize,
        rows: &[std::ops::Range<usize>],
        cols: std::ops::Range<usize>,
    ) -> Result<crate::cpu::mkl::PackedB> {
        use crate::cpu::mkl::PackedB;
        fn gather<T: Copy>(
            w: &[T],
            k: usize,
            rows: &[std::ops::Range<usize>],
            cols: &std::ops::Range<usize>,
        ) -> Vec<T> {
            rows.iter()
                .flat_map(|r| r.clone())
                .flat_map(|r| w[r * k + cols.start..r * k + cols.end].iter().copied())
                .collect()
        }
        let (out, k) = self.weight.dims2()?;
        let n: usize = rows.iter().map(|r| r.len()).sum();
        if n == 0 || cols.is_empty() || cols.end > k || rows.iter().any(|r| r.end > out) {
            candle_core::bail!("Linear [{out}, {k}]: no part {rows:?} × {cols:?}");
        }
        Ok(match &self.weight_bf16 {
            Some(wb) => PackedB::bf16(&gather(wb, k, rows, &cols), m, n, cols.len()),
            None => with_f32(&self.weight.contiguous()?, |w| {
                Ok(PackedB::f32(&gather(w, k, rows, &cols), m, n, cols.len()))
            })?,
        })
    }

    /// The bias values of the output rows in `rows` (empty without a bias).
    pub(crate) fn bias_part(&self, rows: &[std::ops::Range<usize>]) -> Result<Vec<f32>> {
        let b = self.bias_values()?;
        if b.is_empty() {
            return Ok(b);
        }
        Ok(rows
            .iter()
            .flat_map(|r| b[r.clone()].iter().copied())
            .collect())
    }

    /// This layer's weights packed for `m`-row products, packed now if it is a new row
    /// count and there is room.
    fn packed_for(
        &self,
        m: usize,
        n: usize,
        k: usize,
    ) -> Result<Option<std::sync::Arc<crate::cpu::mkl::PackedB>>> {
        use crate::cpu::mkl::PackedB;
        let mut cache = self.packed.lock().expect("a packing panicked");
        if let Some(p) = cache.iter().find(|p| p.rows() == m) {
            return Ok(Some(p.clone()));
        }
        if cache.len() >= MAX_PACKED {
            return Ok(None);
        }
        let p = match &self.weight_bf16 {
            Some(wb) => PackedB::bf16(wb, m, n, k),
            None => with_f32(&self.weight.contiguous()?, |w| Ok(PackedB::f32(w, m, n, k)))?,
        };
        let p = std::sync::Arc::new(p);
        cache.push(p.clone());
        Ok(Some(p))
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
        #[cfg(feature = "mkl")]
        if let Some(y) = self.forward_mkl(x, false, None)? {
            return Ok(y);
        }
        let dims = x.dims().to_vec();
        let (&k, lead) = dims.split_last().expect("a tensor of rank ≥ 1");
        let m: usize = lead.iter().product();
        let n = self.weight.dim(0)?;
        let x2 = x.reshape((m, k))?;
        let y = match &self.bias {
            Some(b) => crate::nn::ops::linear(&x2, &self.weight, b)?,
            None => matmul_wt(&x2, &self.weight)?,
        };
        let mut out = lead.to_vec();
        out.push(n);
        y.reshape(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::tests::max_diff;
    #[allow(unused_imports)]
    use crate::nn::{attention::*, layer_norm::*, matmul::*, ops::*};
    use candle_core::Device;

    #[test]
    fn packed_products_match_candle_for_every_row_count() {
        let d = Device::Cpu;
        let w = Tensor::randn(0f32, 1.0, (40, 33), &d).unwrap();
        let b = Tensor::randn(0f32, 1.0, 40, &d).unwrap();
        let ours = Linear::new(w.clone(), Some(b.clone()));
        let want = candle_nn::Linear::new(w, Some(b));
        // More row counts than a layer packs for (the rest take the unpacked product), and
        // repeats that reuse a packed copy.
        for m in [5, 1, 85, 7, 9, 11, 5, 85] {
            let x = Tensor::randn(0f32, 1.0, (m, 33), &d).unwrap();
            let dd = max_diff(&ours.forward(&x).unwrap(), &want.forward(&x).unwrap());
            assert!(dd < 1e-4, "m = {m}: {dd}");
        }
    }

    #[test]
    fn fused_gelu_matches_candle_gelu_erf() {
        let d = Device::Cpu;
        let w = Tensor::randn(0f32, 1.0, (64, 16), &d).unwrap();
        let b = Tensor::randn(0f32, 1.0, 64, &d).unwrap();
        let x = Tensor::randn(0f32, 1.0, (3, 10, 16), &d).unwrap();
        let ours = Linear::new(w.clone(), Some(b.clone()))
            .forward_gelu(&x)
            .unwrap();
        let want = candle_nn::Linear::new(w, Some(b))
            .forward(&x)
            .unwrap()
            .gelu_erf()
            .unwrap();
        assert_eq!(ours.dims(), &[3, 10, 64]);
        let dd = max_diff(&ours, &want);
        assert!(dd < 1e-4, "{dd}");
    }

    /// The attention of `fused_attention` written out in candle ops.
    fn composed_attention(qkv: &Tensor, h: usize, scale: f64, causal: bool) -> (Tensor, Tensor) {
        let (b, n, c3) = qkv.dims3().unwrap();
        let (c, hd) = (c3 / 3, c3 / 3 / h);
        let part = |i: usize| {
            qkv.narrow(2, i * c, c)
                .unwrap()
                .reshape((b, n, h, hd))
                .unwrap()
                .transpose(1, 2)
                .unwrap()
                .contiguous()
                .unwrap()
        };
        let (q, k, v) = (part(0), part(1), part(2));
        let mut s = (q.matmul(&k.t().unwrap()).unwrap() * scale).unwrap();
        if causal {
            let mask = crate::nn::ops::causal_mask(n, qkv.device()).unwrap();
            s = s.broadcast_add(&mask).unwrap();
        }
        let a = candle_nn::ops::softmax(&s, candle_core::D::Minus1).unwrap();
        let o = a
            .matmul(&v)
            .unwrap()
            .transpose(1, 2)
            .unwrap()
            .reshape((b, n, c))
            .unwrap();
        (o, a)
    }

    #[test]
    fn fused_attention_matches_the_composed_ops() {
        let d = Device::Cpu;
        let qkv = Tensor::randn(0f32, 1.0, (2, 9, 3 * 12), &d).unwrap();
        for (causal, q0) in [(false, 0), (true, 0), (true, 6), (false, 8)] {
            let Some((o, a)) = fused_attention(&qkv, 3, 0.5, causal, q0).unwrap() else {
                if cfg!(feature = "mkl") {
                    panic!("the fused path applies to plain f32 CPU tensors");
                }
                return;
            };
            let (wo, wa) = composed_attention(&qkv, 3, 0.5, causal);
            let m = 9 - q0;
            let (wo, wa) = (wo.narrow(1, q0, m).unwrap(), wa.narrow(2, q0, m).unwrap());
            assert_eq!((o.dims(), a.dims()), (&[2, m, 12][..], &[2, 3, m, 9][..]));
            let (d_o, d_a) = (max_diff(&o, &wo), max_diff(&a, &wa));
            assert!(
                d_o < 1e-5 && d_a < 1e-6,
                "causal {causal}, queries from {q0}: out {d_o}, probabilities {d_a}"
            );
        }
    }

    #[cfg(feature = "mkl")]
    #[test]
    fn bf16_dense_layers_stay_within_bf16_rounding() {
        let d = Device::Cpu;
        let w = Tensor::randn(0f32, 1.0, (48, 256), &d).unwrap();
        let b = Tensor::randn(0f32, 1.0, 48, &d).unwrap();
        let x = Tensor::randn(0f32, 1.0, (2, 7, 256), &d).unwrap();
        let f32_layer = Linear::new(w, Some(b));
        let want = f32_layer.forward(&x).unwrap();
        let got = f32_layer
            .with_precision(Precision::Bf16)
            .unwrap()
            .forward(&x)
            .unwrap();
        let rel = max_diff(&got, &want) / max_diff(&want, &want.zeros_like().unwrap());
        // Both operands rounded to 8 significant bits (2^-9 relative each), 256-term sums.
        assert!(rel > 0.0 && rel < 1e-2, "{rel}");
    }

    #[test]
    fn matches_candle_matmul_on_a_batch() {
        let d = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (2, 5, 7), &d).unwrap();
        let w = Tensor::randn(0f32, 1.0, (3, 7), &d).unwrap();
        let b = Tensor::randn(0f32, 1.0, 3, &d).unwrap();
        let ours = Linear::new(w.clone(), Some(b.clone())).forward(&x).unwrap();
        let want = candle_nn::Linear::new(w, Some(b)).forward(&x).unwrap();
        assert_eq!(ours.dims(), &[2, 5, 3]);
        let d = max_diff(&ours, &want);
        assert!(d < 1e-5, "{d}");
    }

    /// The custom op's values and gradients against candle's matmul, both layouts.
    #[cfg(any(feature = "mkl", feature = "openblas"))]
    #[test]
    fn batched_matmul_gradients_match_candle() {
        let d = Device::Cpu;
        for transpose_b in [false, true] {
            let a = candle_core::Var::randn(0f32, 1.0, (3, 5, 7), &d).unwrap();
            let bshape = if transpose_b { (3, 4, 7) } else { (3, 7, 4) };
            let b = candle_core::Var::randn(0f32, 1.0, bshape, &d).unwrap();
            let w = Tensor::randn(0f32, 1.0, (3, 5, 4), &d).unwrap();
            let ours = batched_matmul(&a, &b, transpose_b).unwrap();
            let want = fallback(&a, &b, transpose_b).unwrap();
            assert!(max_diff(&ours, &want) < 1e-5);
            let g1 = (ours * &w).unwrap().sum_all().unwrap().backward().unwrap();
            let g2 = (want * &w).unwrap().sum_all().unwrap().backward().unwrap();
            for v in [&a, &b] {
                let (x, y) = (g1.get(v).unwrap(), g2.get(v).unwrap());
                assert_eq!(x.dims(), y.dims());
                let dd = max_diff(x, y);
                assert!(
                    dd < 1e-5,
                    "transpose_b {transpose_b}: gradient max |Δ| = {dd}"
                );
            }
        }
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
            let d = max_diff(&ours, &want);
            assert!(d < 1e-5, "{d}");
        }
    }
}
