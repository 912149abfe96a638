//! Observations → tokens: loading an encoder, and one observation through it (both
//! cameras as one batch, or the simulator's poses for `state`). What `record`, `eval`,
//! `features`, the GUI and the benchmarks share.

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use image::imageops::FilterType;
use slotscope_core::encoders::{plain_error, preprocess, Encoder, IMAGE_SIZE};
use std::borrow::Cow;
use std::path::Path;

/// Loads an image as 224×224 RGB. Other sizes follow SPOT's evaluation transform: the
/// shorter side is resized to 224 with a triangle (bilinear, antialiased) filter, then the
/// centre 224×224 is cropped.
pub fn load_image(path: &Path) -> Result<Vec<u8>> {
    let img = image::open(path)
        .with_context(|| format!("cannot read image {}", path.display()))?
        .to_rgb8();
    let (w, h) = img.dimensions();
    let s = IMAGE_SIZE as u32;
    if (w, h) == (s, s) {
        return Ok(img.into_raw());
    }
    let (nw, nh) = if w <= h {
        (s, (h as u64 * s as u64 / w as u64) as u32)
    } else {
        ((w as u64 * s as u64 / h as u64) as u32, s)
    };
    let resized = image::imageops::resize(&img, nw, nh, FilterType::Triangle);
    let (x0, y0) = ((nw - s) / 2, (nh - s) / 2);
    Ok(image::imageops::crop_imm(&resized, x0, y0, s, s)
        .to_image()
        .into_raw())
}

/// A camera frame as the encoders take it: 224² RGB, borrowed when the render already is
/// (the default), else resized with a triangle filter.
pub fn encoder_input(c: &slotscope_core::CameraFrame) -> Cow<'_, [u8]> {
    let s = IMAGE_SIZE as u32;
    if (c.width(), c.height()) == (s, s) {
        return Cow::Borrowed(&c.rgb);
    }
    let img = image::RgbImage::from_raw(c.width(), c.height(), c.rgb.clone())
        .expect("rgb matches its size");
    Cow::Owned(image::imageops::resize(&img, s, s, FilterType::Triangle).into_raw())
}

/// One observation through the encoder: what the policy takes and what the recording shows.
pub struct Encoded {
    /// Both cameras' visual tokens `[cameras · tokens_per_image, token_dim]`, camera-major.
    pub tokens: Tensor,
    pub cameras: Vec<crate::recording::CameraEncoding>,
}

