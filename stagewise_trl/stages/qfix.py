"""q_fix: where the stage-1 policy looks when it fixates the ball on the touch scene (paper §III-E).

"After the execution of an object fixation step (using the object fixation policy π_ψ), we get the
fixation camera angles q_fix which localize the object." The stage-1 policy runs noise-free on the
``ball_fixation`` task (the touch scene's ball on the table, the arm at its home pose: the stage-0
autoencoder has only seen the arm there, at the P1/P2 poses the arm itself would be an anomaly)
for ``steps`` steps from ``starts`` random initial gazes; q_fix is the per-joint median of the final
``q_camera`` (our choice: robust to a start that loses the ball). Its spread over the starts is
reported, and its distance to the analytic ball-fixation angles (privileged, for evaluation only).

``servo_iterations`` > 0 (ours; the laptop budget's) then polishes that gaze with the object detector the
stage-1 reward is made of: the head is probed by small random moves, the image Jacobian of the detected
ball position (both cameras) against ``q_camera`` is fitted to what the detector saw, and the head moves
to where that fit puts the ball at both image centres (a Gauss-Newton step of uncalibrated visual
servoing). Still weakly supervised: it reads the detector and the head's joints only, no camera model,
no label. The policy's own gaze and its error stay in the record (``policy``).
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.envs import ExplorationType, set_exploration_type
from torchrl.envs.utils import step_mdp
from tqdm import tqdm

from stagewise_trl.evaluation import fixation_summary
from stagewise_trl.stages.fixation import (
    ObjectFixationConfig,
    fixation_detector,
    load_fixation_policy,
    make_detector,
    make_policy_env,
    policy_config,
)
from stagewise_trl.tasks.scene import CAMERAS

__all__ = ["compute_q_fix", "compute_q_fix_pool", "servo_to_detection", "servo_episode_length", "servo_detector"]

# The servo's probe: each joint moves uniformly within ±SERVO_PROBE_RAD (≈ 1.2 px at 64 px, ≈ 58 px/rad
# measured): several times the detector's error on the ball (0.1-0.2 px), small enough for the image
# position to stay linear in the joints. SERVO_MOVES: steps of at most the action bound to reach the fit's
# gaze (the first fit can be ≈ 10° away; an action moves 0.1 rad at most).
SERVO_PROBE_RAD = 0.02
SERVO_MOVES = 5
# After the first fit, the fits keep the detections within this of the last fit's zero (per joint): far
# gazes (the policy's misses, a start that lost the ball) would bend the linear fit.
SERVO_WINDOW_RAD = 0.05
# A detection the servo fits on: confidence ≥ this in both cameras (the detector's own "sure" mark).
SERVO_MIN_CONFIDENCE = 0.5


@torch.no_grad()
def compute_q_fix(policy_path: str | Path, *, ball_xy: tuple[float, float] = (0.6, 0.1), starts: int = 10,
                  steps: int = 30, seed: int = 0, servo_iterations: int = 0,
                  autoencoder: str | Path | None = None) -> dict[str, Any]:
    """q_fix (rad, tilt / pan_left / pan_right) from the stage-1 artifact, with its spread and its error.

    ``servo_iterations``: detector-servo iterations after the policy's ``steps`` (module doc); a pixel
    policy's servo reads the detector of the stage-0 artifact ``autoencoder``.
    """
    fixer = _Fixer(policy_path, starts, steps, servo_iterations, autoencoder)
    env = fixer.env(seed, ball_xy=tuple(float(v) for v in ball_xy))
    try:
        return fixer.fixate(env, ball_xy, seed)
    finally:
        env.close()


@torch.no_grad()
def compute_q_fix_pool(policy_path: str | Path, positions, *, starts: int = 10, steps: int = 30,
                       seed: int = 0, progress: bool = False, servo_iterations: int = 0,
                       autoencoder: str | Path | None = None) -> dict[str, Any]:
    """``compute_q_fix`` at each ball position (N, 2) (``ball=random`` of stage 3): q_fix (N, 3) and its errors.

    One env of ``starts`` robots fixates the positions in turn (``ball_fixation``'s ``ball_sequence``:
    episode k shows position k), so its renderers are made once, not once per position (their making
    is more than half of a short rollout's cost: 16 positions took 79.5 s one env each, 33.7 s in turn,
    ``benchmarks/qfix_pool_speed.py``).
    """
    fixer = _Fixer(policy_path, starts, steps, servo_iterations, autoencoder)
    positions = tuple(tuple(float(v) for v in xy) for xy in positions)
    env = fixer.env(seed, ball_sequence=positions)
    try:
        fixes = [fixer.fixate(env, xy, seed + k)
                 for k, xy in enumerate(tqdm(positions, desc="q_fix", unit="ball", disable=not progress))]
    finally:
        env.close()
    pool = {"q_fix": [f["q_fix"] for f in fixes], "ball_xy": [list(xy) for xy in positions],
            **_error_stats([f["error_deg"] for f in fixes]), "starts": starts, "steps": steps,
            "servo_iterations": servo_iterations}
    if servo_iterations:
        pool["policy"] = _error_stats([f["policy"]["error_deg"] for f in fixes])
    return pool


def servo_episode_length(steps: int, iterations: int, probes: int = 1) -> int:
    """Steps of an episode that holds the policy's ``steps`` and the servo's after them: it must not end (and
    reset) in between."""
    return steps + iterations * (probes + SERVO_MOVES)


def servo_detector(payload: dict[str, Any], cfg: ObjectFixationConfig, autoencoder, source: str, iterations: int):
    """The detector the servo reads: a detector-fed policy's own, else one on the stage-0 ``autoencoder``."""
    detector = fixation_detector(payload, "object", source=source)
    if detector is not None:
        return detector
    if autoencoder is None:
        raise ValueError(f"q_fix's detector servo (servo_iterations={iterations}) of the pixel policy {source} needs "
                         "the stage-0 autoencoder: pass autoencoder=<its artifact>")
    return make_detector(cfg, autoencoder)


