//! `slotscope study PLAN.toml`: runs a grid of arms (encoder × goal mode × env × training
//! seed) under one budget — features → train → checkpoint sweep → stability blocks per arm —
//! and writes `report.md`, `report.json` and the figures. Each stage is this binary run as a
//! child process (`features`, `train`, `eval`), each resumable on its own, so a killed study
//! continues where it stopped: a stage whose result is complete is skipped, a half-done one
//! resumes (`train --resume`, eval's `episodes.jsonl`). `--shard I/N` runs every N-th arm for
//! many machines (docs/study/slurm.sh); a last run with `--report` joins them.

mod figures;
mod join;
mod plan;
mod report;

use crate::args::Interrupted;
use crate::session::{run_finished, run_started};
use anyhow::{bail, Context, Result};
use clap::Args;
use plan::{Arm, Plan};
use slotscope_core::encoders::EncoderKind;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

#[derive(Args, Debug)]
pub struct StudyArgs {
    /// The plan (docs/study/*.toml).
    pub plan: PathBuf,
    /// Study folder: features/, arms/<arm>/{run, eval, logs}, report.md, report.json, *.png.
    /// Default: runs/study/<plan file stem>.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Run only every N-th arm from the I-th (`I/N`, I from 0): one machine of N.
    #[arg(long)]
    pub shard: Option<String>,
    /// Run only the arms of these names (repeatable; with `--shard`, shard what is left):
    /// re-run one arm, or the cheap arms first. The report still lists every arm.
    #[arg(long = "arm", value_name = "NAME")]
    pub arms: Vec<String>,
    /// Only join what the arms' folders hold into the report and figures (after the shards).
    #[arg(long)]
    pub report: bool,
    /// With --report: a report.json this plan wrote in another checkout (another machine's,
    /// or a folder since lost); each arm not finished here is taken from it where it is
    /// finished there, and named under the table. Repeatable; each `--report` merges anew
    /// (the folder keeps no merged arm), so give it again on every later `--report`.
    #[arg(long, value_name = "REPORT_JSON", requires = "report")]
    pub merge: Vec<PathBuf>,
    /// `eval --workers` for this run (default: the plan's `workers`): episodes in parallel
    /// processes; the scores do not depend on it.
    #[arg(long, value_name = "N")]
    pub workers: Option<usize>,
    /// PLAN is a join file (docs/study/report.toml): gather arms of several studies from their
    /// report.json files into `<stem>.md`, `<stem>.json` and `<stem>/*.png` beside it (or in
    /// --out), pooled over training seeds.
    #[arg(long, conflicts_with_all = ["shard", "arms", "report", "workers"])]
    pub join: bool,
}

