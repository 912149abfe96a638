//! `slotscope record`: step episodes and log them to a `.rrd` file.

use crate::args::EXIT_INTERRUPTED;
use crate::args::{
    parse_policy, ControlArgs, EncoderArg, GoalArg, PolicySource, PrecisionArg, SimArgs,
};
use crate::recording::{EpisodeLog, Outcome, RrdFile};
use crate::rollout::{run_episode, Actor, End, Loop};
use crate::session::Agent;
use crate::sim::trajectory::TrajectoryWriter;
use crate::sim::{self, Sim, SimConfig};
use crate::term::{episodes_table, EpisodeRow};
use anyhow::{bail, Context, Result};
use clap::Args;
use indicatif::ProgressBar;
use slotscope_core::encoders::EncoderKind;
use slotscope_core::taxonomy::{EpisodeTrace, Thresholds};
use slotscope_core::EpisodeInfo;
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

#[derive(Args, Debug)]
pub struct RecordArgs {
    #[command(flatten)]
    pub sim: SimArgs,
    /// `expert`, or a checkpoint folder of `slotscope train` (its encoder and goal mode come
    /// from the run folder's run.json). Default: the bundled PickCube-v1 policy
    /// (assets/models/pickcube-policy) on PickCube-v1, the expert on StackCube-v1 or when
    /// another encoder (`--encoder`, `--weights`) or `--no-encoder` is asked for.
    #[arg(long, value_parser = parse_policy)]
    pub policy: Option<PolicySource>,
    /// With --policy CKPT: the goal mode it must have been trained with (checked).
    #[arg(long, value_enum)]
    pub goal: Option<GoalArg>,
    #[command(flatten)]
    pub control: ControlArgs,
    /// Number of episodes; seeds are --seed, --seed+1, …
    #[arg(long, default_value_t = 3)]
    pub episodes: u32,
    /// First seed (evaluation seeds start at 10000; training uses 0–9999).
    #[arg(long, default_value_t = 10000)]
    pub seed: u64,
    /// Stop an episode after this many control steps (motion-planner demos take 50–107;
    /// ManiSkill's own limit, 50, would cut most of them). A policy also stops at success.
    #[arg(long, default_value_t = 200)]
    pub max_steps: u32,
    #[arg(long, default_value = "recordings/demo.rrd")]
    pub out: PathBuf,
    /// Also run this encoder on every frame and log its slots (SPOT) or CLS attention (DINO).
    /// With --policy CKPT: the run's encoder (default), checked. With the expert: the bundled
    /// spot-small by default.
    #[arg(long, value_enum)]
    pub encoder: Option<EncoderArg>,
    /// The encoder's checkpoint (see `slotscope encode --help`); with --policy CKPT the
    /// default is the one the run's features were made with; for spot-small the bundled one.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// With the expert: run no encoder (frames, segmentation and goal only).
    #[arg(long, conflicts_with_all = ["encoder", "weights"])]
    pub no_encoder: bool,
    /// The arithmetic of the dense layers (`--encoder`, `--compare` and `--policy`): bf16 runs
    /// them on the CPU's AMX units, ~2× faster; tokens and action chunks stay within bf16
    /// tolerance (~2e-3 and ~4e-3 relative) of the fp32 ones the policy was trained on.
    #[arg(long, value_enum, default_value = "f32")]
    pub precision: PrecisionArg,
    /// Also write each episode's trace (JSON lines, the `taxonomy` command's input).
    #[arg(long)]
    pub traces: Option<PathBuf>,
    /// At each re-plan, ask the motion planner (in its own env, set to the episode's state)
    /// what it would do, and log its actions and TCP path beside the policy's chunk and
    /// their divergence (`counterfactual/…`); the episode runs exactly as without it.
    #[arg(long)]
    pub counterfactual: bool,
    /// Also stream the episodes live into Rerun's web viewer, served from this machine on
    /// --port (the page; gRPC on the next port) for a browser here or over `ssh -L`; it
    /// keeps serving after the last episode until Ctrl-C. The .rrd file is written as well.
    #[arg(long)]
    pub serve: bool,
    /// The web viewer's HTTP port (`--serve`).
    #[arg(long, default_value_t = 9090, requires = "serve")]
    pub port: u16,
    /// Listen on every interface instead of this machine only (`--serve`).
    #[arg(long, requires = "serve")]
    pub public: bool,
    /// More encoders on the same frames, each under `compare/{encoder}/…` (e.g.
    /// `--compare spot,dino-cls`); their weights come from --weights.
    #[arg(long, value_enum, value_delimiter = ',')]
    pub compare: Vec<EncoderArg>,
    /// With SPOT: also each slot's soft mask as its own overlay (`world/cameras/{cam}/slots/k`).
    #[arg(long)]
    pub soft_masks: bool,
    /// With a policy: also the attention of each head of the last block, beside the mean
    /// over heads (`policy/attention_heads/{h}/…`).
    #[arg(long)]
    pub attention_heads: bool,
    /// Failure-taxonomy thresholds (default: assets/config/taxonomy.toml).
    #[arg(long)]
    pub taxonomy_config: Option<PathBuf>,
}

