"""Episodes in ManiSkill's trajectory format, and reading them back for replay.

`TrajectoryWriter` writes what `RecordEpisode` writes — `traj_<i>/{actions, env_states,
terminated, truncated, success}` in the .h5 and `env_info` + `episodes` in the .json — for
episodes stepped through a `Session`, on the *stock* env id (slotscope's variants only add a
camera and show the goal sphere; the physics are the same), with slotscope's own fields
(policy, taxonomy label) under each episode's `"slotscope"` key. `Recorded` reads one episode
of such a file, or of any ManiSkill demo file, and compares a live session's state with it.
"""

import json
import os

import numpy as np

STOCK_IDS = {"SlotscopePickCube-v1": "PickCube-v1", "SlotscopeStackCube-v1": "StackCube-v1"}


def _stack(states: list) -> dict:
    """[state_dict per step] → the same nesting with arrays [T+1, …] (batch dim dropped)."""
    first = states[0]
    if isinstance(first, dict):
        return {k: _stack([s[k] for s in states]) for k in first}
    return np.stack([np.asarray(s)[0] for s in states])


def _write(group, key, data) -> None:
    if isinstance(data, dict):
        sub = group.create_group(key, track_order=True)
        for k, v in data.items():
            _write(sub, k, v)
    else:
        group.create_dataset(key, data=data, dtype=data.dtype)


class TrajectoryWriter:
    """Appends episodes to `<stem>.h5` + `<stem>.json` (the JSON rewritten after each, so a
    crash keeps every finished episode)."""

    def __init__(self, stem: str, env_id: str, max_episode_steps: int, source_desc: str):
        import h5py

        os.makedirs(os.path.dirname(os.path.abspath(stem)), exist_ok=True)
        self.h5_path, self.json_path = stem + ".h5", stem + ".json"
        self.h5 = h5py.File(self.h5_path, "w")
        # Until its first flush the file cannot be opened: a run killed inside its first
        # episode would leave a torn file beside its finished ones.
        self.h5.flush()
        self.meta = {
            "env_info": {
                "env_id": STOCK_IDS.get(env_id, env_id),
                "env_kwargs": {
                    "obs_mode": "none",
                    "control_mode": "pd_joint_pos",
                    "sim_backend": "physx_cpu",
                    "robot_uids": "panda",
                },
                "max_episode_steps": int(max_episode_steps),
            },
            "source_type": "slotscope",
            "source_desc": source_desc,
            "episodes": [],
        }
        self._dump()

    def _dump(self) -> None:
        tmp = self.json_path + ".tmp"
        with open(tmp, "w") as f:
            json.dump(self.meta, f, indent=2)
        os.replace(tmp, self.json_path)

    def add(self, session, seed: int, slotscope_meta: str) -> int:
        """Writes the session's last episode (states since its reset, actions, success)."""
        actions = np.asarray(session.actions, dtype=np.float32).reshape(-1, 8)
        steps = len(actions)
        i = len(self.meta["episodes"])
        g = self.h5.create_group(f"traj_{i}", track_order=True)
        g.create_dataset("actions", data=actions, dtype=np.float32)
        g.create_dataset("terminated", data=np.asarray(session.successes, dtype=bool))
        g.create_dataset("truncated", data=np.zeros(steps, dtype=bool))
        g.create_dataset("success", data=np.asarray(session.successes, dtype=bool))
        _write(g, "env_states", _stack(session.states))
        self.h5.flush()
        success = bool(session.successes[-1]) if steps else False
        self.meta["episodes"].append(
            {
                "episode_id": i,
                "episode_seed": int(seed),
                "control_mode": "pd_joint_pos",
                "elapsed_steps": steps,
                "reset_kwargs": {"seed": int(seed)},
                "success": success,
                "slotscope": json.loads(slotscope_meta),
            }
        )
        self._dump()
        return i

    def close(self) -> None:
        self.h5.close()


def episodes(h5_path: str) -> tuple:
    """(env id, [(episode id, seed, steps, success, taxonomy label or "")]) of a trajectory file."""
    json_path = h5_path[: -len(".h5")] + ".json" if h5_path.endswith(".h5") else h5_path + ".json"
    with open(json_path) as f:
        meta = json.load(f)
    out = []
    for ep in meta["episodes"]:
        seed = ep.get("episode_seed", ep.get("reset_kwargs", {}).get("seed"))
        label = (ep.get("slotscope") or {}).get("label", "")
        out.append((int(ep["episode_id"]), int(seed), int(ep.get("elapsed_steps", 0)), bool(ep.get("success", False)), label))
    return meta["env_info"]["env_id"], out


def _flat(d, prefix=""):
    if isinstance(d, dict):
        for k in d:
            yield from _flat(d[k], f"{prefix}/{k}")
    else:
        yield prefix, d


