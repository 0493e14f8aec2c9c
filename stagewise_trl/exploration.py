"""Additive Gaussian exploration with one standard deviation per action dimension.

The paper (Table I) explores with constant zero-mean Gaussian noise, sigma_trans = 0.01 rad on
the joints that mostly translate the hand and sigma_rot = 0.04 rad on the wrist joints that
orient it. TorchRL's ``AdditiveGaussianModule`` takes one scalar sigma (and anneals it), so this
is a small module of its own, appended to the actor in a ``TensorDictSequential``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, exploration_type

from stagewise_trl.config import require
from stagewise_trl.specs import action_bounds

__all__ = ["PerDimGaussianNoise", "NoisyActor", "is_plain_actor", "make_exploration", "touch_sigma"]


def is_plain_actor(actor: Any) -> bool:
    """Whether ``actor`` is a ``TensorDictModule`` whose one output is its ``nn.Module`` called on its in_keys in order
    (no sequence, no keyword or method mapping, no projection onto a spec): then calling the module on tensors gives
    the same action, without the module's per-call TensorDict bookkeeping (a measurable share of a step for the
    paper's small networks)."""
    from tensordict.nn import TensorDictModule, TensorDictSequential

    return (isinstance(actor, TensorDictModule) and not isinstance(actor, TensorDictSequential)
            and len(actor.out_keys) == 1 and not getattr(actor, "safe", False) and not getattr(actor, "_kwargs", None)
            and getattr(actor, "method", None) is None and not getattr(actor, "method_kwargs", None))


def touch_sigma(action_dim: int = 7, sigma_trans: float = 0.01, sigma_rot: float = 0.04,
                rot_joints: Sequence[int] = (4, 5, 6)) -> torch.Tensor:
    """Paper sigmas per joint: sigma_rot on ``rot_joints`` (our choice: the 3 wrist joints of the
    7-joint arm, base -> wrist order), sigma_trans elsewhere."""
    sigma = torch.full((action_dim,), float(sigma_trans))
    for j in rot_joints:
        if not 0 <= j < action_dim:
            raise ValueError(f"rot joint index {j} outside 0..{action_dim - 1}")
        sigma[j] = float(sigma_rot)
    return sigma


class PerDimGaussianNoise(TensorDictModuleBase):
    """action <- clip(action + sigma * N(0, 1), low, high); the noise only under RANDOM (or no) exploration.

    The clip is applied in every mode: the actor's output is linear (inverting gradients keep
    it near, not inside, the bounds), and the env must always receive a valid action. Noise is
    drawn from the module's own generator, whose state is part of ``state_dict()`` so a resumed
    run continues the same noise sequence.
    """

    def __init__(self, spec: Any, sigma: torch.Tensor | Sequence[float] | float, *, action_key: Any = "action",
                 seed: int = 0) -> None:
        super().__init__()
        self.action_key = action_key
        self.in_keys = [action_key]
        self.out_keys = [action_key]
        low, high = action_bounds(spec, action_key)
        sigma = torch.as_tensor(sigma, dtype=torch.float32).reshape(-1)
        dim = low.shape[-1]
        require(sigma.numel() in (1, dim),
                f"noise sigma has {sigma.numel()} values, the action has {dim} dims (give 1 or {dim})")
        require(bool(torch.all(sigma >= 0)) and bool(torch.isfinite(sigma).all()), "noise sigma must be finite, >= 0")
        self.register_buffer("sigma", sigma.expand(low.shape).clone())
        self.register_buffer("low", low)
        self.register_buffer("high", high)
        self.generator = torch.Generator().manual_seed(seed)

    def get_extra_state(self) -> dict:
        return {"generator": self.generator.get_state()}

    def set_extra_state(self, state: dict) -> None:
        self.generator.set_state(state["generator"])

    def perturb(self, action: torch.Tensor) -> torch.Tensor:
        """The noisy (RANDOM / unset exploration type) or clean, clipped action."""
        mode = exploration_type()
        if mode is ExplorationType.RANDOM or mode is None:
            noise = torch.randn(action.shape, generator=self.generator, dtype=action.dtype)
            action = action + noise.to(action.device) * self.sigma.to(action)
        return torch.maximum(torch.minimum(action, self.high.to(action)), self.low.to(action))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.action_key, self.perturb(tensordict.get(self.action_key)))
        return tensordict


def make_exploration(action_spec: Any, sigma: float | Sequence[float] | torch.Tensor, *,
                     seed: int = 0) -> PerDimGaussianNoise:
    """Additive Gaussian noise on the action: one sigma for every dim, or one per dim."""
    return PerDimGaussianNoise(action_spec, sigma, seed=seed)


class NoisyActor(TensorDictModuleBase):
    """``TensorDictSequential(actor, noise)`` in one call, for a plain actor (:func:`is_plain_actor`).

    Same outputs (tests check it); it calls the actor's ``nn.Module`` on tensors and skips the
    sequential's key bookkeeping.
    """

    def __init__(self, actor: Any, noise: PerDimGaussianNoise) -> None:
        super().__init__()
        self.actor = actor
        self.noise = noise
        self.in_keys = list(actor.in_keys)
        self.out_keys = list(actor.out_keys)
        self._action_key = actor.out_keys[0]

    @staticmethod
    def supports(actor: Any, noise: Any) -> bool:
        return isinstance(noise, PerDimGaussianNoise) and is_plain_actor(actor) and actor.out_keys[0] == noise.action_key

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self.actor.module(*[tensordict.get(k) for k in self.in_keys])
        tensordict.set(self._action_key, self.noise.perturb(action))
        return tensordict
