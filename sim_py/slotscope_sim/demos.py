"""Motion-planner demonstrations in ManiSkill's own trajectory format.

Each part file `part-<first seed>.h5` + `.json` is written by ManiSkill's `RecordEpisode` on
the *stock* env id (`PickCube-v1`, or `StackCube-v1` with `robot_uids="panda"`), so
`mani_skill.trajectory.replay_trajectory` and the other ManiSkill tools read it as is.
The physics are those of slotscope's two-camera variants (they only add a camera and show
the goal sphere), so the actions replay unchanged there. Only successful episodes are kept;
`attempted.json` lists every seed tried, which makes a run resumable.
"""

import json
import os

import gymnasium as gym
import numpy as np
from mani_skill.utils.wrappers.record import RecordEpisode

ROBOT = {"PickCube-v1": "panda", "StackCube-v1": "panda"}


def _readable_seeds(js: str) -> dict:
    """{seed: steps} of a part file's trajectories that can be read back; raises if the .h5
    is unreadable as a whole (a hard kill while ManiSkill's writer held it open)."""
    import h5py

    with open(js) as f:
        meta = json.load(f)
    seeds = {}
    with h5py.File(js[: -len(".json")] + ".h5", "r") as h5:
        for ep in meta["episodes"]:
            try:
                g = h5[f"traj_{ep['episode_id']}"]
                if len(g["actions"]) > 0 and "env_states" in g:
                    seeds[int(ep["episode_seed"])] = len(g["actions"])
            except (KeyError, OSError, ValueError):
                pass
    return seeds


def recover(out_dir: str) -> list:
    """Makes `attempted.json` true again after a crash: a part file that cannot be read is
    moved aside (`*.broken`) and a kept seed whose trajectory is not readable is forgotten,
    so the next run plans it again. Returns [(part, seeds lost)] for what was repaired."""
    import glob

    path = os.path.join(out_dir, "attempted.json")
    if not os.path.exists(path):
        return []
    with open(path) as f:
        done = {int(k): v for k, v in json.load(f).items()}
    readable, repaired = {}, []
    for js in sorted(glob.glob(os.path.join(out_dir, "part-*.json"))):
        try:
            readable.update(_readable_seeds(js))
        except (OSError, ValueError, KeyError) as e:
            for p in (js, js[: -len(".json")] + ".h5"):
                if os.path.exists(p):
                    os.replace(p, p + ".broken")
            repaired.append((os.path.basename(js[: -len(".json")]), str(e).splitlines()[0]))
    lost = [s for s, v in done.items() if v["ok"] and s not in readable]
    # A kill between a demo's flush and its mark leaves it kept but not marked: mark it, so
    # the next run does not plan it into a second part file.
    unmarked = sorted(set(readable) - set(done))
    for s in lost:
        del done[s]
    for s in unmarked:
        done[s] = {"ok": True, "steps": readable[s]}
    if lost or unmarked:
        _write_json(path, {str(k): v for k, v in sorted(done.items())})
    if lost:
        repaired.append(("attempted.json", f"{len(lost)} kept seed(s) without a readable trajectory will be planned again"))
    if unmarked:
        repaired.append(("attempted.json", f"{len(unmarked)} kept seed(s) written but not yet marked are marked done"))
    return repaired