class Recorded:
    """One episode of a trajectory file: its actions and (if recorded) its env states."""

    def __init__(self, h5_path: str, episode_id: int):
        import h5py

        with h5py.File(h5_path, "r") as f:
            g = f[f"traj_{episode_id}"]
            self.actions = np.ascontiguousarray(np.asarray(g["actions"], dtype=np.float32))
            self.states = None
            if "env_states" in g:
                self.states = {k: np.asarray(v) for k, v in _flat(_read(g["env_states"]))}

    def state_diff(self, session, t: int) -> float:
        """Max |live − recorded| over every actor and articulation state at step t; -1 when
        the file has no states. A key missing on either side counts as infinite."""
        if self.states is None:
            return -1.0
        live = dict(_flat(session.base.get_state_dict()))
        worst = 0.0
        for k, rec in self.states.items():
            if k not in live or t >= len(rec):
                return float("inf")
            cur = live[k].cpu().numpy()[0] if hasattr(live[k], "cpu") else np.asarray(live[k])[0]
            worst = max(worst, float(np.max(np.abs(cur.astype(np.float64) - rec[t].astype(np.float64)))) if cur.size else worst)
        return worst


def _read(group):
    import h5py

    return {k: (_read(v) if isinstance(v, h5py.Group) else np.asarray(v)) for k, v in group.items()}


def _key(ep) -> tuple:
    """An episode's identity across trajectory files: its seed and its policy."""
    return (int(ep.get("episode_seed", ep.get("reset_kwargs", {}).get("seed", -1))), (ep.get("slotscope") or {}).get("policy") or "")


def _readable(h5_path: str) -> tuple:
    """(the file's JSON, or None; the ids of its listed episodes whose every dataset reads
    back). A file torn by a kill inside a write (HDF5 is not crash-safe) reads as far as it
    can: nothing of it, when it cannot be opened."""
    import h5py

    try:
        with open(h5_path[: -len(".h5")] + ".json") as f:
            meta = json.load(f)
    except (OSError, ValueError):
        return None, set()
    ok = set()
    try:
        with h5py.File(h5_path, "r") as f:
            for ep in meta["episodes"]:
                try:
                    g = f[f"traj_{ep['episode_id']}"]
                    g.visititems(lambda _, o: o[()] if isinstance(o, h5py.Dataset) else None)
                    ok.add(ep["episode_id"])
                except Exception:
                    pass
    except OSError as e:
        # A live writer's file is not a torn one: taking it for one would run its episodes
        # again beside it.
        if "unable to lock file" in str(e).lower():
            raise RuntimeError(f"{h5_path} is open for writing in another process: stop that run first") from e
    return meta, ok


def readable(h5_path: str) -> list:
    """[(seed, policy)] of the episodes of a trajectory file that read back whole."""
    meta, ok = _readable(h5_path)
    keys = [_key(ep) for ep in (meta or {}).get("episodes", []) if ep["episode_id"] in ok]
    return [k for k in keys if k[0] >= 0]  # a file from elsewhere may name no seed


def merge(parts: list, stem: str) -> tuple:
    """Concatenates trajectory files (same env) into `<stem>.h5/.json`, renumbering episodes;
    returns (episodes written, episodes left out as unreadable in every part). An episode
    (seed and policy) in more than one part keeps its last readable copy: a resumed eval runs
    again an episode whose trajectory a killed run had already written, or had torn."""
    import h5py

    read = [_readable(p) for p in parts]
    metas = [m for m, _ in read if m is not None]
    if not metas:
        raise ValueError(f"none of the trajectory files {parts} can be read")
    if len({m["env_info"]["env_id"] for m in metas}) > 1:
        raise ValueError("trajectory files of different envs cannot be merged")
    listed = {_key(ep) for m in metas for ep in m["episodes"]}
    last = {}
    for k, (m, ok) in enumerate(read):
        for ep in (m or {}).get("episodes", []):
            if ep["episode_id"] in ok:
                last[_key(ep)] = (k, ep["episode_id"])
    out = dict(metas[0], episodes=[])
    with h5py.File(stem + ".h5", "w") as dst:
        for k, (p, (m, ok)) in enumerate(zip(parts, read)):
            if not any(v[0] == k for v in last.values()):
                continue
            with h5py.File(p, "r") as src:
                for ep in m["episodes"]:
                    if last.get(_key(ep)) != (k, ep["episode_id"]):
                        continue
                    i = len(out["episodes"])
                    src.copy(src[f"traj_{ep['episode_id']}"], dst, name=f"traj_{i}")
                    out["episodes"].append(dict(ep, episode_id=i))
    tmp = stem + ".json.tmp"
    with open(tmp, "w") as f:
        json.dump(out, f, indent=2)
    os.replace(tmp, stem + ".json")
    return len(out["episodes"]), len(listed - set(last))
