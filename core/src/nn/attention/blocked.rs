//! Training attention for long windows (the dense arm's 1,975 tokens): the function of
//! [`super::train`]'s op, computed [`ROWS`] query rows at a time so that nothing of size
//! `[T, T]` is ever held.
//!
//! [`super::train`] keeps every pair's `[T, T]` probabilities and dropout mask for the
//! backward pass and runs a dozen passes over them: at T = 1,975 that is 16 MB a (batch, head)
//! pair, far outside the cache, and a training step is memory-bound. Here the forward pass
//! keeps one log-sum-exp per row, and the backward pass recomputes a block's scores and
//! probabilities from it while they are in cache. The dropout multipliers come from a
//! counter-based hash of (seed, pair, row, column) ([`dropout_row`]), drawn again in the
//! backward pass. Under the causal mask a block reads only the keys up to its last row, half
//! the products of the full square.

use super::Dims;
use crate::cpu::blas::{sgemm, sgemm_t, Mat};
use crate::cpu::kernels::{
    dropout_row, exp_rows_shifted, mul_into, scratch, softmax_dropout_backward_rows,
    softmax_rows_lse,
};
use crate::cpu::team::{par_rows, Disjoint};
use crate::cpu::with_f32;
use crate::nn::ops::values;
use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};

/// Query rows per block: three `[ROWS, T]` buffers of a block stay in a core's L2 (384 KB at
/// T = 2,000).
const ROWS: usize = 16;

/// `softmax(scale · q·kᵀ [+ causal mask]) · v` per head of `q, k, v [B, T, C]`, dropout `p`
/// on the probabilities with multipliers drawn from `seed` (`None`: no dropout).
pub(crate) fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    heads: usize,
    causal: bool,
    dropout: Option<(f32, u64)>,
) -> Result<Tensor> {
    let (_, _, c) = q.dims3()?;
    if k.dims() != q.dims() || v.dims() != q.dims() || heads == 0 || c % heads != 0 {
        bail!(
            "attention: q {:?}, k {:?}, v {:?} in {heads} heads",
            q.dims(),
            k.dims(),
            v.dims()
        );
    }
    if dropout.is_some_and(|(p, _)| !(0.0..1.0).contains(&p)) {
        bail!("attention: dropout {dropout:?} outside [0, 1)");
    }
    let op = BlockedOp {
        heads,
        causal,
        scale: ((c / heads) as f32).powf(-0.5),
        dropout: dropout.map(|(p, seed)| Dropout::new(p, seed)),
        lse: std::sync::Mutex::new(None),
    };
    q.contiguous()?
        .apply_op3(&k.contiguous()?, &v.contiguous()?, op)
}

/// Inverted dropout on the probabilities: a kept value is scaled by `1/(1 − p)`.
#[derive(Clone, Copy, Debug)]
struct Dropout {
    seed: u64,
    /// A value is kept where its 32-bit hash is at least `p · 2³²`.
    threshold: u32,
    scale: f32,
}

impl Dropout {
    fn new(p: f32, seed: u64) -> Self {
        Dropout {
            seed,
            threshold: (f64::from(p) * 4294967296.0).round() as u32,
            scale: 1.0 / (1.0 - p),
        }
    }

    /// The multipliers of row `i` of pair `u`, its first `out.len()` columns.
    fn row(&self, u: usize, i: usize, out: &mut [f32]) {
        // SplitMix64's finaliser: every (pair, row) its own key.
        let mut z = self.seed ^ ((u as u64) << 32 | i as u64);
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^= z >> 31;
        dropout_row(z as u32, self.threshold, self.scale, out);
    }

    /// The `[rows, n]` multipliers of rows `r0..r0 + rows` of pair `u`.
    fn block(&self, u: usize, r0: usize, n: usize, out: &mut [f32]) {
        for (i, row) in out.chunks_exact_mut(n).enumerate() {
            self.row(u, r0 + i, row);
        }
    }
}

