"""What scatters D: the hand detector's point against the palm, or the fixation's residual offset?

    python benchmarks/hand_eye_targets.py --stages runs/touch/seed0/stages [--artifact <stage 2's>] [--rollouts 8] [--quick]

Stage 2's D holds a pair (q_robot, q_camera) for every step whose fixation reward passed the threshold: the
head then looks at the hand detector's point to within a few pixels, not exactly. This runs the stage-2
policy of ``--stages`` noise-free on fresh hand-fixation scenes (10 robots, the stage's episode length), takes
the steps D would accept, and scores three versions of their q_camera against the analytic hand fixation
(privileged, the palm-pad centre; 3-D angle, degrees):

* ``raw``: q_camera as D stores it;
* ``detector_corrected``: moved by the detector's own offset from the image centre through the image
  Jacobian, ``q - J⁺ offset``, where J (4 offsets × 3 head joints) is the least-squares fit of the offsets'
  changes to the head's moves over every transition with a sure detection near the centre (the arm holds
  still within an episode): still weakly supervised, no camera model;
* ``truth_corrected``: the same with the true offset of the palm-pad centre (privileged): how well the linear
  J model itself would do.

It also reports the detector's error against the palm-pad centre at those steps (px, per axis: mean and
spread) and the true fixation offset there. Last line: ``hand_eye_targets: accepted=<n> raw_deg=<median>
detector_corrected_deg=<median> truth_corrected_deg=<median> detector_bias_px=<x,y,x,y> detector_sd_px=<...>
fixation_offset_px=<left>,<right>``.
"""

from __future__ import annotations

# mujoco picks its GL backend when it is first imported: stagewise_trl sets the headless default.
import stagewise_trl  # noqa: F401

# isort: split
import argparse

import torch
from hand_eye_refit import add_stage2_arguments, stage2_artifact  # this folder's scripts: the same arguments
from torchrl.envs import ExplorationType, set_exploration_type

from stagewise_trl.artifacts import load_artifact
from stagewise_trl.stages.fixation import (
    ARTIFACT_KIND,
    HandFixationConfig,
    load_fixation_policy,
    make_detector,
    make_policy_env,
    policy_config,
)
from stagewise_trl.stages.qfix import SERVO_MIN_CONFIDENCE

NEAR_PX = 8.0  # transitions fitted for J: both detections within this of the centre, where the map is linear


def offsets(td, keys, centre: float) -> torch.Tensor:
    return torch.cat([td[k] for k in keys], -1).reshape(-1, 4).double() - centre


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_stage2_arguments(parser)
    parser.add_argument("--rollouts", type=int, default=8, help="rollouts of 10 scenes each")
    parser.add_argument("--seed", type=int, default=7, help="the scenes' seed (not a training seed)")
    parser.add_argument("--quick", action="store_true", help="a smoke run: one rollout")
    args = parser.parse_args()
    torch.set_num_threads(1)
    path = stage2_artifact(args)
    actor, payload = load_fixation_policy(path, "hand")
    threshold = load_artifact(path, kind=ARTIFACT_KIND["hand"])["config"].get("sample_threshold")
    cfg = policy_config(payload, HandFixationConfig, **({} if threshold is None else {"sample_threshold": threshold}))
    detector = make_detector(cfg, None)
    position, confidence = detector.position_keys, detector.confidence_keys
    env = make_policy_env(cfg, seed=args.seed, num_envs=10, detector=detector, keep_privileged=True)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = torch.cat([env.rollout(cfg.episode_length, actor, break_when_any_done=False).reshape(-1)
                        for _ in range(1 if args.quick else args.rollouts)])
    env.close()
    centre = (cfg.image_size - 1) / 2.0
    nxt = td["next"]
    before, after = offsets(td, position, centre), offsets(nxt, position, centre)
    sure = [torch.stack([t[k].reshape(-1) >= SERVO_MIN_CONFIDENCE for k in confidence]).all(0) for t in (td, nxt)]
    near = sure[0] & sure[1] & (before.abs().amax(-1) < NEAR_PX) & (after.abs().amax(-1) < NEAR_PX)
    q_before, q_after = td["q_camera"].reshape(-1, 3).double(), nxt["q_camera"].reshape(-1, 3).double()
    jacobian = torch.linalg.lstsq(q_after[near] - q_before[near], after[near] - before[near]).solution.T  # (4, 3)
    inverse = torch.linalg.pinv(jacobian)
    accepted = nxt["reward"].reshape(-1) > cfg.sample_threshold
    truth = nxt["privileged", "hand_fixation_q_camera"].reshape(-1, 3)[accepted].double()
    q = q_after[accepted]
    true_offset = offsets(nxt["privileged"], position, centre)[accepted]  # the same names under "privileged"
    detected = after[accepted]

    def median_deg(q_camera: torch.Tensor) -> float:
        return float(torch.rad2deg((q_camera - truth).norm(dim=-1)).median())

    raw, by_detector = median_deg(q), median_deg(q - detected @ inverse.T)
    by_truth = median_deg(q - true_offset @ inverse.T)
    error = detected - true_offset
    fixation = [float(true_offset[:, i:i + 2].norm(dim=-1).median()) for i in (0, 2)]
    print(f"{int(near.sum())} transitions fitted J (px/rad):\n{jacobian.numpy().round(1)}")
    print(f"{int(accepted.sum())} steps D would accept: median 3-D error raw {raw:.3f}°, corrected by the detector's "
          f"offsets {by_detector:.3f}°, by the true offsets {by_truth:.3f}°")
    fmt = ",".join
    print(f"hand_eye_targets: accepted={int(accepted.sum())} raw_deg={raw:.3f} detector_corrected_deg={by_detector:.3f} "
          f"truth_corrected_deg={by_truth:.3f} detector_bias_px={fmt(f'{v:.2f}' for v in error.mean(0).tolist())} "
          f"detector_sd_px={fmt(f'{v:.2f}' for v in error.std(0).tolist())} "
          f"fixation_offset_px={fixation[0]:.2f},{fixation[1]:.2f}")


if __name__ == "__main__":
    main()
