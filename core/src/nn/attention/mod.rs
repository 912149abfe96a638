//! Multi-head attention on the fast path: one sequence's heads on MKL's threads with the
//! softmax between the products, q/k/v as strided views of one buffer. The differentiable
//! form is [`train`].

#[cfg(any(feature = "mkl", feature = "openblas"))]
mod blocked;
#[cfg(any(feature = "mkl", feature = "openblas"))]
pub mod train;

use crate::cpu::with_f32;

use candle_core::{Result, Tensor};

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
    use crate::cpu::kernels::scratch;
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
    use crate::cpu::kernels::scratch;
    use crate::cpu::team::{rows_in_parallel, Disjoint};
    let Attention { n, c, h, q0, .. } = at;
    let (hd, m, c3) = (c / h, n - q0, 3 * c);
    assert!(seq.len() == n * c3 && probs.len() == h * m * n && out.len() == m * c);
    let columns = Disjoint::new(out);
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
    use crate::cpu::blas::{sgemm, Mat};
    use crate::cpu::kernels::softmax_rows_inplace;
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

#[cfg(any(feature = "mkl", feature = "openblas"))]
/// The training ops' shape of one call: `t` tokens of width `c` in `heads` heads of `hd`.
#[derive(Clone, Copy)]
pub(crate) struct Dims {
    pub t: usize,
    pub c: usize,
    pub heads: usize,
    pub hd: usize,
}

#[cfg(any(feature = "mkl", feature = "openblas"))]
impl Dims {
    /// Of `[B, T, C]` operands in `heads` heads.
    pub fn of(l: &candle_core::Layout, heads: usize) -> Result<Dims> {
        let (_, t, c) = l.shape().dims3()?;
        Ok(Dims {
            t,
            c,
            heads,
            hd: c / heads,
        })
    }

    /// Rows `r0..` of pair `u`'s `[T, hd]` view in a `[B, T, C]` buffer.
    pub fn head<'a>(&self, x: &'a [f32], u: usize, r0: usize) -> crate::cpu::blas::Mat<'a, f32> {
        let (b, h) = (u / self.heads, u % self.heads);
        crate::cpu::blas::Mat {
            data: &x[(b * self.t + r0) * self.c + h * self.hd..],
            ld: self.c,
        }
    }

    /// `src` (rows of `hd`) into pair `u`'s columns of `out` from row `r0`.
    ///
    /// # Safety
    /// `out` holds `[B, T, C]` values and no other thread writes these rows of pair `u`.
    pub unsafe fn put(
        &self,
        out: &crate::cpu::team::Disjoint<f32>,
        u: usize,
        r0: usize,
        src: &[f32],
    ) {
        let (b, h) = (u / self.heads, u % self.heads);
        out.put(
            (b * self.t + r0) * self.c + h * self.hd,
            self.c,
            src,
            self.hd,
        );
    }
}
