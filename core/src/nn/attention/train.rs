//! Multi-head attention as one CPU op with its gradient, for training: `q, k, v [B, T, C]`
//! (head `i` at columns `i·hd`) → `[B, T, C]`, with an optional causal mask and dropout on
//! the probabilities.
//!
//! Composed from tensor ops, a training step's attention copies q, k and v into
//! `[B, H, T, hd]`, the output back, and leaves four `[B, H, T, T]` nodes (scores, softmax,
//! dropout, product) in the graph, each of whose gradients candle zero-fills and sums into.
//! Here each (batch, head) pair runs its products on the columns where they lie, on MKL's
//! threads, and only the probabilities and the dropout mask are kept for the backward pass.
//! candle's composed ops remain the path off the CPU.

use super::Dims;
use crate::cpu::blas::{sgemm, sgemm_t, Mat};
use crate::cpu::kernels::{scratch, softmax_backward_rows, softmax_rows_inplace};
use crate::cpu::team::{par_rows, Disjoint};
use crate::cpu::with_f32;
use crate::nn::ops::{dropout_mask, next_dropout_seed, values};
use candle_core::{bail, CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor};
use std::sync::Mutex;

/// Windows longer than this take [`super::blocked`], which never holds `[T, T]`; shorter ones
/// keep this op, whose dropout stream trained every committed study arm (the slots' 85 tokens,
/// the 4×4 grid's 175), so that those runs repeat bit for bit.
const LONG: usize = 256;

/// `softmax(scale · q·kᵀ [+ causal mask]) · v` per head, dropout `p` on the probabilities;
/// `None` off the CPU or outside f32 (the caller composes tensor ops).
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    heads: usize,
    causal: bool,
    p: f32,
) -> Result<Option<Tensor>> {
    let on_cpu = |t: &Tensor| t.device().is_cpu() && t.dtype() == DType::F32;
    if !(on_cpu(q) && on_cpu(k) && on_cpu(v)) || p >= 1.0 {
        return Ok(None);
    }
    let (b, t, _) = q.dims3()?;
    if t > LONG {
        let dropout = (p > 0.0).then(|| (p, next_dropout_seed()));
        return super::blocked::attention(q, k, v, heads, causal, dropout).map(Some);
    }
    let mask = (p > 0.0).then(|| dropout_mask(b * heads * t * t, p));
    attention_masked(q, k, v, heads, causal, mask).map(Some)
}

/// [`attention`] with a given dropout mask (`[B, H, T, T]`: 0 or `1/(1 − p)`).
pub(crate) fn attention_masked(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    heads: usize,
    causal: bool,
    mask: Option<Vec<f32>>,
) -> Result<Tensor> {
    let (b, t, c) = q.dims3()?;
    if k.dims() != q.dims() || v.dims() != q.dims() || heads == 0 || c % heads != 0 {
        bail!(
            "attention: q {:?}, k {:?}, v {:?} in {heads} heads",
            q.dims(),
            k.dims(),
            v.dims()
        );
    }
    if mask.as_ref().is_some_and(|m| m.len() != b * heads * t * t) {
        bail!("attention: a dropout mask for other shapes");
    }
    let op = AttentionOp {
        heads,
        causal,
        scale: ((c / heads) as f32).powf(-0.5),
        mask,
        probs: Mutex::new(None),
    };
    q.contiguous()?
        .apply_op3(&k.contiguous()?, &v.contiguous()?, op)
}

struct AttentionOp {
    heads: usize,
    causal: bool,
    scale: f32,
    /// Dropout's multipliers on the probabilities, `[B, H, T, T]`.
    mask: Option<Vec<f32>>,
    /// The probabilities of the forward pass (before dropout), for the backward pass.
    probs: Mutex<Option<Vec<f32>>>,
}

impl AttentionOp {
    fn dims(&self, l: &Layout) -> Result<Dims> {
        Dims::of(l, self.heads)
    }

