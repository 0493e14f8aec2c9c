"""The update layer: what the trainer calls once per gradient step, and the paper's DDPG behind it.

:class:`Update` is the trainer's whole view of an algorithm. :class:`DDPGUpdate` serves DDPG and TD3
with inverting gradients (the losses of :mod:`stagewise_trl.objectives.inverting_ddpg`): one
optimizer, one backward, soft targets, eager or compiled as one graph
(:mod:`stagewise_trl.objectives.whole_update`). :class:`DDPGConfig` holds its hyperparameters;
:func:`make_ddpg_update` / :func:`make_td3_update` build it from them, as the stages do.
"""

from __future__ import annotations

import dataclasses
import logging
import time
import warnings
from collections.abc import Mapping
from typing import Any, Protocol

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.objectives.utils import ValueEstimators

from stagewise_trl.config import choice, param, require, result_key
from stagewise_trl.objectives.inverting_ddpg import (
    FastSoftUpdate,
    InvertingGradientDDPGLoss,
    InvertingGradientTD3Loss,
)
from stagewise_trl.objectives.whole_update import WholeDDPGStep, WholeTD3Step

__all__ = ["Update", "NonFiniteError", "DDPGConfig", "DDPGUpdate", "make_ddpg_update", "make_td3_update",
           "COMPILE_MODES", "COMPILE_MIN_UPDATES", "linear_decay"]

log = logging.getLogger("stagewise_trl.objectives.update")

COMPILE_MODES = ("auto", "true", "false")
# Our choice: compile=auto compiles from this many planned updates. The compiled update saves ~0.7-1 ms
# per update on a CPU (benchmarks/ddpg_speed.py, benchmarks/touch_speed.py); compiling takes ~5 s with
# inductor's disk cache warm, ~20 s cold (TD3: two graphs); a touch run ends early when it touches, so
# only runs planned well past that are sure to repay it.
COMPILE_MIN_UPDATES = 100_000


def linear_decay(final_share: float, progress: float) -> float:
    """The factor on a learning rate decayed linearly from 1 to ``final_share`` as progress goes 0 -> 1."""
    return 1.0 - (1.0 - final_share) * min(max(float(progress), 0.0), 1.0)


class NonFiniteError(RuntimeError):
    """A sampled batch or a loss holds NaN/inf; training stopped before the optimizer step."""


@dataclasses.dataclass
class DDPGConfig:
    """DDPG with inverting gradients (paper §III-E; Hausknecht & Stone 2016): the update's hyperparameters."""

    gamma: float = param(0.99, "discount (paper)")
    tau: float = param(0.001, "soft target update rate (our choice, as Lillicrap et al.)")
    actor_lr: float = param(1e-4, "actor Adam learning rate (our choice, as Lillicrap et al.)")
    critic_lr: float = param(1e-3, "critic Adam learning rate (our choice, as Lillicrap et al.)")
    critic_weight_decay: float = param(0.0, "critic L2 weight decay (our choice)", legacy=0.0)
    lr_final_share: float = param(1.0, "both learning rates at the end of training as a share of actor_lr / critic_lr, "
                                       "reached linearly over the run (its episodes, else its frames; our choice: 1, "
                                       "constant, as the paper)", legacy=1.0)
    loss_function: str = param("l2", "critic TD loss: l2 | smooth_l1 | l1 (our choice)", legacy="l2")
    target_noise_share: float = param(0.2, "TD3 only: the target-policy noise's sigma as a share of the action "
                                           "half-range, clipped at 2.5 sigma (Fujimoto et al.: 0.2 and 0.5 for actions "
                                           "in [-1, 1]; our choice to scale them to the bounds)", legacy=0.2)
    fast_loss: bool = param(True, "lean tensor path in the loss (same numbers, ~1.5x faster updates; our choice)",
                            legacy=True)
    compile: str = param("false", "torch.compile the update's losses and gradients in one graph: "
                                  f"auto | true | false; auto = when the run plans >= {COMPILE_MIN_UPDATES} updates, "
                                  "which repay the compilation (our choice: false; touch: auto)",
                         affects_result=False)

    def __post_init__(self) -> None:
        require(0.0 < self.tau <= 1.0, f"tau must be in (0, 1], got {self.tau}")
        require(0.0 <= self.gamma <= 1.0, f"gamma must be in [0, 1], got {self.gamma}")
        require(self.actor_lr > 0 and self.critic_lr > 0, "learning rates must be > 0")
        require(self.critic_weight_decay >= 0, "critic_weight_decay must be >= 0")
        require(0.0 < self.lr_final_share <= 1.0, f"lr_final_share must be in (0, 1], got {self.lr_final_share}")
        require(self.target_noise_share >= 0.0, f"target_noise_share must be >= 0, got {self.target_noise_share}")
        choice("loss_function", self.loss_function, ("l2", "smooth_l1", "l1"))
        self.compile = str(self.compile).lower()  # a bool from Python or YAML reads as its name
        choice("compile", self.compile, COMPILE_MODES)
        require(self.fast_loss or self.compile != "true",
                "compile=True compiles the lean loss's update: it needs fast_loss=True")

    def check_algorithm(self, algorithm: str) -> None:
        """Refuse a TD3-only field set away from its default for another algorithm (at start-up, by the stages)."""
        require(algorithm == "td3" or self.target_noise_share == DDPGConfig.target_noise_share,
                f"target_noise_share={self.target_noise_share} is TD3's target-policy noise; {algorithm} has none "
                f"(use algorithm=td3, or leave it at its default {DDPGConfig.target_noise_share})")

    def compiles(self, planned_updates: int | None = None) -> bool:
        """Whether the update runs compiled: compile=true, or auto for a run planned long enough."""
        if self.compile == "auto":
            return self.fast_loss and planned_updates is not None and planned_updates >= COMPILE_MIN_UPDATES
        return self.compile == "true"


