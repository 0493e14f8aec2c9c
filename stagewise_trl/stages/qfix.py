"""q_fix: where the stage-1 policy looks when it fixates the ball on the touch scene (paper §III-E).

"After the execution of an object fixation step (using the object fixation policy π_ψ), we get the
fixation camera angles q_fix which localize the object." The stage-1 policy runs noise-free on the
``ball_fixation`` task (the touch scene's ball on the table, the arm at its home pose: the stage-0
autoencoder has only seen the arm there, at the P1/P2 poses the arm itself would be an anomaly)
for ``steps`` steps from ``starts`` random initial gazes; q_fix is the per-joint median of the final
``q_camera`` (our choice: robust to a start that loses the ball). Its spread over the starts is
reported, and its distance to the analytic ball-fixation angles (privileged, for evaluation only).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torchrl.envs import ExplorationType, set_exploration_type
from tqdm import tqdm

from stagewise_trl.evaluation import fixation_summary
from stagewise_trl.stages.fixation import (
    ObjectFixationConfig,
    fixation_detector,
    load_fixation_policy,
    make_policy_env,
    policy_config,
)
from stagewise_trl.tasks.scene import CAMERAS

__all__ = ["compute_q_fix", "compute_q_fix_pool"]


@torch.no_grad()
def compute_q_fix(policy_path: str | Path, *, ball_xy: tuple[float, float] = (0.6, 0.1), starts: int = 10,
                  steps: int = 30, seed: int = 0) -> dict[str, Any]:
    """q_fix (rad, tilt / pan_left / pan_right) from the stage-1 artifact, with its spread and its error."""
    if starts < 1 or steps < 1:
        raise ValueError(f"starts and steps must be >= 1, got {starts}, {steps}")
    actor, payload = load_fixation_policy(policy_path, "object")
    detector = fixation_detector(payload, "object", source=str(policy_path))
    return _fixate(actor, policy_config(payload, episode_length=steps), detector, ball_xy, starts, steps, seed)


@torch.no_grad()
def compute_q_fix_pool(policy_path: str | Path, positions, *, starts: int = 10, steps: int = 30,
                       seed: int = 0, progress: bool = False) -> dict[str, Any]:
    """``compute_q_fix`` at each ball position (N, 2) (``ball=random`` of stage 3): q_fix (N, 3) and its errors.

    One env of ``starts`` robots fixates the positions in turn (``ball_fixation``'s ``ball_sequence``:
    episode k shows position k), so its renderers are made once, not once per position (their making
    is more than half of a short rollout's cost: 16 positions took 79.5 s one env each, 33.7 s in turn,
    ``benchmarks/qfix_pool_speed.py``).
    """
    if starts < 1 or steps < 1:
        raise ValueError(f"starts and steps must be >= 1, got {starts}, {steps}")
    actor, payload = load_fixation_policy(policy_path, "object")
    cfg = policy_config(payload, episode_length=steps)
    detector = fixation_detector(payload, "object", source=str(policy_path))
    positions = tuple(tuple(float(v) for v in xy) for xy in positions)
    env = _ball_env(cfg, detector, starts, seed, ball_sequence=positions)
    try:
        fixes = [_fixation_summary(_roll(env, actor, steps), cfg, xy, starts, steps)
                 for xy in tqdm(positions, desc="q_fix", unit="ball", disable=not progress)]
    finally:
        env.close()
    errors = torch.tensor([f["error_deg"] for f in fixes])
    return {"q_fix": [f["q_fix"] for f in fixes], "ball_xy": [list(xy) for xy in positions],
            "error_deg": errors.tolist(), "median_error_deg": float(errors.median()),
            "p90_error_deg": float(errors.quantile(0.9)), "starts": starts, "steps": steps}


def _ball_env(cfg: ObjectFixationConfig, detector, starts: int, seed: int, **options: Any):
    return make_policy_env(cfg, seed=seed, num_envs=starts, task="ball_fixation", keep_privileged=True,
                           detector=detector, **options)


def _roll(env, actor, steps: int):
    """One noise-free episode of every robot (a rollout resets first and ends without resetting)."""
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        roll = env.rollout(steps, actor, break_when_any_done=False)
    return roll.reshape(-1, roll.shape[-1])


def _fixate(actor, cfg: ObjectFixationConfig, detector, ball_xy, starts: int, steps: int, seed: int
            ) -> dict[str, Any]:
    ball_xy = tuple(float(v) for v in ball_xy)
    env = _ball_env(cfg, detector, starts, seed, ball_xy=ball_xy)
    try:
        return _fixation_summary(_roll(env, actor, steps), cfg, ball_xy, starts, steps)
    finally:
        env.close()


def _fixation_summary(roll, cfg: ObjectFixationConfig, ball_xy, starts: int, steps: int) -> dict[str, Any]:
    shown = roll[:, 0]["privileged", "object_pos"][:, :2]
    if not torch.allclose(shown, torch.tensor(ball_xy, dtype=shown.dtype).expand_as(shown), atol=1e-5):
        raise RuntimeError(f"q_fix: the episode showed the ball at {shown[0].tolist()}, not at {list(ball_xy)}")
    final = roll[:, -1]["next"]
    finals = final["q_camera"]  # (starts, 3)
    q_fix = finals.median(0).values
    analytic = final["privileged", "object_fixation_q_camera"][0]
    size = cfg.image_size
    centre = torch.tensor([(size - 1) / 2.0, (size - 1) / 2.0])
    errors = {f"{when}_{c}": (src["privileged", f"object_px_{c}"] - centre).norm(dim=-1)
              for when, src in (("final", final), ("initial", roll[:, 0])) for c in CAMERAS}
    return {"q_fix": q_fix.tolist(), "q_fix_deg": torch.rad2deg(q_fix).tolist(), "starts": starts, "steps": steps,
            "ball_xy": list(ball_xy),
            "spread_deg_per_joint": torch.rad2deg(finals.std(0) if starts > 1 else torch.zeros(3)).tolist(),
            "max_deviation_deg": float(torch.rad2deg((finals - q_fix).norm(dim=-1)).max()),
            "analytic_deg": torch.rad2deg(analytic).tolist(),
            "error_deg": float(torch.rad2deg((q_fix - analytic).norm())),
            "error_deg_per_joint": torch.rad2deg((q_fix - analytic).abs()).tolist(),
            "pixel_error": fixation_summary(errors)}
