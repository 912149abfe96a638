//! Closed-loop episodes: the expert's plan or a trained policy stepping the simulator, with
//! the encoder run on the frames the policy (or the recording) needs. `record` and `eval`
//! share this loop.

use crate::recording::{EpisodeLog, Outcome};
use crate::session::Agent;
use crate::sim::Sim;
use crate::tokens::{encode_observation, Encoded};
use anyhow::{Context, Result};
use slotscope_core::encoders::Encoder;
use slotscope_core::policy::attention::Shares;
use slotscope_core::policy::goal::GoalInputs;
use slotscope_core::policy::rollout::Frame;
use slotscope_core::taxonomy::{classify, Classification, EpisodeTrace, Label, Thresholds};
use slotscope_core::Action;
use std::sync::atomic::{AtomicBool, Ordering};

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

/// A finished episode's verdict: the taxonomy's classification (when it took a step) and the
/// outcome its recording and log line show.
pub struct Verdict {
    pub classification: Option<Classification>,
    pub outcome: Outcome,
}

impl Finished {
    /// Classifies the episode; a failure cut at the step limit says so, naming it as
    /// `limit` does (`--max-steps 20`).
    pub fn verdict(&self, thresholds: &Thresholds, limit: Option<&str>) -> Result<Verdict> {
        let steps = self.steps;
        let classification = (steps > 0)
            .then(|| classify(&self.trace, thresholds))
            .transpose()?;
        let outcome = match (&classification, self.end) {
            (_, End::Interrupted) => Outcome::Interrupted { steps },
            (Some(c), _) if c.label == Label::Success => Outcome::Success { steps },
            (Some(c), end) => Outcome::Failure {
                steps,
                reason: match (end, limit) {
                    (End::StepLimit, Some(n)) => format!("{}, stopped at {n}", c.describe()),
                    _ => c.describe(),
                },
            },
            (None, _) => Outcome::Failure {
                steps: 0,
                reason: "no steps".into(),
            },
        };
        Ok(Verdict {
            classification,
            outcome,
        })
    }
}

impl Verdict {
    /// Ends `log` with this verdict: the evidence (first grasp, closest approach) of every
    /// classified episode, the taxonomy label of finished failures only.
    pub fn end_log(&self, log: EpisodeLog, steps: u32) -> Result<()> {
        let finished = !matches!(self.outcome, Outcome::Interrupted { .. });
        let label = self
            .classification
            .as_ref()
            .filter(|c| c.label != Label::Success && finished);
        log.end(steps, &self.outcome, self.classification.as_ref(), label)
    }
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
    /// At each re-plan (a fixed plan: every H steps), ask the motion planner what it would
    /// do from this state (`--counterfactual`); the episode itself is unchanged.
    pub counterfactual: bool,
}

/// What one step shows: its observation, the encoding when one was computed, and the action
/// taken from it (none on the last frame).
pub struct FrameInfo<'a> {
    pub step: u32,
    pub obs: &'a slotscope_core::Observation,
    pub encoded: Option<&'a Encoded>,
    pub action: Option<&'a Action>,
    /// The attention (last block) of the prediction whose chunk this step's action is from.
    pub attention: Option<&'a Shares>,
    /// That prediction's TCP paths (and the expert's, with `--counterfactual`).
    pub paths: Option<&'a Paths>,
}

/// The TCP paths of the chunk in force: where its joint targets send the TCP and, with
/// `--counterfactual`, where the expert's next actions from the same state take it.
#[derive(Clone, Debug, Default)]
pub struct Paths {
    /// The step it was predicted at, and the TCP there (where both paths start).
    pub step: u32,
    pub from: [f32; 3],
    pub chunk: Vec<[f32; 3]>,
    pub expert: Vec<[f32; 3]>,
    /// The chunks' joint-space distance ([`crate::recording::divergence`]).
    pub divergence: Option<f64>,
}

/// The attention share of the cube's slots (per camera, the slot that binds the most cube
/// patches); `None` without slots or with the cube out of view.
fn cube_share(
    s: &Shares,
    obs: &slotscope_core::Observation,
    encs: &[crate::recording::CameraEncoding],
    seg: &slotscope_core::SegmentationMap,
) -> Option<f32> {
    use slotscope_core::binding::{pool_segmentation, BindingTable};
    let mut total = None;
    for ((cam, enc), weights) in obs.cameras.iter().zip(encs).zip(&s.visual) {
        let winners = enc.winners.as_ref()?;
        let labels = pool_segmentation(&cam.segmentation, cam.width(), cam.height(), enc.grid, seg);
        let table = BindingTable::new(winners, &labels, enc.slots);
        if let Some((k, iou)) = table.best_slot(slotscope_core::ObjectClass::Cube) {
            if iou > 0.0 {
                *total.get_or_insert(0.0) += weights[k];
            }
        }
    }
    total
}

