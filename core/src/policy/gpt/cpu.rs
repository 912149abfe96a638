//! A policy step's GPT on the CPU with MKL ([`Gpt::forward_last`]): the same function as the
//! tensor path, on plain buffers, in one fork of MKL's thread team ([`on_team`]) for all the
//! blocks instead of one fork per pass and per product.
//!
//! Each block's layers are split over the team in parts (one per thread): part `p` holds its
//! heads' rows of `c_attn` and the matching input columns of `c_proj`, and a slice of the
//! MLP's hidden units (rows of `mlp.0`, input columns of `mlp.2`), packed for MKL. A thread
//! runs its part from input to output on its own core — qkv product, its heads' attention,
//! its share of the projection, its MLP slice — reading half the block's weights and none of
//! the other thread's intermediates. Part 0 accumulates its share of each projection into
//! the residual stream, part `p > 0` into an accumulator of its own; the LayerNorm pass, split
//! by rows, folds the accumulators into the stream (and adds the projection biases) before it
//! normalises. Barriers separate the four phases of a block.
//!
//! The last block runs its attention, projections and MLP for the last token alone (the
//! first seven make its keys and values). Weights with a gradient (`Var`s) or on another
//! device take the tensor path.

use super::{Block, Gpt};
use crate::cpu::kernels::{add_rows_inplace, bias_gelu_inplace, layer_norm_rows, scratch};
use crate::cpu::mkl::{to_bf16_into, PackedB};
use crate::cpu::team::{barrier, on_team, team_size, Disjoint};
use crate::cpu::with_f32;
use crate::nn::attention::{head_attention, Attention};
use crate::nn::layer_norm::LayerNorm;
use candle_core::{bail, DType, Result, Tensor};
use std::ops::Range;
use std::sync::Arc;

const EPS: f32 = 1e-5;

fn plain(t: &Tensor) -> bool {
    t.device().is_cpu() && t.dtype() == DType::F32 && !t.track_op()
}

/// `rows += b` for each row (nothing without a bias).
fn add(rows: &mut [f32], b: &[f32]) {
    if !b.is_empty() {
        add_rows_inplace(rows, b);
    }
}

/// Range `i` of `n` near-equal ranges of `len`, starting at multiples of `align`.
fn share(len: usize, i: usize, n: usize, align: usize) -> Range<usize> {
    let at = |j: usize| (len * j / n).div_ceil(align) * align;
    at(i).min(len)..if i + 1 == n { len } else { at(i + 1).min(len) }
}

/// One thread's share of a block.
struct Part {
    /// Its heads' q, k, v rows of `c_attn` (`[t, 3w]` out, `w` = its heads' width).
    qkv: PackedB,
    qkv_bias: Vec<f32>,
    heads: Range<usize>,
    /// `c_proj`'s input columns of its heads.
    c_proj: PackedB,
    /// Its hidden units: rows of `mlp.0`, input columns of `mlp.2`.
    fc: PackedB,
    fc_bias: Vec<f32>,
    proj: PackedB,
}

struct BlockPlan {
    parts: Vec<Part>,
    ln_1: (Vec<f32>, Vec<f32>),
    ln_2: (Vec<f32>, Vec<f32>),
    c_proj_bias: Vec<f32>,
    proj_bias: Vec<f32>,
    /// The first query row: 0, or `t − 1` in the last block.
    q0: usize,
}

/// The blocks split for `t` tokens in parts (one per thread of the team), packed once.
pub(super) struct Plan {
    t: usize,
    blocks: Vec<BlockPlan>,
    bf16: bool,
    wte_bias: Vec<f32>,
    ln_f: (Vec<f32>, Vec<f32>),
}

impl LayerNorm {
    fn values(&self) -> Result<(Vec<f32>, Vec<f32>)> {
        Ok((self.weight.to_vec1()?, self.bias.to_vec1()?))
    }
}