pub fn run(args: &RecordArgs) -> Result<ExitCode> {
    // The trajectories go beside the recording (`<out>.h5` + `.json`): an --out with one of
    // those extensions would be overwritten by them.
    if args
        .out
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("h5") || e.eq_ignore_ascii_case("json"))
    {
        bail!(
            "--out {}: the recording is a .rrd file and its trajectories are written beside it as .h5 + .json, \
             which would overwrite it; pass --out {}",
            args.out.display(),
            args.out.with_extension("rrd").display()
        );
    }
    if let Some(t) = &args.traces {
        let taken = [
            args.out.clone(),
            args.out.with_extension("h5"),
            args.out.with_extension("json"),
        ];
        if taken.iter().any(|p| p == t) {
            bail!(
                "--traces {}: that is the recording or one of its trajectory files (.h5/.json beside --out); pass another file, e.g. {}",
                t.display(),
                args.out.with_extension("traces.jsonl").display()
            );
        }
    }
    // Fail on the numbers, the output paths, the config and the checkpoint before paying for
    // the simulator.
    args.sim.check()?;
    if args.episodes == 0 || args.max_steps == 0 {
        bail!("--episodes and --max-steps must be at least 1");
    }
    if args
        .seed
        .checked_add(u64::from(args.episodes))
        .is_none_or(|end| end > 1 << 32)
    {
        bail!(
            "--seed {} with {} episodes: ManiSkill's seeds are below 2^32 (4294967296)",
            args.seed,
            args.episodes
        );
    }
    let file = RrdFile::create(&args.out)?;
    let thresholds = crate::session::thresholds(args.taxonomy_config.as_deref())?;
    // No policy given: the bundled one, unless other encoder weights were asked for (its
    // tokens are spot-small's); then the motion planner.
    let other_encoder = args.weights.is_some()
        || args.no_encoder
        || args
            .encoder
            .is_some_and(|e| EncoderKind::from(e) != EncoderKind::SpotSmall);
    let policy = match &args.policy {
        Some(p) => p.clone(),
        None if other_encoder => PolicySource::Expert,
        None => crate::session::default_policy(args.sim.env)?,
    };
    let opened = match &policy {
        PolicySource::Expert => None,
        PolicySource::Checkpoint(dir) => Some(crate::session::open_policy(
            dir,
            args.goal.map(Into::into),
            args.sim.env,
            args.control.replan_every,
            args.encoder.map(Into::into),
            args.weights.as_deref(),
        )?),
    };
    let (ckpt, policy_encoder) = match opened {
        Some((c, e)) => (Some(c), Some(e)),
        None => (None, None),
    };
    let encoder_choice = match (policy_encoder, args.encoder, &args.weights) {
        (Some(e), _, _) => Some(e),
        (None, Some(kind), Some(w)) => Some((kind.into(), w.clone())),
        (None, Some(kind), None) => match crate::assets::default_weights(kind.into()) {
            Some(w) => Some((kind.into(), w)),
            None => bail!("--encoder needs --weights (the encoder's checkpoint)"),
        },
        (None, None, Some(_)) if args.compare.is_empty() => {
            bail!("--weights needs --encoder (or --compare)")
        }
        (None, None, Some(_)) => None,
        (None, None, None) if args.no_encoder => None,
        (None, None, None) => Some((EncoderKind::SpotSmall, crate::assets::encoder_weights())),
    };
    // Say what runs: the defaults pick models the user did not name.
    let precision: slotscope_core::encoders::Precision = args.precision.into();
    eprintln!(
        "policy: {}{} · encoder: {}{}",
        match &policy {
            PolicySource::Expert => "expert (motion planner)".to_owned(),
            PolicySource::Checkpoint(d) => crate::assets::shown(d),
        },
        if args.policy.is_none() {
            " (default)"
        } else {
            ""
        },
        match &encoder_choice {
            Some((kind, w)) if w.as_os_str().is_empty() => format!("{kind} (no weights)"),
            Some((kind, w)) => format!("{kind} ({})", crate::assets::shown(w)),
            None => "none".into(),
        },
        match precision {
            slotscope_core::encoders::Precision::Bf16 => " · dense layers in bf16",
            slotscope_core::encoders::Precision::F32 => "",
        }
    );
    let encoder = match &encoder_choice {
        Some((kind, w)) => Some(at_precision(
            crate::tokens::load_encoder(*kind, w, &candle_core::Device::Cpu)?,
            precision,
        )?),
        None => None,
    };
    let compare = crate::tokens::load_compare(&args.compare, args.weights.as_deref())?
        .into_iter()
        .map(|e| at_precision(e, precision))
        .collect::<Result<Vec<_>>>()?;
    let calibration = crate::session::calibration(args.control.calibration.as_deref())?;
    let mut agent = match (&ckpt, &encoder) {
        (Some(c), Some(enc)) => Some(Agent::load(
            c,
            enc,
            args.control.replan_every,
            calibration.clone(),
        )?),
        _ => None,
    };
    let mut traces = match &args.traces {
        Some(p) => Some(std::io::BufWriter::new(
            std::fs::File::create(p)
                .with_context(|| format!("cannot write --traces {}", p.display()))?,
        )),
        None => None,
    };
    let interrupted = crate::term::on_interrupt()?;
    let mut live = match args.serve {
        true => {
            let web = crate::recording::WebViewer::new(args.port, args.public)?;
            let served = web.spawn_live(&crate::sim::python::rerun_exe())?;
            eprintln!("serving live at {}", web.url());
            Some((web, served))
        }
        false => None,
    };

    let bar = crate::term::bar(args.episodes as u64, "episodes");
    bar.set_message("starting the simulator");
    bar.enable_steady_tick(std::time::Duration::from_millis(200));
    let mut config = SimConfig::new(args.sim.env);
    config.resolution = args.sim.resolution;
    config.show_goal = !args.sim.hide_goal;
    config.max_episode_steps = args.max_steps.max(1);
    let mut sim = Sim::new(config)?;
    // Every episode also in ManiSkill's trajectory format, for `slotscope replay`.
    let trajectories = TrajectoryWriter::create(
        &args.out.with_extension(""),
        args.sim.env,
        args.max_steps,
        "slotscope record",
    )?;

    let run_id = format!(
        "{:x}",
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)?
            .as_millis()
    );
    let start = Instant::now();
    let mut rows = Vec::new();
    for i in 0..args.episodes {
        let seed = args.seed + i as u64;
        bar.set_message(format!("seed {seed}: planning"));
        let ctx = EpisodeContext {
            file: &file,
            args,
            run_id: &run_id,
            bar: &bar,
            interrupted: &interrupted,
            thresholds: &thresholds,
            encoder: encoder.as_ref(),
            trajectories: &trajectories,
            calibration: &calibration,
            compare: &compare,
            live: live.as_ref().map(|(_, s)| s),
        };
        let (row, trace) = record_episode(&mut sim, &ctx, agent.as_mut(), seed, i as u64)?;
        if let Some(w) = traces.as_mut() {
            serde_json::to_writer(&mut *w, &trace)?;
            w.write_all(b"\n")?;
            w.flush()?;
        }
        bar.inc(1);
        // Printed even when stderr is not a terminal (where the bar itself is hidden).
        bar.suspend(|| eprintln!("seed {seed}: {}", row.note));
        let stop = row.note.starts_with("interrupted");
        rows.push(row);
        if stop {
            break;
        }
    }
    bar.finish_and_clear();
    let wall = start.elapsed();
    file.flush()?;
    drop(file); // the footer is written here
    println!("{}", episodes_table(&rows, wall));
    println!(
        "recording: {} (trajectories for `slotscope replay`: {})",
        args.out.display(),
        args.out.with_extension("h5").display()
    );
    if interrupted.load(Ordering::SeqCst) {
        eprintln!(
            "interrupted: the {} finished episode(s) above are in {}",
            rows.len().saturating_sub(1),
            args.out.display()
        );
        return Ok(ExitCode::from(EXIT_INTERRUPTED));
    }
    if let Some((web, served)) = live.as_mut() {
        println!("still serving at {} (Ctrl-C stops)", web.url());
        served.wait(&interrupted)?;
    }
    Ok(ExitCode::SUCCESS)
}

