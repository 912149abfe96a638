//! A trained policy's session: checkpoint → encoder → agent, with the calibration and the
//! taxonomy thresholds it runs with. Written once; `record`, `eval`, the GUI, the tests and
//! the benchmarks open policies through here.

use crate::sim::EnvId;
use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};
use slotscope_core::encoders::{Encoder, EncoderKind};
use slotscope_core::policy::goal::ApproxCalibration;
use slotscope_core::policy::normalize::Normalization;
use slotscope_core::policy::rollout::Controller;
use slotscope_core::policy::{GoalMode, Policy, PolicyConfig};
use slotscope_core::taxonomy::Thresholds;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// What `train` records about a run (`run.json` in the run folder): where its tokens came
/// from, so a checkpoint is rolled out with the encoder it was trained on.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunInfo {
    pub env: String,
    pub encoder: String,
    pub encoder_weights: PathBuf,
    pub features: PathBuf,
    pub goal: GoalMode,
}

/// A checkpoint folder and what its run folder says about it.
pub struct CheckpointInfo {
    pub dir: PathBuf,
    pub config: PolicyConfig,
    pub run: RunInfo,
    /// The demo seeds the run trained on (`seeds.json`).
    pub training_seeds: Vec<u64>,
}

impl CheckpointInfo {
    pub fn open(dir: &Path) -> Result<CheckpointInfo> {
        if !dir.join("model.safetensors").is_file() {
            bail!(
                "{}: not a checkpoint folder (no model.safetensors); give a `train --out` run's ckpt_<epoch>",
                dir.display()
            );
        }
        let run_dir = dir.parent().unwrap_or(Path::new("."));
        let read = |f: &str| {
            std::fs::read_to_string(run_dir.join(f)).with_context(|| {
                format!(
                    "{}: no {f} in the run folder (`slotscope train` writes it beside the checkpoints)",
                    run_dir.display()
                )
            })
        };
        let config: PolicyConfig = serde_json::from_str(
            &std::fs::read_to_string(dir.join("config.json"))
                .with_context(|| format!("{}: no config.json", dir.display()))?,
        )
        .with_context(|| format!("bad {}", dir.join("config.json").display()))?;
        config
            .validate()
            .map_err(|e| anyhow::anyhow!("{}: {e}", dir.join("config.json").display()))?;
        let mut run: RunInfo = serde_json::from_str(&read("run.json")?)
            .with_context(|| format!("bad {}", run_dir.join("run.json").display()))?;
        // A relative path (the bundled model's) is relative to the run folder.
        if run.encoder_weights.is_relative() {
            run.encoder_weights = run_dir.join(&run.encoder_weights);
        }
        let training_seeds: Vec<u64> = serde_json::from_str(&read("seeds.json")?)
            .with_context(|| format!("bad {}", run_dir.join("seeds.json").display()))?;
        Ok(CheckpointInfo {
            dir: dir.to_owned(),
            config,
            run,
            training_seeds,
        })
    }

    pub fn encoder_kind(&self) -> Result<EncoderKind> {
        EncoderKind::parse(&self.run.encoder)
            .with_context(|| format!("run.json names an unknown encoder {:?}", self.run.encoder))
    }
}

/// A trained policy with everything it needs per step.
pub struct Agent {
    pub(crate) controller: Controller,
    pub(crate) goal: GoalMode,
    pub(crate) calibration: ApproxCalibration,
    pub name: String,
}

impl Agent {
    /// Loads `ckpt` for closed-loop control with `encoder` (which must make the tokens it
    /// was trained on); the policy's dense layers run at the encoder's precision.
    pub fn load(
        ckpt: &CheckpointInfo,
        encoder: &Encoder,
        replan_every: usize,
        calibration: ApproxCalibration,
    ) -> Result<Agent> {
        let (policy, cfg, norm) = load_checkpoint(&ckpt.dir, encoder.device())?;
        let policy = policy.with_precision(encoder.precision())?;
        check_encoder(&cfg, encoder.kind(), &ckpt.dir)?;
        let controller = Controller::new(policy, norm, replan_every).map_err(|e| {
            anyhow::anyhow!(
                "--replan-every: {}",
                slotscope_core::encoders::plain_error(e)
            )
        })?;
        Ok(Agent {
            controller,
            goal: cfg.goal,
            calibration,
            name: ckpt.dir.display().to_string(),
        })
    }

    pub fn goal(&self) -> GoalMode {
        self.goal
    }

    pub fn config(&self) -> &PolicyConfig {
        self.controller.policy().config()
    }
}

fn check_encoder(cfg: &PolicyConfig, kind: EncoderKind, dir: &Path) -> Result<()> {
    let want = (kind.tokens_per_frame(), kind.token_dim());
    if (cfg.visual_tokens, cfg.visual_dim) != want {
        bail!(
            "{} takes {} visual tokens of width {} per frame, but --encoder {kind} gives {} × {}: use the encoder the run was trained on",
            dir.display(),
            cfg.visual_tokens,
            cfg.visual_dim,
            want.0,
            want.1
        );
    }
    Ok(())
}

