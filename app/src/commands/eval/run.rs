//! Running a plan's episodes in this process: one simulator, one encoder, each checkpoint
//! loaded once. Every episode is appended to `episodes.jsonl` as it ends (so a crash or
//! Ctrl-C loses nothing, and `--workers` reads progress from it); failed episodes go to
//! `failures.rrd` with their taxonomy label.

use super::report::EpisodeLine;
use super::resume::Earlier;
use super::EvalArgs;
use super::{BlockReport, Plan, Report, Settings};
use crate::args::parse_shard;
use crate::args::EXIT_INTERRUPTED;
use crate::recording::{Deferred, EpisodeLog, RrdFile};
use crate::rollout::{run_episode, Actor, End, Loop};
use crate::session::{Agent, CheckpointInfo};
use crate::sim::trajectory::TrajectoryWriter;
use crate::sim::{EnvId, Sim, SimConfig};
use anyhow::{Context, Result};
use clap::ValueEnum;
use indicatif::ProgressBar;
use slotscope_core::encoders::{Encoder, EncoderKind};
use slotscope_core::evaluation::{shard, BlockSummary, EpisodeResult};
use slotscope_core::EpisodeInfo;
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

pub struct Executor {
    settings: Settings,
    shard: Option<(usize, usize)>,
    file: RrdFile,
    jsonl: std::io::BufWriter<std::fs::File>,
    /// Loaded on the first episode: a `--workers` parent never needs them.
    sim: Option<Sim>,
    encoder: Option<Encoder>,
    agents: HashMap<PathBuf, Agent>,
    /// Read once, on the first episode.
    calibration: Option<slotscope_core::policy::goal::ApproxCalibration>,
    /// Every episode in ManiSkill's trajectory format (`episodes.h5`).
    trajectories: Option<TrajectoryWriter>,
    /// `--workers`: their trajectory files, merged into `episodes.h5` at the end.
    pub worker_trajectories: Vec<PathBuf>,
    /// A resumed run's earlier trajectory files, merged with the new ones at the end.
    earlier_trajectories: Vec<PathBuf>,
    out: PathBuf,
    interrupted: Arc<AtomicBool>,
    run_id: String,
    episodes_logged: u64,
    /// `--counterfactual`: the failures' recordings carry the expert's answer at every
    /// re-plan (the results do not change, so it is no setting).
    pub counterfactual: bool,
}

