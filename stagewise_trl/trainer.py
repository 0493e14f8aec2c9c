"""One off-policy (DDPG) trainer for every stage: TorchRL Collector + replay buffer + loss.

Used by the fixation stages (pixels) and the touch stage (joint angles). What differs between
stages comes in as arguments: the env factory, the actor and critic, an exploration module,
callbacks on each collected batch (stage 2 stores hand-eye samples there), a replay-buffer
transform (reward relabelling at sample time) and a separate eval env factory.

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
import random
import time
import warnings
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type
from torchrl.objectives.utils import ValueEstimators

from stagewise_trl.artifacts import ArtifactError, atomic_write_text, load_artifact, save_artifact
from stagewise_trl.config import choice, param, require, to_dict
from stagewise_trl.exploration import NoisyActor, PerDimGaussianNoise
from stagewise_trl.objectives import FastSoftUpdate, InvertingGradientDDPGLoss

__all__ = ["TrainerConfig", "OffPolicyTrainer", "DDPGUpdate", "NonFiniteError", "find_nonfinite", "load_policy"]

log = logging.getLogger("stagewise_trl.trainer")

# Fields that change how a run is displayed, never what it computes: a resumed run may differ here.
COSMETIC_FIELDS = ("progress", "wandb_mode", "wandb_project", "log_every_frames", "num_threads", "out_dir", "exp_name")


class NonFiniteError(RuntimeError):
    """A sampled batch or a loss holds NaN/inf; training stopped before the optimizer step."""


@dataclasses.dataclass
class TrainerConfig:
    """Off-policy DDPG trainer (inverting gradients) on a TorchRL env."""

    total_frames: int = param(40_000, "env steps in all, across resumes (our choice; paper P1: 4000 episodes x 100)")
    frames_per_batch: int = param(100, "frames collected between update phases (our choice: one episode)")
    init_random_frames: int = param(1_000, "uniformly random warm-up frames before the policy acts (our choice)")
    updates_per_frame: float = param(1.0, "gradient updates per collected frame, UTD (our choice, as DDPG)")
    batch_size: int = param(32, "minibatch size N_b (paper, Table I)")
    buffer_size: int = param(1_000_000, "replay capacity in transitions (our choice, as Lillicrap et al.)")
    gamma: float = param(0.99, "discount (paper)")
    tau: float = param(0.001, "soft target update rate (our choice, as Lillicrap et al.)")
    actor_lr: float = param(1e-4, "actor Adam learning rate (our choice, as Lillicrap et al.)")
    critic_lr: float = param(1e-3, "critic Adam learning rate (our choice, as Lillicrap et al.)")
    critic_weight_decay: float = param(0.0, "critic L2 weight decay (our choice)")
    loss_function: str = param("l2", "critic TD loss: l2 | smooth_l1 | l1 (our choice)")
    noise_sigma: tuple[float, ...] = param(
        (0.01, 0.01, 0.01, 0.01, 0.04, 0.04, 0.04),
        "per-dim Gaussian exploration std, one value or one per action dim (paper: sigma_trans 0.01, "
        "sigma_rot 0.04; wrist = last 3 joints is our choice)")
    eval_every_frames: int = param(5_000, "frames between noise-free evaluations (our choice)")
    eval_episodes: int = param(10, "episodes per evaluation (our choice; paper test: 300 P1 / 1000 P2)")
    eval_max_steps: int = param(100, "step cap of an eval episode (paper: N_eps = 100)")
    success_key: str = param("palm_touch", "eval success: this key in 'next' true at any step ('a.b' nests; our choice)")
    collapse_drop: float = param(0.5, "warn when eval success falls this far below the best (our choice)")
    checkpoint_every_frames: int = param(10_000, "frames between checkpoints (our choice)")
    checkpoint_replay: bool = param(True, "store the replay buffer in checkpoints (our choice; for pixel stages it is "
                                          "GBs: off makes a resumed run refill the buffer from scratch)")
    log_every_frames: int = param(1_000, "frames between train/ log lines (our choice)")
    out_dir: str = param("runs/ddpg", "folder for checkpoint.pt, best_policy.pt, logs (our choice)")
    exp_name: str = param("ddpg", "logger experiment name (our choice)")
    wandb_mode: str = param("offline", "wandb: offline | online | disabled (our choice: offline, no account needed)")
    wandb_project: str = param("stagewise_trl", "wandb project (our choice)")
    seed: int = param(0, "seed of torch/numpy/python RNGs, envs and noise (our choice)")
    num_threads: int = param(1, "torch CPU threads; 0 keeps torch's default (our choice: 1, two spin-wait under load)")
    fast_loss: bool = param(True, "lean tensor path in the loss (same numbers, ~1.5x faster updates; our choice)")
    progress: bool = param(True, "tqdm progress bar (our choice)")

    def __post_init__(self) -> None:
        for name in ("total_frames", "frames_per_batch", "batch_size", "buffer_size", "eval_every_frames",
                     "checkpoint_every_frames", "eval_max_steps", "log_every_frames"):
            require(getattr(self, name) > 0, f"{name} must be > 0, got {getattr(self, name)}")
        require(self.init_random_frames >= 0, "init_random_frames must be >= 0")
        require(self.num_threads >= 0, "num_threads must be >= 0")
        require(self.eval_episodes >= 0, "eval_episodes must be >= 0")
        for name in ("total_frames", "init_random_frames", "checkpoint_every_frames", "eval_every_frames"):
            require(getattr(self, name) % self.frames_per_batch == 0,
                    f"{name}={getattr(self, name)} must be a multiple of frames_per_batch={self.frames_per_batch}")
        require(self.updates_per_frame >= 0, "updates_per_frame must be >= 0")
        require(0.0 < self.tau <= 1.0, f"tau must be in (0, 1], got {self.tau}")
        require(0.0 <= self.gamma <= 1.0, f"gamma must be in [0, 1], got {self.gamma}")
        require(self.actor_lr > 0 and self.critic_lr > 0, "learning rates must be > 0")
        require(len(self.noise_sigma) >= 1 and all(s >= 0 for s in self.noise_sigma), "noise_sigma must be >= 0")
        require(0.0 <= self.collapse_drop <= 1.0, "collapse_drop must be in [0, 1]")
        choice("loss_function", self.loss_function, ("l2", "smooth_l1", "l1"))
        choice("wandb_mode", self.wandb_mode, ("offline", "online", "disabled"))


def _key(text: str) -> Any:
    parts = tuple(text.split("."))
    return parts[0] if len(parts) == 1 else parts


def find_nonfinite(td: TensorDictBase) -> list[Any]:
    """Keys of floating-point leaves of ``td`` that hold NaN or inf."""
    bad = []
    for key, value in td.items(True, True):
        if torch.is_tensor(value) and value.is_floating_point() and not bool(torch.isfinite(value).all()):
            bad.append(key)
    return bad


class DDPGUpdate:
    """One DDPG update: loss forward, one backward of (actor + critic), one fused Adam step, soft targets.

    One optimizer with two parameter groups (actor lr, critic lr) and ``fused=True`` where the
    platform has it: measured faster than two default Adams for these small networks. Parameters
    shared by actor and critic (the fixation actor reads the critic's encoder) belong to the
    critic group only.
    """

    def __init__(self, loss: InvertingGradientDDPGLoss, *, actor_lr: float, critic_lr: float, tau: float,
                 critic_weight_decay: float = 0.0) -> None:
        self.loss = loss
        critic_params = list(loss.value_network.parameters())
        critic_ids = {id(p) for p in critic_params}
        actor_params = [p for p in loss.actor_network.parameters() if id(p) not in critic_ids]
        groups = [{"params": actor_params, "lr": actor_lr},
                  {"params": critic_params, "lr": critic_lr, "weight_decay": critic_weight_decay}]
        try:
            self.optimizer = torch.optim.Adam(groups, fused=True)
        except (RuntimeError, TypeError):  # fused Adam unsupported for this device/dtype
            self.optimizer = torch.optim.Adam(groups, foreach=True)
        self.target_updater = FastSoftUpdate(loss, tau=tau)
        self.count = 0

    def __call__(self, batch: TensorDictBase, *, frame: int | None = None) -> TensorDictBase:
        out = self.loss(batch)
        total = out["loss_actor"] + out["loss_value"]
        if not bool(torch.isfinite(total)):
            which = [k for k in ("loss_actor", "loss_value") if not bool(torch.isfinite(out[k]))]
            raise NonFiniteError(f"non-finite loss {which} at update {self.count} (frame {frame}); "
                                 "stopped before the optimizer step")
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        self.optimizer.step()
        self.target_updater.step()
        self.count += 1
        return out

    def state_dict(self) -> dict:
        return {"loss": self.loss.state_dict(), "optimizer": self.optimizer.state_dict(), "count": self.count}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.count = int(state["count"])


def _rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def _set_rng_state(state: Mapping[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


class OffPolicyTrainer:
    """Train ``actor``/``critic`` with DDPG + inverting gradients on envs from ``env_fn``.

    Args:
        config: a :class:`TrainerConfig`.
        env_fn: builds the training env (any TorchRL ``EnvBase``).
        actor: TensorDictModule writing the action (linear output); the collector uses it
            followed by ``exploration``.
        critic: ValueOperator reading the observation keys and the action.
        eval_env_fn: builds the evaluation env (defaults to ``env_fn``).
        exploration: TensorDictModule appended to the actor for collection; defaults to
            :class:`PerDimGaussianNoise` with ``config.noise_sigma``.
        on_batch: callables ``f(data)`` run on each collected batch (before it enters the
            buffer); a returned mapping is logged as metrics.
        replay_transform: a TorchRL transform applied at ``sample()`` (e.g. reward relabelling).
        extra_state: named objects with ``state_dict``/``load_state_dict`` saved in checkpoints
            (e.g. a callback's sample store), restored on resume.
        run_config: the caller's own configuration (env, stage...), checked on resume with the
            trainer's.
        loss_kwargs: extra keyword arguments to :class:`InvertingGradientDDPGLoss`.
    """

    def __init__(self, config: TrainerConfig, env_fn: Callable[[], EnvBase], actor: TensorDictModule,
                 critic: TensorDictModule, *, eval_env_fn: Callable[[], EnvBase] | None = None,
                 exploration: TensorDictModule | None = None,
                 on_batch: Iterable[Callable[[TensorDictBase], Any]] = (),
                 replay_transform: Any = None, extra_state: Mapping[str, Any] | None = None,
                 run_config: Mapping[str, Any] | None = None, loss_kwargs: Mapping[str, Any] | None = None) -> None:
        self.config = config
        self.env_fn = env_fn
        self.eval_env_fn = eval_env_fn or env_fn
        self.actor = actor
        self.critic = critic
        self.on_batch = list(on_batch)
        self.extra_state = dict(extra_state or {})
        self.out_dir = Path(config.out_dir)
        self.checkpoint_path = self.out_dir / "checkpoint.pt"
        self.best_policy_path = self.out_dir / "best_policy.pt"
        self.full_config = {"trainer": to_dict(config), "run": dict(run_config or {})}
        # flat "trainer.batch_size"-style keys, so a mismatch names the exact field
        self._compare_config = {k: v for k, v in _flat(self.full_config, keep_lists=True).items()
                                if not (k.startswith("trainer.") and k[len("trainer."):] in COSMETIC_FIELDS)}

        if config.num_threads > 0:
            torch.set_num_threads(config.num_threads)
        torch.manual_seed(config.seed)
        np.random.seed(config.seed)
        random.seed(config.seed)

        self.env = env_fn()
        self.action_spec = self.env.full_action_spec[self.env.action_key]
        if exploration is None:
            sigma = torch.tensor(config.noise_sigma, dtype=torch.float32)
            dim = self.action_spec.shape[-1]
            require(sigma.numel() in (1, dim),
                    f"noise_sigma has {sigma.numel()} values, the action has {dim} dims (give 1 or {dim})")
            exploration = PerDimGaussianNoise(self.action_spec, sigma.expand(dim).clone(), seed=config.seed + 1)
        self.exploration = exploration
        # collection/eval policy: actor then noise (one fused module when possible, same outputs)
        self.policy = (NoisyActor(actor, exploration) if NoisyActor.supports(actor, exploration)
                       else TensorDictSequential(actor, exploration))

        self.loss = InvertingGradientDDPGLoss(actor, critic, action_spec=self.action_spec,
                                              loss_function=config.loss_function, fast=config.fast_loss,
                                              **dict(loss_kwargs or {}))
        self.loss.make_value_estimator(ValueEstimators.TD0, gamma=config.gamma)
        self.update = DDPGUpdate(self.loss, actor_lr=config.actor_lr, critic_lr=config.critic_lr,
                                 tau=config.tau, critic_weight_decay=config.critic_weight_decay)
        self.replay = TensorDictReplayBuffer(storage=LazyTensorStorage(config.buffer_size), sampler=RandomSampler(),
                                             transform=replay_transform)  # batch size given per sample()
        self.success_key = _key(config.success_key)

        self.frames = 0
        self.update_credit = 0.0
        self.episodes = 0
        self.train_successes = 0
        self.eval_history: list[dict] = []
        self.best_success = -1.0
        self.next_eval = config.eval_every_frames
        self.next_checkpoint = config.checkpoint_every_frames
        self.resumed_from: int | None = None
        self.loggers: list[Any] = []
        self._window = [0, 0]  # episodes, successes since the last train/ log line
        self._eval_env: EnvBase | None = None

    # -- checkpoints ----------------------------------------------------------------------
    def _payload(self) -> dict:
        n = len(self.replay) if self.config.checkpoint_replay else 0
        return {
            "update": self.update.state_dict(),
            "exploration": self.exploration.state_dict(),
            "frames": self.frames, "update_credit": self.update_credit, "episodes": self.episodes,
            "train_successes": self.train_successes, "eval_history": list(self.eval_history),
            "best_success": self.best_success, "next_eval": self.next_eval, "next_checkpoint": self.next_checkpoint,
            "replay": {"data": self.replay.storage[:n].clone() if n else None,
                       "writer": self.replay._writer.state_dict()},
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
        self.train_successes = int(p["train_successes"])
        self.eval_history, self.best_success = list(p["eval_history"]), float(p["best_success"])
        self.next_eval, self.next_checkpoint = int(p["next_eval"]), int(p["next_checkpoint"])
        if p["replay"]["data"] is not None:
            self.replay.extend(p["replay"]["data"])
            self.replay._writer.load_state_dict(p["replay"]["writer"])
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

            self.loggers.append(WandbLogger(cfg.exp_name, offline=cfg.wandb_mode == "offline",
                                            save_dir=str(self.out_dir), project=cfg.wandb_project,
                                            log_env_packages=False, config=self.full_config))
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
        """Noise-free episodes; success = ``next[success_key]`` true at some step of the episode."""
        episodes = self.config.eval_episodes if episodes is None else episodes
        if self._eval_env is None:
            self._eval_env = self.eval_env_fn()
        env = self._eval_env
        env.set_seed(self.config.seed + 1_000_003 * (1 + len(self.eval_history)) if seed is None else seed)
        successes, lengths = [], []
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            while len(successes) < episodes:
                if env.batch_size.numel() <= 1 and len(env.batch_size) == 0:
                    roll = env.rollout(self.config.eval_max_steps, self.policy, break_when_any_done=True)
                    successes.append(bool(roll["next", self.success_key].any()))
                    lengths.append(roll.shape[-1])
                else:  # batched env: first episode of each sub-env
                    roll = env.rollout(self.config.eval_max_steps, self.policy, break_when_any_done=False)
                    roll = roll.reshape(-1, roll.shape[-1])
                    done = roll["next", "done"].squeeze(-1)
                    before_end = (done.cumsum(-1) - done.long()) == 0  # steps up to and including the first done
                    hit = roll["next", self.success_key].reshape(done.shape) & before_end
                    successes += hit.any(-1).tolist()
                    lengths += before_end.sum(-1).tolist()
        successes, lengths = successes[:episodes], lengths[:episodes]
        return {"success_rate": float(np.mean(successes)) if successes else 0.0,
                "episode_length": float(np.mean(lengths)) if lengths else 0.0}

    def _run_eval(self) -> dict:
        res = self.evaluate()
        rate = res["success_rate"]
        improved = rate > self.best_success
        if improved:
            self.best_success = rate
            save_artifact(self.best_policy_path, {"actor": self.actor.state_dict(), "success_rate": rate,
                                                  "frames": self.frames},
                          kind="policy", config=self.full_config)
        drop = self.best_success - rate
        self.eval_history.append({"frames": self.frames, "success_rate": rate, "best": self.best_success})
        if drop >= self.config.collapse_drop and self.best_success > 0:
            msg = (f"eval success collapsed at frame {self.frames}: {rate:.2f} vs best {self.best_success:.2f} "
                   f"(best policy kept in {self.best_policy_path})")
            log.warning(msg)
            warnings.warn(msg, RuntimeWarning, stacklevel=2)
        metrics = {"eval/success_rate": rate, "eval/best_success_rate": self.best_success,
                   "eval/drop_from_best": drop, "eval/episode_length": res["episode_length"]}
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

    def _count_episodes(self, data: TensorDictBase) -> None:
        done = data["next", "done"]
        n = int(done.sum())
        self.episodes += n
        self._window[0] += n
        if self.success_key in data["next"].keys(True):
            hits = int((data["next", self.success_key].reshape(done.shape) & done).sum())
            self.train_successes += hits
            self._window[1] += hits

    def train(self) -> dict:
        """Run (or resume) to ``config.total_frames``; returns a summary (also written to summary.json)."""
        cfg = self.config
        if self.checkpoint_path.exists():
            self.load_checkpoint()
            log.info("resumed from %s at frame %d", self.checkpoint_path, self.frames)
        remaining = cfg.total_frames - self.frames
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
                self._count_episodes(data)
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
                    metrics.update({"train/loss_actor": out["loss_actor"].item(),
                                    "train/loss_value": out["loss_value"].item(),
                                    "train/q_mean": out["pred_value"].mean().item()})
                if self.frames - last_log >= cfg.log_every_frames or self.frames >= cfg.total_frames:
                    elapsed = time.perf_counter() - t_start
                    metrics.update({
                        "train/episodes": self.episodes,
                        "train/success_count": self.train_successes,
                        "train/episode_success_rate": self._window[1] / max(self._window[0], 1),
                        "train/buffer_size": len(self.replay),
                        "time/frames_per_s": (self.frames - frames_at_start) / max(elapsed, 1e-9),
                        "time/updates_per_s": (self.update.count - updates_at_start) / max(t_update, 1e-9),
                        "time/collect_s": t_collect, "time/update_s": t_update, "time/elapsed_s": elapsed})
                    self._log(metrics, self.frames)
                    metrics = {}
                    self._window = [0, 0]
                    last_log = self.frames
                if self.frames >= self.next_eval and cfg.eval_episodes > 0:
                    self._run_eval()
                    self.next_eval += cfg.eval_every_frames
                if self.frames >= self.next_checkpoint or self.frames >= cfg.total_frames:
                    self.save_checkpoint()
                    self.next_checkpoint += cfg.checkpoint_every_frames
                if bar is not None:
                    bar.update(data.numel())
                    if self.eval_history:
                        bar.set_postfix(eval=f"{self.eval_history[-1]['success_rate']:.2f}",
                                        best=f"{max(self.best_success, 0):.2f}")
                t0 = time.perf_counter()
        finally:
            if bar is not None:
                bar.close()
            if collector is not None:
                collector.shutdown()
            self._close_loggers()
        summary = {"frames": self.frames, "updates": self.update.count, "episodes": self.episodes,
                   "train_successes": self.train_successes, "best_success_rate": self.best_success,
                   "eval_history": self.eval_history, "resumed_from": self.resumed_from,
                   "checkpoint": str(self.checkpoint_path), "best_policy": str(self.best_policy_path)}
        atomic_write_text(self.out_dir / "summary.json", json.dumps(summary, indent=1))
        return summary

    def close(self) -> None:
        for env in (self.env, self._eval_env):
            if env is not None and not env.is_closed:
                env.close()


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
    """Load ``best_policy.pt`` into ``actor``; returns the artifact's payload (success_rate, frames)."""
    art = load_artifact(path, kind="policy", required=("actor",))
    actor.load_state_dict(art["payload"]["actor"])
    return art["payload"]
