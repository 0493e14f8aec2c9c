"""Scripted arm motions for the touch-task tests: a palm moved in Cartesian space without a policy."""

from __future__ import annotations

import mujoco
import numpy as np


def jacobian_step(physics, target_velocity, bound):
    """Joint step (rad) moving the palm at ``target_velocity`` (m/step) without rotating it."""
    model, data = physics.model.ptr, physics.data.ptr
    idx = physics.index
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    mujoco.mj_jacSite(model, data, jacp, jacr, idx.palm_site)
    jac = np.vstack([jacp[:, idx.arm_dof], jacr[:, idx.arm_dof]])
    dq = np.linalg.lstsq(jac, np.concatenate([target_velocity, np.zeros(3)]), rcond=None)[0]
    return np.clip(dq, -bound, bound)
