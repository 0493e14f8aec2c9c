"""Evaluation: episode success, training-time success counts, and scoring against simulator truths.

The noise-free evaluations here are what :class:`~stagewise_trl.trainer.OffPolicyTrainer` calls to
pick its best policy. Scores that read the envs' ``privileged`` data are for evaluation and
baselines only; nothing of the weakly supervised pipeline reads them.
"""

from __future__ import annotations

import collections
import math
import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.envs import EnvBase

from stagewise_trl.checks import check_choice, check_real
from stagewise_trl.exploration import is_plain_actor
from stagewise_trl.tasks.scene import CAMERAS
from stagewise_trl.transforms import DifferenceDetector
from stagewise_trl.transforms._offline import require_keys


class Evaluation(Protocol):
    """A noise-free evaluation that scores a policy; the trainer keeps the policy of the best ``score``.

    ``__call__`` returns metrics (logged under ``eval/``) holding ``score_name`` (higher is better:
    a success rate, a negative pixel error, ...). A score ``collapse_drop`` below the best warns, once,
    and only where the drop is beyond :meth:`score_noise` (an evaluation may leave it out: no noise).
    """

    score_name: str
    collapse_drop: float

    def score_noise(self, score: float, episodes: int) -> float:
        """The standard deviation of ``score`` measured on ``episodes`` episodes."""
        ...

    def __call__(self, policy: TensorDictModule, *, episodes: int, seed: int) -> dict[str, float]: ...
    def close(self) -> None: ...


def score_detector(detector, data: TensorDictBase, target: str, min_confidence: float = 0.5) -> dict:
    """Pixel error of ``detector`` on a flat batch of observations against ``privileged/<target>_px_*``.

    Error statistics are over the camera views where the target is visible (low-confidence ones
    included); hidden or out-of-view views are counted apart, with how often they were called sure.
    """
    t0 = time.perf_counter()
    out = detector(data.clone())
    dt = time.perf_counter() - t0
    errs, vis_all, conf_all = [], [], []
    for i, c in enumerate(CAMERAS):
        errs.append((out[detector.position_keys[i]] - data["privileged", f"{target}_px_{c}"]).norm(dim=-1))
        vis_all.append(data["privileged", f"{target}_visible_{c}"].squeeze(-1))
        conf_all.append(out[detector.confidence_keys[i]].squeeze(-1))
    err, vis, conf = torch.cat(errs), torch.cat(vis_all), torch.cat(conf_all)
    e = err[vis]
    sure = conf >= min_confidence
    return {
        "scenes": data.shape[0], "views": err.numel(), "visible_views": int(vis.sum()),
        "hidden_views": int((~vis).sum()),
        "median": float(e.median()) if e.numel() else float("nan"),
        "p90": float(e.quantile(0.9)) if e.numel() else float("nan"),
        "within_2px": float((e <= 2).float().mean()) if e.numel() else float("nan"),
        "visible_unsure": float((~sure[vis]).float().mean()) if vis.any() else float("nan"),
        "visible_sure_median": float(err[vis & sure].median()) if (vis & sure).any() else float("nan"),
        "hidden_sure": float(sure[~vis].float().mean()) if (~vis).any() else float("nan"),
        "images": 2 * data.shape[0] * (2 if isinstance(detector, DifferenceDetector) else 1), "seconds": dt,
    }


def nested_key(text: str | tuple) -> Any:
    """``"a.b"`` -> ``("a", "b")`` (a TensorDict nested key); a plain name or tuple unchanged."""
    if isinstance(text, tuple):
        return text
    parts = tuple(text.split("."))
    return parts[0] if len(parts) == 1 else parts


