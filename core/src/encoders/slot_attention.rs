//! SPOT's slot-attention encoder (`slot_attn.*` in the SPOT checkpoint), inference path.
//!
//! ViT features → LN → MLP (no residual) → Slot Attention: 3 iterations, learned slot
//! initialisation, one head, keys scaled by `slot_size^-0.5`, softmax over the *slots*,
//! masks taken before the `+eps` renormalisation over the patches, GRU update and a
//! residual MLP. `../shared/docs/spot.md` §5 is the specification followed line by line.

use crate::nn::layer_norm::{layer_norm, LayerNorm};
use crate::nn::linear::{linear, linear_no_bias, Linear};
use crate::nn::ops::softmax_last_dim;
use candle_core::{bail, Module, Result, Tensor, D};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Config {
    pub num_slots: usize,
    pub slot_size: usize,
    pub input_size: usize,
    pub num_iterations: usize,
    pub mlp_hidden_size: usize,
    /// Added to the attention before renormalising over the patches.
    pub epsilon: f64,
    /// Every SPOT LayerNorm uses PyTorch's default.
    pub layer_norm_eps: f64,
}

impl Config {
    /// The bundled small encoder (`spot-small`): 7 slots of 64 on the small ViT's 96-dim features.
    pub fn small() -> Config {
        Config {
            num_slots: 7,
            slot_size: 64,
            input_size: 96,
            num_iterations: 3,
            mlp_hidden_size: 128,
            epsilon: 1e-8,
            layer_norm_eps: 1e-5,
        }
    }

    /// The released COCO model.
    pub fn spot_coco() -> Config {
        Config {
            num_slots: 7,
            slot_size: 256,
            input_size: 768,
            num_iterations: 3,
            mlp_hidden_size: 1024,
            epsilon: 1e-8,
            layer_norm_eps: 1e-5,
        }
    }
}

/// `Linear → ReLU → Linear`, keyed `{0, 2}` as in `nn.Sequential`.
struct Mlp {
    l0: Linear,
    l2: Linear,
}

impl Mlp {
    fn new(input: usize, hidden: usize, output: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            l0: linear(input, hidden, vb.pp("0"))?,
            l2: linear(hidden, output, vb.pp("2"))?,
        })
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.l2.forward(&self.l0.forward(x)?.relu()?)
    }
}

/// PyTorch `nn.GRUCell`, gates stacked `[r; z; n]`, `b_hn` inside the reset product.
struct GruCell {
    ih: Linear,
    hh: Linear,
    size: usize,
}

impl GruCell {
    fn new(input: usize, hidden: usize, vb: VarBuilder) -> Result<Self> {
        let ih = Linear::new(
            vb.get((3 * hidden, input), "weight_ih")?,
            Some(vb.get(3 * hidden, "bias_ih")?),
        );
        let hh = Linear::new(
            vb.get((3 * hidden, hidden), "weight_hh")?,
            Some(vb.get(3 * hidden, "bias_hh")?),
        );
        Ok(Self {
            ih,
            hh,
            size: hidden,
        })
    }

    fn forward(&self, x: &Tensor, h: &Tensor) -> Result<Tensor> {
        let gi = self.ih.forward(x)?;
        let gh = self.hh.forward(h)?;
        let s = self.size;
        let r =
            candle_nn::ops::sigmoid(&(gi.narrow(D::Minus1, 0, s)? + gh.narrow(D::Minus1, 0, s)?)?)?;
        let z =
            candle_nn::ops::sigmoid(&(gi.narrow(D::Minus1, s, s)? + gh.narrow(D::Minus1, s, s)?)?)?;
        let n =
            (gi.narrow(D::Minus1, 2 * s, s)? + (&r * gh.narrow(D::Minus1, 2 * s, s)?)?)?.tanh()?;
        // (1 − z) ⊙ n + z ⊙ h
        (&n - (&z * &n)?)? + (&z * h)?
    }
}

struct SlotAttention {
    norm_inputs: LayerNorm,
    norm_slots: LayerNorm,
    norm_mlp: LayerNorm,
    project_q: Linear,
    project_k: Linear,
    project_v: Linear,
    gru: GruCell,
    mlp: Mlp,
    cfg: Config,
}

