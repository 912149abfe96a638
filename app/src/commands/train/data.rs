//! The cached features `train` learns from, and its batches: a window of frames ending at
//! each sample's frame and the action chunk from it.

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use slotscope_core::policy::normalize::{Normalization, ZScore};
use slotscope_core::policy::{GoalMode, PolicyConfig, PolicyInputs};
use std::path::Path;

pub(super) struct Demo {
    pub(super) tokens: Tensor, // [T, V, D]
    pub(super) proprio: Vec<[f32; 7]>,
    pub(super) goal: Option<Tensor>, // [T, G]
    pub(super) actions: Vec<[f32; 8]>,
}

fn goal_key(mode: GoalMode) -> Option<&'static str> {
    match mode {
        GoalMode::None => None,
        GoalMode::TwoDApprox => Some("goal_2d_approx"),
        GoalMode::TwoDExact => Some("goal_2d_exact"),
        GoalMode::ThreeDOracle => Some("goal_3d"),
    }
}

fn rows<const N: usize>(t: &Tensor) -> Result<Vec<[f32; N]>> {
    Ok(t.to_vec2::<f32>()?
        .into_iter()
        .map(|r| std::array::from_fn(|i| r[i]))
        .collect())
}

pub(super) fn load_features(dir: &Path, goal: GoalMode) -> Result<Vec<Demo>> {
    let mut paths: Vec<_> = std::fs::read_dir(dir)
        .with_context(|| {
            format!(
                "cannot read --features {} (make it with `slotscope features`)",
                dir.display()
            )
        })?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
        .collect();
    paths.sort();
    if paths.is_empty() {
        bail!(
            "no demo_*.safetensors in {} (make them with `slotscope features`)",
            dir.display()
        );
    }
    paths
        .iter()
        .map(|p| {
            let t = candle_core::safetensors::load(p, &Device::Cpu).with_context(|| {
                format!(
                    "cannot read the feature shard {} (delete it and run `slotscope features` again to redo it)",
                    p.display()
                )
            })?;
            let get = |k: &str| {
                t.get(k)
                    .cloned()
                    .with_context(|| format!("{}: no tensor {k}", p.display()))
            };
            Ok(Demo {
                tokens: get("tokens")?,
                proprio: rows(&get("proprio")?)?,
                goal: goal_key(goal).map(get).transpose()?,
                actions: rows(&get("actions")?)?,
            })
        })
        .collect()
}

/// A features folder's `features.json` (its encoder, env, weights and demo seeds).
pub(super) fn read_manifest(dir: &Path) -> Result<serde_json::Value> {
    let path = dir.join("features.json");
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "cannot read {} (written by `slotscope features`; re-run it on the demos)",
            path.display()
        )
    })?;
    serde_json::from_str(&text).with_context(|| format!("bad {}", path.display()))
}

/// Per token and component statistics of every frame's visual tokens (the `state`
/// tokenizer's metres and quaternions; the reference learner Z-scores them the same way).
pub(super) fn fit_visual(demos: &[Demo]) -> Result<ZScore> {
    let rows: Vec<Vec<f32>> = demos
        .iter()
        .map(|d| Ok(d.tokens.flatten_from(1)?.to_vec2::<f32>()?))
        .collect::<Result<Vec<_>>>()?
        .into_iter()
        .flatten()
        .collect();
    let refs: Vec<&[f32]> = rows.iter().map(|r| r.as_slice()).collect();
    Ok(ZScore::fit(&refs))
}

/// LeRobot's GPT initialisation (N(0, 0.02) weights, zero biases, unit LayerNorms,
/// `attn.c_proj.weight` at 0.02/√(2·n_layer)), the action token N(0, 1), from a seeded RNG.
/// The layers outside the GPT (token projectors, proprio and goal MLPs, action head) get
/// LeRobot's N(0, 0.02) too with `Init::All`, or PyTorch's `nn.Linear` default with
/// `Init::GptOnly` (U(±1/√fan_in) for weights and biases: what VQ-BeT and the reference
/// learner leave them at, since `GPT._init_weights` only reaches the GPT's own modules).
pub(super) fn batch(
    demos: &[Demo],
    chunk: &[(usize, usize)],
    cfg: &PolicyConfig,
    norm: &Normalization,
    dev: &Device,
) -> Result<(PolicyInputs, Tensor)> {
    let (mut visual, mut proprio, mut goal, mut target) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for &(i, t) in chunk {
        let dm = &demos[i];
        let frames: Vec<u32> = (0..cfg.frames)
            .map(|k| (t + k).saturating_sub(cfg.frames - 1) as u32)
            .collect();
        let idx = Tensor::new(frames.as_slice(), dev)?;
        visual.push(dm.tokens.index_select(&idx, 0)?);
        let p: Vec<f32> = frames
            .iter()
            .flat_map(|&f| norm.proprio.normalize(&dm.proprio[f as usize]))
            .collect();
        proprio.push(Tensor::from_vec(p, (cfg.frames, cfg.proprio_dim), dev)?);
        if let Some(g) = &dm.goal {
            goal.push(g.index_select(&idx, 0)?);
        }
        let last = dm.actions.len() - 1;
        let mut y = Vec::with_capacity(cfg.chunk * 8);
        for h in 0..cfg.chunk {
            let a = dm.actions[(t + h).min(last)];
            y.extend(norm.action_joints.normalize(&a[..7]));
            y.push(if a[7] > 0.0 { 1.0 } else { 0.0 }); // gripper open = 1
        }
        target.push(Tensor::from_vec(y, (cfg.chunk, 8), dev)?);
    }
    let inputs = PolicyInputs {
        visual: Tensor::stack(&visual, 0)?,
        proprio: Tensor::stack(&proprio, 0)?,
        goal: if goal.is_empty() {
            None
        } else {
            Some(Tensor::stack(&goal, 0)?)
        },
    };
    Ok((inputs, Tensor::stack(&target, 0)?))
}