impl Block {
    fn plan(&self, t: usize, q0: usize, parts: usize) -> Result<BlockPlan> {
        let (c_attn, c_proj) = (&self.attn.c_attn, &self.attn.c_proj);
        let c = c_proj.dims()?.0;
        let (heads, hidden) = (self.attn.n_head, self.fc.dims()?.0);
        let hd = c / heads;
        let m = t - q0;
        let parts = (0..parts)
            .map(|p| {
                let hs = share(heads, p, parts, 1);
                let cols = hs.start * hd..hs.end * hd;
                let qkv_rows = [0, c, 2 * c].map(|o| o + cols.start..o + cols.end);
                // Hidden units in blocks of 16 (one AVX-512 vector).
                let units = share(hidden, p, parts, 16);
                Ok(Part {
                    qkv: c_attn.packed_part(t, &qkv_rows, 0..c)?,
                    qkv_bias: c_attn.bias_part(&qkv_rows)?,
                    heads: hs,
                    c_proj: c_proj.packed_part(m, std::slice::from_ref(&(0..c)), cols)?,
                    fc: self.fc.packed_part(m, std::slice::from_ref(&units), 0..c)?,
                    fc_bias: self.fc.bias_part(std::slice::from_ref(&units))?,
                    proj: self
                        .proj
                        .packed_part(m, std::slice::from_ref(&(0..c)), units)?,
                })
            })
            .collect::<Result<_>>()?;
        Ok(BlockPlan {
            parts,
            ln_1: self.ln_1.values()?,
            ln_2: self.ln_2.values()?,
            c_proj_bias: c_proj.bias_values()?,
            proj_bias: self.proj.bias_values()?,
            q0,
        })
    }
}

impl Gpt {
    /// [`Gpt::forward_last`] on buffers; `None` where it does not apply.
    pub(super) fn forward_last_cpu(&self, x: &Tensor) -> Result<Option<Tensor>> {
        self.forward_last_team(x, team_size())
    }

    /// [`Self::forward_last_cpu`] with the blocks split in `parts` (at most one per head and
    /// per 16 hidden units).
    pub(super) fn forward_last_team(&self, x: &Tensor, parts: usize) -> Result<Option<Tensor>> {
        let wpe = self.wpe.embeddings();
        let lns = |b: &Block| [&b.ln_1, &b.ln_2].map(|l| plain(&l.weight) && plain(&l.bias));
        let linears =
            |b: &Block| [&b.attn.c_attn, &b.attn.c_proj, &b.fc, &b.proj].map(|l| l.is_plain());
        let ready = plain(x)
            && plain(wpe)
            && self.wte.is_plain()
            && self.lm_head.is_plain()
            && plain(&self.ln_f.weight)
            && plain(&self.ln_f.bias)
            && self
                .blocks
                .iter()
                .all(|b| lns(b).iter().chain(&linears(b)).all(|ok| *ok));
        let Some(first) = self.blocks.first().filter(|_| ready) else {
            return Ok(None);
        };
        let (b, t, d) = x.dims3()?;
        if t == 0 || t > self.block_size {
            bail!("GPT block size is {}, got {t} tokens", self.block_size);
        }
        // At most a part per head, and per 16 hidden units.
        let most = first.attn.n_head.min(first.fc.dims()?.0 / 16);
        let plan = self.plan(t, parts.clamp(1, most.max(1)))?;
        let x = x.contiguous()?;
        let wpe = wpe.narrow(0, 0, t)?.contiguous()?;
        let out_dim = self.lm_head.dims()?.0;
        let mut y = Vec::with_capacity(b * out_dim);
        with_f32(&x, |xv| {
            with_f32(&wpe, |pv| {
                for seq in xv.chunks_exact(t * d) {
                    y.extend(self.sequence_last(&plan, seq, pv)?);
                }
                Ok(())
            })
        })?;
        Ok(Some(Tensor::from_vec(y, (b, 1, out_dim), x.device())?))
    }

