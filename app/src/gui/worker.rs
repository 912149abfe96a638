//! The app's worker thread: the simulator, the encoder and the policy live here, so the UI
//! thread never waits on them. Commands come in over a channel; every frame, episode end and
//! error goes back as a [`WorkerEvent`]. Every run is also recorded (`.rrd` + trajectories).

use super::state::{
    CameraView, Command, EpisodeView, PolicyChoice, RunSettings, StepView, WorkerEvent,
};
use crate::recording::{EpisodeLog, RrdFile};
use crate::rollout::{run_episode, Actor, End, FrameInfo, Loop};
use crate::session::Agent;
use crate::sim::trajectory::{Recorded, TrajectoryWriter};
use crate::sim::{self, EnvId, Sim, SimConfig};
use anyhow::{Context, Result};
use slotscope_core::binding::{pool_segmentation, BindingTable};
use slotscope_core::encoders::Encoder;
use slotscope_core::taxonomy::Label;
use slotscope_core::{mask_stats, EpisodeInfo, ObjectClass, SegmentationMap};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::mpsc::{channel, Receiver, Sender};
use std::sync::Arc;
use std::time::Duration;

/// Shared with the UI: pause, single steps, stop.
#[derive(Default)]
pub struct Control {
    pub paused: AtomicBool,
    /// Steps to run while paused ("Step" adds one).
    pub step_tokens: AtomicU32,
    pub stop: AtomicBool,
}

pub struct Worker {
    commands: Sender<Command>,
    events: Receiver<WorkerEvent>,
    pub control: Arc<Control>,
}

impl Worker {
    /// Starts the thread; runs are recorded into `recordings` (`run-<time>.rrd` + `.h5`);
    /// `repaint` is called after every event (the UI's request_repaint).
    pub fn spawn(recordings: PathBuf, repaint: impl Fn() + Send + 'static) -> Worker {
        let (ctx_tx, ctx_rx) = channel::<Command>();
        let (ev_tx, ev_rx) = channel::<WorkerEvent>();
        let control = Arc::new(Control::default());
        let c = control.clone();
        std::thread::Builder::new()
            .name("slotscope-worker".into())
            .spawn(move || {
                let mut w = State {
                    recordings,
                    ..Default::default()
                };
                let send = |e: WorkerEvent| {
                    let _ = ev_tx.send(e);
                    repaint();
                };
                for cmd in ctx_rx {
                    let result = match cmd {
                        Command::Run(s) => w.run(&s, &c, &send),
                        Command::Replay {
                            index,
                            file,
                            id,
                            env,
                        } => w.replay(index, &file, id, env, &send),
                    };
                    let recording = match result {
                        Ok(r) => r,
                        Err(e) => {
                            send(WorkerEvent::Error(format!("{e:#}")));
                            None
                        }
                    };
                    send(WorkerEvent::Done { recording });
                }
            })
            .expect("spawning the worker thread");
        Worker {
            commands: ctx_tx,
            events: ev_rx,
            control,
        }
    }

    pub fn send(&self, c: Command) {
        if let Command::Run(_) = c {
            self.control.stop.store(false, Ordering::SeqCst);
        }
        let _ = self.commands.send(c);
    }

    /// Everything reported since the last call.
    pub fn poll(&self) -> Vec<WorkerEvent> {
        self.events.try_iter().collect()
    }
}

#[derive(Default)]
struct State {
    recordings: PathBuf,
    sim: Option<Sim>,
    encoder: Option<(String, Encoder)>,
}

impl State {
    fn sim(&mut self, env: EnvId) -> Result<&mut Sim> {
        if self.sim.as_ref().is_none_or(|s| s.config().env != env) {
            self.sim = None;
            let mut cfg = SimConfig::new(env);
            cfg.max_episode_steps = 10_000;
            self.sim = Some(Sim::new(cfg)?);
        }
        Ok(self.sim.as_mut().expect("just made"))
    }

    fn encoder(
        &mut self,
        kind: slotscope_core::encoders::EncoderKind,
        weights: &Path,
    ) -> Result<&Encoder> {
        let key = format!("{kind}:{}", weights.display());
        if self.encoder.as_ref().is_none_or(|(k, _)| *k != key) {
            let enc = crate::tokens::load_encoder(kind, weights, &candle_core::Device::Cpu)?;
            self.encoder = Some((key, enc));
        }
        Ok(&self.encoder.as_ref().expect("just loaded").1)
    }