class Update(Protocol):
    """What the trainer needs of an algorithm: one gradient update per call, checkpointable.

    ``__call__`` returns a mapping of tensors; its 0-dim entries are logged under ``train/`` and a
    ``pred_value`` entry is logged as ``train/q_mean``. ``hparams()`` enters the checkpoint's
    configuration, so a resume under other hyperparameters is refused. An update may also have
    ``set_progress(p)``, which the trainer calls with the run's progress in [0, 1] before each update
    phase (``DDPGUpdate``'s learning-rate decay), and ``in_keys``, the batch entries it reads: the
    trainer then cuts each replay sample to them before splitting it into minibatches (without it,
    every entry is kept).
    """

    count: int

    def __call__(self, batch: TensorDictBase, *, frame: int | None = None) -> Mapping[str, torch.Tensor]: ...
    def state_dict(self) -> dict: ...
    def load_state_dict(self, state: Mapping[str, Any]) -> None: ...
    def hparams(self) -> dict: ...


class DDPGUpdate:
    """One actor-critic update: loss forward, one backward of (actor + critic), one fused Adam step, soft targets.

    One optimizer with two parameter groups (actor lr, critic lr) and ``fused=True`` where the
    platform has it: measured faster than two default Adams for these small networks. Parameters
    shared by actor and critic (the fixation actor reads the critic's encoder) belong to the
    critic group only. Serves DDPG (``loss_value``) and TD3 (``loss_qvalue``, twin critics held
    stacked in the loss): with ``policy_delay`` k the actor and the targets step every k-th update
    only (TD3's delayed policy updates; an actor gradient left unset is skipped by Adam).

    ``lr_final_share`` s < 1 decays both learning rates linearly to s times their value as the trainer's
    :meth:`set_progress` goes from 0 to 1 (a function of the run's progress alone, so a resumed run sets
    the same rates).

    ``compile=True`` computes the losses and all gradients in one ``torch.compile`` d function
    (:mod:`~stagewise_trl.objectives.whole_update`: ``WholeDDPGStep``, ``WholeTD3Step``) in place of the
    forward and backward; the same optimizer step and soft targets follow. The same numbers up to float
    rounding, the same checkpoints; the first update pays the compilation (``compile_seconds``; TD3
    compiles its critic-only update at its second call). Both losses' lean paths. Where compilation
    fails: one ``RuntimeWarning`` and this eager update from then on (``compiled`` turns False).
    """

    def __init__(self, loss: Any, *, actor_lr: float, critic_lr: float, tau: float,
                 critic_weight_decay: float = 0.0, policy_delay: int = 1, lr_final_share: float = 1.0,
                 hparams: Mapping[str, Any] | None = None, compile: bool = False) -> None:
        if policy_delay < 1:
            raise ValueError(f"policy_delay must be >= 1, got {policy_delay}")
        if not 0.0 < lr_final_share <= 1.0:
            raise ValueError(f"lr_final_share must be in (0, 1], got {lr_final_share}")
        self.lr_final_share = float(lr_final_share)
        td3 = isinstance(loss, InvertingGradientTD3Loss)
        if compile and (not (td3 or isinstance(loss, InvertingGradientDDPGLoss)) or loss.lean() is None
                        or (not td3 and policy_delay != 1)):
            raise ValueError("compile=True is implemented for the lean losses (InvertingGradientDDPGLoss with "
                             "policy_delay=1, or InvertingGradientTD3Loss; fast=True, TD(0), single-module actor "
                             "and critic, the TD3 critic with stacked_forward); set compile=False")
        self.loss = loss
        if hasattr(loss, "qvalue_network_params"):  # TD3: the trained (stacked) critics live in the loss
            critic_params = list(loss.qvalue_network_params.values(True, True))
            actor_candidates = list(loss.actor_network_params.values(True, True))
        else:
            critic_params = list(loss.value_network.parameters())
            actor_candidates = list(loss.actor_network.parameters())
        critic_ids = {id(p) for p in critic_params}
        actor_params = [p for p in actor_candidates if id(p) not in critic_ids]
        groups = [{"params": actor_params, "lr": actor_lr},
                  {"params": critic_params, "lr": critic_lr, "weight_decay": critic_weight_decay}]
        try:
            self.optimizer = torch.optim.Adam(groups, fused=True)
        except (RuntimeError, TypeError):  # fused Adam unsupported for this device/dtype
            self.optimizer = torch.optim.Adam(groups, foreach=True)
        self.target_updater = FastSoftUpdate(loss, tau=tau)
        self._base_lrs = [float(g["lr"]) for g in self.optimizer.param_groups]
        self.policy_delay = int(policy_delay)
        self.count = 0
        self.whole_step = (WholeTD3Step if td3 else WholeDDPGStep)(loss) if compile else None
        twin = hasattr(loss, "qvalue_network_params")  # TD3's critics: TorchRL names their loss loss_qvalue
        self._value_key, self._name = ("loss_qvalue", "TD3") if twin else ("loss_value", "DDPG")
        self.compile_seconds: float | None = None  # wall time of the compiling calls, once measured
        self._traced: set = set()  # the compiled graphs built (TD3: one per actor turn, True / False)
        decay = {"lr_final_share": self.lr_final_share} if self.lr_final_share != 1.0 else {}  # the key from before it
        self._hparams = dict(hparams or {"actor_lr": actor_lr, "critic_lr": critic_lr, "tau": tau,
                                         "critic_weight_decay": critic_weight_decay, "policy_delay": policy_delay,
                                         **decay})

    @property
    def in_keys(self) -> list:
        """The batch entries the loss reads (TorchRL's ``LossModule.in_keys``)."""
        return list(self.loss.in_keys)

    @property
    def compiled(self) -> bool:
        """Whether updates run compiled (False when not asked for, or the compilation failed)."""
        return self.whole_step is not None

    def _compiled_call(self, batch: TensorDictBase, frame: int | None) -> TensorDictBase | None:
        """One update on the compiled losses and gradients; None when compilation failed (the caller runs
        the eager one)."""
        args = self.loss.lean_args(batch)
        actor_turn = self.count % self.policy_delay == 0
        variant = None
        if isinstance(self.whole_step, WholeTD3Step):  # the noise is the eager draw; the actor's turn a constant
            variant = actor_turn
            args = (actor_turn, self.loss.target_noise(args[2]), *args)
        if variant not in self._traced:  # a first call compiles: a failure changes nothing yet
            t0 = time.perf_counter()
            try:
                result = self.whole_step(*args)
            except Exception as err:  # noqa: BLE001 - any compiler failure: the eager update computes the same
                msg = (f"torch.compile of the {self._name} update failed ({type(err).__name__}: {err}); "
                       "running it eagerly")
                log.warning(msg)
                warnings.warn(msg, RuntimeWarning, stacklevel=3)
                self.whole_step = None
                return None
            seconds = time.perf_counter() - t0
            self.compile_seconds = (self.compile_seconds or 0.0) + seconds
            self._traced.add(variant)
            log.info("compiled the %s update in %.1f s", self._name, seconds)
        else:
            result = self.whole_step(*args)
        *losses, actor_grads, critic_grads = result
        out = self.loss.lean_output(batch, *losses)
        self._check_finite(out, self._value_key, frame)
        self.optimizer.zero_grad(set_to_none=True)
        for named, grads in zip(self.whole_step.parameters(), (actor_grads, critic_grads), strict=True):
            if grads is not None:  # TD3 off the actor's turn: no actor gradient, so Adam skips the actor
                for name, tensor in named.items():  # fused Adam reads a gradient in its parameter's layout
                    tensor.grad = grads[name].contiguous()
        self._step(actor_turn)
        return out

    def _check_finite(self, out: TensorDictBase, value_key: str, frame: int | None) -> None:
        if not bool(torch.isfinite(out[value_key] + out["loss_actor"])):
            which = [k for k in ("loss_actor", value_key) if not bool(torch.isfinite(out[k]))]
            raise NonFiniteError(f"non-finite loss {which} at update {self.count} (frame {frame}); "
                                 "stopped before the optimizer step")

    def _step(self, actor_turn: bool) -> None:
        """The optimizer step on the gradients set, the soft targets on the actor's turns."""
        self.optimizer.step()
        if actor_turn:
            self.target_updater.step()
        self.count += 1

    def __call__(self, batch: TensorDictBase, *, frame: int | None = None) -> TensorDictBase:
        if self.whole_step is not None and not (  # priority weights take the loss's TorchRL path
                self.loss.use_prioritized_weights and batch.get(self.loss.tensor_keys.priority_weight, None) is not None):
            out = self._compiled_call(batch, frame)
            if out is not None:
                return out
        out = self.loss(batch)
        value_key = self._value_key
        actor_turn = self.count % self.policy_delay == 0
        total = out[value_key] + out["loss_actor"] if actor_turn else out[value_key]
        self._check_finite(out, value_key, frame)
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        self._step(actor_turn)
        return out

    def set_progress(self, progress: float) -> None:
        """The run's progress in [0, 1] (the trainer's, before each update phase): sets the decayed learning rates."""
        if self.lr_final_share == 1.0:
            return
        factor = linear_decay(self.lr_final_share, progress)
        for group, base in zip(self.optimizer.param_groups, self._base_lrs, strict=True):
            group["lr"] = base * factor

    def hparams(self) -> dict:
        return dict(self._hparams)

    def state_dict(self) -> dict:
        return {"loss": self.loss.state_dict(), "optimizer": self.optimizer.state_dict(), "count": self.count}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.count = int(state["count"])


