//! Products of tensors through the BLAS: `x·wᵀ` and the batched products of attention,
//! with a backward pass when a gradient is needed (candle's own CPU GEMM ran a training
//! step's products ~2× slower).

use crate::cpu::with_f32;
use candle_core::{Result, Tensor};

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
    use crate::cpu::blas::{sgemm, Mat};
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
        use crate::cpu::blas::{sgemm_t, Mat};
        let (a, b, g) = (a.detach(), b.detach(), g.detach().contiguous()?);
        let ((batch, m, k), n) = (a.dims3()?, g.dim(2)?);
        use crate::cpu::kernels::scratch;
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

pub(crate) fn fallback(a: &Tensor, b: &Tensor, transpose_b: bool) -> Result<Tensor> {
    if transpose_b {
        a.matmul(&b.t()?)
    } else {
        a.matmul(b)
    }
}
