//! The desktop app's state, apart from drawing: what the worker reported, what the user
//! chose, and what each camera view should draw. Testable without a window.

use crate::sim::EnvId;
use slotscope_core::binding::BindingTable;
use slotscope_core::encoders::EncoderKind;
use slotscope_core::taxonomy::Label;
use slotscope_core::{Action, ObjectClass};
use std::path::PathBuf;

/// Where actions come from.
#[derive(Clone, Debug, PartialEq)]
pub enum PolicyChoice {
    Expert,
    /// A `train` checkpoint folder (its encoder and goal mode come from its run).
    Checkpoint(String),
}

/// The run panel.
#[derive(Clone, Debug, PartialEq)]
pub struct RunSettings {
    pub env: EnvId,
    pub policy: PolicyChoice,
    pub encoder: Option<EncoderKind>,
    pub weights: String,
    /// With a checkpoint: the goal mode it must have been trained with (`None`: whatever it was).
    pub goal: Option<slotscope_core::policy::GoalMode>,
    pub seed: u64,
    pub episodes: u32,
    pub max_steps: u32,
    pub replan_every: usize,
    /// Ask the motion planner at each prediction what it would do (`--counterfactual`).
    pub counterfactual: bool,
}

impl Default for RunSettings {
    fn default() -> Self {
        RunSettings {
            env: EnvId::PickCube,
            policy: PolicyChoice::Expert,
            encoder: None,
            weights: String::new(),
            goal: None,
            seed: 10_000,
            episodes: 3,
            max_steps: 200,
            replan_every: 10,
            counterfactual: false,
        }
    }
}

/// What the camera views overlay on the RGB.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Toggles {
    pub slots: bool,
    /// The per-patch heat map (token norm of the pooled tokenizations, DINO's CLS attention).
    pub heat: bool,
    /// The policy's attention on each patch's token (its slot or pooled cell).
    pub attention: bool,
    /// Opacity of each raster overlay (its slider).
    pub opacity: Opacity,
    pub segmentation: bool,
    pub goal: bool,
    pub marker: bool,
    /// The chunk's TCP path and the expert's.
    pub paths: bool,
}

/// How opaque each raster overlay is drawn over the RGB (0 hides it, 1 hides the RGB).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Opacity {
    pub segmentation: f32,
    pub slots: f32,
    pub heat: f32,
    pub attention: f32,
}

impl Default for Opacity {
    /// Light enough to read the RGB beneath.
    fn default() -> Self {
        Opacity {
            segmentation: 0.4,
            slots: 0.3,
            heat: 0.5,
            attention: 0.6,
        }
    }
}

impl Default for Toggles {
    fn default() -> Self {
        Toggles {
            slots: true,
            heat: true,
            attention: false,
            opacity: Opacity::default(),
            segmentation: false,
            goal: true,
            marker: true,
            paths: true,
        }
    }
}

/// One drawn layer of a camera view, bottom to top.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layer {
    Rgb,
    Segmentation,
    Slots,
    Heat,
    Attention,
    GoalProjection,
    MarkerCentroid,
    /// The chunk's TCP path (blue) and the expert's (green), projected.
    Paths,
}

/// One camera at one step, as drawn.
#[derive(Clone, Debug)]
pub struct CameraView {
    pub name: String,
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
    /// Per pixel, the object class (for the segmentation overlay and hovering).
    pub classes: Vec<ObjectClass>,
    /// Per patch (14 × 14), the winning slot; SPOT only.
    pub winners: Option<Vec<u32>>,
    pub patch_counts: Option<Vec<u32>>,
    /// Per patch (14 × 14), a heat value: the pooled token's norm, or DINO's CLS attention.
    pub heat: Option<Vec<f32>>,
    /// The policy's attention on this camera's tokens of the current frame (last block, mean
    /// over heads), from the prediction that chose this step's action.
    pub attention: Option<Vec<f32>>,
    pub binding: Option<BindingTable>,
    pub goal_px: Option<[f32; 2]>,
    pub marker_px: Option<[f32; 2]>,
    /// The chunk in force: its TCP path in this camera, from the TCP at its prediction.
    pub chunk_px: Vec<[f32; 2]>,
    /// The expert's path from the same state (`counterfactual`).
    pub expert_px: Vec<[f32; 2]>,
}

