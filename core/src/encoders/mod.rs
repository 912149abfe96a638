//! The paper's four visual representations behind one interface.
//!
//! | id | tokens per camera |
//! | --- | --- |
//! | `spot` | 7 slots × 256 (SPOT: ViT features before the final norm → slot attention) |
//! | `dino-cls` | 1 × 768 (final-normed CLS) |
//! | `dino-4x4` | 16 × 768 (final-normed 14×14 patches, adaptive average pool to 4×4) |
//! | `dino-dense` | 196 × 768 (all final-normed patches) |
//! | `spot-small` | 7 slots × 64 (the bundled small model: SPOT's structure on a 3-block, 96-wide ViT) |
//! | `global` | 1 × 96 (spot-small's ViT, the mean of its last block's patch tokens) |
//! | `grid-4x4` | 16 × 96 (the same tokens, adaptive average pool to 4×4) |
//! | `dense` | 196 × 96 (the same tokens, all of them) |
//! | `state` | 3 × 7 per frame, no camera: the simulator's object poses ([`crate::state_tokens`]) |
//!
//! The policy and the debugger only see [`EncoderOutput`], never the kind.

pub mod checkpoint;
pub mod slot_attention;
pub mod supervision;
pub mod vit;

pub use crate::nn::linear::Precision;
use candle_core::{bail, DType, Device, Result, Tensor};
use checkpoint::{Checked, SpotVit};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// ImageNet statistics (DINO and SPOT; not HF's 0.5/0.5).
pub const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const STD: [f32; 3] = [0.229, 0.224, 0.225];
/// The encoders' input size.
pub const IMAGE_SIZE: usize = 224;
/// Patches per side of every encoder's ViT (224 / 16): the grid slot masks, CLS attention
/// and pooled segmentation labels live on (checked against each kind's `vit::Config`).
pub const PATCH_GRID: usize = IMAGE_SIZE / 16;
/// Patches per image.
pub const PATCHES: usize = PATCH_GRID * PATCH_GRID;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum EncoderKind {
    #[serde(rename = "spot")]
    Spot,
    #[serde(rename = "dino-cls")]
    DinoCls,
    #[serde(rename = "dino-4x4")]
    Dino4x4,
    #[serde(rename = "dino-dense")]
    DinoDense,
    #[serde(rename = "spot-small")]
    SpotSmall,
    /// spot-small's ViT without its slot attention, pooled to one token per camera: the mean
    /// of the patch tokens slot attention reads (see [`EncoderKind::pools_small_vit`]).
    #[serde(rename = "global")]
    Global,
    /// The same patch tokens, adaptive-average-pooled to a 4×4 grid (16 per camera).
    #[serde(rename = "grid-4x4")]
    Grid4x4,
    /// The same patch tokens unpooled (196 per camera).
    #[serde(rename = "dense")]
    Dense,
    /// Ground-truth object tokens (privileged; no pixels, no weights).
    #[serde(rename = "state")]
    State,
}

impl EncoderKind {
    pub const ALL: [EncoderKind; 9] = [
        EncoderKind::Spot,
        EncoderKind::DinoCls,
        EncoderKind::Dino4x4,
        EncoderKind::DinoDense,
        EncoderKind::SpotSmall,
        EncoderKind::Global,
        EncoderKind::Grid4x4,
        EncoderKind::Dense,
        EncoderKind::State,
    ];