    fn run(
        &mut self,
        s: &RunSettings,
        control: &Control,
        send: &dyn Fn(WorkerEvent),
    ) -> Result<Option<PathBuf>> {
        let weights_path = crate::assets::resolve(&s.weights);
        let weights = (!s.weights.is_empty()).then_some(weights_path.as_path());
        let opened = match &s.policy {
            PolicyChoice::Expert => None,
            PolicyChoice::Checkpoint(dir) => Some(crate::session::open_policy(
                &crate::assets::resolve(dir),
                s.goal,
                s.env,
                s.replan_every,
                s.encoder,
                weights,
            )?),
        };
        let (ckpt, policy_encoder) = match opened {
            Some((c, e)) => (Some(c), Some(e)),
            None => (None, None),
        };
        let enc_choice = match (policy_encoder, s.encoder) {
            (Some(e), _) => Some(e),
            (None, Some(k)) if !s.weights.is_empty() => Some((k, weights_path.clone())),
            (None, Some(_)) => {
                anyhow::bail!("an encoder needs its weights file: fill in \"weights\"")
            }
            (None, None) => None,
        };
        if let Some((kind, w)) = &enc_choice {
            self.encoder(*kind, w)?;
        } else {
            self.encoder = None;
        }
        let calibration = crate::session::calibration(None)?;
        let mut agent = match (&ckpt, &self.encoder) {
            (Some(c), Some((_, enc))) => {
                Some(Agent::load(c, enc, s.replan_every, calibration.clone())?)
            }
            _ => None,
        };
        let stamp = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)?
            .as_secs();
        let path = self.recordings.join(format!("run-{stamp}.rrd"));
        let file = RrdFile::create(&path)?;
        let trajectories = TrajectoryWriter::create(
            &path.with_extension(""),
            s.env,
            s.max_steps,
            "slotscope gui",
        )?;
        let thresholds = crate::session::thresholds(None)?;
        self.sim(s.env)?;
        let (sim, encoder) = (
            self.sim.as_mut().expect("made"),
            self.encoder.as_ref().map(|e| &e.1),
        );
        let seg = sim.segmentation().clone();
        for i in 0..s.episodes {
            if control.stop.load(Ordering::SeqCst) {
                break;
            }
            let seed = s.seed + i as u64;
            send(WorkerEvent::Started { seed });
            let actor = match agent.as_mut() {
                Some(a) => Actor::Policy(a),
                None => match sim::plan_expert(s.env, seed)? {
                    Some(p) => Actor::Plan(p),
                    None => {
                        send(WorkerEvent::Finished(Box::new(EpisodeView {
                            seed,
                            outcome: Some("the motion planner found no solution".into()),
                            ..Default::default()
                        })));
                        continue;
                    }
                },
            };
            let info = EpisodeInfo {
                env_id: s.env.to_string(),
                seed,
                policy: "gui".into(),
                segmentation: seg.clone(),
                cameras: sim.camera_names().to_vec(),
                encoder: encoder.map(|e| e.kind().id().to_owned()),
                compare: Vec::new(),
                with_policy: matches!(actor, Actor::Policy(_)),
                counterfactual: s.counterfactual && matches!(actor, Actor::Policy(_)),
                robot_meshes: sim.robot_meshes().to_vec(),
            };
            let mut log = EpisodeLog::begin(file.handle(), &info, i as u64, &stamp.to_string())?
                .with_calibration(calibration.clone());
            let lp = Loop {
                encoder,
                compare: &[],
                encode_every_step: true,
                max_steps: s.max_steps,
                interrupted: &control.stop,
                counterfactual: s.counterfactual,
            };
            let mut on_frame = |f: &FrameInfo| -> Result<()> {
                send(WorkerEvent::Step {
                    seed,
                    view: Box::new(step_view(f, &seg)),
                });
                // Pause: wait here (the simulator holds still) until resumed, stepped or stopped.
                while control.paused.load(Ordering::SeqCst) && !control.stop.load(Ordering::SeqCst)
                {
                    if control
                        .step_tokens
                        .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |t| t.checked_sub(1))
                        .is_ok()
                    {
                        break;
                    }
                    std::thread::sleep(Duration::from_millis(20));
                }
                Ok(())
            };
            let done = run_episode(
                sim,
                actor,
                seed,
                &lp,
                Some(&mut log),
                |_, _| file.check_space(),
                &mut on_frame,
            )?;
            let v = done.verdict(&thresholds, None)?;
            v.end_log(log, done.steps)?;
            let (verdict, outcome) = (v.classification, v.outcome);
            file.flush()?;
            let mut events = Vec::new();
            if let Some(c) = &verdict {
                if let Some(g) = c.first_grasp_step {
                    events.push((g as u32, "first grasp".to_owned()));
                }
                events.push((
                    c.closest_step as u32,
                    format!("closest approach {:.3} m", c.min_tcp_to_goal),
                ));
                if c.label == Label::Drop {
                    if let Some(d) = c.deciding_step {
                        events.push((d as u32, "drop".to_owned()));
                    }
                }
            }
            let id = if done.end != End::Interrupted {
                trajectories.add(sim, seed, &serde_json::json!({"policy": "gui", "label": verdict.as_ref().map(|c| c.label.name())}))?;
                Some(i as u64)
            } else {
                None
            };
            send(WorkerEvent::Finished(Box::new(EpisodeView {
                seed,
                outcome: Some(outcome.text()),
                success: done.success,
                label: verdict.as_ref().map(|c| c.label),
                events,
                length: done.steps,
                trajectory: id.map(|id| (path.with_extension("h5"), id)),
                steps: Vec::new(),
            })));
        }
        drop(trajectories);
        file.flush()?;
        Ok(Some(path))
    }

    /// Re-simulates a recorded episode and hands its frames back for scrubbing.
    fn replay(
        &mut self,
        index: usize,
        file: &Path,
        id: u64,
        env: EnvId,
        send: &dyn Fn(WorkerEvent),
    ) -> Result<Option<PathBuf>> {
        let rec = Recorded::open(file, id)
            .with_context(|| format!("replaying {} traj_{id}", file.display()))?;
        let (_, eps) = crate::sim::trajectory::list(file)?;
        let seed = eps
            .iter()
            .find(|e| e.id == id)
            .map(|e| e.seed)
            .context("episode not in the file")?;
        self.sim(env)?;
        let (sim, encoder) = (
            self.sim.as_mut().expect("made"),
            self.encoder.as_ref().map(|e| &e.1),
        );
        let seg = sim.segmentation().clone();
        let never = AtomicBool::new(false);
        let lp = Loop {
            encoder,
            compare: &[],
            encode_every_step: true,
            max_steps: u32::MAX,
            interrupted: &never,
            counterfactual: false,
        };
        let mut steps = Vec::new();
        // The loop encodes only with a log; replays here log nothing, so encode in the hook.
        let mut on_frame = |f: &FrameInfo| -> Result<()> {
            match (f.encoded, encoder) {
                (None, Some(enc)) => {
                    let e = crate::tokens::encode_observation(enc, f.obs)?;
                    steps.push(step_view(
                        &FrameInfo {
                            encoded: Some(&e),
                            ..*f
                        },
                        &seg,
                    ));
                }
                _ => steps.push(step_view(f, &seg)),
            }
            Ok(())
        };
        run_episode(
            sim,
            Actor::Plan(rec.actions.clone()),
            seed,
            &lp,
            None,
            |_, _| Ok(()),
            &mut on_frame,
        )?;
        send(WorkerEvent::Replayed { index, steps });
        Ok(None)
    }
}

