//! The paper's policy: per frame, the visual tokens of both cameras, a proprioception token,
//! a goal token and a learnable action token, projected to `token_dim`; a window of frames
//! through the causal GPT; the current frame's action token → a 3-layer ReLU MLP → an
//! `H × 8` action chunk (7 Z-scored joint targets, then a gripper logit).

use super::config::{GoalMode, PolicyConfig};
use super::gpt::Gpt;
use crate::encoders::Precision;
use crate::nn::linear::{linear, Linear};
use candle_core::{bail, Module, Result, Tensor};
use candle_nn::VarBuilder;

/// `Linear → ReLU → … → Linear`, keyed `{0, 2, 4, …}` as in `nn.Sequential`.
struct Mlp {
    layers: Vec<Linear>,
}

impl Mlp {
    fn new(dims: &[usize], vb: VarBuilder) -> Result<Self> {
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, w)| linear(w[0], w[1], vb.pp((2 * i).to_string())))
            .collect::<Result<_>>()?;
        Ok(Self { layers })
    }

    fn with_precision(self, p: Precision) -> Result<Self> {
        let layers = self
            .layers
            .into_iter()
            .map(|l| l.with_precision(p))
            .collect::<Result<_>>()?;
        Ok(Self { layers })
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        for (i, l) in self.layers.iter().enumerate() {
            h = l.forward(&h)?;
            if i + 1 < self.layers.len() {
                h = h.relu()?;
            }
        }
        Ok(h)
    }
}

/// One batch of observation windows.
pub struct PolicyInputs {
    /// `[B, T, visual_tokens, visual_dim]`.
    pub visual: Tensor,
    /// `[B, T, proprio_dim]` (normalised joint positions).
    pub proprio: Tensor,
    /// `[B, T, goal_dim]`; `None` for `GoalMode::None`.
    pub goal: Option<Tensor>,
}

pub struct Policy {
    visual_proj: Linear,
    proprio_mlp: Mlp,
    goal_mlp: Option<Mlp>,
    action_token: Tensor,
    gpt: Gpt,
    action_head: Mlp,
    cfg: PolicyConfig,
    device: candle_core::Device,
}

impl Policy {
    pub fn new(cfg: &PolicyConfig, vb: VarBuilder) -> Result<Self> {
        if let Err(e) = cfg.validate() {
            bail!("{e}");
        }
        let (h, d) = (cfg.mlp_hidden, cfg.token_dim);
        let goal_mlp = match cfg.goal {
            GoalMode::None => None,
            g => Some(Mlp::new(&[g.input_dim(), h, h, d], vb.pp("goal_mlp"))?),
        };
        Ok(Self {
            visual_proj: linear(cfg.visual_dim, d, vb.pp("visual_proj"))?,
            proprio_mlp: Mlp::new(&[cfg.proprio_dim, h, d], vb.pp("proprio_mlp"))?,
            goal_mlp,
            action_token: vb.get((1, 1, d), "action_token")?,
            gpt: Gpt::new(cfg, vb.pp("gpt"))?,
            action_head: Mlp::new(
                &[cfg.gpt_output_dim, h, h, cfg.chunk * cfg.action_dim],
                vb.pp("action_head"),
            )?,
            cfg: cfg.clone(),
            device: vb.device().clone(),
        })
    }

    /// Every dense layer at `precision`, for inference (training keeps fp32 `Var`s): `Bf16`
    /// runs them on the CPU's AMX units through MKL, ~2× faster at a policy step, the chunk
    /// within bf16 rounding of fp32 (`tests/policy.rs`).
    pub fn with_precision(self, precision: Precision) -> Result<Policy> {
        Ok(Policy {
            visual_proj: self.visual_proj.with_precision(precision)?,
            proprio_mlp: self.proprio_mlp.with_precision(precision)?,
            goal_mlp: self
                .goal_mlp
                .map(|m| m.with_precision(precision))
                .transpose()?,
            gpt: self.gpt.with_precision(precision)?,
            action_head: self.action_head.with_precision(precision)?,
            ..self
        })
    }

    pub fn config(&self) -> &PolicyConfig {
        &self.cfg
    }

    pub fn device(&self) -> &candle_core::Device {
        &self.device
    }

    /// The token sequence `[B, T·tokens_per_frame, token_dim]`, frame-major:
    /// [visual…, proprio, goal, action] per frame, the action token last.
    pub fn tokens(&self, x: &PolicyInputs) -> Result<Tensor> {
        let (b, t, v, dv) = x.visual.dims4()?;
        let c = &self.cfg;
        if t != c.frames || v != c.visual_tokens || dv != c.visual_dim {
            bail!(
                "visual input {:?}, expected [B, {}, {}, {}]",
                x.visual.dims(),
                c.frames,
                c.visual_tokens,
                c.visual_dim
            );
        }
        let mut parts = vec![self.visual_proj.forward(&x.visual)?];
        parts.push(self.proprio_mlp.forward(&x.proprio)?.unsqueeze(2)?);
        match (&self.goal_mlp, &x.goal) {
            (Some(mlp), Some(g)) => parts.push(mlp.forward(g)?.unsqueeze(2)?),
            (None, None) => {}
            (Some(_), None) => bail!("goal mode {:?} needs a goal input", c.goal),
            (None, Some(_)) => bail!("goal mode none takes no goal input"),
        }
        parts.push(
            self.action_token
                .unsqueeze(0)?
                .broadcast_as((b, t, 1, c.token_dim))?,
        );
        let per_frame = Tensor::cat(&parts, 2)?; // [B, T, tokens_per_frame, D]
        per_frame.reshape((b, t * c.tokens_per_frame(), c.token_dim))
    }

    /// The raw chunk `[B, H, action_dim]`: normalised joint targets, then the gripper logit.
    pub fn forward(&self, x: &PolicyInputs, train: bool) -> Result<Tensor> {
        let h = if train {
            let per_frame = self.action_token_outputs(x, true)?;
            per_frame.narrow(1, self.cfg.frames - 1, 1)?.squeeze(1)? // the current frame's
        } else {
            // The current frame's action token is the sequence's last token.
            self.gpt.forward_last(&self.tokens(x)?)?.squeeze(1)?
        };
        let b = h.dim(0)?;
        self.action_head
            .forward(&h)?
            .reshape((b, self.cfg.chunk, self.cfg.action_dim))
    }

    /// The current frame's action token's attention over the window, `[B, n_layer, n_head,
    /// T·tokens_per_frame]` (see [`crate::policy::attention`] for its shares per token kind).
    pub fn attention(&self, x: &PolicyInputs) -> Result<Tensor> {
        self.gpt.last_token_attention(&self.tokens(x)?)
    }

    /// The GPT's output at every frame's action token, `[B, T, gpt_output_dim]`.
    pub fn action_token_outputs(&self, x: &PolicyInputs, train: bool) -> Result<Tensor> {
        let out = self.gpt.forward(&self.tokens(x)?, train)?;
        let n = self.cfg.tokens_per_frame();
        let idx: Vec<u32> = (0..self.cfg.frames)
            .map(|f| (f * n + n - 1) as u32)
            .collect();
        out.index_select(&Tensor::new(idx.as_slice(), out.device())?, 1)
    }
}
