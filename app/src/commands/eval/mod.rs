//! `slotscope eval`: the paper's held-out protocol. A sweep of a run's checkpoints on one
//! block of held-out seeds, then stability runs of the best on the disjoint blocks after it
//! (or the runs of one `--policy` checkpoint). `--shard I/N` runs a part of every block and
//! `slotscope merge` joins the parts; `--workers N` does both on this machine.

mod report;
mod resume;
mod run;
mod workers;

pub use report::{merge_reports, Block, BlockReport, Report, Settings};

use crate::args::{parse_shard, EXIT_INTERRUPTED};
use crate::args::{ControlArgs, EncoderArg, GoalArg};
use crate::recording::RrdFile;
use crate::session::{check_run_matches, policy_encoder, CheckpointInfo};
use crate::sim::EnvId;
use anyhow::{bail, Context, Result};
use clap::Args;
use slotscope_core::evaluation::held_out_block;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Args, Debug, Clone)]
pub struct EvalArgs {
    /// One checkpoint folder (`runs/NAME/ckpt_0200`). Default (without --sweep): the bundled
    /// PickCube-v1 policy, assets/models/pickcube-policy.
    #[arg(long, conflicts_with = "sweep")]
    pub policy: Option<PathBuf>,
    /// Every ckpt_* of a run folder against --sweep-episodes seeds; the best then gets the
    /// --runs stability runs on the seed blocks after them.
    #[arg(long)]
    pub sweep: Option<PathBuf>,
    #[arg(long, default_value_t = 200)]
    pub sweep_episodes: u64,
    /// Independent runs of the (best) checkpoint on disjoint seed blocks; mean ± std reported.
    /// Default: 1 with --policy, 3 with --sweep.
    #[arg(long)]
    pub runs: Option<u64>,
    /// Episodes per run.
    #[arg(long, default_value_t = 300)]
    pub episodes: u64,
    /// The first evaluation seed (held-out seeds start at 10000; training seeds are refused).
    #[arg(long, default_value_t = 10000)]
    pub first_seed: u64,
    #[arg(long, value_enum, default_value = "PickCube-v1")]
    pub env: EnvId,
    /// The run's encoder (default, from run.json), checked.
    #[arg(long, value_enum)]
    pub encoder: Option<EncoderArg>,
    /// The encoder's checkpoint (default: the one the run's features were made with).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// The goal mode the checkpoint must have been trained with (checked).
    #[arg(long, value_enum)]
    pub goal: Option<GoalArg>,
    #[command(flatten)]
    pub control: ControlArgs,
    #[arg(long, default_value_t = 200)]
    pub max_steps: u32,
    /// Run only shard I of N (`I/N`, I from 0) of every seed block; join with `slotscope merge`.
    #[arg(long)]
    pub shard: Option<String>,
    /// Run N shards as child processes on this machine (one simulator each) and merge them.
    #[arg(long, default_value_t = 1)]
    pub workers: usize,
    /// Report folder: report.md, report.json, episodes.jsonl, failures.rrd.
    #[arg(long, default_value = "recordings/eval")]
    pub out: PathBuf,
    /// Failure-taxonomy thresholds (default: assets/config/taxonomy.toml).
    #[arg(long)]
    pub taxonomy_config: Option<PathBuf>,
    /// In failures.rrd, the expert's counterfactual at every re-plan (see `record
    /// --counterfactual`): the motion planner runs at each prediction of every episode,
    /// so a block costs several times more; the results are the same.
    #[arg(long)]
    pub counterfactual: bool,
    /// Start over in --out instead of resuming: by default the episodes an earlier run with
    /// the same settings finished there (`episodes.jsonl`) are kept and not run again.
    #[arg(long)]
    pub restart: bool,
    /// Internal (`--workers`): run the blocks of this plan file.
    #[arg(long, hide = true)]
    pub plan: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct MergeArgs {
    /// `eval --shard` report folders.
    #[arg(required = true)]
    pub shards: Vec<PathBuf>,
    #[arg(long)]
    pub out: PathBuf,
}

/// What a phase hands to its executor (in this process or in worker processes).
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct Plan {
    pub settings: Settings,
    pub blocks: Vec<Block>,
    /// The run id of the process that hands the plan to `--workers`: they record under it,
    /// so that the lines that process writes for them name the run of their recordings.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub run: Option<String>,
}

/// The checkpoints of a run folder, in epoch order.
fn run_checkpoints(run: &Path) -> Result<Vec<PathBuf>> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(run)
        .with_context(|| format!("cannot read --sweep {}", run.display()))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with("ckpt_"))
                && p.join("model.safetensors").is_file()
        })
        .collect();
    out.sort();
    if out.is_empty() {
        bail!(
            "--sweep {}: no ckpt_*/model.safetensors (a `slotscope train --out` folder has them)",
            run.display()
        );
    }
    Ok(out)
}

