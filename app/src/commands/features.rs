//! `slotscope features`: replay each demonstration with both cameras, encode every frame
//! once (the encoder is frozen) and cache what training needs, one safetensors shard per
//! demo: `tokens [T, V, D]` (both cameras' visual tokens), `proprio [T, 7]`,
//! `goal_2d_exact [T, 4]`, `goal_2d_approx [T, 4]`, `goal_3d [T, 3]`, `actions [T, 8]`.
//! Frame t is the observation the action at t was taken from. Existing shards are kept, so
//! an interrupted run continues (`source.json` keeps another encoder's tokens out).
//! `--encoder state` renders nothing: it sets each recorded env state and reads the object
//! poses (`tokens [T, 3, 7]`, see `state_tokens`).

use crate::args::{DeviceArg, EncoderArg};
use crate::data::StepColumns;
use crate::sim::demos::load_demos;
use crate::sim::EnvId;
use crate::sim::{Sim, SimConfig};
use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Args, Debug)]
pub struct FeaturesArgs {
    /// A `slotscope demos --out` folder: replay and render every step.
    #[arg(long, conflicts_with = "frames")]
    pub demos: Option<PathBuf>,
    /// A `slotscope frames --out` folder: encode its cached renders (no simulator).
    #[arg(long)]
    pub frames: Option<PathBuf>,
    /// With --frames: encode only part I of N (`I/N`) of the shards, one process per core;
    /// a last run without it writes the manifest over all of them (encoding nothing again).
    #[arg(long, requires = "frames")]
    pub shard: Option<String>,
    /// Only the first N demos (in seed order), as `frames --limit`: a study's demo budget.
    #[arg(long)]
    pub limit: Option<usize>,
    #[arg(long, value_enum, default_value = "PickCube-v1")]
    pub env: EnvId,
    #[arg(long, value_enum)]
    pub encoder: EncoderArg,
    /// The encoder's checkpoint (not for `--encoder state`).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Output folder (one safetensors shard per demo; existing shards are kept).
    #[arg(long)]
    pub out: PathBuf,
    /// The approximate calibration for `2d-approx` (default: assets/config/calibration_approx.toml).
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// Where the encoder runs: `cuda` (a binary built with `--features cuda`) for the paper's
    /// 1000 demos; the shards are the same on either device.
    #[arg(long, value_enum, default_value = "cpu")]
    pub device: DeviceArg,
}

/// `--weights`: required by every encoder but `state`, which has none.
fn weights(args: &FeaturesArgs) -> Result<&Path> {
    match (&args.weights, args.encoder) {
        (Some(w), _) => Ok(w),
        (None, crate::args::EncoderArg::State) => Ok(Path::new("")),
        (None, e) => bail!(
            "features --encoder {}: pass --weights with its checkpoint (e.g. assets/models/spot-small/encoder.safetensors)",
            slotscope_core::encoders::EncoderKind::from(e)
        ),
    }
}

