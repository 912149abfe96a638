"""PyTorch references for the encoder parity tests (run by tests/encoders.rs).

Writes, into OUT:
- `a.png`, `b.png`: two 224² test images (seeded: noise, a red square, a green disc);
- DINO ViT-B/16 weights from timm's `vit_base_patch16_224.dino` built with `pretrained=False`
  under `torch.manual_seed(0)`, in three formats: `dino_official.pth` (the plain state dict of
  `dino_vitbase16_pretrain.pth`), `timm.safetensors`, and `hf/model.safetensors` (Hugging Face
  `ViTModel` naming, q/k/v split as transformers' `convert_dino_to_pytorch.py` does);
- `checkpoint.pt.tar`: a SPOT checkpoint in the official format (`torch.save` dict, the full
  state dict under `model`: `encoder.*` = that DINO with blocks 8–11 re-drawn as if fine-tuned,
  `second_encoder.*` = the DINO, `slot_attn.*`, and the decoder keys with their bool masks);
- broken files for the error tests: `dino_broken.safetensors` (a key dropped, one reshaped);
- `reference.safetensors`: every encoder's outputs on [a, b], computed here in fp32 on the CPU.

The SPOT slot encoder below is written from ../shared/docs/spot.md §5 with the official names.
"""

import argparse
import os

import numpy as np
import timm
import torch
import torch.nn as nn
import torch.nn.functional as F
from PIL import Image
from safetensors.torch import save_file

MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)


def images(out):
    rng = np.random.default_rng(7)
    ims = []
    for i, name in enumerate(["a.png", "b.png"]):
        img = (rng.random((224, 224, 3)) * 90 + 60).astype(np.uint8)
        y, x = np.mgrid[0:224, 0:224]
        img[40 + 30 * i : 100 + 30 * i, 50:110] = [220, 30, 30]
        disc = (y - 150) ** 2 + (x - 150 + 20 * i) ** 2 < 30**2
        img[disc] = [30, 200, 40]
        Image.fromarray(img).save(os.path.join(out, name))
        ims.append(img)
    x = torch.from_numpy(np.stack(ims)).permute(0, 3, 1, 2).float() / 255.0
    return (x - MEAN) / STD


class SlotAttention(nn.Module):
    def __init__(self, iters=3, slots=7, d_in=768, d_slot=256, hidden=1024, eps=1e-8):
        super().__init__()
        self.iters, self.num_slots, self.slot_size, self.eps = iters, slots, d_slot, eps
        self.norm_inputs = nn.LayerNorm(d_in)
        self.norm_slots = nn.LayerNorm(d_slot)
        self.norm_mlp = nn.LayerNorm(d_slot)
        self.project_q = nn.Linear(d_slot, d_slot, bias=False)
        self.project_k = nn.Linear(d_in, d_slot, bias=False)
        self.project_v = nn.Linear(d_in, d_slot, bias=False)
        self.gru = nn.GRUCell(d_slot, d_slot)
        self.mlp = nn.Sequential(nn.Linear(d_slot, hidden), nn.ReLU(), nn.Linear(hidden, d_slot))

    def forward(self, x, s0):
        b, n, _ = x.shape
        x = self.norm_inputs(x)
        k = self.project_k(x) * self.slot_size**-0.5
        v = self.project_v(x)
        s = s0
        for it in range(self.iters):
            if it == self.iters - 1:
                s = s.detach() + s0 - s0.detach()  # bi-level truncation
            prev = s
            q = self.project_q(self.norm_slots(s))
            logits = torch.bmm(k, q.transpose(1, 2))  # [B, N, K]
            attn = logits.softmax(dim=-1)
            masks = attn
            w = attn + self.eps
            w = w / w.sum(dim=1, keepdim=True)
            updates = torch.bmm(w.transpose(1, 2), v)
            s = self.gru(updates.reshape(-1, self.slot_size), prev.reshape(-1, self.slot_size)).view(b, -1, self.slot_size)
            s = s + self.mlp(self.norm_mlp(s))
        return s, masks