def _error_stats(errors: list[float]) -> dict[str, Any]:
    errors = torch.tensor(errors)
    return {"error_deg": errors.tolist(), "median_error_deg": float(errors.median()),
            "p90_error_deg": float(errors.quantile(0.9))}


class _Fixer:
    """The stage-1 policy (and, with a servo, the detector) of one artifact, fixating the ball of an env."""

    def __init__(self, policy_path, starts: int, steps: int, servo_iterations: int, autoencoder) -> None:
        if starts < 1 or steps < 1 or servo_iterations < 0:
            raise ValueError(f"starts and steps must be >= 1 and servo_iterations >= 0, got {starts}, {steps}, "
                             f"{servo_iterations}")
        self.actor, payload = load_fixation_policy(policy_path, "object")
        self.starts, self.steps, self.servo_iterations = starts, steps, servo_iterations
        self.probes = math.ceil(4 / starts)  # an affine fit of 4 unknowns per image coordinate
        self.cfg = policy_config(payload, episode_length=servo_episode_length(steps, servo_iterations, self.probes))
        self.detector = (servo_detector(payload, self.cfg, autoencoder, str(policy_path), servo_iterations) if servo_iterations else
                         fixation_detector(payload, "object", source=str(policy_path)))

    def env(self, seed: int, **options: Any):
        return make_policy_env(self.cfg, seed=seed, num_envs=self.starts, task="ball_fixation", keep_privileged=True,
                               detector=self.detector, **options)

    def fixate(self, env, ball_xy, seed: int) -> dict[str, Any]:
        roll = _roll(env, self.actor, self.steps)
        first, final = roll[:, 0], roll[:, -1]["next"]
        fix = _fixation_summary(first, final, self.cfg, ball_xy, self.starts, self.steps)
        if not self.servo_iterations:
            return fix
        servo = servo_to_detection(env, step_mdp(roll[:, -1]), self.servo_iterations,
                                   position_keys=self.detector.position_keys,
                                   confidence_keys=self.detector.confidence_keys, image_size=self.cfg.image_size,
                                   probes=self.probes, generator=torch.Generator().manual_seed(seed))
        refined = _fixation_summary(first, servo.pop("state"), self.cfg, ball_xy, self.starts, self.steps)
        policy = {k: fix[k] for k in ("q_fix", "q_fix_deg", "error_deg", "error_deg_per_joint", "spread_deg_per_joint",
                                      "pixel_error")}
        return {**refined, "servo": {"iterations": self.servo_iterations, **servo}, "policy": policy}