    /// The blocks split in `parts` for `t` tokens: packed at the first step of this length,
    /// then kept.
    fn plan(&self, t: usize, parts: usize) -> Result<Arc<Plan>> {
        let mut cache = self.plan.lock().expect("a packing panicked");
        if let Some(p) = cache
            .as_ref()
            .filter(|p| p.t == t && p.blocks[0].parts.len() == parts)
        {
            return Ok(p.clone());
        }
        let last = self.blocks.len() - 1;
        let blocks = (self.blocks.iter().enumerate())
            .map(|(i, b)| b.plan(t, if i == last { t - 1 } else { 0 }, parts))
            .collect::<Result<_>>()?;
        let p = Arc::new(Plan {
            t,
            blocks,
            bf16: self.blocks[0].fc.is_bf16(),
            wte_bias: self.wte.bias_values()?,
            ln_f: self.ln_f.values()?,
        });
        *cache = Some(p.clone());
        Ok(p)
    }

    /// One sequence `x [t, token_dim]` → the head's output at its last position.
    fn sequence_last(&self, plan: &Plan, x: &[f32], wpe: &[f32]) -> Result<Vec<f32>> {
        let (c, t) = (self.wte.dims()?.0, plan.t);
        // h = wpe + b + x·Wᵀ: the embedding's bias and the positions preloaded.
        let mut h = wpe.to_vec();
        add(&mut h, &plan.wte_bias);
        self.wte.product_into(x, t, 1.0, &mut h)?;
        let parts = plan.blocks[0].parts.len();
        let heads = self.blocks[0].attn.n_head;
        // Parts 1.. accumulate here, [t, c] each; the LayerNorm passes fold them into h.
        let mut acc = vec![0f32; (parts - 1) * t * c];
        let mut n = scratch(t * c);
        let mut nb = vec![0u16; if plan.bf16 { t * c } else { 0 }];
        let (sh, sacc, sn, snb) = (
            Disjoint::new(&mut h),
            Disjoint::new(&mut acc),
            Disjoint::new(&mut n),
            Disjoint::new(&mut nb),
        );
        on_team(parts, |i, threads| {
            // SAFETY (every access below): the phases are split by barriers; in a phase a
            // thread writes only its rows of h, acc, n, nb (LayerNorm passes) or its parts'
            // accumulator (products), and reads n, nb whole only where no thread writes them.
            let mut scratch = PartScratch::default();
            for bp in &plan.blocks {
                let q0 = bp.q0;
                let fold = |rows: Range<usize>, ln: &(Vec<f32>, Vec<f32>), bias: &[f32]| unsafe {
                    let span = rows.start * c..rows.end * c;
                    let h = sh.get(span.clone());
                    for p in 1..parts {
                        let a = sacc.get((p - 1) * t * c + span.start..(p - 1) * t * c + span.end);
                        for (hr, ar) in h.chunks_exact_mut(c).zip(a.chunks_exact_mut(c)) {
                            add_rows_inplace(hr, ar);
                            ar.fill(0.0);
                        }
                    }
                    let n = sn.get(span.clone());
                    layer_norm_rows(h, &ln.0, &ln.1, EPS, n);
                    add(h, bias);
                    if plan.bf16 {
                        to_bf16_into(n, snb.get(span));
                    }
                };
                // This thread's rows of from..t.
                let mine = |from: usize| {
                    let r = share(t - from, i, threads, 1);
                    from + r.start..from + r.end
                };
                fold(mine(0), &bp.ln_1, &bp.c_proj_bias);
                barrier();
                for p in (i..parts).step_by(threads) {
                    let (n, nb) = unsafe { (sn.read(0..t * c), snb.read(0..snb.len())) };
                    let out = unsafe { accumulator(&sh, &sacc, p, t, c, q0) };
                    scratch.attention(&bp.parts[p], q0, heads, c, n, nb, out);
                }
                barrier();
                fold(mine(q0), &bp.ln_2, &bp.proj_bias);
                barrier();
                for p in (i..parts).step_by(threads) {
                    let span = q0 * c..t * c;
                    let (n, nb) = unsafe {
                        (
                            sn.read(span.clone()),
                            snb.read(if plan.bf16 { span } else { 0..0 }),
                        )
                    };
                    let out = unsafe { accumulator(&sh, &sacc, p, t, c, q0) };
                    scratch.mlp(&bp.parts[p], t - q0, n, nb, out);
                }
                barrier();
            }
        });
        // The last row, folded: ln_f and the head (lm_head has no bias in LeRobot's GPT).
        let last = &mut h[(t - 1) * c..];
        for p in 1..parts {
            add_rows_inplace(last, &acc[(p - 1) * t * c + (t - 1) * c..][..c]);
        }
        let mut n = scratch(c);
        layer_norm_rows(last, &plan.ln_f.0, &plan.ln_f.1, EPS, &mut n);
        let mut y = scratch(self.lm_head.dims()?.0);
        self.lm_head.product_into(&n, 1, 0.0, &mut y)?;
        Ok(y)
    }
}

