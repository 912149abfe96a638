//! DINO ViT-B/16 (facebookresearch/dino `vision_transformer.py`), as SPOT and the DINO
//! baselines use it. Weight names are DINO's (`blocks.{i}.attn.qkv`, …), which timm keeps.
//!
//! Exact-erf GELU and LayerNorm eps 1e-6, as in the original; candle's `gelu()` is the tanh
//! approximation and would break parity.

use crate::nn::{
    attention::fused_attention, layer_norm::layer_norm, layer_norm::LayerNorm, linear::linear,
    linear::Linear, linear::Precision, matmul::batched_matmul, ops::softmax_last_dim,
};
use candle_core::{bail, IndexOp, Module, Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Config {
    pub image_size: usize,
    pub patch_size: usize,
    pub hidden_size: usize,
    pub depth: usize,
    pub num_heads: usize,
    pub mlp_size: usize,
    pub layer_norm_eps: f64,
}

impl Config {
    /// ViT-B/16 at 224²: 196 patches of 768.
    pub fn vit_base_16() -> Config {
        Config {
            image_size: 224,
            patch_size: 16,
            hidden_size: 768,
            depth: 12,
            num_heads: 12,
            mlp_size: 3072,
            layer_norm_eps: 1e-6,
        }
    }

    /// The bundled small encoder's ViT (`spot-small`): 96 wide, 3 blocks, on the same
    /// 224² / 16-px grid, so its masks, patch counts and binding match SPOT's 14×14 layout.
    pub fn small() -> Config {
        Config {
            image_size: 224,
            patch_size: 16,
            hidden_size: 96,
            depth: 3,
            num_heads: 4,
            mlp_size: 192,
            layer_norm_eps: 1e-6,
        }
    }

    pub fn grid(&self) -> usize {
        self.image_size / self.patch_size
    }

    pub fn num_patches(&self) -> usize {
        self.grid() * self.grid()
    }
}

/// The 16×16 stride-16 convolution as one product over unfolded patches: the same
/// function as PyTorch's `Conv2d` (weight `[C, 3, 16, 16]` read as `[C, 768]`), with a
/// cheap backward (candle's CPU conv2d backward is slow) and the MKL path at inference.
struct PatchEmbed {
    proj: Linear,
    patch: usize,
}

impl PatchEmbed {
    fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let (c, p) = (cfg.hidden_size, cfg.patch_size);
        let vb = vb.pp("proj");
        let w = vb.get((c, 3, p, p), "weight")?.reshape((c, 3 * p * p))?;
        Ok(Self {
            proj: Linear::new(w, Some(vb.get(c, "bias")?)),
            patch: p,
        })
    }
}

impl Module for PatchEmbed {
    /// `[B, 3, H, W]` → `[B, patches, hidden]` in raster order (`row * grid + col`).
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = x.dims4()?;
        let p = self.patch;
        let (gh, gw) = (h / p, w / p);
        // [B, C, gh, p, gw, p] → [B, gh, gw, C, p, p]: each row one patch in the weight's order.
        let patches = x
            .reshape((b, c, gh, p, gw, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .contiguous()?
            .reshape((b, gh * gw, c * p * p))?;
        self.proj.forward(&patches)
    }
}

struct Attention {
    qkv: Linear,
    proj: Linear,
    num_heads: usize,
    scale: f64,
}

impl Attention {
    fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let h = cfg.hidden_size;
        Ok(Self {
            qkv: linear(h, 3 * h, vb.pp("qkv"))?,
            proj: linear(h, h, vb.pp("proj"))?,
            num_heads: cfg.num_heads,
            scale: ((h / cfg.num_heads) as f64).powf(-0.5),
        })
    }

    fn with_precision(self, p: Precision) -> Result<Self> {
        Ok(Self {
            qkv: self.qkv.with_precision(p)?,
            proj: self.proj.with_precision(p)?,
            ..self
        })
    }

