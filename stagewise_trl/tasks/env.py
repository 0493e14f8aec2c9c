"""TorchRL environments over the dm_control tasks: ``make_env(name, **options)``.

``DMControlBatchEnv`` is a lean TorchRL wrapper over one or several suite-style
``control.Environment`` instances of the same task. TorchRL's ``DMControlWrapper`` costs ≈0.8 ms
of TensorDict bookkeeping per call, which alone caps a robot at ~1000 steps/s; stepping
``num_envs`` robots per call spreads that cost (steps are counted as robot-steps). It also
reads the task's declared spec directly (float32 floats, bool flags, uint8 images, nested
``privileged``), validates actions, and turns a MuJoCo instability into a truncated episode
with a logged warning instead of a crash.
"""

from __future__ import annotations

import logging
import warnings
from typing import Any, Callable

import numpy as np
import torch
from dm_control.rl import control
from dm_env import specs as dm_specs
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from stagewise_trl.tasks.common import MAX_IMAGE_SIZE, SceneTask, make_environment
from stagewise_trl.tasks.fixation import CAMERA_ACTION_BOUND, GAZES, HandFixationTask, ObjectFixationTask
from stagewise_trl.tasks.touch import DEFAULT_BALL_XY, DEFAULT_CAMERA_POSE, PROTOCOLS, TouchTask

logger = logging.getLogger(__name__)


class SimulationWarning(RuntimeWarning):
    """A MuJoCo instability ended an episode early (reported as truncated)."""


def _to_torch_spec(spec: Any, batch: torch.Size) -> Any:
    if isinstance(spec, dict):
        return Composite({k: _to_torch_spec(v, batch) for k, v in spec.items()}, shape=batch)
    shape = batch + torch.Size(spec.shape)
    if spec.dtype == np.bool_:
        return Categorical(2, shape=shape, dtype=torch.bool)
    dtype = {np.dtype(np.uint8): torch.uint8, np.dtype(np.float32): torch.float32}[np.dtype(spec.dtype)]
    if isinstance(spec, dm_specs.BoundedArray):
        low = torch.as_tensor(np.broadcast_to(spec.minimum, spec.shape).copy(), dtype=dtype).expand(shape)
        high = torch.as_tensor(np.broadcast_to(spec.maximum, spec.shape).copy(), dtype=dtype).expand(shape)
        return Bounded(low=low.clone(), high=high.clone(), shape=shape, dtype=dtype)
    return Unbounded(shape=shape, dtype=dtype)


def _stack(observations: list[dict], spec: dict) -> dict:
    """Per-robot observation dicts → one dict of stacked arrays (keys present in every robot)."""
    out = {}
    for key, sub in spec.items():
        if key not in observations[0]:
            continue  # derived over the batch afterwards (SceneTask.derive_batch)
        if isinstance(sub, dict):
            out[key] = _stack([o[key] for o in observations], sub)
        else:
            out[key] = np.stack([o[key] for o in observations])
    return out


def _map(values: dict, fn) -> dict:
    return {k: _map(v, fn) if isinstance(v, dict) else fn(v) for k, v in values.items()}


