"""The base of the method's rewards: a value computed from a TensorDict, as the reward or as an observation."""

from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.transforms import Transform

from stagewise_trl.checks import check_key
from stagewise_trl.transforms._offline import require_keys, require_spec_keys, write_root_and_next

__all__ = ["RewardTransform"]


class RewardTransform(Transform):
    """A reward computed from the observation after a step, in an env and on stored batches.

    Subclasses say only how to compute the value (:meth:`reward`) and its range (:meth:`reward_range`);
    this base writes it and declares it:

    * ``out_key="reward"`` replaces the env's reward (a float32 (1,) reward spec: ``Bounded`` where
      the range is known, else ``Unbounded``). A reward belongs to a transition, so it is written
      at every step and not at reset, and on a replay batch to ``("next", "reward")`` only.
    * any other ``out_key`` is registered as an observation instead (a second reward key would make
      ``env.reward_key`` ambiguous): written at reset and every step, and on a replay batch at the
      root and under ``"next"``.

    In a ``TransformedEnv`` the value is computed from the env's output (``_call``); on any
    TensorDict (``forward``, used by ``ReplayBuffer.sample``) from the ``"next"`` entry and, for
    an observation key, the root as well, so a stored rollout is relabelled with the values the
    env gave. A missing input raises a ``KeyError`` naming it and the keys present, both when the
    specs are built (start-up) and on a TensorDict.
    """

    #: appended to the missing-key error: what usually provides an input, per default input key (a
    #: hint is shown only while that key is one of the inputs)
    input_hints: dict = {}
    #: a hint shown whatever the inputs
    input_hint: str = ""

    def __init__(self, in_keys: Sequence[NestedKey], out_key: NestedKey = "reward"):
        # subclasses check their input keys by argument name; every one of them has an out_key
        super().__init__(in_keys=list(in_keys), out_keys=[check_key("out_key", out_key)])
        self.out_key = self.out_keys[0]

    # -- what subclasses say ----------------------------------------------------------------------
    def reward(self, tensordict: TensorDictBase) -> torch.Tensor:
        """(*batch, 1) value from the inputs at ``tensordict``'s root (float; stored as float32)."""
        raise NotImplementedError

    def reward_range(self) -> tuple[float | None, float | None]:
        """(low, high) of :meth:`reward`; ``None`` for a side without a known bound."""
        return None, None

    # -- writing --------------------------------------------------------------------------------
    @property
    def _is_reward(self) -> bool:
        return self.out_key == "reward"

    @property
    def _what(self) -> str:
        hints = [hint for key, hint in self.input_hints.items() if key in self.in_keys] + [self.input_hint]
        hints = "; ".join(dict.fromkeys(h for h in hints if h))
        return f"{type(self).__name__} ({hints})" if hints else type(self).__name__

    def _write(self, tensordict: TensorDictBase) -> TensorDictBase:
        require_keys(tensordict, self.in_keys, self._what)
        tensordict.set(self.out_key, self.reward(tensordict).to(torch.float32))
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._write(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        # a reward is not part of a reset; an observation key must be, like every observation
        return tensordict_reset if self._is_reward else self._write(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Relabel a batch: rewards go to ("next", out_key); an observation key also to the root.

        A TensorDict without ``"next"`` (a single observation) is written at its root.
        """
        root = not self._is_reward or tensordict.get("next", None) is None
        return write_root_and_next(tensordict, self.in_keys, self._write, root=root, what=self._what)

    # -- specs ----------------------------------------------------------------------------------
    def _spec(self, like: Composite) -> Bounded | Unbounded:
        low, high = self.reward_range()
        shape = (*like.shape, 1)
        if low is None or high is None:
            return Unbounded(shape=shape, dtype=torch.float32, device=like.device)
        return Bounded(low=float(low), high=float(high), shape=shape, dtype=torch.float32, device=like.device)

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        if self._is_reward:
            reward_spec["reward"] = self._spec(reward_spec)
        return reward_spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        # every input is an observation or a done flag (a touch that ends the episode: "terminated")
        done = self.parent.full_done_spec if self.parent is not None else Composite()
        inputs = [k for k in self.in_keys if k not in done.keys(include_nested=True)]
        require_spec_keys(observation_spec, inputs, self._what)
        if not self._is_reward:
            observation_spec[self.out_key] = self._spec(observation_spec)
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(in_keys={self.in_keys}, out_key={self.out_key!r})"