struct BlockedOp {
    heads: usize,
    causal: bool,
    scale: f32,
    dropout: Option<Dropout>,
    /// Each row's log-sum-exp of the forward pass, `[B, H, T]`, for the backward pass.
    lse: std::sync::Mutex<Option<Vec<f32>>>,
}

impl BlockedOp {
    fn dims(&self, l: &Layout) -> Result<Dims> {
        Dims::of(l, self.heads)
    }

    /// The blocks of rows, each with the keys it reads (`n`: all, or up to its last row).
    fn blocks(&self, t: usize) -> impl Iterator<Item = (usize, usize, usize)> + '_ {
        (0..t).step_by(ROWS).map(move |r0| {
            let rows = ROWS.min(t - r0);
            (r0, rows, if self.causal { r0 + rows } else { t })
        })
    }

    /// Row `i`'s live keys in a block from row `r0` reading `n` keys.
    fn live(&self, r0: usize, n: usize) -> impl Fn(usize) -> usize {
        let causal = self.causal;
        move |i| if causal { r0 + i + 1 } else { n }
    }
}

impl CustomOp3 for BlockedOp {
    fn name(&self) -> &'static str {
        "attention-blocked"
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
        let t = d.t;
        let mut lse = scratch(q.len() / d.c * d.heads);
        let mut y = scratch(q.len());
        let out = Disjoint::new(&mut y);
        par_rows(&mut lse, t, |units, lse| {
            let (mut s, mut m, mut o) =
                (scratch(ROWS * t), scratch(ROWS * t), scratch(ROWS * d.hd));
            for (u, lse) in units.zip(lse.chunks_exact_mut(t)) {
                for (r0, rows, n) in self.blocks(t) {
                    let s = &mut s[..rows * n];
                    let (kh, vh) = (d.head(k, u, 0), d.head(v, u, 0));
                    sgemm(
                        rows,
                        n,
                        d.hd,
                        self.scale,
                        d.head(q, u, r0),
                        kh,
                        true,
                        0.0,
                        s,
                        n,
                    );
                    softmax_rows_lse(s, n, self.live(r0, n), &mut lse[r0..r0 + rows]);
                    if let Some(dr) = &self.dropout {
                        let m = &mut m[..rows * n];
                        dr.block(u, r0, n, m);
                        s.iter_mut().zip(m.iter()).for_each(|(p, m)| *p *= m);
                    }
                    let o = &mut o[..rows * d.hd];
                    sgemm(
                        rows,
                        d.hd,
                        n,
                        1.0,
                        Mat { data: s, ld: n },
                        vh,
                        false,
                        0.0,
                        o,
                        d.hd,
                    );
                    // SAFETY: y holds [B, T, C]; pair u is this thread's alone.
                    unsafe { d.put(&out, u, r0, o) };
                }
            }
        });
        *self.lse.lock().expect("a poisoned attention op") = Some(lse);
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        y: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = g.detach().contiguous()?;
        let y = y.detach().contiguous()?;
        let guard = self.lse.lock().expect("a poisoned attention op");
        let Some(lse) = guard.as_ref() else {
            bail!("attention: backward pass before the forward pass");
        };
        let d = self.dims(q.layout())?;
        let (t, hd) = (d.t, d.hd);
        let n_all = g.elem_count();
        let mut dq = scratch(n_all);
        // Per pair, its dK and dV ([T, hd] each), summed over the blocks, then put in place.
        let mut dkv = vec![0f32; lse.len() * 2 * hd];
        let (mut dk, mut dv) = (scratch(n_all), scratch(n_all));
        let outs = [&mut dq, &mut dk, &mut dv].map(|o| Disjoint::new(o));
        with_f32(&g, |g| {
            with_f32(&y, |y| {
                with_f32(q, |q| {
                    with_f32(k, |k| {
                        with_f32(v, |v| {
                            par_rows(&mut dkv, 2 * t * hd, |units, dkv| {
                                let mut bufs = [0; 3].map(|_| scratch(ROWS * t));
                                let (mut o, mut dd) = (scratch(ROWS * hd), scratch(ROWS));
                                for (u, dkv) in units.zip(dkv.chunks_exact_mut(2 * t * hd)) {
                                    let lse = &lse[u * t..][..t];
                                    let xs = [g, y, q, k, v];
                                    let (dk_u, dv_u) = dkv.split_at_mut(t * hd);
                                    // SAFETY: dq, dk, dv hold [B, T, C]; pair u is this
                                    // thread's alone.
                                    unsafe {
                                        self.pair_backward(
                                            d, u, lse, xs, &mut bufs, &mut o, &mut dd, dk_u, dv_u,
                                            &outs,
                                        )
                                    };
                                }
                            });
                            Ok(())
                        })
                    })
                })
            })
        })?;
        let shape = q.shape();
        let grad = |x: Vec<f32>| Tensor::from_vec(x, shape, q.device()).map(Some);
        Ok((grad(dq)?, grad(dk)?, grad(dv)?))
    }
}

