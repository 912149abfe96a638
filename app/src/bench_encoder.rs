//! `slotscope bench encoder`: each encoder on one policy step (both 224² views, batched),
//! against the PyTorch reference on the same machine, images and weights, in one run.

use crate::bench_server::{median, TorchServer};
use crate::cli::BenchEncoderArgs;
use crate::encode::load_image;
use anyhow::{bail, Context, Result};
use candle_core::Device;
use comfy_table::{presets::UTF8_FULL_CONDENSED, Table};
use indicatif::{ProgressBar, ProgressStyle};
use slotscope_core::encoders::{plain_error, preprocess, Encoder, EncoderKind, Precision};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

pub(crate) fn reference_dir() -> PathBuf {
    crate::checkout::path("tests/reference")
}

pub(crate) fn python() -> PathBuf {
    crate::python::venv_dir().join("bin/python")
}

/// The fixture folder with a checkpoint and the two benchmark images.
pub fn fixtures(weights: Option<&Path>) -> Result<(PathBuf, PathBuf)> {
    let dir = std::env::temp_dir().join("slotscope-bench-encoder");
    let ckpt = dir.join("checkpoint.pt.tar");
    if !dir.join("a.png").is_file() || (weights.is_none() && !ckpt.is_file()) {
        eprintln!(
            "generating seeded weights and images in {} (tests/reference/encoders.py)",
            dir.display()
        );
        let o = Command::new(python())
            .arg(reference_dir().join("encoders.py"))
            .arg("--out")
            .arg(&dir)
            .output()
            .with_context(|| format!("running {}", python().display()))?;
        if !o.status.success() {
            bail!(
                "tests/reference/encoders.py failed:\n{}",
                String::from_utf8_lossy(&o.stderr)
            );
        }
    }
    Ok((dir.clone(), weights.map(Path::to_path_buf).unwrap_or(ckpt)))
}

