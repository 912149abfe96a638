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
//! the products of the full square. The products are [`tiles`]' (a pair's keys and values
//! laid out once, the head width and window padded to whole 16s), not a general sgemm's,
//! which spends as long packing such thin operands as multiplying them.

use super::Dims;
use crate::cpu::kernels::{
    dropout_row, exp_rows_shifted, mul_into, scratch, softmax_dropout_backward_rows,
    softmax_rows_lse,
};
use crate::cpu::team::{par_rows, Disjoint};
use crate::cpu::tiles::{self, ROWS};
use crate::cpu::with_f32;
use crate::nn::ops::values;
use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};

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
        let (t, pad) = (d.t, Pad::of(d));
        let mut lse = scratch(q.len() / d.c * d.heads);
        let mut y = scratch(q.len());
        let out = Disjoint::new(&mut y);
        par_rows(&mut lse, t, |units, lse| {
            let (mut kt, mut vr) = (pad.keys(), pad.keys());
            let (mut s, mut m) = (pad.block(), pad.block());
            let (mut qb, mut o, mut rows_out) = (pad.rows(), pad.rows(), pad.rows());
            for (u, lse) in units.zip(lse.chunks_exact_mut(t)) {
                pad.transpose(d, k, u, &mut kt);
                pad.rows_of(d, v, u, 0, t, 1.0, &mut vr);
                for (r0, rows, n) in self.blocks(t) {
                    let n16 = n.next_multiple_of(16);
                    pad.rows_of(d, q, u, r0, rows, self.scale, &mut qb);
                    let s = &mut s[..ROWS * n16];
                    tiles::scores(&qb, pad.w, &kt, pad.t, n16, s);
                    let live = &mut s[..rows * n16];
                    softmax_rows_lse(live, n16, self.live(r0, n), &mut lse[r0..r0 + rows]);
                    if let Some(dr) = &self.dropout {
                        let m = &mut m[..rows * n16];
                        dr.block(u, r0, n16, m);
                        live.iter_mut().zip(m.iter()).for_each(|(p, m)| *p *= m);
                    }
                    tiles::mix(s, n16, &vr, pad.w, &mut o);
                    let o = pad.narrow(d, &o, rows, 1.0, &mut rows_out);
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
        let (t, pad) = (d.t, Pad::of(d));
        let n_all = g.elem_count();
        let mut dq = scratch(n_all);
        // Per pair, its dK and dV (`[T, w]` each, padded), summed over the blocks, then put in
        // place.
        let pair = 2 * pad.t * pad.w;
        let mut dkv = vec![0f32; lse.len() / t * pair];
        let (mut dk, mut dv) = (scratch(n_all), scratch(n_all));
        let outs = [&mut dq, &mut dk, &mut dv].map(|o| Disjoint::new(o));
        with_f32(&g, |g| {
            with_f32(&y, |y| {
                with_f32(q, |q| {
                    with_f32(k, |k| {
                        with_f32(v, |v| {
                            par_rows(&mut dkv, pair, |units, dkv| {
                                let mut bufs = Bufs::new(pad);
                                for (u, dkv) in units.zip(dkv.chunks_exact_mut(pair)) {
                                    let lse = &lse[u * t..][..t];
                                    let (dk_u, dv_u) = dkv.split_at_mut(pad.t * pad.w);
                                    // SAFETY: dq, dk, dv hold [B, T, C]; pair u is this
                                    // thread's alone.
                                    unsafe {
                                        self.pair_backward(
                                            d,
                                            pad,
                                            u,
                                            lse,
                                            [g, y, q, k, v],
                                            &mut bufs,
                                            [dk_u, dv_u],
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

/// The extents the tile products take: the head width `w` and the window `t`, each padded
/// with zeros to whole 16s (the padded keys score 0 and the softmax masks them; the padded
/// rows of a last, short block are 0 and add nothing).
#[derive(Clone, Copy)]
struct Pad {
    w: usize,
    t: usize,
}

impl Pad {
    fn of(d: Dims) -> Pad {
        Pad {
            w: d.hd.next_multiple_of(16),
            t: d.t.next_multiple_of(16),
        }
    }

    /// A pair's keys or values, transposed (`[w, t]`) or as rows (`[t, w]`).
    fn keys(&self) -> Vec<f32> {
        vec![0f32; self.w * self.t]
    }

    /// A block's scores, probabilities or multipliers, `[ROWS, ≤ t]`.
    fn block(&self) -> Vec<f32> {
        vec![0f32; ROWS * self.t]
    }

    /// A block's rows of one head, `[ROWS, w]`.
    fn rows(&self) -> Vec<f32> {
        vec![0f32; ROWS * self.w]
    }

    /// Pair `u`'s `[T, hd]` head of `x` (`[B, T, C]`) into `out` transposed (`[w, t]`; the
    /// padding stays 0).
    fn transpose(&self, d: Dims, x: &[f32], u: usize, out: &mut [f32]) {
        let xh = d.head(x, u, 0);
        for j in 0..d.t {
            for (l, x) in xh.data[j * xh.ld..][..d.hd].iter().enumerate() {
                out[l * self.t + j] = *x;
            }
        }
    }

    /// Rows `r0..r0 + rows` of pair `u`'s head of `x`, times `scale`, into `out` (a block's
    /// `[ROWS, w]` or a pair's `[t, w]`, zero past them).
    #[allow(clippy::too_many_arguments)]
    fn rows_of(
        &self,
        d: Dims,
        x: &[f32],
        u: usize,
        r0: usize,
        rows: usize,
        scale: f32,
        out: &mut [f32],
    ) {
        out.fill(0.0);
        let xh = d.head(x, u, r0);
        for (i, o) in out.chunks_exact_mut(self.w).take(rows).enumerate() {
            for (o, x) in o.iter_mut().zip(&xh.data[i * xh.ld..][..d.hd]) {
                *o = scale * x;
            }
        }
    }

    /// The first `rows` rows of `x` (`[_, w]`), their first `hd` columns times `scale`, as
    /// `[rows, hd]` in `out`.
    fn narrow<'a>(
        &self,
        d: Dims,
        x: &[f32],
        rows: usize,
        scale: f32,
        out: &'a mut [f32],
    ) -> &'a [f32] {
        let out = &mut out[..rows * d.hd];
        for (o, x) in out.chunks_exact_mut(d.hd).zip(x.chunks_exact(self.w)) {
            for (o, x) in o.iter_mut().zip(x) {
                *o = scale * x;
            }
        }
        out
    }
}

/// One thread's scratch for the backward pass.
struct Bufs {
    /// The pair's keys and values transposed (for the scores), and its keys as rows (for dQ).
    kt: Vec<f32>,
    vt: Vec<f32>,
    kr: Vec<f32>,
    /// The block's probabilities, dropout multipliers and score gradients.
    p: Vec<f32>,
    m: Vec<f32>,
    ds: Vec<f32>,
    /// The block's query rows (times the scale), output-gradient rows and dQ rows.
    qb: Vec<f32>,
    gb: Vec<f32>,
    o: Vec<f32>,
    rows_out: Vec<f32>,
    dd: [f32; ROWS],
}

impl Bufs {
    fn new(pad: Pad) -> Bufs {
        Bufs {
            kt: pad.keys(),
            vt: pad.keys(),
            kr: pad.keys(),
            p: pad.block(),
            m: pad.block(),
            ds: pad.block(),
            qb: pad.rows(),
            gb: pad.rows(),
            o: pad.rows(),
            rows_out: pad.rows(),
            dd: [0.0; ROWS],
        }
    }
}

impl BlockedOp {
    /// Pair `u`'s backward pass from its log-sum-exps, `[dY, Y, q, k, v]` (`[B, T, C]` each):
    /// dQ block by block into `outs[0]`, dK and dV summed in `dkv` (`[t, w]` each, padded,
    /// zeroed) and then put into `outs[1]`, `outs[2]`.
    ///
    /// # Safety
    /// `outs` hold `[B, T, C]` values each, and only this thread writes pair `u`'s columns.
    #[allow(clippy::too_many_arguments)]
    unsafe fn pair_backward(
        &self,
        d: Dims,
        pad: Pad,
        u: usize,
        lse: &[f32],
        [g, y, q, k, v]: [&[f32]; 5],
        b: &mut Bufs,
        [dk, dv]: [&mut [f32]; 2],
        outs: &[Disjoint<f32>; 3],
    ) {
        let hd = d.hd;
        pad.transpose(d, k, u, &mut b.kt);
        pad.transpose(d, v, u, &mut b.vt);
        pad.rows_of(d, k, u, 0, d.t, 1.0, &mut b.kr);
        for (r0, rows, n) in self.blocks(d.t) {
            let n16 = n.next_multiple_of(16);
            let (p, m, ds) = (
                &mut b.p[..ROWS * n16],
                &mut b.m[..ROWS * n16],
                &mut b.ds[..ROWS * n16],
            );
            pad.rows_of(d, q, u, r0, rows, self.scale, &mut b.qb);
            pad.rows_of(d, g, u, r0, rows, 1.0, &mut b.gb);
            // The block's probabilities again: exp(scale · q·kᵀ − lse); its padded rows are 0.
            tiles::scores(&b.qb, pad.w, &b.kt, pad.t, n16, p);
            let live = rows * n16;
            exp_rows_shifted(&mut p[..live], n16, self.live(r0, n), &lse[r0..r0 + rows]);
            // D = rowsum(dY ⊙ Y).
            let (gb, yb) = (d.head(g, u, r0), d.head(y, u, r0));
            for (i, dd) in b.dd[..rows].iter_mut().enumerate() {
                let (gr, yr) = (&gb.data[i * d.c..][..hd], &yb.data[i * d.c..][..hd]);
                *dd = gr.iter().zip(yr).map(|(a, b)| a * b).sum();
            }
            // dV += (P ⊙ M)ᵀ · dY, with M the dropout multipliers (1 without dropout).
            match &self.dropout {
                Some(dr) => {
                    m[live..].fill(0.0);
                    dr.block(u, r0, n16, &mut m[..live]);
                    mul_into(p, m, ds);
                    tiles::gather(ds, n16, &b.gb, pad.w, dv);
                }
                None => {
                    m.fill(1.0);
                    tiles::gather(p, n16, &b.gb, pad.w, dv);
                }
            }
            // dS = P ⊙ ((dY·Vᵀ) ⊙ M − D); dQ = scale · dS·K, dK += scale · dSᵀ·Q.
            tiles::scores(&b.gb, pad.w, &b.vt, pad.t, n16, ds);
            softmax_dropout_backward_rows(&p[..live], &m[..live], &mut ds[..live], &b.dd[..rows]);
            tiles::mix(ds, n16, &b.kr, pad.w, &mut b.o);
            d.put(
                &outs[0],
                u,
                r0,
                pad.narrow(d, &b.o, rows, self.scale, &mut b.rows_out),
            );
            tiles::gather(ds, n16, &b.qb, pad.w, dk);
        }
        let mut whole = vec![0f32; d.t * hd];
        d.put(&outs[1], u, 0, pad.narrow(d, dk, d.t, 1.0, &mut whole));
        d.put(&outs[2], u, 0, pad.narrow(d, dv, d.t, 1.0, &mut whole));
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
    /// dropout, at three head widths: values to 1e-5 and gradients to 1e-4 of candle's
    /// composed ops.
    #[test]
    fn blocked_attention_matches_composed_ops_in_values_and_gradients() {
        let dev = Device::Cpu;
        let (b, t) = (2, 2 * ROWS + 5);
        // Head widths 16 (the `small` policy's), 12 (padded to 16) and 32 (two 16-lane chunks).
        for ((c, h), (causal, p)) in [(32, 2), (24, 2), (64, 2)].into_iter().flat_map(|ch| {
            [
                (true, None),
                (false, None),
                (true, Some(0.3)),
                (false, Some(0.2)),
            ]
            .map(|cp| (ch, cp))
        }) {
            let [q, k, v] = [0, 1, 2].map(|_| Var::randn(0f32, 1.0, (b, t, c), &dev).unwrap());
            let dropout = p.map(|p| (p, 17));
            let ours = attention(&q, &k, &v, h, causal, dropout).unwrap();
            let mask = full_mask(dropout.map(|(p, s)| Dropout::new(p, s)), b, h, t);
            let theirs = composed_attention(&q, &k, &v, h, causal, Some(&mask));
            let dy = max_diff(&ours, &theirs);
            assert!(
                dy < 1e-5,
                "c {c}, causal {causal}, dropout {p:?}: values Δ {dy}"
            );
            let w = Tensor::randn(0f32, 1.0, (b, t, c), &dev).unwrap();
            let [go, gt] =
                [&ours, &theirs].map(|y| (y * &w).unwrap().sum_all().unwrap().backward().unwrap());
            for x in [&q, &k, &v] {
                let dg = max_diff(go.get(x).unwrap(), gt.get(x).unwrap());
                assert!(
                    dg < 1e-4,
                    "c {c}, causal {causal}, dropout {p:?}: gradient Δ {dg}"
                );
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
