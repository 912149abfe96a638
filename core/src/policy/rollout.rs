//! Closed-loop control with a trained policy: the last T frames of inputs, a chunk predicted
//! every `replan_every` steps and its first `replan_every` actions executed.
//!
//! The window is built exactly as training builds it: frames `t-T+1 … t`, the first frame of
//! the episode repeated before the start. Frames that no coming window will contain are
//! never asked for ([`Controller::needs_frame`]), so with `replan_every = 10` and T = 5 the
//! encoder runs on half of the steps.

use super::model::{Policy, PolicyInputs};
use super::normalize::{decode_chunk, Normalization};
use crate::Action;
use candle_core::{bail, Result, Tensor};
use std::collections::VecDeque;

/// One step's policy inputs, before normalisation.
#[derive(Clone, Debug)]
pub struct Frame {
    /// Both cameras' visual tokens `[V, D]`, in the policy's camera order.
    pub visual: Tensor,
    /// The 7 arm joint positions (rad).
    pub qpos: [f32; 7],
    /// The goal token's input (`GoalInputs::for_mode`); `None` without a goal token.
    pub goal: Option<Vec<f32>>,
}

/// What one call of [`Controller::act`] decided.
#[derive(Clone, Debug)]
pub struct Decision {
    pub action: Action,
    /// The whole decoded chunk when this step re-planned (for the debugger), else `None`.
    pub new_chunk: Option<Vec<Action>>,
}

pub struct Controller {
    policy: Policy,
    norm: Normalization,
    replan_every: usize,
    frames: VecDeque<(u32, Frame)>,
    plan: VecDeque<Action>,
}

impl Controller {
    /// `replan_every` in `1..=chunk`: how many actions of each chunk run before the next
    /// prediction.
    pub fn new(policy: Policy, norm: Normalization, replan_every: usize) -> Result<Controller> {
        let chunk = policy.config().chunk;
        if replan_every == 0 || replan_every > chunk {
            bail!("replan_every must be in 1..={chunk} (the chunk length), got {replan_every}");
        }
        Ok(Controller {
            policy,
            norm,
            replan_every,
            frames: VecDeque::new(),
            plan: VecDeque::new(),
        })
    }

    pub fn policy(&self) -> &Policy {
        &self.policy
    }

    /// Forgets the previous episode.
    pub fn reset(&mut self) {
        self.frames.clear();
        self.plan.clear();
    }

    /// Whether the observation of the step about to be acted on falls in a coming window.
    /// Step 0 is always needed: it pads the first windows.
    pub fn needs_frame(&self, step: u32) -> bool {
        step == 0 || self.plan.len() < self.policy.config().frames
    }

    /// Adds the observation of `step` (steps in increasing order).
    pub fn push(&mut self, step: u32, frame: Frame) -> Result<()> {
        if let Some((last, _)) = self.frames.back() {
            if step <= *last {
                bail!("frames must come in step order: {step} after {last}");
            }
        }
        // A frame older than T steps is in no window from now on.
        let t = self.policy.config().frames as u32;
        self.frames.retain(|(s, _)| s + t > step);
        self.frames.push_back((step, frame));
        Ok(())
    }

    /// The action for `step`, predicting a new chunk when the current one is used up.
    pub fn act(&mut self, step: u32) -> Result<Decision> {
        let mut new_chunk = None;
        if self.plan.is_empty() {
            let chunk = self.predict(step)?;
            self.plan = chunk.iter().take(self.replan_every).copied().collect();
            new_chunk = Some(chunk);
        }
        let action = self.plan.pop_front().expect("a non-empty plan");
        Ok(Decision { action, new_chunk })
    }

    /// The decoded chunk from the window ending at `step`.
    pub fn predict(&self, step: u32) -> Result<Vec<Action>> {
        let raw = self.policy.forward(&self.inputs(step)?, false)?;
        decode_chunk(&raw.squeeze(0)?, &self.norm)
    }

    /// The current action token's attention `[n_layer, n_head, T]` over the window ending at
    /// `step` (see [`crate::policy::attention::Shares`]).
    pub fn attention(&self, step: u32) -> Result<Tensor> {
        self.policy.attention(&self.inputs(step)?)?.squeeze(0)
    }

