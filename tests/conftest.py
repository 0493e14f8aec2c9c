"""Test-session defaults.

``torchrl.envs`` imports mujoco, and mujoco picks its GL backend at import time, so the
``MUJOCO_GL=egl`` default that ``stagewise_trl`` sets on import must come before any test
module imports torchrl: import the package here, before collection.
"""

import stagewise_trl  # noqa: F401
