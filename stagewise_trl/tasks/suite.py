"""The task registry and factories, in the manner of ``dm_control.suite``.

``REGISTRY`` maps each task name to its class; each class declares its options (defaults and
checks) in its ``Options`` dataclass. ``load(name, ...)`` builds one dm_control environment (like
``dm_control.suite.load``), ``make_env(name, ...)`` a TorchRL env over ``num_envs`` of them, or,
for the touch task with ``vectorized=True``, the same env stepped as one MuJoCo batch.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from stagewise_trl.checks import check_bool, check_device, check_int
from stagewise_trl.tasks.common import SceneEnvironment, SceneTask, make_environment
from stagewise_trl.tasks.env import DMControlBatchEnv
from stagewise_trl.tasks.fixation import BallFixationTask, HandFixationTask, ObjectFixationTask
from stagewise_trl.tasks.touch import TouchTask
from stagewise_trl.tasks.vector_touch import VectorTouchEnv

REGISTRY: dict[str, type[SceneTask]] = {
    cls.name: cls for cls in (ObjectFixationTask, HandFixationTask, TouchTask, BallFixationTask)}
TASKS = tuple(REGISTRY)
# name → option → default, derived from each task's Options dataclass.
TASK_OPTIONS: dict[str, dict[str, Any]] = {name: cls.default_options() for name, cls in REGISTRY.items()}

MAX_SEED = 2**32 - 1  # numpy's RandomState accepts seeds in 0..2**32 - 1
VECTORIZED_TASKS = ("touch",)  # tasks with a vectorised batch path (make_env(..., vectorized=True))


def task_class(name: str) -> type[SceneTask]:
    if not (isinstance(name, str) and name in REGISTRY):
        raise ValueError(f"unknown task {name!r}; valid: {', '.join(TASKS)}")
    return REGISTRY[name]


def make_task(name: str, seed: int | None = None, **options) -> SceneTask:
    """Task ``name`` with ``options`` (defaults: ``TASK_OPTIONS[name]``), its random stream seeded by ``seed``."""
    return task_class(name)(random=np.random.RandomState(seed), **options)


def load(name: str, seed: int | None = None, environment_kwargs: dict[str, Any] | None = None,
         **options) -> SceneEnvironment:
    """One dm_control environment of task ``name`` (``environment_kwargs`` as in ``dm_control.suite.load``)."""
    return make_environment(make_task(name, seed=seed, **options), **(environment_kwargs or {}))


def make_env(name: str, num_envs: int = 1, seed: int | None = None, device: str | torch.device = "cpu",
             vectorized: bool = False, **options) -> DMControlBatchEnv | VectorTouchEnv:
    """A TorchRL env of task ``name`` ∈ ``TASKS``.

    ``num_envs`` robots are stepped per call (``batch_size=[num_envs]``, or ``[]`` for one).
    Options per task and their defaults: ``TASK_OPTIONS``. Robot ``i`` is seeded ``seed + i``.
    ``device``: ``"cpu"``, or a CUDA device where CUDA is available.
    ``vectorized=True`` (touch only, without ``render``) steps all robots in one MuJoCo batch
    (``VectorTouchEnv``): the same observations and episodes, bit for bit, at close to the raw
    physics rate. It is not the default (our decision, for now): the default env exposes each
    robot's dm_control environment (``dm_envs``: physics, task) to callers and tests that reach
    into it, and renders; the vectorised env has one ``mujoco.batch.Batch`` instead (``batch``).
    Every argument is validated before anything is built.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = make_env("touch", num_envs=2, seed=0, protocol="P2")
        >>> env.batch_size, env.action_spec.shape
        (torch.Size([2]), torch.Size([2, 7]))
        >>> check_env_specs(env)
        >>> make_env("object_fixation", image_size=32).reset()["pixels_left"].shape  # one robot: batch []
        torch.Size([32, 32, 3])
    """
    task_class(name).validate_options(options)
    num_envs = check_int("num_envs", num_envs, 1)
    if seed is not None:
        check_int("seed", seed, 0, MAX_SEED - (num_envs - 1))  # robot i gets seed + i
    device = check_device("device", device)
    if check_bool("vectorized", vectorized):
        if name not in VECTORIZED_TASKS:
            raise ValueError(f"vectorized=True is available for the task(s) {', '.join(VECTORIZED_TASKS)}, "
                             f"not {name!r}; use vectorized=False")
        if options.get("render", False):
            raise ValueError("render=True is not vectorised (touch learning needs no images); "
                             "use vectorized=False for images")
        env = VectorTouchEnv(num_envs=num_envs, seed=seed, device=device, **options)
        if seed is not None:
            env.set_seed(seed)
        return env

    def build(i: int) -> SceneEnvironment:
        return load(name, seed=None if seed is None else seed + i, **options)

    env = DMControlBatchEnv(build, num_envs=num_envs, device=device)
    if seed is not None:
        env.set_seed(seed)
    return env
