//! Policy configuration, apart from the modelling code (saved as JSON beside the weights).

use serde::{Deserialize, Serialize};

/// How the goal enters the policy.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum GoalMode {
    /// No goal token: 16 tokens per frame for SPOT.
    #[serde(rename = "none")]
    None,
    /// The 3D goal projected on both cameras with hand-calibration-like perturbed cameras.
    #[serde(rename = "2d-approx")]
    TwoDApprox,
    /// The 3D goal projected on both cameras with the simulator's cameras: [u_b, v_b, u_s, v_s] ∈ [0,1].
    #[serde(rename = "2d-exact")]
    TwoDExact,
    /// World coordinates of the goal. Privileged: not deployable.
    #[serde(rename = "3d-oracle")]
    ThreeDOracle,
}

impl GoalMode {
    /// The command-line and config name.
    pub fn id(self) -> &'static str {
        match self {
            GoalMode::None => "none",
            GoalMode::TwoDApprox => "2d-approx",
            GoalMode::TwoDExact => "2d-exact",
            GoalMode::ThreeDOracle => "3d-oracle",
        }
    }

    /// Width of the goal input (0 without a goal token).
    pub fn input_dim(self) -> usize {
        match self {
            GoalMode::None => 0,
            GoalMode::TwoDApprox | GoalMode::TwoDExact => 4,
            GoalMode::ThreeDOracle => 3,
        }
    }
}

impl std::fmt::Display for GoalMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.id())?;
        if *self == GoalMode::ThreeDOracle {
            f.write_str(" (privileged)")?;
        }
        Ok(())
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyConfig {
    /// Visual tokens per frame (both cameras): 14 for SPOT, 2 / 32 / 392 for the DINO baselines.
    pub visual_tokens: usize,
    /// Width of each visual token (256 for SPOT slots, 768 for DINO).
    pub visual_dim: usize,
    /// Arm joints in the proprioception token.
    pub proprio_dim: usize,
    pub goal: GoalMode,
    /// Frames in the window (T).
    pub frames: usize,
    /// Steps per predicted action chunk (H).
    pub chunk: usize,
    pub action_dim: usize,
    /// Width every token is projected to before the GPT (its `wte` input).
    pub token_dim: usize,
    pub n_layer: usize,
    pub n_head: usize,
    pub hidden: usize,
    /// LeRobot's `gpt_output_dim` (`lm_head`, no bias).
    pub gpt_output_dim: usize,
    /// Hidden width of the proprio, goal and action-head MLPs.
    pub mlp_hidden: usize,
    pub dropout: f64,
}

impl PolicyConfig {
    /// The paper's policy for SPOT: 8 layers, 8 heads, 256 wide, 5 frames × 17 tokens, 10-step chunks.
    pub fn paper(goal: GoalMode) -> PolicyConfig {
        PolicyConfig {
            visual_tokens: 14,
            visual_dim: 256,
            proprio_dim: 7,
            goal,
            frames: 5,
            chunk: 10,
            action_dim: 8,
            token_dim: 256,
            n_layer: 8,
            n_head: 8,
            hidden: 256,
            gpt_output_dim: 256,
            mlp_hidden: 256,
            dropout: 0.1,
        }
    }

    /// The bundled CPU policy: 3 layers, 4 heads, 64 wide (a training epoch over 500 demos
    /// takes minutes on two cores, the paper's ~1.5 h); the paper's window and chunk.
    pub fn small(goal: GoalMode) -> PolicyConfig {
        PolicyConfig {
            token_dim: 64,
            n_layer: 3,
            n_head: 4,
            hidden: 64,
            gpt_output_dim: 64,
            mlp_hidden: 128,
            ..PolicyConfig::paper(goal)
        }
    }

    /// Small enough to train on two cores.
    pub fn tiny(goal: GoalMode) -> PolicyConfig {
        PolicyConfig {
            token_dim: 64,
            n_layer: 2,
            n_head: 4,
            hidden: 64,
            gpt_output_dim: 64,
            mlp_hidden: 64,
            ..Self::paper(goal)
        }
    }

    /// Checks the sizes once (a `config.json` is user input): every width and count positive,
    /// the GPT width a multiple of its heads, 8-dim actions (7 joints and the gripper).
    pub fn validate(&self) -> Result<(), String> {
        for (name, v) in [
            ("visual_tokens", self.visual_tokens),
            ("visual_dim", self.visual_dim),
            ("proprio_dim", self.proprio_dim),
            ("frames", self.frames),
            ("chunk", self.chunk),
            ("token_dim", self.token_dim),
            ("n_layer", self.n_layer),
            ("n_head", self.n_head),
            ("hidden", self.hidden),
            ("gpt_output_dim", self.gpt_output_dim),
            ("mlp_hidden", self.mlp_hidden),
        ] {
            if v == 0 {
                return Err(format!("policy config: {name} is 0, must be at least 1"));
            }
        }
        if self.hidden % self.n_head != 0 {
            return Err(format!(
                "policy config: hidden {} is not a multiple of n_head {}",
                self.hidden, self.n_head
            ));
        }
        if self.action_dim != 8 {
            return Err(format!(
                "policy config: action_dim {} (pd_joint_pos actions are 8: 7 joints and the gripper)",
                self.action_dim
            ));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(format!(
                "policy config: dropout {} must be in [0, 1)",
                self.dropout
            ));
        }
        Ok(())
    }

    /// Tokens per frame: the visual tokens, proprio, the goal token if any, the action token.
    pub fn tokens_per_frame(&self) -> usize {
        self.visual_tokens + 1 + usize::from(self.goal != GoalMode::None) + 1
    }

    /// Sequence length (and the GPT's block size).
    pub fn block_size(&self) -> usize {
        self.frames * self.tokens_per_frame()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_broken_sizes_are_refused() {
        for c in [
            PolicyConfig::paper(GoalMode::TwoDExact),
            PolicyConfig::small(GoalMode::None),
            PolicyConfig::tiny(GoalMode::ThreeDOracle),
        ] {
            c.validate().unwrap();
        }
        let mut c = PolicyConfig::tiny(GoalMode::None);
        c.n_head = 0;
        assert!(c.validate().unwrap_err().contains("n_head is 0"));
        c.n_head = 3;
        assert!(c.validate().unwrap_err().contains("multiple"));
    }
}
