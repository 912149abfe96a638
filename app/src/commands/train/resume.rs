//! A run folder's resumable state: `trainer.json` beside each checkpoint's weights, the
//! mid-epoch `snapshot_<steps>/` folders, and loading them back into a run.

use super::TrainArgs;
use crate::session::{save_checkpoint, SNAPSHOT_PREFIX};
use anyhow::{bail, Context, Result};
use candle_core::Device;
use candle_nn::VarMap;
use slotscope_core::nn::optim::AdamW;
use slotscope_core::policy::normalize::Normalization;
use slotscope_core::policy::PolicyConfig;
use std::path::{Path, PathBuf};

/// What a checkpoint needs besides the weights to continue training (`trainer.json`).
#[derive(serde::Serialize, serde::Deserialize)]
pub(super) struct TrainerState {
    /// Epochs completed.
    pub(super) epoch: u32,
    pub(super) optimizer_steps: usize,
    pub(super) batch_size: usize,
    pub(super) seed: u64,
    /// AdamW's `--lr` and `--weight-decay` (absent from runs made before they were kept).
    #[serde(default)]
    pub(super) lr: Option<f64>,
    #[serde(default)]
    pub(super) weight_decay: Option<f64>,
    /// Batches of the next epoch done (a snapshot's; 0 at a checkpoint) and their summed
    /// loss over `loss_count` samples, so the epoch's mean loss is the uninterrupted one. The
    /// sum is kept as its f64 bits: serde_json's decimal parse may round it by an ulp.
    #[serde(default)]
    pub(super) step: usize,
    #[serde(default)]
    pub(super) loss_sum_bits: u64,
    #[serde(default)]
    pub(super) loss_count: usize,
}

impl TrainerState {
    /// After `epoch` epochs and `step` batches of the next, whose loss sums to `sum` over
    /// `count` samples.
    pub(super) fn at(
        epoch: u32,
        opt: &AdamW,
        args: &TrainArgs,
        (step, sum, count): (usize, f64, usize),
    ) -> Self {
        TrainerState {
            epoch,
            optimizer_steps: opt.steps(),
            batch_size: args.batch_size,
            seed: args.seed,
            lr: Some(args.lr),
            weight_decay: Some(args.weight_decay),
            step,
            loss_sum_bits: sum.to_bits(),
            loss_count: count,
        }
    }
}

/// Writes `snapshot_<optimizer steps>/` (complete before it appears under its name), then
/// removes the older ones: at any kill at least one complete snapshot is left.
pub(super) fn save_snapshot(
    out: &Path,
    varmap: &VarMap,
    cfg: &PolicyConfig,
    norm: &Normalization,
    opt: &AdamW,
    state: &TrainerState,
) -> Result<()> {
    let dir = out.join(format!("{SNAPSHOT_PREFIX}{:09}", state.optimizer_steps));
    crate::files::write_dir_atomic(&dir, |tmp| {
        save_checkpoint(tmp, varmap, cfg, norm)?;
        save_trainer_state(tmp, opt, state)
    })?;
    crate::fault::point("train:snapshot-saved");
    remove_snapshots(out, state.optimizer_steps)
}

/// The `snapshot_<steps>` folders of a run (complete ones: with trainer.json), by steps.
fn snapshots(run: &Path) -> Result<Vec<(usize, PathBuf)>> {
    let mut found: Vec<(usize, PathBuf)> = std::fs::read_dir(run)?
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let steps = name.strip_prefix(SNAPSHOT_PREFIX)?.parse().ok()?;
            e.path()
                .join("trainer.json")
                .is_file()
                .then(|| (steps, e.path()))
        })
        .collect();
    found.sort();
    Ok(found)
}

/// Removes the snapshots of fewer optimizer steps than `keep` (all: `usize::MAX`).
pub(super) fn remove_snapshots(run: &Path, keep: usize) -> Result<()> {
    for (steps, dir) in snapshots(run)? {
        if steps < keep {
            std::fs::remove_dir_all(&dir)
                .with_context(|| format!("cannot remove {}", dir.display()))?;
        }
    }
    Ok(())
}

pub(super) fn save_trainer_state(dir: &Path, opt: &AdamW, state: &TrainerState) -> Result<()> {
    let (moments, _) = opt.state();
    crate::data::save_atomic(&moments, &dir.join("optimizer.safetensors"))?;
    crate::files::write_bytes(
        &dir.join("trainer.json"),
        serde_json::to_string_pretty(state)?,
    )?;
    Ok(())
}

/// The newest `ckpt_<epoch>` of a run folder with its trainer state, or its newest snapshot
/// where that is further on (its epoch: the epochs it completed).
pub(super) fn latest_checkpoint(run: &Path) -> Result<Option<(u32, PathBuf)>> {
    let mut best = None;
    for e in std::fs::read_dir(run)?.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(epoch) = name
            .strip_prefix("ckpt_")
            .and_then(|n| n.parse::<u32>().ok())
        else {
            continue;
        };
        if e.path().join("trainer.json").is_file() && best.as_ref().is_none_or(|(b, _)| epoch > *b)
        {
            best = Some((epoch, e.path()));
        }
    }
    if let Some((_, snapshot)) = snapshots(run)?.pop() {
        let file = snapshot.join("trainer.json");
        let state: TrainerState = serde_json::from_str(&std::fs::read_to_string(&file)?)
            .with_context(|| format!("{} is not a trainer state", file.display()))?;
        // A snapshot of epoch E (done) with batches of E + 1 is ahead of ckpt_E.
        if best.as_ref().is_none_or(|(b, _)| state.epoch >= *b) {
            best = Some((state.epoch, snapshot));
        }
    }
    Ok(best)
}

/// Loads a checkpoint's weights and optimizer state into this run (same config and
/// normalisation required).
pub(super) fn resume(
    dir: &Path,
    varmap: &VarMap,
    opt: &mut AdamW,
    cfg: &PolicyConfig,
    norm: &Normalization,
) -> Result<TrainerState> {
    let saved_cfg: PolicyConfig =
        serde_json::from_str(&std::fs::read_to_string(dir.join("config.json"))?)?;
    let saved_norm: Normalization =
        serde_json::from_str(&std::fs::read_to_string(dir.join("normalization.json"))?)?;
    if &saved_cfg != cfg || &saved_norm != norm {
        bail!("it was trained with another --config, --goal or features folder");
    }
    let state: TrainerState =
        serde_json::from_str(&std::fs::read_to_string(dir.join("trainer.json"))?)?;
    let weights = candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu)?;
    for (name, var) in varmap.data().lock().unwrap().iter() {
        let w = weights
            .get(name)
            .with_context(|| format!("model.safetensors has no {name}"))?;
        var.set(&w.to_device(var.device())?)?;
    }
    let moments = candle_core::safetensors::load(dir.join("optimizer.safetensors"), &Device::Cpu)?;
    opt.load_state(&moments, state.optimizer_steps)?;
    Ok(state)
}

pub(super) fn read_loss_curve(path: &Path) -> Result<Vec<(u32, f64)>> {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    Ok(text
        .lines()
        .skip(1)
        .filter_map(|l| {
            let (e, v) = l.split_once(',')?;
            Some((e.parse().ok()?, v.parse().ok()?))
        })
        .collect())
}
