"""PyTorch half of `slotscope bench policy`, as a timing server (`--serve`, see
app/src/bench_server.rs): the reference policy (policy.py) on one policy step (batch 1,
85 tokens → chunk) in fp32 or under bf16 autocast, or one training step (AdamW), per request.

After one line {"ready": ...} it reads lines "fp32", "bf16" or "train" on stdin and answers
each with {"ms": ...}."""

import argparse
import json
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(__file__))
from policy import Policy  # noqa: E402

# slotscope's presets (core/src/policy/config.rs); small and tiny on spot-small's 64-wide slots.
PRESETS = {
    "paper": dict(visual_dim=256, d=256, n_layer=8, n_head=8, hidden=256, mlp_hidden=256),
    "small": dict(visual_dim=64, d=64, n_layer=3, n_head=4, hidden=64, mlp_hidden=128),
    "tiny": dict(visual_dim=64, d=64, n_layer=2, n_head=4, hidden=64, mlp_hidden=64),
}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--config", choices=list(PRESETS), default="paper")
    ap.add_argument("--tokens", type=int, default=14, help="visual tokens per frame")
    ap.add_argument("--token-dim", type=int, help="their width (default: the preset's visual_dim)")
    ap.add_argument("--serve", action="store_true", help="time one step per stdin request (the only mode)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    kw = dict(PRESETS[args.config])
    if args.token_dim:
        kw["visual_dim"] = args.token_dim
    p = Policy("2d-exact", visual_tokens=args.tokens, **kw)
    vd, nt = kw["visual_dim"], args.tokens
    x1 = (torch.randn(1, 5, nt, vd), torch.randn(1, 5, 7), torch.rand(1, 5, 4))
    xb = (torch.randn(args.batch, 5, nt, vd), torch.randn(args.batch, 5, 7), torch.rand(args.batch, 5, 4))
    yb = torch.randn(args.batch, 10, 8)
    opt = torch.optim.AdamW(p.parameters(), lr=1e-4)

    def train_step():
        p.train()
        opt.zero_grad()
        out = p(*xb)
        loss = ((out[..., :7] - yb[..., :7]) ** 2).mean() + torch.nn.functional.binary_cross_entropy_with_logits(
            out[..., 7], (yb[..., 7] > 0).float())
        loss.backward()
        opt.step()
        p.eval()

    p.eval()
    print(json.dumps({"ready": True, "_torch": torch.__version__}), flush=True)
    # One outer autocast region for the whole session, so its cache of bf16 weight copies
    # lives across steps (as in a deployed bf16 model) instead of being rebuilt per step;
    # fp32 and training steps switch it off inside.
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        for line in sys.stdin:
            mode = line.strip()
            t0 = time.perf_counter()
            if mode == "train":
                with torch.enable_grad(), torch.autocast("cpu", enabled=False):
                    train_step()
            else:
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=mode == "bf16"):
                    p(*x1)
            ms = (time.perf_counter() - t0) * 1e3
            print(json.dumps({"ms": ms}), flush=True)


if __name__ == "__main__":
    main()
