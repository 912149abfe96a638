"""PyTorch reference for the bundled `spot-small` encoder: timm's VisionTransformer at the
small size (96 wide, 3 blocks, 4 heads, MLP 192, LayerNorm eps 1e-6, exact GELU) and the
same SlotAttentionEncoder as SPOT's (96 → 7 slots of 64, MLP 128), loaded from the bundled
safetensors (SPOT naming). Writes a.png/b.png and small.safetensors (tokens, masks, and the
study's tokenizations of the same ViT: patches [B, 196, 96] — what slot attention reads —,
global = their mean, grid_4x4 = torch's adaptive_avg_pool2d to 4×4) to --out; with --bench,
prints ms per step (both views) instead."""

import argparse
import json
import os
import statistics
import sys
import time
from functools import partial

import torch
import torch.nn as nn
from safetensors.torch import load_file, save_file

sys.path.insert(0, os.path.dirname(__file__))
from encoders import SlotAttentionEncoder, images  # noqa: E402

from timm.models.vision_transformer import VisionTransformer  # noqa: E402

ROOT = os.path.join(os.path.dirname(__file__), "..", "..")


def build(weights):
    sd = load_file(weights)
    vit = VisionTransformer(
        img_size=224, patch_size=16, embed_dim=96, depth=3, num_heads=4, mlp_ratio=2.0,
        qkv_bias=True, norm_layer=partial(nn.LayerNorm, eps=1e-6), num_classes=0,
    ).eval()
    vit.load_state_dict({k[len("encoder."):]: v for k, v in sd.items() if k.startswith("encoder.")})
    sa = SlotAttentionEncoder(d_in=96, d_slot=64, hidden=128).eval()
    sa.load_state_dict({k[len("slot_attn."):]: v for k, v in sd.items() if k.startswith("slot_attn.")})

    def patches(x):
        t = vit._pos_embed(vit.patch_embed(x))
        for blk in vit.blocks:
            t = blk(t)
        return t[:, 1:]  # before the final norm, CLS dropped, as SPOT

    def forward(x):
        return sa(patches(x))

    forward.patches = patches
    return forward


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--weights", default=os.path.join(ROOT, "assets/models/spot-small/encoder.safetensors"))
    ap.add_argument("--bench", action="store_true")
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    os.makedirs(args.out, exist_ok=True)
    forward = build(args.weights)
    x = images(args.out)
    with torch.no_grad():
        if args.bench:
            times = []
            for i in range(args.warmup + args.iters):
                t0 = time.perf_counter()
                forward(x)
                if i >= args.warmup:
                    times.append((time.perf_counter() - t0) * 1e3)
            print(json.dumps({"spot-small": statistics.median(times), "_torch": torch.__version__}))
            return
        slots, masks = forward(x)
        p = forward.patches(x)
        b, n, c = p.shape
        grid = p.transpose(1, 2).reshape(b, c, 14, 14)
        grid_4x4 = torch.nn.functional.adaptive_avg_pool2d(grid, 4).flatten(2).transpose(1, 2)
    save_file(
        {
            "tokens": slots.contiguous(),
            "masks": masks.contiguous(),
            "patches": p.contiguous(),
            "global": p.mean(1, keepdim=True).contiguous(),
            "grid_4x4": grid_4x4.contiguous(),
        },
        os.path.join(args.out, "small.safetensors"),
    )


if __name__ == "__main__":
    main()
