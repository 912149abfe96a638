//! `slotscope bench policy`: a policy preset (`--config`, 2d-exact goal) on one policy step (batch 1;
//! fp32, and with bf16 dense layers against PyTorch fp32 and PyTorch's bf16 autocast) and one
//! AdamW training step (batch 32), candle against PyTorch (`tests/reference/bench_policy.py`,
//! a timing server) on the same machine in the same run, alternating step by step.

use super::reference::{median, TorchServer};
use crate::args::PolicyPreset;
use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use candle_nn::{Optimizer, VarBuilder, VarMap};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use slotscope_core::encoders::Precision;
use slotscope_core::policy::{GoalMode, Policy, PolicyConfig, PolicyInputs};
use std::time::Instant;

#[derive(Args, Debug)]
pub struct BenchPolicyArgs {
    #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u32).range(1..))]
    pub iters: u32,
    #[arg(long, default_value_t = 3)]
    pub warmup: u32,
    /// Batch of the training step.
    #[arg(long, default_value_t = 32, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    pub batch: usize,
    /// The policy preset (`small`: 14 visual tokens of 64 per frame, spot-small's shape;
    /// `paper`: 14 of 256, SPOT's).
    #[arg(long, value_enum, default_value = "paper")]
    pub config: PolicyPreset,
    /// Shape the visual tokens as this encoder's (tokens per frame and width), e.g. `dense`
    /// for the study's dense arm; default: 14 slots, 64 wide (`small`) or 256 (`paper`).
    #[arg(long, value_enum)]
    pub encoder: Option<crate::args::EncoderArg>,
}

/// One call of `f`, in milliseconds.
fn time_ms(f: impl FnOnce() -> Result<()>) -> Result<f64> {
    let t0 = Instant::now();
    f()?;
    Ok(t0.elapsed().as_secs_f64() * 1e3)
}

fn inputs(b: usize, cfg: &PolicyConfig, dev: &Device) -> Result<PolicyInputs> {
    Ok(PolicyInputs {
        visual: Tensor::randn(0f32, 1.0, (b, 5, cfg.visual_tokens, cfg.visual_dim), dev)?,
        proprio: Tensor::randn(0f32, 1.0, (b, 5, 7), dev)?,
        goal: Some(Tensor::rand(0f32, 1.0, (b, 5, 4), dev)?),
    })
}