/// Part `p`'s output rows `q0..t`: the residual stream for part 0, its accumulator else.
///
/// # Safety
/// Only part `p` writes them in this phase.
#[allow(clippy::mut_from_ref)]
unsafe fn accumulator<'a>(
    h: &'a Disjoint<f32>,
    acc: &'a Disjoint<f32>,
    p: usize,
    t: usize,
    c: usize,
    q0: usize,
) -> &'a mut [f32] {
    match p {
        0 => h.get(q0 * c..t * c),
        p => acc.get((p - 1) * t * c + q0 * c..p * t * c),
    }
}

/// A thread's own buffers, reused across blocks.
#[derive(Default)]
struct PartScratch {
    qkv: Vec<f32>,
    probs: Vec<f32>,
    y: Vec<f32>,
    f: Vec<f32>,
    bf16: Vec<u16>,
}

/// `v` resized to `len` (values stale: the next product or pass overwrites them).
fn sized<T: Copy + Default>(v: &mut Vec<T>, len: usize) -> &mut [T] {
    v.resize(len, T::default());
    &mut v[..len]
}

/// `x` rounded to bf16 in `buf` for a bf16 product (`wanted`), else nothing.
fn bf16_of<'a>(buf: &'a mut Vec<u16>, x: &[f32], wanted: bool) -> &'a [u16] {
    if !wanted {
        return &[];
    }
    let b = sized(buf, x.len());
    to_bf16_into(x, b);
    b
}

impl PartScratch {
    /// Part `p`'s attention: its heads' q, k, v from the normalised stream `n [t, c]`, their
    /// attention, and its share of `c_proj` added into `out [m, c]`.
    #[allow(clippy::too_many_arguments)]
    fn attention(
        &mut self,
        part: &Part,
        q0: usize,
        heads: usize,
        c: usize,
        n: &[f32],
        nb: &[u16],
        out: &mut [f32],
    ) {
        let (t, hd) = (n.len() / c, c / heads);
        let (m, w) = (t - q0, part.heads.len() * hd);
        let qkv = sized(&mut self.qkv, t * 3 * w);
        if part.qkv_bias.is_empty() {
            qkv.fill(0.0);
        } else {
            qkv.chunks_exact_mut(3 * w)
                .for_each(|r| r.copy_from_slice(&part.qkv_bias));
        }
        part.qkv.compute(n, nb, 1.0, qkv);
        let at = Attention {
            n: t,
            c,
            h: heads,
            scale: (hd as f32).powf(-0.5),
            causal: true,
            q0,
        };
        let probs = sized(&mut self.probs, m * t);
        let y = sized(&mut self.y, m * w);
        for j in 0..part.heads.len() {
            let col = |i: usize| i * w + j * hd;
            head_attention(
                at,
                qkv,
                3 * w,
                [col(0), col(1), col(2)],
                probs,
                &mut y[j * hd..],
                w,
            );
        }
        part.c_proj
            .compute(y, bf16_of(&mut self.bf16, y, !nb.is_empty()), 1.0, out);
    }

    /// Part `p`'s MLP slice on `m` rows of the normalised stream `n [m, c]`, its share of
    /// `mlp.2` added into `out [m, c]`.
    fn mlp(&mut self, part: &Part, m: usize, n: &[f32], nb: &[u16], out: &mut [f32]) {
        let units = part.fc.cols();
        let f = sized(&mut self.f, m * units);
        part.fc.compute(n, nb, 0.0, f);
        bias_gelu_inplace(f, &part.fc_bias);
        part.proj
            .compute(f, bf16_of(&mut self.bf16, f, !nb.is_empty()), 1.0, out);
    }
}
