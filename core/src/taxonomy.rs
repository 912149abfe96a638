//! The automatic failure taxonomy: why a failed episode failed, from kinematics alone.
//!
//! Encoder-agnostic and image-free: per step, the action, the grasp flag, the TCP-to-goal
//! distance and success. Classes for failed episodes, mutually exclusive, in priority order:
//! **Idle** (the policy barely moves), **No-Grasp** (never grasped), **Drop** (grasped, then
//! released before the end), **Near-Miss** (came within reach of the goal, placement failed),
//! **Unknown**. Thresholds come from `assets/config/taxonomy.toml`, with their reasons.

use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Thresholds {
    /// Idle below this mean per-dimension action variance (rad²).
    pub idle_action_variance: f64,
    /// Consecutive ungrasped steps after a grasp that make a Drop.
    pub drop_min_steps: usize,
    /// Near-Miss below this minimum TCP-to-goal distance (m).
    pub near_miss_distance: f64,
}

impl Default for Thresholds {
    /// The values of `assets/config/taxonomy.toml`.
    fn default() -> Self {
        Thresholds {
            idle_action_variance: 1e-4,
            drop_min_steps: 3,
            near_miss_distance: 0.1,
        }
    }
}

/// One episode's per-step signals; all arrays have one entry per control step.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeTrace {
    pub seed: u64,
    /// The action taken at each step.
    pub actions: Vec<[f32; 8]>,
    /// The grasp flag after each step.
    pub is_grasped: Vec<bool>,
    /// TCP-to-goal distance after each step (m).
    pub tcp_to_goal: Vec<f64>,
    /// Success after each step.
    pub success: Vec<bool>,
}

impl EpisodeTrace {
    pub fn new(seed: u64) -> EpisodeTrace {
        EpisodeTrace {
            seed,
            ..Default::default()
        }
    }