def first_episode_steps(env: EnvBase, policy: Callable, max_steps: int, *, stop_after: int | None = None):
    """One rollout of a batched env, step by step, as ``env.rollout(max_steps, policy, break_when_any_done=False)``
    takes it (the same reset and auto-resets, so the same draws and the same episodes), without stacking the steps.

    Yields each step's ``next`` entries and the mask of the envs still in their first episode at that step (the
    step that ends it included). Every step is taken even after every first episode has ended: the later
    episodes' resets draw from the envs' random streams, which the next rollout's episodes continue from.
    ``stop_after=k`` ends the rollout once the first ``k`` envs' first episodes have ended: for the last rollout
    before the env is reseeded or closed, whose later draws no episode reads (the same counts, fewer steps).
    A plain actor (:func:`~stagewise_trl.exploration.is_plain_actor`) is called on tensors.
    """
    if is_plain_actor(policy):
        module, in_keys, out_key = policy.module, list(policy.in_keys), policy.out_keys[0]

        def act(td: TensorDictBase) -> None:
            td.set(out_key, module(*[td.get(k) for k in in_keys]))
    else:
        def act(td: TensorDictBase) -> None:
            td.update(policy(td))  # as rollout does: a policy may return a new tensordict
    n = env.batch_size.numel()
    td = env.reset()
    in_first = torch.ones(n, dtype=torch.bool)
    for step in range(max_steps):
        with torch.no_grad():  # entered and left within the step: a suspended generator leaves grad mode alone
            act(td)
            if step == max_steps - 1:
                nxt = env.step(td).get("next")  # rollout's last step: no reset after it
            else:
                out, td = env.step_and_maybe_reset(td)
                nxt = out.get("next")
        yield nxt, in_first
        in_first = in_first & ~nxt.get("done").reshape(n)
        if stop_after is not None and not in_first[:stop_after].any():
            return


class EpisodeSuccess:
    """Noise-free episodes scored by ``next[success_key]`` true at any step (e.g. a palm touch).

    The policy is run as given (the trainer runs it under ``ExplorationType.DETERMINISTIC``). On a
    batched env each sub-env contributes its first episode of each rollout.

    Args:
        env_fn: builds the evaluation env (built once, on the first call).
        success_key: the success flag (``"a.b"`` nests).
        max_steps: step cap of an episode (paper: N_eps = 100 for touching).
        collapse_drop: the trainer warns when the success rate falls this far below the best (our choice).
    """

    score_name = "success_rate"

    def __init__(self, env_fn: Callable[[], EnvBase], success_key: str = "palm_touch", max_steps: int = 100,
                 collapse_drop: float = 0.5) -> None:
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        if not 0.0 < collapse_drop <= 1.0:
            raise ValueError(f"collapse_drop must lie in (0, 1], got {collapse_drop}")
        self.env_fn = env_fn
        self.success_key = nested_key(success_key)
        self.max_steps = int(max_steps)
        self.collapse_drop = float(collapse_drop)
        self._env: EnvBase | None = None

    @staticmethod
    def score_noise(score: float, episodes: int) -> float:
        """A success rate's binomial standard deviation: √(p(1−p)/n) (20 episodes at p = 0.5: 0.11)."""
        p = min(max(score, 0.0), 1.0)
        return math.sqrt(p * (1.0 - p) / max(episodes, 1))

    def __call__(self, policy, *, episodes: int, seed: int) -> dict[str, float]:
        if self._env is None:
            self._env = self.env_fn()
        env = self._env
        env.set_seed(seed)
        successes: list[bool] = []
        lengths: list[int] = []
        with torch.no_grad():
            while len(successes) < episodes:
                if env.batch_size.numel() <= 1 and len(env.batch_size) == 0:
                    roll = env.rollout(self.max_steps, policy, break_when_any_done=True)
                    successes.append(bool(roll["next", self.success_key].any()))
                    lengths.append(roll.shape[-1])
                else:
                    hit = torch.zeros(env.batch_size.numel(), dtype=torch.bool)
                    length = torch.zeros(env.batch_size.numel(), dtype=torch.long)
                    left = episodes - len(successes)  # the env is reseeded at the next call: its last rollout
                    last = left if left <= len(hit) else None  # stops with the episodes it counts
                    for nxt, in_first in first_episode_steps(env, policy, self.max_steps, stop_after=last):
                        hit = in_first & nxt.get(self.success_key).reshape(in_first.shape) | hit
                        length = length + in_first
                    successes += hit.tolist()
                    lengths += length.tolist()
        successes, lengths = successes[:episodes], lengths[:episodes]
        return {"success_rate": float(np.mean(successes)) if successes else 0.0,
                "episode_length": float(np.mean(lengths)) if lengths else 0.0}

    def close(self) -> None:
        if self._env is not None and not self._env.is_closed:
            self._env.close()
        self._env = None


