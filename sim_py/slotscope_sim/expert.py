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


class _Enough(Exception):
    """The counterfactual has the actions it asked for: the rest of the plan is not run."""


class _ActionRecorder(gym.Wrapper):
    def __init__(self, env):
        super().__init__(env)
        self.actions = []
        self.tcp = []
        # A counterfactual's: the live env's state to start from, and how many actions it wants.
        self.start_state = None
        self.limit = None

    def reset(self, **kwargs):
        self.actions, self.tcp = [], []
        out = self.env.reset(**kwargs)
        if self.start_state is not None:
            self.env.unwrapped.set_state_dict(self.start_state)
        return out

    def step(self, action):
        if self.limit is not None and len(self.actions) >= self.limit:
            raise _Enough()
        self.actions.append(np.asarray(action, dtype=np.float32).reshape(-1).copy())
        out = self.env.step(action)
        self.tcp.append(self.env.unwrapped.agent.tcp.pose.p[0].cpu().numpy().astype(np.float32))
        return out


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


def counterfactual(env_id: str, seed: int, session, policy_actions, horizon: int):
    """The expert's answer from the live episode's current state, computed in the planner's
    own env (the live one is only read, so the episode continues exactly as without it).

    Returns (expert actions float32 [h, 8], the expert's TCP positions [h, 3], the TCP
    positions the policy's `policy_actions` reach from the same state [k, 3], whether the
    planner found a plan from there)."""
    from mani_skill.examples.motionplanning.panda.solutions import solvePickCube, solveStackCube

    solve = {"PickCube-v1": solvePickCube, "StackCube-v1": solveStackCube}[env_id]
    state = session.base.get_state_dict()
    with _LOCK:
        env = _planner_env(env_id)
        env.start_state, env.limit = state, int(horizon)
        planned = True
        try:
            res = solve(env, seed=int(seed), debug=False, vis=False)
            planned = res != -1
        except _Enough:
            pass
        except Exception:  # the planner's own failure from an odd state: no plan
            planned = False
        finally:
            env.limit = None
        expert = np.stack(env.actions).astype(np.float32) if env.actions else np.zeros((0, 8), np.float32)
        expert_tcp = np.stack(env.tcp).astype(np.float32) if env.tcp else np.zeros((0, 3), np.float32)
        # Where the policy's chunk takes the TCP from the same state.
        env.reset(seed=int(seed))
        env.start_state = None
        for a in np.asarray(policy_actions, dtype=np.float32).reshape(-1, 8):
            env.step(a)
        policy_tcp = np.stack(env.tcp).astype(np.float32) if env.tcp else np.zeros((0, 3), np.float32)
    return (np.ascontiguousarray(expert), np.ascontiguousarray(expert_tcp), np.ascontiguousarray(policy_tcp), bool(planned))
