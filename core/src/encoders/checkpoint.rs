//! Reading encoder weights as people have them, untouched, without running pickle code.
//!
//! Containers: PyTorch zip checkpoints (`torch.save`, parsed by candle's pickle reader,
//! which interprets the opcodes without executing anything) with the state dict under
//! `model` or at the top level, and safetensors. Namings: SPOT (`encoder.*`, `slot_attn.*`),
//! DINO/timm (`blocks.{i}.attn.qkv.*`, the same names in both), and Hugging Face `ViTModel`
//! (`embeddings.*`, `encoder.layer.{i}.attention.attention.{query,key,value}.*`, mapped onto
//! DINO's names with q/k/v concatenated). Models are built through [`Checked`], which
//! collects every missing key and shape mismatch so a wrong file fails with one line.

use candle_core::{DType, Device, Result, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use std::collections::{BTreeSet, HashMap};
use std::path::Path;
use std::sync::{Arc, Mutex};

/// How the file's keys are named.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Naming {
    Spot,
    Dino,
    HuggingFace,
}

impl Naming {
    fn describe(self) -> &'static str {
        match self {
            Naming::Spot => "SPOT naming (encoder.*, slot_attn.*)",
            Naming::Dino => "DINO/timm naming (blocks.N.attn.qkv.*)",
            Naming::HuggingFace => "Hugging Face ViTModel naming (encoder.layer.N.*)",
        }
    }
}

/// All tensors of one file, as stored.
pub struct RawWeights {
    pub tensors: HashMap<String, Tensor>,
    /// e.g. "PyTorch zip checkpoint, state dict under 'model'".
    pub container: String,
}

/// Reads a `.pth`/`.pt`/`.pt.tar` (zip) or `.safetensors` file onto the CPU; a tensor with
/// a NaN or an infinity is refused by name.
pub fn read(path: &Path) -> Result<RawWeights> {
    let raw = read_any(path).map_err(|e| {
        let msg = super::plain_error(e).to_string();
        match msg.contains(&path.display().to_string()) {
            true => candle_core::Error::Msg(msg),
            false => {
                candle_core::Error::Msg(format!("cannot read weights {}: {msg}", path.display()))
            }
        }
    })?;
    crate::nn::check_finite(&raw.tensors, &path.display().to_string())?;
    Ok(raw)
}

fn read_any(path: &Path) -> Result<RawWeights> {
    use std::io::Read;
    let mut magic = [0u8; 9];
    let n = std::fs::File::open(path)
        .and_then(|mut f| f.read(&mut magic))
        .map_err(|e| {
            candle_core::Error::Msg(format!("cannot read weights {}: {e}", path.display()))
        })?;
    if n >= 4 && &magic[..4] == b"PK\x03\x04" {
        let (pth, container) = match candle_core::pickle::PthTensors::new(path, Some("model")) {
            Ok(p) if !p.tensor_infos().is_empty() => {
                (p, "PyTorch zip checkpoint, state dict under 'model'")
            }
            _ => (
                candle_core::pickle::PthTensors::new(path, None)?,
                "PyTorch zip checkpoint, top-level state dict",
            ),
        };
        let mut tensors = HashMap::new();
        for name in pth.tensor_infos().keys() {
            if let Some(t) = pth.get(name)? {
                tensors.insert(name.clone(), t);
            }
        }
        return Ok(RawWeights {
            tensors,
            container: container.into(),
        });
    }
    if n >= 9 && magic[8] == b'{' {
        let tensors = candle_core::safetensors::load(path, &Device::Cpu)?;
        return Ok(RawWeights {
            tensors,
            container: "safetensors".into(),
        });
    }
    candle_core::bail!(
        "{} is neither a PyTorch zip checkpoint nor safetensors (a legacy non-zip torch.save file: re-save it with torch >= 1.6)",
        path.display()
    )
}

