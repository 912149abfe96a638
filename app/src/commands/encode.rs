//! `slotscope encode`: run one encoder on image files and write its outputs to safetensors,
//! the public way to compare with PyTorch.

use crate::args::device;
use crate::args::{DeviceArg, EncoderArg, PrecisionArg};
use crate::tokens::{load_encoder, load_image};
use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use clap::Args;
use slotscope_core::encoders::{plain_error, preprocess};
use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Args, Debug)]
pub struct EncodeArgs {
    #[arg(long, value_enum)]
    pub encoder: EncoderArg,
    /// SPOT `checkpoint.pt.tar`, DINO `.pth`, timm `.safetensors`/`.pth`, or HF `model.safetensors`.
    #[arg(long)]
    pub weights: PathBuf,
    /// An image (PNG/JPEG); repeat for a batch. Non-224² images: short side → 224, centre crop.
    #[arg(long, required = true)]
    pub image: Vec<PathBuf>,
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, value_enum, default_value = "cpu")]
    pub device: DeviceArg,
    #[arg(long, value_enum, default_value = "f32")]
    pub precision: PrecisionArg,
}

pub fn run(args: &EncodeArgs) -> Result<()> {
    if args.image.is_empty() {
        bail!("give at least one --image");
    }
    // Fail on the output before the (slow) weight loading, without touching an existing one.
    crate::files::check_writable(&args.out).context("--out")?;
    let device = device(args.device)?;
    let images: Vec<Vec<u8>> = args
        .image
        .iter()
        .map(|p| load_image(p))
        .collect::<Result<_>>()?;
    let t0 = Instant::now();
    let encoder = load_encoder(args.encoder.into(), &args.weights, &device)?
        .with_precision(args.precision.into())
        .map_err(|e| anyhow::anyhow!("{}", plain_error(e)))?;
    let load_s = t0.elapsed().as_secs_f64();
    let refs: Vec<&[u8]> = images.iter().map(|v| v.as_slice()).collect();
    let x = preprocess(&refs, &device)?;
    let t1 = Instant::now();
    let out = encoder.encode(&x)?;
    let enc_s = t1.elapsed().as_secs_f64();
    let mut tensors: HashMap<String, Tensor> = HashMap::new();
    tensors.insert("tokens".into(), out.tokens.to_device(&Device::Cpu)?);
    for (name, t) in [
        ("masks", &out.masks),
        ("patch_counts", &out.patch_counts),
        ("attention", &out.attention),
    ] {
        if let Some(t) = t {
            tensors.insert(name.into(), t.to_device(&Device::Cpu)?);
        }
    }
    crate::data::save_atomic(&tensors, &args.out)?;
    eprintln!("weights: {}", encoder.description());
    let mut names: Vec<_> = tensors
        .iter()
        .map(|(k, v)| format!("{k} {:?}", v.dims()))
        .collect();
    names.sort();
    println!(
        "{}: {} image(s) → {} ({}); load {load_s:.2} s, encode {:.1} ms",
        encoder.kind(),
        images.len(),
        args.out.display(),
        names.join(", "),
        enc_s * 1e3
    );
    Ok(())
}
