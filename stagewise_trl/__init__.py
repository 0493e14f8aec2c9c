"""stagewise_trl: stage-wise, weakly-supervised robot learning on TorchRL.

Reproduces "Learning to touch objects through stage-wise deep reinforcement learning"
(de La Bourdonnaye, Teulière, Triesch, Chateau, 2018).
"""

import os as _os

# Headless rendering: dm_control/mujoco read MUJOCO_GL at import time, so choose a default
# before anything imports them. EGL works without a display (Debian: libegl1, libgl1-mesa-dri).
if "MUJOCO_GL" not in _os.environ and not _os.environ.get("DISPLAY"):
    _os.environ["MUJOCO_GL"] = "egl"
    _os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

__version__ = "0.1.0"