/// Counts and the seed range, checked before anything is loaded or written: no empty
/// block, no zero step limit, every seed below 2³² (ManiSkill seeds numpy's RNG with it).
fn check_counts(args: &EvalArgs) -> Result<()> {
    let runs = args.runs.unwrap_or(1);
    for (flag, v) in [
        ("--episodes", args.episodes),
        ("--runs", runs),
        ("--max-steps", u64::from(args.max_steps)),
    ] {
        if v == 0 {
            bail!("{flag} 0: must be at least 1");
        }
    }
    if args.sweep.is_some() && args.sweep_episodes == 0 {
        bail!("--sweep-episodes 0: must be at least 1");
    }
    let sweep = if args.sweep.is_some() {
        args.sweep_episodes
    } else {
        0
    };
    let last = args
        .episodes
        .checked_mul(runs)
        .and_then(|n| n.checked_add(sweep))
        .and_then(|n| n.checked_add(args.first_seed))
        .filter(|&end| end <= 1 << 32);
    if last.is_none() {
        bail!(
            "--first-seed {} with {} episodes: the seeds must stay below 2^32 (4294967296); choose a smaller --first-seed or fewer episodes",
            args.first_seed,
            sweep.saturating_add(args.episodes.saturating_mul(runs))
        );
    }
    // More workers than episodes, or than the machine can start, only costs.
    let episodes = sweep.saturating_add(args.episodes.saturating_mul(runs));
    if args.workers as u64 > episodes.max(1) || args.workers > 256 {
        bail!(
            "--workers {}: at most one per episode ({episodes}) and 256 (one simulator each; one per core is best)",
            args.workers
        );
    }
    Ok(())
}