def _write_json(path: str, value) -> None:
    """Atomically and durably: the data is on disk before the rename makes it the record."""
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(value, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fd = os.open(os.path.dirname(path) or ".", os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fault(name: str) -> None:
    """`SLOTSCOPE_FAULT=NAME[@N]`: SIGKILL the N-th time here (the crash tests; see app/src/fault.rs)."""
    want = os.environ.get("SLOTSCOPE_FAULT", "")
    point, _, n = want.partition("@")
    if point != name:
        return
    _HITS[name] = _HITS.get(name, 0) + 1
    if _HITS[name] == int(n or 1):
        import signal

        print(f"fault injection: SIGKILL at {name}", flush=True)
        os.kill(os.getpid(), signal.SIGKILL)


_HITS: dict = {}


def attempted(out_dir: str) -> list:
    """Seeds attempted by earlier runs into `out_dir`: [(seed, ok, steps)], after
    [`recover`] has made the record match what the part files really hold."""
    for what, why in recover(out_dir):
        print(f"demos: repaired {what} in {out_dir}: {why}", flush=True)
    path = os.path.join(out_dir, "attempted.json")
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [(int(k), v["ok"], v["steps"]) for k, v in sorted(json.load(f).items(), key=lambda kv: int(kv[0]))]


def _free_name(out_dir: str, first_seed: int) -> str:
    # RecordEpisode truncates an existing .h5 of the same name: never reuse one.
    name, i = f"part-{first_seed:05d}", 1
    while os.path.exists(os.path.join(out_dir, name + ".h5")) or os.path.exists(os.path.join(out_dir, name + ".json")):
        name, i = f"part-{first_seed:05d}-{i}", i + 1
    return name


class DemoWriter:
    def __init__(self, env_id: str, out_dir: str, first_seed: int, max_episode_steps: int = 500):
        if env_id not in ROBOT:
            raise ValueError(f"unknown env id {env_id!r}; valid ids: {', '.join(ROBOT)}")
        from mani_skill.examples.motionplanning.panda.solutions import solvePickCube, solveStackCube

        self.solve = {"PickCube-v1": solvePickCube, "StackCube-v1": solveStackCube}[env_id]
        self.out_dir = out_dir
        os.makedirs(out_dir, exist_ok=True)
        self.attempted_path = os.path.join(out_dir, "attempted.json")
        self.attempted = {s: {"ok": ok, "steps": n} for s, ok, n in attempted(out_dir)}
        env = gym.make(
            env_id,
            obs_mode="none",
            control_mode="pd_joint_pos",
            sim_backend="physx_cpu",
            render_backend="none",
            robot_uids=ROBOT[env_id],
            max_episode_steps=max_episode_steps,
        )
        self.env = RecordEpisode(
            env,
            output_dir=out_dir,
            trajectory_name=_free_name(out_dir, first_seed),
            save_video=False,
            save_on_reset=False,
            record_reward=False,
            source_type="motionplanning",
            source_desc="ManiSkill's panda motion-planning solution, recorded by slotscope demos",
        )

    def record(self, seed: int):
        """Plans `seed`; keeps the episode if it succeeded. Returns (ok, steps)."""
        res = self.solve(self.env, seed=int(seed), debug=False, vis=False)
        ok = res != -1 and bool(res[-1]["success"][0])
        steps = int(self.env.unwrapped.elapsed_steps[0]) if hasattr(self.env.unwrapped, "elapsed_steps") else 0
        self.env.flush_trajectory(save=ok)
        # The .h5 stays open in ManiSkill's writer: flush its metadata before the seed is
        # marked done, so a hard kill (kill -9, the OOM killer) leaves every kept demo readable.
        self.env._h5_file.flush()
        os.fsync(self.env._h5_file.id.get_vfd_handle())
        _fault("demos:before-marker")
        self.attempted[int(seed)] = {"ok": ok, "steps": steps}
        _write_json(self.attempted_path, {str(k): v for k, v in sorted(self.attempted.items())})
        return ok, steps

    def close(self) -> None:
        self.env.close()


def part_files(path: str) -> list:
    """The trajectory JSON files of a demos folder (`part-*.json`), or of one trajectory
    file given as its `.h5` or `.json` (as `replay` takes)."""
    import glob

    if os.path.isfile(path):
        js = path[: -len(".h5")] + ".json" if path.endswith(".h5") else path
        if not (js.endswith(".json") and os.path.isfile(js)):
            raise ValueError(f"{path}: not a ManiSkill trajectory file (its .json beside it is missing)")
        return [js]
    return sorted(glob.glob(os.path.join(path, "part-*.json")))


def load(out_dir: str) -> list:
    """Every kept demo in `out_dir` (a folder or one trajectory file), in seed order:
    [(seed, actions float32 [T, 8])]."""
    import h5py

    demos = []
    for js in part_files(out_dir):
        with open(js) as f:
            meta = json.load(f)
        h5 = js[: -len(".json")] + ".h5"
        with h5py.File(h5, "r") as f:
            for ep in meta["episodes"]:
                actions = np.asarray(f[f"traj_{ep['episode_id']}"]["actions"], dtype=np.float32)
                demos.append((int(ep["episode_seed"]), np.ascontiguousarray(actions)))
    demos.sort(key=lambda d: d[0])
    return demos