impl CameraView {
    /// The patch under an image pixel, its winning slot and its object (for hovering).
    pub fn patch_at(&self, x: f32, y: f32) -> Option<(usize, usize, Option<u32>, ObjectClass)> {
        if x < 0.0 || y < 0.0 || x >= self.width as f32 || y >= self.height as f32 {
            return None;
        }
        let grid = slotscope_core::encoders::PATCH_GRID;
        let (r, c) = (
            y as usize * grid / self.height as usize,
            x as usize * grid / self.width as usize,
        );
        let class = self.classes[y as usize * self.width as usize + x as usize];
        let slot = self.winners.as_ref().map(|w| w[r * grid + c]);
        Some((r, c, slot, class))
    }
}

/// One step of an episode.
#[derive(Clone, Debug)]
pub struct StepView {
    pub step: u32,
    pub cameras: Vec<CameraView>,
    pub tcp_to_goal: f64,
    pub is_grasped: bool,
    pub action: Option<Action>,
    /// The chunk's divergence from the expert's (rad), at the steps it was predicted.
    pub divergence: Option<f64>,
}

/// One episode in the list.
#[derive(Clone, Debug, Default)]
pub struct EpisodeView {
    pub seed: u64,
    pub steps: Vec<StepView>,
    /// Set when it ended.
    pub outcome: Option<String>,
    pub success: bool,
    pub label: Option<Label>,
    /// (step, text): first grasp, drop, closest approach.
    pub events: Vec<(u32, String)>,
    /// Steps taken (kept when the frames are dropped to save memory).
    pub length: u32,
    /// Its trajectory (file, episode id), to replay it when its frames are gone.
    pub trajectory: Option<(PathBuf, u64)>,
}

impl EpisodeView {
    /// Per-step action variance over a trailing window (the Idle signal), for the plot.
    pub fn action_variance(&self, window: usize) -> Vec<(u32, f64)> {
        let actions: Vec<(u32, Action)> = self
            .steps
            .iter()
            .filter_map(|s| s.action.map(|a| (s.step, a)))
            .collect();
        (0..actions.len())
            .map(|i| {
                let lo = i.saturating_sub(window.max(1) - 1);
                let w: Vec<Action> = actions[lo..=i].iter().map(|a| a.1).collect();
                (
                    actions[i].0,
                    slotscope_core::taxonomy::mean_action_variance(&w),
                )
            })
            .collect()
    }
}

/// What the worker thread reports.
#[derive(Clone, Debug)]
pub enum WorkerEvent {
    Started {
        seed: u64,
    },
    Step {
        seed: u64,
        view: Box<StepView>,
    },
    Finished(Box<EpisodeView>),
    /// Frames of a replayed episode, replacing what the list holds for it.
    Replayed {
        index: usize,
        steps: Vec<StepView>,
    },
    /// The run (all its episodes) is over; the recording is at this path.
    Done {
        recording: Option<PathBuf>,
    },
    Error(String),
}

/// What the user asks of the worker.
#[derive(Clone, Debug)]
pub enum Command {
    Run(RunSettings),
    Replay {
        index: usize,
        file: PathBuf,
        id: u64,
        env: EnvId,
    },
}

/// Episodes whose frames stay in memory (the rest keep their summary and can be replayed).
pub const FRAMES_KEPT: usize = 4;