impl RawWeights {
    pub fn naming(&self) -> Option<Naming> {
        let has = |k: &str| self.tensors.contains_key(k);
        if has("encoder.blocks.0.attn.qkv.weight")
            || self.tensors.keys().any(|k| k.starts_with("slot_attn."))
        {
            Some(Naming::Spot)
        } else if has("blocks.0.attn.qkv.weight") {
            Some(Naming::Dino)
        } else if has("embeddings.patch_embeddings.projection.weight")
            || has("vit.embeddings.patch_embeddings.projection.weight")
        {
            Some(Naming::HuggingFace)
        } else {
            None
        }
    }
}

/// Canonical (DINO-named, prefix-free for the ViT) tensors plus where each came from.
pub struct Source {
    pub tensors: HashMap<String, Tensor>,
    /// canonical name → the name in the file, for messages.
    origin: HashMap<String, String>,
    /// File keys that the model is expected to leave unused (decoders, heads).
    ignored: BTreeSet<String>,
    pub description: String,
}

/// Which ViT to take from a SPOT checkpoint.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SpotVit {
    /// `encoder.*`: the SPOT-fine-tuned ViT (blocks 8–11 trained), what SPOT itself uses.
    FineTuned,
    /// `second_encoder.*`: the original frozen DINO, for the DINO baselines.
    Original,
    /// `encoder.*` with `slot_attn.*` left unused: the pooled tokenizations of spot-small.
    FineTunedWithoutSlots,
}

impl Source {
    /// Maps a file onto canonical names: the ViT under `vit.` and, for SPOT, `slot_attn.`.
    pub fn new(raw: RawWeights, path: &Path, spot_vit: SpotVit) -> Result<Source> {
        let naming = raw.naming().ok_or_else(|| {
            let mut keys: Vec<&String> = raw.tensors.keys().collect();
            keys.sort();
            let sample: Vec<&str> = keys.iter().take(4).map(|s| s.as_str()).collect();
            candle_core::Error::Msg(format!(
                "{} ({}): no known naming (SPOT, DINO/timm or Hugging Face ViT); first keys: {}",
                path.display(),
                raw.container,
                sample.join(", ")
            ))
        })?;
        let description = format!(
            "{} ({}, {})",
            path.display(),
            raw.container,
            naming.describe()
        );
        let mut tensors = HashMap::new();
        let mut origin = HashMap::new();
        let mut ignored = BTreeSet::new();
        let mut put = |canon: String, file: &str, t: Tensor| {
            origin.insert(canon.clone(), file.to_owned());
            tensors.insert(canon, t);
        };
        match naming {
            Naming::Spot => {
                let vit_prefix = match spot_vit {
                    SpotVit::FineTuned | SpotVit::FineTunedWithoutSlots => "encoder.",
                    SpotVit::Original => "second_encoder.",
                };
                for (k, t) in raw.tensors {
                    if let Some(rest) = k.strip_prefix(vit_prefix) {
                        put(format!("vit.{rest}"), &k, t);
                    } else if k.starts_with("slot_attn.") && spot_vit == SpotVit::FineTuned {
                        put(k.clone(), &k, t);
                    } else {
                        ignored.insert(k);
                    }
                }
            }
            Naming::Dino => {
                for (k, t) in raw.tensors {
                    if k.starts_with("head.") {
                        ignored.insert(k);
                    } else {
                        put(format!("vit.{k}"), &k, t);
                    }
                }
            }
            Naming::HuggingFace => {
                let strip = |k: &str| k.strip_prefix("vit.").unwrap_or(k).to_owned();
                let mut by_name: HashMap<String, (String, Tensor)> = raw
                    .tensors
                    .into_iter()
                    .map(|(k, t)| (strip(&k), (k, t)))
                    .collect();
                for (hf, (file, t)) in std::mem::take(&mut by_name).into_iter().collect::<Vec<_>>()
                {
                    match hf_to_dino(&hf) {
                        HfKey::Direct(canon) => put(format!("vit.{canon}"), &file, t),
                        HfKey::Qkv { block, part, bias } => {
                            by_name.insert(format!("{block}.{part}.{bias}"), (file, t));
                        }
                        HfKey::Unused => {
                            ignored.insert(file);
                        }
                        HfKey::Unknown => put(format!("hf.{hf}"), &file, t),
                    }
                }
                // q, k, v rows concatenated in that order: DINO's fused qkv.
                let blocks: BTreeSet<usize> = by_name
                    .keys()
                    .filter_map(|k| k.split('.').next()?.parse().ok())
                    .collect();
                for b in blocks {
                    for kind in ["weight", "bias"] {
                        let parts: Option<Vec<(String, Tensor)>> = ["query", "key", "value"]
                            .iter()
                            .map(|p| by_name.remove(&format!("{b}.{p}.{kind}")))
                            .collect();
                        if let Some(parts) = parts {
                            let files: Vec<String> = parts.iter().map(|(f, _)| f.clone()).collect();
                            let ts: Vec<Tensor> = parts.into_iter().map(|(_, t)| t).collect();
                            put(
                                format!("vit.blocks.{b}.attn.qkv.{kind}"),
                                &files.join("+"),
                                Tensor::cat(&ts, 0)?,
                            );
                        }
                    }
                }
                for (k, (file, t)) in by_name {
                    put(format!("hf.{k}"), &file, t);
                }
            }
        }
        Ok(Source {
            tensors,
            origin,
            ignored,
            description,
        })
    }

