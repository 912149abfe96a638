//! `slotscope train`: behaviour cloning of the policy on cached features.
//!
//! Samples: every frame t of every demo, with the window of the T frames ending at t (the
//! first frame repeated before the start) and the H actions from t (the last action
//! repeated after the end). Loss: mean squared error on the Z-scored joint targets plus
//! binary cross-entropy on the gripper logit (the gripper is a two-valued command, decoded
//! by a hard step, so a classification loss fits it; MSE would pull it to the mean near 0).
//! AdamW; dropout only in training; a checkpoint (safetensors weights + config.json +
//! normalization.json) every `--save-every` epochs and at the end, and between them a
//! `snapshot_<steps>/` every `--snapshot-minutes`, from which `--resume` continues mid-epoch (an epoch
//! of the dense arm's windows takes over half an hour on two cores). Ctrl-C or SIGTERM (a
//! stopped `study`, `timeout`, a scheduler) saves a snapshot at the batch reached, so a stop
//! loses nothing; only a hard kill loses the batches since the last snapshot.

mod data;
mod resume;

use crate::args::{DeviceArg, GoalArg, PolicyPreset, TokenNorm, EXIT_INTERRUPTED};
use crate::session::{save_checkpoint, RunInfo};
use anyhow::{bail, Context, Result};
use candle_core::DType;
use candle_nn::{Optimizer, VarBuilder, VarMap};
use clap::{Args, ValueEnum};
use data::{batch, fit_visual, load_features, read_manifest};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use resume::{
    latest_checkpoint, read_loss_curve, remove_snapshots, resume, save_snapshot,
    save_trainer_state, TrainerState,
};
use slotscope_core::nn::init::{seeded, Fill};
use slotscope_core::nn::optim::AdamW;
use slotscope_core::policy::normalize::{Normalization, ZScore};
use slotscope_core::policy::{Policy, PolicyConfig};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::Ordering;
use std::time::Instant;

/// The initialisation of the policy's layers outside the GPT.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Init {
    /// LeRobot's N(0, 0.02) for every layer: how the bundled policies were trained, and what
    /// `train` did before. The 3-layer ReLU head and the token MLPs then start with a gain of
    /// ~0.2 a layer; on state tokens it needed ~4× the epochs (28 % after 10 vs 89 % after 5).
    All,
    /// LeRobot's init inside the GPT only; PyTorch's `nn.Linear` default for the token
    /// projectors, the proprio and goal MLPs and the action head (VQ-BeT's and the
    /// reference learner's: `GPT._init_weights` reaches only the GPT's own modules).
    GptOnly,
}

#[derive(Args, Debug)]
pub struct TrainArgs {
    /// A `slotscope features --out` folder.
    #[arg(long)]
    pub features: PathBuf,
    #[arg(long, value_enum, default_value = "2d-exact")]
    pub goal: GoalArg,
    #[arg(long, value_enum, default_value = "paper")]
    pub config: PolicyPreset,
    #[arg(long, default_value_t = 200)]
    pub epochs: u32,
    #[arg(long, default_value_t = 50)]
    pub save_every: u32,
    #[arg(long, default_value_t = 64)]
    pub batch_size: usize,
    #[arg(long, default_value_t = 1e-4)]
    pub lr: f64,
    #[arg(long, default_value_t = 1e-4)]
    pub weight_decay: f64,
    /// Seeds the initialisation and the sample order.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// How the layers outside the GPT start (the GPT itself always gets LeRobot's init).
    #[arg(long, value_enum, default_value = "gpt-only")]
    pub init: Init,
    /// Z-score the visual tokens per token and component (statistics in normalization.json,
    /// applied at rollout too). `auto`: for `state` tokens only, the paper's encoders' tokens
    /// enter unchanged. Slot tokens vary little over an episode against their offsets between
    /// slots (spot-small: ~0.15 of a 0.62 std), so `on` puts the cube's motion on the scale the
    /// learner sees.
    #[arg(long, value_enum, default_value = "auto")]
    pub normalize_tokens: TokenNorm,
    /// Dropout in training (default: the config's, 0.1). With 0 a run is fully
    /// deterministic, so a resumed run is bit-identical to an uninterrupted one.
    #[arg(long)]
    pub dropout: Option<f64>,
    /// Run folder: ckpt_<epoch>/{model.safetensors, config.json, normalization.json,
    /// optimizer.safetensors, trainer.json}, snapshot_<steps>/ (the same, mid-epoch), loss.csv,
    /// seeds.json, run.json.
    #[arg(long)]
    pub out: PathBuf,
    /// Continue the run in --out from its latest checkpoint or snapshot (weights, AdamW
    /// moments, epoch and step) up to --epochs.
    #[arg(long)]
    pub resume: bool,
    /// Minutes between the `snapshot_<steps>/` saves within and between checkpoints: what a
    /// kill loses at most. A snapshot is for `--resume` only (the sweep reads `ckpt_*`), and a
    /// resumed run is bit-identical to an uninterrupted one.
    #[arg(long, default_value_t = 15.0)]
    pub snapshot_minutes: f64,
    /// Where the policy trains: `cuda` (a binary built with `--features cuda`) for the
    /// paper's scale; the checkpoints load on either device.
    #[arg(long, value_enum, default_value = "cpu")]
    pub device: DeviceArg,
}