class SlotAttentionEncoder(nn.Module):
    def __init__(self, d_in=768, d_slot=256, hidden=1024):
        super().__init__()
        self.layer_norm = nn.LayerNorm(d_in)
        self.mlp = nn.Sequential(nn.Linear(d_in, d_in), nn.ReLU(), nn.Linear(d_in, d_in))
        self.slots_init = nn.Embedding(7, d_slot)
        nn.init.normal_(self.slots_init.weight)
        self.slot_attention = SlotAttention(d_in=d_in, d_slot=d_slot, hidden=hidden)

    def forward(self, f):
        f = self.mlp(self.layer_norm(f))
        s0 = self.slots_init.weight.unsqueeze(0).expand(f.shape[0], -1, -1)
        return self.slot_attention(f, s0)


def vit_blocks(m, x, norm):
    """timm ViT: tokens after the last block (optionally final-normed) and the last block's attention."""
    t = m._pos_embed(m.patch_embed(x))
    for blk in m.blocks[:-1]:
        t = blk(t)
    last = m.blocks[-1]
    y = last.norm1(t)
    b, n, c = y.shape
    qkv = last.attn.qkv(y).reshape(b, n, 3, 12, 64).permute(2, 0, 3, 1, 4)
    q, k, _ = qkv.unbind(0)
    attn = ((q * 64**-0.5) @ k.transpose(-2, -1)).softmax(-1)
    t = last(t)
    return (m.norm(t) if norm else t), attn[:, :, 0, 1:]


def hf_state_dict(sd):
    out = {
        "embeddings.cls_token": sd["cls_token"],
        "embeddings.position_embeddings": sd["pos_embed"],
        "embeddings.patch_embeddings.projection.weight": sd["patch_embed.proj.weight"],
        "embeddings.patch_embeddings.projection.bias": sd["patch_embed.proj.bias"],
        "layernorm.weight": sd["norm.weight"],
        "layernorm.bias": sd["norm.bias"],
    }
    for i in range(12):
        p, h = f"blocks.{i}.", f"encoder.layer.{i}."
        for kind in ("weight", "bias"):
            q, k, v = sd[p + "attn.qkv." + kind].chunk(3, dim=0)
            out[h + "attention.attention.query." + kind] = q
            out[h + "attention.attention.key." + kind] = k
            out[h + "attention.attention.value." + kind] = v
            out[h + "layernorm_before." + kind] = sd[p + "norm1." + kind]
            out[h + "layernorm_after." + kind] = sd[p + "norm2." + kind]
            out[h + "attention.output.dense." + kind] = sd[p + "attn.proj." + kind]
            out[h + "intermediate.dense." + kind] = sd[p + "mlp.fc1." + kind]
            out[h + "output.dense." + kind] = sd[p + "mlp.fc2." + kind]
    return {k: v.contiguous() for k, v in out.items()}