    fn file_name(&self, canon: &str) -> String {
        self.origin
            .get(canon)
            .cloned()
            .unwrap_or_else(|| canon.to_owned())
    }
}

enum HfKey {
    Direct(String),
    Qkv {
        block: usize,
        part: &'static str,
        bias: &'static str,
    },
    Unused,
    Unknown,
}

fn hf_to_dino(k: &str) -> HfKey {
    match k {
        "embeddings.cls_token" => return HfKey::Direct("cls_token".into()),
        "embeddings.position_embeddings" => return HfKey::Direct("pos_embed".into()),
        "embeddings.patch_embeddings.projection.weight" => {
            return HfKey::Direct("patch_embed.proj.weight".into())
        }
        "embeddings.patch_embeddings.projection.bias" => {
            return HfKey::Direct("patch_embed.proj.bias".into())
        }
        "layernorm.weight" => return HfKey::Direct("norm.weight".into()),
        "layernorm.bias" => return HfKey::Direct("norm.bias".into()),
        _ => {}
    }
    if k.starts_with("pooler.") || k.starts_with("classifier.") {
        return HfKey::Unused;
    }
    let Some(rest) = k.strip_prefix("encoder.layer.") else {
        return HfKey::Unknown;
    };
    let Some((block, tail)) = rest.split_once('.') else {
        return HfKey::Unknown;
    };
    let Ok(block) = block.parse::<usize>() else {
        return HfKey::Unknown;
    };
    let Some((module, kind)) = tail.rsplit_once('.') else {
        return HfKey::Unknown;
    };
    let kind: &'static str = match kind {
        "weight" => "weight",
        "bias" => "bias",
        _ => return HfKey::Unknown,
    };
    let dino = match module {
        "layernorm_before" => "norm1",
        "layernorm_after" => "norm2",
        "attention.output.dense" => "attn.proj",
        "intermediate.dense" => "mlp.fc1",
        "output.dense" => "mlp.fc2",
        "attention.attention.query" => {
            return HfKey::Qkv {
                block,
                part: "query",
                bias: kind,
            }
        }
        "attention.attention.key" => {
            return HfKey::Qkv {
                block,
                part: "key",
                bias: kind,
            }
        }
        "attention.attention.value" => {
            return HfKey::Qkv {
                block,
                part: "value",
                bias: kind,
            }
        }
        _ => return HfKey::Unknown,
    };
    HfKey::Direct(format!("blocks.{block}.{dino}.{kind}"))
}