/// Refuses values that would panic or train nothing before anything is read or written.
fn check_hyperparameters(args: &TrainArgs) -> Result<()> {
    for (flag, v) in [
        ("--batch-size", args.batch_size as u64),
        ("--save-every", u64::from(args.save_every)),
        ("--epochs", u64::from(args.epochs)),
    ] {
        if v == 0 {
            bail!("{flag} 0: must be at least 1");
        }
    }
    if !(args.lr.is_finite() && args.lr > 0.0) {
        bail!(
            "--lr {}: must be a positive finite number (e.g. 1e-3)",
            args.lr
        );
    }
    if !(args.weight_decay.is_finite() && args.weight_decay >= 0.0) {
        bail!(
            "--weight-decay {}: must be a finite number ≥ 0",
            args.weight_decay
        );
    }
    Ok(())
}

fn init_weights(varmap: &VarMap, cfg: &PolicyConfig, seed: u64, init: Init) -> Result<()> {
    Ok(seeded(varmap, seed, |name, _, dims_of| {
        let outside_gpt = !name.starts_with("gpt.") && !name.ends_with("action_token");
        if init == Init::GptOnly && outside_gpt {
            // PyTorch's default: kaiming_uniform(a = √5) → bound 1/√fan_in, biases alike.
            let fan_in = dims_of(&name.replace(".bias", ".weight")).map_or(1, |d| d[d.len() - 1]);
            Fill::Uniform(1.0 / (fan_in as f64).sqrt())
        } else if name.ends_with("bias") {
            Fill::Zeros
        } else if name.contains("ln_") {
            Fill::Ones
        } else if name.ends_with("action_token") {
            Fill::Normal(1.0)
        } else if name.ends_with("attn.c_proj.weight") {
            Fill::Normal(0.02 / (2.0 * cfg.n_layer as f64).sqrt())
        } else {
            Fill::Normal(0.02)
        }
    })?)
}