impl Executor {
    /// `earlier`: a resumed run's trajectory files (its episodes.jsonl is appended to).
    pub fn new(
        settings: Settings,
        out: &Path,
        file: RrdFile,
        shard: Option<(usize, usize)>,
        earlier: Option<Vec<PathBuf>>,
    ) -> Result<Executor> {
        let path = out.join("episodes.jsonl");
        let opened = match earlier {
            Some(_) => std::fs::File::options()
                .append(true)
                .create(true)
                .open(&path),
            None => std::fs::File::create(&path),
        };
        let jsonl = std::io::BufWriter::new(
            opened.with_context(|| format!("cannot write {}", path.display()))?,
        );
        let interrupted = crate::term::on_interrupt()?;
        Ok(Executor {
            settings,
            shard,
            file,
            jsonl,
            sim: None,
            encoder: None,
            agents: HashMap::new(),
            calibration: None,
            trajectories: None,
            worker_trajectories: Vec::new(),
            earlier_trajectories: earlier.unwrap_or_default(),
            out: out.to_owned(),
            interrupted,
            run_id: format!(
                "{:x}",
                std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)?
                    .as_millis()
            ),
            episodes_logged: 0,
            counterfactual: false,
        })
    }

    /// The id its recordings carry (its workers' too: [`Plan::run`]).
    pub fn run_id(&self) -> &str {
        &self.run_id
    }

    pub fn interrupted(&self) -> &AtomicBool {
        &self.interrupted
    }

    pub fn file(&self) -> &RrdFile {
        &self.file
    }

    /// Appends finished episodes (a `--workers` phase's) to this run's episodes.jsonl.
    pub fn append_lines(&mut self, blocks: &[BlockReport]) -> Result<()> {
        for b in blocks {
            for e in &b.episodes {
                serde_json::to_writer(
                    &mut self.jsonl,
                    &EpisodeLine {
                        block: b.block.name.clone(),
                        checkpoint: b.block.checkpoint.clone(),
                        result: e.clone(),
                        run: (!e.success).then(|| self.run_id.clone()),
                    },
                )?;
                self.jsonl.write_all(b"\n")?;
            }
        }
        Ok(self.jsonl.flush()?)
    }

    /// Where this process's trajectories go: `episodes.h5`, or beside it when earlier or
    /// workers' files are joined into it at the end.
    fn own_stem(&self) -> PathBuf {
        match self.earlier_trajectories.is_empty() {
            true => self.out.join("episodes"),
            false => self.out.join("episodes-new"),
        }
    }

    /// Writes the footer of failures.rrd and joins the trajectory files (earlier runs',
    /// this one's, the workers') into `episodes.h5`.
    pub fn finish(self) -> Result<()> {
        self.file.flush()?;
        let own = self
            .trajectories
            .is_some()
            .then(|| self.own_stem().with_extension("h5"));
        drop(self.trajectories);
        if self.worker_trajectories.is_empty() && self.earlier_trajectories.is_empty() {
            return Ok(());
        }
        let new: Vec<PathBuf> = own.into_iter().chain(self.worker_trajectories).collect();
        let all: Vec<PathBuf> = self
            .earlier_trajectories
            .iter()
            .cloned()
            .chain(new.clone())
            .collect();
        let stem = self.out.join("episodes");
        crate::sim::trajectory::merge(&all, &stem)?;
        for p in new.iter().filter(|p| {
            p.starts_with(&self.out) && p.file_stem().is_some_and(|s| s == "episodes-new")
        }) {
            let _ = std::fs::remove_file(p);
            let _ = std::fs::remove_file(p.with_extension("json"));
        }
        Ok(())
    }

    fn load(&mut self) -> Result<()> {
        if self.sim.is_none() {
            let s = &self.settings;
            let kind = EncoderKind::parse(&s.encoder).context("unknown encoder in the plan")?;
            self.encoder = Some(crate::tokens::load_encoder(
                kind,
                &s.weights,
                &candle_core::Device::Cpu,
            )?);
            let env = EnvId::from_str(&s.env, false)
                .map_err(|e| anyhow::anyhow!("unknown env {:?}: {e}", s.env))?;
            let mut cfg = SimConfig::new(env);
            cfg.resolution = s.resolution;
            cfg.max_episode_steps = s.max_steps.max(1);
            self.sim = Some(Sim::new(cfg)?);
            self.calibration = Some(crate::session::load_calibration(&s.calibration)?);
            self.trajectories = Some(TrajectoryWriter::create(
                &self.own_stem(),
                env,
                s.max_steps,
                "slotscope eval",
            )?);
        }
        Ok(())
    }

    fn agent(&mut self, ckpt: &Path) -> Result<&mut Agent> {
        if !self.agents.contains_key(ckpt) {
            let info = CheckpointInfo::open(ckpt)?;
            let calibration = self.calibration.clone().expect("loaded");
            let agent = Agent::load(
                &info,
                self.encoder.as_ref().expect("loaded"),
                self.settings.replan_every,
                calibration,
            )?;
            self.agents.insert(ckpt.to_owned(), agent);
        }
        Ok(self.agents.get_mut(ckpt).expect("inserted"))
    }

    /// Runs this process's shard of every block. Returns the block reports and whether
    /// Ctrl-C stopped it early.
    /// `earlier`: episodes a resumed run finished, skipped (after sharding, so a shard keeps
    /// its seeds).
    pub fn run(&mut self, plan: &Plan, earlier: &Earlier) -> Result<(Vec<BlockReport>, bool)> {
        let todo: Vec<(usize, Vec<u64>)> = plan
            .blocks
            .iter()
            .enumerate()
            .map(|(i, b)| {
                let mut seeds = match self.shard {
                    Some((k, n)) => shard(&b.seeds, k, n),
                    None => b.seeds.clone(),
                };
                seeds.retain(|&s| !earlier.done(&b.name, &b.checkpoint, s));
                (i, seeds)
            })
            .collect();
        let total: usize = todo.iter().map(|t| t.1.len()).sum();
        if total == 0 {
            let reports = plan.blocks.iter().map(|b| BlockReport {
                block: b.clone(),
                episodes: Vec::new(),
                summary: BlockSummary::of(&[]),
            });
            return Ok((reports.collect(), false));
        }
        let bar = crate::term::bar(total as u64, "episodes");
        bar.set_message("loading the encoder and the simulator");
        bar.enable_steady_tick(std::time::Duration::from_millis(200));
        self.load()?;
        let mut reports: Vec<BlockReport> = plan
            .blocks
            .iter()
            .map(|b| BlockReport {
                block: b.clone(),
                episodes: Vec::new(),
                summary: BlockSummary::of(&[]),
            })
            .collect();
        let (mut ok, mut counted) = (0usize, 0usize);
        let (mut steps, mut seconds, mut episodes) = (0u64, 0f64, 0usize);
        'blocks: for (i, seeds) in todo {
            let block = plan.blocks[i].clone();
            for seed in seeds {
                if self.interrupted.load(Ordering::SeqCst) {
                    break 'blocks;
                }
                bar.set_message(format!(
                    "{} · seed {seed} · success {ok}/{counted}{}{}",
                    block.name,
                    if counted > 0 {
                        format!(" ({:.0} %)", 100.0 * ok as f64 / counted as f64)
                    } else {
                        String::new()
                    },
                    if seconds > 0.0 {
                        format!(
                            " · {:.1} steps/s, {:.2} episodes/min",
                            steps as f64 / seconds,
                            60.0 * episodes as f64 / seconds
                        )
                    } else {
                        String::new()
                    }
                ));
                let tag = super::resume::episode_tag(&block.name, &block.checkpoint);
                let Some(result) = self.episode(&block.checkpoint, &tag, seed, &bar)? else {
                    break 'blocks; // interrupted mid-episode: not counted
                };
                (steps, seconds, episodes) = (
                    steps + result.steps as u64,
                    seconds + result.seconds,
                    episodes + 1,
                );
                if !result.trivial {
                    counted += 1;
                    ok += usize::from(result.success);
                }
                serde_json::to_writer(
                    &mut self.jsonl,
                    &EpisodeLine {
                        block: block.name.clone(),
                        checkpoint: block.checkpoint.clone(),
                        result: result.clone(),
                        run: (!result.success).then(|| self.run_id.clone()),
                    },
                )?;
                self.jsonl.write_all(b"\n")?;
                self.jsonl.flush()?;
                self.jsonl.get_ref().sync_data()?;
                crate::fault::point("eval:episode-marked");
                reports[i].episodes.push(result);
                bar.inc(1);
            }
        }
        bar.finish_and_clear();
        Ok((reports, self.interrupted.load(Ordering::SeqCst)))
    }

    /// One episode; `None` when Ctrl-C cut it short.
    fn episode(
        &mut self,
        ckpt: &Path,
        tag: &str,
        seed: u64,
        bar: &ProgressBar,
    ) -> Result<Option<EpisodeResult>> {
        let thresholds = self.settings.thresholds.clone();
        let max_steps = self.settings.max_steps;
        let interrupted = self.interrupted.clone();
        let index = self.episodes_logged;
        // The block's tag in the recording id lets a resumed run drop an earlier recording
        // of an episode it runs again.
        let run_id = format!("{}-{tag}", self.run_id);
        self.file.check_space()?;
        self.agent(ckpt)?;
        let (sim, encoder, agent) = (
            self.sim.as_mut().expect("loaded"),
            self.encoder.as_ref().expect("loaded"),
            self.agents.get_mut(ckpt).expect("loaded"),
        );
        let info = EpisodeInfo {
            env_id: self.settings.env.clone(),
            seed,
            policy: format!("policy {}", agent.name),
            segmentation: sim.segmentation().clone(),
            cameras: sim.camera_names().to_vec(),
            encoder: Some(encoder.kind().id().to_owned()),
            compare: Vec::new(),
            with_policy: true,
            counterfactual: self.counterfactual,
            robot_meshes: sim.robot_meshes().to_vec(),
        };
        let deferred = Deferred::default();
        let mut log = EpisodeLog::begin(deferred.handle(), &info, index, &run_id)?
            .with_calibration(self.calibration.clone().expect("loaded"));
        let lp = Loop {
            encoder: Some(encoder),
            compare: &[],
            encode_every_step: false,
            max_steps,
            interrupted: &interrupted,
            counterfactual: self.counterfactual,
        };
        let started = std::time::Instant::now();
        let done = run_episode(
            sim,
            Actor::Policy(agent),
            seed,
            &lp,
            Some(&mut log),
            |step, _| {
                bar.set_message(format!("seed {seed}: step {step}"));
                Ok(())
            },
            &mut crate::rollout::no_frames,
        )?;
        if done.end == End::Interrupted {
            return Ok(None);
        }
        let v = done.verdict(&thresholds, Some(&format!("the step limit {max_steps}")))?;
        let Some(c) = v.classification.clone() else {
            anyhow::bail!("seed {seed}: the episode ended before its first step");
        };
        let end = match done.end {
            End::Success => "success",
            _ => "step-limit",
        };
        let result = EpisodeResult::timed(
            seed,
            done.steps,
            done.success,
            &c,
            end,
            done.renders,
            started.elapsed().as_secs_f64(),
        );
        self.trajectories.as_ref().expect("loaded").add(
            self.sim.as_ref().expect("loaded"),
            seed,
            &serde_json::json!({
                "policy": ckpt,
                "label": c.label.name(),
                "deciding_step": c.deciding_step,
                "trivial": result.trivial,
            }),
        )?;
        if !result.success {
            v.end_log(log, done.steps)?;
            self.file.commit(&deferred);
            self.file.flush()?;
            self.episodes_logged += 1;
        }
        crate::fault::point("eval:episode-recorded");
        Ok(Some(result))
    }
}

/// A `--workers` child: runs its shard of the plan file into its own folder.
pub fn child(plan_path: &Path, args: &EvalArgs) -> Result<ExitCode> {
    let text = std::fs::read_to_string(plan_path)
        .with_context(|| format!("cannot read --plan {}", plan_path.display()))?;
    let plan: Plan = serde_json::from_str(&text)?;
    let shard = args.shard.as_deref().map(parse_shard).transpose()?;
    std::fs::create_dir_all(&args.out)?;
    let file = RrdFile::create(&args.out.join("failures.rrd"))?;
    let mut exec = Executor::new(plan.settings.clone(), &args.out, file, shard, None)?;
    exec.counterfactual = args.counterfactual;
    if let Some(run) = &plan.run {
        exec.run_id = run.clone();
    }
    let (blocks, interrupted) = exec.run(&plan, &Earlier::default())?;
    exec.finish()?;
    Report::new(
        plan.settings,
        shard.map(|(i, n)| format!("{i}/{n}")),
        blocks,
    )
    .write(&args.out)?;
    Ok(if interrupted {
        ExitCode::from(EXIT_INTERRUPTED)
    } else {
        ExitCode::SUCCESS
    })
}
