"""The `expert` policy source: ManiSkill's motion-planning solution, as an action list.

The planner runs in its own env of the same registered class with no observations, so
its actions replay unchanged through a rendering :class:`~slotscope_sim.Session`.
"""

import threading

import gymnasium as gym
import numpy as np

from . import envs as _envs

_PLANNER_ENVS: dict = {}
# The planner env and its action log are shared: one plan at a time per process, even when
# several Rust threads drive Python (the GIL alone does not keep a solve atomic).
_LOCK = threading.Lock()


class _ActionRecorder(gym.Wrapper):
    def __init__(self, env):
        super().__init__(env)
        self.actions = []

    def reset(self, **kwargs):
        self.actions = []
        return self.env.reset(**kwargs)

    def step(self, action):
        self.actions.append(np.asarray(action, dtype=np.float32).reshape(-1).copy())
        return self.env.step(action)


def _planner_env(env_id: str) -> _ActionRecorder:
    if env_id not in _PLANNER_ENVS:
        env = gym.make(
            _envs.registered_id(env_id),
            obs_mode="none",
            control_mode="pd_joint_pos",
            sim_backend="physx_cpu",
            render_backend="cpu",
            max_episode_steps=10_000,
        )
        _PLANNER_ENVS[env_id] = _ActionRecorder(env)
    return _PLANNER_ENVS[env_id]


def plan_expert(env_id: str, seed: int):
    """Plan seed `seed`. Returns (actions float32 [T, 8], planner_succeeded)."""
    from mani_skill.examples.motionplanning.panda.solutions import solvePickCube, solveStackCube

    solve = {"PickCube-v1": solvePickCube, "StackCube-v1": solveStackCube}[env_id]
    with _LOCK:
        env = _planner_env(env_id)
        res = solve(env, seed=int(seed), debug=False, vis=False)
        ok = res != -1 and bool(res[-1]["success"][0])
        actions = np.stack(env.actions).astype(np.float32) if env.actions else np.zeros((0, 8), np.float32)
    return np.ascontiguousarray(actions), ok
