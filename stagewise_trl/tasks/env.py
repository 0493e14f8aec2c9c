"""``DMControlBatchEnv``: a lean TorchRL env over a batch of dm_control environments of one task.

TorchRL's ``DMControlWrapper`` costs ≈0.8 ms of TensorDict bookkeeping per call, which alone caps
a robot at ~1000 steps/s; stepping ``num_envs`` robots per call spreads that cost (steps are
counted as robot-steps). The wrapper knows no task: it reads each environment's declared
observation and action specs (float32/float64 floats, ints, bool flags, uint8 images), validates
actions, ends an episode as terminated when dm_control's discount is 0 and as truncated when
the episode ends with another discount (the time limit), and turns a MuJoCo instability into a
truncated episode with a logged warning instead of a crash.

Observation names are flat in dm_control; a ``/`` in a name nests it in the TensorDict
(``"privileged/palm_pos"`` → ``td["privileged", "palm_pos"]``). Tasks may add values computed
over the whole batch at once: ``task.derived_observations()`` (their specs) and the classmethod
``type(task).derive_batch(tasks, stacked_observation)`` (see ``SceneTask``); both are optional.

``BatchEnvBase`` holds what does not depend on how robots are stepped (specs, action checks, the
output TensorDict); task-specific vectorised envs build on it too.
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

from stagewise_trl.checks import check_int

logger = logging.getLogger(__name__)

_TORCH_DTYPES = {np.dtype(np.uint8): torch.uint8, np.dtype(np.float32): torch.float32,
                 np.dtype(np.float64): torch.float64, np.dtype(np.int32): torch.int32,
                 np.dtype(np.int64): torch.int64}


class SimulationWarning(RuntimeWarning):
    """A MuJoCo instability ended an episode early (reported as truncated)."""


def _to_torch_spec(spec: dm_specs.Array, batch: torch.Size) -> Any:
    shape = batch + torch.Size(spec.shape)
    if spec.dtype == np.bool_:
        return Categorical(2, shape=shape, dtype=torch.bool)
    dtype = _TORCH_DTYPES[np.dtype(spec.dtype)]
    if isinstance(spec, dm_specs.BoundedArray):
        low = torch.as_tensor(np.broadcast_to(spec.minimum, spec.shape).copy(), dtype=dtype).expand(shape)
        high = torch.as_tensor(np.broadcast_to(spec.maximum, spec.shape).copy(), dtype=dtype).expand(shape)
        return Bounded(low=low.clone(), high=high.clone(), shape=shape, dtype=dtype)
    return Unbounded(shape=shape, dtype=dtype)


def _nest(flat: dict[str, Any], paths: dict[str, tuple[str, ...]]) -> dict:
    """Flat names → nested dicts along each name's path ("a/b" → {"a": {"b": ...}})."""
    out: dict = {}
    for key, value in flat.items():
        path = paths[key]
        node = out
        for part in path[:-1]:
            node = node.setdefault(part, {})
        node[path[-1]] = value
    return out


def _composite(nested: dict, batch: torch.Size) -> Composite:
    return Composite({k: _composite(v, batch) if isinstance(v, dict) else v for k, v in nested.items()}, shape=batch)


