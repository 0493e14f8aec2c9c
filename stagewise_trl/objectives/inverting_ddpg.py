"""DDPG with inverting gradients (Hausknecht & Stone, 2016) as a TorchRL ``DDPGLoss``.

The actor's last layer is linear; instead of squashing actions with tanh, the gradient that
reaches the action is rescaled by the distance to the bound it points at. With g = dQ/da:

    g <- g * (a_max - a) / (a_max - a_min)   if g > 0   (Q wants a larger a)
    g <- g * (a - a_min) / (a_max - a_min)   otherwise

Outside the bounds the factor is negative, so the update pushes the action back inside.
The loss minimises -Q, so autograd delivers dL/da = -g at the action: "Q wants a larger a"
is dL/da < 0 there. :class:`InvertGradientFn` works on dL/da and flips the test accordingly.

Two code paths compute the same numbers (``tests/test_inverting_ddpg.py`` checks this):

* the TorchRL path (``DDPGLoss.forward`` with an overridden :meth:`loss_actor`), used for any
  actor/critic/value estimator combination;
* a lean path for the common case (single ``TensorDictModule`` actor and critic, TD(0), no
  priority weights) that calls the wrapped ``nn.Module`` s on tensors. Target and
  detached-critic networks are "shadow" copies of the modules whose tensors *are* the loss's
  TensorDictParams (``to_module`` set once, not per call), so no parameter swapping happens per
  update. It removes most of the ~1.4 ms TensorDict/functional overhead per update that matters
  for the paper's small networks on a CPU (see ``benchmarks/ddpg_speed.py``).

The lean path's inputs and outputs (:meth:`InvertingGradientDDPGLoss.lean_args`, ``lean_output``)
also serve the compiled whole update (``stagewise_trl.objectives.whole_update``).
"""

from __future__ import annotations

import copy
import logging
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.objectives import DDPGLoss, SoftUpdate, TD3Loss
from torchrl.objectives.utils import ValueEstimators
from torchrl.objectives.value import TD0Estimator

from stagewise_trl.models.cache import feature_scope
from stagewise_trl.specs import action_bounds

log = logging.getLogger("stagewise_trl.objectives")

__all__ = ["InvertGradientFn", "invert_gradients", "inverted_gradient", "critic_inputs", "invert_action_in",
           "InvertingGradientDDPGLoss", "InvertingGradientTD3Loss", "FastSoftUpdate"]


