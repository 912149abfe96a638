//! `slotscope frames`: replay each demonstration once with both cameras and keep what every
//! later stage needs, one safetensors shard per demo. Rendering is the expensive part here
//! (~110 ms per step for two cameras on lavapipe, against ~10 ms to encode them with the
//! bundled encoder), so `train-encoder` and `features --frames` read these shards instead
//! of re-simulating.
//!
//! Shard `demo_<seed>.safetensors`, T = the demo's steps, V = 2 cameras:
//! `rgb [T, V, 224, 224, 3]` u8, `labels [T, V, 196]` u8 (the pooled simulator segmentation
//! of [`slotscope_core::binding::pool_segmentation`], as indices into `ObjectClass::ALL`),
//! and the per-step columns of `features` ([`crate::data::StepColumns`]). Frame t is the
//! observation the action at t was taken from. Existing shards are kept.

use crate::sim::demos::load_demos;
use crate::sim::EnvId;
use crate::sim::{Sim, SimConfig};
use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use clap::Args;
use slotscope_core::binding::pool_segmentation;
use slotscope_core::encoders::{IMAGE_SIZE, PATCH_GRID};
use slotscope_core::segmentation::{ObjectClass, SegmentationMap};
use slotscope_core::Observation;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Args, Debug)]
pub struct FramesArgs {
    /// A `slotscope demos --out` folder.
    #[arg(long)]
    pub demos: PathBuf,
    #[arg(long, value_enum, default_value = "PickCube-v1")]
    pub env: EnvId,
    /// Output folder (one safetensors shard per demo; existing shards are kept).
    #[arg(long)]
    pub out: PathBuf,
    /// Only the first N demos (in seed order).
    #[arg(long)]
    pub limit: Option<usize>,
    /// Render only part I of N (`I/N`, contiguous) of those demos, e.g. one process per core
    /// (lavapipe renders on one thread) into the same `--out`.
    #[arg(long)]
    pub shard: Option<String>,
    /// The approximate calibration for `2d-approx` (default: assets/config/calibration_approx.toml).
    #[arg(long)]
    pub calibration: Option<PathBuf>,
}

/// The patch grid the labels are pooled to (the encoders' 224 / 16).

/// Each camera's pooled segmentation, `[V, PATCH_GRID²]` as `ObjectClass::ALL` indices.
pub fn patch_labels(obs: &Observation, map: &SegmentationMap) -> Vec<u8> {
    obs.cameras
        .iter()
        .flat_map(|c| {
            pool_segmentation(&c.segmentation, c.width(), c.height(), PATCH_GRID, map)
                .into_iter()
                .map(|l| ObjectClass::ALL.iter().position(|x| *x == l).unwrap() as u8)
        })
        .collect()
}

pub fn run(args: &FramesArgs) -> Result<()> {
    let calibration = crate::session::calibration(args.calibration.as_deref())?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create --out {}", args.out.display()))?;
    crate::sim::demos::check_demos_env(&args.demos, args.env)?;
    let mut demos = load_demos(&args.demos)?;
    if demos.is_empty() {
        bail!(
            "no demos in {} (make them with `slotscope demos --out {}`)",
            args.demos.display(),
            args.demos.display()
        );
    }
    if let Some(n) = args.limit {
        demos.truncate(n);
    }
    let all: Vec<(u64, usize)> = demos.iter().map(|d| (d.0, d.1.len())).collect();
    if let Some(s) = &args.shard {
        let (i, n) = crate::args::parse_shard(s)?;
        demos = slotscope_core::evaluation::shard(&demos, i, n);
    }
    let mut sim = Sim::new(SimConfig {
        max_episode_steps: 10_000,
        ..SimConfig::new(args.env)
    })?;
    // Written first too, so readers can use the shards of a run still going.
    write_manifest(args, sim.camera_names(), &all, &demos, Vec::new())?;
    let total: u64 = demos.iter().map(|d| d.1.len() as u64).sum();
    let bar = crate::term::bar(total, "steps");
    let start = Instant::now();
    let v = sim.camera_names().len();
    let r = crate::data::replay_demos(
        &mut sim,
        &demos,
        &args.out,
        &calibration,
        &bar,
        || (Vec::new(), Vec::new()),
        |(rgb, labels), obs, segmentation| {
            if obs
                .cameras
                .iter()
                .any(|c| (c.width(), c.height()) != (IMAGE_SIZE as u32, IMAGE_SIZE as u32))
            {
                bail!("frames are rendered at {IMAGE_SIZE}²");
            }
            for c in &obs.cameras {
                rgb.extend_from_slice(&c.rgb);
            }
            labels.extend(patch_labels(obs, segmentation));
            Ok(())
        },
        |(rgb, labels), t| {
            let s = IMAGE_SIZE;
            Ok(std::collections::HashMap::from([
                (
                    "rgb".to_owned(),
                    Tensor::from_vec(rgb, (t, v, s, s, 3), &Device::Cpu)?,
                ),
                (
                    "labels".to_owned(),
                    Tensor::from_vec(labels, (t, v, PATCH_GRID * PATCH_GRID), &Device::Cpu)?,
                ),
            ]))
        },
    )?;
    let (written, skipped, replay_failures) = (r.written, r.skipped, r.replay_failures);
    bar.finish_and_clear();
    write_manifest(
        args,
        sim.camera_names(),
        &all,
        &demos,
        replay_failures.clone(),
    )?;
    let mut t = crate::term::table([
        "demos",
        "written",
        "kept from earlier",
        "steps",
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
        "frames: {} (one demo_<seed>.safetensors per demo, frames.json)",
        args.out.display()
    );
    Ok(())
}

/// `frames.json`: env, cameras, classes, all demos of the run and the replay failures
/// (kept from other shards' runs into the same folder).
fn write_manifest(
    args: &FramesArgs,
    cameras: &[String],
    all: &[(u64, usize)],
    demos: &[(u64, Vec<[f32; 8]>)],
    mut replay_failures: Vec<u64>,
) -> Result<()> {
    // Shards share the folder: keep the replay failures other runs found.
    let manifest_path = args.out.join("frames.json");
    if let Ok(text) = std::fs::read_to_string(&manifest_path) {
        let old: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("bad {}; delete it and run again", manifest_path.display()))?;
        if old["env"].as_str() != Some(args.env.as_str()) {
            bail!(
                "{} holds {} frames; use another --out for {}",
                args.out.display(),
                old["env"],
                args.env
            );
        }
        let earlier: Vec<u64> =
            serde_json::from_value(old["replay_failures"].clone()).unwrap_or_default();
        let ours: std::collections::HashSet<u64> = demos.iter().map(|d| d.0).collect();
        replay_failures.extend(earlier.into_iter().filter(|s| !ours.contains(s)));
        replay_failures.sort_unstable();
    }
    let manifest = serde_json::json!({
        "env": args.env.as_str(),
        "cameras": cameras,
        "classes": ObjectClass::ALL.iter().map(|c| c.name()).collect::<Vec<_>>(),
        "demos": all.iter().map(|d| serde_json::json!({"seed": d.0, "frames": d.1})).collect::<Vec<_>>(),
        "replay_failures": replay_failures,
    });
    crate::files::write_bytes(&manifest_path, serde_json::to_string_pretty(&manifest)?)
}
