"""The Python half of `slotscope bench sim`: the same stepping loop without the bridge."""

import time

import numpy as np


def steps_per_second(session, actions, seed: int, warmup: int, steps: int) -> float:
    actions = np.asarray(actions, dtype=np.float32).reshape(-1, 8)
    session.reset(seed)
    i = 0
    t0 = time.perf_counter()
    for n in range(warmup + steps):
        if n == warmup:
            t0 = time.perf_counter()
        if i == len(actions):
            session.reset(seed)
            i = 0
        session.step(actions[i])
        i += 1
    return steps / (time.perf_counter() - t0)