pub fn run(args: &EvalArgs) -> Result<ExitCode> {
    if let Some(plan) = &args.plan {
        return run::child(plan, args);
    }
    let shard = args.shard.as_deref().map(parse_shard).transpose()?;
    if shard.is_some() && args.workers > 1 {
        bail!("--shard and --workers exclude each other: --workers N runs the N shards itself");
    }
    if args.workers == 0 {
        bail!("--workers must be at least 1");
    }
    check_counts(args)?;
    let ckpt_dirs = match (&args.policy, &args.sweep) {
        (Some(p), None) => vec![p.clone()],
        (None, Some(run)) => run_checkpoints(run)?,
        (None, None) if args.env == crate::sim::EnvId::PickCube => {
            crate::assets::verify()?;
            vec![crate::assets::policy_checkpoint()]
        }
        (None, None) => bail!(
            "no bundled policy for {}: give --policy CKPT or --sweep RUN",
            args.env
        ),
        _ => bail!("give --policy CKPT or --sweep RUN"),
    };
    let ckpts: Vec<CheckpointInfo> = ckpt_dirs
        .iter()
        .map(|d| CheckpointInfo::open(d))
        .collect::<Result<_>>()?;
    let first = &ckpts[0];
    for c in &ckpts {
        check_run_matches(
            c,
            args.goal.map(Into::into),
            args.env,
            args.control.replan_every,
        )?;
    }
    let (kind, weights) =
        policy_encoder(first, args.encoder.map(Into::into), args.weights.as_deref())?;
    let thresholds = crate::session::thresholds(args.taxonomy_config.as_deref())?;
    let calibration = args
        .control
        .calibration
        .clone()
        .unwrap_or_else(crate::session::default_calibration);
    crate::session::load_calibration(&calibration)?;
    let settings = Settings {
        env: args.env.as_str().into(),
        encoder: kind.id().into(),
        weights: if weights.as_os_str().is_empty() {
            weights // `state`: no weights
        } else {
            std::path::absolute(&weights)?
        },
        goal: first.run.goal,
        resolution: 224,
        max_steps: args.max_steps,
        replan_every: args.control.replan_every,
        calibration: std::path::absolute(&calibration)?,
        thresholds,
    };
    let training: Vec<u64> = ckpts
        .iter()
        .flat_map(|c| c.training_seeds.iter().copied())
        .collect();
    let seeds =
        |first: u64, n: u64| held_out_block(first, n, &training).map_err(anyhow::Error::msg);
    let runs = args
        .runs
        .unwrap_or(if args.sweep.is_some() { 3 } else { 1 });
    let stability_first = if args.sweep.is_some() {
        args.first_seed + args.sweep_episodes
    } else {
        args.first_seed
    };
    // Check every block's seeds before the first episode.
    let sweep_seeds = match &args.sweep {
        Some(_) => seeds(args.first_seed, args.sweep_episodes)?,
        None => Vec::new(),
    };
    let run_seeds: Vec<Vec<u64>> = (0..runs)
        .map(|k| seeds(stability_first + k * args.episodes, args.episodes))
        .collect::<Result<_>>()?;

    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create --out {}", args.out.display()))?;
    let _lock = crate::lock::lock_dir(&args.out, "eval")?;
    let earlier = resume::open(&args.out, &settings, args.restart)?;
    if !earlier.is_empty() {
        eprintln!(
            "resuming: {} episodes an earlier run finished in {} are kept (--restart starts over)",
            earlier.len(),
            args.out.display()
        );
    }
    resume::save_settings(&args.out, &settings)?;
    let file = RrdFile::create(&args.out.join("failures.rrd"))?;
    // A recording can be in two of the files (a worker's, and the merged file of the phase
    // it finished in): the first file that has it gives it.
    let mut joined = std::collections::HashSet::new();
    for f in &earlier.failures {
        let here = std::cell::RefCell::new(std::collections::HashSet::new());
        let keep = |id: &str| {
            let keep = !joined.contains(id) && earlier.keeps_recording(id);
            if keep {
                here.borrow_mut().insert(id.to_owned());
            }
            keep
        };
        let result = file.append_rrd(f, keep);
        joined.extend(here.into_inner());
        if let Err(e) = result {
            eprintln!(
                "warning: {} could not be joined ({e:#}); it stays there",
                f.display()
            );
        }
    }
    let resumed = (!earlier.is_empty()).then(|| earlier.trajectories.clone());
    let mut exec = run::Executor::new(settings.clone(), &args.out, file, shard, resumed)?;
    exec.counterfactual = args.counterfactual;
    let mut phase = |plan: Plan| -> Result<(Vec<BlockReport>, bool)> {
        let (new, stop) = if args.workers > 1 {
            workers::run(
                &earlier.remaining(&plan),
                args.workers,
                &args.out,
                &mut exec,
            )?
        } else {
            exec.run(&plan, &earlier)?
        };
        Ok((earlier.complete(&plan, new), stop))
    };
    let mut done = Vec::new();
    let mut interrupted = false;
    let mut best = ckpts[0].dir.clone();
    if args.sweep.is_some() {
        let plan = Plan {
            settings: settings.clone(),
            blocks: ckpts
                .iter()
                .map(|c| Block {
                    name: "sweep".into(),
                    checkpoint: c.dir.clone(),
                    seeds: sweep_seeds.clone(),
                })
                .collect(),
            run: None,
        };
        let (blocks, stop) = phase(plan)?;
        done.extend(blocks);
        interrupted = stop;
        best = Report::new(settings.clone(), None, done.clone())
            .best_checkpoint
            .unwrap_or(best);
    }
    let sharded_sweep = args.sweep.is_some() && shard.is_some();
    if !interrupted && !sharded_sweep && runs > 0 {
        let plan = Plan {
            settings: settings.clone(),
            blocks: run_seeds
                .iter()
                .enumerate()
                .map(|(k, s)| Block {
                    name: format!("run {}", k + 1),
                    checkpoint: best.clone(),
                    seeds: s.clone(),
                })
                .collect(),
            run: None,
        };
        let (blocks, stop) = phase(plan)?;
        done.extend(blocks);
        interrupted = stop;
    }
    let report = Report::new(settings, shard.map(|(i, n)| format!("{i}/{n}")), done);
    exec.finish()?;
    report.write(&args.out)?;
    println!("{}", summary_table(&report));
    println!(
        "report: {} (report.md, report.json, episodes.jsonl, failures.rrd, episodes.h5/.json)",
        args.out.display()
    );
    if sharded_sweep {
        println!(
            "sweep shard done: `slotscope merge` the shards to pick the best checkpoint, then run \
             `slotscope eval --policy BEST --runs {runs} --episodes {} --first-seed {stability_first}` (sharded likewise)",
            args.episodes
        );
    }
    if interrupted {
        eprintln!("interrupted: the finished episodes are in the report");
        return Ok(ExitCode::from(EXIT_INTERRUPTED));
    }
    Ok(ExitCode::SUCCESS)
}