pub fn run(args: &StudyArgs) -> Result<()> {
    if args.join {
        return join::run(&args.plan, args.out.as_deref());
    }
    let mut plan = Plan::load(&args.plan)?;
    if let Some(w) = args.workers {
        if w == 0 {
            bail!("--workers {w}: give at least 1 (episodes in parallel processes)");
        }
        plan.budget.workers = w;
    }
    if !args.report {
        plan.check_trained_in(&args.plan)?;
    }
    let out = match &args.out {
        Some(o) => o.clone(),
        None => crate::assets::path("runs/study").join(
            args.plan
                .file_stem()
                .context("the plan needs a file name")?,
        ),
    };
    // The arms to run, checked before anything is written.
    let mut arms: Vec<&Arm> = plan.arms.iter().collect();
    if !args.arms.is_empty() {
        if let Some(bad) = args
            .arms
            .iter()
            .find(|n| !arms.iter().any(|a| &a.name == *n))
        {
            let names: Vec<&str> = arms.iter().map(|a| a.name.as_str()).collect();
            bail!(
                "--arm {bad}: {} has no such arm (its arms: {})",
                args.plan.display(),
                names.join(", ")
            );
        }
        arms.retain(|a| args.arms.contains(&a.name));
    }
    if let Some(s) = &args.shard {
        let (i, n) = crate::args::parse_shard(s)?;
        arms = arms.into_iter().skip(i).step_by(n).collect();
    }
    let others = args
        .merge
        .iter()
        .map(|f| Ok((f, report::read_other(&plan, &args.plan, f)?)))
        .collect::<Result<Vec<_>>>()?;
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let kept = out.join("plan.toml");
    if kept.is_file() {
        plan.check_same_study(&args.plan, &Plan::load(&kept)?, &out)?;
    }
    crate::files::write_bytes(&kept, toml::to_string(&plan)?)?;
    if !args.report {
        let interrupted = crate::term::on_interrupt()?;
        let bar = crate::term::bar(3 * arms.len() as u64, "stages");
        for arm in &arms {
            if interrupted.load(std::sync::atomic::Ordering::SeqCst) {
                return Err(Interrupted(
                    "interrupted: run the same command again to continue".into(),
                )
                .into());
            }
            run_arm(&plan, arm, &out, &bar, &interrupted)?;
            crate::fault::point("study:arm-done");
        }
        bar.finish_and_clear();
        if args.shard.is_some() || !args.arms.is_empty() {
            let what: Vec<&str> = arms.iter().map(|a| a.name.as_str()).collect();
            eprintln!(
                "study: {} done (shard {}); after every shard and arm, `slotscope study {} --out {} --report`",
                what.join(", "),
                args.shard.as_deref().unwrap_or("all"),
                args.plan.display(),
                out.display()
            );
            return Ok(());
        }
    }
    let mut rows = report::collect(&plan, &out)?;
    let mut merged = Vec::new();
    for (from, theirs) in &others {
        merged.extend(report::take_finished(&mut rows, theirs, from));
    }
    report::write(&plan, &rows, &merged, &out)?;
    figures::write(
        &plan.name,
        &rows,
        &out.join("success.png"),
        &out.join("taxonomy.png"),
    )?;
    println!("{}", report::table(&rows));
    println!(
        "study: {} (report.md, report.json, success.png, taxonomy.png)",
        out.display()
    );
    Ok(())
}

/// Where an arm's stages write.
pub struct ArmDirs {
    pub features: PathBuf,
    pub run: PathBuf,
    pub eval: PathBuf,
    pub logs: PathBuf,
}

impl ArmDirs {
    pub fn of(arm: &Arm, out: &Path) -> ArmDirs {
        let dir = out.join("arms").join(&arm.name);
        ArmDirs {
            // Features do not depend on the goal mode or the seed: arms share them.
            features: out.join("features").join(&arm.env).join(&arm.encoder),
            run: dir.join("run"),
            eval: dir.join("eval"),
            logs: dir.join("logs"),
        }
    }
}

fn run_arm(
    plan: &Plan,
    arm: &Arm,
    out: &Path,
    bar: &indicatif::ProgressBar,
    stop: &AtomicBool,
) -> Result<()> {
    let d = ArmDirs::of(arm, out);
    std::fs::create_dir_all(&d.logs)?;
    let b = &plan.budget;
    let s = |p: &Path| p.to_string_lossy().into_owned();

    if let Some(dir) = &plan.trained_in {
        bar.set_message(format!("{}: linking its run", arm.name));
        link_run(
            arm,
            &dir.join("arms").join(&arm.name).join("run"),
            &d.run,
            b.epochs,
        )?;
        bar.inc(2);
    } else {
        features_and_train(plan, arm, &d, bar, stop)?;
    }

    bar.set_message(format!("{}: eval", arm.name));
    if report::eval_done(&d.eval, b.blocks) {
        skipped(arm, "eval");
    } else {
        let mut a: Vec<String> = ["eval", "--sweep"].map(String::from).to_vec();
        a.push(s(&d.run));
        for (k, v) in [
            ("--env", arm.env.clone()),
            ("--sweep-episodes", b.sweep_episodes.to_string()),
            ("--runs", b.blocks.to_string()),
            ("--episodes", b.block_episodes.to_string()),
            ("--max-steps", b.max_steps.to_string()),
            ("--workers", b.workers.to_string()),
            ("--out", s(&d.eval)),
        ] {
            a.extend([k.to_owned(), v]);
        }
        stage(arm, "eval", &a, &d.logs, stop)?;
    }
    bar.inc(1);
    Ok(())
}

