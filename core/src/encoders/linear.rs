//! The encoders' dense layer (`y = x·Wᵀ + b` with PyTorch's `[out, in]` weights), LayerNorm
//! and softmax, each with a fast inference path and a differentiable one.
//!
//! On the CPU with the `mkl` feature (default) the product runs as one `sgemm` of the
//! flattened batch through Intel MKL (~3× candle's own CPU GEMM, ~1.5× OpenBLAS on the
//! 394×768×3072 products of a two-view ViT step; `openblas` links the system OpenBLAS
//! instead); elsewhere it is candle's matmul. Operands that carry a gradient graph
//! (`train`, `train-encoder`: the weights are `Var`s) take the same BLAS products as a custom
//! op with a backward pass ([`batched_matmul`]), and the dense layer with a bias, LayerNorm,
//! softmax and GELU take [`super::train_ops`]' ops (candle 0.11's fused LayerNorm and softmax
//! pass no gradient).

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
    packed: std::sync::Arc<std::sync::Mutex<Vec<std::sync::Arc<super::mkl::PackedB>>>>,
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
                super::mkl::to_bf16(&w, &mut b);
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
        super::train_ops::gelu(&self.forward(x)?)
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
                    let mut o = super::kernels::scratch(rv.len());
                    par_rows(&mut o, n, |rows, o| {
                        o.copy_from_slice(&rv[rows.start * n..rows.end * n]);
                        if !pre_bias.is_empty() {
                            super::kernels::add_rows_inplace(o, pre_bias);
                        }
                    });
                    Ok(o)
                })?
            }
            None if pre_bias.is_empty() => super::kernels::scratch(m * n),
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
                super::kernels::bias_gelu_inplace(o, bias)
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
        use super::blas::{sgemm, Mat};
        use super::mkl;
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
    ) -> Result<super::mkl::PackedB> {
        use super::mkl::PackedB;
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
    ) -> Result<Option<std::sync::Arc<super::mkl::PackedB>>> {
        use super::mkl::PackedB;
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

/// `f(rows, chunk)` over ranges of `out`'s `row`-long rows: on MKL's threads with the `mkl`
/// feature ([`super::mkl::rows_in_parallel`]), else in one call.
pub(crate) fn par_rows<F>(out: &mut [f32], row: usize, f: F)
where
    F: Fn(std::ops::Range<usize>, &mut [f32]) + Sync,
{
    let rows = out.len() / row;
    #[cfg(feature = "mkl")]
    super::mkl::rows_in_parallel(rows, [out], |r, [o]| f(r, o));
    #[cfg(not(feature = "mkl"))]
    f(0..rows, out);
}

/// Runs `f` on the values of a contiguous f32 CPU tensor.
pub(crate) fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    use candle_core::Storage;
    if !t.is_contiguous() {
        candle_core::bail!("with_f32: a non-contiguous tensor {:?}", t.dims());
    }
    let (st, l) = t.storage_and_layout();
    let Storage::Cpu(st) = &*st else {
        candle_core::bail!("with_f32: not a CPU tensor")
    };
    let v = &st.as_slice::<f32>()?[l.start_offset()..l.start_offset() + t.elem_count()];
    f(v)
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
            Some(b) => super::train_ops::linear(&x2, &self.weight, b)?,
            None => matmul_wt(&x2, &self.weight)?,
        };
        let mut out = lead.to_vec();
        out.push(n);
        y.reshape(out)
    }
}

/// `x [m, k] · wᵀ` for `w [n, k]`.
pub(crate) fn matmul_wt(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    batched_matmul(&x.unsqueeze(0)?, &w.unsqueeze(0)?, true)?.squeeze(0)
}

/// `a [B, m, k] · b [B, k, n]`, or `· b[i]ᵀ` for `b [B, n, k]` when `transpose_b`:
/// the attention products and (through [`Linear`]) the dense layers, one `sgemm` per batch
/// entry through the BLAS on the CPU. Operands that carry a gradient graph take the same
/// products as a custom op whose backward pass is two more of them (candle's own CPU GEMM
/// ran a training step's products ~2× slower).
#[cfg(any(feature = "mkl", feature = "openblas"))]
pub fn batched_matmul(a: &Tensor, b: &Tensor, transpose_b: bool) -> Result<Tensor> {
    use candle_core::DType;
    if !a.device().is_cpu() || a.dtype() != DType::F32 || b.dtype() != DType::F32 {
        return fallback(a, b, transpose_b);
    }
    let a = a.contiguous()?;
    let b = b.contiguous()?;
    if a.track_op() || b.track_op() {
        return a.apply_op2(&b, BlasMatmul { transpose_b });
    }
    let (dims, out) = with_f32(&a, |av| {
        with_f32(&b, |bv| {
            blas_matmul(av, a.dims(), bv, b.dims(), transpose_b)
        })
    })?;
    Tensor::from_vec(out, dims, a.device())
}

