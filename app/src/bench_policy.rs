//! `slotscope bench policy`: the paper's policy (2d-exact goal) on one policy step (batch 1)
//! and one AdamW training step (batch 32), candle against PyTorch (`tests/reference/bench_policy.py`)
//! on the same machine in the same run.

use crate::cli::BenchPolicyArgs;
use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::{Optimizer, VarBuilder, VarMap};
use comfy_table::{presets::UTF8_FULL_CONDENSED, Table};
use slotscope_core::policy::{GoalMode, Policy, PolicyConfig, PolicyInputs};
use std::path::Path;
use std::time::Instant;

fn median_ms(mut f: impl FnMut() -> Result<()>, warmup: u32, iters: u32) -> Result<f64> {
    let mut t = Vec::new();
    for i in 0..warmup + iters {
        let t0 = Instant::now();
        f()?;
        if i >= warmup {
            t.push(t0.elapsed().as_secs_f64() * 1e3);
        }
    }
    t.sort_by(|a, b| a.partial_cmp(b).unwrap());
    Ok(t[t.len() / 2])
}

fn inputs(b: usize, dev: &Device) -> Result<PolicyInputs> {
    Ok(PolicyInputs {
        visual: Tensor::randn(0f32, 1.0, (b, 5, 14, 256), dev)?,
        proprio: Tensor::randn(0f32, 1.0, (b, 5, 7), dev)?,
        goal: Some(Tensor::rand(0f32, 1.0, (b, 5, 4), dev)?),
    })
}

pub fn run(args: &BenchPolicyArgs) -> Result<()> {
    let dev = Device::Cpu;
    let cfg = PolicyConfig::paper(GoalMode::TwoDExact);
    let varmap = VarMap::new();
    let policy = Policy::new(&cfg, VarBuilder::from_varmap(&varmap, DType::F32, &dev))?;
    // Inference on plain tensors, as a loaded checkpoint gives them (a Var carries a
    // gradient graph, which keeps every product on candle's differentiable path).
    let frozen: std::collections::HashMap<String, Tensor> = varmap
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
        .collect();
    let frozen = Policy::new(&cfg, VarBuilder::from_tensors(frozen, DType::F32, &dev))?;
    let x1 = inputs(1, &dev)?;
    let infer = median_ms(
        || Ok(frozen.forward(&x1, false).map(|_| ())?),
        args.warmup,
        args.iters,
    )?;
    let xb = inputs(args.batch, &dev)?;
    let y = Tensor::rand(0f32, 1.0, (args.batch, 10, 8), &dev)?;
    let mut opt = candle_nn::AdamW::new(
        varmap.all_vars(),
        candle_nn::ParamsAdamW {
            lr: 1e-4,
            ..Default::default()
        },
    )?;
    let train = median_ms(
        || {
            let loss = crate::train::bc_loss(&policy.forward(&xb, true)?, &y)?;
            opt.backward_step(&loss)?;
            Ok(())
        },
        1,
        (args.iters / 4).max(3),
    )?;
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/reference/bench_policy.py");
    let o = std::process::Command::new(crate::python::venv_dir().join("bin/python"))
        .arg(script)
        .args([
            "--iters",
            &args.iters.to_string(),
            "--warmup",
            &args.warmup.to_string(),
            "--batch",
            &args.batch.to_string(),
        ])
        .args([
            "--threads",
            &candle_core::utils::get_num_threads().to_string(),
        ])
        .output()
        .context("running tests/reference/bench_policy.py")?;
    if !o.status.success() {
        bail!(
            "tests/reference/bench_policy.py failed:\n{}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
    let torch: serde_json::Value = serde_json::from_slice(o.stdout.trim_ascii())?;
    let mut t = Table::new();
    t.load_preset(UTF8_FULL_CONDENSED).set_header([
        "paper policy (2d-exact)",
        "candle (ms)",
        "PyTorch (ms)",
        "candle / PyTorch",
    ]);
    for (name, ours, key) in [
        ("one policy step, batch 1", infer, "infer"),
        (
            &*format!("one training step, batch {}", args.batch),
            train,
            "train",
        ),
    ] {
        let theirs = torch[key].as_f64().unwrap_or(f64::NAN);
        t.add_row([
            name.to_owned(),
            format!("{ours:.2}"),
            format!("{theirs:.2}"),
            format!("{:.2}", ours / theirs),
        ]);
    }
    println!("{t}");
    println!(
        "median of {} after {} warm-up; {} threads; torch {}",
        args.iters,
        args.warmup,
        candle_core::utils::get_num_threads(),
        torch["_torch"].as_str().unwrap_or("?")
    );
    Ok(())
}
