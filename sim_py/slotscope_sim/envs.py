"""Two-camera variants of PickCube-v1 and StackCube-v1.

Cameras (both 224² by default, 128² selectable):
- ``base_camera``: ManiSkill's own, eye (0.3, 0, 0.6) → target (-0.1, 0, 0.1), vertical fov π/2.
- ``side_camera``: a diagonal view from the front-left, eye (0.3, 0.35, 0.35) → target
  (0, 0, 0.1), vertical fov π/2. The whole cube spawn area (x, y ∈ ±0.1 m) up to 0.34 m
  high — every goal PickCube can draw — projects to u ∈ [74, 151], v ∈ [54, 151] at 224²,
  with the gripper and forearm in view above it.

PickCube's green goal sphere is shown to the sensors (stock ManiSkill hides it) unless
``show_goal=False``. StackCube has no goal marker: its goal is cubeB + 0.04 m in z, and
cubeB itself is visible. StackCube uses ``robot_uids="panda"`` (no wrist camera).
"""

import numpy as np
from mani_skill.envs.tasks.tabletop.pick_cube import PickCubeEnv
from mani_skill.envs.tasks.tabletop.stack_cube import StackCubeEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.registration import register_env

CAMERAS = ("base_camera", "side_camera")
SIDE_CAMERA = {"eye": [0.3, 0.35, 0.35], "target": [0.0, 0.0, 0.1], "fov": np.pi / 2}

# User-facing id → registered two-camera id.
ENV_IDS = {
    "PickCube-v1": "SlotscopePickCube-v1",
    "StackCube-v1": "SlotscopeStackCube-v1",
}

# Generous: motion-planner demos take 50–107 steps, longer than ManiSkill's 50.
DEFAULT_MAX_EPISODE_STEPS = 200


def registered_id(env_id: str) -> str:
    try:
        return ENV_IDS[env_id]
    except KeyError:
        raise ValueError(
            f"unknown env id {env_id!r}; valid ids: {', '.join(ENV_IDS)}"
        ) from None


class _OnDemandSensors:
    """Renders the cameras only when asked: `render_sensors = False` makes an observation
    without pixels (the camera models stay: `get_sensor_params` renders nothing), so a
    state-token policy, or a step no coming window needs, costs physics alone. `renders`
    counts the captures (the tests assert zero for a state-token evaluation)."""

    render_sensors = True
    renders = 0

    def _get_obs_sensor_data(self, *args, **kwargs):
        if not self.render_sensors:
            return {}
        self.renders += 1
        return super()._get_obs_sensor_data(*args, **kwargs)


def _two_cameras(base: CameraConfig) -> list:
    side = CameraConfig(
        "side_camera",
        sapien_utils.look_at(SIDE_CAMERA["eye"], SIDE_CAMERA["target"]),
        base.width,
        base.height,
        SIDE_CAMERA["fov"],
        0.01,
        100,
    )
    return [base, side]


@register_env(ENV_IDS["PickCube-v1"], max_episode_steps=DEFAULT_MAX_EPISODE_STEPS, override=True)
class TwoCameraPickCube(_OnDemandSensors, PickCubeEnv):
    def __init__(self, *args, show_goal: bool = True, **kwargs):
        self.show_goal = show_goal
        super().__init__(*args, **kwargs)

    @property
    def _default_sensor_configs(self):
        return _two_cameras(super()._default_sensor_configs[0])

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        if self.show_goal:
            self._hidden_objects.remove(self.goal_site)

    def goal_position(self) -> np.ndarray:
        return self.goal_site.pose.p[0].cpu().numpy()

    def is_grasped(self, info: dict) -> bool:
        return bool(info["is_grasped"][0])

    def object_poses(self) -> np.ndarray:
        """[1, 7]: the cube's raw pose (position, quaternion w x y z)."""
        return self.cube.pose.raw_pose[0].cpu().numpy().astype(np.float32)[None]


@register_env(ENV_IDS["StackCube-v1"], max_episode_steps=DEFAULT_MAX_EPISODE_STEPS, override=True)
class TwoCameraStackCube(_OnDemandSensors, StackCubeEnv):
    def __init__(self, *args, show_goal: bool = True, robot_uids="panda", **kwargs):
        # There is no marker to show; the flag is accepted so both tasks take the same kwargs.
        self.show_goal = show_goal
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    @property
    def _default_sensor_configs(self):
        return _two_cameras(super()._default_sensor_configs[0])

    def goal_position(self) -> np.ndarray:
        p = self.cubeB.pose.p[0].cpu().numpy().copy()
        p[2] += 0.04
        return p

    def is_grasped(self, info: dict) -> bool:
        return bool(info["is_cubeA_grasped"][0])

    def object_poses(self) -> np.ndarray:
        """[2, 7]: cubeA (the one to pick), then cubeB, as raw poses."""
        return np.stack([c.pose.raw_pose[0].cpu().numpy() for c in (self.cubeA, self.cubeB)]).astype(np.float32)