/// The products of [`batched_matmul`] on contiguous values: the output's shape and values.
#[cfg(any(feature = "mkl", feature = "openblas"))]
fn blas_matmul(
    av: &[f32],
    ad: &[usize],
    bv: &[f32],
    bd: &[usize],
    transpose_b: bool,
) -> Result<((usize, usize, usize), Vec<f32>)> {
    use super::blas::{sgemm, Mat};
    let (&[batch, m, k], &[bb, b1, b2]) = (ad, bd) else {
        candle_core::bail!("batched_matmul: {ad:?} · {bd:?}: rank-3 operands");
    };
    let n = if transpose_b { b1 } else { b2 };
    let kb = if transpose_b { b2 } else { b1 };
    if bb != batch || kb != k {
        candle_core::bail!("batched_matmul: {ad:?} · {bd:?} (transpose_b = {transpose_b})");
    }
    let mut out = vec![0f32; batch * m * n];
    let ldb = if transpose_b { k } else { n };
    for (i, o) in out.chunks_exact_mut(m * n).enumerate() {
        let a = Mat {
            data: &av[i * m * k..(i + 1) * m * k],
            ld: k,
        };
        let b = Mat {
            data: &bv[i * k * n..(i + 1) * k * n],
            ld: ldb,
        };
        sgemm(m, n, k, 1.0, a, b, transpose_b, 0.0, o, n);
    }
    Ok(((batch, m, n), out))
}

/// [`batched_matmul`] with a gradient: `c = a·b` (or `a·bᵀ`), whose backward pass is
/// `da = g·bᵀ, db = aᵀ·g` (or `da = g·b, db = gᵀ·a`), the same BLAS products on plain tensors.
#[cfg(any(feature = "mkl", feature = "openblas"))]
struct BlasMatmul {
    transpose_b: bool,
}

#[cfg(any(feature = "mkl", feature = "openblas"))]
impl candle_core::CustomOp2 for BlasMatmul {
    fn name(&self) -> &'static str {
        "blas-matmul"
    }

    fn cpu_fwd(
        &self,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use candle_core::CpuStorage;
        let (CpuStorage::F32(a), CpuStorage::F32(b)) = (s1, s2) else {
            candle_core::bail!("blas-matmul: f32 operands only");
        };
        let (Some((a0, a1)), Some((b0, b1))) = (l1.contiguous_offsets(), l2.contiguous_offsets())
        else {
            candle_core::bail!("blas-matmul: contiguous operands only");
        };
        let (dims, out) = blas_matmul(
            &a[a0..a1],
            l1.dims(),
            &b[b0..b1],
            l2.dims(),
            self.transpose_b,
        )?;
        Ok((CpuStorage::F32(out), dims.into()))
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        // c = a·b: da = g·bᵀ, db = aᵀ·g; c = a·bᵀ: da = g·b, db = gᵀ·a — each entry's
        // products on plain values, the transposes as BLAS flags (no transposed copies).
        use super::blas::{sgemm_t, Mat};
        let (a, b, g) = (a.detach(), b.detach(), g.detach().contiguous()?);
        let ((batch, m, k), n) = (a.dims3()?, g.dim(2)?);
        use super::kernels::scratch;
        // Both written whole by beta = 0 products.
        let (mut da, mut db) = (scratch(batch * m * k), scratch(batch * k * n));
        with_f32(&a, |av| {
            with_f32(&b, |bv| {
                with_f32(&g, |gv| {
                    for i in 0..batch {
                        let ai = Mat {
                            data: &av[i * m * k..(i + 1) * m * k],
                            ld: k,
                        };
                        let gi = Mat {
                            data: &gv[i * m * n..(i + 1) * m * n],
                            ld: n,
                        };
                        let b_ld = if self.transpose_b { k } else { n };
                        let bi = Mat {
                            data: &bv[i * k * n..(i + 1) * k * n],
                            ld: b_ld,
                        };
                        let (dai, dbi) = (
                            &mut da[i * m * k..(i + 1) * m * k],
                            &mut db[i * k * n..(i + 1) * k * n],
                        );
                        // da [m, k] = g [m, n] · op(b): b is [n, k] (transpose_b) or [k, n].
                        sgemm_t(
                            m,
                            k,
                            n,
                            1.0,
                            (gi, false),
                            (bi, !self.transpose_b),
                            0.0,
                            dai,
                            k,
                        );
                        if self.transpose_b {
                            // db [n, k] = gᵀ · a
                            sgemm_t(n, k, m, 1.0, (gi, true), (ai, false), 0.0, dbi, k);
                        } else {
                            // db [k, n] = aᵀ · g
                            sgemm_t(k, n, m, 1.0, (ai, true), (gi, false), 0.0, dbi, n);
                        }
                    }
                    Ok(())
                })
            })
        })?;
        let dev = a.device();
        Ok((
            Some(Tensor::from_vec(da, a.shape(), dev)?),
            Some(Tensor::from_vec(db, b.shape(), dev)?),
        ))
    }
}

