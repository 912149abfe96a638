//! Rerun recordings: one `.rrd` file, one Rerun recording per episode.
//!
//! Every episode is its own recording (recording id `{env}-seed{seed}-{run}`), so the
//! viewer lists episodes separately and each has its own `step` timeline from 0. All of
//! them stream into one shared file sink; each finished episode is flushed to disk, so an
//! interrupted run keeps every finished episode readable.

mod attention;
mod blueprint;
mod counterfactual;
mod episode;
mod scene;
mod sink;

pub use counterfactual::divergence;
pub use episode::{CameraEncoding, EpisodeLog, Outcome, FILE_BATCHING};
pub use sink::{file_and_live, spawn_viewer, Deferred, RrdFile, ServedViewer, Target, WebViewer};

/// Camera entity names: ManiSkill's `base_camera` → `base`, `side_camera` → `side`.
pub fn camera_entity(name: &str) -> &str {
    name.strip_suffix("_camera").unwrap_or(name)
}

/// The Rerun application id of every slotscope recording.
pub const APP_ID: &str = "slotscope";