/// What the views draw of one frame.
pub fn step_view(f: &FrameInfo, seg: &SegmentationMap) -> StepView {
    let classes_of = |ids: &[u16]| -> Vec<ObjectClass> {
        ids.iter()
            .map(|&id| match id {
                0 => ObjectClass::Background,
                id => seg.get(id).map_or(ObjectClass::Other, |s| s.class),
            })
            .collect()
    };
    let goal_ids = seg.ids_of(ObjectClass::Goal);
    let cameras = f
        .obs
        .cameras
        .iter()
        .enumerate()
        .map(|(i, cam)| {
            // A path from the TCP of the prediction's step, in this camera's pixels.
            let project = |path: &[[f32; 3]]| -> Vec<[f32; 2]> {
                std::iter::once(f.paths.map_or(f.obs.tcp.p, |p| p.from))
                    .chain(path.iter().copied())
                    .filter_map(|p| cam.camera.project(p.map(f64::from)))
                    .map(|p| [p.pixel[0] as f32, p.pixel[1] as f32])
                    .collect()
            };
            let enc = f.encoded.map(|e| &e.cameras[i]);
            let winners = enc.and_then(|e| e.winners.clone());
            let binding = winners.as_ref().map(|w| {
                let e = enc.expect("winners come with an encoding");
                let labels =
                    pool_segmentation(&cam.segmentation, cam.width(), cam.height(), e.grid, seg);
                BindingTable::new(w, &labels, e.slots)
            });
            CameraView {
                name: cam.name.clone(),
                width: cam.width(),
                height: cam.height(),
                rgb: cam.rgb.clone(),
                classes: classes_of(&cam.segmentation),
                patch_counts: enc.and_then(|e| e.patch_counts.clone()),
                // Pooled tokenizations: the token norm; DINO: its CLS attention (per patch).
                heat: enc.and_then(|e| e.token_norm.clone().or_else(|| e.cls_attention.clone())),
                attention: f.attention.and_then(|a| a.visual.get(i).cloned()),
                winners,
                binding,
                goal_px: cam
                    .camera
                    .project(f.obs.goal.map(f64::from))
                    .map(|p| [p.pixel[0] as f32, p.pixel[1] as f32]),
                marker_px: mask_stats(&cam.segmentation, cam.width(), &goal_ids)
                    .map(|m| [m.centroid[0] as f32, m.centroid[1] as f32]),
                chunk_px: f.paths.map_or(Vec::new(), |p| project(&p.chunk)),
                expert_px: f.paths.map_or(Vec::new(), |p| project(&p.expert)),
            }
        })
        .collect();
    StepView {
        step: f.step,
        cameras,
        tcp_to_goal: f.obs.tcp_to_goal(),
        is_grasped: f.obs.is_grasped,
        action: f.action.copied(),
        divergence: f
            .paths
            .filter(|p| p.step == f.step)
            .and_then(|p| p.divergence),
    }
}
