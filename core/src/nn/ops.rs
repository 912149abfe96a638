//! Differentiable ops for training on the CPU whose forward and backward passes are the
//! vectorised kernels of [`super::kernels`]: candle composes these from elementwise ops (nine
//! for a LayerNorm forward, more for its backward), each a pass over the whole batch.
//! Elsewhere (a GPU) they fall back to candle's composed ops.

use crate::cpu::kernels::{
    bias_gelu_inplace, gelu_backward_inplace, layer_norm_backward_rows, layer_norm_rows, scratch,
    softmax_backward_rows, softmax_rows_inplace,
};
use crate::cpu::team::par_rows;
use crate::cpu::with_f32;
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
pub(crate) fn values<'a>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
    let (CpuStorage::F32(v), Some((a, b))) = (s, l.contiguous_offsets()) else {
        candle_core::bail!("a training op takes contiguous f32 operands only");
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

/// `x [m, k] · wᵀ + b` for `w [n, k]`, with gradients: on the CPU with a BLAS one op whose
/// forward is one product with the bias preloaded and whose backward is two products and the
/// bias's column sums (candle's broadcast addition and its reduction are two more passes over
/// the output).
pub fn linear(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    let cpu_f32 = |t: &Tensor| t.device().is_cpu() && t.dtype() == DType::F32;
    #[cfg(any(feature = "mkl", feature = "openblas"))]
    if cpu_f32(x) && cpu_f32(w) && cpu_f32(b) {
        return x
            .contiguous()?
            .apply_op3(&w.contiguous()?, &b.contiguous()?, LinearOp);
    }
    let _ = cpu_f32;
    crate::nn::matmul::matmul_wt(x, w)?.broadcast_add(b)
}

#[cfg(any(feature = "mkl", feature = "openblas"))]
struct LinearOp;

#[cfg(any(feature = "mkl", feature = "openblas"))]
impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "linear"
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
        use crate::cpu::blas::{sgemm, Mat};
        let (x, w, b) = (values(s1, l1)?, values(s2, l2)?, values(s3, l3)?);
        let (&[m, k], &[n, kw]) = (l1.dims(), l2.dims()) else {
            candle_core::bail!(
                "linear: {:?} · {:?}ᵀ: rank-2 operands",
                l1.dims(),
                l2.dims()
            );
        };
        if kw != k || b.len() != n {
            candle_core::bail!("linear: {:?} · {:?}ᵀ + [{}]", l1.dims(), l2.dims(), b.len());
        }
        let mut out = Vec::with_capacity(m * n);
        (0..m).for_each(|_| out.extend_from_slice(b));
        let (a, bm) = (Mat { data: x, ld: k }, Mat { data: w, ld: k });
        sgemm(m, n, k, 1.0, a, bm, true, 1.0, &mut out, n);
        Ok((CpuStorage::F32(out), (m, n).into()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        use crate::cpu::blas::{sgemm, sgemm_t, Mat};
        let (x, w, g) = (x.detach(), w.detach(), g.detach().contiguous()?);
        let ((m, k), n) = (x.dims2()?, w.dim(0)?);
        // dx = g·w, dw = gᵀ·x (no transposed copy of g), db = Σ rows of g.
        let (mut dx, mut dw, mut db) = (scratch(m * k), scratch(n * k), vec![0f32; n]);
        with_f32(&x, |xv| {
            with_f32(&w, |wv| {
                with_f32(&g, |gv| {
                    let gm = Mat { data: gv, ld: n };
                    let (wm, xm) = (Mat { data: wv, ld: k }, Mat { data: xv, ld: k });
                    sgemm(m, k, n, 1.0, gm, wm, false, 0.0, &mut dx, k);
                    sgemm_t(n, k, m, 1.0, (gm, true), (xm, false), 0.0, &mut dw, k);
                    for row in gv.chunks_exact(n) {
                        db.iter_mut().zip(row).for_each(|(d, g)| *d += g);
                    }
                    Ok(())
                })
            })
        })?;
        let dev = g.device();
        let dx = Tensor::from_vec(dx, (m, k), dev)?;
        let dw = Tensor::from_vec(dw, (n, k), dev)?;
        Ok((
            Some(dx),
            Some(dw),
            Some(Tensor::from_vec(db, n, g.device())?),
        ))
    }
}

/// The additive `[t, t]` causal mask: −∞ above the diagonal (a query's later keys), 0 elsewhere.
pub(crate) fn causal_mask(t: usize, dev: &candle_core::Device) -> Result<Tensor> {
    let mask: Vec<f32> = (0..t * t)
        .map(|i| {
            if i % t > i / t {
                f32::NEG_INFINITY
            } else {
                0.0
            }
        })
        .collect();
    Tensor::from_vec(mask, (t, t), dev)
}

/// Softmax of `scale · x` over the last dimension, each row's keys after its own position
/// masked (exactly 0) when `causal` (square `[.., t, t]` scores: the GPT's token-level mask),
/// with a gradient.
pub fn softmax(x: &Tensor, scale: f32, causal: bool) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == DType::F32 {
        return x.contiguous()?.apply_op1(SoftmaxOp { causal, scale });
    }
    let x = (x * scale as f64)?;
    let x = if causal {
        let t = x.dim(candle_core::D::Minus1)?;
        x.broadcast_add(&causal_mask(t, x.device())?.to_dtype(x.dtype())?)?
    } else {
        x.clone()
    };
    candle_nn::ops::softmax(&x, candle_core::D::Minus1)
}