SCORE_STATISTICS = ("median", "mean")


class FixationError:
    """Noise-free fixation episodes scored by the final pixel error of the target, per camera.

    The error is the distance of the privileged (true) projection ``privileged/<target>_px_<cam>``
    from the image centre after the episode's last step; a target out of view counts as the
    largest distance in the image (d_max, the centre-to-corner distance). Score: minus the median
    over episodes of the two cameras' mean error (higher is better), so the trainer keeps the
    policy that fixates best. Also reported: median and p90 per camera, and the share of episodes
    ending with both cameras within ``within_px`` (our choice: 2 px), and the mean error.
    ``statistic="mean"`` scores by the mean over episodes instead: a policy that loses the target
    in a few scenes (each counted as d_max) then scores worse, which the median ignores.

    Args:
        env_fn: builds the evaluation env (a fixation task: head actions, privileged projections).
        target: ``"object"`` (stage 1) or ``"hand"`` (stage 2).
        max_steps: steps per episode (our choice: the task's episode length).
        collapse_drop: warn when the score falls this many pixels below the best (our choice: 5).
        image_size: the rendered camera size the privileged projections refer to (default: the
            size of the ``pixels_left`` the policy sees).
        statistic: ``"median"`` or ``"mean"`` over episodes, for the score.
        confidence_keys: the detector confidences the env writes (a detector among its transforms), or
            None. With them each episode is marked *sure* when the detector's first-frame confidence
            reaches ``min_confidence`` in a camera (the fixation reward's own threshold), and the summary
            adds the errors over the sure episodes: where the detector gives the policy nothing to fixate,
            no policy trained on its reward can be expected to (``benchmarks/RESULTS.md``).
    """

    score_name = "neg_fixation_error_px"

    def __init__(self, env_fn: Callable[[], EnvBase], target: str = "object", max_steps: int = 30,
                 within_px: float = 2.0, collapse_drop: float = 5.0, image_size: int | None = None,
                 statistic: str = "median", confidence_keys: Sequence[str] | None = None,
                 min_confidence: float = 0.5) -> None:
        if target not in ("object", "hand"):
            raise ValueError(f"unknown target {target!r}; valid: 'object', 'hand'")
        self.statistic = check_choice("statistic", statistic, SCORE_STATISTICS)
        if max_steps < 1 or within_px <= 0 or collapse_drop <= 0:
            raise ValueError("max_steps must be >= 1, within_px and collapse_drop > 0")
        self.confidence_keys = None if confidence_keys is None else list(confidence_keys)
        self.min_confidence = check_real("min_confidence", min_confidence, ge=0.0, le=1.0)
        self.env_fn, self.target = env_fn, target
        self.max_steps, self.within_px, self.collapse_drop = int(max_steps), float(within_px), float(collapse_drop)
        # the rendered camera size, which the privileged projections refer to (the policy may see
        # downsampled images): None reads it from the env's pixels
        self.image_size = image_size
        self._env: EnvBase | None = None

    def final_errors(self, policy, *, episodes: int, seed: int, finish=None) -> dict[str, torch.Tensor]:
        """Per camera, the final (and initial) pixel errors of ``episodes`` episodes (policy None: no move).

        ``finish(env, roll)``: what comes after the policy's ``max_steps`` in the same episodes (e.g. the
        detector servo of ``stages.qfix``), returning the state whose errors count as final (the env's
        episodes must be long enough for it)."""
        if self._env is None:
            self._env = self.env_fn()
        env = self._env
        env.set_seed(seed)
        first: dict[str, list] = {c: [] for c in CAMERAS}
        last: dict[str, list] = {c: [] for c in CAMERAS}
        lost: list[torch.Tensor] = []
        sure: list[torch.Tensor] = []
        size = None
        done_episodes = 0  # each rollout adds one episode per sub-env, not one
        with torch.no_grad():
            while done_episodes < episodes:
                roll = env.rollout(self.max_steps, policy, break_when_any_done=False)
                roll = roll.reshape(-1, roll.shape[-1])
                done_episodes += roll.shape[0]
                size = ((self.image_size, self.image_size) if self.image_size is not None
                        else roll["pixels_left"].shape[-3:-1])
                out_of_view = torch.zeros(roll.shape[0], dtype=torch.bool)
                final = roll[:, -1]["next"] if finish is None else finish(env, roll).reshape(roll.shape[0])
                for c in CAMERAS:
                    start, _ = _error_px(roll[:, 0]["privileged"], self.target, c, size)
                    end, seen = _error_px(final["privileged"], self.target, c, size)
                    first[c].append(start)
                    last[c].append(end)
                    out_of_view |= ~seen
                lost.append(out_of_view)
                if self.confidence_keys is not None:
                    require_keys(roll[:, 0], self.confidence_keys, "FixationError (its env's detector)")
                    start_conf = torch.cat([roll[:, 0].get(k).reshape(roll.shape[0], -1) for k in self.confidence_keys], -1)
                    sure.append(start_conf.ge(self.min_confidence).any(-1))
        out = {**{f"initial_{c}": torch.cat(first[c])[:episodes] for c in CAMERAS},
               **{f"final_{c}": torch.cat(last[c])[:episodes] for c in CAMERAS},
               "final_lost": torch.cat(lost)[:episodes]}
        if sure:
            out["initial_sure"] = torch.cat(sure)[:episodes]
        return out

    def __call__(self, policy, *, episodes: int, seed: int) -> dict[str, float]:
        errors = self.final_errors(policy, episodes=episodes, seed=seed)
        return fixation_summary(errors, self.within_px, self.statistic)

    def close(self) -> None:
        if self._env is not None and not self._env.is_closed:
            self._env.close()
        self._env = None


