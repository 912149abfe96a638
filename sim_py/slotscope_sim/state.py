"""A demo file's observations from its env states, without rendering (`features --encoder state`).

Each recorded env state is set on an unrendered `Session` and packed exactly as a live step
is (poses, goal, TCP, qpos, the camera models without pixels), so the tokens made from
these are the ones a closed-loop rollout sees. Frame t is the state the action at t was
taken from.
"""

import json
import os

import numpy as np


def _read(group):
    """An h5 group of env states as nested dicts of numpy arrays [T+1, ...], read once."""
    if hasattr(group, "keys"):
        return {k: _read(group[k]) for k in group.keys()}
    return np.asarray(group)


def _state_at(states, t):
    """The state dict of step t, with the batch dim ManiSkill's setters expect."""
    if isinstance(states, dict):
        return {k: _state_at(v, t) for k, v in states.items()}
    return states[t : t + 1]


def demo_observations(session, demo_dir: str, skip=()):
    """Yields (seed, actions float32 [T, 8], [packed observation of step t for t < T]) for
    every kept demo in `demo_dir`, in file order; for a seed in `skip` (already encoded) the
    observations are not made and the list is empty."""
    skip = set(int(s) for s in skip)
    import h5py

    session.set_render(False)
    base = session.base
    from .demos import part_files

    for js in part_files(demo_dir):
        with open(js) as f:
            meta = json.load(f)
        with h5py.File(js[: -len(".json")] + ".h5", "r") as h5:
            for ep in meta["episodes"]:
                g = h5[f"traj_{ep['episode_id']}"]
                actions = np.ascontiguousarray(g["actions"], dtype=np.float32)
                if int(ep["episode_seed"]) in skip:
                    yield int(ep["episode_seed"]), actions, []
                    continue
                states = _read(g["env_states"])
                session.env.reset(seed=int(ep["episode_seed"]))
                observations = []
                for t in range(len(actions)):
                    base.set_state_dict(_state_at(states, t))
                    info = base.get_info()
                    observations.append(session._pack(base.get_obs(info, unflattened=True), info))
                yield int(ep["episode_seed"]), actions, observations