class DMControlBatchEnv(EnvBase):
    """``num_envs`` copies of one dm_control task stepped in one TorchRL call.

    ``batch_size`` is ``[num_envs]``, or ``[]`` for a single environment. Partial resets
    (``"_reset"``) are supported, so collectors may reset robots independently.
    """

    def __init__(self, make_dm_env: Callable[[int], control.Environment], num_envs: int = 1,
                 device: str | torch.device = "cpu"):
        if num_envs < 1:
            raise ValueError(f"num_envs must be ≥ 1, got {num_envs}")
        batch = torch.Size([num_envs]) if num_envs > 1 else torch.Size([])
        super().__init__(device=device, batch_size=batch)
        self.num_envs = num_envs
        self._envs = [make_dm_env(i) for i in range(num_envs)]
        first = self._envs[0]
        self._obs_spec_np = first.observation_spec()
        action_np = first.action_spec()
        self._action_low = np.asarray(action_np.minimum, dtype=np.float32)
        self._action_high = np.asarray(action_np.maximum, dtype=np.float32)
        self._action_shape = tuple(action_np.shape)
        self.observation_spec = _to_torch_spec(self._obs_spec_np, batch)
        self.action_spec = _to_torch_spec(action_np, batch)
        self.reward_spec = Unbounded(shape=batch + torch.Size([1]), dtype=torch.float32)
        flag = Categorical(2, shape=batch + torch.Size([1]), dtype=torch.bool)
        self.done_spec = Composite(done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=batch)
        self._last_obs: list[dict | None] = [None] * num_envs

    @property
    def tasks(self) -> list[SceneTask]:
        return [env.task for env in self._envs]

    @property
    def dm_envs(self) -> list[control.Environment]:
        return self._envs

    # -- TorchRL hooks --------------------------------------------------------------------------
    def _batched(self, values: dict) -> TensorDict:
        if not self.batch_size:  # a single robot: drop the stacking dim (cheaper than td[0])
            values = _map(values, lambda v: v[0])
        return TensorDict(values, batch_size=self.batch_size)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict["_reset"].reshape(-1).cpu().numpy()
        for i, env in enumerate(self._envs):
            if mask is None or mask[i] or self._last_obs[i] is None:
                self._last_obs[i] = dict(env.reset().observation)
        values = self._observation_batch()
        false = torch.zeros(self.num_envs, 1, dtype=torch.bool)
        values.update(done=false, terminated=false.clone(), truncated=false.clone())
        return self._batched(values)

    def _observation_batch(self) -> dict:
        values = _stack(self._last_obs, self._obs_spec_np)
        type(self._envs[0].task).derive_batch(self.tasks, values)
        return _map(values, torch.from_numpy)

    def _validate_action(self, action: torch.Tensor) -> np.ndarray:
        expected = tuple(self.batch_size) + self._action_shape
        if tuple(action.shape) != expected:
            raise ValueError(f"action has shape {tuple(action.shape)}; this env expects {expected} "
                             f"(batch {tuple(self.batch_size)}, action {self._action_shape})")
        array = action.detach().cpu().numpy().astype(np.float32, copy=False).reshape(self.num_envs, -1)
        if not np.all(np.isfinite(array)):
            raise ValueError(f"action contains NaN or inf: {array}; valid actions are finite, within "
                             f"[{self._action_low.min()}, {self._action_high.max()}] (out-of-bounds are clipped)")
        return np.clip(array, self._action_low, self._action_high)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = self._validate_action(tensordict.get(self.action_key))
        rewards = np.zeros((self.num_envs, 1), dtype=np.float32)
        terminated = np.zeros((self.num_envs, 1), dtype=bool)
        truncated = np.zeros((self.num_envs, 1), dtype=bool)
        for i, env in enumerate(self._envs):
            try:
                ts = env.step(actions[i])
            except control.PhysicsError as err:
                message = f"env {i}: MuJoCo instability ({err}); episode ended as truncated"
                warnings.warn(message, SimulationWarning, stacklevel=2)
                logger.warning(message)
                env._reset_next_step = True  # the next dm_control step would reuse broken state
                truncated[i] = True
                continue
            self._last_obs[i] = dict(ts.observation)
            rewards[i] = ts.reward or 0.0
            if ts.last():
                if ts.discount == 0.0 or getattr(env.task, "touched", False):
                    terminated[i] = True
                else:
                    truncated[i] = True
        values = self._observation_batch()
        values.update(reward=torch.from_numpy(rewards), terminated=torch.from_numpy(terminated),
                      truncated=torch.from_numpy(truncated),
                      done=torch.from_numpy(terminated | truncated))
        return self._batched(values)

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            return
        for i, env in enumerate(self._envs):
            env.task._random = np.random.RandomState(seed + i)
            self._last_obs[i] = None

    def close(self, *, raise_if_closed: bool = True) -> None:
        for env in self._envs:
            renderer = getattr(env.task, "_renderer", None)
            if renderer is not None:
                renderer.close()
                env.task._renderer = None
        super().close(raise_if_closed=raise_if_closed)


