//! LeRobot's VQ-BeT GPT (nanoGPT with renamed fields), state-dict names unchanged so its
//! weights load directly: `transformer.wte` (a Linear), `transformer.wpe`,
//! `transformer.h.{i}.{ln_1, attn.c_attn, attn.c_proj, ln_2, mlp.0, mlp.2}`,
//! `transformer.ln_f`, `lm_head` (no bias). The `attn.bias` mask buffer is not a parameter.
//!
//! Training runs ops with gradients ([`crate::nn::ops`]: candle 0.11's own fused
//! LayerNorm and softmax pass none). Inference (`train = false`) takes the LayerNorm, MKL
//! products and fused attention of [`crate::nn`], and a policy step
//! ([`Gpt::forward_last`], [`cpu`]) runs on plain buffers, the last block for the last token
//! alone: the same function to fp32 rounding (tested against the training path), several
//! times faster at batch 1.

#[cfg(feature = "mkl")]
mod cpu;

use super::config::PolicyConfig;
use crate::encoders::Precision;
use crate::nn::attention::fused_attention;
use crate::nn::layer_norm::{layer_norm, LayerNorm};
use crate::nn::linear::{linear, linear_no_bias, Linear};
use candle_core::{Module, Result, Tensor};
use candle_nn::{embedding, Embedding, VarBuilder};

/// `a·b` (or `a·bᵀ`) over the leading dimensions of rank-4 `[B, H, m, k]` operands.
fn matmul4(a: &Tensor, b: &Tensor, transpose_b: bool) -> Result<Tensor> {
    let (b0, h, m, k) = a.dims4()?;
    let bd = b.dims4()?;
    let n = if transpose_b { bd.2 } else { bd.3 };
    let a3 = a.reshape((b0 * h, m, k))?;
    let b3 = b.reshape((b0 * h, bd.2, bd.3))?;
    crate::nn::matmul::batched_matmul(&a3, &b3, transpose_b)?.reshape((b0, h, m, n))
}

struct CausalSelfAttention {
    c_attn: Linear,
    c_proj: Linear,
    n_head: usize,
}

impl CausalSelfAttention {
    fn new(cfg: &PolicyConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            c_attn: linear(cfg.hidden, 3 * cfg.hidden, vb.pp("c_attn"))?,
            c_proj: linear(cfg.hidden, cfg.hidden, vb.pp("c_proj"))?,
            n_head: cfg.n_head,
        })
    }

    fn with_precision(self, p: Precision) -> Result<Self> {
        Ok(Self {
            c_attn: self.c_attn.with_precision(p)?,
            c_proj: self.c_proj.with_precision(p)?,
            ..self
        })
    }

    /// The last position's attention over every position `[B, n_head, T]` (the softmax the
    /// block applies; the last row needs no causal mask), from the block's normed input.
    fn last_row(&self, x: &Tensor) -> Result<Tensor> {
        let (b, t, c) = x.dims3()?;
        let hs = c / self.n_head;
        let qkv = self.c_attn.forward(x)?;
        let q = qkv
            .narrow(2, 0, c)?
            .narrow(1, t - 1, 1)?
            .reshape((b, 1, self.n_head, hs))?
            .transpose(1, 2)?
            .contiguous()?;
        let k = qkv
            .narrow(2, c, c)?
            .reshape((b, t, self.n_head, hs))?
            .transpose(1, 2)?
            .contiguous()?;
        let logits = (matmul4(&q, &k, true)? * (hs as f64).powf(-0.5))?;
        candle_nn::ops::softmax_last_dim(&logits)?.squeeze(2)
    }

    /// `residual` + the attention output (with dropout in training).
    fn forward(&self, x: &Tensor, residual: &Tensor, train: bool, dropout: f32) -> Result<Tensor> {
        let (b, t, c) = x.dims3()?;
        let hs = c / self.n_head;
        // q, k, v as [B, T, C] each: at inference slices of one product; in training each
        // from its slice of c_attn's weights, so that what the gradient splits is the small
        // weight, not the [B, T, 3C] activations.
        let [q, k, v] = if train {
            [0, 1, 2].map(|i| self.c_attn.rows(i * c, c)?.forward(x))
        } else {
            let qkv = self.c_attn.forward(x)?;
            let scale = (hs as f64).powf(-0.5);
            if let Some((y, _)) = fused_attention(&qkv, self.n_head, scale, true, 0)? {
                return self.c_proj.forward_add(&y, residual);
            }
            [0, 1, 2].map(|i| qkv.narrow(2, i * c, c))
        };
        let (q, k, v) = (q?, k?, v?);
        #[cfg(any(feature = "mkl", feature = "openblas"))]
        if train {
            let attention = crate::nn::attention::train::attention;
            if let Some(y) = attention(&q, &k, &v, self.n_head, true, dropout)? {
                return residual + crate::nn::ops::dropout(&self.c_proj.forward(&y)?, dropout)?;
            }
        }
        let heads = |x: &Tensor| {
            x.reshape((b, t, self.n_head, hs))?
                .transpose(1, 2)?
                .contiguous()
        };
        let (q, k, v) = (heads(&q)?, heads(&k)?, heads(&v)?);
        // The token-level causal mask inside the softmax (a fused op with its gradient on the
        // CPU; candle's ops with an additive mask elsewhere).
        let scale = (hs as f32).powf(-0.5);
        let att = crate::nn::ops::softmax(&matmul4(&q, &k, true)?, scale, true)?;
        let att = if train {
            crate::nn::ops::dropout(&att, dropout)?
        } else {
            att
        };
        let y = matmul4(&att, &v, false)?
            .transpose(1, 2)?
            .reshape((b, t, c))?;
        if train {
            residual + crate::nn::ops::dropout(&self.c_proj.forward(&y)?, dropout)?
        } else {
            self.c_proj.forward_add(&y, residual)
        }
    }
}

