"""Write PNGs of both head cameras and an overview for each task, for a person to look at.

    python recipes/show_scene.py out=scene_png image_size=64
"""

from __future__ import annotations

# mujoco picks its GL backend when it is first imported: stagewise_trl sets the headless default.
import stagewise_trl  # noqa: F401

# isort: split
import dataclasses
from pathlib import Path

import cv2
import numpy as np

from stagewise_trl.config import param, require
from stagewise_trl.hydra_config import recipe
from stagewise_trl.tasks import TASKS, make_env
from stagewise_trl.video import overview


@dataclasses.dataclass
class ShowSceneConfig:
    """PNGs of both head cameras and an overview, per task."""

    out: str = param("scene_png", "folder for the PNGs")
    image_size: int = param(64, "head camera image size in pixels (our choice: 64, as the envs' default)")
    seed: int = param(0, "seed of the scene draws")
    episodes: int = param(2, "episodes (random draws) per task")
    upscale: int = param(4, "nearest-neighbour upscaling of the camera images for viewing")

    def __post_init__(self):
        require(self.episodes >= 1, f"episodes must be ≥ 1, got {self.episodes}")
        require(self.upscale >= 1, f"upscale must be ≥ 1, got {self.upscale}")


def save(path: Path, rgb: np.ndarray, upscale: int = 1) -> None:
    if upscale > 1:
        rgb = cv2.resize(rgb, None, fx=upscale, fy=upscale, interpolation=cv2.INTER_NEAREST)
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def main(cfg: ShowSceneConfig) -> None:
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    for name in TASKS:
        options = {"render": True, "image_size": cfg.image_size} if name == "touch" else {"image_size": cfg.image_size}
        env = make_env(name, seed=cfg.seed, **options)
        dm_env = env.dm_envs[0]
        for episode in range(cfg.episodes):
            td = env.reset()
            keys = [k for k in ("pixels_left", "pixels_right", "pixels_left_after", "pixels_right_after") if k in td.keys()]
            row = np.concatenate([td[k].numpy() for k in keys], axis=1)
            save(out / f"{name}_{episode}_cameras.png", row, cfg.upscale)
            save(out / f"{name}_{episode}_overview.png", overview(dm_env.task, dm_env.physics, 320, 240))
            print(f"{name} episode {episode}: {', '.join(keys)} -> {out}/{name}_{episode}_*.png")
        env.close()


cli = recipe("show_scene", ShowSceneConfig, run_dir="${out}", description=__doc__)(main)

if __name__ == "__main__":
    cli()