    /// Pair `u`'s share of the backward pass, from its probabilities `p` and the `[B, T, C]`
    /// values `[dY, q, k, v]`, into its columns of `[dq, dk, dv]`; `ds` (`[T, T]`), `buf` and
    /// `o` (`[T, hd]`) are scratch.
    ///
    /// # Safety
    /// `outs` hold `[B, T, C]` values each, and only this thread writes pair `u`'s columns.
    #[allow(clippy::too_many_arguments)]
    unsafe fn pair_backward(
        &self,
        d: Dims,
        u: usize,
        p: &[f32],
        ds: &mut [f32],
        [g, q, k, v]: [&[f32]; 4],
        buf: &mut Vec<f32>,
        o: &mut [f32],
        outs: &[Disjoint<f32>; 3],
    ) {
        let (t, hd) = (d.t, d.hd);
        let gy = d.head(g, u, 0);
        // dV = P_droppedᵀ · dY.
        let pd = Mat {
            data: self.dropped(p, u, buf),
            ld: t,
        };
        sgemm_t(t, hd, t, 1.0, (pd, true), (gy, false), 0.0, o, hd);
        d.put(&outs[2], u, 0, o);
        // dS = softmax′((dY · Vᵀ) ⊙ mask); dQ = scale · dS · K, dK = scale · dSᵀ · Q.
        sgemm(t, t, hd, 1.0, gy, d.head(v, u, 0), true, 0.0, ds, t);
        if let Some(m) = &self.mask {
            ds.iter_mut()
                .zip(&m[u * t * t..])
                .for_each(|(g, m)| *g *= m);
        }
        softmax_backward_rows(p, ds, t);
        let ds = Mat { data: &*ds, ld: t };
        sgemm(t, hd, t, self.scale, ds, d.head(k, u, 0), false, 0.0, o, hd);
        d.put(&outs[0], u, 0, o);
        sgemm_t(
            t,
            hd,
            t,
            self.scale,
            (ds, true),
            (d.head(q, u, 0), false),
            0.0,
            o,
            hd,
        );
        d.put(&outs[1], u, 0, o);
    }

    /// Probabilities after dropout, of pair `u`.
    fn dropped<'a>(&self, p: &'a [f32], u: usize, buf: &'a mut Vec<f32>) -> &'a [f32] {
        match &self.mask {
            None => p,
            Some(m) => {
                buf.clear();
                buf.extend(p.iter().zip(&m[u * p.len()..]).map(|(p, m)| p * m));
                buf
            }
        }
    }
}

