"""The robot scene and its tasks, as dm_control tasks wrapped into TorchRL envs."""

import stagewise_trl  # noqa: F401  (sets MUJOCO_GL before dm_control is imported)
from stagewise_trl.tasks.common import SceneEnvironment, SceneTask, TaskOptions, make_environment
from stagewise_trl.tasks.env import DMControlBatchEnv, SimulationWarning
from stagewise_trl.tasks.fixation import (
    BallFixationOptions,
    BallFixationTask,
    FixationOptions,
    HandFixationTask,
    ObjectFixationOptions,
    ObjectFixationTask,
)
from stagewise_trl.tasks.suite import REGISTRY, TASK_OPTIONS, TASKS, load, make_env, make_task
from stagewise_trl.tasks.touch import PROTOCOLS, TouchOptions, TouchTask

__all__ = ["TASKS", "TASK_OPTIONS", "REGISTRY", "PROTOCOLS", "DMControlBatchEnv", "SimulationWarning", "make_env",
           "make_task", "load", "make_environment", "SceneEnvironment", "SceneTask", "TaskOptions",
           "ObjectFixationTask", "HandFixationTask", "BallFixationTask", "TouchTask",
           "FixationOptions", "ObjectFixationOptions", "BallFixationOptions", "TouchOptions"]