pub fn run(args: &FeaturesArgs) -> Result<()> {
    // Checked first: a missing CUDA build must not leave a half-made --out.
    let dev = crate::args::device(args.device)?;
    let state = args.encoder == crate::args::EncoderArg::State;
    weights(args)?;
    if args.shard.is_some() && args.frames.is_none() {
        bail!(
            "--shard splits a --frames folder; with --demos run one process (or make frames first)"
        );
    }
    if let Some(s) = &args.shard {
        crate::args::parse_shard(s)?;
    }
    if args.limit == Some(0) {
        bail!("--limit 0: nothing to encode (give N ≥ 1, or leave it out for every demo)");
    }
    match (&args.demos, &args.frames) {
        (Some(_), None) => {}
        (None, Some(_)) if state => bail!(
            "features --encoder state reads the demos' env states: pass --demos (the `slotscope demos` folder), not --frames"
        ),
        (None, Some(frames)) => return run_on_frames(args, frames, &dev),
        _ => bail!("features: give exactly one of --demos (replay and render) or --frames (a `slotscope frames` folder)"),
    }
    if state {
        return run_on_states(args);
    }
    let calibration = crate::session::calibration(args.calibration.as_deref())?;
    let encoder = crate::tokens::load_encoder(args.encoder.into(), weights(args)?, &dev)?;
    let demos_dir = args.demos.as_deref().expect("checked above");
    crate::sim::demos::check_demos_env(demos_dir, args.env)?;
    prepare_out(args)?;
    let mut demos = load_demos(demos_dir)?;
    demos.truncate(args.limit.unwrap_or(usize::MAX));
    if demos.is_empty() {
        bail!(
            "no demos in {} (make them with `slotscope demos --out {}`)",
            demos_dir.display(),
            demos_dir.display()
        );
    }
    let mut sim = Sim::new(SimConfig {
        max_episode_steps: 10_000,
        ..SimConfig::new(args.env)
    })?;
    let total: u64 = demos.iter().map(|d| d.1.len() as u64).sum();
    let bar = crate::term::bar(total, "frames");
    let start = Instant::now();
    let r = crate::data::replay_demos(
        &mut sim,
        &demos,
        &args.out,
        &calibration,
        &bar,
        Vec::new,
        |tokens, obs, _| {
            let t = crate::tokens::encode_observation(&encoder, obs)?
                .tokens
                .to_device(&Device::Cpu)?; // [V, D]
            tokens.push(t.unsqueeze(0)?);
            Ok(())
        },
        |tokens, _| {
            Ok(HashMap::from([(
                "tokens".to_owned(),
                Tensor::cat(&tokens, 0)?,
            )]))
        },
    )?;
    let (written, skipped, replay_failures) = (r.written, r.skipped, r.replay_failures);
    bar.finish_and_clear();
    let seeds: Vec<(u64, usize)> = demos.iter().map(|d| (d.0, d.1.len())).collect();
    write_manifest(args, &encoder, &seeds, &replay_failures)?;
    summary(
        args,
        demos.len(),
        written,
        skipped,
        total,
        replay_failures.len(),
        start,
    );
    Ok(())
}

/// `--encoder state`: tokens from the demos' recorded env states, nothing rendered.
fn run_on_states(args: &FeaturesArgs) -> Result<()> {
    let calibration = crate::session::calibration(args.calibration.as_deref())?;
    let demos_dir = args.demos.as_deref().expect("checked by run");
    crate::sim::demos::check_demos_env(demos_dir, args.env)?;
    prepare_out(args)?;
    let encoder = slotscope_core::encoders::Encoder::state(&Device::Cpu);
    let mut sim = Sim::new(SimConfig {
        max_episode_steps: 10_000,
        ..SimConfig::new(args.env)
    })?;
    let bar = ProgressBar::new_spinner().with_style(
        ProgressStyle::with_template("{spinner} [{elapsed_precise}] {pos} demos  {msg}").unwrap(),
    );
    let start = Instant::now();
    let shard = |seed: u64| args.out.join(format!("demo_{seed:05}.safetensors"));
    // Shards written earlier: their states are not set again.
    let done: Vec<u64> = std::fs::read_dir(&args.out)?
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            name.strip_prefix("demo_")?
                .strip_suffix(".safetensors")?
                .parse()
                .ok()
        })
        .collect();
    let (mut written, mut skipped, mut total, mut seeds) = (0usize, 0usize, 0u64, Vec::new());
    let limit = args.limit.unwrap_or(usize::MAX);
    sim.for_each_demo_state(demos_dir, &done, |seed, actions, observations| {
        if seeds.len() >= limit {
            return Ok(std::ops::ControlFlow::Break(()));
        }
        bar.set_message(format!("seed {seed}"));
        total += actions.len() as u64;
        seeds.push((seed, actions.len()));
        let shard = shard(seed);
        if shard.is_file() {
            skipped += 1;
            bar.inc(1);
            return Ok(std::ops::ControlFlow::Continue(()));
        }
        let mut cols = StepColumns::default();
        let mut tokens = Vec::with_capacity(actions.len());
        for (obs, a) in observations.iter().zip(&actions) {
            tokens.push(crate::tokens::state_tokens(obs, &Device::Cpu)?.unsqueeze(0)?);
            cols.push(obs, a, &calibration)?;
        }
        let mut tensors = cols.into_tensors()?;
        tensors.insert("tokens".into(), Tensor::cat(&tokens, 0)?);
        crate::data::save_atomic(&tensors, &shard)?;
        written += 1;
        bar.inc(1);
        Ok(std::ops::ControlFlow::Continue(()))
    })?;
    bar.finish_and_clear();
    if seeds.is_empty() {
        bail!(
            "no demos in {} (make them with `slotscope demos --out {}`)",
            demos_dir.display(),
            demos_dir.display()
        );
    }
    write_manifest(args, &encoder, &seeds, &[])?;
    summary(args, seeds.len(), written, skipped, total, 0, start);
    Ok(())
}

