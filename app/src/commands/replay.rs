//! `slotscope replay`: re-simulate recorded episodes from their seed and actions, check
//! every step's env state against the recorded one, re-encode and log them again.

use crate::args::EncoderArg;
use crate::recording::{EpisodeLog, RrdFile, Target};
use crate::rollout::{run_episode, Actor, Loop};
use crate::sim::trajectory::{self, EpisodeEntry, Recorded};
use crate::sim::{EnvId, Sim, SimConfig};
use crate::term::{episodes_table, EpisodeRow};
use anyhow::{bail, Context, Result};
use clap::Args;
use clap::ValueEnum;
use slotscope_core::taxonomy::Label;
use slotscope_core::EpisodeInfo;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::time::Instant;

#[derive(Args, Debug)]
pub struct ReplayArgs {
    /// A trajectory file: `record`/`eval` write them beside their recordings; ManiSkill's own
    /// demo files (`slotscope demos`, `replay_trajectory` inputs) work too.
    pub file: PathBuf,
    /// Only this episode id (`traj_<id>`).
    #[arg(long)]
    pub episode: Option<u64>,
    /// Only the episodes that failed.
    #[arg(long)]
    pub failed_only: bool,
    /// Only episodes with this taxonomy label (idle, no-grasp, drop, near-miss, unknown).
    #[arg(long)]
    pub label: Option<String>,
    /// Re-encode every frame with this encoder (slots, binding, attention).
    #[arg(long, value_enum)]
    pub encoder: Option<EncoderArg>,
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// More encoders on the same frames, under `compare/{encoder}/…`.
    #[arg(long, value_enum, value_delimiter = ',')]
    pub compare: Vec<EncoderArg>,
    /// Every H (10) steps, ask the motion planner (in its own env, set to the episode's
    /// state) for its next actions and log them beside the episode's own, with their
    /// divergence (`counterfactual/…`); the replay itself is unchanged.
    #[arg(long)]
    pub counterfactual: bool,
    /// With SPOT: also each slot's soft mask as its own overlay (`world/cameras/{cam}/slots/k`).
    #[arg(long)]
    pub soft_masks: bool,
    #[arg(
        long,
        default_value = "recordings/replay.rrd",
        conflicts_with = "spawn"
    )]
    pub out: PathBuf,
    /// Stream into a Rerun viewer started from the venv instead of writing --out.
    #[arg(long)]
    pub spawn: bool,
    #[arg(long, default_value_t = 224)]
    pub resolution: u32,
    #[arg(long)]
    pub taxonomy_config: Option<PathBuf>,
}

fn env_of(id: &str, file: &Path) -> Result<EnvId> {
    let stock = id.strip_prefix("Slotscope").unwrap_or(id);
    EnvId::from_str(stock, false).map_err(|_| {
        anyhow::anyhow!(
            "{}: the trajectory file is for {id}; slotscope replays PickCube-v1 and StackCube-v1",
            file.display()
        )
    })
}

fn select(args: &ReplayArgs, eps: Vec<EpisodeEntry>) -> Result<Vec<EpisodeEntry>> {
    let total = eps.len();
    let want_label = args
        .label
        .as_deref()
        .map(|l| l.to_ascii_lowercase().replace('_', "-"));
    if let Some(l) = &want_label {
        if !Label::ALL
            .iter()
            .any(|x| x.name().to_ascii_lowercase() == *l)
        {
            bail!(
                "--label {l}: one of {}",
                Label::ALL.map(|x| x.name().to_ascii_lowercase()).join(", ")
            );
        }
    }
    let chosen: Vec<EpisodeEntry> = eps
        .into_iter()
        .filter(|e| args.episode.is_none_or(|id| e.id == id))
        .filter(|e| !args.failed_only || !e.success)
        .filter(|e| {
            want_label
                .as_ref()
                .is_none_or(|l| e.label.to_ascii_lowercase() == *l)
        })
        .collect();
    if chosen.is_empty() {
        bail!(
            "no episode of {} matches --episode/--failed-only/--label (it has {total})",
            args.file.display()
        );
    }
    Ok(chosen)
}

