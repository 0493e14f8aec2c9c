"""How often a uniformly random policy touches the ball: the floor under every touch curve.

    python recipes/random_touch_rate.py --episodes 200

DESIGN §4: a random policy's touch rate from the P1 pose makes early learning curves look better
than they are, so it is reported beside them. Actions are uniform over the action bounds.
"""

from __future__ import annotations

import dataclasses

import torch

from stagewise_trl.config import param, parse_config, require
from stagewise_trl.tasks import PROTOCOLS, make_env


@dataclasses.dataclass
class RandomTouchConfig:
    episodes: int = param(200, "episodes per protocol")
    num_envs: int = param(20, "robots stepped per env call")
    seed: int = param(1, "seed of the initial poses and of the actions")

    def __post_init__(self):
        require(self.episodes >= 1 and self.num_envs >= 1, "episodes and num_envs must be ≥ 1")


def random_touch_rate(protocol: str, cfg: RandomTouchConfig) -> dict[str, float]:
    env = make_env("touch", num_envs=cfg.num_envs, protocol=protocol, seed=cfg.seed)
    torch.manual_seed(cfg.seed)
    touched = blocked = episodes = 0
    episode_touch = torch.zeros(cfg.num_envs, dtype=torch.bool)
    episode_block = torch.zeros(cfg.num_envs, dtype=torch.bool)
    td = env.reset()
    while episodes < cfg.episodes:
        td["action"] = env.action_spec.rand()
        step, td = env.step_and_maybe_reset(td)
        nxt = step["next"]
        episode_touch |= nxt["palm_touch"].squeeze(-1)
        episode_block |= nxt["blocked"].squeeze(-1)
        done = nxt["done"].squeeze(-1)
        episodes += int(done.sum())
        touched += int(episode_touch[done].sum())
        blocked += int(episode_block[done].sum())
        episode_touch[done] = False
        episode_block[done] = False
    env.close()
    return {"touch_rate": touched / episodes, "blocked_episode_rate": blocked / episodes, "episodes": episodes}


def main(cfg: RandomTouchConfig) -> None:
    for protocol in PROTOCOLS:
        r = random_touch_rate(protocol, cfg)
        print(f"random_touch: protocol={protocol} touch_rate={r['touch_rate']:.3f} "
              f"blocked_episode_rate={r['blocked_episode_rate']:.3f} episodes={r['episodes']}")


if __name__ == "__main__":
    main(parse_config(RandomTouchConfig))
