//! `slotscope features`: replay each demonstration with both cameras, encode every frame
//! once (the encoder is frozen) and cache what training needs, one safetensors shard per
//! demo: `tokens [T, V, D]` (both cameras' visual tokens), `proprio [T, 7]`,
//! `goal_2d_exact [T, 4]`, `goal_2d_approx [T, 4]`, `goal_3d [T, 3]`, `actions [T, 8]`.
//! Frame t is the observation the action at t was taken from. Existing shards are kept, so
//! an interrupted run continues.

use crate::cli::FeaturesArgs;
use crate::python::{self, PyResultExt};
use crate::sim::{Sim, SimConfig};
use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use comfy_table::{presets::UTF8_FULL_CONDENSED, Table};
use indicatif::{ProgressBar, ProgressStyle};
use pyo3::prelude::*;
use slotscope_core::policy::goal::{ApproxCalibration, GoalInputs};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

pub fn default_calibration() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/config/calibration_approx.toml")
}

pub fn load_calibration(path: &Path) -> Result<ApproxCalibration> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read the calibration {}", path.display()))?;
    toml::from_str(&text).with_context(|| format!("bad calibration file {}", path.display()))
}

fn load_demos(dir: &Path) -> Result<Vec<(u64, Vec<[f32; 8]>)>> {
    python::init()?;
    crate::sim::with_sim(|py| {
        let m = py.import("slotscope_sim.demos").py(py)?;
        let list = m
            .call_method1("load", (dir.to_string_lossy().as_ref(),))
            .py(py)?;
        let mut out = Vec::new();
        for item in list.try_iter()? {
            let (seed, actions): (u64, numpy::PyReadonlyArray2<'_, f32>) = item?.extract()?;
            let a = actions.as_array();
            out.push((
                seed,
                a.rows()
                    .into_iter()
                    .map(|r| std::array::from_fn(|i| r[i]))
                    .collect(),
            ));
        }
        Ok(out)
    })
}

pub fn run(args: &FeaturesArgs) -> Result<()> {
    let calibration = load_calibration(
        args.calibration
            .as_deref()
            .unwrap_or(&default_calibration()),
    )?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create --out {}", args.out.display()))?;
    let encoder = crate::encode::load_encoder(args.encoder.into(), &args.weights, &Device::Cpu)?;
    let demos = load_demos(&args.demos)?;
    if demos.is_empty() {
        bail!(
            "no demos in {} (make them with `slotscope demos --out {}`)",
            args.demos.display(),
            args.demos.display()
        );
    }
    let mut sim = Sim::new(SimConfig {
        max_episode_steps: 10_000,
        ..SimConfig::new(args.env)
    })?;
    let total: u64 = demos.iter().map(|d| d.1.len() as u64).sum();
    let bar = ProgressBar::new(total).with_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} frames  {msg}",
        )
        .unwrap(),
    );
    let start = Instant::now();
    let (mut written, mut skipped, mut replay_failures) = (0usize, 0usize, Vec::new());
    for (seed, actions) in &demos {
        let shard = args.out.join(format!("demo_{seed:05}.safetensors"));
        if shard.is_file() {
            skipped += 1;
            bar.inc(actions.len() as u64);
            continue;
        }
        bar.set_message(format!("seed {seed}"));
        let mut obs = sim.reset(*seed)?;
        let mut cols: HashMap<&str, Vec<Tensor>> = HashMap::new();
        for a in actions {
            let tokens = crate::encode::encode_observation(&encoder, &obs)?.tokens; // [V, D]
            cols.entry("tokens").or_default().push(tokens.unsqueeze(0)?);
            let goal = GoalInputs::of(&obs, &calibration).map_err(anyhow::Error::msg)?;
            let row = |v: &[f32]| Tensor::from_slice(v, (1, v.len()), &Device::Cpu);
            cols.entry("proprio").or_default().push(row(&obs.qpos)?);
            cols.entry("goal_2d_exact")
                .or_default()
                .push(row(&goal.exact_2d)?);
            cols.entry("goal_2d_approx")
                .or_default()
                .push(row(&goal.approx_2d)?);
            cols.entry("goal_3d").or_default().push(row(&goal.world)?);
            cols.entry("actions").or_default().push(row(a)?);
            obs = sim.step(a)?;
            bar.inc(1);
        }
        if !obs.success {
            replay_failures.push(*seed);
        }
        let tensors: HashMap<String, Tensor> = cols
            .into_iter()
            .map(|(k, v)| Ok((k.to_owned(), Tensor::cat(&v, 0)?)))
            .collect::<Result<_>>()?;
        // Write to a temporary name first: a shard that exists is complete.
        let tmp = shard.with_extension("partial");
        candle_core::safetensors::save(&tensors, &tmp)?;
        std::fs::rename(&tmp, &shard)?;
        written += 1;
    }
    bar.finish_and_clear();
    let manifest = serde_json::json!({
        "env": args.env.as_str(),
        "encoder": encoder.kind().id(),
        "weights": args.weights.display().to_string(),
        "demos": demos.iter().map(|d| serde_json::json!({"seed": d.0, "frames": d.1.len()})).collect::<Vec<_>>(),
        "replay_failures": replay_failures,
    });
    std::fs::write(
        args.out.join("features.json"),
        serde_json::to_string_pretty(&manifest)?,
    )?;
    let mut t = Table::new();
    t.load_preset(UTF8_FULL_CONDENSED).set_header([
        "demos",
        "written",
        "kept from earlier",
        "frames",
        "replays not successful",
        "wall time",
    ]);
    t.add_row([
        demos.len().to_string(),
        written.to_string(),
        skipped.to_string(),
        total.to_string(),
        replay_failures.len().to_string(),
        format!("{:.1} s", start.elapsed().as_secs_f64()),
    ]);
    println!("{t}");
    println!(
        "features: {} (one demo_<seed>.safetensors per demo, features.json)",
        args.out.display()
    );
    Ok(())
}
