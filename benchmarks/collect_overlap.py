"""Stage 3's env step and its updates on two threads: the bound of an overlapped (asynchronous) collector.

    python benchmarks/collect_overlap.py [--quick] [--rounds R] [--iterations N]

One iteration of the laptop budget's P2 loop is one call of the vectorised touch env (16 robots, P2) and the
updates its frames buy (0.125 per robot-step: 2 compiled TD3 updates of batch 128). Timed two ways in this
process, rounds alternating so that a load change hits both:

* ``sequential``: the env call, then the updates (what the trainer does);
* ``overlapped``: the env call on a worker thread while this thread runs the updates, joined each iteration:
  the most a collector running one batch ahead of the learner could save, before its own bookkeeping and
  with none of its policy lag (MuJoCo's batch step and torch's kernels release the GIL; the Python around
  them does not).

``env_ms`` and ``update_ms`` time each part alone: a perfect overlap costs ``max`` of the two, no overlap
their sum. Random actions and random replay batches: cost only, nothing learns.

Last line: ``collect_overlap: env_ms=<ms> update_ms=<ms> sequential_ms=<ms> overlapped_ms=<ms> speedup=<x>``
(ms per iteration, the fastest round of each).
"""

from __future__ import annotations

# mujoco picks its GL backend when it is first imported: stagewise_trl sets the headless default.
import stagewise_trl  # noqa: F401

# isort: split
import argparse
import threading
import time

import torch
from ddpg_speed import touch_batch  # this folder's scripts: the same random touch batch

from stagewise_trl.models import make_touch_actor, make_touch_critic
from stagewise_trl.objectives.update import DDPGConfig, make_td3_update
from stagewise_trl.tasks import make_env

ROBOTS, BATCH, UPDATES_PER_CALL = 16, 128, 2  # the laptop budget's P2: 0.125 updates per robot-step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 rounds of 60 iterations")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--iterations", type=int, default=300, help="iterations per round and way")
    args = parser.parse_args()
    rounds, iterations = (2, 60) if args.quick else (args.rounds, args.iterations)
    torch.set_num_threads(1)

    env = make_env("touch", num_envs=ROBOTS, seed=0, vectorized=True, protocol="P2")
    spec = make_env("touch").action_spec
    update = make_td3_update(make_touch_actor(spec), make_touch_critic(spec), spec,
                             DDPGConfig(actor_lr=1e-3, tau=0.005, compile="true"))
    gen = torch.Generator().manual_seed(0)
    batches = [touch_batch(gen, BATCH) for _ in range(8)]
    state = {"td": env.reset()}

    def env_call() -> None:
        td = state["td"]
        td["action"] = env.action_spec.rand()
        _, state["td"] = env.step_and_maybe_reset(td)

    def updates(k: int) -> None:
        for j in range(UPDATES_PER_CALL):
            update(batches[(UPDATES_PER_CALL * k + j) % len(batches)])

    def sequential(k: int) -> None:
        env_call()
        updates(k)

    def overlapped(k: int) -> None:
        worker = threading.Thread(target=env_call)
        worker.start()
        updates(k)
        worker.join()

    ways = {"env": lambda k: env_call(), "update": updates, "sequential": sequential, "overlapped": overlapped}
    for k in range(30):  # compile both TD3 turns, warm the env
        sequential(k)
    best = {name: float("inf") for name in ways}
    for _ in range(rounds):
        for name, way in ways.items():
            start = time.perf_counter()
            for k in range(iterations):
                way(k)
            best[name] = min(best[name], (time.perf_counter() - start) / iterations * 1e3)
            print(f"  {name}: {best[name]:.3f} ms per iteration (fastest so far)", flush=True)
    print(f"collect_overlap: env_ms={best['env']:.3f} update_ms={best['update']:.3f} "
          f"sequential_ms={best['sequential']:.3f} overlapped_ms={best['overlapped']:.3f} "
          f"speedup={best['sequential'] / best['overlapped']:.3f}")


if __name__ == "__main__":
    main()
