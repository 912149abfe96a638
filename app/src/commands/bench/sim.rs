//! `slotscope bench sim`: simulator throughput with two cameras.
//!
//! Each resolution runs the same expert actions twice: stepped from Rust through the
//! bridge (observations copied into Rust types) and stepped by a plain Python loop on the
//! same session, so the ratio is the bridge's cost.

use crate::sim::{self, EnvId, Sim, SimConfig};
use anyhow::{bail, Result};
use clap::Args;
use std::time::Instant;

#[derive(Args, Debug)]
pub struct BenchSimArgs {
    #[arg(long, value_enum, default_value = "PickCube-v1")]
    pub env: EnvId,
    /// Steps timed per resolution and per loop.
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u32).range(1..))]
    pub steps: u32,
    /// Steps run first and not timed.
    #[arg(long, default_value_t = 5)]
    pub warmup: u32,
}

const SEED: u64 = 10000;

pub fn run(args: &BenchSimArgs) -> Result<()> {
    let Some(actions) = sim::plan_expert(args.env, SEED)? else {
        bail!("the motion planner found no solution for seed {SEED}");
    };
    let mut table = crate::term::table([
        "env",
        "cameras",
        "resolution",
        "Rust via bridge (steps/s)",
        "Python loop (steps/s)",
        "Rust / Python",
    ]);
    for resolution in [224u32, 128] {
        let mut config = SimConfig::new(args.env);
        config.resolution = resolution;
        config.max_episode_steps = 100_000;
        let mut s = Sim::new(config)?;
        let rust = steps_per_second(&mut s, &actions, args.warmup, args.steps)?;
        let python = s.python_steps_per_second(&actions, SEED, args.warmup, args.steps)?;
        table.add_row([
            args.env.to_string(),
            s.camera_names().len().to_string(),
            format!("{resolution}²"),
            format!("{rust:.2}"),
            format!("{python:.2}"),
            format!("{:.3}", rust / python),
        ]);
        eprintln!("{resolution}²: {rust:.2} steps/s through the bridge, {python:.2} in Python");
    }
    println!("{table}");
    println!(
        "(each figure: {} timed steps after {} warm-up steps, expert actions for seed {SEED})",
        args.steps, args.warmup
    );
    Ok(())
}

fn steps_per_second(s: &mut Sim, actions: &[[f32; 8]], warmup: u32, steps: u32) -> Result<f64> {
    s.reset(SEED)?;
    let mut i = 0usize;
    let mut t0 = Instant::now();
    for n in 0..warmup + steps {
        if n == warmup {
            t0 = Instant::now();
        }
        if i == actions.len() {
            s.reset(SEED)?;
            i = 0;
        }
        let obs = s.step(&actions[i])?;
        std::hint::black_box(&obs);
        i += 1;
    }
    Ok(steps as f64 / t0.elapsed().as_secs_f64())
}