# Fields added after the update's resume key was first written: in the key only away from their legacy
# value, so the checkpoints and stage caches made before them still match.
_LATER_FIELDS = ("lr_final_share", "target_noise_share")


def _hparams(config: DDPGConfig) -> dict:
    """The config a resumed run must match (compile changes how fast, not what is computed)."""
    full, away_from_legacy = result_key(config, leave_out_legacy=False), result_key(config, leave_out_legacy=True)
    return {k: v for k, v in full.items() if k not in _LATER_FIELDS or k in away_from_legacy}


def make_ddpg_update(actor: TensorDictModule, critic: TensorDictModule, action_spec: Any,
                     config: DDPGConfig | None = None, *, planned_updates: int | None = None,
                     **loss_kwargs: Any) -> DDPGUpdate:
    """DDPG + inverting gradients (bounds from ``action_spec``), TD(0) targets, as the paper trains.

    ``planned_updates``: the run's length, which ``compile=auto`` decides on.
    """
    config = config or DDPGConfig()
    config.check_algorithm("ddpg")
    loss = InvertingGradientDDPGLoss(actor, critic, action_spec=action_spec, loss_function=config.loss_function,
                                     fast=config.fast_loss, **loss_kwargs)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=config.gamma)
    return DDPGUpdate(loss, actor_lr=config.actor_lr, critic_lr=config.critic_lr, tau=config.tau,
                      critic_weight_decay=config.critic_weight_decay, lr_final_share=config.lr_final_share,
                      hparams={"algorithm": "ddpg", **_hparams(config)},
                      compile=config.compiles(planned_updates))