impl BlockedOp {
    /// Pair `u`'s backward pass from its log-sum-exps, `[dY, Y, q, k, v]` (`[B, T, C]` each):
    /// dQ block by block into `outs[0]`, dK and dV summed in `dk`, `dv` (`[T, hd]`, zeroed)
    /// and then put into `outs[1]`, `outs[2]`. `bufs`, `o` and `dd` are scratch.
    ///
    /// # Safety
    /// `outs` hold `[B, T, C]` values each, and only this thread writes pair `u`'s columns.
    #[allow(clippy::too_many_arguments)]
    unsafe fn pair_backward(
        &self,
        d: Dims,
        u: usize,
        lse: &[f32],
        [g, y, q, k, v]: [&[f32]; 5],
        [p, m, ds]: &mut [Vec<f32>; 3],
        o: &mut [f32],
        dd: &mut [f32],
        dk: &mut [f32],
        dv: &mut [f32],
        outs: &[Disjoint<f32>; 3],
    ) {
        let hd = d.hd;
        let (kh, vh) = (d.head(k, u, 0), d.head(v, u, 0));
        for (r0, rows, n) in self.blocks(d.t) {
            let (p, m, ds) = (&mut p[..rows * n], &mut m[..rows * n], &mut ds[..rows * n]);
            let (qb, gb, yb) = (d.head(q, u, r0), d.head(g, u, r0), d.head(y, u, r0));
            // The block's probabilities again: exp(scale · q·kᵀ − lse).
            sgemm(rows, n, hd, self.scale, qb, kh, true, 0.0, p, n);
            exp_rows_shifted(p, n, self.live(r0, n), &lse[r0..r0 + rows]);
            // D = rowsum(dY ⊙ Y).
            for (i, dd) in dd[..rows].iter_mut().enumerate() {
                let (gr, yr) = (&gb.data[i * d.c..][..hd], &yb.data[i * d.c..][..hd]);
                *dd = gr.iter().zip(yr).map(|(a, b)| a * b).sum();
            }
            // dV += (P ⊙ M)ᵀ · dY, with M the dropout multipliers (1 without dropout).
            let pm: &[f32] = match &self.dropout {
                Some(dr) => {
                    dr.block(u, r0, n, m);
                    mul_into(p, m, ds);
                    ds
                }
                None => {
                    m.fill(1.0);
                    p
                }
            };
            sgemm_t(
                n,
                hd,
                rows,
                1.0,
                (Mat { data: pm, ld: n }, true),
                (gb, false),
                1.0,
                dv,
                hd,
            );
            // dS = P ⊙ ((dY·Vᵀ) ⊙ M − D); dQ = scale · dS·K, dK += scale · dSᵀ·Q.
            sgemm(rows, n, hd, 1.0, gb, vh, true, 0.0, ds, n);
            softmax_dropout_backward_rows(p, m, ds, &dd[..rows]);
            let dsm = Mat { data: &*ds, ld: n };
            let o = &mut o[..rows * hd];
            sgemm(rows, hd, n, self.scale, dsm, kh, false, 0.0, o, hd);
            d.put(&outs[0], u, r0, o);
            sgemm_t(
                n,
                hd,
                rows,
                self.scale,
                (dsm, true),
                (qb, false),
                1.0,
                dk,
                hd,
            );
        }
        d.put(&outs[1], u, 0, dk);
        d.put(&outs[2], u, 0, dv);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::tests::{composed_attention, max_diff};
    use candle_core::{Device, Var};

    /// The `[B, H, T, T]` multipliers the op draws (all 1 without dropout).
    fn full_mask(dropout: Option<Dropout>, b: usize, h: usize, t: usize) -> Tensor {
        let mut m = vec![1f32; b * h * t * t];
        if let Some(dr) = dropout {
            for (u, pair) in m.chunks_exact_mut(t * t).enumerate() {
                dr.block(u, 0, t, pair);
            }
        }
        Tensor::from_vec(m, (b, h, t, t), &Device::Cpu).unwrap()
    }

    /// Several blocks and a ragged last one (t = 2·ROWS + 5), causal or not, with and without
    /// dropout: values to 1e-5 and gradients to 1e-4 of candle's composed ops.
    #[test]
    fn blocked_attention_matches_composed_ops_in_values_and_gradients() {
        let dev = Device::Cpu;
        let (b, t, c, h) = (2, 2 * ROWS + 5, 32, 2);
        for (causal, p) in [
            (true, None),
            (false, None),
            (true, Some(0.3)),
            (false, Some(0.2)),
        ] {
            let [q, k, v] = [0, 1, 2].map(|_| Var::randn(0f32, 1.0, (b, t, c), &dev).unwrap());
            let dropout = p.map(|p| (p, 17));
            let ours = attention(&q, &k, &v, h, causal, dropout).unwrap();
            let mask = full_mask(dropout.map(|(p, s)| Dropout::new(p, s)), b, h, t);
            let theirs = composed_attention(&q, &k, &v, h, causal, Some(&mask));
            let dy = max_diff(&ours, &theirs);
            assert!(dy < 1e-5, "causal {causal}, dropout {p:?}: values Δ {dy}");
            let w = Tensor::randn(0f32, 1.0, (b, t, c), &dev).unwrap();
            let [go, gt] =
                [&ours, &theirs].map(|y| (y * &w).unwrap().sum_all().unwrap().backward().unwrap());
            for x in [&q, &k, &v] {
                let dg = max_diff(go.get(x).unwrap(), gt.get(x).unwrap());
                assert!(dg < 1e-4, "causal {causal}, dropout {p:?}: gradient Δ {dg}");
            }
        }
    }

    /// The hash keeps 1 − p of the values (within 0.5 % over 1M draws), each row differently,
    /// and the same seed draws the same mask again.
    #[test]
    fn dropout_hash_keeps_one_minus_p_and_repeats() {
        let (p, t) = (0.1f32, 1000);
        let dr = Dropout::new(p, 5);
        let mut m = vec![0f32; t * t];
        dr.block(3, 0, t, &mut m);
        let kept = m.iter().filter(|v| **v > 0.0).count() as f64 / m.len() as f64;
        assert!((kept - 0.9).abs() < 0.005, "kept {kept}");
        assert!(m.iter().all(|v| *v == 0.0 || (*v - 1.0 / 0.9).abs() < 1e-6));
        assert_ne!(m[..t], m[t..2 * t], "two rows drew one mask");
        let mut again = vec![0f32; t * t];
        dr.block(3, 0, t, &mut again);
        assert_eq!(m, again);
        let mut other = vec![0f32; t];
        Dropout::new(p, 6).row(3, 0, &mut other);
        assert_ne!(m[..t], other[..], "another seed drew the same row");
        dr.row(4, 0, &mut other);
        assert_ne!(m[..t], other[..], "another pair drew the same row");
    }
}