    /// Returns `residual` + the attention output and, when asked, the attention
    /// probabilities `[B, heads, N, N]`.
    fn forward(
        &self,
        x: &Tensor,
        residual: &Tensor,
        keep_attention: bool,
    ) -> Result<(Tensor, Option<Tensor>)> {
        let (b, n, c) = x.dims3()?;
        let hd = c / self.num_heads;
        let qkv = self.qkv.forward(x)?;
        if let Some((out, attn)) = fused_attention(&qkv, self.num_heads, self.scale, false, 0)? {
            let y = self.proj.forward_add(&out, residual)?;
            return Ok((y, keep_attention.then_some(attn)));
        }
        // [B, N, 3, heads, hd] → [3, B, heads, N, hd]; feature index s*C + h*hd + d as in PyTorch.
        let qkv = qkv
            .reshape((b, n, 3, self.num_heads, hd))?
            .permute((2, 0, 3, 1, 4))?;
        let bh = b * self.num_heads;
        let q = (qkv.i(0)?.reshape((bh, n, hd))? * self.scale)?;
        let k = qkv.i(1)?.reshape((bh, n, hd))?;
        let v = qkv.i(2)?.reshape((bh, n, hd))?;
        let attn = softmax_last_dim(&batched_matmul(&q, &k, true)?)?;
        let out = batched_matmul(&attn, &v, false)?.reshape((b, self.num_heads, n, hd))?;
        let out = out.transpose(1, 2)?.reshape((b, n, c))?;
        let attn = attn.reshape((b, self.num_heads, n, n))?;
        let y = self.proj.forward_add(&out, residual)?;
        Ok((y, keep_attention.then_some(attn)))
    }
}

struct Mlp {
    fc1: Linear,
    fc2: Linear,
}

impl Mlp {
    fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            fc1: linear(cfg.hidden_size, cfg.mlp_size, vb.pp("fc1"))?,
            fc2: linear(cfg.mlp_size, cfg.hidden_size, vb.pp("fc2"))?,
        })
    }
}

impl Mlp {
    fn with_precision(self, p: Precision) -> Result<Self> {
        Ok(Self {
            fc1: self.fc1.with_precision(p)?,
            fc2: self.fc2.with_precision(p)?,
        })
    }
}

impl Mlp {
    /// `residual + fc2(gelu(fc1(x)))`.
    fn forward_add(&self, x: &Tensor, residual: &Tensor) -> Result<Tensor> {
        self.fc2.forward_add(&self.fc1.forward_gelu(x)?, residual)
    }
}

struct Block {
    norm1: LayerNorm,
    attn: Attention,
    norm2: LayerNorm,
    mlp: Mlp,
}

impl Block {
    fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let ln = cfg.layer_norm_eps;
        Ok(Self {
            norm1: layer_norm(cfg.hidden_size, ln, vb.pp("norm1"))?,
            attn: Attention::new(cfg, vb.pp("attn"))?,
            norm2: layer_norm(cfg.hidden_size, ln, vb.pp("norm2"))?,
            mlp: Mlp::new(cfg, vb.pp("mlp"))?,
        })
    }

    fn forward(&self, x: &Tensor, keep_attention: bool) -> Result<(Tensor, Option<Tensor>)> {
        let (x, attn) = self
            .attn
            .forward(&self.norm1.forward(x)?, x, keep_attention)?;
        let x = self.mlp.forward_add(&self.norm2.forward(&x)?, &x)?;
        Ok((x, attn))
    }
}

/// The residual stream after the last block, before the final norm (what SPOT reads), and
/// the last block's CLS→patch attention when asked for.
pub struct VitOutput {
    /// `[B, 1 + patches, hidden]`, CLS first.
    pub tokens: Tensor,
    /// `[B, heads, patches]`.
    pub cls_attention: Option<Tensor>,
}

pub struct Vit {
    patch_embed: PatchEmbed,
    cls_token: Tensor,
    pos_embed: Tensor,
    blocks: Vec<Block>,
    norm: LayerNorm,
    cfg: Config,
}

impl Vit {
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let n = cfg.num_patches();
        let blocks = (0..cfg.depth)
            .map(|i| Block::new(cfg, vb.pp(format!("blocks.{i}"))))
            .collect::<Result<_>>()?;
        let ln = cfg.layer_norm_eps;
        Ok(Self {
            patch_embed: PatchEmbed::new(cfg, vb.pp("patch_embed"))?,
            cls_token: vb.get((1, 1, cfg.hidden_size), "cls_token")?,
            pos_embed: vb.get((1, n + 1, cfg.hidden_size), "pos_embed")?,
            blocks,
            norm: layer_norm(cfg.hidden_size, ln, vb.pp("norm"))?,
            cfg: cfg.clone(),
        })
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// The patch embedding and every block's dense layers at `precision`.
    pub fn with_precision(self, p: Precision) -> Result<Self> {
        let blocks = self
            .blocks
            .into_iter()
            .map(|b| {
                Ok(Block {
                    attn: b.attn.with_precision(p)?,
                    mlp: b.mlp.with_precision(p)?,
                    ..b
                })
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            patch_embed: PatchEmbed {
                proj: self.patch_embed.proj.with_precision(p)?,
                ..self.patch_embed
            },
            blocks,
            ..self
        })
    }