# -- the factory --------------------------------------------------------------------------------
TASK_OPTIONS: dict[str, dict[str, Any]] = {
    # name → option → default (every option is documented in the README's task table)
    "object_fixation": dict(image_size=64, episode_length=30, action_bound=CAMERA_ACTION_BOUND,
                            initial_gaze="near_target", with_object=True),
    "hand_fixation": dict(image_size=64, episode_length=30, action_bound=CAMERA_ACTION_BOUND,
                          initial_gaze="near_target"),
    "touch": dict(protocol="P1", ball_xy=DEFAULT_BALL_XY, camera_pose=DEFAULT_CAMERA_POSE, episode_length=100,
                  action_bound_deg=5.0, p1_perturbation_deg=0.0, render=False, image_size=64),
}
TASKS = tuple(TASK_OPTIONS)


def _validate_options(name: str, options: dict[str, Any]) -> dict[str, Any]:
    if name not in TASK_OPTIONS:
        raise ValueError(f"unknown task {name!r}; valid: {', '.join(TASKS)}")
    valid = TASK_OPTIONS[name]
    unknown = sorted(set(options) - set(valid))
    if unknown:
        raise ValueError(f"unknown option(s) {unknown} for task {name!r}; valid: {sorted(valid)}")
    merged = {**valid, **options}
    size = merged.get("image_size")
    if size is not None and not (isinstance(size, int) and 0 < size <= MAX_IMAGE_SIZE):
        raise ValueError(f"image_size must be an int in 1..{MAX_IMAGE_SIZE}, got {size!r}")
    if merged["episode_length"] < 1:
        raise ValueError(f"episode_length must be ≥ 1, got {merged['episode_length']}")
    if name == "touch":
        if merged["protocol"] not in PROTOCOLS:
            raise ValueError(f"unknown protocol {merged['protocol']!r}; valid: {', '.join(PROTOCOLS)}")
        if len(merged["ball_xy"]) != 2 or len(merged["camera_pose"]) != 3:
            raise ValueError("ball_xy needs 2 values (m) and camera_pose 3 (rad: tilt, pan_left, pan_right)")
        if merged["action_bound_deg"] <= 0:
            raise ValueError(f"action_bound_deg must be > 0, got {merged['action_bound_deg']}")
    else:
        if merged["action_bound"] <= 0:
            raise ValueError(f"action_bound must be > 0, got {merged['action_bound']}")
        if merged["initial_gaze"] not in GAZES:
            raise ValueError(f"unknown initial_gaze {merged['initial_gaze']!r}; valid: {', '.join(GAZES)}")
    return merged


def make_task(name: str, seed: int | None = None, **options) -> SceneTask:
    options = _validate_options(name, options)
    random = np.random.RandomState(seed)
    if name == "object_fixation":
        return ObjectFixationTask(random=random, **options)
    if name == "hand_fixation":
        return HandFixationTask(random=random, **options)
    return TouchTask(random=random, **options)


def make_env(name: str, num_envs: int = 1, seed: int | None = None, device: str = "cpu",
             **options) -> DMControlBatchEnv:
    """A TorchRL env of task ``name`` ∈ {"object_fixation", "hand_fixation", "touch"}.

    ``num_envs`` robots are stepped per call (``batch_size=[num_envs]``, or ``[]`` for one).
    Options per task and their defaults: ``TASK_OPTIONS``. Robot ``i`` is seeded ``seed + i``.
    """
    _validate_options(name, options)  # fail before building anything

    def build(i: int) -> control.Environment:
        return make_environment(make_task(name, seed=None if seed is None else seed + i, **options))

    env = DMControlBatchEnv(build, num_envs=num_envs, device=device)
    if seed is not None:
        env.set_seed(seed)
    return env
