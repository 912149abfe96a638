//! `slotscope bench record`: the debugger's own cost. The same expert episode four ways —
//! simulate; simulate + log; simulate + encode (SPOT); simulate + encode + log (with the
//! slot masks, patch counts and binding) — and the `.rrd` bytes per step of the logged runs.

use super::reference::median;
use crate::recording::{EpisodeLog, RrdFile};
use crate::rollout::{run_episode, Actor, Loop};
use crate::sim::{self, EnvId, Sim, SimConfig};
use anyhow::{bail, Result};
use clap::Args;
use slotscope_core::encoders::{Encoder, EncoderKind};
use slotscope_core::EpisodeInfo;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

#[derive(Args, Debug)]
pub struct BenchRecordArgs {
    /// Control steps of the expert episode timed.
    #[arg(long, default_value_t = 40, value_parser = clap::value_parser!(u32).range(1..))]
    pub steps: u32,
    /// Runs of each variant (the median is reported).
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..))]
    pub repeats: u32,
    /// A SPOT checkpoint for the masks (default: seeded weights from tests/reference/encoders.py).
    #[arg(long)]
    pub weights: Option<PathBuf>,
}

const SEED: u64 = 10000;

/// Wall seconds of one logged episode and the file size in bytes.
fn episode(
    sim: &mut Sim,
    actions: &[[f32; 8]],
    encoder: Option<&Encoder>,
    path: &std::path::Path,
) -> Result<(f64, u64)> {
    let never = AtomicBool::new(false);
    let lp = Loop {
        encoder,
        compare: &[],
        encode_every_step: true,
        max_steps: actions.len() as u32,
        interrupted: &never,
        counterfactual: false,
    };
    let t0 = Instant::now();
    let file = RrdFile::create(path)?;
    let info = EpisodeInfo {
        env_id: EnvId::PickCube.to_string(),
        seed: SEED,
        policy: "expert".into(),
        segmentation: sim.segmentation().clone(),
        cameras: sim.camera_names().to_vec(),
        encoder: encoder.map(|e| e.kind().id().to_owned()),
        compare: Vec::new(),
        with_policy: false,
        counterfactual: false,
        robot_meshes: sim.robot_meshes().to_vec(),
    };
    let mut log = EpisodeLog::begin(file.handle(), &info, 0, "bench")?;
    let done = run_episode(
        sim,
        Actor::Plan(actions.to_vec()),
        SEED,
        &lp,
        Some(&mut log),
        |_, _| Ok(()),
        &mut crate::rollout::no_frames,
    )?;
    log.end(
        done.steps,
        &crate::recording::Outcome::Success { steps: done.steps },
        None,
        None,
    )?;
    file.flush()?;
    drop(file);
    let secs = t0.elapsed().as_secs_f64();
    Ok((secs, std::fs::metadata(path)?.len()))
}

pub fn run(args: &BenchRecordArgs) -> Result<()> {
    let Some(mut actions) = sim::plan_expert(EnvId::PickCube, SEED)? else {
        bail!("the motion planner found no solution for seed {SEED}");
    };
    actions.truncate(args.steps as usize);
    let n = actions.len() as f64;
    let (_, weights) = super::reference::fixtures(args.weights.as_deref())?;
    let spot = crate::tokens::load_encoder(EncoderKind::Spot, &weights, &candle_core::Device::Cpu)?;
    let mut config = SimConfig::new(EnvId::PickCube);
    config.max_episode_steps = 10_000;
    let mut s = Sim::new(config)?;
    let dir = std::env::temp_dir().join("slotscope-bench-record");
    std::fs::create_dir_all(&dir)?;
    episode_plain(&mut s, &actions, None)?; // warm-up
    let mut table = crate::term::table([
        "episode",
        "without logging (ms/step)",
        "with logging (ms/step)",
        "logging overhead",
        ".rrd per step",
    ]);
    for (name, enc) in [("simulate", None), ("simulate + SPOT", Some(&spot))] {
        let mut plain = Vec::new();
        let mut logged = Vec::new();
        let mut size = 0;
        for i in 0..args.repeats {
            plain.push(episode_plain(&mut s, &actions, enc)?);
            let (t, b) = episode(&mut s, &actions, enc, &dir.join(format!("{i}.rrd")))?;
            logged.push(t);
            size = b;
        }
        let (p, l) = (median(plain) / n * 1e3, median(logged) / n * 1e3);
        table.add_row([
            name.to_owned(),
            format!("{p:.1}"),
            format!("{l:.1}"),
            format!("{:+.1} %", 100.0 * (l - p) / p),
            format!("{:.1} KB", size as f64 / n / 1024.0),
        ]);
    }
    println!("{table}");
    println!(
        "PickCube-v1, expert actions of seed {SEED}, {} steps, two 224² cameras; median of {} runs each",
        actions.len(),
        args.repeats
    );
    Ok(())
}

/// The unlogged episode, encoding every step when an encoder is given (what the logged run
/// encodes), so the two runs differ by the logging alone.
fn episode_plain(sim: &mut Sim, actions: &[[f32; 8]], encoder: Option<&Encoder>) -> Result<f64> {
    let t0 = Instant::now();
    let mut obs = Some(sim.reset(SEED)?);
    for a in actions {
        if let (Some(enc), Some(o)) = (encoder, obs.as_ref()) {
            crate::tokens::encode_observation(enc, o)?;
        }
        obs = Some(sim.step(a)?);
    }
    if let (Some(enc), Some(o)) = (encoder, obs.as_ref()) {
        crate::tokens::encode_observation(enc, o)?;
    }
    Ok(t0.elapsed().as_secs_f64())
}
