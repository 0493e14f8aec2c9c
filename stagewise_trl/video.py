"""Short videos of touch episodes: both head cameras and an overview camera, side by side (mp4).

Written with OpenCV's ``VideoWriter`` (``opencv-python-headless`` is a core dependency: no extra
package), atomically like every artifact. The policy is run as given (wrap it in
``set_exploration_type(ExplorationType.DETERMINISTIC)`` for a noise-free test episode).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import cv2
import mujoco
import numpy as np
import torch

__all__ = ["overview", "record_touch_video", "record_fixation_video", "write_mp4"]


def overview(task: Any, physics: Any, width: int = 256, height: int = 192) -> np.ndarray:
    """An RGB view of the whole scene (arm, table, ball, head) from a free camera behind-right."""
    camera = mujoco.MjvCamera()
    camera.lookat[:] = (0.45, 0.05, 0.85)
    camera.distance, camera.azimuth, camera.elevation = 2.4, 30.0, -25.0
    return task.renderer(physics).render_camera(physics.data.ptr, camera, width=width, height=height)


def _frame(td, task, physics, upscale: int) -> np.ndarray:
    cams = [cv2.resize(td[k].numpy(), None, fx=upscale, fy=upscale, interpolation=cv2.INTER_NEAREST)
            for k in ("pixels_left", "pixels_right")]
    h = cams[0].shape[0]
    view = overview(task, physics, width=h * 4 // 3, height=h)
    return np.concatenate([*cams, view], axis=1)


@torch.no_grad()
def record_touch_video(policy, path: str | Path, *, episodes: int = 2, seed: int = 0, fps: int = 20,
                       upscale: int = 3, image_size: int = 64, **touch_options: Any) -> Path:
    """Run ``episodes`` touch episodes of ``policy`` (reads q_camera, q_robot) and write them as one mp4."""
    from stagewise_trl.tasks import make_env

    if episodes < 1 or fps < 1 or upscale < 1:
        raise ValueError(f"episodes, fps and upscale must be >= 1, got {episodes}, {fps}, {upscale}")
    env = make_env("touch", seed=seed, render=True, image_size=image_size, **touch_options)
    dm_env = env.dm_envs[0]
    frames = []
    for _ in range(episodes):
        td = env.reset()
        frames.append(_frame(td, dm_env.task, dm_env.physics, upscale))
        for _ in range(dm_env.task.episode_length):
            td = env.step(policy(td.clone()))
            nxt = td["next"]
            frames.append(_frame(nxt, dm_env.task, dm_env.physics, upscale))
            if bool(nxt["done"]):
                break
            td = nxt
        frames += [frames[-1]] * (fps // 2)  # hold the last frame half a second
    env.close()
    return write_mp4(frames, path, fps)


def write_mp4(frames: list[np.ndarray], path: str | Path, fps: int) -> Path:
    """RGB frames (H, W, 3) as an mp4, written atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.mp4")
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV cannot write mp4 to {tmp} (no mp4v encoder in this OpenCV build)")
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    writer.release()
    os.replace(tmp, path)
    return path


@torch.no_grad()
def record_fixation_video(policy, cfg: Any, path: str | Path, *, episodes: int = 2, seed: int = 0, fps: int = 10,
                          upscale: int = 6, detector=None) -> Path:
    """Fixation episodes of ``policy`` as the policy sees them (both cameras, ``cfg.policy_image_size``; a
    ``policy_input=detector`` policy, given its ``detector``: the detector's full-size images), one mp4."""
    from stagewise_trl.stages.fixation import make_policy_env

    if episodes < 1 or fps < 1 or upscale < 1:
        raise ValueError(f"episodes, fps and upscale must be >= 1, got {episodes}, {fps}, {upscale}")
    # the evaluation env's keys: the images are kept for the frames even where the policy reads the detector
    env = make_policy_env(cfg, seed=seed, num_envs=1, detector=detector, keep_privileged=True)

    def frame(td) -> np.ndarray:
        return np.concatenate([cv2.resize(td[k].numpy(), None, fx=upscale, fy=upscale, interpolation=cv2.INTER_NEAREST)
                               for k in ("pixels_left", "pixels_right")], axis=1)

    frames = []
    for _ in range(episodes):
        td = env.reset()
        frames.append(frame(td))
        for _ in range(cfg.episode_length):
            td = env.step(policy(td.clone()))
            frames.append(frame(td["next"]))
            if bool(td["next", "done"]):
                break
            td = td["next"]
        frames += [frames[-1]] * (fps // 2)
    env.close()
    return write_mp4(frames, path, fps)