def make_td3_update(actor: TensorDictModule, critic: TensorDictModule, action_spec: Any,
                    config: DDPGConfig | None = None, *, policy_delay: int = 2, planned_updates: int | None = None,
                    **loss_kwargs: Any) -> DDPGUpdate:
    """TD3 (Fujimoto et al. 2018) with inverting gradients: twin critics, target-policy smoothing,
    the actor and targets updated every ``policy_delay`` steps (TD3's 2); same optimizer settings as DDPG.

    ``planned_updates``: the run's length, which ``compile=auto`` decides on.
    """
    config = config or DDPGConfig()
    loss = InvertingGradientTD3Loss(actor, critic, action_spec=action_spec, loss_function=config.loss_function,
                                    fast=config.fast_loss, **{"noise_share": config.target_noise_share, **loss_kwargs})
    loss.make_value_estimator(ValueEstimators.TD0, gamma=config.gamma)
    return DDPGUpdate(loss, actor_lr=config.actor_lr, critic_lr=config.critic_lr, tau=config.tau,
                      critic_weight_decay=config.critic_weight_decay, policy_delay=policy_delay,
                      lr_final_share=config.lr_final_share, hparams={"algorithm": "td3", "policy_delay": policy_delay, **_hparams(config)},
                      compile=config.compiles(planned_updates))