class BatchEnvBase(EnvBase):
    """What the batched envs share: TorchRL specs built from dm_env specs, action checks, outputs.

    A subclass calls ``_init_specs`` with its flat observation specs (dm_env specs by flat name; a
    ``/`` nests) and its action spec, and builds its outputs with ``_output``.
    """

    _trusted_output = False  # True: build outputs without TensorDict's per-entry checks (see _output)

    def __init__(self, num_envs: int = 1, device: str | torch.device = "cpu"):
        num_envs = check_int("num_envs", num_envs, 1)
        batch = torch.Size([num_envs]) if num_envs > 1 else torch.Size([])
        super().__init__(device=device, batch_size=batch)
        self.num_envs = num_envs

    def _init_specs(self, flat_spec: dict[str, dm_specs.Array], action_np: dm_specs.BoundedArray) -> None:
        batch = self.batch_size
        self._paths = {key: tuple(key.split("/")) for key in flat_spec}
        self._plan = {key: (path[:-1], path[-1]) for key, path in self._paths.items()}
        self._action_low = np.asarray(action_np.minimum, dtype=np.float32)
        self._action_high = np.asarray(action_np.maximum, dtype=np.float32)
        self._action_shape = tuple(action_np.shape)
        self.observation_spec = _composite(_nest({k: _to_torch_spec(v, batch) for k, v in flat_spec.items()},
                                                 self._paths), batch)
        self.action_spec = _to_torch_spec(action_np, batch)
        self.reward_spec = Unbounded(shape=batch + torch.Size([1]), dtype=torch.float32)
        flag = Categorical(2, shape=batch + torch.Size([1]), dtype=torch.bool)
        self.done_spec = Composite(done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=batch)

    def _flags(self, array: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(array if self.batch_size else array[0])

    def _output(self, values: dict[str, np.ndarray], rewards: np.ndarray | None = None,
                terminated: np.ndarray | None = None, truncated: np.ndarray | None = None) -> TensorDictBase:
        """A TensorDict of the robots' stacked observations (flat names → nested keys) and flags.

        ``values`` must be fresh arrays (they are shared with the returned tensors). Without
        ``rewards`` (at reset) the done flags are all False and no reward is written.
        """
        from_numpy = torch.from_numpy
        out: dict = {}
        for key, (parent, leaf) in self._plan.items():  # flat names → nested dicts (see _nest)
            value = values[key]
            node = out
            for part in parent:
                node = node.setdefault(part, {})
            node[leaf] = from_numpy(value if self.batch_size else value[0])  # one robot: no stacking dim
        if rewards is None:
            false = np.zeros((self.num_envs, 1), dtype=bool)
            out.update(done=self._flags(false), terminated=self._flags(false.copy()),
                       truncated=self._flags(false.copy()))
        else:
            out.update(reward=self._flags(rewards), terminated=self._flags(terminated),
                       truncated=self._flags(truncated), done=self._flags(terminated | truncated))
        # On the env's device: step_and_maybe_reset otherwise moves every input (.to(device)) per call.
        if self._trusted_output and self.device.type == "cpu":  # fixed shapes and dtypes, already on the device
            return TensorDict._new_unsafe(out, batch_size=self.batch_size, device=self.device)
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _reset_mask(self, tensordict: TensorDictBase | None) -> np.ndarray | None:
        """The robots a (partial) reset asks for, from ``"_reset"``; None: all of them."""
        if tensordict is not None and "_reset" in tensordict.keys():
            return tensordict["_reset"].reshape(-1).cpu().numpy()
        return None

    def _validate_action(self, tensordict: TensorDictBase) -> np.ndarray:
        action = tensordict.get(self.action_key, None)
        if action is None:
            present = sorted("/".join(k) if isinstance(k, tuple) else k
                             for k in tensordict.keys(include_nested=True, leaves_only=True))
            raise KeyError(f"env.step needs the key {self.action_key!r} in its TensorDict; it has: {', '.join(present)}")
        expected = tuple(self.batch_size) + self._action_shape
        if tuple(action.shape) != expected:
            raise ValueError(f"action has shape {tuple(action.shape)}; this env expects {expected} "
                             f"(batch {tuple(self.batch_size)}, action {self._action_shape})")
        array = action.detach().cpu().numpy().astype(np.float32, copy=False).reshape(self.num_envs, -1)
        if not np.all(np.isfinite(array)):
            raise ValueError(f"action contains NaN or inf: {array}; valid actions are finite, within "
                             f"[{self._action_low.min()}, {self._action_high.max()}] (out-of-bounds are clipped)")
        return np.clip(array, self._action_low, self._action_high)

    @staticmethod
    def _warn_instability(i: int, err: Exception) -> None:
        message = f"env {i}: MuJoCo instability ({err}); episode ended as truncated"
        warnings.warn(message, SimulationWarning, stacklevel=3)
        logger.warning(message)


class DMControlBatchEnv(BatchEnvBase):
    """``num_envs`` dm_control environments of one task stepped in one TorchRL call.

    ``make_dm_env(i)`` builds robot ``i``'s ``dm_env.Environment`` (a ``control.Environment``, e.g.
    from ``stagewise_trl.tasks.load`` or ``dm_control.suite.load``). ``batch_size`` is
    ``[num_envs]``, or ``[]`` for a single environment. Partial resets (``"_reset"``) are supported,
    so collectors may reset robots independently. ``set_seed(s)`` reseeds robot ``i``'s
    ``task.random`` with ``s + i``.
    """

    def __init__(self, make_dm_env: Callable[[int], control.Environment], num_envs: int = 1,
                 device: str | torch.device = "cpu"):
        super().__init__(num_envs=num_envs, device=device)
        num_envs = self.num_envs
        self._envs = [make_dm_env(i) for i in range(num_envs)]
        self._tasks = [env.task for env in self._envs]
        first = self._envs[0]
        robot_spec = first.observation_spec()
        derived = getattr(first.task, "derived_observations", None)
        derived_spec = derived() if derived is not None else {}
        self._robot_keys = tuple(robot_spec)
        self._derive = getattr(type(first.task), "derive_batch", None) if derived_spec else None
        self._init_specs({**robot_spec, **derived_spec}, first.action_spec())
        self._last_obs: list[dict | None] = [None] * num_envs
        # A robot whose physics failed is reset before it is stepped again (as dm_control does after
        # an episode's last step), even if the caller steps it without resetting first.
        self._needs_reset = [False] * num_envs

    @property
    def tasks(self) -> list:
        return list(self._tasks)

    @property
    def dm_envs(self) -> list[control.Environment]:
        return self._envs

    # -- TorchRL hooks --------------------------------------------------------------------------
    def _observation_batch(self) -> dict[str, np.ndarray]:
        """The robots' last observations stacked, with the derived values added (flat names)."""
        observations = self._last_obs
        values = {k: np.stack([o[k] for o in observations]) for k in self._robot_keys}
        if self._derive is not None:
            self._derive(self._tasks, values)
        return values

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = self._reset_mask(tensordict)
        for i, env in enumerate(self._envs):
            if mask is None or mask[i] or self._last_obs[i] is None:
                self._last_obs[i] = env.reset().observation
                self._needs_reset[i] = False
        return self._output(self._observation_batch())

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = self._validate_action(tensordict)
        rewards = np.zeros((self.num_envs, 1), dtype=np.float32)
        terminated = np.zeros((self.num_envs, 1), dtype=bool)
        truncated = np.zeros((self.num_envs, 1), dtype=bool)
        for i, env in enumerate(self._envs):
            if self._needs_reset[i]:
                self._needs_reset[i] = False
                self._last_obs[i] = env.reset().observation
                continue
            try:
                ts = env.step(actions[i])
            except control.PhysicsError as err:
                self._warn_instability(i, err)
                self._needs_reset[i] = True
                truncated[i] = True
                continue
            self._last_obs[i] = ts.observation
            if ts.reward:
                rewards[i] = ts.reward
            if ts.last():
                # dm_control's convention: discount 0 ends the episode (terminal), otherwise the time ran out.
                if ts.discount == 0.0:
                    terminated[i] = True
                else:
                    truncated[i] = True
        return self._output(self._observation_batch(), rewards, terminated, truncated)

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            return
        for i, env in enumerate(self._envs):
            env.task.random.seed(seed + i)  # in place: the same stream as a new RandomState(seed + i)
            self._last_obs[i] = None

    def close(self, *, raise_if_closed: bool = True) -> None:
        for env in self._envs:
            env.close()
        super().close(raise_if_closed=raise_if_closed)
