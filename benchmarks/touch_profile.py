"""Where stage 3's training time goes: one P2 run of the touch stage, its wall time split by part.

    python benchmarks/touch_profile.py [--quick] [--algorithm ddpg|td3] [--episodes N] [--torchrl-loss]
                                       [--upf F] [--batch B] [--num-envs N] [--compile] [--threads T]

It runs ``stages.touch`` as the recipe does (P2, r_cart: no stage 0-2 needed, the same env, networks,
update and trainer as r_cam), with timers wrapped around the parts of the loop:

* ``env``: the env's step and resets (MuJoCo, the reward transforms, ContactBacktrack), as the
  collector calls them;
* ``policy``: the actor and its exploration noise during collection;
* ``collector``: the rest of a collection (TorchRL's Collector and TensorDict bookkeeping);
* ``replay``: storing batches and sampling minibatches (with the NaN check);
* ``update``: the gradient updates (loss, backward, optimizer, target networks);
* ``evaluation``: the periodic noise-free evaluations;
* ``other``: logging, checkpoints, hooks, the loop itself (the total less the parts above).

Last line: ``touch_profile: algorithm=<a> loss=<lean|torchrl> frames=<n> ms_per_frame=<ms> env=<%> policy=<%>
collector=<%> replay=<%> update=<%> evaluation=<%> other=<%>``.
"""

from __future__ import annotations

# mujoco picks its GL backend when it is first imported: stagewise_trl sets the headless default.
import stagewise_trl  # noqa: F401

# isort: split
import argparse
import functools
import tempfile
import time
from collections import defaultdict

import torch

from stagewise_trl.objectives.update import DDPGConfig
from stagewise_trl.stages import touch as stage3
from stagewise_trl.stages.touch import TouchConfig
from stagewise_trl.trainer import OffPolicyTrainer

SPENT: dict[str, float] = defaultdict(float)
_ACTIVE: list[str] = []  # the parts being timed, innermost last: a nested part is not counted twice


def timed(part: str, fn):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if _ACTIVE:  # inside another timed part (e.g. the env stepped by the evaluation)
            return fn(*args, **kwargs)
        _ACTIVE.append(part)
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            SPENT[part] += time.perf_counter() - t0
            _ACTIVE.pop()
    return wrapper


def instrument(trainer: OffPolicyTrainer) -> None:
    """Wrap the trainer's parts in timers (on this instance only)."""
    env = trainer.env
    env.step = timed("env", env.step)
    env.reset = timed("env", env.reset)
    env.step_and_maybe_reset = timed("env", env.step_and_maybe_reset)
    policy = trainer.policy
    policy.forward = timed("policy", policy.forward)
    trainer.replay.extend = timed("replay", trainer.replay.extend)
    trainer._sample_batches = timed("replay", trainer._sample_batches)
    trainer.update = _TimedUpdate(trainer.update)
    trainer._run_eval = timed("evaluation", trainer._run_eval)
    trainer._make_collector = _timed_collector(trainer._make_collector)


class _TimedUpdate:
    """The trainer's update with its calls timed; everything else (count, state_dict, ...) read through."""

    def __init__(self, update) -> None:
        self._update = update
        self._call = timed("update", update.__call__)

    def __call__(self, *args, **kwargs):
        return self._call(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(self._update, name)


def _timed_collector(make):
    def make_and_time(remaining):
        collector = make(remaining)
        iterator = collector.iterator

        def timed_iterator():
            it = iterator()
            while True:
                t0 = time.perf_counter()
                before = SPENT["env"] + SPENT["policy"]
                try:
                    data = next(it)
                except StopIteration:
                    return
                inner = SPENT["env"] + SPENT["policy"] - before
                SPENT["collector"] += time.perf_counter() - t0 - inner
                yield data

        collector.iterator = timed_iterator
        return collector
    return make_and_time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="a smoke run: 60 episodes")
    parser.add_argument("--algorithm", default="td3", choices=("ddpg", "td3"))
    parser.add_argument("--episodes", type=int, default=400)
    parser.add_argument("--torchrl-loss", action="store_true",
                        help="the loss's TorchRL path (ddpg.fast_loss=false) instead of its lean one")
    parser.add_argument("--upf", type=float, default=1.0, help="updates per robot-step (the recipe's P2: 1)")
    parser.add_argument("--batch", type=int, default=32, help="minibatch size (the recipe's P2: 32)")
    parser.add_argument("--num-envs", type=int, default=4, help="robots per env call (the recipe's: 4)")
    parser.add_argument("--compile", action="store_true", help="the compiled update (its compilation counts in 'update')")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (2 measured slower here: RESULTS.md)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    episodes = 60 if args.quick else args.episodes
    with tempfile.TemporaryDirectory() as out:
        cfg = TouchConfig(out_dir=out, reward="r_cart", protocol="P2", algorithm=args.algorithm,
                          train_episodes=episodes, eval_every_episodes=max(10, episodes // 8), test_episodes=1,
                          video_episodes=0, wandb_mode="disabled", progress=False, threads=args.threads,
                          updates_per_frame=args.upf, batch_size=args.batch, num_envs=args.num_envs,
                          ddpg=DDPGConfig(fast_loss=not args.torchrl_loss,
                                          compile="true" if args.compile else "false"))
        plan = stage3.BallPlan.of(cfg, None)
        run = stage3._TouchRun(cfg, plan, stage3.make_reward(cfg.reward))
        instrument(run.trainer)
        t0 = time.perf_counter()
        summary = run.trainer.train()
        total = time.perf_counter() - t0
        run.trainer.close()
    frames = summary["frames"]
    parts = ["env", "policy", "collector", "replay", "update", "evaluation"]
    shares = {p: SPENT[p] / total for p in parts}
    shares["other"] = 1.0 - sum(shares.values())
    print(f"P2 r_cart {args.algorithm}: {summary['episodes']} episodes, {frames} frames, {summary['updates']} updates, "
          f"{total:.1f} s ({total / frames * 1e3:.2f} ms per frame)")
    for p, share in shares.items():
        seconds = SPENT[p] if p != "other" else total * share
        print(f"  {p:<11} {seconds:7.1f} s  {share:6.1%}  {seconds / frames * 1e3:6.3f} ms/frame")
    loss = "torchrl" if args.torchrl_loss else "lean"
    print(f"touch_profile: algorithm={args.algorithm} loss={loss} frames={frames} ms_per_frame={total / frames * 1e3:.3f} "
          + " ".join(f"{p}={s * 100:.1f}" for p, s in shares.items()))


if __name__ == "__main__":
    main()
