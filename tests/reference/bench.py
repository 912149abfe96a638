"""PyTorch half of `slotscope bench encoder`: the reference encoders timed on the same
machine, same images and same checkpoint. Prints one JSON object: encoder id → ms per step
(one step = both 224² camera views, batched), median over the timed iterations.

With --serve it times one step per request instead, so the Rust side can interleave its own
steps with PyTorch's and both see the same machine load: after one line {"ready": ...} it
reads lines "ENCODER fp32|bf16" on stdin and answers each with {"ms": ...}."""

import argparse
import json
import os
import statistics
import sys
import time

import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(__file__))
from encoders import SlotAttentionEncoder, images, vit_blocks  # noqa: E402

import timm  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", required=True, help="a SPOT checkpoint.pt.tar")
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--bf16", action="store_true", help="also time bf16 autocast")
    ap.add_argument("--serve", action="store_true", help="time one step per stdin request")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    sd = torch.load(args.weights, map_location="cpu", weights_only=True)["model"]
    spot_vit = timm.create_model("vit_base_patch16_224.dino", pretrained=False).eval()
    spot_vit.load_state_dict({k[len("encoder."):]: v for k, v in sd.items() if k.startswith("encoder.")})
    dino = timm.create_model("vit_base_patch16_224.dino", pretrained=False).eval()
    dino.load_state_dict({k[len("second_encoder."):]: v for k, v in sd.items() if k.startswith("second_encoder.")})
    sa = SlotAttentionEncoder().eval()
    sa.load_state_dict({k[len("slot_attn."):]: v for k, v in sd.items() if k.startswith("slot_attn.")})
    tmp = os.path.join(os.path.dirname(args.weights), "bench-images")
    os.makedirs(tmp, exist_ok=True)
    x = images(tmp)

    def spot():
        f, _ = vit_blocks(spot_vit, x, norm=False)
        return sa(f[:, 1:])

    def dino_cls():
        t, a = vit_blocks(dino, x, norm=True)
        return t[:, :1], a

    def dino_4x4():
        t, a = vit_blocks(dino, x, norm=True)
        g = t[:, 1:].transpose(1, 2).reshape(2, 768, 14, 14)
        return F.adaptive_avg_pool2d(g, 4), a

    def dino_dense():
        t, a = vit_blocks(dino, x, norm=True)
        return t[:, 1:], a

    fns = {"spot": spot, "dino-cls": dino_cls, "dino-4x4": dino_4x4, "dino-dense": dino_dense}
    if args.serve:
        serve(fns)
        return
    out = {}
    modes = [("fp32", False)] + ([("bf16", True)] if args.bf16 else [])
    for name, fn in fns.items():
        for mode, autocast in modes:
            times = []
            with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
                for i in range(args.warmup + args.iters):
                    t0 = time.perf_counter()
                    fn()
                    if i >= args.warmup:
                        times.append((time.perf_counter() - t0) * 1e3)
            out[name if mode == "fp32" else f"{name}/{mode}"] = statistics.median(times)
    out["_threads"] = torch.get_num_threads()
    out["_torch"] = torch.__version__
    print(json.dumps(out))


def serve(fns):
    print(json.dumps({"ready": True, "_torch": torch.__version__, "_threads": torch.get_num_threads()}), flush=True)
    # One outer autocast region for the whole session, so its cache of bf16 weight copies
    # lives across steps (as in a deployed bf16 model) instead of being rebuilt per step;
    # fp32 steps switch it off inside.
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        for line in sys.stdin:
            name, mode = line.split()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=mode == "bf16"):
                t0 = time.perf_counter()
                fns[name]()
                ms = (time.perf_counter() - t0) * 1e3
            print(json.dumps({"ms": ms}), flush=True)


if __name__ == "__main__":
    main()