/// Runs a `tests/reference` timing script; its stdout is one JSON object.
fn reference_timings(script: &str, args: &[String]) -> Result<serde_json::Value> {
    let o = Command::new(python())
        .arg(reference_dir().join(script))
        .args(args)
        .output()
        .with_context(|| format!("running tests/reference/{script}"))?;
    if !o.status.success() {
        bail!(
            "tests/reference/{script} failed:\n{}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
    serde_json::from_slice(o.stdout.trim_ascii()).with_context(|| format!("{script} output"))
}

/// One encoder step in milliseconds.
fn time_step(enc: &Encoder, x: &candle_core::Tensor) -> Result<f64> {
    let t0 = Instant::now();
    std::hint::black_box(enc.encode(x)?);
    Ok(t0.elapsed().as_secs_f64() * 1e3)
}

pub fn run(args: &BenchEncoderArgs) -> Result<()> {
    let (dir, weights) = fixtures(args.weights.as_deref())?;
    let images = [
        load_image(&dir.join("a.png"))?,
        load_image(&dir.join("b.png"))?,
    ];
    let device = Device::Cpu;
    let x = preprocess(&[&images[0], &images[1]], &device)?;
    let kinds: Vec<EncoderKind> = if args.encoders.is_empty() {
        EncoderKind::ALL.to_vec()
    } else {
        args.encoders.iter().map(|&e| e.into()).collect()
    };
    let big = kinds.iter().any(|k| *k != EncoderKind::SpotSmall);
    let threads = candle_core::utils::get_num_threads();
    let bar = ProgressBar::new(kinds.len() as u64)
        .with_style(ProgressStyle::with_template("{bar:30} {pos}/{len} {msg}").unwrap());
    // The big encoders alternate step by step with a PyTorch server on the same weights,
    // so both sides see the same machine load (this VM's speed drifts by ±30 %).
    let mut server = if big {
        bar.set_message("starting PyTorch");
        let args = [
            "--weights".to_owned(),
            weights.display().to_string(),
            "--threads".into(),
            threads.to_string(),
        ];
        Some(TorchServer::start("bench.py", &args)?)
    } else {
        None
    };
    let (mut rust, mut rust_bf16) = (HashMap::new(), HashMap::new());
    let mut torch = serde_json::json!({});
    for &kind in &kinds {
        bar.set_message(format!("{kind}"));
        // spot-small has its own (bundled) weights; the others share the SPOT checkpoint.
        let w = crate::bundled::default_weights(kind).unwrap_or(weights.clone());
        let enc =
            Encoder::load(kind, &w, &device).map_err(|e| anyhow::anyhow!("{}", plain_error(e)))?;
        let enc16 = if args.bf16 {
            let e = Encoder::load(kind, &w, &device)
                .map_err(|e| anyhow::anyhow!("{}", plain_error(e)))?;
            Some(e.with_precision(Precision::Bf16)?)
        } else {
            None
        };
        let mut times: [Vec<f64>; 4] = Default::default();
        for i in 0..args.warmup + args.iters {
            let mut timed = |slot: usize, t: f64| {
                if i >= args.warmup {
                    times[slot].push(t);
                }
            };
            timed(0, time_step(&enc, &x)?);
            if let (Some(s), true) = (server.as_mut(), kind != EncoderKind::SpotSmall) {
                timed(1, s.step(&format!("{} fp32", kind.id()))?);
            }
            if let Some(e) = &enc16 {
                timed(2, time_step(e, &x)?);
                if let (Some(s), true) = (server.as_mut(), kind != EncoderKind::SpotSmall) {
                    timed(3, s.step(&format!("{} bf16", kind.id()))?);
                }
            }
        }
        let [ours, theirs, ours16, theirs16] = times.map(|t| (!t.is_empty()).then(|| median(t)));
        rust.insert(kind, ours.unwrap_or(f64::NAN));
        if let Some(v) = ours16 {
            rust_bf16.insert(kind, v);
        }
        if let Some(v) = theirs {
            torch[kind.id()] = v.into();
        }
        if let Some(v) = theirs16 {
            torch[format!("{}/bf16", kind.id())] = v.into();
        }
        bar.inc(1);
    }
    if let Some(s) = server {
        torch["_torch"] = s.torch.clone().into();
        s.finish()?;
    }
    let timing = [
        "--iters".to_owned(),
        args.iters.to_string(),
        "--warmup".into(),
        args.warmup.to_string(),
    ];
    let threads = ["--threads".to_owned(), threads.to_string()];
    if kinds.contains(&EncoderKind::SpotSmall) {
        let extra = [
            "--bench".to_owned(),
            "--out".into(),
            dir.join("small").display().to_string(),
            "--weights".into(),
            crate::bundled::encoder_weights().display().to_string(),
        ];
        let small = reference_timings("small.py", &[&extra[..], &timing, &threads].concat())?;
        torch["spot-small"] = small["spot-small"].clone();
        torch["_torch"] = small["_torch"].clone();
        if args.bf16 {
            bar.println(
                "spot-small: no PyTorch bf16 reference (tests/reference/small.py times fp32)",
            );
        }
    }
    bar.finish_and_clear();

    let mut table = Table::new();
    let mut header = vec![
        "encoder",
        "candle fp32 (ms/step)",
        "PyTorch fp32 (ms/step)",
        "candle / PyTorch",
    ];
    if args.bf16 {
        header.extend([
            "candle bf16 (ms/step)",
            "PyTorch bf16 autocast (ms/step)",
            "candle bf16 / PyTorch bf16",
            "candle bf16 / PyTorch fp32",
        ]);
    }
    table.load_preset(UTF8_FULL_CONDENSED).set_header(header);
    let ms = |v: Option<f64>| v.map_or("—".into(), |v| format!("{v:.1}"));
    let ratio = |a: Option<f64>, b: Option<f64>| match (a, b) {
        (Some(a), Some(b)) => format!("{:.2}", a / b),
        _ => "—".into(),
    };
    for &kind in &kinds {
        let ours = rust.get(&kind).copied();
        let theirs = torch[kind.id()].as_f64();
        let mut row = vec![
            kind.id().to_owned(),
            ms(ours),
            ms(theirs),
            ratio(ours, theirs),
        ];
        if args.bf16 {
            let ours16 = rust_bf16.get(&kind).copied();
            let theirs16 = torch
                .get(format!("{}/bf16", kind.id()))
                .and_then(|v| v.as_f64());
            row.extend([
                ms(ours16),
                ms(theirs16),
                ratio(ours16, theirs16),
                ratio(ours16, theirs),
            ]);
        }
        table.add_row(row);
    }
    println!("{table}");
    println!(
        "one step = 2 views of 224², batched; median of {} after {} warm-up; {} threads (candle and torch {}); weights {}",
        args.iters,
        args.warmup,
        candle_core::utils::get_num_threads(),
        torch["_torch"].as_str().unwrap_or("?"),
        weights.display()
    );
    Ok(())
}