/// What makes an --out folder's tokens (`source.json`): a rerun keeps the shards there, so
/// one made by another encoder, weights or env is refused rather than mixed in.
fn source(args: &FeaturesArgs) -> Result<serde_json::Value> {
    let w = weights(args)?;
    Ok(serde_json::json!({
        "env": args.env.as_str(),
        "encoder": slotscope_core::encoders::EncoderKind::from(args.encoder).id(),
        "weights": if w.as_os_str().is_empty() { PathBuf::new() } else { std::path::absolute(w)? },
    }))
}

/// Creates --out, or checks that the tokens already there come from this encoder, weights
/// and env (`source.json`; `features.json` for folders made before it), then stamps it.
fn prepare_out(args: &FeaturesArgs) -> Result<()> {
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create --out {}", args.out.display()))?;
    let now = source(args)?;
    let stamp = args.out.join("source.json");
    let earlier = [stamp.clone(), args.out.join("features.json")]
        .into_iter()
        .find_map(|p| Some((std::fs::read_to_string(&p).ok()?, p)));
    if let Some((text, path)) = earlier {
        let was: serde_json::Value =
            serde_json::from_str(&text).with_context(|| format!("bad {}", path.display()))?;
        let absolute = |v: &serde_json::Value| match v.as_str().unwrap_or_default() {
            "" => Ok(PathBuf::new()),
            w => std::path::absolute(w),
        };
        for key in ["env", "encoder", "weights"] {
            let same = if key == "weights" {
                absolute(&was[key])? == absolute(&now[key])?
            } else {
                was[key] == now[key]
            };
            if !same {
                bail!(
                    "{} holds tokens of {key} {} (now {}): give another --out, or delete it to encode again",
                    args.out.display(),
                    was[key],
                    now[key]
                );
            }
        }
    }
    crate::files::write_bytes(&stamp, serde_json::to_string_pretty(&now)?)
}

fn write_manifest(
    args: &FeaturesArgs,
    encoder: &slotscope_core::encoders::Encoder,
    demos: &[(u64, usize)],
    replay_failures: &[u64],
) -> Result<()> {
    let manifest = serde_json::json!({
        "env": args.env.as_str(),
        "encoder": encoder.kind().id(),
        "weights": weights(args)?.display().to_string(),
        "demos": demos.iter().map(|d| serde_json::json!({"seed": d.0, "frames": d.1})).collect::<Vec<_>>(),
        "replay_failures": replay_failures,
    });
    crate::files::write_bytes(
        &args.out.join("features.json"),
        serde_json::to_string_pretty(&manifest)?,
    )
}

