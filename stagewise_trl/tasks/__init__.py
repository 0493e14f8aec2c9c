"""The robot scene and its three tasks, as dm_control tasks wrapped into TorchRL envs."""

import stagewise_trl  # noqa: F401  (sets MUJOCO_GL before dm_control is imported)
from stagewise_trl.tasks.env import (
           TASK_OPTIONS,
           TASKS,
           DMControlBatchEnv,
           SimulationWarning,
           make_env,
           make_task,
)
from stagewise_trl.tasks.fixation import HandFixationTask, ObjectFixationTask
from stagewise_trl.tasks.touch import PROTOCOLS, TouchTask

__all__ = ["TASKS", "TASK_OPTIONS", "PROTOCOLS", "DMControlBatchEnv", "SimulationWarning", "make_env", "make_task",
           "ObjectFixationTask", "HandFixationTask", "TouchTask"]