    /// Records one control step: the action taken and the observation it led to.
    pub fn push(&mut self, action: &[f32; 8], after: &crate::Observation) {
        self.actions.push(*action);
        self.is_grasped.push(after.is_grasped);
        self.tcp_to_goal.push(after.tcp_to_goal());
        self.success.push(after.success);
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Label {
    Success,
    Idle,
    #[serde(rename = "No-Grasp")]
    NoGrasp,
    Drop,
    #[serde(rename = "Near-Miss")]
    NearMiss,
    Unknown,
}

impl Label {
    pub const ALL: [Label; 6] = [
        Label::Success,
        Label::Idle,
        Label::NoGrasp,
        Label::Drop,
        Label::NearMiss,
        Label::Unknown,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Label::Success => "Success",
            Label::Idle => "Idle",
            Label::NoGrasp => "No-Grasp",
            Label::Drop => "Drop",
            Label::NearMiss => "Near-Miss",
            Label::Unknown => "Unknown",
        }
    }
}

impl std::fmt::Display for Label {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A label with the evidence for it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Classification {
    pub label: Label,
    /// The step of the deciding event: the drop (first step of the final release), the
    /// closest approach (Near-Miss, No-Grasp, Unknown), the success; `None` for Idle.
    pub deciding_step: Option<usize>,
    pub mean_action_variance: f64,
    pub min_tcp_to_goal: f64,
    pub closest_step: usize,
    pub first_grasp_step: Option<usize>,
}

impl Classification {
    /// One line on why an episode ended as it did, for logs, tables and recordings.
    pub fn describe(&self) -> String {
        let c = self;
        let at = c
            .deciding_step
            .map(|s| format!(" at step {s}"))
            .unwrap_or_default();
        match c.label {
            Label::Success => format!("Success{at}"),
            Label::Idle => format!("Idle (mean action variance {:.2e})", c.mean_action_variance),
            Label::NoGrasp => format!("No-Grasp (closest approach {:.3} m{at})", c.min_tcp_to_goal),
            Label::Drop => format!(
                "Drop{at} (grasped at step {})",
                c.first_grasp_step.unwrap_or(0)
            ),
            Label::NearMiss => format!(
                "Near-Miss (closest approach {:.3} m{at})",
                c.min_tcp_to_goal
            ),
            Label::Unknown => format!("Unknown (closest approach {:.3} m{at})", c.min_tcp_to_goal),
        }
    }
}

/// Why the trace cannot be classified.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum TraceError {
    #[error("episode {seed}: the trace has no steps")]
    Empty { seed: u64 },
    #[error("episode {seed}: per-step arrays differ in length (actions {actions}, is_grasped {grasped}, tcp_to_goal {dist}, success {success})")]
    Ragged {
        seed: u64,
        actions: usize,
        grasped: usize,
        dist: usize,
        success: usize,
    },
}

pub fn classify(trace: &EpisodeTrace, t: &Thresholds) -> Result<Classification, TraceError> {
    let n = trace.actions.len();
    let seed = trace.seed;
    if trace.is_grasped.len() != n || trace.tcp_to_goal.len() != n || trace.success.len() != n {
        return Err(TraceError::Ragged {
            seed,
            actions: n,
            grasped: trace.is_grasped.len(),
            dist: trace.tcp_to_goal.len(),
            success: trace.success.len(),
        });
    }
    if n == 0 {
        return Err(TraceError::Empty { seed });
    }
    let variance = mean_action_variance(&trace.actions);
    let (closest_step, min_dist) =
        trace
            .tcp_to_goal
            .iter()
            .copied()
            .enumerate()
            .fold(
                (0, f64::INFINITY),
                |best, (i, d)| if d < best.1 { (i, d) } else { best },
            );
    let first_grasp = trace.is_grasped.iter().position(|&g| g);
    let result = |label, deciding_step| Classification {
        label,
        deciding_step,
        mean_action_variance: variance,
        min_tcp_to_goal: min_dist,
        closest_step,
        first_grasp_step: first_grasp,
    };
    if trace.success[n - 1] {
        return Ok(result(
            Label::Success,
            trace.success.iter().position(|&s| s),
        ));
    }
    if variance < t.idle_action_variance {
        return Ok(result(Label::Idle, None));
    }
    let Some(first) = first_grasp else {
        return Ok(result(Label::NoGrasp, Some(closest_step)));
    };
    // The final release: the last grasped step, followed by a long enough ungrasped tail.
    let last_grasped = trace
        .is_grasped
        .iter()
        .rposition(|&g| g)
        .expect("grasped at least once");
    if last_grasped >= first && n - 1 - last_grasped >= t.drop_min_steps.max(1) {
        return Ok(result(Label::Drop, Some(last_grasped + 1)));
    }
    if min_dist < t.near_miss_distance {
        return Ok(result(Label::NearMiss, Some(closest_step)));
    }
    Ok(result(Label::Unknown, Some(closest_step)))
}

/// Mean over the action dimensions of each dimension's (population) variance over time.
pub fn mean_action_variance(actions: &[[f32; 8]]) -> f64 {
    let n = actions.len() as f64;
    if actions.is_empty() {
        return 0.0;
    }
    (0..8)
        .map(|d| {
            let mean = actions.iter().map(|a| a[d] as f64).sum::<f64>() / n;
            actions
                .iter()
                .map(|a| (a[d] as f64 - mean).powi(2))
                .sum::<f64>()
                / n
        })
        .sum::<f64>()
        / 8.0
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 40-step trace: a moving arm (unless `still`), grasp over `grasp`, distance
    /// falling linearly from `start` to `end`, success at the end when `succeed`.
    fn trace(
        still: bool,
        grasp: std::ops::Range<usize>,
        start: f64,
        end: f64,
        succeed: bool,
    ) -> EpisodeTrace {
        let n = 40;
        let actions = (0..n)
            .map(|i| {
                let x = if still {
                    0.001 * ((i % 2) as f32)
                } else {
                    (i as f32) * 0.05
                };
                // A still policy also holds its gripper command.
                let g = if !still && grasp.contains(&i) {
                    -1.0
                } else {
                    1.0
                };
                [x, -x, x, -1.5, 0.0, 1.8, 0.7, g]
            })
            .collect();
        EpisodeTrace {
            seed: 1,
            actions,
            is_grasped: (0..n).map(|i| grasp.contains(&i)).collect(),
            tcp_to_goal: (0..n)
                .map(|i| start + (end - start) * i as f64 / (n - 1) as f64)
                .collect(),
            success: (0..n).map(|i| succeed && i == n - 1).collect(),
        }
    }

    fn label(t: &EpisodeTrace) -> Label {
        classify(t, &Thresholds::default()).unwrap().label
    }

    #[test]
    fn every_class() {
        assert_eq!(
            label(&trace(false, 10..40, 0.3, 0.01, true)),
            Label::Success
        );
        assert_eq!(label(&trace(true, 0..0, 0.3, 0.3, false)), Label::Idle);
        assert_eq!(label(&trace(false, 0..0, 0.3, 0.2, false)), Label::NoGrasp);
        assert_eq!(label(&trace(false, 10..20, 0.3, 0.2, false)), Label::Drop);
        assert_eq!(
            label(&trace(false, 10..40, 0.3, 0.05, false)),
            Label::NearMiss
        );
        assert_eq!(
            label(&trace(false, 10..40, 0.3, 0.2, false)),
            Label::Unknown
        );
    }

    #[test]
    fn priority_conflicts() {
        // Idle and never grasped → Idle.
        assert_eq!(label(&trace(true, 0..0, 0.3, 0.3, false)), Label::Idle);
        // Idle though the flag shows a brief grasp and release (the cube nudged into the
        // fingers) → Idle.
        assert_eq!(label(&trace(true, 5..10, 0.3, 0.05, false)), Label::Idle);
        // Never grasped but passed close to the goal → No-Grasp, not Near-Miss.
        assert_eq!(label(&trace(false, 0..0, 0.3, 0.01, false)), Label::NoGrasp);
        // Dropped near the goal → Drop, not Near-Miss.
        assert_eq!(label(&trace(false, 10..30, 0.3, 0.01, false)), Label::Drop);
        // Success wins over everything, even a still arm.
        assert_eq!(label(&trace(true, 0..0, 0.3, 0.3, true)), Label::Success);
    }

    #[test]
    fn deciding_steps() {
        let t = Thresholds::default();
        let drop = classify(&trace(false, 10..20, 0.3, 0.2, false), &t).unwrap();
        assert_eq!(
            (drop.deciding_step, drop.first_grasp_step),
            (Some(20), Some(10))
        );
        let near = classify(&trace(false, 10..40, 0.3, 0.05, false), &t).unwrap();
        assert_eq!(near.deciding_step, Some(39));
        assert!((near.min_tcp_to_goal - 0.05).abs() < 1e-12);
    }

    #[test]
    fn a_short_release_at_the_end_is_not_a_drop() {
        // Grasp lost for 2 steps (< drop_min_steps): flicker, so the held-to-the-end rules apply.
        assert_eq!(
            label(&trace(false, 10..38, 0.3, 0.05, false)),
            Label::NearMiss
        );
    }

    #[test]
    fn malformed_traces_are_errors() {
        let mut t = trace(false, 0..0, 0.3, 0.2, false);
        t.success.pop();
        assert!(matches!(
            classify(&t, &Thresholds::default()),
            Err(TraceError::Ragged { .. })
        ));
        assert_eq!(
            classify(&EpisodeTrace::default(), &Thresholds::default()),
            Err(TraceError::Empty { seed: 0 })
        );
    }

    #[test]
    fn variance_of_constant_actions_is_zero() {
        assert_eq!(mean_action_variance(&[[0.5; 8]; 10]), 0.0);
        let v = mean_action_variance(&[[0.0; 8], [2.0; 8]]);
        assert!((v - 1.0).abs() < 1e-12);
    }
}
