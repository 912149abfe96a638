//! `slotscope demos`: motion-planner demonstrations for behaviour cloning, kept only when
//! successful, in ManiSkill's trajectory format (`sim_py/slotscope_sim/demos.py`).

use crate::args::{parse_seeds, EXIT_INTERRUPTED};
use crate::sim::{demos, EnvId};
use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::Ordering;
use std::time::Instant;

/// Held-out evaluation seeds start here; demonstrations come from below it.
use slotscope_core::evaluation::FIRST_EVAL_SEED;

#[derive(Args, Debug)]
pub struct DemosArgs {
    #[arg(long, value_enum, default_value = "PickCube-v1")]
    pub env: EnvId,
    /// Successful demonstrations to keep.
    #[arg(long, default_value_t = 1000)]
    pub count: u32,
    /// Seeds to draw from, FIRST..LAST inclusive (training seeds: 0..9999).
    #[arg(long, default_value = "0..9999")]
    pub seeds: String,
    /// Output folder; re-running continues where an earlier run stopped.
    #[arg(long)]
    pub out: PathBuf,
    /// Allow seeds ≥ 10000 (the held-out evaluation seeds).
    #[arg(long)]
    pub allow_eval_seeds: bool,
}

pub fn run(args: &DemosArgs) -> Result<ExitCode> {
    let seeds = parse_seeds(&args.seeds)?;
    if args.count == 0 {
        bail!("--count 0: keep at least 1 demo");
    }
    if *seeds.end() >= FIRST_EVAL_SEED && !args.allow_eval_seeds {
        bail!(
            "--seeds {}: seeds from {FIRST_EVAL_SEED} on are the held-out evaluation seeds; train on 0..9999 \
             (or pass --allow-eval-seeds)",
            args.seeds
        );
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create --out {}", args.out.display()))?;
    let _lock = crate::lock::lock_dir(&args.out, "demos")?;
    let interrupted = crate::term::on_interrupt()?;
    let start = Instant::now();
    {
        let done = demos::attempted(&args.out)?;
        let attempted: std::collections::HashSet<u64> = done.iter().map(|d| d.0).collect();
        let mut kept: Vec<u32> = done
            .iter()
            .filter(|d| d.1 && seeds.contains(&d.0))
            .map(|d| d.2)
            .collect();
        let previously = kept.len();
        let todo: Vec<u64> = seeds.clone().filter(|s| !attempted.contains(s)).collect();
        let bar = crate::term::bar(args.count as u64, "demos");
        bar.set_position(kept.len().min(args.count as usize) as u64);
        let mut tried = 0usize;
        // Only open a part file when there is work: RecordEpisode leaves empty files behind.
        if kept.len() < args.count as usize && !todo.is_empty() {
            let writer = demos::DemoWriter::open(args.env, &args.out, todo[0])?;
            for seed in todo {
                if kept.len() >= args.count as usize || interrupted.load(Ordering::SeqCst) {
                    break;
                }
                let (ok, steps) = writer.record(seed)?;
                tried += 1;
                if ok {
                    kept.push(steps);
                    bar.inc(1);
                }
                bar.set_message(format!(
                    "seed {seed}, {} kept of {tried} tried this run",
                    kept.len() - previously
                ));
            }
            writer.close()?;
        }
        bar.finish_and_clear();
        let mut t = crate::term::table([
            "env",
            "demos kept",
            "tried this run",
            "earlier runs",
            "steps min / mean / max",
            "wall time",
        ]);
        let (min, max) = (
            kept.iter().min().copied().unwrap_or(0),
            kept.iter().max().copied().unwrap_or(0),
        );
        let mean = kept.iter().map(|&s| s as f64).sum::<f64>() / kept.len().max(1) as f64;
        t.add_row([
            args.env.to_string(),
            format!("{}/{}", kept.len(), args.count),
            tried.to_string(),
            previously.to_string(),
            format!("{min} / {mean:.1} / {max}"),
            format!("{:.1} s", start.elapsed().as_secs_f64()),
        ]);
        println!("{t}");
        println!(
            "demos: {} (ManiSkill trajectory format, part-*.h5 + .json)",
            args.out.display()
        );
        if interrupted.load(Ordering::SeqCst) {
            eprintln!(
                "interrupted: the demos above are saved; run the same command again to continue"
            );
            return Ok(ExitCode::from(EXIT_INTERRUPTED));
        }
        if kept.len() < args.count as usize {
            bail!(
                "only {} successful demos in seeds {}; widen --seeds",
                kept.len(),
                args.seeds
            );
        }
        Ok(ExitCode::SUCCESS)
    }
}