    pub fn id(self) -> &'static str {
        match self {
            EncoderKind::Spot => "spot",
            EncoderKind::DinoCls => "dino-cls",
            EncoderKind::Dino4x4 => "dino-4x4",
            EncoderKind::DinoDense => "dino-dense",
            EncoderKind::SpotSmall => "spot-small",
            EncoderKind::Global => "global",
            EncoderKind::Grid4x4 => "grid-4x4",
            EncoderKind::Dense => "dense",
            EncoderKind::State => "state",
        }
    }

    /// The study's matched tokenizations (`global`, `grid-4x4`, `dense`): spot-small's frozen
    /// ViT with the slot attention replaced by a pooling of the very tokens it reads (the last
    /// block's patch tokens, before the unused final norm), so only the tokenization differs
    /// from `spot-small`. `global` is their mean rather than the CLS token: spot-small's CLS
    /// output is never supervised (its mask loss reads the patches only; the CLS token only
    /// mixes into them through attention), while DINO's CLS is the
    /// model's learned summary of the image — the mean of the same patch features is the fair
    /// analogue here. Their side of a grid of pooled cells: 1, 4 or 14.
    pub fn pools_small_vit(self) -> Option<usize> {
        match self {
            EncoderKind::Global => Some(1),
            EncoderKind::Grid4x4 => Some(4),
            EncoderKind::Dense => Some(PATCH_GRID),
            _ => None,
        }
    }

    /// Reads pixels (every kind but `state`): its frames must be rendered.
    pub fn needs_pixels(self) -> bool {
        self != EncoderKind::State
    }

    /// Visual tokens per frame: both cameras' for the image encoders, 3 for `state`.
    pub fn tokens_per_frame(self) -> usize {
        match self {
            EncoderKind::State => crate::state_tokens::TOKENS,
            k => 2 * k.tokens_per_image(),
        }
    }

    /// DINO's last-block CLS→patch attention comes with the tokens (spot-small's CLS is
    /// unsupervised: its attention would mislead).
    pub fn has_cls_attention(self) -> bool {
        matches!(
            self,
            EncoderKind::DinoCls | EncoderKind::Dino4x4 | EncoderKind::DinoDense
        )
    }

    /// Slot attention on top of the ViT (SPOT and the small model).
    pub fn has_slots(self) -> bool {
        matches!(self, EncoderKind::Spot | EncoderKind::SpotSmall)
    }

    pub fn vit_config(self) -> vit::Config {
        match self {
            EncoderKind::SpotSmall => vit::Config::small(),
            k if k.pools_small_vit().is_some() => vit::Config::small(),
            _ => vit::Config::vit_base_16(),
        }
    }

    /// `None` for the DINO baselines.
    pub fn slot_config(self) -> Option<slot_attention::Config> {
        match self {
            EncoderKind::Spot => Some(slot_attention::Config::spot_coco()),
            EncoderKind::SpotSmall => Some(slot_attention::Config::small()),
            _ => None,
        }
    }

    pub fn parse(s: &str) -> Option<EncoderKind> {
        EncoderKind::ALL.into_iter().find(|k| k.id() == s)
    }

    /// Tokens per camera image.
    pub fn tokens_per_image(self) -> usize {
        match (self, self.slot_config()) {
            (_, Some(sa)) => sa.num_slots,
            (k, _) if k.pools_small_vit().is_some() => k.pools_small_vit().unwrap().pow(2),
            (EncoderKind::DinoCls, _) => 1,
            (EncoderKind::Dino4x4, _) => 16,
            _ => self.vit_config().num_patches(),
        }
    }

    pub fn token_dim(self) -> usize {
        match (self, self.slot_config()) {
            (EncoderKind::State, _) => crate::state_tokens::TOKEN_DIM,
            (_, Some(sa)) => sa.slot_size,
            (_, None) => self.vit_config().hidden_size,
        }
    }
}

impl std::fmt::Display for EncoderKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.id())
    }
}

/// What every encoder returns for a batch of B images.
#[derive(Debug)]
pub struct EncoderOutput {
    /// `[B, tokens_per_image, token_dim]`.
    pub tokens: Tensor,
    /// SPOT: slot-attention masks `[B, 196, 7]` (softmax over slots; rows sum to 1).
    pub masks: Option<Tensor>,
    /// SPOT: patches won by each slot `[B, 7]` (u32, sums to 196).
    pub patch_counts: Option<Tensor>,
    /// DINO: the last block's CLS→patch attention `[B, heads, 196]`.
    pub attention: Option<Tensor>,
}

/// A frozen visual encoder.
pub struct Encoder {
    kind: EncoderKind,
    /// `None` for `state`, which reads no pixels.
    vit: Option<vit::Vit>,
    slots: Option<slot_attention::SlotAttentionEncoder>,
    device: Device,
    description: String,
    precision: Precision,
}

