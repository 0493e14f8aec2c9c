"""One off-policy trainer for every stage: TorchRL Collector + replay buffer + an injected update.

Used by the fixation stages (pixels, 3-D camera actions) and the touch stage (joint angles,
7-D arm actions). What differs between stages and algorithms comes in as objects: the env
factory, the actor, the update (:func:`make_ddpg_update` builds the paper's DDPG with inverting
gradients; any object with the :class:`Update` methods drops in, e.g. TD3), the exploration
module, the replay buffer, the :class:`Evaluation` that picks the best policy (a success rate
for touching, a negative pixel error for fixating), and callbacks on each collected batch
(stage 2 stores hand-eye samples there).

Reliability:
* a checkpoint every ``checkpoint_every_frames`` holds everything needed to continue
  (networks, target networks, optimizer, noise generator, replay buffer, frame/update counts,
  RNG states, eval history, extra state of callbacks); it is written atomically, so a run
  killed at any moment (even SIGKILL) restarted with the same command resumes from it and
  ends with the same total frames. The environment itself is not checkpointed: the resumed
  run starts a fresh episode (re-seeded from the frame count).
* a checkpoint made with another configuration is refused, naming what differs.
* a sampled batch or a loss with NaN/inf stops training with :class:`NonFiniteError` naming
  the update, the frame and the key, before any optimizer step (the last checkpoint stays good).
* periodic noise-free evaluation keeps the best policy so far (``best_policy.pt``) and logs a
  collapse indicator (``eval/drop_from_best``) with a warning on a large drop: DDPG on this
  task is known to reach 100 % and fall back to 0 %.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import random
import time
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type
from torchrl.objectives.utils import ValueEstimators

from stagewise_trl.artifacts import ArtifactError, atomic_write_text, load_artifact, save_artifact
from stagewise_trl.config import choice, param, require, to_dict
from stagewise_trl.exploration import NoisyActor, PerDimGaussianNoise
from stagewise_trl.objectives import FastSoftUpdate, InvertingGradientDDPGLoss, InvertingGradientTD3Loss
from stagewise_trl.objectives.inverting_ddpg import action_bounds
from stagewise_trl.objectives.whole_update import WholeDDPGStep

__all__ = ["TrainerConfig", "DDPGConfig", "OffPolicyTrainer", "Update", "DDPGUpdate", "Evaluation", "NonFiniteError",
           "find_nonfinite", "load_policy", "make_ddpg_update", "make_td3_update", "make_exploration",
           "make_replay_buffer"]

log = logging.getLogger("stagewise_trl.trainer")

# Fields a resumed run may change: how it is displayed, and total_frames (to train a finished run longer).
RESUMABLE_FIELDS = ("progress", "wandb_mode", "wandb_project", "wandb_group", "wandb_name", "log_every_frames",
                    "num_threads", "out_dir", "exp_name", "total_frames")


class NonFiniteError(RuntimeError):
    """A sampled batch or a loss holds NaN/inf; training stopped before the optimizer step."""


@dataclasses.dataclass
class TrainerConfig:
    """The off-policy loop: collection, replay, update schedule, evaluation cadence, checkpoints, logs.

    What is learned and how (loss, optimizer, exploration noise, evaluation metric, replay storage)
    is injected into :class:`OffPolicyTrainer`, so one trainer serves every stage and algorithm.
    """

    total_frames: int = param(40_000, "env steps in all, across resumes (our choice; paper P1: 4000 episodes x 100)")
    total_episodes: int = param(0, "also stop once this many training episodes have ended, checked after each batch "
                                   "(0: no limit; our choice: the paper counts episodes, and a touch ends early)")
    frames_per_batch: int = param(100, "frames collected between update phases (our choice: one episode)")
    init_random_frames: int = param(1_000, "uniformly random warm-up frames before the policy acts (our choice)")
    updates_per_frame: float = param(1.0, "gradient updates per collected frame, UTD (our choice, as DDPG)")
    batch_size: int = param(32, "minibatch size N_b (paper, Table I)")
    buffer_size: int = param(1_000_000, "capacity of the default replay buffer, in transitions (our choice, as "
                                        "Lillicrap et al.; pixel stages pass a smaller buffer)")
    eval_every_frames: int = param(5_000, "frames between noise-free evaluations (our choice)")
    eval_every_episodes: int = param(0, "if > 0: training episodes between evaluations instead of eval_every_frames "
                                        "(our choice: per-episode curves, as the paper's)")
    eval_episodes: int = param(10, "episodes per evaluation (our choice; paper test: 300 P1 / 1000 P2)")
    checkpoint_every_frames: int = param(10_000, "frames between checkpoints (our choice)")
    checkpoint_replay: bool = param(True, "store the replay buffer in checkpoints (our choice; for pixel stages it is "
                                          "GBs: off makes a resumed run refill the buffer from scratch)")
    log_every_frames: int = param(1_000, "frames between train/ log lines (our choice)")
    out_dir: str = param("runs/ddpg", "folder for checkpoint.pt, best_policy.pt, logs (our choice)")
    exp_name: str = param("ddpg", "logger experiment name (our choice)")
    wandb_mode: str = param("offline", "wandb: offline | online | disabled (our choice: offline, no account needed)")
    wandb_project: str = param("stagewise_trl", "wandb project (our choice)")
    wandb_group: str = param("", "wandb run group, e.g. one grid of runs (our choice: none)")
    wandb_name: str = param("", "wandb run name (our choice: empty = '<exp_name>/seed<seed>')")
    seed: int = param(0, "seed of torch/numpy/python RNGs and of the envs (our choice)")
    num_threads: int = param(1, "torch CPU threads; 0 keeps torch's default (our choice: 1, two spin-wait under load)")
    progress: bool = param(True, "tqdm progress bar (our choice)")

    def __post_init__(self) -> None:
        for name in ("total_frames", "frames_per_batch", "batch_size", "buffer_size", "eval_every_frames",
                     "checkpoint_every_frames", "log_every_frames"):
            require(getattr(self, name) > 0, f"{name} must be > 0, got {getattr(self, name)}")
        require(self.init_random_frames >= 0, "init_random_frames must be >= 0")
        require(self.num_threads >= 0, "num_threads must be >= 0")
        require(self.eval_episodes >= 0, "eval_episodes must be >= 0")
        require(self.total_episodes >= 0 and self.eval_every_episodes >= 0,
                f"total_episodes and eval_every_episodes must be >= 0, got {self.total_episodes}, "
                f"{self.eval_every_episodes}")
        for name in ("total_frames", "init_random_frames", "checkpoint_every_frames", "eval_every_frames"):
            require(getattr(self, name) % self.frames_per_batch == 0,
                    f"{name}={getattr(self, name)} must be a multiple of frames_per_batch={self.frames_per_batch}")
        require(self.updates_per_frame >= 0, "updates_per_frame must be >= 0")
        choice("wandb_mode", self.wandb_mode, ("offline", "online", "disabled"))


@dataclasses.dataclass
class DDPGConfig:
    """DDPG with inverting gradients (paper §III-E; Hausknecht & Stone 2016): the update's hyperparameters."""

    gamma: float = param(0.99, "discount (paper)")
    tau: float = param(0.001, "soft target update rate (our choice, as Lillicrap et al.)")
    actor_lr: float = param(1e-4, "actor Adam learning rate (our choice, as Lillicrap et al.)")
    critic_lr: float = param(1e-3, "critic Adam learning rate (our choice, as Lillicrap et al.)")
    critic_weight_decay: float = param(0.0, "critic L2 weight decay (our choice)")
    loss_function: str = param("l2", "critic TD loss: l2 | smooth_l1 | l1 (our choice)")
    fast_loss: bool = param(True, "lean tensor path in the loss (same numbers, ~1.5x faster updates; our choice)")
    compile: bool = param(False, "torch.compile the whole update: losses, gradients, Adam, soft targets (our "
                                 "choice: off; README, ddpg_speed: what it gains and costs); DDPG only")

    def __post_init__(self) -> None:
        require(0.0 < self.tau <= 1.0, f"tau must be in (0, 1], got {self.tau}")
        require(0.0 <= self.gamma <= 1.0, f"gamma must be in [0, 1], got {self.gamma}")
        require(self.actor_lr > 0 and self.critic_lr > 0, "learning rates must be > 0")
        require(self.critic_weight_decay >= 0, "critic_weight_decay must be >= 0")
        choice("loss_function", self.loss_function, ("l2", "smooth_l1", "l1"))
        require(self.fast_loss or not self.compile, "compile=True compiles the lean loss's update: it needs fast_loss=True")


