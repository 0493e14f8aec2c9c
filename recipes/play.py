"""Replay a trained policy: noise-free episodes, the success, and a video (as RL-Zoo's ``enjoy.py``).

    python recipes/play.py run_dir=runs/touch/seed0/r_cam_P1_ddpg                  # stage 3, best policy
    python recipes/play.py run_dir=runs/touch/seed0/r_cam_P1_ddpg policy=last episodes=100 video=out.mp4
    python recipes/play.py stage=1 run_dir=runs/touch/seed0/stages/stage1 video=stage1.mp4

A thin command line over :mod:`stagewise_trl.stages.play`: the run's own configuration (its
``results.json``, or the stage artifact's) decides the scenes; nothing is trained or written but the video.
"""

from __future__ import annotations

# mujoco picks its GL backend when it is first imported: stagewise_trl sets the headless default.
import stagewise_trl  # noqa: F401

# isort: split
import dataclasses
import os

from stagewise_trl.config import choice, param, require
from stagewise_trl.hydra_config import recipe
from stagewise_trl.stages.play import POLICIES, play_fixation, play_touch


@dataclasses.dataclass
class PlayConfig:
    """Replay the policy saved in a run folder."""

    run_dir: str = param("", "a stage-3 run folder (holding results.json and train/), or with stage=1|2 a "
                                "fixation stage's folder or artifact", affects_result=False)
    stage: int = param(3, "which stage's policy: 3 (touching), 1 (object fixation) or 2 (hand fixation)")
    episodes: int = param(20, "noise-free test episodes (our choice)")
    policy: str = param("best", "stage 3: best | last (the best evaluated policy, or the final one)")
    video: str = param("", "write a video of the first episodes here (mp4; empty: none)", affects_result=False)
    seed: int = param(123, "seed of the test scenes (our choice: not the run's own test seeds)")

    def __post_init__(self) -> None:
        require(self.run_dir != "", "run_dir is required: run_dir=<a stage-3 run folder, or a stage's with stage=1|2>")
        require(self.stage in (1, 2, 3), f"unknown stage {self.stage}; valid: 1, 2, 3")
        choice("policy", self.policy, POLICIES)
        require(self.episodes >= 1, f"episodes must be >= 1, got {self.episodes}")


def main(cfg: PlayConfig) -> dict:
    video = cfg.video or None
    try:
        if cfg.stage == 3:
            out = play_touch(cfg.run_dir, episodes=cfg.episodes, policy=cfg.policy, video=video, seed=cfg.seed)
            print(f"play: {out['reward']} {out['protocol']}, {cfg.policy} policy: success {out['success_rate']:.1%} "
                  f"of {cfg.episodes} episodes (palm facing {out['palm_facing_share']:.0%} of touches)")
        else:
            out = play_fixation(cfg.run_dir, stage=cfg.stage, episodes=cfg.episodes, video=video, seed=cfg.seed)
            print(f"play: stage {cfg.stage}: final error median {out['final_median_px_left']:.2f} / "
                  f"{out['final_median_px_right']:.2f} px (left / right) on {cfg.episodes} scenes")
    except FileNotFoundError as err:
        raise SystemExit(f"play: {err}") from None
    if video:
        print(f"play: video {os.path.relpath(out['video'])}")
    return out


cli = recipe("play", PlayConfig, run_dir="outputs/play", description=__doc__)(main)

if __name__ == "__main__":
    cli()
