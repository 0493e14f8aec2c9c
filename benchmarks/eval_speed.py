"""Stage 3's periodic evaluation: TorchRL's stacked rollout against the stepped one, on the same episodes.

    python benchmarks/eval_speed.py [--quick] [--episodes N] [--repeats R]

Both sides evaluate one r_cam policy (the paper's actor, untrained: its cost is a trained one's) on P2's
periodic evaluation, 10 robots per env call, 100 steps per rollout, each robot's first episode counted:

* ``rollout``: the evaluation as it was: ``env.rollout(100, actor, break_when_any_done=False)`` on the
  touch env with r_cam's transforms (``HandEyeLookup`` with f_η, ``CameraSpaceShaping``), the steps
  stacked, the first episodes masked;
* ``stepped``: ``EpisodeSuccess`` as stage 3 runs it: ``first_episode_steps`` on the bare touch env, the
  actor's network called on tensors, nothing stacked.

The two must count the same episodes (checked here: same success rate and lengths); the ratio is the wall
time of one evaluation, alternated for ``--repeats`` repeats, fastest of each. A P2 run of the budget evaluates
40 episodes 60 times, as many robot-steps as it trains (``benchmarks/RESULTS.md``).

Last line: ``eval_speed: episodes=<n> rollout_s=<s> stepped_s=<s> speedup=<x> same_counts=<bool>``.
"""

from __future__ import annotations

# mujoco picks its GL backend when it is first imported: stagewise_trl sets the headless default.
import stagewise_trl  # noqa: F401

# isort: split
import argparse
import time

import numpy as np
import torch
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from stagewise_trl.evaluation import EpisodeSuccess
from stagewise_trl.models import HandEyeMLP, make_touch_actor
from stagewise_trl.tasks import make_env
from stagewise_trl.transforms import CameraSpaceShaping, HandEyeLookup

ROBOTS, STEPS, SEED = 10, 100, 7


def rollout_evaluation(actor, env, episodes: int) -> dict[str, float]:
    """The stacked path: TorchRL's rollout, then each robot's steps up to its first done."""
    env.set_seed(SEED)
    successes, lengths = [], []
    while len(successes) < episodes:
        roll = env.rollout(STEPS, actor, break_when_any_done=False)
        done = roll["next", "done"].squeeze(-1)
        first = (done.cumsum(-1) - done.long()) == 0
        successes += (roll["next", "palm_touch"].squeeze(-1) & first).any(-1).tolist()
        lengths += first.sum(-1).tolist()
    return {"success_rate": float(np.mean(successes[:episodes])), "episode_length": float(np.mean(lengths[:episodes]))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="a smoke run: 10 episodes, 1 repeat")
    parser.add_argument("--episodes", type=int, default=40, help="episodes per evaluation (the budget's P2: 40)")
    parser.add_argument("--repeats", type=int, default=5, help="alternated repeats of each side")
    args = parser.parse_args()
    torch.set_num_threads(1)
    episodes, repeats = (10, 1) if args.quick else (args.episodes, args.repeats)
    options = dict(num_envs=ROBOTS, protocol="P2", seed=SEED, vectorized=True)
    spec = make_env("touch", protocol="P2").action_spec
    torch.manual_seed(0)
    actor = make_touch_actor(spec)
    with_reward = TransformedEnv(make_env("touch", **options),
                                 Compose(HandEyeLookup(HandEyeMLP()), CameraSpaceShaping(q_fix=[0.52, -0.26, -0.19])))
    stepped = EpisodeSuccess(lambda: make_env("touch", **options), max_steps=STEPS)
    times: dict[str, list[float]] = {"rollout": [], "stepped": []}
    counts = {}
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for _ in range(repeats):
            for name, evaluate in (("rollout", lambda: rollout_evaluation(actor, with_reward, episodes)),
                                   ("stepped", lambda: stepped(actor, episodes=episodes, seed=SEED))):
                t0 = time.perf_counter()
                counts[name] = evaluate()
                times[name].append(time.perf_counter() - t0)
    rollout_s, stepped_s = min(times["rollout"]), min(times["stepped"])
    print(f"one evaluation of {episodes} P2 episodes ({ROBOTS} robots, {STEPS} steps a rollout), per repeat: rollout "
          f"{', '.join(f'{t:.2f}' for t in times['rollout'])} s; stepped {', '.join(f'{t:.2f}' for t in times['stepped'])} s")
    print(f"eval_speed: episodes={episodes} rollout_s={rollout_s:.3f} stepped_s={stepped_s:.3f} "
          f"speedup={rollout_s / stepped_s:.3f} same_counts={counts['rollout'] == counts['stepped']}")


if __name__ == "__main__":
    main()