def find_nonfinite(td: TensorDictBase) -> list[Any]:
    """Keys of floating-point leaves of ``td`` that hold NaN or inf."""
    bad = []
    for key, value in td.items(True, True):
        if torch.is_tensor(value) and value.is_floating_point() and not bool(torch.isfinite(value).all()):
            bad.append(key)
    return bad


class Update(Protocol):
    """What the trainer needs of an algorithm: one gradient update per call, checkpointable.

    ``__call__`` returns a mapping of tensors; its 0-dim entries are logged under ``train/`` and a
    ``pred_value`` entry is logged as ``train/q_mean``. ``hparams()`` enters the checkpoint's
    configuration, so a resume under other hyperparameters is refused.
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

    ``compile=True`` runs the whole update (losses, gradients, Adam, soft targets) as one
    ``torch.compile`` d function (:class:`~stagewise_trl.objectives.whole_update.WholeDDPGStep`):
    the same numbers up to float rounding, the same checkpoints; the first update pays the
    compilation (``compile_seconds``). DDPG's lean loss only. Where compilation fails: one
    ``RuntimeWarning`` and this eager update from then on (``compiled`` turns False).
    """

    def __init__(self, loss: Any, *, actor_lr: float, critic_lr: float, tau: float,
                 critic_weight_decay: float = 0.0, policy_delay: int = 1,
                 hparams: Mapping[str, Any] | None = None, compile: bool = False) -> None:
        if policy_delay < 1:
            raise ValueError(f"policy_delay must be >= 1, got {policy_delay}")
        if compile and (policy_delay != 1 or not isinstance(loss, InvertingGradientDDPGLoss) or loss.lean() is None):
            raise ValueError("compile=True is implemented for DDPG's lean loss (InvertingGradientDDPGLoss with "
                             "fast=True, TD(0), single-module actor and critic) with policy_delay=1 only; "
                             "set compile=False")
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
        self.policy_delay = int(policy_delay)
        self.count = 0
        self.whole_step = WholeDDPGStep(loss, self.optimizer, tau) if compile else None
        self.compile_seconds: float | None = None  # wall time of the compiling first update, once measured
        self._hparams = dict(hparams or {"actor_lr": actor_lr, "critic_lr": critic_lr, "tau": tau,
                                         "critic_weight_decay": critic_weight_decay, "policy_delay": policy_delay})

    @property
    def compiled(self) -> bool:
        """Whether updates run compiled (False when not asked for, or the compilation failed)."""
        return self.whole_step is not None

    def _compiled_call(self, batch: TensorDictBase, frame: int | None) -> TensorDictBase | None:
        """One compiled update; None when compilation failed (the caller runs the eager one)."""
        args = self.loss.lean_args(batch)
        if self.compile_seconds is None:  # the first call compiles: a failure changes nothing yet
            t0 = time.perf_counter()
            try:
                result = self.whole_step(*args)
            except Exception as err:  # noqa: BLE001 - any compiler failure: the eager update computes the same
                msg = f"torch.compile of the DDPG update failed ({type(err).__name__}: {err}); running it eagerly"
                log.warning(msg)
                warnings.warn(msg, RuntimeWarning, stacklevel=3)
                self.whole_step = None
                return None
            self.compile_seconds = time.perf_counter() - t0
            log.info("compiled the DDPG update in %.1f s", self.compile_seconds)
        else:
            result = self.whole_step(*args)
        out = self.loss.lean_output(batch, *result)
        self._check_finite(out, "loss_value", frame)  # a non-finite step left every tensor as it was
        self.count += 1
        return out

    def _check_finite(self, out: TensorDictBase, value_key: str, frame: int | None) -> None:
        if not bool(torch.isfinite(out[value_key] + out["loss_actor"])):
            which = [k for k in ("loss_actor", value_key) if not bool(torch.isfinite(out[k]))]
            raise NonFiniteError(f"non-finite loss {which} at update {self.count} (frame {frame}); "
                                 "stopped before the optimizer step")

    def __call__(self, batch: TensorDictBase, *, frame: int | None = None) -> TensorDictBase:
        if self.whole_step is not None and not (  # priority weights take the loss's TorchRL path
                self.loss.use_prioritized_weights and batch.get(self.loss.tensor_keys.priority_weight, None) is not None):
            out = self._compiled_call(batch, frame)
            if out is not None:
                return out
        out = self.loss(batch)
        value_key = "loss_qvalue" if "loss_qvalue" in out.keys() else "loss_value"
        actor_turn = self.count % self.policy_delay == 0
        total = out[value_key] + out["loss_actor"] if actor_turn else out[value_key]
        self._check_finite(out, value_key, frame)
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        self.optimizer.step()
        if actor_turn:
            self.target_updater.step()
        self.count += 1
        return out

    def hparams(self) -> dict:
        return dict(self._hparams)

    def state_dict(self) -> dict:
        return {"loss": self.loss.state_dict(), "optimizer": self.optimizer.state_dict(), "count": self.count}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.count = int(state["count"])
        if self.whole_step is not None:
            self.whole_step.invalidate()  # the optimizer's state tensors are new objects