@torch.no_grad()
def servo_to_detection(env, state: TensorDictBase, iterations: int, *, position_keys, confidence_keys,
                       image_size: int, probes: int = 1, probe_rad: float = SERVO_PROBE_RAD,
                       moves: int = SERVO_MOVES, same_scene: bool = True,
                       generator: torch.Generator | None = None) -> dict[str, Any]:
    """Move every robot's head to where the detector puts its target at both image centres.

    ``state``: the envs' current root state (``step_mdp`` of the last transition). Each iteration probes
    the heads ``probes`` times (uniform within ±``probe_rad`` per joint), fits ``offset = J q + b`` to the
    sure detections so far (offset: the detected position's distance from the image centre, both
    cameras: 4 values; q: ``q_camera``; after the first fit, those within ``SERVO_WINDOW_RAD`` of its
    zero), moves each head to the least-squares zero of the fit, ``q* = -J⁺ b``, in at most ``moves``
    bounded steps, and fits again around it. ``same_scene``: every robot looks at the same scene (q_fix),
    so one ``b`` for all; else one ``J`` (the cameras') and one ``b`` per robot, fitted on each robot's own
    moves (a robot without a sure detection stays). Returns the last state, and per iteration the
    median ``q*`` and the mean detected offset there (px). An iteration with fewer than 5 sure
    detections, or probes that do not move every joint, stops the servo with a warning, leaving the
    heads where they are.
    """
    centre = (image_size - 1) / 2.0
    bound = float(env.action_spec.space.high.max())
    shape = state["q_camera"].shape
    robots = shape.numel() // 3
    history: list[dict[str, Any]] = []
    target = None

    def observe(td):
        offset = torch.cat([td[k] for k in position_keys], -1) - centre
        sure = torch.stack([td[k][..., 0] >= SERVO_MIN_CONFIDENCE for k in confidence_keys]).all(0)
        return td["q_camera"].reshape(-1, 3), offset.reshape(robots, -1), sure.reshape(-1), torch.arange(robots)

    def step(td, action):
        return step_mdp(env.step(td.set("action", action.reshape(shape).to(td["q_camera"].dtype))))

    samples = []  # every sure detection so far: the fit sharpens as the probes gather around the fixation
    for _ in range(iterations):
        samples.append(observe(state))
        for _ in range(probes):
            state = step(state, (torch.rand(robots, 3, generator=generator) * 2 - 1) * probe_rad)
            samples.append(observe(state))
        q, offset, sure, robot = (torch.cat(parts) for parts in zip(*samples, strict=True))
        if target is not None:  # around the last fit's zero only: the image position is linear in the joints near it
            sure &= (q - target[robot]).abs().amax(-1) <= SERVO_WINDOW_RAD
        q, offset, robot = q[sure].double(), offset[sure].double(), robot[sure]
        if same_scene:
            mean_q, mean_d = q.mean(0, keepdim=True).expand(robots, -1), offset.mean(0, keepdim=True).expand(robots, -1)
        else:
            count = torch.zeros(robots, dtype=q.dtype).index_add_(0, robot, torch.ones(len(q), dtype=q.dtype))
            mean_q = torch.zeros(robots, 3, dtype=q.dtype).index_add_(0, robot, q) / count.clamp(min=1)[:, None]
            mean_d = (torch.zeros(robots, offset.shape[-1], dtype=q.dtype).index_add_(0, robot, offset)
                      / count.clamp(min=1)[:, None])
        reason = _unfit(q - mean_q[robot])
        if reason is not None:
            warnings.warn(f"q_fix's detector servo stopped after {len(history)} of {iterations} iterations: {reason}; "
                          "q_fix is the gaze reached so far", RuntimeWarning, stacklevel=2)
            break
        jacobian = torch.linalg.lstsq(q - mean_q[robot], offset - mean_d[robot]).solution.T  # (4, 3)
        zero = torch.linalg.lstsq(jacobian, -(mean_d - mean_q @ jacobian.T).T).solution.T.float()  # (robots, 3)
        # one scene: every head goes to the one zero; else a robot without a sure detection stays
        target = zero if same_scene else torch.where((count > 0)[:, None], zero, state["q_camera"].reshape(-1, 3))
        for _ in range(moves):
            gap = target - state["q_camera"].reshape(-1, 3)
            if float(gap.abs().max()) < 1e-6:
                break
            state = step(state, gap.clamp(-bound, bound))
        _, offset, sure, _ = observe(state)
        history.append({"q_star": target.median(0).values.tolist(), "offset_px": float(offset.norm(dim=-1).mean()),
                        "sure_share": float(sure.float().mean())})
    return {"state": state, "history": history}