def _error_px(privileged: TensorDictBase, target: str, camera: str, size) -> tuple[torch.Tensor, torch.Tensor]:
    """Distance (px) of the target to the image centre, the half diagonal where it is out of view; and in view."""
    h, w = int(size[0]), int(size[1])
    centre = torch.tensor([(w - 1) / 2.0, (h - 1) / 2.0])
    d_max = float(centre.norm())
    px = privileged[f"{target}_px_{camera}"]
    err = (px - centre).norm(dim=-1)
    inside = (px[..., 0] >= -0.5) & (px[..., 0] <= w - 0.5) & (px[..., 1] >= -0.5) & (px[..., 1] <= h - 0.5)
    return torch.where(inside, err, torch.full_like(err, d_max)), inside


def fixation_summary(errors: dict[str, torch.Tensor], within_px: float = 2.0,
                     statistic: str = "median") -> dict[str, float]:
    """Median/p90 per camera (final and initial), the share within ``within_px`` in both, the mean
    final error, the share of episodes that lost the target (``lost_share``: it ended out of view in a
    camera; when ``errors`` has ``final_lost``), and the score: minus the ``statistic`` (median | mean) over episodes of the cameras' mean."""
    out: dict[str, float] = {}
    for when in ("final", "initial"):
        for c in CAMERAS:
            e = errors[f"{when}_{c}"]
            out[f"{when}_median_px_{c}"] = float(e.median())
            out[f"{when}_p90_px_{c}"] = float(e.quantile(0.9))
    both = torch.stack([errors[f"final_{c}"] for c in CAMERAS])
    out["within_2px_both" if within_px == 2.0 else f"within_{within_px:g}px_both"] = float(
        (both <= within_px).all(0).float().mean())
    per_episode = both.mean(0)  # the two cameras' mean error of each episode
    out["final_mean_px"] = float(per_episode.mean())
    if "final_lost" in errors:  # the target ended out of view in a camera
        out["lost_share"] = float(errors["final_lost"].float().mean())
    if "initial_sure" in errors:  # the same errors over the episodes whose detector was sure at the start
        sure = errors["initial_sure"]
        out["sure_share"] = float(sure.float().mean())
        if bool(sure.any()):
            for c in CAMERAS:
                e = errors[f"final_{c}"][sure]
                out[f"sure_final_median_px_{c}"] = float(e.median())
                out[f"sure_final_p90_px_{c}"] = float(e.quantile(0.9))
            if "final_lost" in errors:
                out["sure_lost_share"] = float(errors["final_lost"][sure].float().mean())
    median = check_choice("statistic", statistic, SCORE_STATISTICS) == "median"
    out["neg_fixation_error_px"] = -float(per_episode.median() if median else per_episode.mean())
    return out