class InvertGradientFn(torch.autograd.Function):
    """Identity forward; backward rescales dL/da (L = -Q) by the distance to the bound it points at."""

    @staticmethod
    def forward(ctx, action: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(action, low, high)
        return action.view_as(action)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        action, low, high = ctx.saved_tensors
        return inverted_gradient(grad, action, low, high), None, None


def inverted_gradient(grad: torch.Tensor, action: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """dL/da (L = -Q) rescaled by the room left towards the bound it points at (the module docstring's rule)."""
    width = high - low
    # grad = dL/da = -dQ/da: grad < 0 means Q grows with a, so scale by the room left above.
    return grad * torch.where(grad < 0, (high - action) / width, (action - low) / width)


def critic_inputs(obs: Any, action: torch.Tensor, action_pos: int) -> tuple:
    """The critic's positional inputs: its observation tensors with the action inserted at ``action_pos``."""
    args = list(obs)
    args.insert(action_pos, action)
    return tuple(args)


def td_distance(loss_function: str, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The critic's element-wise TD loss, as TorchRL's ``distance_loss`` (l2 | l1 | smooth_l1)."""
    if loss_function == "l2":
        return (pred - target).pow(2)
    if loss_function == "l1":
        return (pred - target).abs()
    return nn.functional.smooth_l1_loss(pred, target, reduction="none")


def invert_gradients(action: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    return InvertGradientFn.apply(action, low.to(action), high.to(action))


def invert_action_in(tensordict: TensorDictBase, key: Any, low: torch.Tensor, high: torch.Tensor) -> TensorDictBase:
    """Pass ``tensordict[key]`` (the actor's action, before the critic reads it) through :class:`InvertGradientFn`.

    The one place where both actor losses (DDPG and TD3) insert the inversion.
    """
    tensordict.set(key, invert_gradients(tensordict.get(key), low, high))
    return tensordict


def register_bounds(loss: nn.Module, actor_network: Any, action_spec: Any, low: Any, high: Any,
                    action_key: Any) -> None:
    """``action_low`` / ``action_high`` buffers from explicit bounds or the (actor's) Bounded spec."""
    if low is None or high is None:
        spec = action_spec if action_spec is not None else getattr(actor_network, "spec", None)
        spec_low, spec_high = action_bounds(spec, action_key)
        low = spec_low if low is None else low
        high = spec_high if high is None else high
    low = torch.as_tensor(low, dtype=torch.float32)
    high = torch.as_tensor(high, dtype=torch.float32)
    if not torch.all(high > low):
        raise ValueError("inverting gradients needs high > low for every action dimension")
    loss.register_buffer("action_low", low)
    loss.register_buffer("action_high", high)


def _shadows(modules: tuple[nn.Module, ...], params: tuple[TensorDictBase, ...]) -> tuple[nn.Module, ...]:
    """Copies of ``modules`` whose parameters share storage with ``params`` (set once), without grad.

    The modules are copied together, so a submodule they share (the fixation actor reads the
    critic's encoder) stays shared in the copies; as in TorchRL's own functional call, the last
    params set win for it. ``to_module`` keeps the copies' Parameter objects and points their
    data at ``params``; they must not require grad, or every actor backward would also compute
    (and accumulate) weight gradients for the detached critic.
    """
    twins = copy.deepcopy(modules)
    for twin, p in zip(twins, params, strict=True):
        p.to_module(twin)
    for twin in twins:
        for p in twin.parameters():
            p.requires_grad_(False)
    return twins



def _plain(module: Any) -> bool:
    """A single TensorDictModule over an nn.Module with one output: what the lean paths call on tensors."""
    return (type(module) is not TensorDictSequential and isinstance(module, TensorDictModule)
            and len(module.out_keys) == 1 and isinstance(module.module, nn.Module))


class _LeanCache:
    """What both losses' lean paths share: their cache of modules, tensors and keys (``_lean``), dropped
    whenever what it was built from may change, and the element-wise TD loss."""

    def _load_from_state_dict(self, *args, **kwargs):
        super()._load_from_state_dict(*args, **kwargs)
        self.__dict__["_lean"] = None  # re-point shadows at the (possibly new) tensors

    def _apply(self, fn, *args, **kwargs):
        self.__dict__["_lean"] = None
        return super()._apply(fn, *args, **kwargs)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self.__dict__["_lean"] = None  # set_keys() was called
        super()._forward_value_estimator_keys(**kwargs)

    def make_value_estimator(self, value_type: ValueEstimators = None, **hyperparams):
        self.__dict__["_lean"] = None
        return super().make_value_estimator(value_type, **hyperparams)

    def _distance(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return td_distance(self.loss_function, pred, target)

    def lean_args(self, tensordict: TensorDictBase) -> tuple:
        """The lean path's tensors from a batch: (actor inputs, critic observations, action, the same two
        of the next step, reward, terminated)."""
        lean, keys = self.lean(), self.tensor_keys
        nxt = tensordict.get("next")
        critic_obs, actor_in = lean["critic_obs"], lean["actor_in"]
        return ([tensordict.get(k) for k in actor_in], [tensordict.get(k) for k in critic_obs],
                tensordict.get(self.action_key), [nxt.get(k) for k in actor_in], [nxt.get(k) for k in critic_obs],
                nxt.get(keys.reward), nxt.get(keys.terminated))


class InvertingGradientDDPGLoss(_LeanCache, DDPGLoss):
    """``DDPGLoss`` whose actor gradient is inverted at the action bounds (linear actor output).

    Args:
        actor_network: a TensorDictModule (e.g. ``torchrl.modules.Actor``) writing the action
            with a linear output layer.
        value_network: a ``ValueOperator`` reading observation keys and the action.
        action_key: the action entry written by the actor and read by the critic.
        action_spec: bounds to invert against; defaults to ``actor_network.spec`` (our choice:
            the env's action spec, so the bounds are the env's Δq limits).
        low, high: explicit bounds, overriding the spec.
        delay_actor: target actor network, as in Lillicrap et al. (our choice; DDPGLoss's default is False).
        fast: use the lean tensor path when the modules allow it (same numbers, fewer TensorDict ops).
        Other keyword arguments go to ``DDPGLoss``.
    """

    def __init__(self, actor_network: TensorDictModule, value_network: TensorDictModule, *,
                 action_spec: Any = None, low: torch.Tensor | None = None, high: torch.Tensor | None = None,
                 action_key: Any = "action", delay_actor: bool = True, delay_value: bool = True,
                 fast: bool = True, **kwargs: Any) -> None:
        super().__init__(actor_network, value_network, delay_actor=delay_actor, delay_value=delay_value, **kwargs)
        self.action_key = action_key
        register_bounds(self, actor_network, action_spec, low, high, action_key)
        self.__dict__["_lean"] = None  # built lazily (value estimator / keys may change after __init__)
        self.fast = fast

    @property
    def fast(self) -> bool:
        return self.__dict__["_fast"]

    @fast.setter
    def fast(self, value: bool) -> None:
        self.__dict__["_fast"] = bool(value)
        self.__dict__["_lean"] = None

    # -- TorchRL path -------------------------------------------------------------------------
    def loss_actor(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """As ``DDPGLoss.loss_actor``, with the action passed through :class:`InvertGradientFn`."""
        weights = self._maybe_get_priority_weight(tensordict)
        td_copy = tensordict.select(*self.actor_in_keys, *self.value_exclusive_keys, strict=False).detach()
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            td_copy = self.actor_network(td_copy)
        invert_action_in(td_copy, self.action_key, self.action_low, self.action_high)
        with self._cached_detached_value_params.to_module(self.value_network, preserve_module_state=False):
            td_copy = self.value_network(td_copy)
        loss_actor = -td_copy.get(self.tensor_keys.state_action_value).squeeze(-1)
        loss_actor = self._reduce_loss(loss_actor, tensordict=tensordict, weights=weights)
        return loss_actor, {}

    # -- lean path ----------------------------------------------------------------------------
    def _lean_supported(self) -> bool:
        est = self._value_estimator
        return (self.fast and _plain(self.actor_network) and _plain(self.value_network)
                and self.actor_network.out_keys[0] == self.action_key
                and self.value_network.out_keys[0] == self.tensor_keys.state_action_value
                and self.action_key in self.value_network.in_keys
                and (est is None or type(est) is TD0Estimator)
                and self.loss_function in ("l2", "smooth_l1", "l1")
                and self.reduction == "mean")

    def _build_lean(self) -> dict:
        if self._value_estimator is None:
            self.make_value_estimator(ValueEstimators.TD0)
        actor, critic = self.actor_network.module, self.value_network.module
        target_actor, target_critic = _shadows(
            (actor, critic), (self.target_actor_network_params["module"], self.target_value_network_params["module"]))
        (detached_critic,) = _shadows((critic,), (self.value_network_params["module"].detach(),))
        lean = {
            "actor": actor,
            "critic": critic,
            "target_actor": target_actor,
            "target_critic": target_critic,
            "detached_critic": detached_critic,
            "actor_in": list(self.actor_network.in_keys),
            "critic_obs": [k for k in self.value_network.in_keys if k != self.action_key],
            "action_pos": list(self.value_network.in_keys).index(self.action_key),
        }
        lean["core"] = self._lean_core(lean)
        self.__dict__["_lean"] = lean
        return lean

    def lean(self) -> dict | None:
        """The lean path's modules and keys (built on first use), or None where it does not apply."""
        lean = self._lean
        if lean is None and self._lean_supported():
            lean = self._build_lean()
        return lean

    def _lean_core(self, lean: dict):
        """Both losses from tensors."""
        actor, critic, target_actor = lean["actor"], lean["critic"], lean["target_actor"]
        target_critic, detached_critic = lean["target_critic"], lean["detached_critic"]
        action_pos, low, high, distance = lean["action_pos"], self.action_low, self.action_high, self._distance

        def with_action(obs, action):
            return critic_inputs(obs, action, action_pos)

        def core(actor_in, critic_obs, action, next_actor_in, next_critic_obs, reward, terminated, gamma):
            # Critic: Q(s, a) against r + gamma * (1 - terminated) * Q'(s', pi'(s')).
            pred = critic(*with_action(critic_obs, action)).squeeze(-1)
            with torch.no_grad():
                next_q = target_critic(*with_action(next_critic_obs, target_actor(*next_actor_in)))
                target = (reward + gamma * (~terminated).to(next_q.dtype) * next_q).squeeze(-1)
            loss_value = distance(pred, target).mean()
            # Actor: -Q(s, pi(s)) with the critic's tensors detached, gradient inverted at the bounds.
            pi = invert_gradients(actor(*actor_in), low, high)
            loss_actor = -detached_critic(*with_action(critic_obs, pi)).mean()
            return loss_value, loss_actor, pred.detach(), target

        return core

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        with feature_scope():  # encoders opting in (models.cache) run once per observation
            return self._forward(tensordict)

    def _forward(self, tensordict: TensorDictBase) -> TensorDict:
        lean = self.lean()
        if lean is None or (self.use_prioritized_weights
                            and tensordict.get(self.tensor_keys.priority_weight, None) is not None):
            return super().forward(tensordict)  # the TorchRL path (PRB weights, other modules or estimators)
        loss_value, loss_actor, pred, target = lean["core"](*self.lean_args(tensordict), self._value_estimator.gamma)
        return self.lean_output(tensordict, loss_value, loss_actor, pred, target)

    def lean_output(self, tensordict: TensorDictBase, loss_value: torch.Tensor, loss_actor: torch.Tensor,
                    pred: torch.Tensor, target: torch.Tensor) -> TensorDict:
        """The loss's output TensorDict (and the batch's priority entry) from the lean path's tensors."""
        with torch.no_grad():
            td_error = (pred - target).pow(2)
        tensordict.set(self.tensor_keys.priority, td_error)
        return TensorDict({"loss_actor": loss_actor, "loss_value": loss_value, "td_error": td_error,
                           "pred_value": pred, "target_value": target,
                           "pred_value_max": pred.max(), "target_value_max": target.max()},
                          batch_size=[])


class InvertingGradientTD3Loss(_LeanCache, TD3Loss):
    """TorchRL's ``TD3Loss`` (twin critics, target-policy smoothing) with the actor gradient inverted.

    The actor output is linear, as for :class:`InvertingGradientDDPGLoss`; the inversion is the same
    (:func:`invert_action_in`), inserted between the actor and the (detached) first critic. Delayed
    actor updates are the update object's job (``policy_delay`` in
    :func:`stagewise_trl.objectives.update.make_td3_update`). Target-policy noise is in action units:
    ``policy_noise`` and ``noise_clip`` default to ``noise_share`` and 2.5 ``noise_share`` of the action
    half-range (Fujimoto et al. use 0.2 / 0.5 for actions in [-1, 1]; our choice to scale them to the bounds).
    """

    def __init__(self, actor_network: TensorDictModule, qvalue_network: TensorDictModule, *,
                 action_spec: Any = None, low: torch.Tensor | None = None, high: torch.Tensor | None = None,
                 action_key: Any = "action", policy_noise: float | None = None, noise_clip: float | None = None,
                 noise_share: float = 0.2, fast: bool = True, **kwargs: Any) -> None:
        holder = nn.Module()
        register_bounds(holder, actor_network, action_spec, low, high, action_key)
        half = float(((holder.action_high - holder.action_low) / 2).mean())
        super().__init__(actor_network, qvalue_network, bounds=(holder.action_low, holder.action_high),
                         policy_noise=noise_share * half if policy_noise is None else policy_noise,
                         noise_clip=2.5 * noise_share * half if noise_clip is None else noise_clip, **kwargs)
        self.action_key = action_key
        self.register_buffer("action_low", holder.action_low)
        self.register_buffer("action_high", holder.action_high)
        self.__dict__["_lean"] = None
        self.__dict__["_fast"] = bool(fast)

    # -- lean path: TD3's losses from tensors, the twin critics in one stacked pass --------------
    def _lean_supported(self) -> bool:
        est = self._value_estimator
        return (self.__dict__["_fast"] and _plain(self.actor_network) and _plain(self.qvalue_network)
                and hasattr(self.qvalue_network.module, "stacked_forward")
                and self.actor_network.out_keys[0] == self.action_key
                and self.qvalue_network.out_keys[0] == self.tensor_keys.state_action_value
                and self.qvalue_network.in_keys[-1] == self.action_key
                and (est is None or type(est) is TD0Estimator)
                and self.loss_function in ("l2", "smooth_l1", "l1") and self.reduction == "mean")

    def lean(self) -> dict | None:
        """The lean path's modules, parameters and keys (built on first use), or None where it does not apply."""
        lean = self.__dict__["_lean"]
        if lean is None and self._lean_supported():
            if self._value_estimator is None:
                self.make_value_estimator(ValueEstimators.TD0)
            (target_actor,) = _shadows((self.actor_network.module,), (self.target_actor_network_params["module"],))
            params = self.qvalue_network_params["module"].flatten_keys(".")
            lean = self.__dict__["_lean"] = {
                "actor": self.actor_network.module, "target_actor": target_actor,
                "critic": self.qvalue_network.module,
                "params": dict(params.items()),
                "target_params": dict(self.target_qvalue_network_params["module"].flatten_keys(".").items()),
                "first_detached": {k: v[:1].detach() for k, v in params.items()},  # (1, ...): Q_1 alone
                "actor_in": list(self.actor_network.in_keys), "critic_obs": list(self.qvalue_network.in_keys[:-1]),
            }
        return lean

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        lean = self.lean()
        if lean is None or (self.use_prioritized_weights
                            and tensordict.get(self.tensor_keys.priority_weight, None) is not None):
            return super().forward(tensordict)  # the TorchRL path (PRB weights, other modules or estimators)
        return self._lean_forward(lean, tensordict)

    def _lean_forward(self, lean: dict, tensordict: TensorDictBase) -> TensorDict:
        """``TD3Loss.forward``'s numbers (the same random draw, in the same order) without TensorDict work."""
        args = self.lean_args(tensordict)
        return self.lean_output(tensordict, *self._lean_core(lean, self.target_noise(args[2]), *args))

    def target_noise(self, action: torch.Tensor) -> torch.Tensor:
        """Target-policy smoothing noise, clipped (drawn from the global generator, as ``TD3Loss`` does)."""
        return (torch.randn_like(action) * self.policy_noise).clamp(-self.noise_clip, self.noise_clip)

    def _lean_core(self, lean: dict, noise, actor_in, critic_obs, action, next_actor_in, next_critic_obs, reward,
                   terminated) -> tuple[torch.Tensor, ...]:
        critic = lean["critic"]
        # actor: -Q_1(s, pi(s)), the critic detached, the action gradient inverted at the bounds
        pi = invert_gradients(lean["actor"](*actor_in), self.action_low, self.action_high)
        q_actor = critic.stacked_forward(lean["first_detached"], *critic_obs, pi)[0].squeeze(-1)
        loss_actor = -q_actor.mean()
        # critics: both against r + gamma (1 - terminated) min(Q'_1, Q'_2)(s', clip(pi'(s') + clipped noise))
        with torch.no_grad():
            next_action = (lean["target_actor"](*next_actor_in) + noise).clamp(self.min_action, self.max_action)
            next_q = critic.stacked_forward(lean["target_params"], *next_critic_obs, next_action).squeeze(-1).min(0)[0]
            gamma = self._value_estimator.gamma
            target = reward.squeeze(-1) + gamma * (~terminated).squeeze(-1).to(next_q.dtype) * next_q
        pred = critic.stacked_forward(lean["params"], *critic_obs, action).squeeze(-1)  # (n, B)
        loss_qvalue = self._distance(pred, target.expand_as(pred)).sum(0).mean()
        return loss_qvalue, loss_actor, next_q, pred, target

    def lean_output(self, tensordict: TensorDictBase, loss_qvalue: torch.Tensor, loss_actor: torch.Tensor,
                    next_q: torch.Tensor, pred: torch.Tensor, target: torch.Tensor) -> TensorDict:
        """The loss's output TensorDict (and the batch's priority entry) from the lean path's tensors."""
        with torch.no_grad():
            td_error = (pred - target).pow(2)
        tensordict.set(self.tensor_keys.priority, td_error.max(0)[0])
        return TensorDict({"loss_actor": loss_actor, "loss_qvalue": loss_qvalue, "next_state_value": next_q,
                           "pred_value": pred.detach(), "target_value": target}, batch_size=[])

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """As ``TD3Loss.actor_loss``: -Q_1(s, pi(s)), with the action passed through :class:`InvertGradientFn`."""
        weights = self._maybe_get_priority_weight(tensordict)
        td = tensordict.select(*self.actor_network.in_keys, strict=False)
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            td = self.actor_network(td)
        invert_action_in(td, self.action_key, self.action_low, self.action_high)
        td = td.select(*self.qvalue_network.in_keys, strict=False).expand(self.num_qvalue_nets, *td.batch_size)
        q = self._vmap_qvalue_network00(td, self._cached_detach_qvalue_network_params)
        q = q.get(self.tensor_keys.state_action_value).squeeze(-1)
        loss_actor = self._reduce_loss(-q[0], tensordict=tensordict, weights=weights)
        return loss_actor, {"state_action_value_actor": q.detach()}


class FastSoftUpdate(SoftUpdate):
    """``SoftUpdate`` with one ``torch._foreach_lerp_`` over all target tensors.

    Same rule (target <- target + tau * (source - target)); the stock ``step`` loops over
    TensorDict items (~300 us per call here vs ~30 us).
    """

    def step(self) -> None:
        pairs = self.__dict__.get("_pairs")
        if pairs is None:
            for name in self._target_names:  # resolve lazy targets, as the parent does
                getattr(self.loss_module, name)
            sources, targets = [], []
            for key, src in self._sources.items(True, True):
                key = key if isinstance(key, tuple) else (key,)
                tgt = self._targets.get(("target_" + key[0], *key[1:]))
                sources.append(src.data)
                targets.append(tgt.data)
            pairs = self.__dict__["_pairs"] = (sources, targets)
        torch._foreach_lerp_(pairs[1], pairs[0], 1.0 - self.eps)
