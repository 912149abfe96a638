//! `slotscope bench encoder`: each encoder on one policy step (both 224² views, batched),
//! against the PyTorch reference on the same machine, images and weights, in one run.

use crate::cli::BenchEncoderArgs;
use crate::encode::load_image;
use anyhow::{bail, Context, Result};
use candle_core::Device;
use comfy_table::{presets::UTF8_FULL_CONDENSED, Table};
use indicatif::{ProgressBar, ProgressStyle};
use slotscope_core::encoders::{plain_error, preprocess, Encoder, EncoderKind};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

fn reference_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/reference")
}

fn python() -> PathBuf {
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

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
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
    let bar = ProgressBar::new(kinds.len() as u64 + 1)
        .with_style(ProgressStyle::with_template("{bar:30} {pos}/{len} {msg}").unwrap());
    let mut rust = HashMap::new();
    for &kind in &kinds {
        bar.set_message(format!("candle {kind}"));
        // spot-small has its own (bundled) weights; the others share the SPOT checkpoint.
        let w = crate::bundled::default_weights(kind).unwrap_or(weights.clone());
        let enc =
            Encoder::load(kind, &w, &device).map_err(|e| anyhow::anyhow!("{}", plain_error(e)))?;
        let mut times = Vec::new();
        for i in 0..args.warmup + args.iters {
            let t0 = Instant::now();
            std::hint::black_box(enc.encode(&x)?);
            if i >= args.warmup {
                times.push(t0.elapsed().as_secs_f64() * 1e3);
            }
        }
        rust.insert(kind, median(times));
        bar.inc(1);
    }
    bar.set_message("PyTorch");
    let timing = [
        "--iters".to_owned(),
        args.iters.to_string(),
        "--warmup".into(),
        args.warmup.to_string(),
    ];
    let threads = [
        "--threads".to_owned(),
        candle_core::utils::get_num_threads().to_string(),
    ];
    let mut torch = serde_json::json!({});
    if big {
        let mut extra = vec!["--weights".to_owned(), weights.display().to_string()];
        if args.bf16 {
            extra.push("--bf16".into());
        }
        torch = reference_timings("bench.py", &[&extra[..], &timing, &threads].concat())?;
    }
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
    }
    bar.finish_and_clear();

    let mut table = Table::new();
    table.load_preset(UTF8_FULL_CONDENSED).set_header([
        "encoder",
        "candle fp32 (ms/step)",
        "PyTorch fp32 (ms/step)",
        "candle / PyTorch",
        "PyTorch bf16 autocast (ms/step)",
    ]);
    for &kind in &kinds {
        let ours = rust[&kind];
        let theirs = torch[kind.id()].as_f64().unwrap_or(f64::NAN);
        let bf16 = torch
            .get(format!("{}/bf16", kind.id()))
            .and_then(|v| v.as_f64());
        table.add_row([
            kind.id().to_owned(),
            format!("{ours:.1}"),
            format!("{theirs:.1}"),
            format!("{:.2}", ours / theirs),
            bf16.map_or("—".into(), |v| format!("{v:.1}")),
        ]);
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