/// The encoder for a policy: `--encoder`/`--weights` when given (checked against the run),
/// else the ones `run.json` names.
pub fn policy_encoder(
    ckpt: &CheckpointInfo,
    encoder: Option<EncoderKind>,
    weights: Option<&Path>,
) -> Result<(EncoderKind, PathBuf)> {
    let trained = ckpt.encoder_kind()?;
    if let Some(k) = encoder.filter(|k| *k != trained) {
        bail!(
            "{} was trained on {trained} tokens, not {k}: drop --encoder or pass --encoder {trained}",
            ckpt.dir.display()
        );
    }
    let weights = match weights {
        _ if trained == EncoderKind::State => PathBuf::new(), // no weights: the simulator's poses
        Some(w) => w.to_owned(),
        None if ckpt.run.encoder_weights.is_file() => ckpt.run.encoder_weights.clone(),
        None => bail!(
            "the run's encoder weights {} are gone: pass --weights with the {trained} checkpoint the features were made with",
            ckpt.run.encoder_weights.display()
        ),
    };
    Ok((trained, weights))
}

/// Refuses a `--goal`/`--env` that contradicts what the checkpoint was trained with, and a
/// `--replan-every` longer than its chunk.
pub fn check_run_matches(
    ckpt: &CheckpointInfo,
    goal: Option<GoalMode>,
    env: EnvId,
    replan_every: usize,
) -> Result<()> {
    let chunk = ckpt.config.chunk;
    if replan_every == 0 || replan_every > chunk {
        bail!(
            "--replan-every {replan_every}: must be 1 to {chunk} (the chunk length of {})",
            ckpt.dir.display()
        );
    }
    if let Some(g) = goal.filter(|g| *g != ckpt.run.goal) {
        bail!(
            "{} was trained with goal mode {}, not {g}: drop --goal",
            ckpt.dir.display(),
            ckpt.run.goal
        );
    }
    if env.as_str() != ckpt.run.env {
        bail!(
            "{} was trained on {}: pass --env {}",
            ckpt.dir.display(),
            ckpt.run.env,
            ckpt.run.env
        );
    }
    Ok(())
}

/// A run folder's mid-epoch saves (`train --snapshot-minutes`), `snapshot_<optimizer steps>`
/// beside its `ckpt_<epoch>` folders: `train --resume` continues from the newest; the sweep
/// never reads them.
pub const SNAPSHOT_PREFIX: &str = "snapshot_";

/// A run's checkpoint after `epoch` epochs.
pub fn checkpoint_dir(run: &Path, epoch: u32) -> PathBuf {
    run.join(format!("ckpt_{epoch:04}"))
}

/// Whether the run reached `epochs` and saved its checkpoint there, trainer state included
/// (written last): nothing left to train.
pub fn run_finished(run: &Path, epochs: u32) -> bool {
    checkpoint_dir(run, epochs).join("trainer.json").is_file()
}

/// Whether a run folder holds any checkpoint or snapshot: a new `train` there must be a
/// `--resume` (which then refuses saves without a trainer state).
pub fn run_started(run: &Path) -> bool {
    std::fs::read_dir(run).is_ok_and(|r| {
        r.flatten().any(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            name.starts_with("ckpt_") || name.starts_with(SNAPSHOT_PREFIX)
        })
    })
}

pub fn save_checkpoint(
    dir: &Path,
    varmap: &VarMap,
    cfg: &PolicyConfig,
    norm: &Normalization,
) -> Result<()> {
    std::fs::create_dir_all(dir)?;
    let weights: HashMap<String, Tensor> = varmap
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    crate::data::save_atomic(&weights, &dir.join("model.safetensors"))?;
    crate::files::write_bytes(&dir.join("config.json"), serde_json::to_string_pretty(cfg)?)?;
    crate::files::write_bytes(
        &dir.join("normalization.json"),
        serde_json::to_string_pretty(norm)?,
    )?;
    Ok(())
}

/// Loads a checkpoint written by `train`.
pub fn load_checkpoint(
    dir: &Path,
    device: &Device,
) -> Result<(Policy, PolicyConfig, Normalization)> {
    let read = |f: &str| {
        std::fs::read_to_string(dir.join(f))
            .with_context(|| format!("{}: no {f} (not a slotscope checkpoint)", dir.display()))
    };
    let cfg: PolicyConfig = serde_json::from_str(&read("config.json")?)?;
    let norm: Normalization = serde_json::from_str(&read("normalization.json")?)?;
    let weights = dir.join("model.safetensors");
    let tensors = candle_core::safetensors::load(&weights, device)
        .with_context(|| format!("cannot read {}", weights.display()))?;
    slotscope_core::nn::check_finite(&tensors, &weights.display().to_string())?;
    let vb = VarBuilder::from_tensors(tensors, DType::F32, device);
    Ok((Policy::new(&cfg, vb)?, cfg, norm))
}