#[derive(Default)]
pub struct AppState {
    pub settings: RunSettings,
    pub toggles: Toggles,
    pub episodes: Vec<EpisodeView>,
    pub selected: Option<usize>,
    pub scrub: u32,
    /// Follow the live episode's newest step.
    pub follow: bool,
    pub label_filter: Option<Label>,
    pub error: Option<String>,
    pub running: bool,
    pub paused: bool,
    /// The newest run's recording (for "Open in Rerun" / "Save .rrd").
    pub recording: Option<PathBuf>,
    pub save_path: String,
}

impl AppState {
    pub fn new() -> AppState {
        AppState {
            follow: true,
            save_path: "recordings/gui.rrd".into(),
            ..Default::default()
        }
    }

    pub fn apply(&mut self, ev: WorkerEvent) {
        match ev {
            WorkerEvent::Started { seed } => {
                self.episodes.push(EpisodeView {
                    seed,
                    ..Default::default()
                });
                if self.follow {
                    self.selected = Some(self.episodes.len() - 1);
                }
            }
            WorkerEvent::Step { seed, view } => {
                let last = self.episodes.len().saturating_sub(1);
                let live = self.follow && self.selected == Some(last);
                if let Some(e) = self.episodes.iter_mut().rev().find(|e| e.seed == seed) {
                    e.length = e.length.max(view.step);
                    e.steps.push(*view);
                    if live {
                        self.scrub = e.length;
                    }
                }
            }
            WorkerEvent::Finished(done) => {
                if let Some(e) = self
                    .episodes
                    .iter_mut()
                    .rev()
                    .find(|e| e.seed == done.seed && e.outcome.is_none())
                {
                    let steps = std::mem::take(&mut e.steps);
                    *e = EpisodeView { steps, ..*done };
                }
                // Keep the frames of the newest few episodes only.
                let n = self.episodes.len();
                for e in self.episodes.iter_mut().take(n.saturating_sub(FRAMES_KEPT)) {
                    e.steps = Vec::new();
                }
            }
            WorkerEvent::Replayed { index, steps } => {
                if let Some(e) = self.episodes.get_mut(index) {
                    e.steps = steps;
                    if self.selected == Some(index) {
                        self.scrub = 0;
                    }
                }
            }
            WorkerEvent::Done { recording } => {
                self.running = false;
                self.paused = false;
                if recording.is_some() {
                    self.recording = recording;
                }
            }
            WorkerEvent::Error(e) => {
                self.error = Some(e);
                self.running = false;
            }
        }
    }

    /// Indices of the episodes the label filter lets through.
    pub fn visible(&self) -> Vec<usize> {
        (0..self.episodes.len())
            .filter(|&i| {
                self.label_filter
                    .is_none_or(|l| self.episodes[i].label == Some(l))
            })
            .collect()
    }

    /// Selects an episode for scrubbing. Returns the replay to ask for when its frames
    /// were dropped (a finished episode with a trajectory on disk).
    pub fn select(&mut self, i: usize) -> Option<Command> {
        self.selected = Some(i);
        self.scrub = 0;
        self.follow = i + 1 == self.episodes.len() && self.running;
        let e = self.episodes.get(i)?;
        match (&e.trajectory, e.steps.is_empty()) {
            (Some((file, id)), true) => Some(Command::Replay {
                index: i,
                file: file.clone(),
                id: *id,
                env: self.settings.env,
            }),
            _ => None,
        }
    }

    /// The scrubber's range: the selected episode's last step.
    pub fn scrub_max(&self) -> u32 {
        self.selected
            .and_then(|i| self.episodes.get(i))
            .and_then(|e| e.steps.last().map(|s| s.step))
            .unwrap_or(0)
    }

    /// The step the views show.
    pub fn current(&self) -> Option<&StepView> {
        let e = self.episodes.get(self.selected?)?;
        e.steps
            .iter()
            .rev()
            .find(|s| s.step <= self.scrub)
            .or(e.steps.first())
    }

