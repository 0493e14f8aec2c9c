"""Where stage 1's pixel policy stops, and why: the encoder's error against the actor's own residual.

    python benchmarks/fixation_residual.py --stages runs/touch/seed0/stages [--seed 0] [--scenes 200] [--quick]

A pixel policy sees the target through its :class:`~stagewise_trl.models.TargetEncoder`, which regresses the
reward's detector. Its final fixation error on a scene is then the sum of three parts, measured here per camera
at the last step of the noise-free policy on the stage's own held-out scenes (seed ``--seed`` + 50 000, the
stage's test: the policy column is that test's median to the digit):

* ``detector``: the detector's position against the true projection (privileged), on its sure detections;
* ``encoder``: the encoder's position against the detector's (the regression's error, near the centre where
  the policy stops);
* ``reported``: how far from the image centre the encoder itself puts the target there: where the actor
  stops although its own input says the target is off centre. A servo that acted on its input would stop
  where ``reported`` is 0; what it is instead is the actor's residual.

Accuracy, not timing. ``--stages``: a seed's stage cache (``autoencoder_64.pt`` and the stage-1 artifact
``stage1/object_fixation.pt``, or the one ``stage1-<tag>/`` folder's; or name them with ``--artifact`` /
``--autoencoder``). Last line:
``fixation_residual: final_px=<left>,<right> detector_px=<l>,<r> encoder_px=<l>,<r> reported_px=<l>,<r>
sure_share=<l>,<r>`` (medians; sure: the detector's confidence >= 0.5).
"""

from __future__ import annotations

# mujoco picks its GL backend when it is first imported: stagewise_trl sets the headless default.
import stagewise_trl  # noqa: F401

# isort: split
import argparse
from pathlib import Path

import torch
from qfix_accuracy import add_stage1_arguments, stage1_paths  # this folder's scripts: the same arguments
from torchrl.envs import ExplorationType, set_exploration_type

from stagewise_trl.models.fixation import TargetEncoder
from stagewise_trl.stages.fixation import (
    TEST_SEED_OFFSET,
    load_fixation_policy,
    make_policy_env,
    policy_config,
)
from stagewise_trl.stages.qfix import SERVO_MIN_CONFIDENCE, servo_detector

CAMERAS = ("left", "right")


def final_states(artifact: Path, autoencoder: Path, scenes: int, seed: int):
    """(the policy's encoder, the last transition's next state of ``scenes`` noise-free test episodes)."""
    actor, payload = load_fixation_policy(artifact, "object")
    encoder = actor.module.encoder
    if not isinstance(encoder, TargetEncoder):
        raise SystemExit(f"{artifact}: a detector-fed policy has no encoder; this splits a pixel policy's error")
    cfg = policy_config(payload)
    detector = servo_detector(payload, cfg, autoencoder, str(artifact), 0)
    scene_seed = seed + TEST_SEED_OFFSET
    env = make_policy_env(cfg, seed=scene_seed, num_envs=min(scenes, 10), keep_privileged=True, detector=detector)
    env.set_seed(scene_seed)
    ends = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        while sum(len(e) for e in ends) < scenes:
            ends.append(env.rollout(cfg.episode_length, actor, break_when_any_done=False)[:, -1]["next"])
    env.close()
    return encoder, torch.cat(ends)[:scenes], cfg.image_size


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_stage1_arguments(parser)
    parser.add_argument("--seed", type=int, default=0, help="the stage's seed (its test scenes: seed + 50 000)")
    parser.add_argument("--scenes", type=int, default=200, help="held-out scenes (the stage's test: 200)")
    parser.add_argument("--quick", action="store_true", help="a smoke run: 10 scenes")
    args = parser.parse_args()
    artifact, autoencoder = stage1_paths(parser, args)
    torch.set_num_threads(1)
    encoder, end, size = final_states(artifact, autoencoder, 10 if args.quick else args.scenes, args.seed)
    with torch.no_grad():
        encoded = encoder(end["pixels_left"], end["pixels_right"])  # normalised: (px - centre) / (size / 2)
    centre, half = (size - 1) / 2.0, size / 2.0
    parts: dict[str, list[float]] = {k: [] for k in ("final", "detector", "encoder", "reported", "sure")}
    for i, cam in enumerate(CAMERAS):
        truth, detected = end["privileged", f"object_px_{cam}"], end[f"object_px_{cam}"]
        sure = end[f"object_conf_{cam}"][..., 0] >= SERVO_MIN_CONFIDENCE
        reported = encoded[:, 3 * i:3 * i + 2] * half + centre
        parts["final"].append(float((truth - centre).norm(dim=-1).median()))
        parts["detector"].append(float((detected - truth).norm(dim=-1)[sure].median()))
        parts["encoder"].append(float((reported - detected).norm(dim=-1)[sure].median()))
        parts["reported"].append(float((reported - centre).norm(dim=-1)[sure].median()))
        parts["sure"].append(float(sure.float().mean()))
        offset = (truth - centre)[sure].mean(0).tolist()
        print(f"{cam}: final {parts['final'][-1]:.2f} px (mean offset x {offset[0]:+.2f}, y {offset[1]:+.2f}); "
              f"detector vs truth {parts['detector'][-1]:.2f}, encoder vs detector {parts['encoder'][-1]:.2f}, "
              f"the encoder's own offset where the policy stops {parts['reported'][-1]:.2f} px "
              f"(medians over the {int(sure.sum())} sure detections of {len(sure)})")
    print("fixation_residual: " + " ".join(
        f"{name}_px={','.join(f'{v:.2f}' for v in values)}" if name != "sure" else
        f"sure_share={','.join(f'{v:.3f}' for v in values)}" for name, values in parts.items()))


if __name__ == "__main__":
    main()
