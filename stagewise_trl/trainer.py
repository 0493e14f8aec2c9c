"""One off-policy trainer for every stage: TorchRL Collector + replay buffer + an injected update.

Used by the fixation stages (pixels, 3-D camera actions) and the touch stage (joint angles,
7-D arm actions). What differs between stages and algorithms comes in as objects: the env
factory, the actor, the update (:func:`~stagewise_trl.objectives.update.make_ddpg_update` builds the
paper's DDPG with inverting gradients; any object with the
:class:`~stagewise_trl.objectives.update.Update` methods drops in, e.g. TD3), the exploration
module, the replay buffer, the :class:`~stagewise_trl.evaluation.Evaluation` that picks the best policy (a success rate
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
* what a resume must match is derived from the fields' marks (``stagewise_trl.config.result_key``):
  display, folders and threads may change, and ``total_frames`` (to train a finished run further).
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
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type

from stagewise_trl.artifacts import ArtifactError, atomic_write_text, load_artifact, save_artifact
from stagewise_trl.averaging import ParameterAverage
from stagewise_trl.config import choice, flat_dict, param, require, result_key, to_dict
from stagewise_trl.evaluation import Evaluation
from stagewise_trl.exploration import NoisyActor
from stagewise_trl.loggers import WANDB_MODES, RunLoggers
from stagewise_trl.objectives.update import Update
from stagewise_trl.replay import (
    find_nonfinite,
    load_replay_state,
    make_replay_buffer,
    replay_state,
    sample_minibatches,
)

__all__ = ["BEST_PICKS", "TrainerConfig", "OffPolicyTrainer", "Evaluation", "find_nonfinite", "load_policy",
           "make_replay_buffer", "resume_key"]

log = logging.getLogger("stagewise_trl.trainer")

BEST_PICKS = ("latest", "window_best")

@dataclasses.dataclass
class TrainerConfig:
    """The off-policy loop: collection, replay, update schedule, evaluation cadence, checkpoints, logs.

    What is learned and how (loss, optimizer, exploration noise, evaluation metric, replay storage)
    is injected into :class:`OffPolicyTrainer`, so one trainer serves every stage and algorithm.
    """

    total_frames: int = param(40_000, "env steps in all, across resumes (our choice; paper P1: 4000 episodes x 100)",
                              resume_may_change=True)  # a finished run may be trained further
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
    eval_after_frames: int = param(0, "no evaluation before this many frames (our choice: 0; a stage whose early "
                                      "policies are never its best skips their evaluations)", legacy=0)
    best_window: int = param(1, "evaluations averaged into the score the best policy is picked on (our choice: 1, "
                                "each alone; more tells policies apart beyond one evaluation's noise)", legacy=1)
    best_pick: str = param("latest", "the policy a new best score keeps: latest (the one just evaluated) | "
                                     "window_best (of the best_window evaluations behind the score, the policy whose "
                                     "own evaluation is highest, the latest among ties); the same at best_window=1 "
                                     "(our choice: latest)", legacy="latest")
    policy_average: float = param(0.0, "weight of each update in an exponential average of the actor's parameters, "
                                       "which is then the policy evaluated, picked as the best and saved as the "
                                       "last (our choice: 0, the actor itself; 1e-3 spans about 1000 updates)",
                                  legacy=0.0)
    checkpoint_every_frames: int = param(10_000, "frames between checkpoints (our choice)")
    checkpoint_replay: bool = param(True, "store the replay buffer in checkpoints (our choice; for pixel stages it is "
                                          "GBs: off makes a resumed run refill the buffer from scratch)")
    log_every_frames: int = param(1_000, "frames between train/ log lines (our choice)", affects_result=False)
    out_dir: str = param("runs/ddpg", "folder for checkpoint.pt, best_policy.pt, logs (our choice)",
                         affects_result=False)
    exp_name: str = param("ddpg", "logger experiment name (our choice)", affects_result=False)
    wandb_mode: str = param("offline", "wandb: offline | online | disabled (our choice: offline, no account needed)",
                            affects_result=False)
    wandb_project: str = param("stagewise_trl", "wandb project (our choice)", affects_result=False)
    wandb_entity: str = param("", "wandb entity: a user or team (our choice: empty = wandb's default)",
                              affects_result=False)
    wandb_group: str = param("", "wandb run group, e.g. one grid of runs (our choice: none)",
                             affects_result=False)
    wandb_name: str = param("", "wandb run name (our choice: empty = '<exp_name>/seed<seed>')",
                            affects_result=False)
    seed: int = param(0, "seed of torch/numpy/python RNGs and of the envs (our choice)")
    num_threads: int = param(1, "torch CPU threads; 0 keeps torch's default (our choice: 1, two spin-wait under "
                                "load)", affects_result=False)
    progress: bool = param(True, "tqdm progress bar (our choice)", affects_result=False)

    def __post_init__(self) -> None:
        for name in ("total_frames", "frames_per_batch", "batch_size", "buffer_size", "eval_every_frames",
                     "checkpoint_every_frames", "log_every_frames"):
            require(getattr(self, name) > 0, f"{name} must be > 0, got {getattr(self, name)}")
        require(self.init_random_frames >= 0, "init_random_frames must be >= 0")
        require(self.num_threads >= 0, "num_threads must be >= 0")
        require(self.eval_episodes >= 0, "eval_episodes must be >= 0")
        require(0 <= self.eval_after_frames <= self.total_frames,
                f"eval_after_frames={self.eval_after_frames} must lie in [0, total_frames={self.total_frames}]")
        require(self.best_window >= 1, f"best_window must be >= 1, got {self.best_window}")
        choice("best_pick", self.best_pick, BEST_PICKS)
        require(self.total_episodes >= 0 and self.eval_every_episodes >= 0,
                f"total_episodes and eval_every_episodes must be >= 0, got {self.total_episodes}, "
                f"{self.eval_every_episodes}")
        for name in ("total_frames", "init_random_frames", "checkpoint_every_frames", "eval_every_frames"):
            require(getattr(self, name) % self.frames_per_batch == 0,
                    f"{name}={getattr(self, name)} must be a multiple of frames_per_batch={self.frames_per_batch}")
        require(self.updates_per_frame >= 0, "updates_per_frame must be >= 0")
        require(0.0 <= self.policy_average < 1.0, f"policy_average must lie in [0, 1), got {self.policy_average}")
        choice("wandb_mode", self.wandb_mode, WANDB_MODES)


def _rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def _set_rng_state(state: Mapping[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


@dataclasses.dataclass
class _RunClock:
    """Counters and timers of one ``train()`` call (the rates it logs are of this call, not of resumes)."""

    frames: int  # frames and updates when the call began
    updates: int
    last_log: int  # the frame of the last train/ log line
    start: float = dataclasses.field(default_factory=time.perf_counter)
    collect_s: float = 0.0
    update_s: float = 0.0


class OffPolicyTrainer:
    """Train ``actor`` with an injected ``update`` on envs from ``env_fn``; resumable, evaluated, logged.

    Args:
        config: a :class:`TrainerConfig` (the loop's schedule, not the algorithm).
        env_fn: builds the training env (any TorchRL ``EnvBase``).
        actor: the TensorDictModule writing the action; it is what ``best_policy.pt`` saves.
        update: the algorithm (:class:`~stagewise_trl.objectives.update.Update`), e.g.
            :func:`~stagewise_trl.objectives.update.make_ddpg_update`; it owns the loss, optimizer and
            target networks, and its ``state_dict`` goes into checkpoints.
        exploration: TensorDictModule appended to the actor for collection (e.g.
            :func:`~stagewise_trl.exploration.make_exploration`); off under
            ``ExplorationType.DETERMINISTIC``.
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
        # the policy a run evaluates and keeps: the actor, or the average of its parameters
        self.average = ParameterAverage(actor, config.policy_average) if config.policy_average > 0 else None
        if self.average is not None:
            self.extra_state["policy_average"] = self.average
        for i, cb in enumerate(self.on_batch):
            if hasattr(cb, "state_dict") and hasattr(cb, "load_state_dict"):
                self.extra_state.setdefault(f"on_batch.{i}.{type(cb).__name__}", cb)
        self.out_dir = Path(config.out_dir)
        self.checkpoint_path = self.out_dir / "checkpoint.pt"
        self.best_policy_path = self.out_dir / "best_policy.pt"
        self.last_policy_path = self.out_dir / "last_policy.pt"
        hparams = update.hparams() if hasattr(update, "hparams") else {"type": type(update).__name__}
        self.full_config = {"trainer": to_dict(config), "update": hparams, "run": dict(run_config or {})}
        self._compare_config = resume_key(config, hparams, self.full_config["run"])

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
        # best_pick=window_best: (own score, frames, policy state) of the evaluations the next score averages
        self.window_policies: list[tuple[float, int, dict]] = []
        self.collapse_warned = False
        self.next_eval = config.eval_every_episodes or config.eval_every_frames  # episodes or frames (config)
        if not config.eval_every_episodes:  # the first evaluation on the schedule at or after eval_after_frames
            self.next_eval *= max(1, -(-config.eval_after_frames // config.eval_every_frames))
        self.next_checkpoint = config.checkpoint_every_frames
        self.resumed_from: int | None = None
        self.loggers = RunLoggers()

    @property
    def kept_actor(self) -> TensorDictModule:
        """The policy evaluated and saved as best and last: the actor, or its parameter average."""
        return self.actor if self.average is None else self.average.module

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
            "collapse_warned": self.collapse_warned, "window_policies": list(self.window_policies),
            "replay": replay_state(self.replay) if self.config.checkpoint_replay else None,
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
        self.collapse_warned = bool(p.get("collapse_warned", False))  # older checkpoints: not yet warned
        self.window_policies = list(p.get("window_policies", []))  # older checkpoints: best_pick=latest only
        self.next_eval, self.next_checkpoint = int(p["next_eval"]), int(p["next_checkpoint"])
        if p["replay"] is not None:
            load_replay_state(self.replay, p["replay"])
        for name, obj in self.extra_state.items():
            if name not in p["extra"]:
                raise ArtifactError(f"checkpoint {self.checkpoint_path} has no state for {name!r}")
            obj.load_state_dict(p["extra"][name])
        _set_rng_state(p["rng"])
        self.resumed_from = self.frames

    # -- logging --------------------------------------------------------------------------
    def _open_loggers(self) -> None:
        self.loggers = RunLoggers.open(self.config, self.full_config, new_run=self.resumed_from is None)

    # -- evaluation -----------------------------------------------------------------------
    def evaluate(self, episodes: int | None = None, seed: int | None = None) -> dict:
        """The injected evaluation of the current (noise-free) policy."""
        if self.evaluation is None:
            raise ValueError("this trainer has no evaluation (pass evaluation= to OffPolicyTrainer)")
        episodes = self.config.eval_episodes if episodes is None else episodes
        seed = self.config.seed + 1_000_003 * (1 + len(self.eval_history)) if seed is None else seed
        policy = self.policy if self.average is None else self.average.module  # noise-free either way
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            return dict(self.evaluation(policy, episodes=episodes, seed=seed))

    def _run_eval(self) -> dict:
        res = self.evaluate()
        name = self.score_name
        if name not in res:
            raise KeyError(f"evaluation {type(self.evaluation).__name__} returned no {name!r}; got {sorted(res)}")
        # the score the best policy is picked on: the mean of the last best_window evaluations
        window = [h[name] for h in self.eval_history[-(self.config.best_window - 1):]] \
            if self.config.best_window > 1 else []
        score = float(np.mean([*window, float(res[name])]))
        if self.config.best_pick == "window_best":
            state = {k: v.detach().clone() for k, v in self.kept_actor.state_dict().items()}
            entry = (float(res[name]), self.frames, state)
            self.window_policies = [*self.window_policies, entry][-self.config.best_window:]
        if score > self.best_score:
            self.best_score = score
            actor, frames = self._best_of_window()
            save_artifact(self.best_policy_path,
                          {"actor": actor, name: score, "score_name": name, "frames": frames},
                          kind="policy", config=self.full_config)
        drop = self.best_score - score
        self.eval_history.append({"frames": self.frames, "episodes": self.episodes, **{k: float(v) for k, v in res.items()},
                                  "score": score, "best": self.best_score})
        self._warn_if_collapsed(score, drop, episodes=self.config.eval_episodes * (len(window) + 1))
        metrics = {f"eval/{k}": float(v) for k, v in res.items()}
        metrics.update({f"eval/best_{name}": self.best_score, "eval/drop_from_best": drop, "eval/score": score})
        self.loggers.log(metrics, self.frames)
        return metrics

    def _best_of_window(self) -> tuple[dict, int]:
        """The policy a new best score keeps (``best_pick``) and the frames of its evaluation: with window_best, a
        window whose mean rose because a poor evaluation left it keeps its best member, not the latest."""
        if self.config.best_pick == "latest":
            return self.kept_actor.state_dict(), self.frames
        _, frames, state = max(reversed(self.window_policies), key=lambda entry: entry[0])  # ties: the latest
        return state, frames

    def _warn_if_collapsed(self, score: float, drop: float, *, episodes: int) -> None:
        """Warn once per run, when the score fell ``collapse_drop`` below the best and beyond twice the noise of
        the difference of two scores (a 20-episode success rate moves by ±0.1 between equal policies)."""
        noise_of = getattr(self.evaluation, "score_noise", None)
        noise = math.sqrt(2.0) * noise_of(self.best_score, episodes) if noise_of is not None else 0.0
        if self.collapse_warned or drop < self.evaluation.collapse_drop or drop <= 2.0 * noise:
            return
        self.collapse_warned = True
        msg = (f"eval {self.score_name} collapsed at frame {self.frames}: {score:.3g} vs best {self.best_score:.3g}, "
               f"beyond the evaluations' noise (±{noise:.2g}); best policy kept in {self.best_policy_path}")
        warnings.warn(msg, RuntimeWarning, stacklevel=3)

    # -- training -------------------------------------------------------------------------
    @property
    def _update_keys(self) -> list | None:
        """The entries the update reads (``Update.in_keys``), or None (it reads whatever a batch holds)."""
        return getattr(self.update, "in_keys", None)

    def _sample_batches(self, n: int) -> list[TensorDictBase]:
        return sample_minibatches(self.replay, n, self.config.batch_size, first_update=self.update.count,
                                  frame=self.frames, checkpoint=self.checkpoint_path, keys=self._update_keys)

    @staticmethod
    def _update_metrics(out: Mapping[str, torch.Tensor]) -> dict[str, float]:
        metrics = {f"train/{k}": float(v.detach()) for k, v in out.items() if torch.is_tensor(v) and v.ndim == 0}
        if "pred_value" in out.keys():
            metrics["train/q_mean"] = float(out["pred_value"].mean())
        return metrics

    def _episodes_done(self) -> bool:
        return 0 < self.config.total_episodes <= self.episodes

    def train(self, *, keep_loggers_open: bool = False) -> dict:
        """Run (or resume) to ``config.total_frames`` (or ``total_episodes``); returns a summary (also in summary.json).

        The loggers are finished at the end (a wandb run left open would swallow the process's next one);
        ``keep_loggers_open=True`` leaves them for the caller's results (``RunLoggers.summarize``,
        ``log_files``) until :meth:`close`.
        """
        cfg = self.config
        if self.checkpoint_path.exists():
            self.load_checkpoint()
            log.info("resumed from %s at frame %d", self.checkpoint_path, self.frames)
        remaining = 0 if self._episodes_done() else cfg.total_frames - self.frames
        self._open_loggers()
        self.env.set_seed(cfg.seed + self.frames)
        self._clock = _RunClock(frames=self.frames, updates=self.update.count, last_log=self.frames)
        collector = self._make_collector(remaining) if remaining > 0 else None
        bar = self._progress_bar() if collector is not None and cfg.progress else None
        try:
            metrics: dict[str, float] = {}
            t0 = time.perf_counter()
            for data in collector if collector is not None else ():
                data = data.reshape(-1)
                self._clock.collect_s += time.perf_counter() - t0
                metrics.update(self._receive(data))
                metrics.update(self._update_phase(data, collector))
                metrics = self._log_if_due(metrics)
                self._evaluate_if_due()
                finished = self.frames >= cfg.total_frames or self._episodes_done()
                self._checkpoint_if_due(finished)
                if bar is not None:
                    self._show_progress(bar, data.numel())
                if finished:
                    break
                t0 = time.perf_counter()
        finally:
            if bar is not None:
                bar.close()
            if collector is not None:
                collector.shutdown()
            if not keep_loggers_open:
                self.loggers.close()
        # the last policy beside the best one, for replays (recipes/play.py policy=last)
        save_artifact(self.last_policy_path, {"actor": self.kept_actor.state_dict(), "frames": self.frames},
                      kind="policy", config=self.full_config)
        return self._write_summary()

    # -- the loop's steps -------------------------------------------------------------------
    def _make_collector(self, remaining: int) -> Collector:
        cfg = self.config
        # the env's device named (not None): the collector then hands each step's data to the env as it is,
        # where a device-less carrier is copied at every step
        return Collector(self.env, self.policy, frames_per_batch=cfg.frames_per_batch, total_frames=remaining,
                         init_random_frames=max(0, cfg.init_random_frames - self.frames), device=self.env.device,
                         exploration_type=ExplorationType.RANDOM, auto_register_policy_transforms=False)

    def _receive(self, data: TensorDictBase) -> dict[str, float]:
        """Count a collected batch, run the ``on_batch`` hooks on it (their metrics), store what the update reads."""
        self.frames += data.numel()
        metrics: dict[str, float] = {}
        for cb in self.on_batch:
            extra = cb(data)
            if isinstance(extra, Mapping):
                metrics.update({k if "/" in k else f"train/{k}": float(v) for k, v in extra.items()})
        self.episodes += int(data["next", "done"].sum())
        # a write costs per entry, and a touch transition holds ~3x the entries its update reads; a replay
        # transform may compute what the update reads from any entry, so with one everything is stored (and a
        # buffer resumed from a checkpoint that stored everything keeps entries no update reads)
        keys = self._update_keys if len(self.replay.transform) == 0 else None
        self.replay.extend(data if keys is None else data.select(*keys, strict=False))
        return metrics

    def _update_phase(self, data: TensorDictBase, collector: Collector) -> dict[str, float]:
        """``updates_per_frame`` updates per collected frame (credit carried over), then new weights to the collector."""
        cfg = self.config
        t1 = time.perf_counter()
        out = None
        if self.frames >= cfg.init_random_frames and len(self.replay) >= cfg.batch_size:
            set_progress = getattr(self.update, "set_progress", None)  # an Update may decay its rates over the run
            if set_progress is not None:
                set_progress(self.episodes / cfg.total_episodes if cfg.total_episodes > 0
                             else self.frames / cfg.total_frames)
            self.update_credit += cfg.updates_per_frame * data.numel()
            n = int(self.update_credit)
            self.update_credit -= n
            if n > 0:
                for batch in self._sample_batches(n):
                    out = self.update(batch, frame=self.frames)
                if self.average is not None:
                    self.average.update(n)
        collector.update_policy_weights_()
        self._clock.update_s += time.perf_counter() - t1
        return self._update_metrics(out) if out is not None else {}

    @staticmethod
    def _due(now: int, at: int) -> bool:
        """The clocks' one rule: a periodic step is due once its counter reaches its next value."""
        return now >= at

    @staticmethod
    def _next_point(now: int, at: int, every: int) -> int:
        """The point of the schedule ``at + k * every`` after ``now`` (k >= 1): a batch that ends several
        episodes or frames at once may pass more than one point, and the step then runs once, not again."""
        return at + every * max(1, (now - at) // every + 1)

    def _log_if_due(self, metrics: dict[str, float]) -> dict[str, float]:
        """Log ``metrics`` with the loop's counters and timings when due; returns what is left to log."""
        cfg, clock = self.config, self._clock
        if not (self._due(self.frames, clock.last_log + cfg.log_every_frames) or self.frames >= cfg.total_frames):
            return metrics
        elapsed = time.perf_counter() - clock.start
        metrics.update({
            "train/episodes": self.episodes,
            "train/buffer_size": len(self.replay),
            "time/frames_per_s": (self.frames - clock.frames) / max(elapsed, 1e-9),
            "time/updates_per_s": (self.update.count - clock.updates) / max(clock.update_s, 1e-9),
            "time/collect_s": clock.collect_s, "time/update_s": clock.update_s, "time/elapsed_s": elapsed})
        self.loggers.log(metrics, self.frames)
        clock.last_log = self.frames
        return {}

    def _evaluate_if_due(self) -> None:
        cfg = self.config
        now = self.episodes if cfg.eval_every_episodes else self.frames
        if self.evaluation is not None and cfg.eval_episodes > 0 and self._due(now, self.next_eval):
            self._run_eval()
            self.next_eval = self._next_point(now, self.next_eval, cfg.eval_every_episodes or cfg.eval_every_frames)

    def _checkpoint_if_due(self, finished: bool) -> None:
        if self._due(self.frames, self.next_checkpoint) or finished:
            self.save_checkpoint()
            self.next_checkpoint = self._next_point(self.frames, self.next_checkpoint, self.config.checkpoint_every_frames)

    def _progress_bar(self):
        from tqdm.auto import tqdm

        if self.config.total_episodes:  # an episode budget (stage 3): count what ends the run
            return tqdm(total=self.config.total_episodes, initial=min(self.episodes, self.config.total_episodes),
                        unit="episode", dynamic_ncols=True)
        return tqdm(total=self.config.total_frames, initial=self.frames, unit="frame", dynamic_ncols=True)

    def _show_progress(self, bar, frames: int) -> None:
        done = min(self.episodes, self.config.total_episodes) if self.config.total_episodes else self.frames
        bar.update(done - bar.n)
        if self.eval_history:
            bar.set_postfix(eval=f"{self.eval_history[-1][self.score_name]:.3g}", best=f"{self.best_score:.3g}")

    def _write_summary(self) -> dict:
        summary = {"frames": self.frames, "updates": self.update.count, "episodes": self.episodes,
                   "score_name": self.score_name, "best_score": self.best_score if self.eval_history else None,
                   "eval_history": self.eval_history, "resumed_from": self.resumed_from,
                   "checkpoint": str(self.checkpoint_path),
                   "best_policy": str(self.best_policy_path) if self.eval_history else None}
        summary.update({name: obj.summary() for name, obj in self.extra_state.items() if hasattr(obj, "summary")})
        atomic_write_text(self.out_dir / "summary.json", json.dumps(summary, indent=1))
        return summary

    def close(self) -> None:
        self.loggers.close()
        if not self.env.is_closed:
            self.env.close()
        if self.evaluation is not None:
            self.evaluation.close()


def resume_key(config: TrainerConfig, update_hparams: Mapping[str, Any], run_config: Mapping[str, Any]) -> dict:
    """What a checkpoint must match to be resumed: flat "trainer.batch_size"-style keys, so a mismatch names
    the exact field; the trainer's fields by their marks (``config.result_key``)."""
    return flat_dict({"trainer": result_key(config, resumable=True), "update": dict(update_hparams),
                  "run": dict(run_config)}, keep_lists=True)


def load_policy(path: str | Path, actor: TensorDictModule) -> dict:
    """Load ``best_policy.pt`` into ``actor``; returns the artifact's payload (score, score_name, frames)."""
    art = load_artifact(path, kind="policy", required=("actor",))
    actor.load_state_dict(art["payload"]["actor"])
    return art["payload"]