fn summary(
    args: &FeaturesArgs,
    demos: usize,
    written: usize,
    skipped: usize,
    total: u64,
    replay_failures: usize,
    start: Instant,
) {
    let mut t = crate::term::table([
        "demos",
        "written",
        "kept from earlier",
        "frames",
        "replays not successful",
        "wall time",
    ]);
    t.add_row([
        demos.to_string(),
        written.to_string(),
        skipped.to_string(),
        total.to_string(),
        replay_failures.to_string(),
        format!("{:.1} s", start.elapsed().as_secs_f64()),
    ]);
    println!("{t}");
    println!(
        "features: {} (one demo_<seed>.safetensors per demo, features.json)",
        args.out.display()
    );
}

/// Steps encoded per batch from a frames shard (both cameras of each).
const FRAME_BATCH: usize = 16;

/// `--frames`: encode the cached renders of a `slotscope frames` folder, no simulator.
fn run_on_frames(args: &FeaturesArgs, frames: &Path, dev: &Device) -> Result<()> {
    let mut shards = crate::data::shards(frames)?;
    if let Some(n) = args.limit {
        shards.truncate(n);
    }
    if let Some(s) = &args.shard {
        let (i, n) = crate::args::parse_shard(s)?;
        shards = slotscope_core::evaluation::shard(&shards, i, n);
    }
    let encoder = crate::tokens::load_encoder(args.encoder.into(), weights(args)?, dev)?;
    let manifest: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(frames.join("frames.json")).with_context(|| {
            format!(
                "{}: no frames.json (an unfinished `slotscope frames` run? run it again)",
                frames.display()
            )
        })?,
    )?;
    if manifest["env"].as_str() != Some(args.env.as_str()) {
        bail!(
            "{} holds {} frames, not {}; pass --env {}",
            frames.display(),
            manifest["env"],
            args.env,
            manifest["env"].as_str().unwrap_or("?")
        );
    }
    let replay_failures: Vec<u64> = serde_json::from_value(manifest["replay_failures"].clone())?;
    prepare_out(args)?;
    let bar = crate::term::bar(shards.len() as u64, "demos");
    let start = Instant::now();
    let (mut written, mut skipped, mut total, mut seeds) = (0usize, 0usize, 0u64, Vec::new());
    for path in &shards {
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        let seed: u64 = name["demo_".len()..name.len() - ".safetensors".len()].parse()?;
        let out = args.out.join(&name);
        bar.set_message(format!("seed {seed}"));
        if out.is_file() {
            // Encoded earlier: only its length is needed (the shard is small).
            let t = candle_core::safetensors::load(&out, &Device::Cpu)?["actions"].dim(0)?;
            total += t as u64;
            seeds.push((seed, t));
            skipped += 1;
            bar.inc(1);
            continue;
        }
        let mut tensors = candle_core::safetensors::load(path, &Device::Cpu)?;
        let rgb = tensors
            .remove("rgb")
            .with_context(|| format!("{}: no rgb", path.display()))?;
        tensors.remove("labels");
        let (t, v, _, _, _) = rgb.dims5()?;
        total += t as u64;
        seeds.push((seed, t));
        let mut tokens = Vec::new();
        for s in (0..t).step_by(FRAME_BATCH) {
            let n = FRAME_BATCH.min(t - s);
            let chunk = rgb.narrow(0, s, n)?.flatten_to(1)?; // [n·V, 224, 224, 3]
            let pixels = slotscope_core::encoders::preprocess_u8(&chunk)?.to_device(dev)?;
            let out = encoder.encode(&pixels)?.tokens.to_device(&Device::Cpu)?; // [n·V, K, D]
            let (_, k, d) = out.dims3()?;
            tokens.push(out.reshape((n, v * k, d))?);
        }
        tensors.insert("tokens".into(), Tensor::cat(&tokens, 0)?);
        crate::data::save_atomic(&tensors, &out)?;
        written += 1;
        bar.inc(1);
    }
    bar.finish_and_clear();
    // A shard's run leaves the manifest (all demos) to the final unsharded one.
    if args.shard.is_none() {
        write_manifest(args, &encoder, &seeds, &replay_failures)?;
    }
    summary(
        args,
        shards.len(),
        written,
        skipped,
        total,
        replay_failures.len(),
        start,
    );
    Ok(())
}