/// Encodes every camera of one observation as one batch. Renders that are not 224² are
/// resized (triangle filter) for the encoder.
pub fn encode_observation(encoder: &Encoder, obs: &slotscope_core::Observation) -> Result<Encoded> {
    if !encoder.kind().needs_pixels() {
        return Ok(Encoded {
            tokens: state_tokens(obs, encoder.device())?,
            cameras: Vec::new(),
        });
    }
    if let Some(c) = obs.cameras.iter().find(|c| !c.is_rendered()) {
        bail!(
            "{}: this step was not rendered, the {} encoder needs its pixels",
            c.name,
            encoder.kind()
        );
    }
    let images: Vec<Cow<[u8]>> = obs.cameras.iter().map(encoder_input).collect();
    let refs: Vec<&[u8]> = images.iter().map(|v| v.as_ref()).collect();
    let out = encoder.encode(&preprocess(&refs, encoder.device())?)?;
    let (c, n, d) = out.tokens.dims3()?;
    let tokens = out.tokens.reshape((c * n, d))?;
    let grid = slotscope_core::encoders::PATCH_GRID;
    let winners = match &out.masks {
        Some(m) => Some(
            m.argmax(candle_core::D::Minus1)?
                .to_device(&Device::Cpu)?
                .to_vec2::<u32>()?,
        ),
        None => None,
    };
    // Slot-major soft masks [B][slot][patch], for the optional per-slot overlays.
    let soft = match &out.masks {
        Some(m) => Some(
            m.transpose(1, 2)?
                .contiguous()?
                .to_device(&Device::Cpu)?
                .to_vec3::<f32>()?,
        ),
        None => None,
    };
    let counts = match &out.patch_counts {
        Some(c) => Some(c.to_device(&Device::Cpu)?.to_vec2::<u32>()?),
        None => None,
    };
    let attention = match &out.attention {
        Some(a) => Some(a.mean(1)?.to_device(&Device::Cpu)?.to_vec2::<f32>()?),
        None => None,
    };
    // The pooled tokenizations (grid-4x4, dense, global): each token's L2 norm painted over
    // the patches it pools, the view that says where on the grid the tokens carry signal.
    let token_norm = match encoder.kind().pools_small_vit() {
        Some(side) => {
            let norms = out
                .tokens
                .sqr()?
                .sum(candle_core::D::Minus1)?
                .sqrt()?
                .to_device(&Device::Cpu)?
                .to_vec2::<f32>()?;
            Some(
                norms
                    .iter()
                    .map(|cells| {
                        (0..grid * grid)
                            .map(|p| {
                                let (r, c) = (p / grid, p % grid);
                                cells[(r * side / grid) * side + c * side / grid]
                            })
                            .collect::<Vec<f32>>()
                    })
                    .collect::<Vec<_>>(),
            )
        }
        None => None,
    };
    let cameras = (0..obs.cameras.len())
        .map(|i| crate::recording::CameraEncoding {
            grid,
            slots: encoder.kind().slot_config().map_or(0, |c| c.num_slots),
            winners: winners.as_ref().map(|w| w[i].clone()),
            soft_masks: soft.as_ref().map(|m| m[i].clone()),
            patch_counts: counts.as_ref().map(|c| c[i].clone()),
            cls_attention: attention.as_ref().map(|a| a[i].clone()),
            token_norm: token_norm.as_ref().map(|t| t[i].clone()),
        })
        .collect();
    Ok(Encoded { tokens, cameras })
}

/// The `state` tokenizer's `[3, 7]` tokens of one observation (no pixels).
pub fn state_tokens(obs: &slotscope_core::Observation, device: &Device) -> Result<Tensor> {
    use slotscope_core::state_tokens::{tokens, StateInputs, TOKENS, TOKEN_DIM};
    let rows = tokens(&StateInputs::of(obs)).map_err(anyhow::Error::msg)?;
    let flat: Vec<f32> = rows.iter().flatten().copied().collect();
    Ok(Tensor::from_vec(flat, (TOKENS, TOKEN_DIM), device)?)
}

/// The `--compare` encoders, all from one `--weights` file (a SPOT checkpoint serves the
/// DINO baselines too).
pub fn load_compare(
    kinds: &[crate::args::EncoderArg],
    weights: Option<&Path>,
) -> Result<Vec<Encoder>> {
    kinds
        .iter()
        .map(|k| {
            let kind: slotscope_core::encoders::EncoderKind = (*k).into();
            // Only --weights, or the kind's own bundled weights: never another encoder's.
            let w = match weights {
                Some(w) => w.to_owned(),
                None => crate::assets::default_weights(kind).with_context(|| {
                    format!(
                        "--compare {kind} needs --weights (a SPOT checkpoint.pt.tar serves spot and every dino-* encoder)"
                    )
                })?,
            };
            load_encoder(kind, &w, &Device::Cpu)
        })
        .collect()
}

/// Loads an encoder with a one-line error. candle's `.pth` reader prints "skipping:
/// unsupported storage type BoolStorage" for every bool buffer (SPOT's attention masks,
/// which no model reads): those lines are dropped, anything else it prints is kept.
pub fn load_encoder(
    kind: slotscope_core::encoders::EncoderKind,
    weights: &Path,
    device: &Device,
) -> Result<Encoder> {
    crate::term::filter_stderr(
        || Encoder::load(kind, weights, device),
        |line| !(line.starts_with("skipping: ") && line.contains("BoolStorage")),
    )
    .map_err(|e| anyhow::anyhow!("{}", plain_error(e)))
}