class TrainSuccessCounter:
    """Training-episode successes, for the trainer's ``on_batch``: counts and the sliding-window rate.

    The paper's learning curve is the touching frequency over the training episodes; here over the
    last ``window`` finished episodes (our choice: 50). A success is ``next[success_key]`` true on the
    episode's last step (the touch ends the episode). Checkpointed with the trainer.
    """

    def __init__(self, success_key: str = "palm_touch", window: int = 50) -> None:
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self.success_key = nested_key(success_key)
        self.window = int(window)
        self.episodes = 0
        self.successes = 0
        self.recent: collections.deque[bool] = collections.deque(maxlen=self.window)
        self.history: list[bool] = []  # every finished episode's success, for the learning curve

    def __call__(self, data: TensorDictBase) -> dict[str, float]:
        done = data["next", "done"].reshape(-1)
        if self.success_key not in data["next"].keys(True):
            raise KeyError(f"TrainSuccessCounter: no {self.success_key!r} under 'next'; "
                           f"keys: {sorted(map(str, data['next'].keys(True, True)))}")
        hit = data["next", self.success_key].reshape(-1) & done
        for h in hit[done].tolist():
            self.recent.append(bool(h))
            self.history.append(bool(h))
        self.episodes += int(done.sum())
        self.successes += int(hit.sum())
        rate = float(np.mean(self.recent)) if self.recent else 0.0
        return {"train/success_count": self.successes, f"train/success_rate_last{self.window}": rate}

    def summary(self) -> dict[str, float]:
        return {"episodes": self.episodes, "successes": self.successes,
                "success_rate_window": float(np.mean(self.recent)) if self.recent else 0.0}

    def state_dict(self) -> dict:
        return {"episodes": self.episodes, "successes": self.successes, "recent": list(self.recent),
                "history": list(self.history)}

    def load_state_dict(self, state: dict) -> None:
        self.episodes, self.successes = int(state["episodes"]), int(state["successes"])
        self.recent = collections.deque(state["recent"], maxlen=self.window)
        self.history = list(state["history"])

    def curve(self) -> list[float]:
        """The touching frequency over the last ``window`` episodes, after each episode (the paper's curve)."""
        hits = np.asarray(self.history, dtype=float)
        if hits.size == 0:
            return []
        csum = np.concatenate([[0.0], np.cumsum(hits)])
        idx = np.arange(1, hits.size + 1)
        start = np.maximum(0, idx - self.window)
        return ((csum[idx] - csum[start]) / (idx - start)).tolist()