impl SlotAttention {
    fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let ln = cfg.layer_norm_eps;
        let (d, s) = (cfg.input_size, cfg.slot_size);
        Ok(Self {
            norm_inputs: layer_norm(d, ln, vb.pp("norm_inputs"))?,
            norm_slots: layer_norm(s, ln, vb.pp("norm_slots"))?,
            norm_mlp: layer_norm(s, ln, vb.pp("norm_mlp"))?,
            project_q: linear_no_bias(s, s, vb.pp("project_q"))?,
            project_k: linear_no_bias(d, s, vb.pp("project_k"))?,
            project_v: linear_no_bias(d, s, vb.pp("project_v"))?,
            gru: GruCell::new(s, s, vb.pp("gru"))?,
            mlp: Mlp::new(s, cfg.mlp_hidden_size, s, vb.pp("mlp"))?,
            cfg: cfg.clone(),
        })
    }

    /// `x [B, N, D]`, `init [B, K, S]` → (slots `[B, K, S]`, masks `[B, N, K]`).
    fn forward(&self, x: &Tensor, init: &Tensor) -> Result<(Tensor, Tensor)> {
        let (b, _n, _) = x.dims3()?;
        let (k_slots, s) = (self.cfg.num_slots, self.cfg.slot_size);
        let xin = self.norm_inputs.forward(x)?;
        let k = (self.project_k.forward(&xin)? * (s as f64).powf(-0.5))?;
        let v = self.project_v.forward(&xin)?;
        let mut slots = init.clone();
        let mut masks = None;
        for it in 0..self.cfg.num_iterations {
            if it + 1 == self.cfg.num_iterations {
                // Bi-level truncation's forward value, evaluated as SPOT does.
                slots = ((&slots + init)? - init)?;
            }
            let prev = slots.clone();
            let q = self.project_q.forward(&self.norm_slots.forward(&slots)?)?;
            let logits = k.matmul(&q.t()?)?; // [B, N, K]
            let attn = softmax_last_dim(&logits)?; // over the slots
            let w = (&attn + self.cfg.epsilon)?;
            let w = w.broadcast_div(&w.sum_keepdim(1)?)?; // over the patches
            let updates = w.t()?.matmul(&v)?; // [B, K, S]
            let h = self
                .gru
                .forward(
                    &updates.reshape((b * k_slots, s))?,
                    &prev.reshape((b * k_slots, s))?,
                )?
                .reshape((b, k_slots, s))?;
            slots = (&h + self.mlp.forward(&self.norm_mlp.forward(&h)?)?)?;
            masks = Some(attn);
        }
        Ok((slots, masks.expect("at least one iteration")))
    }
}

/// `slot_attn` of a SPOT checkpoint.
pub struct SlotAttentionEncoder {
    layer_norm: LayerNorm,
    mlp: Mlp,
    slots_init: Tensor,
    slot_attention: SlotAttention,
    cfg: Config,
}

/// Slots and their masks for a batch of images.
pub struct Slots {
    /// `[B, K, slot_size]`.
    pub slots: Tensor,
    /// `[B, patches, K]`: softmax over the slots, last iteration; rows sum to 1.
    pub masks: Tensor,
}

impl SlotAttentionEncoder {
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let ln = cfg.layer_norm_eps;
        let d = cfg.input_size;
        Ok(Self {
            layer_norm: layer_norm(d, ln, vb.pp("layer_norm"))?,
            mlp: Mlp::new(d, d, d, vb.pp("mlp"))?,
            slots_init: vb.get((cfg.num_slots, cfg.slot_size), "slots_init.weight")?,
            slot_attention: SlotAttention::new(cfg, vb.pp("slot_attention"))?,
            cfg: cfg.clone(),
        })
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// `features`: ViT patch tokens `[B, N, input_size]` (after the last block, no final norm).
    pub fn forward(&self, features: &Tensor) -> Result<Slots> {
        let (b, _n, d) = features.dims3()?;
        if d != self.cfg.input_size {
            bail!(
                "slot attention expects {}-dim features, got {d}",
                self.cfg.input_size
            );
        }
        let x = self.mlp.forward(&self.layer_norm.forward(features)?)?;
        let init = self
            .slots_init
            .unsqueeze(0)?
            .broadcast_as((b, self.cfg.num_slots, self.cfg.slot_size))?
            .contiguous()?;
        let (slots, masks) = self.slot_attention.forward(&x, &init)?;
        Ok(Slots { slots, masks })
    }
}

/// Patches won by each slot (argmax over the slots per patch, first maximum on ties):
/// `[B, N, K]` masks → `[B, K]` counts (u32) that sum to N.
pub fn patch_counts(masks: &Tensor) -> Result<Tensor> {
    let k = masks.dim(D::Minus1)?;
    let winners = masks.argmax(D::Minus1)?; // [B, N] u32
    let slots = Tensor::arange(0u32, k as u32, masks.device())?;
    winners
        .unsqueeze(D::Minus1)?
        .broadcast_eq(&slots.reshape((1, 1, k))?)?
        .to_dtype(candle_core::DType::U32)?
        .sum(1)
}