def _hparams(config: DDPGConfig) -> dict:
    """The config a resumed run must match: compile changes how fast, not what is computed."""
    return {k: v for k, v in to_dict(config).items() if k != "compile"}


def make_ddpg_update(actor: TensorDictModule, critic: TensorDictModule, action_spec: Any,
                     config: DDPGConfig | None = None, **loss_kwargs: Any) -> DDPGUpdate:
    """DDPG + inverting gradients (bounds from ``action_spec``), TD(0) targets, as the paper trains."""
    config = config or DDPGConfig()
    loss = InvertingGradientDDPGLoss(actor, critic, action_spec=action_spec, loss_function=config.loss_function,
                                     fast=config.fast_loss, **loss_kwargs)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=config.gamma)
    return DDPGUpdate(loss, actor_lr=config.actor_lr, critic_lr=config.critic_lr, tau=config.tau,
                      critic_weight_decay=config.critic_weight_decay, hparams={"algorithm": "ddpg", **_hparams(config)},
                      compile=config.compile)


def make_td3_update(actor: TensorDictModule, critic: TensorDictModule, action_spec: Any,
                    config: DDPGConfig | None = None, *, policy_delay: int = 2, **loss_kwargs: Any) -> DDPGUpdate:
    """TD3 (Fujimoto et al. 2018) with inverting gradients: twin critics, target-policy smoothing,
    the actor and targets updated every ``policy_delay`` steps (TD3's 2); same optimizer settings as DDPG."""
    config = config or DDPGConfig()
    if config.compile:
        raise ValueError("compile=True is implemented for DDPG's lean loss only; TD3 runs eagerly: set compile=False")
    loss = InvertingGradientTD3Loss(actor, critic, action_spec=action_spec, loss_function=config.loss_function,
                                    **loss_kwargs)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=config.gamma)
    return DDPGUpdate(loss, actor_lr=config.actor_lr, critic_lr=config.critic_lr, tau=config.tau,
                      critic_weight_decay=config.critic_weight_decay, policy_delay=policy_delay,
                      hparams={"algorithm": "td3", "policy_delay": policy_delay, **_hparams(config)})


