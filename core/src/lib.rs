//! slotscope-core: the pure computation behind slotscope.
//!
//! No Python, no Rerun, no GUI: the frozen visual encoders (SPOT and the DINO baselines,
//! in candle), geometry (camera projection for the 2D goal token), observation types and
//! segmentation statistics. The policy and the failure taxonomy join here as they land.

pub mod binding;
pub mod cpu;
pub mod encoders;
pub mod evaluation;
pub mod geometry;
pub mod nn;
pub mod observation;
pub mod policy;
pub mod segmentation;
pub mod slots;
pub mod state_tokens;
pub mod taxonomy;

pub use geometry::{Camera, Projection, Rigid};
pub use observation::{Action, CameraFrame, EpisodeInfo, Observation, Pose, RobotMesh};
pub use segmentation::{mask_stats, MaskStats, ObjectClass, Segment, SegmentationMap};