    /// `x`: normalised images `[B, 3, 224, 224]`.
    pub fn forward(&self, x: &Tensor, keep_cls_attention: bool) -> Result<VitOutput> {
        let (b, c, h, w) = x.dims4()?;
        let s = self.cfg.image_size;
        if c != 3 || h != s || w != s {
            bail!("ViT expects [B, 3, {s}, {s}] images, got {:?}", x.dims());
        }
        let patches = self.patch_embed.forward(x)?;
        let cls = self.cls_token.broadcast_as((b, 1, self.cfg.hidden_size))?;
        let mut t = Tensor::cat(&[&cls, &patches], 1)?.broadcast_add(&self.pos_embed)?;
        let mut cls_attention = None;
        let last = self.blocks.len() - 1;
        for (i, block) in self.blocks.iter().enumerate() {
            let (next, attn) = block.forward(&t, keep_cls_attention && i == last)?;
            t = next;
            if let Some(a) = attn {
                // Row 0 (the CLS query), columns 1.. (the patches).
                cls_attention = Some(a.i((.., .., 0, 1..))?.contiguous()?);
            }
        }
        Ok(VitOutput {
            tokens: t,
            cls_attention,
        })
    }

    /// The final LayerNorm (the DINO baselines' tokens; SPOT skips it).
    pub fn final_norm(&self, tokens: &Tensor) -> Result<Tensor> {
        self.norm.forward(tokens)
    }
}

/// Drops the CLS token: `[B, 1 + N, C]` → `[B, N, C]`.
pub fn patch_tokens(tokens: &Tensor) -> Result<Tensor> {
    let n = tokens.dim(1)?;
    tokens.narrow(1, 1, n - 1)
}

/// The CLS token: `[B, 1 + N, C]` → `[B, 1, C]`.
pub fn cls_token(tokens: &Tensor) -> Result<Tensor> {
    tokens.narrow(1, 0, 1)
}

/// PyTorch's `adaptive_avg_pool2d` over a square patch grid: `[B, g·g, C]` → `[B, out·out, C]`.
/// Bin i spans `floor(i·g/out) .. ceil((i+1)·g/out)` (14 → 4: 0–4, 3–7, 7–11, 10–14).
pub fn adaptive_avg_pool_grid(tokens: &Tensor, grid: usize, out: usize) -> Result<Tensor> {
    let (b, n, c) = tokens.dims3()?;
    if n != grid * grid {
        bail!("expected {} patch tokens, got {n}", grid * grid);
    }
    let x = tokens.reshape((b, grid, grid, c))?;
    let bins: Vec<(usize, usize)> = (0..out)
        .map(|i| (i * grid / out, ((i + 1) * grid).div_ceil(out)))
        .collect();
    let mut cells = Vec::with_capacity(out * out);
    for &(r0, r1) in &bins {
        let rows = x.narrow(1, r0, r1 - r0)?;
        for &(c0, c1) in &bins {
            cells.push(rows.narrow(2, c0, c1 - c0)?.mean((1, 2))?);
        }
    }
    Tensor::stack(&cells, 1)?.reshape((b, out * out, c))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn adaptive_pool_matches_hand_computed_bins() {
        // One channel, value = row*14 + col: each bin's mean is the mean of its indices.
        let v: Vec<f32> = (0..196).map(|i| i as f32).collect();
        let t = Tensor::from_vec(v, (1, 196, 1), &Device::Cpu).unwrap();
        let p = adaptive_avg_pool_grid(&t, 14, 4)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let bins = [(0usize, 4usize), (3, 7), (7, 11), (10, 14)];
        for (i, (r0, r1)) in bins.iter().enumerate() {
            for (j, (c0, c1)) in bins.iter().enumerate() {
                let mut s = 0.0;
                for r in *r0..*r1 {
                    for c in *c0..*c1 {
                        s += (r * 14 + c) as f32;
                    }
                }
                let want = s / ((r1 - r0) * (c1 - c0)) as f32;
                assert!(
                    (p[i * 4 + j] - want).abs() < 1e-4,
                    "bin ({i},{j}): {} vs {want}",
                    p[i * 4 + j]
                );
            }
        }
    }

    #[test]
    fn rejects_wrong_image_size() {
        let vb = VarBuilder::zeros(DType::F32, &Device::Cpu);
        let mut cfg = Config::vit_base_16();
        cfg.depth = 1;
        let vit = Vit::new(&cfg, vb).unwrap();
        let x = Tensor::zeros((1, 3, 128, 128), DType::F32, &Device::Cpu).unwrap();
        let err = vit.forward(&x, false).err().unwrap().to_string();
        assert!(err.contains("[B, 3, 224, 224]"), "{err}");
    }
}