/// A candle backend over a [`Source`] that records, instead of failing on, the first
/// missing key or shape mismatch, so that [`Checked::finish`] can name them all.
#[derive(Clone)]
pub struct Checked(Arc<CheckedState>);

pub struct CheckedState {
    source: Source,
    used: Mutex<BTreeSet<String>>,
    missing: Mutex<Vec<String>>,
    mismatched: Mutex<Vec<String>>,
}

impl std::ops::Deref for Checked {
    type Target = CheckedState;
    fn deref(&self) -> &CheckedState {
        &self.0
    }
}

impl Checked {
    pub fn new(source: Source) -> Checked {
        Checked(Arc::new(CheckedState {
            source,
            used: Default::default(),
            missing: Default::default(),
            mismatched: Default::default(),
        }))
    }

    /// A var builder reading through this checker (f32 weights on `device`).
    pub fn var_builder(&self, device: &Device) -> candle_nn::VarBuilder<'static> {
        candle_nn::VarBuilder::from_backend(Box::new(self.clone()), DType::F32, device.clone())
    }

    /// Checks that every tensor the model asked for was there with the right shape, and
    /// that the file holds nothing else the model should have used.
    pub fn finish(&self) -> Result<()> {
        let used = self.used.lock().unwrap();
        let missing = self.missing.lock().unwrap();
        let mismatched = self.mismatched.lock().unwrap();
        let mut unexpected: Vec<String> = self
            .source
            .tensors
            .keys()
            .filter(|k| !used.contains(*k) && !missing.contains(*k))
            .map(|k| self.source.file_name(k))
            .collect();
        unexpected.sort();
        if missing.is_empty() && mismatched.is_empty() && unexpected.is_empty() {
            return Ok(());
        }
        let list = |v: &[String]| {
            let mut s: Vec<String> = v.iter().take(4).cloned().collect();
            if v.len() > 4 {
                s.push(format!("… {} more", v.len() - 4));
            }
            s.join(", ")
        };
        let missing_names: Vec<String> = missing.iter().map(|k| self.source.file_name(k)).collect();
        let mut parts = Vec::new();
        if !missing.is_empty() {
            parts.push(format!(
                "{} missing ({})",
                missing.len(),
                list(&missing_names)
            ));
        }
        if !unexpected.is_empty() {
            parts.push(format!(
                "{} unexpected ({})",
                unexpected.len(),
                list(&unexpected)
            ));
        }
        if !mismatched.is_empty() {
            parts.push(format!(
                "{} shape mismatches ({})",
                mismatched.len(),
                list(&mismatched)
            ));
        }
        candle_core::bail!(
            "{} does not fit this encoder: {}",
            self.source.description,
            parts.join("; ")
        )
    }

    pub fn description(&self) -> &str {
        &self.source.description
    }

    /// Keys of the file that were set aside on purpose (decoder, heads): for reports.
    pub fn ignored(&self) -> usize {
        self.source.ignored.len()
    }
}

impl SimpleBackend for Checked {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _h: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> Result<Tensor> {
        match self.source.tensors.get(name) {
            None => {
                self.missing.lock().unwrap().push(name.to_owned());
                Tensor::zeros(s, dtype, dev)
            }
            Some(t) if t.shape() != &s => {
                self.used.lock().unwrap().insert(name.to_owned());
                self.mismatched.lock().unwrap().push(format!(
                    "{}: file {:?}, model {:?}",
                    self.source.file_name(name),
                    t.dims(),
                    s.dims()
                ));
                Tensor::zeros(s, dtype, dev)
            }
            Some(t) => {
                self.used.lock().unwrap().insert(name.to_owned());
                t.to_dtype(dtype)?.to_device(dev)
            }
        }
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> Result<Tensor> {
        match self.source.tensors.get(name) {
            Some(t) => {
                self.used.lock().unwrap().insert(name.to_owned());
                t.to_dtype(dtype)?.to_device(dev)
            }
            None => candle_core::bail!("{}: no tensor {}", self.source.description, name),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.source.tensors.contains_key(name)
    }
}
