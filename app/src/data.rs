//! The files long jobs write and read back: safetensors shards saved atomically, the
//! shard lists of a `frames`/`features` folder, and the per-step columns every shard carries.

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use slotscope_core::policy::goal::{ApproxCalibration, GoalInputs};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Writes to a temporary name first ([`crate::files::write_atomic`]): a shard that exists is
/// complete, and a failed save keeps what was there. Serialised here, not by
/// `candle_core::safetensors::save`: that one renames its own temporary file over the path,
/// which replaces a device (`--out /dev/null`) and leaves mode 0600.
pub fn save_atomic(tensors: &HashMap<String, Tensor>, path: &Path) -> Result<()> {
    let mut sorted: Vec<(&String, &Tensor)> = tensors.iter().collect();
    sorted.sort_by(|a, b| a.0.cmp(b.0));
    let bytes = safetensors::serialize(sorted, None)
        .with_context(|| format!("cannot serialise the tensors for {}", path.display()))?;
    crate::files::write_bytes(path, bytes)
}

/// The shards of a `frames` folder, in seed order.
pub fn shards(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut v: Vec<_> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot read the frames folder {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("demo_") && n.ends_with(".safetensors"))
        })
        .collect();
    v.sort();
    if v.is_empty() {
        bail!(
            "no frame shards in {} (make them with `slotscope frames --demos DEMOS --out {}`)",
            dir.display(),
            dir.display()
        );
    }
    Ok(v)
}

/// The per-step columns every shard carries besides the visual ones: `proprio [T, 7]`,
/// `goal_2d_exact [T, 4]`, `goal_2d_approx [T, 4]`, `goal_3d [T, 3]`, `actions [T, 8]`.
#[derive(Default)]
pub struct StepColumns {
    cols: HashMap<&'static str, Vec<Tensor>>,
}

impl StepColumns {
    pub const NAMES: [&'static str; 5] = [
        "proprio",
        "goal_2d_exact",
        "goal_2d_approx",
        "goal_3d",
        "actions",
    ];

    /// The observation the action `a` was taken from.
    pub fn push(
        &mut self,
        obs: &slotscope_core::Observation,
        a: &[f32; 8],
        calibration: &ApproxCalibration,
    ) -> Result<()> {
        let goal = GoalInputs::of(obs, calibration).map_err(anyhow::Error::msg)?;
        let row = |v: &[f32]| Tensor::from_slice(v, (1, v.len()), &Device::Cpu);
        for (k, v) in [
            ("proprio", &obs.qpos[..]),
            ("goal_2d_exact", &goal.exact_2d[..]),
            ("goal_2d_approx", &goal.approx_2d[..]),
            ("goal_3d", &goal.world[..]),
            ("actions", &a[..]),
        ] {
            self.cols.entry(k).or_default().push(row(v)?);
        }
        Ok(())
    }

    pub fn into_tensors(self) -> Result<HashMap<String, Tensor>> {
        self.cols
            .into_iter()
            .map(|(k, v)| Ok((k.to_owned(), Tensor::cat(&v, 0)?)))
            .collect()
    }
}

/// What [`replay_demos`] did: shards written, shards kept from an earlier run, and the demos
/// whose replay did not end in success (ManiSkill's replay is not always exact).
#[derive(Default)]
pub struct Replayed {
    pub written: usize,
    pub skipped: usize,
    pub replay_failures: Vec<u64>,
}

/// Replays each demo's actions from its seed and writes one shard per demo into `out`
/// (`demo_<seed>.safetensors`; one that exists is kept): the [`StepColumns`] plus what
/// `step(state, observation, segmentation)` gathers before each action and `finish(state,
/// steps)` turns into tensors. `features` (encoded tokens) and `frames` (renders) share it.
#[allow(clippy::too_many_arguments)]
pub fn replay_demos<S>(
    sim: &mut crate::sim::Sim,
    demos: &[(u64, Vec<[f32; 8]>)],
    out: &Path,
    calibration: &ApproxCalibration,
    bar: &indicatif::ProgressBar,
    mut begin: impl FnMut() -> S,
    mut step: impl FnMut(
        &mut S,
        &slotscope_core::Observation,
        &slotscope_core::SegmentationMap,
    ) -> Result<()>,
    mut finish: impl FnMut(S, usize) -> Result<HashMap<String, Tensor>>,
) -> Result<Replayed> {
    let mut r = Replayed::default();
    for (seed, actions) in demos {
        let shard = out.join(format!("demo_{seed:05}.safetensors"));
        if shard.is_file() {
            r.skipped += 1;
            bar.inc(actions.len() as u64);
            continue;
        }
        bar.set_message(format!("seed {seed}"));
        let mut obs = sim.reset(*seed)?;
        let mut cols = StepColumns::default();
        let mut state = begin();
        for a in actions {
            step(&mut state, &obs, sim.segmentation())?;
            cols.push(&obs, a, calibration)?;
            obs = sim.step(a)?;
            bar.inc(1);
        }
        if !obs.success {
            r.replay_failures.push(*seed);
        }
        let mut tensors = cols.into_tensors()?;
        tensors.extend(finish(state, actions.len())?);
        save_atomic(&tensors, &shard)?;
        r.written += 1;
    }
    Ok(r)
}
