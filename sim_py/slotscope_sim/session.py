"""One simulator episode stream, in the shape the Rust bridge reads.

Every observation is a flat dict of contiguous numpy arrays (batch dim stripped) so the
Rust side copies each buffer exactly once.
"""

import gymnasium as gym
import numpy as np

from . import envs as _envs
from .runtime import check_render_device


def _classify(name: str, is_link: bool) -> str:
    """The object class the debugger colours by: cube, target, goal, robot, table, ground."""
    if is_link:
        return "robot"
    return {
        "cube": "cube",
        "cubeA": "cube",
        "cubeB": "target",
        "goal_site": "goal",
        "table-workspace": "table",
        "ground": "ground",
    }.get(name, "other")


def _numpy_tree(d):
    """A state dict with every tensor copied to numpy (the simulator reuses its buffers)."""
    if isinstance(d, dict):
        return {k: _numpy_tree(v) for k, v in d.items()}
    return d.cpu().numpy().copy() if hasattr(d, "cpu") else np.array(d, copy=True)


# What an unrendered step's camera carries instead of pixels.
_NO_RGB = np.zeros((0, 0, 3), np.uint8)
_NO_SEGMENTATION = np.zeros((0, 0), np.uint16)


class Session:
    """A two-camera env on physx_cpu with CPU rendering and absolute joint-position control."""

    def __init__(
        self,
        env_id: str,
        resolution: int = 224,
        show_goal: bool = True,
        max_episode_steps: int = _envs.DEFAULT_MAX_EPISODE_STEPS,
    ):
        if resolution not in (128, 224):
            raise ValueError(f"resolution must be 128 or 224, got {resolution}")
        check_render_device()
        self.env_id = env_id
        self.resolution = resolution
        self.show_goal = show_goal
        self.env = gym.make(
            _envs.registered_id(env_id),
            obs_mode="rgb+segmentation",
            control_mode="pd_joint_pos",
            sim_backend="physx_cpu",
            render_backend="cpu",
            sensor_configs=dict(width=resolution, height=resolution),
            max_episode_steps=max_episode_steps,
            show_goal=show_goal,
        )
        self.base = self.env.unwrapped
        self.camera_names = list(_envs.CAMERAS)
        self.segmentation = {
            int(i): (obj.name, _classify(obj.name, type(obj).__name__ == "Link"))
            for i, obj in sorted(self.base.segmentation_id_map.items())
        }

    # -- rendering -------------------------------------------------------------------------
    def set_render(self, render: bool) -> None:
        """Whether the next observations (reset or step) render the cameras."""
        self.base.render_sensors = bool(render)

    @property
    def renders(self) -> int:
        """Camera captures so far (both cameras of one step count once)."""
        return self.base.renders

    # -- episode ---------------------------------------------------------------------------
    def reset(self, seed: int) -> dict:
        obs, info = self.env.reset(seed=int(seed))
        # The episode so far, for `trajectory.TrajectoryWriter`: env states (reset + every
        # step), actions, success flags.
        self.states = [_numpy_tree(self.base.get_state_dict())]
        self.actions, self.successes = [], []
        return self._pack(obs, info)

    def step(self, action) -> dict:
        a = np.asarray(action, dtype=np.float32).reshape(8)
        obs, _reward, _terminated, _truncated, info = self.env.step(a)
        self.states.append(_numpy_tree(self.base.get_state_dict()))
        self.actions.append(a)
        self.successes.append(bool(info["success"][0]))
        return self._pack(obs, info)

    def chunk_tcp(self, actions) -> np.ndarray:
        """The TCP position at each action's joint targets ([k, 3], world frame): the Panda's
        forward kinematics from the current state, fingers where they are; nothing is
        stepped, so the episode is unchanged."""
        robot = self.base.agent.robot
        if getattr(self, "_kinematics", None) is None:
            names = [l.name for l in robot.get_links()]
            self._kinematics = (robot.create_pinocchio_model(), names.index(self.base.agent.tcp.name))
        model, tcp = self._kinematics
        root = robot.pose.sp
        q = robot.get_qpos()[0].cpu().numpy().astype(np.float64)
        out = []
        for a in np.asarray(actions, dtype=np.float32).reshape(-1, 8):
            q[:7] = a[:7]
            model.compute_forward_kinematics(q)
            out.append((root * model.get_link_pose(tcp)).p)
        return np.ascontiguousarray(np.array(out, dtype=np.float32).reshape(-1, 3))

    def robot_meshes(self) -> list:
        """For the 3D scene: per robot link with a mesh, (link index in the observation's
        `links`, link name, mesh file, offset xyz, offset quaternion xyzw) from the agent's
        URDF — the small collision STLs where the link has one (~130 KB for the arm), else
        its visual mesh (the fingers)."""
        import os
        import xml.etree.ElementTree as ET

        from transforms3d.euler import euler2quat

        agent = self.base.agent
        root = ET.parse(agent.urdf_path).getroot()
        here = os.path.dirname(agent.urdf_path)
        names = [l.name for l in agent.robot.get_links()]
        out = []
        for link in root.iter("link"):
            name = link.get("name")
            if name not in names:
                continue
            for kind in ("collision", "visual"):
                found = [
                    (e, m) for e in link.findall(kind) if (m := e.find("geometry/mesh")) is not None
                ]
                if found:
                    elem, mesh = found[0]
                    origin = elem.find("origin")
                    xyz = [float(v) for v in (origin.get("xyz", "0 0 0") if origin is not None else "0 0 0").split()]
                    rpy = [float(v) for v in (origin.get("rpy", "0 0 0") if origin is not None else "0 0 0").split()]
                    w, x, y, z = euler2quat(*rpy, "sxyz")
                    path = os.path.join(here, mesh.get("filename"))
                    if os.path.isfile(path):
                        out.append((names.index(name), name, path, xyz, [x, y, z, w]))
                    break
        return out

    def state(self) -> np.ndarray:
        """The full simulator state (flat float32), for bit-exact comparisons."""
        return np.ascontiguousarray(self.base.get_state()[0].cpu().numpy(), dtype=np.float32)

    def close(self) -> None:
        self.env.close()

    # -- packing ---------------------------------------------------------------------------
    def _pack(self, obs: dict, info: dict) -> dict:
        cameras = {}
        for cam in self.camera_names:
            data = obs["sensor_data"].get(cam)
            param = obs["sensor_param"][cam]
            if data is None:  # not rendered: the camera model alone
                rgb, seg = _NO_RGB, _NO_SEGMENTATION
            else:
                rgb = np.ascontiguousarray(data["rgb"][0].cpu().numpy())
                # Ids are non-negative; reinterpreting int16 as uint16 costs nothing.
                seg = np.ascontiguousarray(data["segmentation"][0, :, :, 0].cpu().numpy()).view(np.uint16)
            cameras[cam] = {
                "size": (self.resolution, self.resolution),
                "rgb": rgb,
                "segmentation": seg,
                "intrinsics": param["intrinsic_cv"][0].cpu().numpy().astype(np.float64),
                "extrinsics": param["extrinsic_cv"][0].cpu().numpy().astype(np.float64),
            }
        qpos = obs["agent"]["qpos"][0].cpu().numpy().astype(np.float32)
        return {
            "cameras": cameras,
            "qpos": np.ascontiguousarray(qpos),
            "tcp_pose": self.base.agent.tcp.pose.raw_pose[0].cpu().numpy().astype(np.float32),
            "objects": np.ascontiguousarray(self.base.object_poses()),
            # The Panda's link poses (raw, [n, 7]), for the 3D scene's skeleton.
            "links": np.ascontiguousarray(
                np.stack([l.pose.raw_pose[0].cpu().numpy() for l in self.base.agent.robot.get_links()]).astype(np.float32)
            ),
            "goal": self.base.goal_position().astype(np.float32),
            "is_grasped": self.base.is_grasped(info),
            "success": bool(info["success"][0]),
            "elapsed_steps": int(info["elapsed_steps"][0]) if np.ndim(info["elapsed_steps"]) else int(info["elapsed_steps"]),
        }
