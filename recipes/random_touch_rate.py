"""How often a uniformly random policy touches the ball: the floor under every touch curve.

    python recipes/random_touch_rate.py episodes=200

A thin command line over :func:`stagewise_trl.evaluation.random_touch_rate`.
"""

from __future__ import annotations

# mujoco picks its GL backend when it is first imported: stagewise_trl sets the headless default.
import stagewise_trl  # noqa: F401

# isort: split
import dataclasses

from stagewise_trl.config import param, require
from stagewise_trl.evaluation import random_touch_rate
from stagewise_trl.hydra_config import recipe
from stagewise_trl.tasks import PROTOCOLS


@dataclasses.dataclass
class RandomTouchConfig:
    """Touch rate of a uniformly random policy, per protocol."""

    episodes: int = param(200, "episodes per protocol (our choice)")
    num_envs: int = param(20, "robots stepped per env call (our choice)")
    seed: int = param(1, "seed of the initial poses and of the actions (our choice)")

    def __post_init__(self):
        require(self.episodes >= 1 and self.num_envs >= 1, "episodes and num_envs must be >= 1")


def main(cfg: RandomTouchConfig) -> dict:
    results = {}
    for protocol in PROTOCOLS:
        r = results[protocol] = random_touch_rate(protocol, cfg.episodes, cfg.num_envs, cfg.seed)
        print(f"random_touch: protocol={protocol} touch_rate={r['touch_rate']:.3f} "
              f"blocked_episode_rate={r['blocked_episode_rate']:.3f} episodes={r['episodes']}")
    return results


cli = recipe("random_touch_rate", RandomTouchConfig, run_dir="outputs/random_touch_rate", description=__doc__)(main)

if __name__ == "__main__":
    cli()