    /// The normalised policy inputs of the window ending at `step` (batch 1).
    fn inputs(&self, step: u32) -> Result<PolicyInputs> {
        let cfg = self.policy.config();
        let t = cfg.frames as i64;
        let mut window = Vec::with_capacity(cfg.frames);
        for k in 0..t {
            let want = (step as i64 - (t - 1) + k).max(0) as u32;
            match self.frames.iter().find(|(s, _)| *s == want) {
                Some((_, f)) => window.push(f),
                None => bail!("the window for step {step} needs the frame of step {want}, which was not pushed"),
            }
        }
        let dev = self.policy.device();
        let mut visual = Tensor::stack(
            &window.iter().map(|f| f.visual.clone()).collect::<Vec<_>>(),
            0,
        )?
        .unsqueeze(0)?;
        if let Some(z) = &self.norm.visual {
            visual = z.normalize_tensor(&visual)?;
        }
        let proprio: Vec<f32> = window
            .iter()
            .flat_map(|f| self.norm.proprio.normalize(&f.qpos))
            .collect();
        let proprio = Tensor::from_vec(proprio, (1, cfg.frames, cfg.proprio_dim), dev)?;
        let goal = match window[0].goal.as_ref().map(Vec::len) {
            None => None,
            Some(g) => {
                let flat: Vec<f32> = window
                    .iter()
                    .map(|f| f.goal.clone().unwrap_or_default())
                    .flat_map(|v| v.into_iter())
                    .collect();
                if flat.len() != g * cfg.frames {
                    bail!("every frame of the window needs a goal input of width {g}");
                }
                Some(Tensor::from_vec(flat, (1, cfg.frames, g), dev)?)
            }
        };
        Ok(PolicyInputs {
            visual,
            proprio,
            goal,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::normalize::ZScore;
    use crate::policy::{GoalMode, PolicyConfig};
    use candle_core::{DType, Device};
    use candle_nn::{VarBuilder, VarMap};

    fn controller(replan_every: usize) -> Controller {
        let mut cfg = PolicyConfig::tiny(GoalMode::TwoDExact);
        cfg.visual_tokens = 3;
        cfg.visual_dim = 5;
        let varmap = VarMap::new();
        let policy = Policy::new(
            &cfg,
            VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu),
        )
        .unwrap();
        let z = |n| ZScore {
            mean: vec![0.0; n],
            std: vec![1.0; n],
        };
        let norm = Normalization {
            action_joints: z(7),
            proprio: z(7),
            visual: None,
        };
        Controller::new(policy, norm, replan_every).unwrap()
    }

    fn frame(step: u32) -> Frame {
        Frame {
            visual: Tensor::full(step as f32 * 0.1, (3, 5), &Device::Cpu).unwrap(),
            qpos: [step as f32 * 0.01; 7],
            goal: Some(vec![0.5; 4]),
        }
    }

    /// Runs an episode of `n` steps, pushing only the frames the controller asks for.
    fn run(c: &mut Controller, n: u32) -> (Vec<u32>, Vec<u32>) {
        let (mut pushed, mut replans) = (Vec::new(), Vec::new());
        for step in 0..n {
            if c.needs_frame(step) {
                c.push(step, frame(step)).unwrap();
                pushed.push(step);
            }
            if c.act(step).unwrap().new_chunk.is_some() {
                replans.push(step);
            }
        }
        (pushed, replans)
    }

    #[test]
    fn replans_every_k_steps_and_encodes_only_window_frames() {
        let mut c = controller(10);
        let (pushed, replans) = run(&mut c, 25);
        assert_eq!(replans, vec![0, 10, 20]);
        let want: Vec<u32> = [0].into_iter().chain(6..=10).chain(16..=20).collect();
        assert_eq!(pushed, want);
    }

    #[test]
    fn every_step_replanning_needs_every_frame() {
        let mut c = controller(1);
        let (pushed, replans) = run(&mut c, 8);
        assert_eq!(replans, (0..8).collect::<Vec<_>>());
        assert_eq!(pushed, (0..8).collect::<Vec<_>>());
    }

    #[test]
    fn the_window_repeats_the_first_frame_like_training() {
        let c = {
            let mut c = controller(1);
            c.push(0, frame(0)).unwrap();
            c
        };
        // At step 0 every window slot is frame 0; predicting must not ask for negative steps.
        assert_eq!(c.predict(0).unwrap().len(), 10);
        assert!(c.predict(1).is_err(), "frame 1 was never pushed");
    }

    #[test]
    fn out_of_range_replanning_is_refused() {
        let cfg = PolicyConfig::tiny(GoalMode::None);
        let vm = VarMap::new();
        let p = Policy::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
        let n = controller(1).norm.clone();
        assert!(Controller::new(p, n, 11).is_err());
    }
}
