"""slotscope_sim: the simulator side of slotscope.

Importing this package sets up CPU rendering (Mesa lavapipe) before SAPIEN loads, and
registers the two-camera env variants. The Rust binary drives :class:`Session`.
"""

from . import runtime as _runtime

_runtime.configure()

from .envs import ENV_IDS, CAMERAS, SIDE_CAMERA, registered_id  # noqa: E402
from .session import Session  # noqa: E402
from .expert import counterfactual, plan_expert  # noqa: E402

__all__ = ["ENV_IDS", "CAMERAS", "SIDE_CAMERA", "registered_id", "Session", "plan_expert", "counterfactual"]