/// What every episode of a run shares.
struct EpisodeContext<'a> {
    file: &'a RrdFile,
    args: &'a RecordArgs,
    run_id: &'a str,
    bar: &'a ProgressBar,
    interrupted: &'a AtomicBool,
    thresholds: &'a Thresholds,
    encoder: Option<&'a slotscope_core::encoders::Encoder>,
    trajectories: &'a TrajectoryWriter,
    calibration: &'a slotscope_core::policy::goal::ApproxCalibration,
    compare: &'a [slotscope_core::encoders::Encoder],
    /// `--serve`: the web viewer every episode also streams into.
    live: Option<&'a crate::recording::ServedViewer>,
}

fn record_episode(
    sim: &mut Sim,
    ctx: &EpisodeContext,
    agent: Option<&mut Agent>,
    seed: u64,
    index: u64,
) -> Result<(EpisodeRow, EpisodeTrace)> {
    let EpisodeContext {
        file,
        args,
        run_id,
        bar,
        interrupted,
        thresholds,
        encoder,
        trajectories,
        ..
    } = *ctx;
    let (actor, policy_name) = match agent {
        Some(a) => {
            let name = format!("policy {}", a.name);
            (Some(Actor::Policy(a)), name)
        }
        None => (
            sim::plan_expert(args.sim.env, seed)?.map(Actor::Plan),
            "expert".to_owned(),
        ),
    };
    let info = EpisodeInfo {
        env_id: args.sim.env.to_string(),
        seed,
        policy: policy_name.clone(),
        segmentation: sim.segmentation().clone(),
        cameras: sim.camera_names().to_vec(),
        encoder: encoder.map(|e| e.kind().id().to_owned()),
        compare: ctx
            .compare
            .iter()
            .map(|e| e.kind().id().to_owned())
            .collect(),
        with_policy: matches!(actor, Some(Actor::Policy(_))),
        counterfactual: args.counterfactual && matches!(actor, Some(Actor::Policy(_))),
        robot_meshes: sim.robot_meshes().to_vec(),
    };
    let (sinks, batching) = crate::recording::file_and_live(file, ctx.live);
    let mut log = EpisodeLog::begin_with(sinks, &info, index, run_id, batching)?
        .with_calibration(ctx.calibration.clone())
        .with_soft_masks(args.soft_masks)
        .with_attention_heads(args.attention_heads);
    let Some(actor) = actor else {
        let obs = sim.reset(seed)?;
        log.log_step(0, &obs, None)?;
        let outcome = Outcome::Failure {
            steps: 0,
            reason: "the motion planner found no solution".into(),
        };
        log.end(0, &outcome, None, None)?;
        let row = EpisodeRow {
            seed,
            steps: 0,
            success: false,
            note: outcome.text(),
        };
        return Ok((row, EpisodeTrace::new(seed)));
    };
    let lp = Loop {
        encoder,
        compare: ctx.compare,
        encode_every_step: true,
        max_steps: args.max_steps,
        interrupted,
        counterfactual: args.counterfactual,
    };
    let done = run_episode(
        sim,
        actor,
        seed,
        &lp,
        Some(&mut log),
        |step, _| {
            bar.set_message(format!("seed {seed}: step {step}"));
            file.check_space()
        },
        &mut crate::rollout::no_frames,
    )?;
    let step = done.steps;
    let v = done.verdict(thresholds, Some(&format!("--max-steps {}", args.max_steps)))?;
    v.end_log(log, step)?;
    let (verdict, outcome) = (v.classification, v.outcome);
    file.flush()?;
    if done.end != End::Interrupted {
        trajectories.add(
            sim,
            seed,
            &serde_json::json!({
                "policy": policy_name,
                "label": verdict.as_ref().map(|c| c.label.name()),
                "deciding_step": verdict.as_ref().and_then(|c| c.deciding_step),
                "outcome": outcome.text(),
            }),
        )?;
    }
    Ok((
        EpisodeRow {
            seed,
            steps: step,
            success: done.success,
            note: outcome.text(),
        },
        done.trace,
    ))
}

fn at_precision(
    e: slotscope_core::encoders::Encoder,
    p: slotscope_core::encoders::Precision,
) -> Result<slotscope_core::encoders::Encoder> {
    e.with_precision(p)
        .map_err(|e| anyhow::anyhow!("{}", slotscope_core::encoders::plain_error(e)))
}
