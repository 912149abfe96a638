#!/usr/bin/env python3
"""Is it my encoder or my policy? A linear probe of the cube's position from a pixel
encoder's cached tokens, against the state tokenizer's ground truth of the same demos.

    python3 scripts/probe_cube_position.py data/features/spot-small data/features/state

Fits ridge regression (tokens Z-scored per component) from every frame's visual tokens to
the cube's world position on all demos but the last 100 (by seed) and reports the held-out
error in cm. A grasp needs about 1 cm; predicting the mean is the baseline. Run it with the
venv's Python (numpy, safetensors).
"""
import glob
import os
import sys

import numpy as np
from safetensors.numpy import load_file


def main(pixel_dir: str, state_dir: str, held_out: int = 100) -> None:
    xs, ys, seeds = [], [], []
    for f in sorted(glob.glob(os.path.join(pixel_dir, "demo_*.safetensors"))):
        st = os.path.join(state_dir, os.path.basename(f))
        if not os.path.exists(st):
            continue
        a, b = load_file(f)["tokens"], load_file(st)["tokens"]
        if len(a) != len(b):
            continue
        xs.append(a.reshape(len(a), -1))
        ys.append(b[:, 0, :3])  # state token 0: the cube's pose, position first
        seeds.append(np.full(len(a), int(os.path.basename(f)[5:10])))
    if not xs:
        sys.exit(f"no demo shards in both {pixel_dir} and {state_dir}: run `slotscope features` for each")
    x, y, s = np.concatenate(xs), np.concatenate(ys), np.concatenate(seeds)
    test = np.isin(s, np.unique(s)[-held_out:])
    mu, sd = x[~test].mean(0), x[~test].std(0) + 1e-3
    z = np.hstack([(x - mu) / sd, np.ones((len(x), 1))])
    a = z[~test]
    w = np.linalg.solve(a.T @ a + 10.0 * np.eye(a.shape[1]), a.T @ y[~test])
    err = 100 * np.linalg.norm(z[test] @ w - y[test], axis=1)
    base = 100 * np.linalg.norm(y[test] - y[~test].mean(0), axis=1)
    print(f"{len(x)} frames of {len(np.unique(s))} demos; held out: the last {held_out} demos")
    print(f"cube position from the tokens: mean {err.mean():.2f} cm, median {np.median(err):.2f} cm, "
          f"p90 {np.percentile(err, 90):.2f} cm (predicting the mean: {base.mean():.2f} cm)")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