impl Encoder {
    /// Loads `kind` from a checkpoint file (see [`checkpoint`] for the formats). A SPOT
    /// checkpoint also serves the DINO baselines through its `second_encoder.*` (stock DINO).
    pub fn load(kind: EncoderKind, path: &Path, device: &Device) -> Result<Encoder> {
        if kind == EncoderKind::State {
            return Ok(Encoder::state(device));
        }
        let raw = checkpoint::read(path)?;
        if kind.pools_small_vit().is_some() && raw.naming() != Some(checkpoint::Naming::Spot) {
            bail!(
                "{}: the {kind} tokenization pools spot-small's ViT: give it spot-small's encoder.safetensors \
                 (SPOT-format keys encoder.*; the default --weights)",
                path.display()
            );
        }
        if kind.has_slots() && raw.naming() != Some(checkpoint::Naming::Spot) {
            bail!(
                "{}: the {kind} encoder needs a SPOT checkpoint (SPOT-format keys encoder.* and slot_attn.*); stock DINO \
                 weights lack the fine-tuned blocks 8–11 and the slot attention",
                path.display()
            );
        }
        if raw.tensors.contains_key("slot_attn.slot_mu") && kind == EncoderKind::Spot {
            bail!(
                "{}: a stage-1 SPOT checkpoint (shared_gaussian slot init: random slots at inference); use the released \
                 stage-2 model (slot_attn.slots_init.weight)",
                path.display()
            );
        }
        let spot_vit = if kind.has_slots() {
            SpotVit::FineTuned
        } else if kind.pools_small_vit().is_some() {
            SpotVit::FineTunedWithoutSlots
        } else {
            SpotVit::Original
        };
        let checked = Checked::new(checkpoint::Source::new(raw, path, spot_vit)?);
        let encoder = Encoder::new(
            kind,
            checked.var_builder(device),
            checked.description().to_owned(),
        )?;
        checked.finish()?;
        Ok(encoder)
    }

    /// Builds `kind` from canonical names (`vit.*`, `slot_attn.*`): a checkpoint's, or the
    /// `Var`s `train-encoder` optimises.
    pub fn new(
        kind: EncoderKind,
        vb: candle_nn::VarBuilder,
        description: String,
    ) -> Result<Encoder> {
        if kind == EncoderKind::State {
            return Ok(Encoder::state(vb.device()));
        }
        let device = vb.device().clone();
        let vit = Some(vit::Vit::new(&kind.vit_config(), vb.pp("vit"))?);
        let slots = kind
            .slot_config()
            .map(|cfg| slot_attention::SlotAttentionEncoder::new(&cfg, vb.pp("slot_attn")))
            .transpose()?;
        Ok(Encoder {
            kind,
            vit,
            slots,
            device,
            description,
            precision: Precision::F32,
        })
    }

    /// The ground-truth tokenizer: tokens come from observations
    /// ([`crate::state_tokens::tokens`]), never from [`Encoder::encode`].
    pub fn state(device: &Device) -> Encoder {
        Encoder {
            kind: EncoderKind::State,
            vit: None,
            slots: None,
            device: device.clone(),
            description: "the simulator's object poses (privileged)".into(),
            precision: Precision::F32,
        }
    }

    /// The ViT's dense layers at `precision` (the slot attention, a few percent of the cost,
    /// stays fp32). `Bf16` is inference only and CPU only (the `mkl` feature).
    pub fn with_precision(self, precision: Precision) -> Result<Encoder> {
        Ok(Encoder {
            vit: self.vit.map(|v| v.with_precision(precision)).transpose()?,
            description: match precision {
                Precision::F32 => self.description,
                Precision::Bf16 => format!("{} (bf16 dense layers)", self.description),
            },
            precision,
            ..self
        })
    }

    /// The arithmetic of the dense layers (see [`Encoder::with_precision`]).
    pub fn precision(&self) -> Precision {
        self.precision
    }