/// One of the checkout's small config files (`assets/config/NAME.toml`), read strictly.
fn config<T: serde::de::DeserializeOwned>(name: &str) -> Result<T> {
    let path = crate::assets::path(&format!("assets/config/{name}.toml"));
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read the {name} config {}", path.display()))?;
    toml::from_str(&text).with_context(|| format!("bad {name} config {}", path.display()))
}

/// `assets/config/attention.toml`'s `cube_share_min` (see the file for its reason).
pub fn attention_alarm() -> Result<f32> {
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Alarm {
        cube_share_min: f32,
    }
    Ok(config::<Alarm>("attention")?.cube_share_min)
}

/// `assets/config/counterfactual.toml`'s `divergence_rad` (see the file for its reason).
pub fn divergence_limit() -> Result<f64> {
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Limit {
        divergence_rad: f64,
    }
    Ok(config::<Limit>("counterfactual")?.divergence_rad)
}

pub fn default_calibration() -> PathBuf {
    crate::assets::path("assets/config/calibration_approx.toml")
}

pub fn load_calibration(path: &Path) -> Result<ApproxCalibration> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read the calibration {}", path.display()))?;
    toml::from_str(&text).with_context(|| format!("bad calibration file {}", path.display()))
}

/// `assets/config/taxonomy.toml` of the checkout this binary runs from (see `checkout`).
pub fn default_thresholds() -> PathBuf {
    crate::assets::path("assets/config/taxonomy.toml")
}

pub fn load_thresholds(path: &Path) -> Result<Thresholds> {
    let text = std::fs::read_to_string(path).with_context(|| {
        format!(
            "cannot read the taxonomy config {} (see assets/config/taxonomy.toml)",
            path.display()
        )
    })?;
    toml::from_str(&text).with_context(|| format!("bad taxonomy config {}", path.display()))
}

/// The taxonomy thresholds of `custom` (`--taxonomy-config`), else the checkout's.
pub fn thresholds(custom: Option<&Path>) -> Result<Thresholds> {
    load_thresholds(custom.unwrap_or(&default_thresholds()))
}

/// The approximate calibration of `custom` (`--calibration`), else the checkout's.
pub fn calibration(custom: Option<&Path>) -> Result<ApproxCalibration> {
    load_calibration(custom.unwrap_or(&default_calibration()))
}

/// Opens the checkpoint `dir` for closed-loop control: refuses a goal mode, env or re-plan
/// interval it was not trained for, and picks its encoder (`encoder`/`weights` when given,
/// checked against the run; else the run's own).
pub fn open_policy(
    dir: &Path,
    goal: Option<GoalMode>,
    env: EnvId,
    replan_every: usize,
    encoder: Option<EncoderKind>,
    weights: Option<&Path>,
) -> Result<(CheckpointInfo, (EncoderKind, PathBuf))> {
    let ckpt = CheckpointInfo::open(dir)?;
    check_run_matches(&ckpt, goal, env, replan_every)?;
    let choice = policy_encoder(&ckpt, encoder, weights)?;
    Ok((ckpt, choice))
}

/// `record`'s policy when none is given: the bundled one where it was trained (PickCube-v1,
/// checked first), else the motion planner.
pub fn default_policy(env: EnvId) -> Result<crate::args::PolicySource> {
    Ok(match env {
        EnvId::PickCube => {
            crate::assets::verify()?;
            crate::args::PolicySource::Checkpoint(crate::assets::policy_checkpoint())
        }
        EnvId::StackCube => crate::args::PolicySource::Expert,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::assets::{encoder_weights, policy_checkpoint, verify};
    use slotscope_core::encoders::{Encoder, EncoderKind};

    #[test]
    fn bundled_files_pass_their_checksums_and_load() {
        let files = verify().unwrap();
        assert!(files.len() >= 5, "{files:?}");
        let bytes: u64 = files.iter().map(|(p, _)| p.metadata().unwrap().len()).sum();
        assert!(
            bytes <= 25 << 20,
            "the bundled models take {bytes} bytes, over 25 MiB"
        );
        let enc = Encoder::load(
            EncoderKind::SpotSmall,
            &encoder_weights(),
            &candle_core::Device::Cpu,
        )
        .unwrap();
        assert_eq!(enc.kind(), EncoderKind::SpotSmall);
        let ckpt = CheckpointInfo::open(&policy_checkpoint()).unwrap();
        assert_eq!(ckpt.encoder_kind().unwrap(), EncoderKind::SpotSmall);
        assert_eq!(ckpt.run.goal, slotscope_core::policy::GoalMode::TwoDExact);
        assert_eq!(
            std::fs::canonicalize(&ckpt.run.encoder_weights).unwrap(),
            std::fs::canonicalize(encoder_weights()).unwrap(),
            "the bundled policy's features were made with the bundled encoder"
        );
        assert!(ckpt.training_seeds.len() >= 500);
        assert!(ckpt.training_seeds.iter().all(|&s| s < 10_000));
        load_checkpoint(&ckpt.dir, &candle_core::Device::Cpu).unwrap();
    }
}