def _unfit(centred_q: torch.Tensor) -> str | None:
    """Why the sure detections' gazes (n, 3; centred on their intercepts' means) cannot fit a Jacobian, or None."""
    if len(centred_q) < 5:
        return f"{len(centred_q)} sure detections (confidence ≥ {SERVO_MIN_CONFIDENCE} in both cameras), 5 needed"
    spread = torch.linalg.svdvals(centred_q)
    if float(spread.min()) < 1e-3 * max(float(spread.max()), 1e-12):
        return "the probed gazes do not move every joint"
    return None


def _roll(env, actor, steps: int):
    """One noise-free episode of every robot (a rollout resets first and ends without resetting)."""
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        roll = env.rollout(steps, actor, break_when_any_done=False)
    return roll.reshape(-1, roll.shape[-1])


def _fixation_summary(first, final, cfg: ObjectFixationConfig, ball_xy, starts: int, steps: int) -> dict[str, Any]:
    """q_fix from the gazes ``final`` reached (the episode began at ``first``), against the analytic fixation."""
    shown = first["privileged", "object_pos"][:, :2]
    if not torch.allclose(shown, torch.tensor(ball_xy, dtype=shown.dtype).expand_as(shown), atol=1e-5):
        raise RuntimeError(f"q_fix: the episode showed the ball at {shown[0].tolist()}, not at {list(ball_xy)}")
    finals = final["q_camera"]  # (starts, 3)
    q_fix = finals.median(0).values
    analytic = final["privileged", "object_fixation_q_camera"][0]
    size = cfg.image_size
    centre = torch.tensor([(size - 1) / 2.0, (size - 1) / 2.0])
    errors = {f"{when}_{c}": (src["privileged", f"object_px_{c}"] - centre).norm(dim=-1)
              for when, src in (("final", final), ("initial", first)) for c in CAMERAS}
    return {"q_fix": q_fix.tolist(), "q_fix_deg": torch.rad2deg(q_fix).tolist(), "starts": starts, "steps": steps,
            "ball_xy": list(ball_xy),
            "spread_deg_per_joint": torch.rad2deg(finals.std(0) if starts > 1 else torch.zeros(3)).tolist(),
            "max_deviation_deg": float(torch.rad2deg((finals - q_fix).norm(dim=-1)).max()),
            "analytic_deg": torch.rad2deg(analytic).tolist(),
            "error_deg": float(torch.rad2deg((q_fix - analytic).norm())),
            "error_deg_per_joint": torch.rad2deg((q_fix - analytic).abs()).tolist(),
            "pixel_error": fixation_summary(errors)}
