//! The position term's data and read-outs: each image's cube and goal world positions from
//! the demo's state features, and the per-camera linear heads on their slots (trained beside
//! the encoder, never saved).

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use slotscope_core::encoders::supervision::slot_of;
use slotscope_core::segmentation::ObjectClass;
use std::collections::HashMap;

/// The objects whose slot the position term reads, in the order of the 6 coordinates.
pub const POSITION_ROLES: [ObjectClass; 2] = [ObjectClass::Cube, ObjectClass::Goal];

/// Per step of one demo: the cube's world position (state token 0) and the goal's
/// (`goal_3d` of the frames shard), from the demo's state-features shard at `state`.
pub fn object_positions(
    frames: &HashMap<String, Tensor>,
    state: &std::path::Path,
    steps: usize,
) -> Result<Vec<[f32; 6]>> {
    let tokens = candle_core::safetensors::load(state, &Device::Cpu)
        .with_context(|| {
            format!(
                "cannot read {} (make --positions with `slotscope features --demos DEMOS --encoder state`)",
                state.display()
            )
        })?
        .remove("tokens")
        .with_context(|| format!("{}: no tokens", state.display()))?;
    let goal = frames
        .get("goal_3d")
        .context("frames shard without goal_3d")?;
    if tokens.dim(0)? != steps || goal.dim(0)? != steps {
        bail!(
            "{}: {} steps, its frames shard {steps}; --positions must come from the same demos",
            state.display(),
            tokens.dim(0)?
        );
    }
    let cube = tokens
        .narrow(1, 0, 1)?
        .narrow(2, 0, 3)?
        .reshape((steps, 3))?;
    let rows = Tensor::cat(&[cube, goal.to_dtype(DType::F32)?], 1)?.to_vec2::<f32>()?;
    Ok(rows
        .into_iter()
        .map(|r| std::array::from_fn(|j| r[j]))
        .collect())
}

/// Linear read-outs of the cube's and the goal's slot to world positions, one per camera
/// (trained beside the encoder, never saved).
pub struct PositionHeads {
    heads: Vec<candle_nn::Linear>,
}

impl PositionHeads {
    pub fn new(dim: usize, vb: VarBuilder) -> Result<Self> {
        let heads = POSITION_ROLES
            .iter()
            .map(|r| candle_nn::linear(dim, 6, vb.pp(r.name())))
            .collect::<candle_core::Result<_>>()?;
        Ok(Self { heads })
    }

    /// `slots [B, 7, D]`, `base [B, 1]` → per role `[B, 3]`: the base camera's read-out on its
    /// images, the side camera's on the others.
    pub fn forward(&self, slots: &Tensor, base: &Tensor) -> Result<Vec<Tensor>> {
        use candle_core::Module;
        let side = (1.0 - base)?;
        POSITION_ROLES
            .iter()
            .zip(&self.heads)
            .map(|(r, h)| {
                let out = h.forward(&slots.narrow(1, slot_of(*r), 1)?.squeeze(1)?)?;
                let b = out.narrow(1, 0, 3)?.broadcast_mul(base)?;
                let s = out.narrow(1, 3, 3)?.broadcast_mul(&side)?;
                Ok((b + s)?)
            })
            .collect()
    }
}