#[cfg(not(any(feature = "mkl", feature = "openblas")))]
pub fn batched_matmul(a: &Tensor, b: &Tensor, transpose_b: bool) -> Result<Tensor> {
    fallback(a, b, transpose_b)
}

/// Multi-head attention straight on a `[b, n, 3c]` qkv buffer (PyTorch's layout: q, k, v
/// side by side, head h at columns h·hd of each), on the inference fast path: returns the
/// `[b, m, c]` output and the `[b, heads, m, n]` probabilities of the `m = n − first_query`
/// queries from row `first_query` on (0: every row), or `None` where it does not apply (no
/// `mkl` feature, another device or dtype, or a gradient to keep).
///
/// q, k and v are strided views of the buffer (leading dimension 3c) and the scale rides in
/// the first product's alpha: no head split, transpose or scaling pass. `causal` masks each
/// query's later keys (the policy's token-level lower-triangular mask). Each product runs for
/// all heads in one batched MKL call on its OpenMP threads (a rayon pool beside them cost a
/// policy step more in thread hand-offs than the products took).
pub fn fused_attention(
    qkv: &Tensor,
    heads: usize,
    scale: f64,
    causal: bool,
    first_query: usize,
) -> Result<Option<(Tensor, Tensor)>> {
    #[cfg(feature = "mkl")]
    if qkv.device().is_cpu() && qkv.dtype() == candle_core::DType::F32 && !qkv.track_op() {
        return attention_mkl(qkv, heads, scale as f32, causal, first_query).map(Some);
    }
    let _ = (qkv, heads, scale, causal, first_query);
    Ok(None)
}

#[cfg(feature = "mkl")]
fn attention_mkl(
    qkv: &Tensor,
    h: usize,
    scale: f32,
    causal: bool,
    q0: usize,
) -> Result<(Tensor, Tensor)> {
    use super::kernels::scratch;
    let (b, n, c3) = qkv.dims3()?;
    let c = c3 / 3;
    if c3 % 3 != 0 || c % h != 0 || q0 >= n {
        candle_core::bail!(
            "attention: qkv {:?} for {h} heads, queries from row {q0}",
            qkv.dims()
        );
    }
    let m = n - q0;
    let qkv = qkv.contiguous()?;
    let mut attn = scratch(b * h * m * n);
    let mut out = scratch(b * m * c);
    with_f32(&qkv, |v| {
        let seqs = v.chunks_exact(n * c3);
        let probs = attn.chunks_exact_mut(h * m * n);
        let at = Attention {
            n,
            c,
            h,
            scale,
            causal,
            q0,
        };
        for ((seq, p), o) in seqs.zip(probs).zip(out.chunks_exact_mut(m * c)) {
            attention_into(at, seq, p, o);
        }
        Ok(())
    })?;
    let dev = qkv.device();
    Ok((
        Tensor::from_vec(out, (b, m, c), dev)?,
        Tensor::from_vec(attn, (b, h, m, n), dev)?,
    ))
}

/// The attention of one sequence: `n` tokens of width `c` in `h` heads, the queries from row
/// `q0` on, scores scaled by `scale`, keys after each query masked when `causal`.
#[cfg(feature = "mkl")]
#[derive(Clone, Copy, Debug)]
pub(crate) struct Attention {
    pub n: usize,
    pub c: usize,
    pub h: usize,
    pub scale: f32,
    pub causal: bool,
    pub q0: usize,
}

/// One sequence's attention on the fast path: `seq [n, 3c]` (q, k and v side by side, head i
/// at columns i·hd of each) → the `[m, c]` output `out` of the `m = n − q0` queries and their
/// `[h, m, n]` probabilities `probs`.
///
/// The heads are split over MKL's threads; each runs its heads' products on its own thread
/// (MKL inside the region is sequential) with the softmax between them, so the scores never
/// leave that core; the scale rides in the first product's alpha.
#[cfg(feature = "mkl")]
pub(crate) fn attention_into(at: Attention, seq: &[f32], probs: &mut [f32], out: &mut [f32]) {
    use super::kernels::scratch;
    use super::mkl::rows_in_parallel;
    let Attention { n, c, h, q0, .. } = at;
    let (hd, m, c3) = (c / h, n - q0, 3 * c);
    assert!(seq.len() == n * c3 && probs.len() == h * m * n && out.len() == m * c);
    let columns = Columns::new(out);
    let mut heads_out = scratch(h * m * hd);
    rows_in_parallel(h, [probs, &mut heads_out], |heads, [a, o]| {
        let (a, o) = (a.chunks_exact_mut(m * n), o.chunks_exact_mut(m * hd));
        for ((hi, a), o) in heads.zip(a).zip(o) {
            let col = |part: usize| part * c + hi * hd;
            head_attention(at, seq, c3, [col(0), col(1), col(2)], a, o, hd);
            // This head's [m, hd] output into its column block of the [m, c] result.
            // SAFETY: no other thread writes head hi's columns.
            unsafe { columns.put(hi * hd, c, o, hd) };
        }
    });
}