pub fn run(args: &ReplayArgs) -> Result<()> {
    let (env_id, episodes) = trajectory::list(&args.file).with_context(|| {
        format!(
            "cannot read the trajectory file {} (and its .json beside it)",
            args.file.display()
        )
    })?;
    let env = env_of(&env_id, &args.file)?;
    let episodes = select(args, episodes)?;
    let thresholds = crate::session::thresholds(args.taxonomy_config.as_deref())?;
    let encoder = match (args.encoder, &args.weights) {
        (Some(k), Some(w)) => Some(crate::tokens::load_encoder(
            k.into(),
            w,
            &candle_core::Device::Cpu,
        )?),
        (Some(_), None) => bail!("--encoder needs --weights"),
        _ => None,
    };
    let compare = crate::tokens::load_compare(&args.compare, args.weights.as_deref())?;
    let calibration = crate::session::calibration(None)?;
    let target = if args.spawn {
        Target::Viewer(crate::recording::spawn_viewer(
            &crate::sim::python::rerun_exe(),
        )?)
    } else {
        Target::File(RrdFile::create(&args.out)?)
    };
    let mut config = SimConfig::new(env);
    config.resolution = args.resolution;
    config.max_episode_steps = 10_000;
    let mut sim = Sim::new(config)?;
    let bar = crate::term::bar(episodes.len() as u64, "episodes");
    let run_id = format!("replay{:x}", std::process::id());
    let never = AtomicBool::new(false);
    let start = Instant::now();
    let mut rows = Vec::new();
    let mut diverged = 0usize;
    for (i, ep) in episodes.iter().enumerate() {
        bar.set_message(format!("episode {} (seed {})", ep.id, ep.seed));
        let rec = Recorded::open(&args.file, ep.id)?;
        let info = EpisodeInfo {
            env_id: env.to_string(),
            seed: ep.seed,
            policy: format!("replay of {} traj_{}", args.file.display(), ep.id),
            segmentation: sim.segmentation().clone(),
            cameras: sim.camera_names().to_vec(),
            encoder: encoder.as_ref().map(|e| e.kind().id().to_owned()),
            compare: compare.iter().map(|e| e.kind().id().to_owned()).collect(),
            with_policy: false,
            counterfactual: args.counterfactual,
            robot_meshes: sim.robot_meshes().to_vec(),
        };
        let mut log = EpisodeLog::begin_with(
            vec![target.sink()?],
            &info,
            i as u64,
            &run_id,
            target.batching(),
        )?
        .with_calibration(calibration.clone())
        .with_soft_masks(args.soft_masks);
        let lp = Loop {
            encoder: encoder.as_ref(),
            compare: &compare,
            encode_every_step: true,
            max_steps: u32::MAX,
            interrupted: &never,
            counterfactual: args.counterfactual,
        };
        // (first step whose state differs, the largest difference, whether states were recorded)
        let (mut first, mut worst, mut has_states) = (None, 0f64, true);
        let done = run_episode(
            &mut sim,
            Actor::Plan(rec.actions.clone()),
            ep.seed,
            &lp,
            Some(&mut log),
            |step, sim| {
                if let Target::File(f) = &target {
                    f.check_space()?;
                }
                match rec.state_diff(sim, step)? {
                    Some(d) => {
                        worst = worst.max(d);
                        if d > 0.0 && first.is_none() {
                            first = Some(step);
                        }
                    }
                    None => has_states = false,
                }
                Ok(())
            },
            &mut crate::rollout::no_frames,
        )?;
        let check = match (has_states, first) {
            (false, _) => "no recorded states to check".to_owned(),
            (true, None) => format!(
                "states identical to the recording at all {} steps",
                done.steps + 1
            ),
            (true, Some(s)) => {
                diverged += 1;
                format!("states diverge from step {s} (max |Δ| {worst:.3e})")
            }
        };
        log.event(0, format!("replay: {check}"))?;
        let v = done.verdict(&thresholds, None)?;
        v.end_log(log, done.steps)?;
        let outcome = v.outcome;
        if let Target::File(f) = &target {
            f.flush()?;
        }
        let recorded = if ep.label.is_empty() {
            String::new()
        } else {
            format!(" (recorded: {})", ep.label)
        };
        rows.push(EpisodeRow {
            seed: ep.seed,
            steps: done.steps,
            success: done.success,
            note: format!("traj_{}: {}{recorded}; {check}", ep.id, outcome.text()),
        });
        bar.inc(1);
    }
    bar.finish_and_clear();
    drop(target);
    println!("{}", episodes_table(&rows, start.elapsed()));
    if args.spawn {
        println!("streamed into the Rerun viewer");
    } else {
        println!("recording: {}", args.out.display());
    }
    if diverged > 0 {
        bail!("{diverged} episode(s) did not replay exactly (see the table): the simulator or its version differs from the recording's");
    }
    Ok(())
}