impl CustomOp3 for AttentionOp {
    fn name(&self) -> &'static str {
        "attention"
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
        let (q, k, v) = (values(s1, l1)?, values(s2, l2)?, values(s3, l3)?);
        let d = self.dims(l1)?;
        let (t, causal) = (d.t, self.causal);
        let mut probs = scratch(q.len() / d.c * d.heads * t);
        let mut y = scratch(q.len());
        let out = Disjoint::new(&mut y);
        par_rows(&mut probs, t * t, |units, p| {
            let (mut buf, mut o) = (Vec::new(), scratch(t * d.hd));
            for (u, p) in units.zip(p.chunks_exact_mut(t * t)) {
                sgemm(
                    t,
                    t,
                    d.hd,
                    self.scale,
                    d.head(q, u, 0),
                    d.head(k, u, 0),
                    true,
                    0.0,
                    p,
                    t,
                );
                softmax_rows_inplace(p, t, |i| if causal { i + 1 } else { t });
                let pd = Mat {
                    data: self.dropped(p, u, &mut buf),
                    ld: t,
                };
                sgemm(
                    t,
                    d.hd,
                    t,
                    1.0,
                    pd,
                    d.head(v, u, 0),
                    false,
                    0.0,
                    &mut o,
                    d.hd,
                );
                // SAFETY: y holds [B, T, C]; pair u is this thread's alone.
                unsafe { d.put(&out, u, 0, &o) };
            }
        });
        *self.probs.lock().expect("a poisoned attention op") = Some(probs);
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        _y: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = g.detach().contiguous()?;
        let guard = self.probs.lock().expect("a poisoned attention op");
        let Some(probs) = guard.as_ref() else {
            bail!("attention: backward pass before the forward pass");
        };
        let d = self.dims(q.layout())?;
        let t = d.t;
        let n = g.elem_count();
        let (mut dq, mut dk, mut dv) = (scratch(n), scratch(n), scratch(n));
        let outs = [&mut dq, &mut dk, &mut dv].map(|o| Disjoint::new(o));
        let mut ds = scratch(probs.len());
        with_f32(&g, |g| {
            with_f32(q, |q| {
                with_f32(k, |k| {
                    with_f32(v, |v| {
                        par_rows(&mut ds, t * t, |units, ds| {
                            let (mut buf, mut o) = (Vec::new(), scratch(t * d.hd));
                            for (u, ds) in units.zip(ds.chunks_exact_mut(t * t)) {
                                let p = &probs[u * t * t..][..t * t];
                                let xs = [g, q, k, v];
                                // SAFETY: dq, dk, dv hold [B, T, C]; pair u is this
                                // thread's alone.
                                unsafe {
                                    self.pair_backward(d, u, p, ds, xs, &mut buf, &mut o, &outs)
                                };
                            }
                        });
                        Ok(())
                    })
                })
            })
        })?;
        let shape = q.shape();
        let grad = |x: Vec<f32>| Tensor::from_vec(x, shape, q.device()).map(Some);
        Ok((grad(dq)?, grad(dk)?, grad(dv)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::tests::{composed_attention as composed, max_diff};
    use candle_core::{Device, Var};

    #[test]
    fn attention_op_matches_composed_ops_in_values_and_gradients() {
        let dev = Device::Cpu;
        let (b, t, c, h) = (3, 17, 64, 4);
        for (causal, dropout) in [(true, false), (false, false), (true, true)] {
            let [q, k, v] = [0, 1, 2].map(|_| Var::randn(0f32, 1.0, (b, t, c), &dev).unwrap());
            let mask = dropout.then(|| dropout_mask(b * h * t * t, 0.3));
            let mask_t = mask
                .as_ref()
                .map(|m| Tensor::from_vec(m.clone(), (b, h, t, t), &dev).unwrap());
            let ours = attention_masked(&q, &k, &v, h, causal, mask).unwrap();
            let theirs = composed(&q, &k, &v, h, causal, mask_t.as_ref());
            let d = max_diff(&ours, &theirs);
            assert!(d < 1e-5, "causal {causal}, dropout {dropout}: values Δ {d}");
            // A loss that weighs every output differently.
            let w = Tensor::randn(0f32, 1.0, (b, t, c), &dev).unwrap();
            let [go, gt] =
                [&ours, &theirs].map(|y| (y * &w).unwrap().sum_all().unwrap().backward().unwrap());
            for x in [&q, &k, &v] {
                let d = max_diff(go.get(x).unwrap(), gt.get(x).unwrap());
                assert!(
                    d < 1e-4,
                    "causal {causal}, dropout {dropout}: gradient Δ {d}"
                );
            }
        }
    }

    /// A window over `LONG` takes the blocked op through this entry point, with
    /// its heads and mask: without dropout it equals this op, which keeps `[T, T]`.
    #[test]
    fn long_windows_take_the_blocked_op_and_agree_with_the_square_one() {
        let dev = Device::Cpu;
        let (b, t, c, h) = (1, 300, 32, 4);
        let [q, k, v] = [0, 1, 2].map(|_| Tensor::randn(0f32, 1.0, (b, t, c), &dev).unwrap());
        let long = attention(&q, &k, &v, h, true, 0.0).unwrap().unwrap();
        let square = attention_masked(&q, &k, &v, h, true, None).unwrap();
        let d = max_diff(&long, &square);
        assert!(d < 1e-5, "Δ {d}");
        let ours = super::super::blocked::attention(&q, &k, &v, h, true, None).unwrap();
        assert_eq!(
            max_diff(&long, &ours),
            0.0,
            "the entry point took another path"
        );
    }
}