    pub fn kind(&self) -> EncoderKind {
        self.kind
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Which file and format the weights came from.
    pub fn description(&self) -> &str {
        &self.description
    }

    /// `pixels`: normalised images `[B, 3, 224, 224]` (see [`preprocess`]).
    pub fn encode(&self, pixels: &Tensor) -> Result<EncoderOutput> {
        let Some(vit) = &self.vit else {
            bail!("the state tokenizer reads observations, not pixels (state_tokens::tokens)");
        };
        let keep_attention = self.kind.has_cls_attention();
        let out = vit.forward(pixels, keep_attention)?;
        match &self.slots {
            Some(sa) => {
                let s = sa.forward(&vit::patch_tokens(&out.tokens)?)?;
                let counts = slot_attention::patch_counts(&s.masks)?;
                Ok(EncoderOutput {
                    tokens: s.slots,
                    masks: Some(s.masks),
                    patch_counts: Some(counts),
                    attention: None,
                })
            }
            None if self.kind.pools_small_vit().is_some() => {
                let side = self.kind.pools_small_vit().expect("a pooled kind");
                let patches = vit::patch_tokens(&out.tokens)?;
                let tokens = match side {
                    PATCH_GRID => patches,
                    s => vit::adaptive_avg_pool_grid(&patches, PATCH_GRID, s)?,
                };
                Ok(EncoderOutput {
                    tokens: tokens.contiguous()?,
                    masks: None,
                    patch_counts: None,
                    attention: None, // not `has_cls_attention`
                })
            }
            None => {
                let normed = vit.final_norm(&out.tokens)?;
                let tokens = match self.kind {
                    EncoderKind::DinoCls => vit::cls_token(&normed)?,
                    EncoderKind::DinoDense => vit::patch_tokens(&normed)?,
                    EncoderKind::Dino4x4 => vit::adaptive_avg_pool_grid(
                        &vit::patch_tokens(&normed)?,
                        vit.config().grid(),
                        4,
                    )?,
                    _ => unreachable!("slots, pooled and state kinds are handled above"),
                };
                Ok(EncoderOutput {
                    tokens: tokens.contiguous()?,
                    masks: None,
                    patch_counts: None,
                    attention: out.cls_attention,
                })
            }
        }
    }
}

/// The error without the backtrace candle attaches under `RUST_BACKTRACE`: one line for users.
pub fn plain_error(e: candle_core::Error) -> candle_core::Error {
    match e {
        candle_core::Error::WithBacktrace { inner, .. } => plain_error(*inner),
        candle_core::Error::Context { inner, context } => candle_core::Error::Context {
            inner: Box::new(plain_error(*inner)),
            context,
        },
        e => e,
    }
}

/// 224×224 RGB (row-major, u8) images → the normalised `[B, 3, 224, 224]` f32 batch:
/// `(x/255 − mean) / std` per channel, as torchvision's `ToTensor` + `Normalize`.
pub fn preprocess(images: &[&[u8]], device: &Device) -> Result<Tensor> {
    let n = IMAGE_SIZE * IMAGE_SIZE;
    let mut data = vec![0f32; images.len() * 3 * n];
    for (b, img) in images.iter().enumerate() {
        if img.len() != n * 3 {
            bail!(
                "image {b}: expected {IMAGE_SIZE}×{IMAGE_SIZE}×3 bytes, got {}",
                img.len()
            );
        }
        let out = &mut data[b * 3 * n..(b + 1) * 3 * n];
        for (p, px) in img.chunks_exact(3).enumerate() {
            for c in 0..3 {
                out[c * n + p] = (px[c] as f32 / 255.0 - MEAN[c]) / STD[c];
            }
        }
    }
    Tensor::from_vec(data, (images.len(), 3, IMAGE_SIZE, IMAGE_SIZE), device)?.to_dtype(DType::F32)
}

/// A u8 batch `[B, 224, 224, 3]` (HWC, as rendered) → the normalised `[B, 3, 224, 224]`
/// batch, through [`preprocess`] (the same numbers as for live frames).
pub fn preprocess_u8(images: &Tensor) -> Result<Tensor> {
    let (b, h, w, c) = images.dims4()?;
    if (h, w, c) != (IMAGE_SIZE, IMAGE_SIZE, 3) {
        bail!(
            "expected [B, {IMAGE_SIZE}, {IMAGE_SIZE}, 3] images, got {:?}",
            images.dims()
        );
    }
    let bytes = images.flatten_all()?.to_vec1::<u8>()?;
    let refs: Vec<&[u8]> = bytes.chunks_exact(h * w * c).collect();
    debug_assert_eq!(refs.len(), b);
    preprocess(&refs, images.device())
}

#[cfg(test)]
mod tests {
    #[test]
    fn every_vit_has_the_patch_grid() {
        for k in super::EncoderKind::ALL
            .into_iter()
            .filter(|k| k.needs_pixels())
        {
            assert_eq!(k.vit_config().grid(), super::PATCH_GRID, "{k}");
            assert_eq!(k.vit_config().num_patches(), super::PATCHES, "{k}");
        }
    }
}