pub fn run(args: &BenchPolicyArgs) -> Result<()> {
    let dev = Device::Cpu;
    let mut cfg = args.config.config(GoalMode::TwoDExact);
    if args.config != crate::args::PolicyPreset::Paper {
        cfg.visual_dim = 64; // spot-small's slots
    }
    if let Some(e) = args.encoder {
        let kind = slotscope_core::encoders::EncoderKind::from(e);
        cfg.visual_tokens = kind.tokens_per_frame();
        cfg.visual_dim = kind.token_dim();
    }
    let preset = format!("{:?}", args.config).to_lowercase();
    let varmap = VarMap::new();
    let policy = Policy::new(&cfg, VarBuilder::from_varmap(&varmap, DType::F32, &dev))?;
    // Inference on plain tensors, as a loaded checkpoint gives them (a Var carries a
    // gradient graph, which keeps every product on candle's differentiable path).
    let plain = |varmap: &VarMap| -> std::collections::HashMap<String, Tensor> {
        let data = varmap.data().lock().unwrap();
        data.iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
            .collect()
    };
    let frozen = Policy::new(
        &cfg,
        VarBuilder::from_tensors(plain(&varmap), DType::F32, &dev),
    )?;
    let bf16 = Policy::new(
        &cfg,
        VarBuilder::from_tensors(plain(&varmap), DType::F32, &dev),
    )?
    .with_precision(Precision::Bf16)?;
    let x1 = inputs(1, &cfg, &dev)?;
    let xb = inputs(args.batch, &cfg, &dev)?;
    let y = Tensor::rand(0f32, 1.0, (args.batch, 10, 8), &dev)?;
    // The optimizer `train` runs (candle-nn's AdamW formula, in place on the CPU).
    let mut opt = slotscope_core::nn::optim::AdamW::new(
        &varmap.data().lock().unwrap(),
        candle_nn::ParamsAdamW {
            lr: 1e-4,
            ..Default::default()
        },
    )?;
    let threads = candle_core::utils::get_num_threads();
    let mut torch = TorchServer::start(
        "bench_policy.py",
        &[
            "--threads".to_owned(),
            threads.to_string(),
            "--batch".into(),
            args.batch.to_string(),
            "--config".into(),
            preset.clone(),
            "--tokens".into(),
            cfg.visual_tokens.to_string(),
            "--token-dim".into(),
            cfg.visual_dim.to_string(),
        ],
    )?;
    // Step by step, candle then PyTorch, so both see the same machine load.
    let train_iters = (args.iters / 4).max(3);
    let bar = ProgressBar::new(u64::from(args.warmup + args.iters + 1 + train_iters))
        .with_style(ProgressStyle::with_template("{bar:30} {pos}/{len} {msg}").unwrap());
    let mut t: [Vec<f64>; 6] = Default::default();
    bar.set_message("policy steps");
    for i in 0..args.warmup + args.iters {
        let ms = [
            time_ms(|| Ok(frozen.forward(&x1, false).map(|_| ())?))?,
            torch.step("fp32")?,
            time_ms(|| Ok(bf16.forward(&x1, false).map(|_| ())?))?,
            torch.step("bf16")?,
        ];
        if i >= args.warmup {
            ms.iter().zip(&mut t).for_each(|(v, t)| t.push(*v));
        }
        bar.inc(1);
    }
    bar.set_message(format!("training steps, batch {}", args.batch));
    for i in 0..1 + train_iters {
        let ours = time_ms(|| {
            let loss = slotscope_core::policy::loss::bc_loss(&policy.forward(&xb, true)?, &y)?;
            opt.backward_step(&loss)?;
            Ok(())
        })?;
        let theirs = torch.step("train")?;
        if i >= 1 {
            t[4].push(ours);
            t[5].push(theirs);
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let version = torch.torch.clone();
    torch.finish()?;
    let [infer, torch_infer, infer_bf16, torch_bf16, train, torch_train] = t.map(median);
    let mut table = crate::term::table([
        format!(
            "{preset} policy (2d-exact), {} visual tokens of {} per frame",
            cfg.visual_tokens, cfg.visual_dim
        ),
        "candle (ms)".into(),
        "PyTorch (ms)".into(),
        "candle / PyTorch".into(),
    ]);
    let rows = [
        (
            "one policy step, batch 1 (fp32)".to_owned(),
            infer,
            torch_infer,
        ),
        (
            "one policy step, batch 1: bf16 dense layers / PyTorch fp32".to_owned(),
            infer_bf16,
            torch_infer,
        ),
        (
            "one policy step, batch 1: bf16 dense layers / PyTorch bf16 autocast".to_owned(),
            infer_bf16,
            torch_bf16,
        ),
        (
            format!("one training step, batch {} (fp32)", args.batch),
            train,
            torch_train,
        ),
    ];
    for (name, ours, theirs) in rows {
        table.add_row([
            name,
            format!("{ours:.2}"),
            format!("{theirs:.2}"),
            format!("{:.2}", ours / theirs),
        ]);
    }
    println!("{table}");
    let per_s = |ms: f64| args.batch as f64 * 1e3 / ms;
    println!(
        "training throughput, batch {}: candle {:.1} samples/s, PyTorch {:.1} samples/s; CPU: {}",
        args.batch,
        per_s(train),
        per_s(torch_train),
        cpu_model()
    );
    println!(
        "medians of {} policy steps after {} warm-up and of {train_iters} training steps after 1, \
         alternating candle and PyTorch step by step; {threads} threads; torch {version}",
        args.iters, args.warmup
    );
    Ok(())
}

/// The CPU's model name (`/proc/cpuinfo`), for every benchmark table.
pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_owned())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}