/// A buffer that several threads write in disjoint column blocks (one per attention head),
/// through a pointer: each would otherwise need a `&mut` to rows the others write too.
#[cfg(any(feature = "mkl", feature = "openblas"))]
pub(crate) struct Columns(*mut f32, usize);

// SAFETY: writes go through `put`, whose callers keep the threads' blocks disjoint.
#[cfg(any(feature = "mkl", feature = "openblas"))]
unsafe impl Sync for Columns {}

#[cfg(any(feature = "mkl", feature = "openblas"))]
impl Columns {
    pub(crate) fn new(out: &mut [f32]) -> Columns {
        Columns(out.as_mut_ptr(), out.len())
    }

    /// `src`'s rows of `width` values at `at`, `at + ld`, `at + 2·ld`, ….
    ///
    /// # Safety
    /// No other thread writes those values during the call, and the buffer outlives it.
    pub(crate) unsafe fn put(&self, at: usize, ld: usize, src: &[f32], width: usize) {
        let rows = src.len() / width;
        assert!(rows == 0 || at + (rows - 1) * ld + width <= self.1);
        for (i, row) in src.chunks_exact(width).enumerate() {
            std::ptr::copy_nonoverlapping(row.as_ptr(), self.0.add(at + i * ld), width);
        }
    }
}

/// One head of [`attention_into`]: its queries, keys and values at columns `qkv` of `seq`
/// (`n` rows, leading dimension `ld`), its `[m, n]` probabilities into `a` and its `[m, hd]`
/// output into `out` (leading dimension `ldo`), on the calling thread.
#[cfg(feature = "mkl")]
pub(crate) fn head_attention(
    at: Attention,
    seq: &[f32],
    ld: usize,
    qkv: [usize; 3],
    a: &mut [f32],
    out: &mut [f32],
    ldo: usize,
) {
    use super::blas::{sgemm, Mat};
    use super::kernels::softmax_rows_inplace;
    let Attention {
        n,
        c,
        h,
        scale,
        causal,
        q0,
    } = at;
    let (hd, m) = (c / h, n - q0);
    let col = |i: usize, from: usize| Mat {
        data: &seq[from * ld + qkv[i]..],
        ld,
    };
    sgemm(m, n, hd, scale, col(0, q0), col(1, 0), true, 0.0, a, n);
    // A causal row sees keys up to its own position: the softmax runs over that prefix and
    // the rest is exactly 0, as exp(−∞) would give.
    softmax_rows_inplace(a, n, |i| if causal { q0 + i + 1 } else { n });
    let p = Mat { data: &*a, ld: n };
    sgemm(m, hd, n, 1.0, p, col(2, 0), false, 0.0, out, ldo);
}

/// PyTorch's `nn.LayerNorm` over the last dimension: [`layer_norm_inference`] at inference,
/// [`super::train_ops::layer_norm`] when a gradient is needed.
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
            super::train_ops::layer_norm(x, &self.weight, &self.bias, self.eps as f32)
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
        let mut out = super::kernels::scratch(xv.len());
        par_rows(&mut out, n, |rows, o| {
            super::kernels::layer_norm_rows(&xv[rows.start * n..rows.end * n], &w, &b, eps, o)
        });
        Ok(out)
    })?;
    Tensor::from_vec(out, x.dims(), x.device())
}

/// Softmax over the last dimension: candle's fused kernel at inference, the op with a
/// gradient ([`super::train_ops::softmax`]) when one is needed.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if x.track_op() {
        super::train_ops::softmax(x, 1.0, false)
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
pub(crate) mod tests {
    use super::*;
    use candle_core::Device;

    /// max |a − b| (core's tests; the integration tests have `tests/support`'s).
    pub(crate) fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar()
            .unwrap()
    }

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
            let mask: Vec<f32> = (0..n * n)
                .map(|i| {
                    if i % n > i / n {
                        f32::NEG_INFINITY
                    } else {
                        0.0
                    }
                })
                .collect();
            let mask = Tensor::from_vec(mask, (n, n), qkv.device()).unwrap();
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