struct SoftmaxOp {
    causal: bool,
    scale: f32,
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
        let mut y: Vec<f32> = x.iter().map(|v| v * self.scale).collect();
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
        // d(scale · x) / dx.
        dx.iter_mut().for_each(|v| *v *= self.scale);
        Ok(Some(Tensor::from_vec(dx, y.shape(), y.device())?))
    }
}

/// Inverted dropout: each value zeroed with probability `p`, the rest scaled by `1/(1 − p)`,
/// with a gradient. On the CPU one op, the mask ([`dropout_mask`]) kept for the backward
/// pass; candle's own composes five passes over the input.
pub fn dropout(x: &Tensor, p: f32) -> Result<Tensor> {
    if p <= 0.0 {
        return Ok(x.clone());
    }
    if !(x.device().is_cpu() && x.dtype() == DType::F32) || p >= 1.0 {
        return candle_nn::ops::dropout(x, p);
    }
    let mask = dropout_mask(x.elem_count(), p);
    x.contiguous()?.apply_op1(DropoutOp {
        mask: std::sync::Arc::new(mask),
    })
}

thread_local! {
    /// The dropout stream of this thread: `None` draws each mask's seed from the OS.
    static DROPOUT_STREAM: std::cell::RefCell<Option<rand::rngs::SmallRng>> =
        const { std::cell::RefCell::new(None) };
}

/// Seeds this thread's dropout masks, so a training run repeats: training calls it before each
/// optimizer step with (training seed, step), which also makes a resumed run draw the masks an
/// uninterrupted one would.
pub fn seed_dropout(seed: u64) {
    use rand::SeedableRng;
    DROPOUT_STREAM.with(|s| *s.borrow_mut() = Some(rand::rngs::SmallRng::seed_from_u64(seed)));
}

/// The next mask's seed: from the seeded stream, or the OS's where unseeded.
pub(crate) fn next_dropout_seed() -> u64 {
    use rand::{Rng, RngCore};
    DROPOUT_STREAM.with(|s| match s.borrow_mut().as_mut() {
        Some(stream) => stream.next_u64(),
        None => rand::rng().random(),
    })
}

/// Values per generator in a dropout mask: each block from its own stream, so the mask
/// depends on the seed only, not on how many threads draw it.
const DROPOUT_BLOCK: usize = 4096;