struct Block {
    ln_1: LayerNorm,
    attn: CausalSelfAttention,
    ln_2: LayerNorm,
    fc: Linear,
    proj: Linear,
}

impl Block {
    fn new(cfg: &PolicyConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            ln_1: layer_norm(cfg.hidden, 1e-5, vb.pp("ln_1"))?,
            attn: CausalSelfAttention::new(cfg, vb.pp("attn"))?,
            ln_2: layer_norm(cfg.hidden, 1e-5, vb.pp("ln_2"))?,
            fc: linear(cfg.hidden, 4 * cfg.hidden, vb.pp("mlp.0"))?,
            proj: linear(4 * cfg.hidden, cfg.hidden, vb.pp("mlp.2"))?,
        })
    }

    fn with_precision(self, p: Precision) -> Result<Self> {
        Ok(Self {
            attn: self.attn.with_precision(p)?,
            fc: self.fc.with_precision(p)?,
            proj: self.proj.with_precision(p)?,
            ..self
        })
    }

    fn forward(&self, x: &Tensor, train: bool, dropout: f32) -> Result<Tensor> {
        let fast = !train;
        let x = self
            .attn
            .forward(&self.ln_1.apply(x, fast)?, x, train, dropout)?;
        let h = self.fc.forward_gelu(&self.ln_2.apply(&x, fast)?)?;
        if train {
            &x + crate::nn::ops::dropout(&self.proj.forward(&h)?, dropout)?
        } else {
            self.proj.forward_add(&h, &x)
        }
    }
}

pub struct Gpt {
    wte: Linear,
    wpe: Embedding,
    blocks: Vec<Block>,
    ln_f: LayerNorm,
    lm_head: Linear,
    block_size: usize,
    dropout: f32,
    /// The blocks packed for the policy step's team ([`cpu`]), built at its first step.
    #[cfg(feature = "mkl")]
    plan: std::sync::Mutex<Option<std::sync::Arc<cpu::Plan>>>,
}

impl Gpt {
    pub fn new(cfg: &PolicyConfig, vb: VarBuilder) -> Result<Self> {
        let t = vb.pp("transformer");
        let blocks = (0..cfg.n_layer)
            .map(|i| Block::new(cfg, t.pp(format!("h.{i}"))))
            .collect::<Result<_>>()?;
        Ok(Self {
            wte: linear(cfg.token_dim, cfg.hidden, t.pp("wte"))?,
            wpe: embedding(cfg.block_size(), cfg.hidden, t.pp("wpe"))?,
            blocks,
            ln_f: layer_norm(cfg.hidden, 1e-5, t.pp("ln_f"))?,
            lm_head: linear_no_bias(cfg.hidden, cfg.gpt_output_dim, vb.pp("lm_head"))?,
            block_size: cfg.block_size(),
            dropout: cfg.dropout as f32,
            #[cfg(feature = "mkl")]
            plan: Default::default(),
        })
    }

    /// The dense layers at `p` (inference only; LayerNorms, attention products and the
    /// position embedding stay fp32).
    pub fn with_precision(self, p: Precision) -> Result<Self> {
        Ok(Self {
            wte: self.wte.with_precision(p)?,
            blocks: self
                .blocks
                .into_iter()
                .map(|b| b.with_precision(p))
                .collect::<Result<_>>()?,
            lm_head: self.lm_head.with_precision(p)?,
            #[cfg(feature = "mkl")]
            plan: Default::default(),
            ..self
        })
    }

