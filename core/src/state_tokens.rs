//! The ground-truth tokenizer (`--encoder state`): privileged object tokens from the
//! simulator in the same `[V, D]` visual-token interface as the slot encoders, so the same
//! policy, training, evaluation and debugger views run on them. It is the control
//! experiment — "is it my encoder or my policy?" — and the fast loop for the learner.
//!
//! Three tokens of width 7 per frame, in this fixed order (world frame, metres; quaternions
//! `[w, x, y, z]` as SAPIEN reports them):
//!
//! | task | token 0 | token 1 | token 2 |
//! | --- | --- | --- | --- |
//! | PickCube-v1 | cube pose `[x, y, z, qw, qx, qy, qz]` | goal position `[x, y, z, 0, 0, 0, 0]` | TCP pose |
//! | StackCube-v1 | cubeA pose (the one to pick) | cubeB pose (the one to stack on) | TCP pose |
//!
//! Not deployable (the poses are the simulator's): a ceiling for the pixel encoders.

use crate::observation::{Observation, Pose};

/// Tokens per frame.
pub const TOKENS: usize = 3;
/// Width of each token.
pub const TOKEN_DIM: usize = 7;

/// What the tokens of one frame are made from; [`Observation`] carries the same fields,
/// a demo file's env states give them without rendering.
#[derive(Clone, Debug, PartialEq)]
pub struct StateInputs {
    /// The task's objects in the task's order: PickCube `[cube]`, StackCube `[cubeA, cubeB]`.
    pub objects: Vec<Pose>,
    /// World goal position (PickCube's goal sphere).
    pub goal: [f32; 3],
    pub tcp: Pose,
}

impl StateInputs {
    pub fn of(obs: &Observation) -> StateInputs {
        StateInputs {
            objects: obs.objects.clone(),
            goal: obs.goal,
            tcp: obs.tcp,
        }
    }
}

fn pose_row(p: &Pose) -> [f32; TOKEN_DIM] {
    [p.p[0], p.p[1], p.p[2], p.q[0], p.q[1], p.q[2], p.q[3]]
}

/// The frame's tokens, row-major `[TOKENS × TOKEN_DIM]`. One object: PickCube's layout
/// (cube, goal, TCP); two: StackCube's (cubeA, cubeB, TCP).
pub fn tokens(s: &StateInputs) -> Result<[[f32; TOKEN_DIM]; TOKENS], String> {
    let second = match s.objects.as_slice() {
        [_] => {
            let g = s.goal;
            [g[0], g[1], g[2], 0.0, 0.0, 0.0, 0.0]
        }
        [_, b] => pose_row(b),
        other => {
            return Err(format!(
            "state tokens need one object (PickCube) or two (StackCube), the observation has {}",
            other.len()
        ))
        }
    };
    Ok([pose_row(&s.objects[0]), second, pose_row(&s.tcp)])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose(x: f32) -> Pose {
        Pose {
            p: [x, x + 0.1, x + 0.2],
            q: [1.0, 0.0, 0.0, 0.0],
        }
    }

    #[test]
    fn pick_cube_order_is_cube_goal_tcp() {
        let s = StateInputs {
            objects: vec![pose(0.01)],
            goal: [0.5, 0.6, 0.7],
            tcp: pose(-0.3),
        };
        let t = tokens(&s).unwrap();
        assert_eq!(t[0][..3], pose(0.01).p);
        assert_eq!(t[1], [0.5, 0.6, 0.7, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(t[2][0], -0.3);
        assert_eq!(t[2][3], 1.0);
    }

    #[test]
    fn stack_cube_order_is_both_cubes_then_tcp() {
        let s = StateInputs {
            objects: vec![pose(0.01), pose(0.02)],
            goal: [0.0; 3],
            tcp: pose(0.03),
        };
        let t = tokens(&s).unwrap();
        assert_eq!([t[0][0], t[1][0], t[2][0]], [0.01, 0.02, 0.03]);
        assert!(tokens(&StateInputs {
            objects: vec![],
            ..s
        })
        .is_err());
    }
}
