"""PyTorch half of `slotscope bench policy`: the reference policy (policy.py) timed on one
policy step (batch 1, 85 tokens → chunk) and one training step (batch 32, AdamW), median ms."""

import argparse
import json
import os
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(__file__))
from policy import Policy  # noqa: E402


def median_ms(fn, warmup, iters):
    times = []
    for i in range(warmup + iters):
        t0 = time.perf_counter()
        fn()
        if i >= warmup:
            times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--batch", type=int, default=32)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    p = Policy("2d-exact")
    x1 = (torch.randn(1, 5, 14, 256), torch.randn(1, 5, 7), torch.rand(1, 5, 4))
    xb = (torch.randn(args.batch, 5, 14, 256), torch.randn(args.batch, 5, 7), torch.rand(args.batch, 5, 4))
    yb = torch.randn(args.batch, 10, 8)
    p.eval()

    def infer():
        with torch.no_grad():
            p(*x1)

    opt = torch.optim.AdamW(p.parameters(), lr=1e-4)

    def train_step():
        p.train()
        opt.zero_grad()
        out = p(*xb)
        loss = ((out[..., :7] - yb[..., :7]) ** 2).mean() + torch.nn.functional.binary_cross_entropy_with_logits(
            out[..., 7], (yb[..., 7] > 0).float())
        loss.backward()
        opt.step()

    out = {"infer": median_ms(infer, args.warmup, args.iters), "train": median_ms(train_step, 1, max(3, args.iters // 4))}
    out["_torch"] = torch.__version__
    print(json.dumps(out))


if __name__ == "__main__":
    main()
