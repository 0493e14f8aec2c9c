"""Stage 3's periodic evaluation: TorchRL's stacked rollout against the stepped one, on the same episodes.

    python benchmarks/eval_speed.py [--quick] [--episodes N] [--repeats R] [--policy <run>/train/best_policy.pt]

Every side evaluates one touch policy on P2's periodic evaluation, 10 robots per env call, 100 steps per
rollout, each robot's first episode counted. The policy is the paper's actor, untrained (its episodes all
last 100 steps), or with ``--policy`` a trained stage-3 policy (its episodes end at the touch):

* ``rollout``: the evaluation as it was: ``env.rollout(100, actor, break_when_any_done=False)`` on the
  touch env with r_cam's transforms (``HandEyeLookup`` with f_η, ``CameraSpaceShaping``), the steps
  stacked, the first episodes masked;
* ``stepped_full``: ``first_episode_steps`` on the bare touch env, the actor's network called on tensors,
  nothing stacked, every step of every rollout taken;
* ``stepped``: ``EpisodeSuccess`` as stage 3 runs it: the same, its last rollout stopped once the episodes it
  counts have ended (the env is reseeded at the next evaluation: nothing reads the draws the rest would make).

All must count the same episodes (checked here: same success rate and lengths); each ratio is the wall time
of one evaluation, alternated for ``--repeats`` repeats, fastest of each. A P2 run of the budget evaluates
40 episodes 60 times, as many robot-steps as it trains (``benchmarks/RESULTS.md``).

Last line: ``eval_speed: episodes=<n> policy=<untrained|path> rollout_s=<s> stepped_full_s=<s> stepped_s=<s>
speedup=<x> stop_speedup=<x> same_counts=<bool>`` (``speedup``: rollout against stepped; ``stop_speedup``:
stepped_full against stepped).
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

from stagewise_trl.evaluation import EpisodeSuccess, first_episode_steps
from stagewise_trl.models import HandEyeMLP, make_touch_actor
from stagewise_trl.tasks import make_env
from stagewise_trl.trainer import load_policy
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


def stepped_full_evaluation(actor, env, episodes: int) -> dict[str, float]:
    """The stepped path taking every step of its last rollout too."""
    env.set_seed(SEED)
    successes, lengths = [], []
    while len(successes) < episodes:
        hit = torch.zeros(ROBOTS, dtype=torch.bool)
        length = torch.zeros(ROBOTS, dtype=torch.long)
        for nxt, in_first in first_episode_steps(env, actor, STEPS):
            hit = in_first & nxt.get("palm_touch").reshape(ROBOTS) | hit
            length = length + in_first
        successes += hit.tolist()
        lengths += length.tolist()
    return {"success_rate": float(np.mean(successes[:episodes])), "episode_length": float(np.mean(lengths[:episodes]))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="a smoke run: 10 episodes, 1 repeat")
    parser.add_argument("--episodes", type=int, default=40, help="episodes per evaluation (the budget's P2: 40)")
    parser.add_argument("--repeats", type=int, default=5, help="alternated repeats of each side")
    parser.add_argument("--policy", default=None, help="a trained stage-3 policy (best_policy.pt or last_policy.pt of "
                                                       "a P2 run; default: the untrained actor)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    episodes, repeats = (10, 1) if args.quick else (args.episodes, args.repeats)
    options = dict(num_envs=ROBOTS, protocol="P2", seed=SEED, vectorized=True)
    spec = make_env("touch", protocol="P2").action_spec
    torch.manual_seed(0)
    actor = make_touch_actor(spec)
    if args.policy is not None:
        load_policy(args.policy, actor)
    with_reward = TransformedEnv(make_env("touch", **options),
                                 Compose(HandEyeLookup(HandEyeMLP()), CameraSpaceShaping(q_fix=[0.52, -0.26, -0.19])))
    stepped = EpisodeSuccess(lambda: make_env("touch", **options), max_steps=STEPS)
    bare = make_env("touch", **options)
    times: dict[str, list[float]] = {"rollout": [], "stepped_full": [], "stepped": []}
    counts = {}
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for _ in range(repeats):
            for name, evaluate in (("rollout", lambda: rollout_evaluation(actor, with_reward, episodes)),
                                   ("stepped_full", lambda: stepped_full_evaluation(actor, bare, episodes)),
                                   ("stepped", lambda: stepped(actor, episodes=episodes, seed=SEED))):
                t0 = time.perf_counter()
                counts[name] = evaluate()
                times[name].append(time.perf_counter() - t0)
    rollout_s, full_s, stepped_s = (min(times[name]) for name in ("rollout", "stepped_full", "stepped"))
    print(f"one evaluation of {episodes} P2 episodes ({ROBOTS} robots, {STEPS} steps a rollout), per repeat: "
          + "; ".join(f"{name} {', '.join(f'{t:.2f}' for t in spent)} s" for name, spent in times.items())
          + f"; success rate {counts['stepped']['success_rate']:.3f}, episode length {counts['stepped']['episode_length']:.1f}")
    same = counts["rollout"] == counts["stepped_full"] == counts["stepped"]
    print(f"eval_speed: episodes={episodes} policy={args.policy or 'untrained'} rollout_s={rollout_s:.3f} "
          f"stepped_full_s={full_s:.3f} stepped_s={stepped_s:.3f} speedup={rollout_s / stepped_s:.3f} "
          f"stop_speedup={full_s / stepped_s:.3f} same_counts={same}")


if __name__ == "__main__":
    main()