/// The features and train stages of an arm trained by this study.
fn features_and_train(
    plan: &Plan,
    arm: &Arm,
    d: &ArmDirs,
    bar: &indicatif::ProgressBar,
    stop: &AtomicBool,
) -> Result<()> {
    let kind = arm.kind()?;
    let b = &plan.budget;
    let s = |p: &Path| p.to_string_lossy().into_owned();
    bar.set_message(format!("{}: features", arm.name));
    if run_finished(&d.run, b.epochs) && !features_done(&d.features, b.demos) {
        // Only training reads the features: a trained run (one carried to a new machine by
        // scripts/carry.sh) goes to its evaluation without demos or renders.
        eprintln!(
            "study: {}: features not made: its run is trained (train done earlier, kept)",
            arm.name
        );
        bar.inc(2);
        return Ok(());
    }
    if features_done(&d.features, b.demos) {
        skipped(arm, "features");
    } else {
        let mut a: Vec<String> = vec!["features".into(), "--env".into(), arm.env.clone()];
        a.extend(["--encoder".into(), arm.encoder.clone()]);
        a.extend([
            "--limit".into(),
            b.demos.to_string(),
            "--out".into(),
            s(&d.features),
        ]);
        if kind == EncoderKind::State {
            a.extend(["--demos".into(), s(&plan.demos[&arm.env])]);
        } else {
            a.extend(["--frames".into(), s(&plan.frames[&arm.env])]);
            let w = plan
                .weights
                .clone()
                .or_else(|| crate::assets::default_weights(kind))
                .with_context(|| format!("arm {}: the plan needs weights = FILE", arm.name))?;
            a.extend(["--weights".into(), s(&w)]);
        }
        stage(arm, "features", &a, &d.logs, stop)?;
        // `features --limit N` takes what there is: an arm on fewer demos breaks the budget.
        if !features_done(&d.features, b.demos) {
            let source = match kind {
                EncoderKind::State => plan.demos[&arm.env].display().to_string(),
                _ => plan.frames[&arm.env].display().to_string(),
            };
            bail!(
                "arm {}: {source} holds fewer than the budget's {} demos: make more (`slotscope demos`, then `slotscope frames` for pixel arms) or lower the budget's `demos`",
                arm.name,
                b.demos
            );
        }
    }
    bar.inc(1);

    bar.set_message(format!("{}: train", arm.name));
    if run_finished(&d.run, b.epochs) {
        skipped(arm, "train");
    } else {
        let mut a: Vec<String> = ["train", "--features"].map(String::from).to_vec();
        a.push(s(&d.features));
        for (k, v) in [
            ("--goal", arm.goal.clone()),
            ("--config", b.preset.clone()),
            ("--epochs", b.epochs.to_string()),
            ("--save-every", b.save_every.to_string()),
            (
                "--batch-size",
                arm.batch_size.unwrap_or(b.batch_size).to_string(),
            ),
            ("--lr", b.lr.to_string()),
            ("--seed", arm.seed.to_string()),
            ("--normalize-tokens", b.normalize_tokens.clone()),
            ("--out", s(&d.run)),
        ] {
            a.extend([k.to_owned(), v]);
        }
        if run_started(&d.run) {
            a.push("--resume".into());
        }
        stage(arm, "train", &a, &d.logs, stop)?;
    }
    bar.inc(1);
    Ok(())
}