@torch.no_grad()
def touch_test(policy, env_fn: Callable[[], EnvBase], *, episodes: int, seed: int, max_steps: int = 100,
               success_key: str = "palm_touch", progress: str | None = None) -> dict[str, float]:
    """Test episodes of a touch policy (run as given; wrap in DETERMINISTIC for noise-free tests).

    Per episode (the first of each robot in a rollout): success = ``success_key`` (the palm touch, or
    ``palm_touch_strict`` for the strict event) at some step; of the touches, the share with the palm
    facing the ball (``privileged/palm_facing_object`` at the touch step) and the share that were
    strict touches (pad contact normal within 45° of the pad's); and the share of episodes in which
    another link touched the ball. The failed episodes are split by what stopped the hand, as shares of all
    episodes (with ``success_rate`` they sum to 1): ``failed_other_link`` (another link touched the ball: at test
    no contact trick sets the arm back, and the ball may be knocked away), ``failed_table`` (the hand met the table
    and no other link the ball), ``failed_free`` (no contact: the episode timed out in free space).
    ``progress``: the label of a progress bar over the episodes (none if None).
    """
    env = env_fn()
    env.set_seed(seed)
    bar = None
    if progress is not None:
        from tqdm.auto import tqdm

        bar = tqdm(total=episodes, desc=progress, unit="episode", dynamic_ncols=True, leave=False)
    succ, facing, strict, other, table, lengths = [], [], [], [], [], []
    while len(succ) < episodes:
        # per robot, over its first episode
        touch, face, true_palm, contact, on_table = (torch.zeros(env.batch_size.numel(), dtype=torch.bool)
                                                     for _ in range(5))
        length = torch.zeros(env.batch_size.numel(), dtype=torch.long)
        left = episodes - len(succ)  # the env is closed after the test: its last rollout stops with its episodes
        for nxt, in_first in first_episode_steps(env, policy, max_steps, stop_after=left if left <= len(length) else None):
            now = in_first & nxt.get(success_key).reshape(in_first.shape)
            touch = now | touch
            face = now & nxt.get(("privileged", "palm_facing_object")).reshape(now.shape) | face
            true_palm = now & nxt.get("palm_touch_strict").reshape(now.shape) | true_palm
            ball_contact = nxt.get(("privileged", "other_contact_object")).reshape(now.shape)
            contact = in_first & ball_contact | contact
            # "blocked" is set by the table or by another link on the ball: the table's is the rest
            on_table = in_first & nxt.get("blocked").reshape(now.shape) & ~ball_contact | on_table
            length = length + in_first
        succ += touch.tolist()
        facing += [bool(f) if t else None for f, t in zip(face.tolist(), touch.tolist())]
        strict += [bool(f) if t else None for f, t in zip(true_palm.tolist(), touch.tolist())]
        other += contact.tolist()
        table += on_table.tolist()
        lengths += length.tolist()
        if bar is not None:
            bar.update(min(len(succ), episodes) - bar.n)
    if bar is not None:
        bar.close()
    env.close()
    succ, other, table, lengths = (np.array(v[:episodes]) for v in (succ, other, table, lengths))
    facing = [f for f in facing[:episodes] if f is not None]
    strict = [f for f in strict[:episodes] if f is not None]
    failed = ~succ
    return {"episodes": episodes, "success_rate": float(np.mean(succ)),
            "palm_facing_share": float(np.mean(facing)) if facing else float("nan"),
            "strict_touch_share": float(np.mean(strict)) if strict else float("nan"),
            "other_link_contact_rate": float(np.mean(other)), "episode_length": float(np.mean(lengths)),
            "failed_other_link": float(np.mean(failed & other)),
            "failed_table": float(np.mean(failed & ~other & table)),
            "failed_free": float(np.mean(failed & ~other & ~table))}


def random_touch_rate(protocol: str, episodes: int = 200, num_envs: int = 20, seed: int = 1,
                      success_key: str = "palm_touch", **env_options: Any) -> dict[str, float]:
    """How often a uniformly random policy touches the ball: the floor drawn under every touch curve.

    Actions are uniform over the action bounds (from the P1 pose a random arm already touches the ball
    in a few % of episodes, which makes early learning curves look better than they are: the rate is
    reported beside them).
    """
    from stagewise_trl.tasks import make_env

    if episodes < 1 or num_envs < 1:
        raise ValueError(f"episodes and num_envs must be >= 1, got {episodes}, {num_envs}")
    env = make_env("touch", num_envs=num_envs, protocol=protocol, seed=seed, **env_options)
    gen = torch.Generator().manual_seed(seed)
    low, high = env.action_spec.space.low, env.action_spec.space.high
    touched = blocked = done_episodes = 0
    episode_touch = torch.zeros(num_envs, dtype=torch.bool)
    episode_block = torch.zeros(num_envs, dtype=torch.bool)
    td = env.reset()
    while done_episodes < episodes:
        td["action"] = low + (high - low) * torch.rand(low.shape, generator=gen)
        step, td = env.step_and_maybe_reset(td)
        nxt = step["next"]
        episode_touch |= nxt[success_key].reshape(-1)
        episode_block |= nxt["blocked"].reshape(-1)
        done = nxt["done"].reshape(-1)
        done_episodes += int(done.sum())
        touched += int(episode_touch[done].sum())
        blocked += int(episode_block[done].sum())
        episode_touch[done] = False
        episode_block[done] = False
    env.close()
    return {"touch_rate": touched / done_episodes, "blocked_episode_rate": blocked / done_episodes,
            "episodes": done_episodes}