def decoder_state_dict():
    """SPOT's decoder keys (unused by the encoder), as the official checkpoint has them."""
    g = torch.Generator().manual_seed(3)
    r = lambda *s: torch.randn(*s, generator=g) * 0.02
    sd = {"bos_tokens": r(9, 1, 1, 768), "input_proj.0.weight": r(768, 768), "input_proj.1.weight": torch.ones(768),
          "input_proj.1.bias": torch.zeros(768), "slot_proj.0.weight": r(768, 256), "slot_proj.1.weight": torch.ones(768),
          "slot_proj.1.bias": torch.zeros(768), "dec.layer_norm.weight": torch.ones(768), "dec.layer_norm.bias": torch.zeros(768)}
    for j in range(4):
        p = f"dec.blocks.{j}."
        for ln in ("self_attn_layer_norm", "encoder_decoder_attn_layer_norm", "ffn_layer_norm"):
            sd[p + ln + ".weight"], sd[p + ln + ".bias"] = torch.ones(768), torch.zeros(768)
        for att in ("self_attn", "encoder_decoder_attn"):
            for proj in ("q", "k", "v", "o"):
                sd[f"{p}{att}.proj_{proj}.weight"] = r(768, 768)
        sd[p + "self_attn_mask"] = torch.triu(torch.ones(196, 196, dtype=torch.bool), diagonal=1)
        sd[p + "ffn.0.weight"], sd[p + "ffn.0.bias"] = r(3072, 768), torch.zeros(3072)
        sd[p + "ffn.2.weight"], sd[p + "ffn.2.bias"] = r(768, 3072), torch.zeros(768)
    return sd


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    os.makedirs(os.path.join(args.out, "hf"), exist_ok=True)
    torch.set_num_threads(max(1, os.cpu_count() or 1))
    x = images(args.out)
    refs = {}

    torch.manual_seed(0)
    dino = timm.create_model("vit_base_patch16_224.dino", pretrained=False).eval()
    sd = {k: v.contiguous() for k, v in dino.state_dict().items()}
    torch.save(sd, os.path.join(args.out, "dino_official.pth"))
    save_file(sd, os.path.join(args.out, "timm.safetensors"))
    save_file(hf_state_dict(sd), os.path.join(args.out, "hf", "model.safetensors"))
    broken = dict(sd)
    del broken["blocks.3.mlp.fc1.bias"]
    broken["pos_embed"] = broken["pos_embed"][:, :50].contiguous()
    save_file(broken, os.path.join(args.out, "dino_broken.safetensors"))

    with torch.no_grad():
        normed, attn = vit_blocks(dino, x, norm=True)
        dense = normed[:, 1:]
        refs["dino-cls.tokens"] = normed[:, :1]
        refs["dino-dense.tokens"] = dense
        grid = dense.transpose(1, 2).reshape(2, 768, 14, 14)
        refs["dino-4x4.tokens"] = F.adaptive_avg_pool2d(grid, 4).flatten(2).transpose(1, 2)
        for k in ("dino-cls", "dino-dense", "dino-4x4"):
            refs[k + ".attention"] = attn

    # SPOT: the fine-tuned ViT differs from DINO in blocks 8–11 only.
    torch.manual_seed(1)
    finetuned = timm.create_model("vit_base_patch16_224.dino", pretrained=False).eval()
    ft = dict(sd)
    fsd = finetuned.state_dict()
    for k in fsd:
        if any(k.startswith(f"blocks.{i}.") for i in range(8, 12)):
            ft[k] = fsd[k]
    finetuned.load_state_dict(ft)
    torch.manual_seed(2)
    slot_attn = SlotAttentionEncoder().eval()
    model = {f"encoder.{k}": v for k, v in ft.items()}
    model.update({f"second_encoder.{k}": v for k, v in sd.items()})
    model.update({f"slot_attn.{k}": v for k, v in slot_attn.state_dict().items()})
    model.update(decoder_state_dict())
    ckpt = {"epoch": 50, "best_val_loss": 0.0, "best_mbo_i": 0.0, "model": {k: v.contiguous() for k, v in model.items()}}
    torch.save(ckpt, os.path.join(args.out, "checkpoint.pt.tar"))
    with torch.no_grad():
        feats, _ = vit_blocks(finetuned, x, norm=False)
        slots, masks = slot_attn(feats[:, 1:])
        refs["spot.tokens"] = slots
        refs["spot.masks"] = masks
        refs["spot.patch_counts"] = F.one_hot(masks.argmax(-1), 7).sum(1).to(torch.int32)
        # Runner-up gap per patch, so the test can tell exact ties from disagreements.
        top2 = masks.topk(2, dim=-1).values
        refs["spot.argmax_margin"] = top2[..., 0] - top2[..., 1]

    save_file({k: v.contiguous() for k, v in refs.items()}, os.path.join(args.out, "reference.safetensors"))
    print("wrote", args.out)


if __name__ == "__main__":
    main()