pub fn summary_table(r: &Report) -> String {
    let mut t = crate::term::table([
        "block",
        "checkpoint",
        "episodes",
        "trivial",
        "successes",
        "success rate",
    ]);
    for b in &r.blocks {
        let s = &b.summary;
        t.add_row([
            b.block.name.clone(),
            b.block.checkpoint.display().to_string(),
            s.episodes.to_string(),
            s.trivial.to_string(),
            format!("{}/{}", s.successes, s.counted),
            format!("{:.1} %", 100.0 * s.success_rate),
        ]);
    }
    let mut out = t.to_string();
    if let Some(b) = &r.best_checkpoint {
        out += &format!("\nbest checkpoint (sweep): {}", b.display());
    }
    if let Some(st) = &r.stability {
        out += &format!(
            "\nsuccess rate over {} run(s): {:.1} ± {:.1} %",
            st.success_rates.len(),
            100.0 * st.mean,
            100.0 * st.std
        );
    }
    out
}

/// `slotscope merge`: shard reports (and their failures.rrd) into one folder.
pub fn merge(args: &MergeArgs) -> Result<()> {
    // Merging into one of the shards would overwrite it while it is read.
    let out = std::path::absolute(&args.out)?;
    let same = |d: &Path| {
        std::fs::canonicalize(d).ok() == std::fs::canonicalize(&out).ok()
            || std::path::absolute(d).ok().as_ref() == Some(&out)
    };
    if let Some(d) = args.shards.iter().find(|d| same(d)) {
        bail!(
            "--out {} is one of the shards being merged ({}): give a new folder, e.g. --out {}-merged",
            args.out.display(),
            d.display(),
            args.out.display()
        );
    }
    let parts: Vec<Report> = args
        .shards
        .iter()
        .map(|d| Report::read(d))
        .collect::<Result<_>>()?;
    let report = merge_reports(parts)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create --out {}", args.out.display()))?;
    let file = RrdFile::create(&args.out.join("failures.rrd"))?;
    for d in &args.shards {
        file.append_rrd(&d.join("failures.rrd"), |_| true)?;
    }
    file.flush()?;
    drop(file);
    let parts: Vec<PathBuf> = args
        .shards
        .iter()
        .map(|d| d.join("episodes.h5"))
        .filter(|p| p.is_file())
        .collect();
    if !parts.is_empty() {
        crate::sim::trajectory::merge(&parts, &args.out.join("episodes"))?;
    }
    report.write(&args.out)?;
    println!("{}", summary_table(&report));
    if report.missing_seeds > 0 {
        eprintln!(
            "warning: {} seed(s) of these blocks are in none of the shards: merge every shard of the run",
            report.missing_seeds
        );
    }
    println!("merged report: {}", args.out.display());
    Ok(())
}
