//! `slotscope train-encoder`: trains the small slot encoder (`spot-small`) on the renders
//! of `slotscope frames` folders and reports its slot binding on held-out frames.
//!
//! Objective: slot-mask supervision from the simulator segmentation
//! ([`slotscope_core::encoders::supervision`]; privileged, training only). Output
//! (`--out`): `encoder.safetensors` in SPOT's key naming
//! (`encoder.*`, `slot_attn.*`, loaded by the same code as the released SPOT checkpoint),
//! `train.json` (command, data, time, loss curve, binding), `binding.md`.
//!
//! With `--positions` (state features of the same demos, `features --encoder state`) a second
//! term asks the cube's and the goal's slot for the object's world position
//! ([`slotscope_core::encoders::supervision::position_loss`]); `--init` fine-tunes an
//! existing spot-small checkpoint instead of starting from a seeded one.

mod images;
mod positions;

use crate::args::EncoderArg;
use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::{Optimizer, VarBuilder, VarMap};
use clap::Args;
use comfy_table::{presets::UTF8_FULL_CONDENSED, Table};
pub use images::ImageSet;
use positions::PositionHeads;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use slotscope_core::binding::{BindingTable, OBJECTS};
use slotscope_core::encoders::supervision::{class_weights, mask_loss, position_loss};
use slotscope_core::encoders::PATCHES;
use slotscope_core::encoders::{plain_error, Encoder, EncoderKind};
use slotscope_core::nn::init::{seeded, Fill};
use slotscope_core::nn::optim::AdamW;
use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Args, Debug)]
pub struct BindingArgs {
    /// `slotscope frames` folders (held-out seeds, ≥ 10000, for a fair number).
    #[arg(long, required = true)]
    pub frames: Vec<PathBuf>,
    #[arg(long, value_enum, default_value = "spot-small")]
    pub encoder: EncoderArg,
    /// Default for spot-small: the bundled weights.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Every N-th step of each demo.
    #[arg(long, default_value_t = 1)]
    pub stride: usize,
    /// Also write the table as markdown to this file.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct TrainEncoderArgs {
    /// `slotscope frames --out` folders to train on (repeat the flag: both tasks).
    #[arg(long, required = true)]
    pub frames: Vec<PathBuf>,
    /// Frames folders of held-out seeds (≥ 10000) for the binding report.
    #[arg(long)]
    pub heldout: Vec<PathBuf>,
    /// Every N-th step of each demo (consecutive frames are near duplicates).
    #[arg(long, default_value_t = 2)]
    pub stride: usize,
    #[arg(long, default_value_t = 1)]
    pub heldout_stride: usize,
    /// Only the first N demos of each --frames folder.
    #[arg(long)]
    pub max_demos: Option<usize>,
    #[arg(long, default_value_t = 6)]
    pub epochs: u32,
    #[arg(long, default_value_t = 32)]
    pub batch_size: usize,
    /// Peak learning rate (warm-up, then cosine decay to a tenth).
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output folder (required: the bundled encoder is never overwritten by default; see
    /// scripts/train_bundled.sh for that).
    #[arg(long)]
    pub out: PathBuf,
    /// Start from this spot-small checkpoint (`encoder.safetensors`) instead of a seeded one.
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// `features --encoder state` folders of the same demos, one per --frames folder in its
    /// order: adds the position term (cube and goal slot → world position).
    #[arg(long)]
    pub positions: Vec<PathBuf>,
    /// Weight of the position term against the mask cross-entropy.
    #[arg(long, default_value_t = 1.0)]
    pub position_weight: f64,
}

/// A variable's name in SPOT's checkpoint naming (`vit.*` → `encoder.*`; the rest as is).
fn spot_key(name: &str) -> String {
    match name.strip_prefix("vit.") {
        Some(rest) => format!("encoder.{rest}"),
        None => name.to_owned(),
    }
}

/// Overwrites the freshly built variables with a spot-small checkpoint's (SPOT's names).
fn load_init(varmap: &VarMap, path: &std::path::Path) -> Result<()> {
    let file = candle_core::safetensors::load(path, &Device::Cpu)
        .with_context(|| format!("cannot read --init {}", path.display()))?;
    for (name, var) in varmap.data().lock().unwrap().iter() {
        let key = spot_key(name);
        let t = file.get(&key).with_context(|| {
            format!(
                "--init {}: no {key}; pass a spot-small encoder.safetensors",
                path.display()
            )
        })?;
        if t.dims() != var.dims() {
            bail!(
                "--init {}: {key} is {:?}, spot-small needs {:?}",
                path.display(),
                t.dims(),
                var.dims()
            );
        }
        var.set(t)?;
    }
    Ok(())
}

/// Mean best-slot IoU per object, per (env, camera): the binding of the recordings issue,
/// averaged over the images where the object is in view.
#[derive(Clone, Debug, serde::Serialize)]
pub struct BindingRow {
    pub env: String,
    pub camera: String,
    pub images: usize,
    /// Object name → (mean best IoU, images with the object in view).
    pub objects: Vec<(String, f64, usize)>,
}

pub fn binding_report(
    encoder: &Encoder,
    set: &ImageSet,
    cameras: &[String],
) -> Result<Vec<BindingRow>> {
    let mut acc: HashMap<(String, usize), (usize, [(f64, usize); OBJECTS.len()])> = HashMap::new();
    let idx: Vec<usize> = (0..set.len()).collect();
    for chunk in idx.chunks(32) {
        let (pixels, _) = set.batch(chunk, encoder.device())?;
        let out = encoder.encode(&pixels)?;
        let winners = out
            .masks
            .context("binding needs an encoder with slots")?
            .argmax(candle_core::D::Minus1)?
            .to_vec2::<u32>()?;
        for (w, &i) in winners.iter().zip(chunk) {
            let labels = &set.labels[i * PATCHES..(i + 1) * PATCHES];
            let table = BindingTable::new(w, labels, encoder.kind().tokens_per_image());
            let e = acc
                .entry(set.source[i].clone())
                .or_insert((0, [(0.0, 0); OBJECTS.len()]));
            e.0 += 1;
            for (o, obj) in OBJECTS.iter().enumerate() {
                if let Some((_, iou)) = table.best_slot(*obj) {
                    e.1[o].0 += iou;
                    e.1[o].1 += 1;
                }
            }
        }
    }
    let mut rows: Vec<BindingRow> = acc
        .into_iter()
        .map(|((env, cam), (images, sums))| BindingRow {
            env,
            camera: cameras.get(cam).cloned().unwrap_or_else(|| cam.to_string()),
            images,
            objects: OBJECTS
                .iter()
                .zip(sums)
                .map(|(o, (s, n))| {
                    (
                        o.name().to_owned(),
                        if n > 0 { s / n as f64 } else { f64::NAN },
                        n,
                    )
                })
                .collect(),
        })
        .collect();
    rows.sort_by(|a, b| (&a.env, &a.camera).cmp(&(&b.env, &b.camera)));
    Ok(rows)
}

/// The binding rows as a table: `markdown` for files, box drawing for the terminal.
pub fn binding_table(rows: &[BindingRow], markdown: bool) -> Table {
    let mut t = Table::new();
    t.load_preset(if markdown {
        comfy_table::presets::ASCII_MARKDOWN
    } else {
        UTF8_FULL_CONDENSED
    });
    let mut header = vec!["env".to_owned(), "camera".into(), "images".into()];
    header.extend(OBJECTS.iter().map(|o| o.name().to_owned()));
    t.set_header(header);
    for r in rows {
        let mut cells = vec![r.env.clone(), r.camera.clone(), r.images.to_string()];
        cells.extend(r.objects.iter().map(|(_, iou, n)| {
            if *n == 0 {
                "–".to_owned()
            } else {
                format!("{iou:.3}")
            }
        }));
        t.add_row(cells);
    }
    t
}

/// ViT-style initialisation from a seeded RNG: N(0, 0.02) for the ViT's weights and
/// embeddings, U(±1/√fan_in) for the slot-attention layers (PyTorch's default scale),
/// N(0, 1) slot initialisations, zero biases, unit LayerNorms.
fn init_weights(varmap: &VarMap, seed: u64) -> Result<()> {
    Ok(seeded(varmap, seed, |name, dims, _| {
        let leaf = name.rsplit('.').next().unwrap_or("");
        if leaf.starts_with("bias") {
            Fill::Zeros
        } else if name.contains("norm") && leaf == "weight" {
            Fill::Ones
        } else if name.ends_with("slots_init.weight") {
            Fill::Normal(1.0)
        } else if name.starts_with("slot_attn.") {
            Fill::Uniform((*dims.last().unwrap() as f64).powf(-0.5))
        } else {
            Fill::Normal(0.02)
        }
    })?)
}

/// The trained variables under SPOT's checkpoint names (`vit.*` → `encoder.*`).
fn spot_named(varmap: &VarMap) -> Result<HashMap<String, Tensor>> {
    let data = varmap.data().lock().unwrap();
    Ok(data
        .iter()
        .map(|(k, v)| (spot_key(k), v.as_tensor().clone()))
        .collect())
}

/// `slotscope binding`: the held-out binding table of any slot encoder.
pub fn binding(args: &BindingArgs) -> Result<()> {
    let kind: EncoderKind = args.encoder.into();
    if !kind.has_slots() {
        bail!("--encoder {kind} has no slots; binding needs spot or spot-small");
    }
    let weights = match (&args.weights, crate::assets::default_weights(kind)) {
        (Some(w), _) => w.clone(),
        (None, Some(w)) => w,
        (None, None) => bail!("--encoder {kind} needs --weights"),
    };
    let encoder = crate::tokens::load_encoder(kind, &weights, &Device::Cpu)?;
    let set = ImageSet::load(&args.frames, args.stride, None, &[])?;
    let rows = binding_report(&encoder, &set, &CAMERAS.map(String::from))?;
    println!("{}", binding_table(&rows, false));
    if let Some(out) = &args.out {
        std::fs::write(out, format!("{}\n", binding_table(&rows, true)))
            .with_context(|| format!("cannot write --out {}", out.display()))?;
    }
    println!("{} images; weights {}", set.len(), weights.display());
    Ok(())
}

/// The frames' camera order (`slotscope_sim`'s).
const CAMERAS: [&str; 2] = ["base_camera", "side_camera"];

pub fn run(args: &TrainEncoderArgs) -> Result<()> {
    run_inner(args).map_err(|e| match e.downcast::<candle_core::Error>() {
        Ok(c) => anyhow::Error::new(plain_error(c)),
        Err(e) => e,
    })
}

fn run_inner(args: &TrainEncoderArgs) -> Result<()> {
    let weights = args.out.join("encoder.safetensors");
    let start = Instant::now();
    let train = ImageSet::load(&args.frames, args.stride, args.max_demos, &args.positions)?;
    let heldout = ImageSet::load(&args.heldout, args.heldout_stride, None, &[])?;
    if train.is_empty() {
        bail!("no training images in --frames");
    }
    // Created only once the data is there: a run refused above leaves no empty folder.
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create --out {}", args.out.display()))?;
    let cameras = CAMERAS.map(String::from);
    let dev = Device::Cpu;
    let kind = EncoderKind::SpotSmall;
    let varmap = VarMap::new();
    let encoder = Encoder::new(
        kind,
        VarBuilder::from_varmap(&varmap, DType::F32, &dev),
        "training".into(),
    )?;
    init_weights(&varmap, args.seed)?;
    if let Some(init) = &args.init {
        load_init(&varmap, init)?;
    }
    let aux = VarMap::new();
    let heads = if train.has_positions() {
        Some(PositionHeads::new(
            kind.token_dim(),
            VarBuilder::from_varmap(&aux, DType::F32, &dev),
        )?)
    } else {
        None
    };
    let stats = train.position_stats();
    let counts = train.role_counts();
    let w = class_weights(&counts);
    let weights_t = Tensor::new(&w, &dev)?;
    let mut vars = varmap.data().lock().unwrap().clone();
    vars.extend(
        aux.data()
            .lock()
            .unwrap()
            .iter()
            .map(|(k, v)| (format!("aux.{k}"), v.clone())),
    );
    let mut opt = AdamW::new(
        &vars,
        candle_nn::ParamsAdamW {
            lr: args.lr,
            weight_decay: 0.0,
            ..Default::default()
        },
    )?;
    let steps_per_epoch = train.len().div_ceil(args.batch_size);
    let total_steps = args.epochs as usize * steps_per_epoch;
    let bar = crate::term::bar(total_steps as u64, "steps");
    eprintln!(
        "train-encoder: {} training images, {} held-out, role weights {:?}",
        train.len(),
        heldout.len(),
        w.map(|x| (x * 100.0).round() / 100.0)
    );
    let mut curve = Vec::new();
    let mut position_curve = Vec::new();
    let mut step = 0usize;
    for epoch in 1..=args.epochs {
        let mut rng = rand::rngs::StdRng::seed_from_u64(args.seed ^ ((epoch as u64) << 32));
        let mut order: Vec<usize> = (0..train.len()).collect();
        order.shuffle(&mut rng);
        let (mut sum, mut n, mut pos_sum) = (0.0, 0usize, 0.0);
        for chunk in order.chunks(args.batch_size) {
            // Linear warm-up over the first 5 % of steps, then cosine decay to 10 %.
            let warm = (total_steps / 20).max(1);
            let lr = if step < warm {
                args.lr * (step + 1) as f64 / warm as f64
            } else {
                let p = (step - warm) as f64 / (total_steps - warm).max(1) as f64;
                args.lr * (0.1 + 0.9 * 0.5 * (1.0 + (std::f64::consts::PI * p).cos()))
            };
            opt.set_learning_rate(lr);
            let (pixels, roles) = train.batch(chunk, &dev)?;
            let out = encoder.encode(&pixels)?;
            let masks = out.masks.as_ref().expect("spot-small has slots");
            let mut loss = mask_loss(masks, &roles, &weights_t)?;
            if let Some(heads) = &heads {
                let (pos, seen, base) = train.targets(chunk, &stats, &dev)?;
                let mut term = Tensor::zeros((), DType::F32, &dev)?;
                for (k, pred) in heads.forward(&out.tokens, &base)?.iter().enumerate() {
                    let target = pos.narrow(1, 3 * k, 3)?;
                    let present = seen.narrow(1, k, 1)?.squeeze(1)?;
                    term = (term + position_loss(pred, &target, &present)?)?;
                }
                pos_sum += term.to_scalar::<f32>()? as f64 * chunk.len() as f64;
                loss = (loss + (term * args.position_weight)?)?;
            }
            opt.backward_step(&loss)?;
            let l = loss.to_scalar::<f32>()? as f64;
            sum += l * chunk.len() as f64;
            n += chunk.len();
            step += 1;
            bar.set_message(format!("epoch {epoch}/{}: loss {l:.4}", args.epochs));
            bar.inc(1);
        }
        curve.push((epoch, sum / n as f64));
        let pos_note = if heads.is_some() {
            position_curve.push((epoch, pos_sum / n as f64));
            format!(", position term {:.4}", pos_sum / n as f64)
        } else {
            String::new()
        };
        crate::term::note(
            &bar,
            format!(
                "epoch {epoch}: mean loss {:.4}{pos_note} ({:.0} s)",
                sum / n as f64,
                start.elapsed().as_secs_f64()
            ),
        );
        crate::data::save_atomic(&spot_named(&varmap)?, &weights)?;
    }
    bar.finish_and_clear();
    let train_secs = start.elapsed().as_secs_f64();
    // The report goes through the loader users take, on the file just written.
    let loaded = crate::tokens::load_encoder(kind, &weights, &dev)?;
    let rows = if heldout.is_empty() {
        Vec::new()
    } else {
        binding_report(&loaded, &heldout, &cameras)?
    };
    let mut losses = crate::term::table(["epoch", "mean loss"]);
    for (e, l) in &curve {
        losses.add_row([e.to_string(), format!("{l:.4}")]);
    }
    println!("{losses}");
    if !rows.is_empty() {
        println!(
            "held-out binding (mean best-slot IoU per object, images with it in view):\n{}",
            binding_table(&rows, false)
        );
        std::fs::write(
            args.out.join("binding.md"),
            format!("{}\n", binding_table(&rows, true)),
        )?;
    }
    let info = serde_json::json!({
        "command": std::env::args().collect::<Vec<_>>().join(" "),
        "encoder": kind.id(),
        "vit": kind.vit_config(),
        "slot_attention": kind.slot_config(),
        "objective": if heads.is_some() {
            "slot-mask cross-entropy against the simulator segmentation pooled to 14×14, plus the position term: a per-camera linear read-out of the cube's and the goal's slot regresses its z-scored world position (both privileged supervision), one role per slot"
        } else {
            "slot-mask cross-entropy against the simulator segmentation pooled to 14×14 (privileged supervision), one role per slot"
        },
        "init": args.init,
        "positions": args.positions,
        "position_weight": heads.as_ref().map(|_| args.position_weight),
        "position_mean": heads.as_ref().map(|_| stats.0),
        "position_std": heads.as_ref().map(|_| stats.1),
        "position_loss": position_curve,
        "slot_roles": slotscope_core::encoders::supervision::SLOT_ROLES.iter().map(|c| c.name()).collect::<Vec<_>>(),
        "role_weights": w,
        "frames": args.frames,
        "heldout": args.heldout,
        "stride": args.stride,
        "training_images": train.len(),
        "heldout_images": heldout.len(),
        "epochs": args.epochs,
        "batch_size": args.batch_size,
        "lr": args.lr,
        "seed": args.seed,
        "train_seconds": train_secs,
        "loss": curve,
        "binding": rows,
    });
    std::fs::write(
        args.out.join("train.json"),
        serde_json::to_string_pretty(&info)?,
    )?;
    println!(
        "encoder: {} ({:.0} s; train.json, binding.md beside it)",
        weights.display(),
        train_secs
    );
    Ok(())
}
