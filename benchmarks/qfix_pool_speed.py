"""``ball=random``'s q_fix pool: one env per ball position (the former path) against one env in turn.

    python benchmarks/qfix_pool_speed.py --artifact runs/touch/seed0/stages/stage1/object_fixation.pt [--positions N]

Both fixate the same ``--positions`` ball positions of the touch pool from 10 starts each with the stage-1
policy of ``--artifact``: ``per_position`` calls ``compute_q_fix`` once per position (an env of 10 robots
built, its renderers made, one rollout, closed); ``pool`` is ``compute_q_fix_pool`` (one env, the
positions in turn through ``ball_fixation``'s ``ball_sequence``). Last line:
``qfix_pool_speed: positions=<n> per_position_s=<s> pool_s=<s> speedup=<x> max_q_fix_gap_deg=<deg>``
(the gap: the largest difference between the two paths' q_fix over positions after the first, whose
starts differ: each robot continues its own random stream instead of a new seed per position).
"""

from __future__ import annotations

# mujoco picks its GL backend when it is first imported: stagewise_trl sets the headless default.
import stagewise_trl  # noqa: F401

# isort: split
import argparse
import time

import numpy as np
import torch

from stagewise_trl.stages.qfix import compute_q_fix, compute_q_fix_pool
from stagewise_trl.stages.touch import TouchConfig, ball_positions


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--artifact", required=True, help="a stage-1 artifact (object_fixation.pt)")
    parser.add_argument("--positions", type=int, default=16, help="ball positions of the pool fixated")
    parser.add_argument("--starts", type=int, default=10, help="initial gazes per position (the recipe's q_fix_starts)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    pool = ball_positions(TouchConfig(ball="random", ball_pool_size=args.positions))["train"][: args.positions]
    t0 = time.perf_counter()
    single = [compute_q_fix(args.artifact, ball_xy=tuple(xy), starts=args.starts, seed=i) for i, xy in enumerate(pool)]
    per_position = time.perf_counter() - t0
    t0 = time.perf_counter()
    batched = compute_q_fix_pool(args.artifact, pool, starts=args.starts)
    pooled = time.perf_counter() - t0
    gap = max((float(np.rad2deg(np.abs(np.subtract(s["q_fix"], b))).max())
               for s, b in zip(single[1:], batched["q_fix"][1:], strict=True)), default=0.0)
    print(f"per position: {per_position:.1f} s; pool in one env: {pooled:.1f} s; median q_fix error "
          f"{np.median([s['error_deg'] for s in single]):.2f} / {batched['median_error_deg']:.2f} deg")
    print(f"qfix_pool_speed: positions={len(pool)} per_position_s={per_position:.1f} pool_s={pooled:.1f} "
          f"speedup={per_position / pooled:.3f} max_q_fix_gap_deg={gap:.3f}")


if __name__ == "__main__":
    main()