def make_exploration(action_spec: Any, sigma: float | Sequence[float], *, seed: int = 0) -> PerDimGaussianNoise:
    """Additive Gaussian noise, one value for every action dim or one per dim (clear error otherwise)."""
    sigma_t = torch.as_tensor(sigma, dtype=torch.float32).reshape(-1)
    low, _ = action_bounds(action_spec)
    dim = low.shape[-1]
    require(sigma_t.numel() in (1, dim),
            f"noise sigma has {sigma_t.numel()} values, the action has {dim} dims (give 1 or {dim})")
    require(bool(torch.all(sigma_t >= 0)) and bool(torch.isfinite(sigma_t).all()), "noise sigma must be finite, >= 0")
    return PerDimGaussianNoise(action_spec, sigma_t.expand(dim).clone(), seed=seed)


def make_replay_buffer(capacity: int, *, transform: Any = None, scratch_dir: str | Path | None = None
                       ) -> TensorDictReplayBuffer:
    """Uniform replay (as the paper): in RAM, or memory-mapped under ``scratch_dir`` (pixel stages)."""
    require(capacity > 0, f"replay capacity must be > 0, got {capacity}")
    storage = (LazyTensorStorage(capacity) if scratch_dir is None
               else LazyMemmapStorage(capacity, scratch_dir=str(scratch_dir), existsok=True))
    return TensorDictReplayBuffer(storage=storage, sampler=RandomSampler(), transform=transform)