pub fn run(args: &TrainArgs) -> Result<ExitCode> {
    // Checked first: a missing CUDA build must not leave a half-made run folder.
    let dev = crate::args::device(args.device)?;
    check_hyperparameters(args)?;
    let snapshot_every = std::time::Duration::try_from_secs_f64(args.snapshot_minutes * 60.0)
        .ok()
        .filter(|d| !d.is_zero())
        .with_context(|| {
            format!(
                "--snapshot-minutes {}: give a positive number of minutes (default 15)",
                args.snapshot_minutes
            )
        })?;
    let goal = args.goal.into();
    let mut demos = load_features(&args.features, goal)?;
    let (_, v, d) = demos[0].tokens.dims3()?;
    let mut cfg = args.config.config(goal);
    cfg.visual_tokens = v;
    cfg.visual_dim = d;
    if let Some(p) = args.dropout {
        if !(0.0..1.0).contains(&p) {
            bail!("--dropout {p}: must be in [0, 1)");
        }
        cfg.dropout = p;
    }
    let all_actions: Vec<&[f32]> = demos
        .iter()
        .flat_map(|dm| dm.actions.iter().map(|a| &a[..7]))
        .collect();
    let all_proprio: Vec<&[f32]> = demos
        .iter()
        .flat_map(|dm| dm.proprio.iter().map(|p| &p[..]))
        .collect();
    let manifest_json = read_manifest(&args.features)?;
    let zscore_tokens = match args.normalize_tokens {
        TokenNorm::Auto => manifest_json["encoder"] == "state",
        TokenNorm::On => true,
        TokenNorm::Off => false,
    };
    let norm = Normalization {
        action_joints: ZScore::fit(&all_actions),
        proprio: ZScore::fit(&all_proprio),
        visual: zscore_tokens.then(|| fit_visual(&demos)).transpose()?,
    };
    if let Some(z) = &norm.visual {
        for dm in demos.iter_mut() {
            dm.tokens = z.normalize_tensor(&dm.tokens)?;
        }
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create --out {}", args.out.display()))?;
    let _lock = crate::lock::lock_dir(&args.out, "train")?;
    let latest = latest_checkpoint(&args.out)?;
    let any_checkpoint = crate::session::run_started(&args.out);
    if any_checkpoint && !args.resume {
        bail!(
            "{} already holds checkpoints: pass --resume to continue that run, or choose another --out",
            args.out.display()
        );
    }
    if args.resume && any_checkpoint && latest.is_none() {
        bail!(
            "{} has checkpoints without trainer.json (made before training was resumable): start a new run in another --out",
            args.out.display()
        );
    }
    // The demo seeds this run trains on, for the evaluation's overlap check.
    let manifest = args.features.join("features.json");
    let seeds: Vec<u64> = manifest_json["demos"]
        .as_array()
        .map(|a| a.iter().filter_map(|d| d["seed"].as_u64()).collect())
        .unwrap_or_default();
    if let Some(s) = seeds
        .iter()
        .find(|&&s| s >= slotscope_core::evaluation::FIRST_EVAL_SEED)
    {
        bail!(
            "{} holds demo seed {s}: training uses seeds 0–9999 only (evaluation starts at 10000)",
            manifest.display()
        );
    }
    // Where the tokens came from, so rollouts use the same encoder and env.
    let text = |k: &str| manifest_json[k].as_str().unwrap_or_default().to_owned();
    let run_info = RunInfo {
        env: text("env"),
        encoder: text("encoder"),
        encoder_weights: match text("weights") {
            w if w.is_empty() => PathBuf::new(),
            w => std::path::absolute(w)?,
        },
        features: std::path::absolute(&args.features)?,
        goal,
    };

    let varmap = VarMap::new();
    let policy = Policy::new(&cfg, VarBuilder::from_varmap(&varmap, DType::F32, &dev))?;
    init_weights(&varmap, &cfg, args.seed, args.init)?;
    let mut opt = AdamW::new(
        &varmap.data().lock().unwrap(),
        candle_nn::ParamsAdamW {
            lr: args.lr,
            weight_decay: args.weight_decay,
            ..Default::default()
        },
    )?;
    let mut history: Vec<(u32, f64)> = Vec::new();
    let mut first_epoch = 1;
    // Where the first epoch run here starts: batches already done and their loss sum.
    let (mut skip, mut partial) = (0usize, (0.0f64, 0usize));
    if let Some((epoch, dir)) = latest.filter(|_| args.resume) {
        let state = resume(&dir, &varmap, &mut opt, &cfg, &norm)
            .with_context(|| format!("cannot resume from {}", dir.display()))?;
        (skip, partial) = (
            state.step,
            (f64::from_bits(state.loss_sum_bits), state.loss_count),
        );
        if state.epoch >= args.epochs {
            bail!(
                "{} is at epoch {}: pass --epochs above it to train further",
                args.out.display(),
                state.epoch
            );
        }
        if (state.batch_size, state.seed) != (args.batch_size, args.seed) {
            bail!(
                "{} was trained with --batch-size {} --seed {}: resume with the same",
                args.out.display(),
                state.batch_size,
                state.seed
            );
        }
        // Kept as decimals in trainer.json: equal up to the parse's last ulp.
        let same = |saved: Option<f64>, now: f64| {
            saved.is_none_or(|s| (s - now).abs() <= 1e-12 * now.abs().max(f64::MIN_POSITIVE))
        };
        if !same(state.lr, args.lr) || !same(state.weight_decay, args.weight_decay) {
            bail!(
                "{} was trained with --lr {} --weight-decay {}: resume with the same",
                args.out.display(),
                state.lr.unwrap_or(args.lr),
                state.weight_decay.unwrap_or(args.weight_decay)
            );
        }
        check_same_source(&args.out, &run_info)?;
        history = read_loss_curve(&args.out.join("loss.csv"))?
            .into_iter()
            .filter(|(e, _)| *e <= epoch)
            .collect();
        first_epoch = epoch + 1;
        eprintln!(
            "resuming {} at epoch {first_epoch}, batch {} ({} optimizer steps so far)",
            args.out.display(),
            skip + 1,
            opt.steps()
        );
    }
    // Written once the run is accepted: a refused --resume leaves the run's records as
    // they were (eval's overlap check reads seeds.json).
    crate::files::write_bytes(&args.out.join("seeds.json"), serde_json::to_string(&seeds)?)?;
    crate::files::write_bytes(
        &args.out.join("run.json"),
        serde_json::to_string_pretty(&run_info)?,
    )?;
    let samples: Vec<(usize, usize)> = demos
        .iter()
        .enumerate()
        .flat_map(|(i, dm)| (0..dm.actions.len()).map(move |t| (i, t)))
        .collect();
    let steps_per_epoch = samples.len().div_ceil(args.batch_size);
    if skip >= steps_per_epoch {
        bail!(
            "{} was saved at batch {skip} of an epoch of {steps_per_epoch}: resume with the same features",
            args.out.display()
        );
    }
    let interrupted = crate::term::on_interrupt()?;
    let bar = crate::term::bar((args.epochs as usize * steps_per_epoch) as u64, "steps");
    bar.set_position(((first_epoch - 1) as usize * steps_per_epoch + skip) as u64);
    let start = Instant::now();
    let mut last_save = Instant::now();
    for epoch in first_epoch..=args.epochs {
        // One RNG per epoch, so a resumed run shuffles exactly as an uninterrupted one.
        let mut rng = rand::rngs::StdRng::seed_from_u64(args.seed ^ ((epoch as u64) << 32));
        let mut order = samples.clone();
        order.shuffle(&mut rng);
        let (mut sum, mut count) = std::mem::take(&mut partial);
        let first = std::mem::take(&mut skip);
        for (i, chunk) in order.chunks(args.batch_size).enumerate().skip(first) {
            let (inputs, target) = batch(&demos, chunk, &cfg, &norm, &dev)?;
            // Dropout from (seed, step): a run repeats, and a resumed one draws as if unbroken.
            slotscope_core::nn::ops::seed_dropout(args.seed ^ (opt.steps() as u64).rotate_left(32));
            let pred = policy.forward(&inputs, true)?;
            let loss = slotscope_core::policy::loss::bc_loss(&pred, &target)?;
            let value = loss.to_scalar::<f32>()?;
            if !value.is_finite() {
                bail!(
                    "the loss is {value} at epoch {epoch}, batch {}: training diverged; lower --lr (now {}) \
                     and start a new run in another --out (--resume would repeat this run, divergence included)",
                    i + 1,
                    args.lr
                );
            }
            opt.backward_step(&loss)?;
            sum += value as f64 * chunk.len() as f64;
            count += chunk.len();
            bar.inc(1);
            // The epoch's last batch is saved below, after its loss line.
            let stop = interrupted.load(Ordering::SeqCst);
            if (stop || last_save.elapsed() >= snapshot_every) && i + 1 < steps_per_epoch {
                let state = TrainerState::at(epoch - 1, &opt, args, (i + 1, sum, count));
                save_snapshot(&args.out, &varmap, &cfg, &norm, &opt, &state)?;
                crate::term::note(
                    &bar,
                    format!(
                        "snapshot at epoch {epoch}, batch {}/{steps_per_epoch} ({:.0} s)",
                        i + 1,
                        start.elapsed().as_secs_f64()
                    ),
                );
                last_save = Instant::now();
                if stop {
                    return Ok(stopped(&bar, &args.out));
                }
            }
        }
        let mean = sum / count as f64;
        bar.set_message(format!("epoch {epoch}: loss {mean:.4}"));
        crate::term::note(
            &bar,
            format!(
                "epoch {epoch}/{}: mean loss {mean:.5} ({:.0} s)",
                args.epochs,
                start.elapsed().as_secs_f64()
            ),
        );
        history.push((epoch, mean));
        let curve: String = std::iter::once("epoch,loss\n".to_owned())
            .chain(history.iter().map(|(e, l)| format!("{e},{l}\n")))
            .collect();
        crate::files::write_bytes(&args.out.join("loss.csv"), curve)?;
        if epoch % args.save_every == 0 || epoch == args.epochs {
            // The checkpoint folder appears only complete: a kill inside the save leaves
            // the previous checkpoint the newest, and --resume redoes this epoch.
            let dir = crate::session::checkpoint_dir(&args.out, epoch);
            crate::files::write_dir_atomic(&dir, |tmp| {
                save_checkpoint(tmp, &varmap, &cfg, &norm)?;
                crate::fault::point("train:checkpoint-half-saved");
                save_trainer_state(tmp, &opt, &TrainerState::at(epoch, &opt, args, (0, 0.0, 0)))
            })?;
            crate::fault::point("train:checkpoint-saved");
            // An older snapshot would only lose this checkpoint's epochs to a resume.
            remove_snapshots(&args.out, usize::MAX)?;
            last_save = Instant::now();
        } else if last_save.elapsed() >= snapshot_every || interrupted.load(Ordering::SeqCst) {
            let state = TrainerState::at(epoch, &opt, args, (0, 0.0, 0));
            save_snapshot(&args.out, &varmap, &cfg, &norm, &opt, &state)?;
            last_save = Instant::now();
        }
        if interrupted.load(Ordering::SeqCst) && epoch < args.epochs {
            return Ok(stopped(&bar, &args.out));
        }
    }
    bar.finish_and_clear();
    let mut t = crate::term::table(["epoch", "mean loss"]);
    let trained = args.epochs + 1 - first_epoch;
    for (e, l) in &history {
        t.add_row([e.to_string(), format!("{l:.5}")]);
    }
    println!("{t}");
    println!(
        "{} demos, {} samples, {trained} epochs in {:.1} s; checkpoints in {}",
        demos.len(),
        samples.len(),
        start.elapsed().as_secs_f64(),
        args.out.display()
    );
    Ok(ExitCode::SUCCESS)
}

/// Refuses to resume a run on tokens of another encoder, env or goal mode than its
/// `run.json` names (a features folder may move; what made the tokens may not change).
fn check_same_source(out: &Path, now: &RunInfo) -> Result<()> {
    let path = out.join("run.json");
    let Ok(text) = std::fs::read_to_string(&path) else {
        return Ok(());
    };
    let was: RunInfo =
        serde_json::from_str(&text).with_context(|| format!("bad {}", path.display()))?;
    let key = |r: &RunInfo| {
        (
            r.env.clone(),
            r.encoder.clone(),
            r.encoder_weights.clone(),
            r.goal,
        )
    };
    if key(&was) != key(now) {
        bail!(
            "{} was trained on {} tokens of {} ({}, goal {:?}): resume with --features of the same \
             encoder and weights and the same --goal, or start a new run in another --out",
            out.display(),
            was.encoder,
            was.env,
            was.encoder_weights.display(),
            was.goal
        );
    }
    Ok(())
}

/// The exit of a run stopped by Ctrl-C or SIGTERM, its snapshot or checkpoint just saved.
fn stopped(bar: &indicatif::ProgressBar, out: &Path) -> ExitCode {
    bar.abandon();
    eprintln!(
        "interrupted: saved where it stopped; continue with the same command and --resume (into {})",
        out.display()
    );
    ExitCode::from(EXIT_INTERRUPTED)
}
