//! Closed-loop episodes: the expert's plan or a trained policy stepping the simulator, with
//! the encoder run on the frames the policy (or the recording) needs. `record` and `eval`
//! share this loop.

use crate::encode::{encode_observation, Encoded};
use crate::recording::EpisodeLog;
use crate::sim::Sim;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use slotscope_core::encoders::{Encoder, EncoderKind};
use slotscope_core::policy::goal::{ApproxCalibration, GoalInputs};
use slotscope_core::policy::rollout::{Controller, Frame};
use slotscope_core::policy::{GoalMode, PolicyConfig};
use slotscope_core::taxonomy::EpisodeTrace;
use slotscope_core::Action;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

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
    controller: Controller,
    goal: GoalMode,
    calibration: ApproxCalibration,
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
        let (policy, cfg, norm) = crate::train::load_checkpoint(&ckpt.dir, encoder.device())?;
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

/// Where the actions come from.
pub enum Actor<'a> {
    /// A fixed plan (the motion planner's), run to its end.
    Plan(Vec<Action>),
    /// A trained policy, until success or the step limit.
    Policy(&'a mut Agent),
}

/// Why an episode stopped.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum End {
    /// The policy reached success (episodes stop at the first success step).
    Success,
    /// `--max-steps` reached.
    StepLimit,
    /// The plan ran out.
    PlanDone,
    Interrupted,
}

pub struct Finished {
    pub trace: EpisodeTrace,
    pub steps: u32,
    pub success: bool,
    pub end: End,
    /// Steps whose cameras were rendered (every step for the viewers; for `eval` only
    /// those a coming window needs, none for a state-token policy).
    pub renders: u64,
}

/// What the loop needs besides the actor.
pub struct Loop<'a> {
    pub encoder: Option<&'a Encoder>,
    /// `--compare`: more encoders run on every logged frame, under `compare/{id}/…`.
    pub compare: &'a [Encoder],
    /// Render, encode (and log) every step for the debugger; otherwise render and encode
    /// only the frames the policy's coming windows need (none for the `state` tokenizer).
    pub encode_every_step: bool,
    pub max_steps: u32,
    pub interrupted: &'a AtomicBool,
}

/// What one step shows: its observation, the encoding when one was computed, and the action
/// taken from it (none on the last frame).
pub struct FrameInfo<'a> {
    pub step: u32,
    pub obs: &'a slotscope_core::Observation,
    pub encoded: Option<&'a Encoded>,
    pub action: Option<&'a Action>,
}

/// A no-op `on_frame` for [`run_episode`].
pub fn no_frames(_: &FrameInfo) -> Result<()> {
    Ok(())
}

/// Runs one episode from `sim.reset(seed)`. `after(step, sim)` runs after the reset
/// (step 0) and after every step (e.g. to compare the state with a recorded one);
/// `on_frame` sees every frame as it is logged (the desktop app draws from it).
pub fn run_episode(
    sim: &mut Sim,
    mut actor: Actor,
    seed: u64,
    cfg: &Loop,
    mut log: Option<&mut EpisodeLog>,
    mut after: impl FnMut(u32, &Sim) -> Result<()>,
    on_frame: &mut dyn FnMut(&FrameInfo) -> Result<()>,
) -> Result<Finished> {
    let mut trace = EpisodeTrace::new(seed);
    if let Actor::Policy(agent) = &mut actor {
        agent.controller.reset();
    }
    // Whether the frame of a step whose window needs it (`needs`) is rendered.
    let pixels = cfg.encoder.is_some_and(|e| e.kind().needs_pixels());
    let render = |needs: bool| cfg.encode_every_step || (needs && pixels);
    let renders_before = sim.renders()?;
    let mut rendering = render(true);
    sim.set_render(rendering)?;
    let mut obs = sim.reset(seed)?;
    after(0, sim)?;
    let mut step = 0u32;
    let end = loop {
        let needs = match &actor {
            Actor::Policy(a) => a.controller.needs_frame(step),
            Actor::Plan(_) => false,
        };
        let encoded: Option<Encoded> = match cfg.encoder {
            Some(enc) if needs || (cfg.encode_every_step && log.is_some()) => {
                Some(encode_observation(enc, &obs)?)
            }
            _ => None,
        };
        let stop = if cfg.interrupted.load(Ordering::SeqCst) {
            Some(End::Interrupted)
        } else if step >= cfg.max_steps {
            Some(End::StepLimit)
        } else if matches!(&actor, Actor::Plan(p) if step as usize >= p.len()) {
            Some(End::PlanDone)
        } else if matches!(&actor, Actor::Policy(_)) && obs.success && step > 0 {
            Some(End::Success)
        } else {
            None
        };
        let action = match (&mut actor, stop) {
            (_, Some(_)) => None,
            (Actor::Plan(p), None) => Some(p[step as usize]),
            (Actor::Policy(agent), None) => {
                if needs {
                    let tokens = encoded
                        .as_ref()
                        .map(|e| e.tokens.clone())
                        .context("a policy needs an encoder")?;
                    let goal = GoalInputs::of(&obs, &agent.calibration)
                        .map_err(anyhow::Error::msg)?
                        .for_mode(agent.goal);
                    agent.controller.push(
                        step,
                        Frame {
                            visual: tokens,
                            qpos: obs.qpos,
                            goal,
                        },
                    )?;
                }
                Some(agent.controller.act(step)?.action)
            }
        };
        if let Some(l) = log.as_deref_mut() {
            l.log_step(step, &obs, action.as_ref())?;
            if let Some(e) = &encoded {
                for (cam, ce) in obs.cameras.iter().zip(&e.cameras) {
                    l.log_encoding(step, cam, ce)?;
                }
            }
            if cfg.encode_every_step {
                for enc in cfg.compare {
                    let e = encode_observation(enc, &obs)?;
                    for (cam, ce) in obs.cameras.iter().zip(&e.cameras) {
                        l.log_compare(enc.kind().id(), step, cam, ce)?;
                    }
                }
            }
        }
        on_frame(&FrameInfo {
            step,
            obs: &obs,
            encoded: encoded.as_ref(),
            action: action.as_ref(),
        })?;
        if let Some(end) = stop {
            break end;
        }
        let action = action.expect("an action when not stopping");
        let next = match &actor {
            Actor::Policy(a) => a.controller.needs_frame(step + 1),
            Actor::Plan(_) => false,
        };
        if render(next) != rendering {
            rendering = !rendering;
            sim.set_render(rendering)?;
        }
        obs = sim.step(&action)?;
        trace.push(&action, &obs);
        step += 1;
        after(step, sim)?;
    };
    let renders = sim.renders()? - renders_before;
    sim.set_render(true)?;
    Ok(Finished {
        success: obs.success,
        trace,
        steps: step,
        end,
        renders,
    })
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
    env: crate::sim::EnvId,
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
