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


def attempted(out_dir: str) -> list:
    """Seeds attempted by earlier runs into `out_dir`: [(seed, ok, steps)]."""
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
        self.attempted[int(seed)] = {"ok": ok, "steps": steps}
        tmp = self.attempted_path + ".tmp"
        with open(tmp, "w") as f:
            json.dump({str(k): v for k, v in sorted(self.attempted.items())}, f)
        os.replace(tmp, self.attempted_path)
        return ok, steps

    def close(self) -> None:
        self.env.close()


def load(out_dir: str) -> list:
    """Every kept demo in `out_dir`, in seed order: [(seed, actions float32 [T, 8])]."""
    import glob

    import h5py

    demos = []
    for js in sorted(glob.glob(os.path.join(out_dir, "part-*.json"))):
        with open(js) as f:
            meta = json.load(f)
        h5 = js[: -len(".json")] + ".h5"
        with h5py.File(h5, "r") as f:
            for ep in meta["episodes"]:
                actions = np.asarray(f[f"traj_{ep['episode_id']}"]["actions"], dtype=np.float32)
                demos.append((int(ep["episode_seed"]), np.ascontiguousarray(actions)))
    demos.sort(key=lambda d: d[0])
    return demos
