//! A policy step's GPT on the CPU with MKL ([`Gpt::forward_last`]): the same function as the
//! tensor path, on plain buffers between the packed MKL products, so that
//!
//! - the residual stream is updated in place: each projection accumulates into it
//!   (`beta = 1`), its bias added in the pass that reads the stream just before (the
//!   LayerNorm), with no copy of the stream and no allocation of a tensor per op;
//! - every pass between products runs on MKL's own threads ([`rows_in_parallel`]): per block,
//!   LayerNorm (+ qkv bias, + projection bias), the attention heads, LayerNorm again, bias +
//!   GELU — four forks where the tensor path took six and two copies;
//! - the last block runs its attention, projections and MLP for the last token alone (the
//!   first seven make its keys and values).
//!
//! Weights with a gradient (`Var`s) or on another device take the tensor path.

use super::{Block, Gpt, LayerNorm};
use crate::encoders::kernels::{add_rows_inplace, bias_gelu_inplace, layer_norm_rows, scratch};
use crate::encoders::linear::{attention_into, with_f32, Attention};
use crate::encoders::mkl::rows_in_parallel;
use candle_core::{bail, DType, Result, Tensor};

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

impl LayerNorm {
    fn values(&self) -> Result<(Vec<f32>, Vec<f32>)> {
        Ok((self.weight.to_vec1()?, self.bias.to_vec1()?))
    }
}

impl Gpt {
    /// [`Gpt::forward_last`] on buffers; `None` where it does not apply.
    pub(super) fn forward_last_cpu(&self, x: &Tensor) -> Result<Option<Tensor>> {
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
        if !ready {
            return Ok(None);
        }
        let (b, t, d) = x.dims3()?;
        if t > self.block_size {
            bail!("GPT block size is {}, got {t} tokens", self.block_size);
        }
        let x = x.contiguous()?;
        let wpe = wpe.narrow(0, 0, t)?.contiguous()?;
        let out_dim = self.lm_head.dims()?.0;
        let mut y = Vec::with_capacity(b * out_dim);
        with_f32(&x, |xv| {
            with_f32(&wpe, |pv| {
                for seq in xv.chunks_exact(t * d) {
                    y.extend(self.sequence_last(seq, t, pv)?);
                }
                Ok(())
            })
        })?;
        Ok(Some(Tensor::from_vec(y, (b, 1, out_dim), x.device())?))
    }

    /// One sequence `x [t, token_dim]` → the head's output at its last position.
    fn sequence_last(&self, x: &[f32], t: usize, wpe: &[f32]) -> Result<Vec<f32>> {
        let c = self.wte.dims()?.0;
        // h = wpe + b + x·Wᵀ: the embedding's bias and the positions preloaded.
        let mut h = wpe.to_vec();
        add(&mut h, &self.wte.bias_values()?);
        self.wte.product_into(x, t, 1.0, &mut h)?;
        let (last, rest) = self.blocks.split_last().expect("a GPT has a block");
        for block in rest {
            block.forward_cpu(&mut h, t, c, 0)?;
        }
        last.forward_cpu(&mut h, t, c, t - 1)?;
        let (w, b) = self.ln_f.values()?;
        let mut n = scratch(c);
        layer_norm_rows(&h, &w, &b, EPS, &mut n);
        let mut y = scratch(self.lm_head.dims()?.0);
        // lm_head has no bias (LeRobot's GPT).
        self.lm_head.product_into(&n, 1, 0.0, &mut y)?;
        Ok(y)
    }
}

impl Block {
    /// This block on the residual stream `h [t, c]` in place, for the queries from row `q0`
    /// on: `h` keeps those `t − q0` rows.
    fn forward_cpu(&self, h: &mut Vec<f32>, t: usize, c: usize, q0: usize) -> Result<()> {
        let (c_attn, c_proj) = (&self.attn.c_attn, &self.attn.c_proj);
        let ((w1, b1), (w2, b2)) = (self.ln_1.values()?, self.ln_2.values()?);
        let (b_attn, b_cproj) = (c_attn.bias_values()?, c_proj.bias_values()?);
        let (b_fc, b_proj) = (self.fc.bias_values()?, self.proj.bias_values()?);
        // ln_1, the qkv bias preloaded, and the attention projection's bias into the stream
        // (which that projection then accumulates into).
        let mut n = scratch(t * c);
        let mut qkv = scratch(t * 3 * c);
        rows_in_parallel(t, [&mut n[..], &mut qkv, &mut h[..]], |_, [n, qkv, h]| {
            layer_norm_rows(h, &w1, &b1, EPS, n);
            add(h, &b_cproj);
            for r in qkv.chunks_exact_mut(3 * c) {
                if b_attn.is_empty() {
                    r.fill(0.0);
                } else {
                    r.copy_from_slice(&b_attn);
                }
            }
        });
        c_attn.product_into(&n, t, 1.0, &mut qkv)?;
        let (heads, m) = (self.attn.n_head, t - q0);
        let at = Attention {
            n: t,
            c,
            h: heads,
            scale: ((c / heads) as f32).powf(-0.5),
            causal: true,
            q0,
        };
        let mut probs = scratch(heads * m * t);
        let mut y = scratch(m * c);
        attention_into(at, &qkv, &mut probs, &mut y);
        h.drain(..q0 * c);
        c_proj.product_into(&y, m, 1.0, h)?;
        // ln_2, and the MLP output projection's bias into the stream.
        let n = &mut n[..m * c];
        rows_in_parallel(m, [&mut n[..], &mut h[..]], |_, [n, h]| {
            layer_norm_rows(h, &w2, &b2, EPS, n);
            add(h, &b_proj);
        });
        let mut f = scratch(m * self.fc.dims()?.0);
        self.fc.product_into(n, m, 0.0, &mut f)?;
        rows_in_parallel(m, [&mut f[..]], |_, [f]| bias_gelu_inplace(f, &b_fc));
        self.proj.product_into(&f, m, 1.0, h)
    }
}