    /// What a camera view draws for this camera, given the toggles and what it holds.
    pub fn layers(&self, cam: &CameraView) -> Vec<Layer> {
        let t = self.toggles;
        let mut out = vec![Layer::Rgb];
        if t.segmentation {
            out.push(Layer::Segmentation);
        }
        if t.slots && cam.winners.is_some() {
            out.push(Layer::Slots);
        }
        if t.heat && cam.heat.is_some() {
            out.push(Layer::Heat);
        }
        if t.attention && cam.attention.is_some() {
            out.push(Layer::Attention);
        }
        if t.goal && cam.goal_px.is_some() {
            out.push(Layer::GoalProjection);
        }
        if t.marker && cam.marker_px.is_some() {
            out.push(Layer::MarkerCentroid);
        }
        if t.paths && (cam.chunk_px.len() >= 2 || cam.expert_px.len() >= 2) {
            out.push(Layer::Paths);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam() -> CameraView {
        CameraView {
            name: "base_camera".into(),
            width: 224,
            height: 224,
            rgb: vec![0; 224 * 224 * 3],
            classes: vec![ObjectClass::Table; 224 * 224],
            winners: Some(vec![3; slotscope_core::encoders::PATCHES]),
            patch_counts: Some(vec![
                0,
                0,
                0,
                slotscope_core::encoders::PATCHES as u32,
                0,
                0,
                0,
            ]),
            heat: None,
            attention: None,
            binding: None,
            goal_px: Some([100.0, 80.0]),
            marker_px: None,
            chunk_px: Vec::new(),
            expert_px: Vec::new(),
        }
    }

    fn step(step: u32) -> StepView {
        StepView {
            step,
            cameras: vec![cam()],
            tcp_to_goal: 0.2,
            is_grasped: false,
            action: Some([0.0; 8]),
            divergence: None,
        }
    }

    #[test]
    fn toggles_change_the_layers() {
        let mut s = AppState::new();
        let c = cam();
        assert_eq!(
            s.layers(&c),
            vec![Layer::Rgb, Layer::Slots, Layer::GoalProjection]
        );
        s.toggles.slots = false;
        s.toggles.segmentation = true;
        assert_eq!(
            s.layers(&c),
            vec![Layer::Rgb, Layer::Segmentation, Layer::GoalProjection]
        );
    }

    #[test]
    fn the_tcp_paths_are_drawn_when_a_prediction_has_them() {
        let mut s = AppState::new();
        let mut c = cam();
        assert!(!s.layers(&c).contains(&Layer::Paths), "no chunk, no paths");
        c.chunk_px = vec![[10.0, 10.0], [20.0, 30.0]];
        assert_eq!(s.layers(&c).last(), Some(&Layer::Paths));
        s.toggles.paths = false;
        assert!(!s.layers(&c).contains(&Layer::Paths));
    }

    #[test]
    fn events_build_the_list_and_old_frames_are_dropped() {
        let mut s = AppState::new();
        s.running = true;
        for seed in 0..6u64 {
            s.apply(WorkerEvent::Started { seed });
            for t in 0..3 {
                s.apply(WorkerEvent::Step {
                    seed,
                    view: Box::new(step(t)),
                });
            }
            s.apply(WorkerEvent::Finished(Box::new(EpisodeView {
                seed,
                outcome: Some("failure".into()),
                label: Some(Label::NoGrasp),
                length: 2,
                trajectory: Some(("/tmp/x.h5".into(), seed)),
                ..Default::default()
            })));
        }
        assert_eq!(s.episodes.len(), 6);
        assert_eq!(s.episodes[5].steps.len(), 3, "frames kept for the newest");
        assert!(s.episodes[0].steps.is_empty(), "dropped for the oldest");
        // Selecting an episode without frames asks for its replay; one with frames does not.
        assert!(matches!(
            s.select(0),
            Some(Command::Replay {
                index: 0,
                id: 0,
                ..
            })
        ));
        assert!(s.select(5).is_none());
        assert_eq!(s.scrub_max(), 2);
        s.label_filter = Some(Label::Drop);
        assert!(s.visible().is_empty());
    }
}