class Evaluation(Protocol):
    """A noise-free evaluation that scores a policy; the trainer keeps the policy of the best ``score``.

    ``__call__`` returns metrics (logged under ``eval/``) holding ``score_name`` (higher is better:
    a success rate, a negative pixel error, ...). A score ``collapse_drop`` below the best warns.
    """

    score_name: str
    collapse_drop: float

    def __call__(self, policy: TensorDictModule, *, episodes: int, seed: int) -> dict[str, float]: ...
    def close(self) -> None: ...


def _rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def _set_rng_state(state: Mapping[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


class OffPolicyTrainer:
    """Train ``actor`` with an injected ``update`` on envs from ``env_fn``; resumable, evaluated, logged.

    Args:
        config: a :class:`TrainerConfig` (the loop's schedule, not the algorithm).
        env_fn: builds the training env (any TorchRL ``EnvBase``).
        actor: the TensorDictModule writing the action; it is what ``best_policy.pt`` saves.
        update: the algorithm (:class:`Update`), e.g. :func:`make_ddpg_update`; it owns the loss,
            optimizer and target networks, and its ``state_dict`` goes into checkpoints.
        exploration: TensorDictModule appended to the actor for collection (e.g.
            :func:`make_exploration`); off under ``ExplorationType.DETERMINISTIC``.
        replay_buffer: a TorchRL replay buffer (checkpointed through its public ``state_dict``);
            default :func:`make_replay_buffer` with ``config.buffer_size``.
        evaluation: an :class:`Evaluation` run every ``eval_every_frames``; it picks the best policy.
            ``None``: no periodic evaluation.
        on_batch: callables ``f(data)`` run on each collected batch (before it enters the
            buffer); a returned mapping is logged as metrics (``train/`` unless the name has a ``/``).
            A callable with ``state_dict``/``load_state_dict`` is also checkpointed.
        extra_state: more named objects with ``state_dict``/``load_state_dict`` saved in checkpoints.
        run_config: the caller's own configuration (env, stage...), checked on resume with the
            trainer's and the update's.
    """

    def __init__(self, config: TrainerConfig, env_fn: Callable[[], EnvBase], actor: TensorDictModule,
                 update: Update, *, exploration: TensorDictModule, replay_buffer: Any = None,
                 evaluation: Evaluation | None = None,
                 on_batch: Iterable[Callable[[TensorDictBase], Any]] = (),
                 extra_state: Mapping[str, Any] | None = None,
                 run_config: Mapping[str, Any] | None = None) -> None:
        self.config = config
        self.env_fn = env_fn
        self.actor = actor
        self.update = update
        self.evaluation = evaluation
        self.on_batch = list(on_batch)
        self.extra_state = dict(extra_state or {})
        for i, cb in enumerate(self.on_batch):
            if hasattr(cb, "state_dict") and hasattr(cb, "load_state_dict"):
                self.extra_state.setdefault(f"on_batch.{i}.{type(cb).__name__}", cb)
        self.out_dir = Path(config.out_dir)
        self.checkpoint_path = self.out_dir / "checkpoint.pt"
        self.best_policy_path = self.out_dir / "best_policy.pt"
        hparams = update.hparams() if hasattr(update, "hparams") else {"type": type(update).__name__}
        self.full_config = {"trainer": to_dict(config), "update": hparams, "run": dict(run_config or {})}
        # flat "trainer.batch_size"-style keys, so a mismatch names the exact field
        self._compare_config = {k: v for k, v in _flat(self.full_config, keep_lists=True).items()
                                if not (k.startswith("trainer.") and k[len("trainer."):] in RESUMABLE_FIELDS)}

        if config.num_threads > 0:
            torch.set_num_threads(config.num_threads)
        torch.manual_seed(config.seed)
        np.random.seed(config.seed)
        random.seed(config.seed)

        self.env = env_fn()
        self.exploration = exploration
        # collection/eval policy: actor then noise (one fused module when possible, same outputs)
        self.policy = (NoisyActor(actor, exploration) if NoisyActor.supports(actor, exploration)
                       else TensorDictSequential(actor, exploration))
        self.replay = replay_buffer if replay_buffer is not None else make_replay_buffer(config.buffer_size)

        self.frames = 0
        self.update_credit = 0.0
        self.episodes = 0
        self.eval_history: list[dict] = []
        self.best_score = -math.inf
        self.next_eval = config.eval_every_episodes or config.eval_every_frames  # episodes or frames (config)
        self.next_checkpoint = config.checkpoint_every_frames
        self.resumed_from: int | None = None
        self.loggers: list[Any] = []

    @property
    def score_name(self) -> str:
        return self.evaluation.score_name if self.evaluation is not None else "score"

    # -- checkpoints ----------------------------------------------------------------------
    def _payload(self) -> dict:
        return {
            "update": self.update.state_dict(),
            "exploration": self.exploration.state_dict(),
            "frames": self.frames, "update_credit": self.update_credit, "episodes": self.episodes,
            "eval_history": list(self.eval_history),
            "best_score": self.best_score, "next_eval": self.next_eval, "next_checkpoint": self.next_checkpoint,
            "replay": self.replay.state_dict() if self.config.checkpoint_replay else None,
            "rng": _rng_state(),
            "extra": {name: obj.state_dict() for name, obj in self.extra_state.items()},
        }

    def save_checkpoint(self) -> Path:
        return save_artifact(self.checkpoint_path, self._payload(), kind="checkpoint", config=self._compare_config)

    def load_checkpoint(self, path: str | Path | None = None) -> None:
        art = load_artifact(path or self.checkpoint_path, kind="checkpoint", expected_config=self._compare_config,
                            required=("update", "frames", "replay", "rng"))
        p = art["payload"]
        self.update.load_state_dict(p["update"])
        self.exploration.load_state_dict(p["exploration"])
        self.frames, self.update_credit, self.episodes = int(p["frames"]), float(p["update_credit"]), int(p["episodes"])
        self.eval_history, self.best_score = list(p["eval_history"]), float(p["best_score"])
        self.next_eval, self.next_checkpoint = int(p["next_eval"]), int(p["next_checkpoint"])
        if p["replay"] is not None:
            self.replay.load_state_dict(p["replay"])
        for name, obj in self.extra_state.items():
            if name not in p["extra"]:
                raise ArtifactError(f"checkpoint {self.checkpoint_path} has no state for {name!r}")
            obj.load_state_dict(p["extra"][name])
        _set_rng_state(p["rng"])
        self.resumed_from = self.frames

    # -- logging --------------------------------------------------------------------------
    def _open_loggers(self) -> None:
        from torchrl.record.loggers import CSVLogger

        cfg = self.config
        self.loggers = [CSVLogger(cfg.exp_name, log_dir=str(self.out_dir / "logs"))]
        if cfg.wandb_mode != "disabled":
            from torchrl.record.loggers import WandbLogger

            self.loggers.append(WandbLogger(cfg.wandb_name or f"{cfg.exp_name}/seed{cfg.seed}",
                                            offline=cfg.wandb_mode == "offline",
                                            save_dir=str(self.out_dir), project=cfg.wandb_project,
                                            group=cfg.wandb_group or None, log_env_packages=False,
                                            config=self.full_config))
        if self.resumed_from is None:
            for lg in self.loggers:
                lg.log_hparams(_flat(self.full_config))

    def _log(self, metrics: Mapping[str, float], step: int) -> None:
        for lg in self.loggers:
            for name, value in metrics.items():
                lg.log_scalar(name, float(value), step=step)

    def _close_loggers(self) -> None:
        for lg in self.loggers:
            exp = getattr(lg, "experiment", None)
            if hasattr(exp, "finish"):
                exp.finish()
        self.loggers = []

    # -- evaluation -----------------------------------------------------------------------
    def evaluate(self, episodes: int | None = None, seed: int | None = None) -> dict:
        """The injected evaluation of the current (noise-free) policy."""
        if self.evaluation is None:
            raise ValueError("this trainer has no evaluation (pass evaluation= to OffPolicyTrainer)")
        episodes = self.config.eval_episodes if episodes is None else episodes
        seed = self.config.seed + 1_000_003 * (1 + len(self.eval_history)) if seed is None else seed
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            return dict(self.evaluation(self.policy, episodes=episodes, seed=seed))

    def _run_eval(self) -> dict:
        res = self.evaluate()
        name = self.score_name
        if name not in res:
            raise KeyError(f"evaluation {type(self.evaluation).__name__} returned no {name!r}; got {sorted(res)}")
        score = float(res[name])
        if score > self.best_score:
            self.best_score = score
            save_artifact(self.best_policy_path, {"actor": self.actor.state_dict(), name: score,
                                                  "score_name": name, "frames": self.frames},
                          kind="policy", config=self.full_config)
        drop = self.best_score - score
        self.eval_history.append({"frames": self.frames, "episodes": self.episodes, **{k: float(v) for k, v in res.items()},
                                  "best": self.best_score})
        if drop >= self.evaluation.collapse_drop:
            msg = (f"eval {name} collapsed at frame {self.frames}: {score:.3g} vs best {self.best_score:.3g} "
                   f"(best policy kept in {self.best_policy_path})")
            log.warning(msg)
            warnings.warn(msg, RuntimeWarning, stacklevel=2)
        metrics = {f"eval/{k}": float(v) for k, v in res.items()}
        metrics.update({f"eval/best_{name}": self.best_score, "eval/drop_from_best": drop})
        self._log(metrics, self.frames)
        return metrics

    # -- training -------------------------------------------------------------------------
    def _sample_batches(self, n: int) -> list[TensorDictBase]:
        """``n`` minibatches from one ``sample()`` of n x batch_size transitions.

        Same distribution as n separate calls (uniform, with replacement, and nothing enters the
        buffer during an update phase), but one index/gather, one transform call and one
        finite check instead of n: replay sampling was the largest cost of the loop after the
        env step (~1 ms per minibatch).
        """
        b = self.config.batch_size
        big = self.replay.sample(batch_size=n * b)
        floats = [v for v in big.values(True, True) if torch.is_tensor(v) and v.is_floating_point()]
        if floats and not bool(torch.stack([torch.isfinite(v).all() for v in floats]).all()):
            keys = find_nonfinite(big)
            rows = torch.zeros(n * b, dtype=torch.bool)
            for k in keys:
                rows |= ~torch.isfinite(big.get(k)).reshape(n * b, -1).all(-1)
            first = int(rows.nonzero()[0, 0]) // b
            raise NonFiniteError(f"non-finite values in sampled batch at update {self.update.count + first} "
                                 f"(frame {self.frames}): keys {keys}; last good checkpoint: {self.checkpoint_path}")
        return list(big.reshape(n, b).unbind(0))

    @staticmethod
    def _update_metrics(out: Mapping[str, torch.Tensor]) -> dict[str, float]:
        metrics = {f"train/{k}": float(v.detach()) for k, v in out.items() if torch.is_tensor(v) and v.ndim == 0}
        if "pred_value" in out.keys():
            metrics["train/q_mean"] = float(out["pred_value"].mean())
        return metrics

    def _episodes_done(self) -> bool:
        return 0 < self.config.total_episodes <= self.episodes

    def train(self) -> dict:
        """Run (or resume) to ``config.total_frames`` (or ``total_episodes``); returns a summary (also in summary.json)."""
        cfg = self.config
        if self.checkpoint_path.exists():
            self.load_checkpoint()
            log.info("resumed from %s at frame %d", self.checkpoint_path, self.frames)
        remaining = 0 if self._episodes_done() else cfg.total_frames - self.frames
        self._open_loggers()
        self.env.set_seed(cfg.seed + self.frames)
        collector = None
        bar = None
        t_start = time.perf_counter()
        t_collect = t_update = 0.0
        frames_at_start, updates_at_start = self.frames, self.update.count
        last_log = self.frames
        try:
            if remaining > 0:
                collector = Collector(self.env, self.policy, frames_per_batch=cfg.frames_per_batch,
                                      total_frames=remaining,
                                      init_random_frames=max(0, cfg.init_random_frames - self.frames),
                                      exploration_type=ExplorationType.RANDOM,
                                      auto_register_policy_transforms=False)
                if cfg.progress:
                    from tqdm.auto import tqdm

                    bar = tqdm(total=cfg.total_frames, initial=self.frames, unit="frame", dynamic_ncols=True)
            t0 = time.perf_counter()
            metrics: dict[str, float] = {}
            for data in collector if collector is not None else ():
                data = data.reshape(-1)
                t_collect += time.perf_counter() - t0
                self.frames += data.numel()
                for cb in self.on_batch:
                    extra = cb(data)
                    if isinstance(extra, Mapping):
                        metrics.update({k if "/" in k else f"train/{k}": float(v) for k, v in extra.items()})
                self.episodes += int(data["next", "done"].sum())
                self.replay.extend(data)
                t1 = time.perf_counter()
                out = None
                if self.frames >= cfg.init_random_frames and len(self.replay) >= cfg.batch_size:
                    self.update_credit += cfg.updates_per_frame * data.numel()
                    n = int(self.update_credit)
                    self.update_credit -= n
                    if n > 0:
                        for batch in self._sample_batches(n):
                            out = self.update(batch, frame=self.frames)
                collector.update_policy_weights_()
                t_update += time.perf_counter() - t1
                if out is not None:
                    metrics.update(self._update_metrics(out))
                if self.frames - last_log >= cfg.log_every_frames or self.frames >= cfg.total_frames:
                    elapsed = time.perf_counter() - t_start
                    metrics.update({
                        "train/episodes": self.episodes,
                        "train/buffer_size": len(self.replay),
                        "time/frames_per_s": (self.frames - frames_at_start) / max(elapsed, 1e-9),
                        "time/updates_per_s": (self.update.count - updates_at_start) / max(t_update, 1e-9),
                        "time/collect_s": t_collect, "time/update_s": t_update, "time/elapsed_s": elapsed})
                    self._log(metrics, self.frames)
                    metrics = {}
                    last_log = self.frames
                clock = self.episodes if cfg.eval_every_episodes else self.frames
                if self.evaluation is not None and clock >= self.next_eval and cfg.eval_episodes > 0:
                    self._run_eval()
                    self.next_eval += cfg.eval_every_episodes or cfg.eval_every_frames
                finished = self.frames >= cfg.total_frames or self._episodes_done()
                if self.frames >= self.next_checkpoint or finished:
                    self.save_checkpoint()
                    self.next_checkpoint += cfg.checkpoint_every_frames
                if bar is not None:
                    bar.update(data.numel())
                    if self.eval_history:
                        bar.set_postfix(eval=f"{self.eval_history[-1][self.score_name]:.3g}",
                                        best=f"{self.best_score:.3g}")
                if finished:
                    break
                t0 = time.perf_counter()
        finally:
            if bar is not None:
                bar.close()
            if collector is not None:
                collector.shutdown()
            self._close_loggers()
        summary = {"frames": self.frames, "updates": self.update.count, "episodes": self.episodes,
                   "score_name": self.score_name, "best_score": self.best_score if self.eval_history else None,
                   "eval_history": self.eval_history, "resumed_from": self.resumed_from,
                   "checkpoint": str(self.checkpoint_path),
                   "best_policy": str(self.best_policy_path) if self.eval_history else None}
        summary.update({name: obj.summary() for name, obj in self.extra_state.items() if hasattr(obj, "summary")})
        atomic_write_text(self.out_dir / "summary.json", json.dumps(summary, indent=1))
        return summary

    def close(self) -> None:
        if not self.env.is_closed:
            self.env.close()
        if self.evaluation is not None:
            self.evaluation.close()


def _flat(d: Mapping[str, Any], prefix: str = "", keep_lists: bool = False) -> dict:
    out = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flat(v, name + ".", keep_lists))
        elif isinstance(v, (int, float, str, bool)) or v is None or (keep_lists and isinstance(v, (list, tuple))):
            out[name] = list(v) if isinstance(v, tuple) else v
        else:
            out[name] = str(v)
    return out


def load_policy(path: str | Path, actor: TensorDictModule) -> dict:
    """Load ``best_policy.pt`` into ``actor``; returns the artifact's payload (score, score_name, frames)."""
    art = load_artifact(path, kind="policy", required=("actor",))
    actor.load_state_dict(art["payload"]["actor"])
    return art["payload"]
