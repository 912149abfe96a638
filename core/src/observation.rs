//! What the simulator hands back each control step, as plain data.
//!
//! The app fills these from ManiSkill; everything downstream (logging, tokens, the failure
//! taxonomy) reads them without knowing where they came from.

use crate::geometry::{distance, Camera, Rigid};
use crate::segmentation::SegmentationMap;
use serde::{Deserialize, Serialize};

/// One `pd_joint_pos` command: 7 absolute arm joint targets (rad), then the gripper in
/// [-1, 1] (+1 = open).
pub type Action = [f32; 8];

/// One camera's image at one step.
#[derive(Clone, Debug)]
pub struct CameraFrame {
    pub name: String,
    pub camera: Camera,
    /// Row-major `height × width × 3` RGB.
    pub rgb: Vec<u8>,
    /// Row-major `height × width` simulator ids (see [`SegmentationMap`]); 0 = background.
    pub segmentation: Vec<u16>,
}

impl CameraFrame {
    pub fn width(&self) -> u32 {
        self.camera.width
    }
    pub fn height(&self) -> u32 {
        self.camera.height
    }
    /// Whether this step's pixels were rendered (the camera model always is there).
    pub fn is_rendered(&self) -> bool {
        !self.rgb.is_empty()
    }
}

/// A pose as SAPIEN reports it: position and a `[w, x, y, z]` quaternion.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub p: [f32; 3],
    pub q: [f32; 4],
}

impl Pose {
    pub fn from_raw(raw: [f32; 7]) -> Pose {
        Pose {
            p: [raw[0], raw[1], raw[2]],
            q: [raw[3], raw[4], raw[5], raw[6]],
        }
    }
    pub fn to_rigid(&self) -> Rigid {
        Rigid::from_pose(self.p.map(f64::from), self.q.map(f64::from))
    }
}

/// The observation after `reset` or `step`.
#[derive(Clone, Debug)]
pub struct Observation {
    /// In the env's camera order: `base_camera`, then `side_camera`. Always with their
    /// camera models; `rgb` and `segmentation` are empty when the step was not rendered
    /// (a state-token policy, or a frame no coming window needs).
    pub cameras: Vec<CameraFrame>,
    /// The task's objects (PickCube `[cube]`, StackCube `[cubeA, cubeB]`): privileged poses
    /// for the `state` tokenizer and the 3D scene.
    pub objects: Vec<Pose>,
    /// The robot's link poses, base to fingers (the 3D scene's skeleton).
    pub links: Vec<Pose>,
    /// The 7 arm joint positions (rad).
    pub qpos: [f32; 7],
    /// The two finger joint positions (m, 0 closed … 0.04 open).
    pub fingers: [f32; 2],
    pub tcp: Pose,
    /// World goal position. PickCube: the goal sphere; StackCube: cubeB + 0.04 m in z.
    pub goal: [f32; 3],
    /// PickCube `is_grasped`; StackCube `is_cubeA_grasped`.
    pub is_grasped: bool,
    pub success: bool,
    pub elapsed_steps: u32,
}

impl Observation {
    pub fn camera(&self, name: &str) -> Option<&CameraFrame> {
        self.cameras.iter().find(|c| c.name == name)
    }

    /// TCP-to-goal distance in metres.
    pub fn tcp_to_goal(&self) -> f64 {
        distance(self.tcp.p.map(f64::from), self.goal.map(f64::from))
    }

    /// Finger opening (sum of both finger joints, metres).
    pub fn gripper_width(&self) -> f32 {
        self.fingers[0] + self.fingers[1]
    }
}

/// One robot link's mesh for the 3D scene, from the agent's URDF: the link's index in
/// [`Observation::links`], the mesh file, and where the mesh sits in the link's frame.
#[derive(Clone, Debug, PartialEq)]
pub struct RobotMesh {
    pub link: usize,
    pub name: String,
    pub path: std::path::PathBuf,
    pub offset: [f32; 3],
    /// `[x, y, z, w]`.
    pub rotation: [f32; 4],
}

/// What an episode's observations are about: the env, its cameras and its objects.
#[derive(Clone, Debug)]
pub struct EpisodeInfo {
    pub env_id: String,
    pub seed: u64,
    pub policy: String,
    pub segmentation: SegmentationMap,
    /// Camera names in observation order.
    pub cameras: Vec<String>,
    /// The id (`EncoderKind::id`) of the encoder whose outputs are logged with the episode
    /// (its slots, heat maps), if any: an id, as observations sit beneath the encoders.
    pub encoder: Option<String>,
    /// Encoders logged side by side under `compare/{id}/…` (`--compare`).
    pub compare: Vec<String>,
    /// A policy acts: its attention and chunk paths are logged.
    pub with_policy: bool,
    /// The expert's counterfactual is logged (`--counterfactual`).
    pub counterfactual: bool,
    /// The robot's link meshes (logged once, moved by the link poses every step).
    pub robot_meshes: Vec<RobotMesh>,
}
