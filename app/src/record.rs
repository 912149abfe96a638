//! `slotscope record`: step episodes and log them to a `.rrd` file.

use crate::cli::{PolicySource, RecordArgs, EXIT_INTERRUPTED};
use crate::recording::{EpisodeLog, Outcome, RrdFile};
use crate::sim::{self, Sim, SimConfig};
use crate::summary::{episodes_table, EpisodeRow};
use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use slotscope_core::taxonomy::{classify, EpisodeTrace, Label, Thresholds};
use slotscope_core::{Action, EpisodeInfo};
use std::io::Write;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

pub fn run(args: &RecordArgs) -> Result<ExitCode> {
    // Fail on the output paths and the config before paying for the simulator.
    let file = RrdFile::create(&args.out)?;
    let thresholds = crate::taxonomy::load_thresholds(
        args.taxonomy_config
            .as_deref()
            .unwrap_or(&crate::taxonomy::default_config()),
    )?;
    let encoder = match (&args.encoder, &args.weights) {
        (Some(kind), Some(w)) => Some(crate::encode::load_encoder(
            (*kind).into(),
            w,
            &candle_core::Device::Cpu,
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
    let interrupted = Arc::new(AtomicBool::new(false));
    {
        let flag = interrupted.clone();
        ctrlc::set_handler(move || flag.store(true, Ordering::SeqCst))
            .context("installing the Ctrl-C handler")?;
    }

    let bar = ProgressBar::new(args.episodes as u64).with_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} episodes  {msg}",
        )
        .unwrap(),
    );
    bar.set_message("starting the simulator");
    bar.enable_steady_tick(std::time::Duration::from_millis(200));
    let mut config = SimConfig::new(args.sim.env);
    config.resolution = args.sim.resolution;
    config.show_goal = !args.sim.hide_goal;
    config.max_episode_steps = args.max_steps.max(1);
    let mut sim = Sim::new(config)?;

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
        };
        let (row, trace) = record_episode(&mut sim, &ctx, seed, i as u64)?;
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
    println!("recording: {}", args.out.display());
    if interrupted.load(Ordering::SeqCst) {
        eprintln!(
            "interrupted: the {} finished episode(s) above are in {}",
            rows.len().saturating_sub(1),
            args.out.display()
        );
        return Ok(ExitCode::from(EXIT_INTERRUPTED));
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
}

fn record_episode(
    sim: &mut Sim,
    ctx: &EpisodeContext,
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
    } = *ctx;
    let log_frame = |log: &mut EpisodeLog,
                     step: u32,
                     obs: &slotscope_core::Observation,
                     action: Option<&Action>|
     -> Result<()> {
        log.log_step(step, obs, action)?;
        if let Some(enc) = encoder {
            for (cam, e) in obs
                .cameras
                .iter()
                .zip(crate::encode::encode_observation(enc, obs)?)
            {
                log.log_encoding(step, cam, &e)?;
            }
        }
        Ok(())
    };
    let mut trace = EpisodeTrace::new(seed);
    let actions: Option<Vec<Action>> = match args.policy {
        PolicySource::Expert => sim::plan_expert(args.sim.env, seed)?,
    };
    let info = EpisodeInfo {
        env_id: args.sim.env.to_string(),
        seed,
        policy: "expert".into(),
        segmentation: sim.segmentation().clone(),
        cameras: sim.camera_names().to_vec(),
        with_slots: encoder
            .is_some_and(|e| e.kind() == slotscope_core::encoders::EncoderKind::Spot),
    };
    let mut log = EpisodeLog::begin(file, &info, index, run_id)?;
    let mut obs = sim.reset(seed)?;
    let Some(actions) = actions else {
        log_frame(&mut log, 0, &obs, None)?;
        let outcome = Outcome::Failure {
            steps: 0,
            reason: "the motion planner found no solution".into(),
        };
        log.end(0, &outcome, None)?;
        return Ok((
            EpisodeRow {
                seed,
                steps: 0,
                success: false,
                note: outcome.text(),
            },
            trace,
        ));
    };
    let limit = (actions.len() as u32).min(args.max_steps);
    let mut step = 0u32;
    while step < limit {
        if interrupted.load(Ordering::SeqCst) {
            let outcome = Outcome::Interrupted { steps: step };
            log_frame(&mut log, step, &obs, None)?;
            log.end(step, &outcome, None)?;
            return Ok((
                EpisodeRow {
                    seed,
                    steps: step,
                    success: false,
                    note: outcome.text(),
                },
                trace,
            ));
        }
        let action = &actions[step as usize];
        log_frame(&mut log, step, &obs, Some(action))?;
        obs = sim.step(action)?;
        trace.push(action, &obs);
        step += 1;
        bar.set_message(format!("seed {seed}: step {step}/{limit}"));
    }
    log_frame(&mut log, step, &obs, None)?;
    let verdict = if step > 0 {
        Some(classify(&trace, thresholds)?)
    } else {
        None
    };
    let outcome = match &verdict {
        Some(c) if c.label == Label::Success => Outcome::Success { steps: step },
        Some(c) => {
            let cut = if step < actions.len() as u32 {
                format!(", stopped at --max-steps {}", args.max_steps)
            } else {
                String::new()
            };
            Outcome::Failure {
                steps: step,
                reason: format!("{}{cut}", crate::taxonomy::describe(c)),
            }
        }
        None => Outcome::Failure {
            steps: 0,
            reason: "no steps".into(),
        },
    };
    log.end(
        step,
        &outcome,
        verdict.as_ref().filter(|c| c.label != Label::Success),
    )?;
    file.flush()?;
    Ok((
        EpisodeRow {
            seed,
            steps: step,
            success: obs.success,
            note: outcome.text(),
        },
        trace,
    ))
}