/// "diverged from the expert at step 23: …": how far, and what the gripper and the TCP did.
fn divergence_note(
    step: u32,
    d: f64,
    limit: f64,
    chunk: &[Action],
    expert: &[Action],
    obs: &slotscope_core::Observation,
) -> String {
    let grip = |a: Option<&Action>| match a.map(|a| a[7] > 0.0) {
        Some(true) => "opens",
        Some(false) => "closes",
        None => "—",
    };
    let above = obs
        .objects
        .first()
        .map(|c| {
            format!(
                "; TCP {:.1} cm above the cube",
                100.0 * (obs.tcp.p[2] - c.p[2])
            )
        })
        .unwrap_or_default();
    format!(
        "diverged from the expert at step {step}: the policy's chunk is {d:.2} rad from the planner's (limit {limit}, assets/config/counterfactual.toml); gripper: policy {}, expert {}{above}",
        grip(chunk.first()),
        grip(expert.first())
    )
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
    let mut in_force: Option<Shares> = None;
    let mut paths: Option<Paths> = None;
    let mut grasped_once = false;
    let mut alarmed = false;
    let alarm = if log.is_some() {
        Some(crate::session::attention_alarm()?)
    } else {
        None
    };
    let diverge_at = match cfg.counterfactual {
        true => Some(crate::session::divergence_limit()?),
        false => None,
    };
    let mut diverged = false;
    // The chunk a replayed plan is compared in: the paper's H.
    let plan_chunk =
        slotscope_core::policy::PolicyConfig::paper(slotscope_core::policy::GoalMode::None).chunk;
    let end = loop {
        grasped_once |= obs.is_grasped;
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
        // (last block, mean over blocks, each head of the last block)
        let mut attention: Option<(Shares, Shares, Vec<Shares>)> = None;
        let mut counterfactual: Option<(Vec<Action>, crate::sim::Counterfactual)> = None;
        let mut chunk_path: Option<Vec<[f32; 3]>> = None;
        let action = match (&mut actor, stop) {
            (_, Some(_)) => None,
            (Actor::Plan(p), None) => {
                // A replayed episode is held against the expert chunk by chunk.
                if cfg.counterfactual && log.is_some() && step as usize % plan_chunk == 0 {
                    let s = step as usize;
                    let chunk = p[s..(s + plan_chunk).min(p.len())].to_vec();
                    let cf = sim.counterfactual(seed, &chunk, chunk.len())?;
                    chunk_path = Some(sim.chunk_tcp(&chunk)?);
                    counterfactual = Some((chunk, cf));
                }
                Some(p[step as usize])
            }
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
                let decision = agent.controller.act(step)?;
                if let (true, Some(chunk)) =
                    (cfg.counterfactual && log.is_some(), &decision.new_chunk)
                {
                    let cf = sim.counterfactual(seed, chunk, chunk.len())?;
                    counterfactual = Some((chunk.clone(), cf));
                }
                if let (true, Some(chunk)) = (log.is_some(), &decision.new_chunk) {
                    chunk_path = Some(sim.chunk_tcp(chunk)?);
                }
                // Where this prediction looked (only when it is logged: one more pass).
                if decision.new_chunk.is_some() && log.is_some() {
                    let cams = encoded.as_ref().map_or(0, |e| e.cameras.len()).max(1);
                    let att = agent.controller.attention(step)?;
                    let cfg = agent.controller.policy().config();
                    let (last, mean) = Shares::last_and_mean(&att, cfg, cams)?;
                    attention = Some((last, mean, Shares::heads_of_last(&att, cfg, cams)?));
                }
                Some(decision.action)
            }
        };
        if let Some(l) = log.as_deref_mut() {
            l.log_step(step, &obs, action.as_ref())?;
            if let Some(e) = &encoded {
                for (cam, ce) in obs.cameras.iter().zip(&e.cameras) {
                    l.log_encoding(step, cam, ce)?;
                }
            }
            if let Some(path) = &chunk_path {
                l.log_chunk_path(step, &obs, path)?;
            }
            if let Some((chunk, cf)) = &counterfactual {
                let d = l.log_counterfactual(
                    step,
                    &obs,
                    chunk,
                    &cf.expert,
                    &cf.expert_tcp,
                    &cf.policy_tcp,
                )?;
                if !cf.planned {
                    l.event(
                        step,
                        format!("the expert's planner found no plan from the state at step {step}"),
                    )?;
                }
                if let (Some(d), Some(limit), false) = (d, diverge_at, diverged) {
                    if d > limit {
                        diverged = true;
                        l.event(
                            step,
                            divergence_note(step, d, limit, chunk, &cf.expert, &obs),
                        )?;
                    }
                }
            }
            if let Some((last, mean, heads)) = &attention {
                let names: Vec<String> = match &encoded {
                    Some(e) if !e.cameras.is_empty() => {
                        obs.cameras.iter().map(|c| c.name.clone()).collect()
                    }
                    _ => Vec::new(),
                };
                let encs = encoded.as_ref().map_or(&[][..], |e| &e.cameras[..]);
                l.log_attention(step, last, mean, heads, &names, encs)?;
                if let (Some(min), false, false) = (alarm, alarmed, grasped_once) {
                    if let Some(share) = cube_share(last, &obs, encs, sim.segmentation()) {
                        if share < min {
                            alarmed = true;
                            l.event(
                                step,
                                format!(
                                    "the policy looked away from the cube at step {step}: its slots got {share:.3} of the attention, below {min} (assets/config/attention.toml)"
                                ),
                            )?;
                        }
                    }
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
        if let Some(a) = &attention {
            in_force = Some(a.0.clone());
        }
        if let Some(chunk) = chunk_path {
            paths = Some(Paths {
                step,
                from: obs.tcp.p,
                chunk,
                expert: counterfactual
                    .as_ref()
                    .map(|(_, cf)| cf.expert_tcp.clone())
                    .unwrap_or_default(),
                divergence: counterfactual
                    .as_ref()
                    .and_then(|(c, cf)| crate::recording::divergence(c, &cf.expert)),
            });
        }
        on_frame(&FrameInfo {
            step,
            obs: &obs,
            encoded: encoded.as_ref(),
            action: action.as_ref(),
            attention: in_force.as_ref(),
            paths: paths.as_ref(),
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