/// `trained_in`: the other study's finished run, hard-linked in as this arm's `run/` (copied
/// where a link cannot be made), without its resume snapshots. A run linked earlier is kept.
fn link_run(arm: &Arm, from: &Path, to: &Path, epochs: u32) -> Result<()> {
    if run_finished(to, epochs) {
        eprintln!(
            "study: {}: features and train done in {}, linked in earlier",
            arm.name,
            from.display()
        );
        return Ok(());
    }
    if !run_finished(from, epochs) {
        bail!(
            "arm {}: {} has no finished run (ckpt_{epochs:04}): finish it in its own study first (`slotscope study PLAN --arm {}`)",
            arm.name,
            from.display(),
            arm.name
        );
    }
    fn link_tree(from: &Path, to: &Path) -> Result<()> {
        for e in
            std::fs::read_dir(from).with_context(|| format!("cannot read {}", from.display()))?
        {
            let e = e?;
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with('.') || name.starts_with(crate::session::SNAPSHOT_PREFIX) {
                continue;
            }
            let (src, dst) = (e.path(), to.join(&name));
            if e.file_type()?.is_dir() {
                std::fs::create_dir_all(&dst)?;
                link_tree(&src, &dst)?;
            } else if std::fs::hard_link(&src, &dst).is_err() {
                std::fs::copy(&src, &dst).with_context(|| {
                    format!("cannot copy {} to {}", src.display(), dst.display())
                })?;
            }
        }
        Ok(())
    }
    crate::files::write_dir_atomic(to, |tmp| link_tree(from, tmp))?;
    eprintln!(
        "study: {}: features and train done in {}, linked in",
        arm.name,
        from.display()
    );
    Ok(())
}

fn skipped(arm: &Arm, stage: &str) {
    eprintln!("study: {}: {stage} done earlier, kept", arm.name);
}

/// `features.json` written over exactly the budget's demos.
fn features_done(dir: &Path, demos: usize) -> bool {
    std::fs::read_to_string(dir.join("features.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|m| m["demos"].as_array().map(|a| a.len() == demos))
        .unwrap_or(false)
}

/// Runs this binary with `args`, its output into `logs/<stage>.log`; the seconds it takes are
/// added to `logs/seconds.json` each minute and at its end (so a resumed stage's time is its
/// parts' sum, and a study killed mid-stage — a session's end — loses at most a minute of it).
/// On `stop` (the study's Ctrl-C or SIGTERM, which a `kill` of the study alone does not
/// send its stage) the stage gets SIGTERM too and ends as on its own Ctrl-C (an eval after
/// its episode, a train at its last snapshot), and so does the study, instead of running
/// the stage on for an hour.
fn stage(arm: &Arm, name: &str, args: &[String], logs: &Path, stop: &AtomicBool) -> Result<()> {
    let log_path = logs.join(format!("{name}.log"));
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("cannot write {}", log_path.display()))?;
    eprintln!("study: {}: {name} (log: {})", arm.name, log_path.display());
    let mut cmd = Command::new(std::env::current_exe()?);
    let mut child = crate::child::dies_with_parent(&mut cmd)
        .args(args)
        .stdout(log.try_clone()?)
        .stderr(log)
        .spawn()
        .with_context(|| format!("cannot start slotscope {name}"))?;
    let mut counted = Instant::now();
    let mut stopping = false;
    let status = loop {
        if let Some(status) = child.try_wait()? {
            break status;
        }
        if !stopping && stop.load(Ordering::SeqCst) {
            stopping = true;
            crate::child::terminate(&child);
        }
        std::thread::sleep(std::time::Duration::from_millis(200));
        if counted.elapsed().as_secs() >= 60 {
            report::add_seconds(logs, name, counted.elapsed().as_secs_f64())?;
            counted = Instant::now();
        }
    };
    report::add_seconds(logs, name, counted.elapsed().as_secs_f64())?;
    if stopping {
        return Err(Interrupted(format!(
            "interrupted in arm {}'s {name}: run the same command again to continue",
            arm.name
        ))
        .into());
    }
    if !status.success() {
        let text = std::fs::read_to_string(&log_path).unwrap_or_default();
        let tail: Vec<&str> = text.lines().rev().take(6).collect();
        let tail: Vec<&str> = tail.into_iter().rev().collect();
        bail!(
            "arm {}: `slotscope {}` failed ({status}); its log {} ends:\n{}\n(fix it and run the study again: finished stages are kept)",
            arm.name,
            args.join(" "),
            log_path.display(),
            tail.join("\n")
        );
    }
    Ok(())
}
