//! `slotscope bench sim`: simulator throughput with two cameras.
//!
//! Each resolution runs the same expert actions twice: stepped from Rust through the
//! bridge (observations copied into Rust types) and stepped by a plain Python loop on the
//! same session, so the ratio is the bridge's cost.

use crate::cli::BenchSimArgs;
use crate::python::PyResultExt;
use crate::sim::{self, Sim, SimConfig};
use anyhow::{bail, Result};
use comfy_table::{presets::UTF8_FULL_CONDENSED, Table};
use pyo3::prelude::*;
use std::time::Instant;

const SEED: u64 = 10000;

pub fn sim(args: &BenchSimArgs) -> Result<()> {
    let Some(actions) = sim::plan_expert(args.env, SEED)? else {
        bail!("the motion planner found no solution for seed {SEED}");
    };
    let mut table = Table::new();
    table.load_preset(UTF8_FULL_CONDENSED).set_header([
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
        let python = python_steps_per_second(&s, &actions, args.warmup, args.steps)?;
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

fn python_steps_per_second(s: &Sim, actions: &[[f32; 8]], warmup: u32, steps: u32) -> Result<f64> {
    sim::with_sim(|py| {
        let bench = py.import("slotscope_sim.bench").py(py)?;
        let flat: Vec<f32> = actions.iter().flatten().copied().collect();
        let arr = numpy::PyArray1::from_vec(py, flat);
        let rate: f64 = bench
            .call_method1(
                "steps_per_second",
                (s.session(py), arr, SEED, warmup, steps),
            )
            .py(py)?
            .extract()?;
        Ok(rate)
    })
}
