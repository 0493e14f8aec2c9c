"""A gymnasium view of one robot of a TorchRL env: ``GymAdapter("touch", obs_keys=(...), flatten=True)``.

For libraries that take a ``gymnasium.Env`` (Stable-Baselines3 and others), e.g. to compare them
with this library on the very env it trains on. The adapter steps the TorchRL env (``make_env``
or any single-robot ``EnvBase``, a ``TransformedEnv`` with the method's reward transforms
included), so what the other library sees is exactly what the TorchRL trainer sees:

* ``observation_space`` is built from the TorchRL observation spec with its bounds: a ``Box`` per
  float key (float32), a uint8 ``Box`` per image, a ``MultiBinary`` per bool flag; a ``Dict`` of
  those, the space of the single key when ``obs_keys`` is one key, or with ``flatten=True`` one
  float ``Box`` concatenating float vectors in the given order (the touch baseline:
  ``("q_camera", "q_robot")``).
* ``action_space`` is the env's bounded action ``Box`` (wrap it in
  ``gymnasium.wrappers.RescaleAction(env, -1, 1)`` for libraries that want [-1, 1]).
* ``reset(seed=s)`` seeds the env (robot RNG), so the same seed gives the same episode.
* ``step`` returns ``(obs, reward, terminated, truncated, info)``; the reward is the env's (its
  ``reward`` key, i.e. that of a reward transform if there is one) or ``reward_fn(transition)``.
* privileged simulator truths are never observations: they are in ``info`` (``info_keys``).

Only ``gymnasium`` is needed (a dependency of the ``test`` and ``bench`` extras), not SB3.
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite, TensorSpec
from torchrl.envs import EnvBase

try:
    import gymnasium as gym
except ImportError as err:  # an optional dependency: say which extra brings it
    raise ImportError("stagewise_trl.gym_env needs gymnasium: pip install gymnasium "
                      "(it comes with the test and bench extras)") from err

__all__ = ["GymAdapter", "spec_to_space"]

PRIVILEGED = "privileged"


def _is_privileged(key: Any) -> bool:
    # nested ("privileged", k) in the TensorDict; a flat "privileged/k" name is the same truth
    first = key[0] if isinstance(key, tuple) else key
    return first == PRIVILEGED or (isinstance(first, str) and first.startswith(PRIVILEGED + "/"))


def spec_to_space(spec: TensorSpec, key: str = "?") -> gym.Space:
    """The gymnasium space of one unbatched TorchRL leaf spec (float, uint8 image or bool flag)."""
    shape = tuple(spec.shape)
    if spec.dtype == torch.bool:
        return gym.spaces.MultiBinary(shape)
    if spec.dtype == torch.uint8:
        if isinstance(spec, Bounded):
            low, high = spec.space.low.numpy(), spec.space.high.numpy()
        else:
            low, high = 0, 255
        return gym.spaces.Box(low=low, high=high, shape=shape, dtype=np.uint8)
    if spec.dtype.is_floating_point:
        if isinstance(spec, Bounded):
            low = spec.space.low.to(torch.float32).numpy()
            high = spec.space.high.to(torch.float32).numpy()
        else:
            low, high = -np.inf, np.inf
        return gym.spaces.Box(low=low, high=high, shape=shape, dtype=np.float32)
    raise TypeError(f"observation {key!r}: no gymnasium space for a {type(spec).__name__} of dtype {spec.dtype}; "
                    f"supported: float (Box), uint8 (Box), bool (MultiBinary)")


def _to_numpy(value: Any) -> Any:
    if isinstance(value, TensorDictBase):
        return {k: _to_numpy(v) for k, v in value.items()}
    # a copy: the values outlive this step in the caller's replay buffer
    return value.detach().cpu().numpy().copy()


class GymAdapter(gym.Env):
    """One robot of a TorchRL env as a ``gymnasium.Env``.

    Args:
        env: a task name of :func:`~stagewise_trl.tasks.make_env` (built with ``seed`` and
            ``**options``) or a single-robot TorchRL env (batch size ``[]``); the adapter owns it
            and closes it on :meth:`close`.
        obs_keys: observation keys to expose. ``None``: every observation key but ``privileged``.
            One key (a string): that key's space itself instead of a ``Dict``.
        flatten: one float32 ``Box`` concatenating ``obs_keys`` (float keys, 1-D) in their order.
        reward_fn: ``reward_fn(transition) -> float``, with ``transition`` the TensorDict of the step
            (observation and action at its root, the outcome under ``"next"``, privileged values
            included); ``None``: the env's ``reward``.
        info_keys: observation keys (nested ones as tuples) copied into ``info`` as numpy.
        seed: only with a task name: the env's seed (as ``make_env``'s).
        options: only with a task name: ``make_env`` options (``protocol="P2"``...).

    Bounded float observations are clipped to their bounds: MuJoCo's soft joint limits let a joint
    pass its range by up to ~1e-4 rad when the arm pushes against it, which would put the
    observation outside ``observation_space``.
    """

    metadata = {"render_modes": []}

    def __init__(self, env: EnvBase | str, obs_keys: str | Sequence[str] | None = None, *, flatten: bool = False,
                 reward_fn: Callable[[TensorDictBase], Any] | None = None,
                 info_keys: Sequence[Any] = (PRIVILEGED,), seed: int | None = None, **options: Any):
        if isinstance(env, str):
            from stagewise_trl.tasks import make_env

            env = make_env(env, seed=seed, **options)
        elif seed is not None or options:
            raise ValueError(f"seed and make_env options ({sorted(options)}) apply only when env is a task name; "
                             f"got a {type(env).__name__}: configure it when building it")
        if tuple(env.batch_size) != ():
            raise ValueError(f"GymAdapter wraps one robot, but the env has batch size {tuple(env.batch_size)}: "
                             f"build it with num_envs=1, and use a vector env (e.g. SB3's DummyVecEnv) of "
                             f"adapters for several robots")
        self.env = env
        self.reward_fn = reward_fn
        self.flatten = bool(flatten)
        obs_spec = env.observation_spec
        available = [k for k in obs_spec.keys() if not _is_privileged(k)]
        single = isinstance(obs_keys, str)
        keys = list(available if obs_keys is None else ([obs_keys] if single else obs_keys))
        if not keys:
            raise ValueError(f"obs_keys is empty; valid keys: {available}")
        if any(_is_privileged(k) for k in keys):
            raise ValueError(f"{PRIVILEGED!r} holds simulator truths, not observations of the method: they "
                             f"are in info (info_keys); observation keys: {available}")
        unknown = [k for k in keys if k not in available]
        if unknown:
            raise KeyError(f"unknown observation key(s) {unknown}; the env has {available}")
        self.obs_keys = keys
        groups = [k for k in keys if isinstance(obs_spec[k], Composite)]
        if groups:
            raise ValueError(f"observation(s) {groups} are groups of keys, which GymAdapter does not nest")
        spaces = {k: spec_to_space(obs_spec[k], k) for k in keys}
        missing_info = [k for k in info_keys if k not in obs_spec.keys(include_nested=True)]
        if missing_info:
            raise KeyError(f"unknown info key(s) {missing_info}; the env's observation keys: {list(obs_spec.keys())}")
        self.info_keys = list(info_keys)
        if self.flatten:
            bad = [k for k, s in spaces.items()
                   if not (isinstance(s, gym.spaces.Box) and s.dtype == np.float32 and len(s.shape) == 1)]
            if bad:
                raise ValueError(f"flatten=True concatenates 1-D float vectors, but {bad} are not "
                                 f"({[str(spaces[k]) for k in bad]}); use flatten=False for a Dict space")
            low = np.concatenate([spaces[k].low for k in keys])
            high = np.concatenate([spaces[k].high for k in keys])
            self.observation_space = gym.spaces.Box(low=low, high=high, dtype=np.float32)
        elif single:
            self.observation_space = spaces[keys[0]]
        else:
            self.observation_space = gym.spaces.Dict(spaces)
        self._single = single
        # clip bounds of the float keys (see the class docstring); other keys are returned as they are
        self._clip = {k: (s.low, s.high) for k, s in spaces.items()
                      if isinstance(s, gym.spaces.Box) and s.dtype == np.float32 and s.is_bounded("both")}
        action_spec = env.action_spec
        if not isinstance(action_spec, Bounded) or not action_spec.dtype.is_floating_point:
            raise TypeError(f"GymAdapter needs a bounded float action spec, the env has {action_spec}")
        self.action_space = gym.spaces.Box(low=action_spec.space.low.to(torch.float32).numpy(),
                                           high=action_spec.space.high.to(torch.float32).numpy(), dtype=np.float32)
        self._action_dtype = action_spec.dtype
        self._td: TensorDictBase | None = None
        self._closed = False

    # -- conversion ----------------------------------------------------------------------------
    def _observation(self, td: TensorDictBase) -> Any:
        values = {}
        for k in self.obs_keys:
            v = td.get(k).detach().cpu().numpy()
            if v.dtype == np.bool_:
                v = v.astype(np.int8)  # MultiBinary's dtype
            elif k in self._clip:
                v = np.clip(v, *self._clip[k]).astype(np.float32, copy=False)
            else:
                v = v.copy()
            values[k] = v
        if self.flatten:
            return np.concatenate([values[k] for k in self.obs_keys]).astype(np.float32, copy=False)
        if self._single:
            return values[self.obs_keys[0]]
        return values

    def _info(self, td: TensorDictBase) -> dict[str, Any]:
        info = {}
        for k in self.info_keys:
            name = "/".join(k) if isinstance(k, tuple) else k
            info[name] = _to_numpy(td.get(k))
        return info

    # -- gymnasium API -------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        super().reset(seed=seed)
        if options:
            raise ValueError(f"GymAdapter.reset takes no options, got {sorted(options)}")
        if seed is not None:
            self.env.set_seed(int(seed))
        td = self.env.reset()
        self._td = td
        return self._observation(td), self._info(td)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        if self._td is None:
            raise RuntimeError("call reset() before step()")
        self._td.set("action", torch.as_tensor(np.asarray(action), dtype=self._action_dtype))
        transition = self.env.step(self._td)
        nxt = transition.get("next")
        reward = nxt.get("reward") if self.reward_fn is None else self.reward_fn(transition)
        terminated = bool(nxt.get("terminated"))
        truncated = bool(nxt.get("truncated")) and not terminated
        # the next step's input: the new observation without this step's outcome
        self._td = nxt.exclude("reward", "done", "terminated", "truncated")
        return self._observation(nxt), float(reward), terminated, truncated, self._info(nxt)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.env.close()
        super().close()

    def __repr__(self) -> str:
        return f"GymAdapter({type(self.env).__name__}, obs_keys={self.obs_keys}, flatten={self.flatten})"