    /// `x [B, T, token_dim]` → `[B, T, gpt_output_dim]` for every position.
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let mut h = self.embed(x, train)?;
        for block in &self.blocks {
            h = block.forward(&h, train, self.dropout)?;
        }
        self.lm_head.forward(&self.ln_f.apply(&h, !train)?)
    }

    /// Inference at the last position alone, `[B, 1, gpt_output_dim]`: what a policy step
    /// reads (the current frame's action token is the last token). With MKL on the CPU this
    /// is [`cpu`]'s buffer path: under the causal mask the earlier blocks still run on every
    /// position (the last block's keys and values), but the last block's query, projections
    /// and MLP, `ln_f` and the head run on one row (~1/9 of the step's products), and each
    /// block's heads and hidden units are split over MKL's threads in one fork for the whole
    /// step. Elsewhere, the full forward's last row.
    pub fn forward_last(&self, x: &Tensor) -> Result<Tensor> {
        #[cfg(feature = "mkl")]
        if let Some(y) = self.forward_last_cpu(x)? {
            return Ok(y);
        }
        let t = x.dim(1)?;
        self.forward(x, false)?.narrow(1, t - 1, 1)
    }

    /// The last token's attention over the sequence in every block, `[B, n_layer, n_head, T]`:
    /// what the debugger shows of a policy step. Computed beside the inference path (one more
    /// query·key product per block); rows sum to 1.
    pub fn last_token_attention(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = self.embed(x, false)?;
        let mut rows = Vec::with_capacity(self.blocks.len());
        for block in &self.blocks {
            rows.push(block.attn.last_row(&block.ln_1.apply(&h, true)?)?);
            h = block.forward(&h, false, 0.0)?;
        }
        Tensor::stack(&rows, 1)
    }

    /// Token embedding + learned position embedding (dropout in training).
    fn embed(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let (_b, t, _) = x.dims3()?;
        if t > self.block_size {
            candle_core::bail!("GPT block size is {}, got {t} tokens", self.block_size);
        }
        let pos = Tensor::arange(0u32, t as u32, x.device())?;
        let h = self
            .wte
            .forward(x)?
            .broadcast_add(&self.wpe.forward(&pos)?)?;
        if train {
            crate::nn::ops::dropout(&h, self.dropout)
        } else {
            Ok(h)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::{GoalMode, PolicyConfig};
    use candle_core::{DType, Device};
    use candle_nn::{VarBuilder, VarMap};

    #[test]
    fn inference_path_matches_the_differentiable_path() {
        let mut cfg = PolicyConfig::paper(GoalMode::TwoDExact);
        cfg.dropout = 0.0; // training mode without dropout: the differentiable ops alone
        let vm = VarMap::new();
        let gpt = Gpt::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
        // A VarMap starts every weight without an init hint at 0 (the output would be 0 on
        // every path): random weights everywhere, LayerNorm gains around 1.
        for (name, var) in vm.data().lock().unwrap().iter() {
            let r = Tensor::randn(0f32, 0.2, var.shape(), &Device::Cpu).unwrap();
            let gain = name.contains("ln_") && name.ends_with("weight");
            var.set(&if gain { (r + 1.0).unwrap() } else { r }).unwrap();
        }
        let x = Tensor::randn(
            0f32,
            1.0,
            (2, cfg.block_size(), cfg.token_dim),
            &Device::Cpu,
        )
        .unwrap();
        let slow = gpt.forward(&x, true).unwrap();
        // Inference on plain tensors, as a loaded checkpoint gives them (with `Var`s every
        // product keeps candle's differentiable path).
        let plain = vm
            .data()
            .lock()
            .unwrap()
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
            .collect();
        let gpt = Gpt::new(
            &cfg,
            VarBuilder::from_tensors(plain, DType::F32, &Device::Cpu),
        )
        .unwrap();
        let fast = gpt.forward(&x, false).unwrap();
        let scale = slow
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(
            scale > 0.1,
            "an output that cannot tell the paths apart: max |y| = {scale}"
        );
        let d = crate::nn::tests::max_diff(&slow, &fast);
        // fp32 rounding through eight blocks of a hot random network (weights of std 0.2):
        // ~1e-5 of the output's scale, from both the kernels' and MKL's summation orders.
        assert!(d <= 3e-5 * scale, "max |Δ| = {d} at max |y| = {scale}");
        eprintln!(
            "fused/MKL inference vs differentiable ops: max |Δ| = {d:e} at max |y| = {scale}"
        );
        let t = cfg.block_size();
        let last = gpt.forward_last(&x).unwrap();
        assert_eq!(last.dims(), &[2, 1, cfg.gpt_output_dim]);
        let dl = crate::nn::tests::max_diff(&slow.narrow(1, t - 1, 1).unwrap(), &last);
        assert!(dl <= 3e-5 * scale, "last position: max |Δ| = {dl}");
        // The step's blocks split over teams of other sizes: one part, heads split unevenly
        // (3), a head each (8).
        #[cfg(feature = "mkl")]
        for parts in [1, 3, 8] {
            let last = gpt.forward_last_team(&x, parts).unwrap().unwrap();
            let dl = crate::nn::tests::max_diff(&slow.narrow(1, t - 1, 1).unwrap(), &last);
            assert!(dl <= 3e-5 * scale, "{parts} parts: max |Δ| = {dl}");
        }
    }
}