/// `n` inverted-dropout multipliers for `0 < p < 1`: each 0 with probability `p`, else
/// `1/(1 − p)`, drawn on MKL's threads (each block of [`DROPOUT_BLOCK`] from its own small
/// fast generator, two 32-bit draws per 64-bit output).
pub(crate) fn dropout_mask(n: usize, p: f32) -> Vec<f32> {
    use rand::{RngCore, SeedableRng};
    let seed = next_dropout_seed();
    let scale = 1.0 / (1.0 - p);
    // A value is kept where its 32-bit draw is at least p · 2³².
    let threshold = (f64::from(p) * 4294967296.0).round() as u32;
    let keep = |r: u32| if r >= threshold { scale } else { 0.0 };
    let fill = |block: usize, m: &mut [f32]| {
        let stream = (block as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15);
        let mut rng = rand::rngs::SmallRng::seed_from_u64(seed ^ stream);
        let mut pairs = m.chunks_exact_mut(2);
        for pair in &mut pairs {
            let r = rng.next_u64();
            pair[0] = keep(r as u32);
            pair[1] = keep((r >> 32) as u32);
        }
        for v in pairs.into_remainder() {
            *v = keep(rng.next_u32());
        }
    };
    let mut mask = scratch(n);
    let whole = n / DROPOUT_BLOCK;
    let (head, tail) = mask.split_at_mut(whole * DROPOUT_BLOCK);
    par_rows(head, DROPOUT_BLOCK, |range, m| {
        for (block, m) in range.zip(m.chunks_exact_mut(DROPOUT_BLOCK)) {
            fill(block, m);
        }
    });
    fill(whole, tail);
    mask
}

struct DropoutOp {
    /// 0 or `1/(1 − p)` per value.
    mask: std::sync::Arc<Vec<f32>>,
}

impl DropoutOp {
    fn apply(&self, v: &[f32]) -> Vec<f32> {
        let mut out = scratch(v.len());
        par_rows(&mut out, 1, |range, o| {
            let (v, m) = (&v[range.clone()], &self.mask[range]);
            for ((o, v), m) in o.iter_mut().zip(v).zip(m) {
                *o = v * m;
            }
        });
        out
    }
}

impl CustomOp1 for DropoutOp {
    fn name(&self) -> &'static str {
        "dropout"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = values(s, l)?;
        if x.len() != self.mask.len() {
            candle_core::bail!("dropout: a mask of {} for {:?}", self.mask.len(), l.dims());
        }
        Ok((CpuStorage::F32(self.apply(x)), l.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, _y: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let g = g.detach().contiguous()?;
        let dx = with_f32(&g, |gv| Ok(self.apply(gv)))?;
        Ok(Some(Tensor::from_vec(dx, g.shape(), g.device())?))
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

/// Softmax over the last dimension: candle's fused kernel at inference, the op with a
/// gradient ([`crate::nn::ops::softmax`]) when one is needed.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if x.track_op() {
        crate::nn::ops::softmax(x, 1.0, false)
    } else {
        candle_nn::ops::softmax_last_dim(&x.contiguous()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::tests::max_diff;
    use candle_core::{Device, Var};

    /// Our op's values and its gradients for each of `vars` against the composed ops, under
    /// a random linear loss.
    fn grads_match(ours: &Tensor, want: &Tensor, vars: &[(&str, &Var)], what: &str) {
        let m = Tensor::randn(0f32, 1.0, ours.shape(), ours.device()).unwrap();
        let dv = max_diff(ours, want);
        assert!(dv < 1e-5, "{what}: values max |Δ| = {dv}");
        let g1 = (ours * &m).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (want * &m).unwrap().sum_all().unwrap().backward().unwrap();
        for (name, v) in vars {
            let (a, b) = (g1.get(v).unwrap(), g2.get(v).unwrap());
            assert_eq!(a.dims(), b.dims());
            let dg = max_diff(a, b);
            assert!(dg < 1e-4, "{what}: d{name} max |Δ| = {dg}");
        }
    }

    #[test]
    fn layer_norm_values_and_gradients_match_the_composed_ops() {
        let d = Device::Cpu;
        let x = Var::randn(0f32, 2.0, (3, 5, 37), &d).unwrap(); // rows with a 5-value tail
        let w = Var::randn(1f32, 0.3, 37, &d).unwrap();
        let b = Var::randn(0f32, 0.3, 37, &d).unwrap();
        let ours = layer_norm(&x, &w, &b, 1e-5).unwrap();
        let want = candle_nn::ops::layer_norm_slow(&x, &w, &b, 1e-5).unwrap();
        grads_match(
            &ours,
            &want,
            &[("x", &x), ("w", &w), ("b", &b)],
            "layer norm",
        );
    }

    #[test]
    fn linear_values_and_gradients_match_the_composed_ops() {
        let d = Device::Cpu;
        let x = Var::randn(0f32, 1.0, (13, 7), &d).unwrap();
        let w = Var::randn(0f32, 1.0, (5, 7), &d).unwrap();
        let b = Var::randn(0f32, 1.0, 5, &d).unwrap();
        let ours = linear(&x, &w, &b).unwrap();
        let want = x
            .matmul(&w.t().unwrap())
            .unwrap()
            .broadcast_add(&b)
            .unwrap();
        grads_match(&ours, &want, &[("x", &x), ("w", &w), ("b", &b)], "linear");
    }

    #[test]
    fn softmax_values_and_gradients_match_the_composed_ops() {
        let d = Device::Cpu;
        let x = Var::randn(0f32, 2.0, (2, 3, 19, 19), &d).unwrap();
        let mask = causal_mask(19, &d).unwrap();
        let last = candle_core::D::Minus1;
        let scaled = (&*x * 0.7).unwrap();
        let composed =
            candle_nn::ops::softmax(&scaled.broadcast_add(&mask).unwrap(), last).unwrap();
        grads_match(
            &softmax(&x, 0.7, true).unwrap(),
            &composed,
            &[("x", &x)],
            "causal",
        );
        let plain = candle_nn::ops::softmax(&x, last).unwrap();
        grads_match(
            &softmax(&x, 1.0, false).unwrap(),
            &plain,
            &[("x", &x)],
            "full",
        );
    }

    #[test]
    fn gelu_values_and_gradients_match_candle() {
        let d = Device::Cpu;
        let x = Var::randn(0f32, 2.0, (4, 301), &d).unwrap();
        grads_match(
            &gelu(&x).unwrap(),
            &x.gelu_erf().unwrap(),
            &[("x", &x)],
            "gelu",
        );
    }

    #[test]
    fn seeded_dropout_masks_repeat_and_ignore_the_thread_split() {
        let n = 5 * DROPOUT_BLOCK + 17;
        seed_dropout(7);
        let (a, b) = (dropout_mask(n, 0.1), dropout_mask(n, 0.1));
        assert_ne!(a, b, "successive masks of one stream differ");
        seed_dropout(7);
        assert_eq!(dropout_mask(n, 0.1), a, "the same seed, the same mask");
        // A longer mask splits into other thread ranges, yet starts with the same values.
        seed_dropout(7);
        let long = dropout_mask(3 * n, 0.1);
        assert_eq!(&long[..n], &a[..]);
        seed_dropout(8);
        assert_ne!(dropout_mask(n, 0.1), a, "another seed, another mask");
    }

    #[test]
    fn dropout_keeps_its_mask_for_the_gradient() {
        let d = Device::Cpu;
        // Large enough that the mask is drawn on several threads.
        let x = Var::randn(0f32, 1.0, (640, 500), &d).unwrap();
        let y = dropout(&x, 0.25).unwrap();
        let (xv, yv) = (
            x.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            y.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        );
        let kept: Vec<bool> = yv.iter().map(|v| *v != 0.0).collect();
        let share = kept.iter().filter(|k| **k).count() as f64 / kept.len() as f64;
        // 320k draws: the kept share within ~10 standard deviations (7.7e-4) of 1 − p.
        assert!((share - 0.75).abs() < 0.008, "kept {share}");
        // Each block from its own stream: the halves' masks differ.
        let half = kept.len() / 2;
        assert_ne!(kept[..half], kept[half..2 * half]);
        for ((x, y), k) in xv.iter().zip(&yv).zip(&kept) {
            if *k {
                assert!((y - x / 0.75).abs() < 1e-6);
            }
        }
        // d(sum y)/dx is the mask: 1/(1 − p) where kept, 0 where dropped.
        let g = y.sum_all().unwrap().backward().unwrap();
        let gx = g
            .get(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        for (g, k) in gx.iter().zip(&kept) {
            assert_eq!(*g, if *k { 1.0 / 0.75 } else { 0.0 });
        }
    }
}
