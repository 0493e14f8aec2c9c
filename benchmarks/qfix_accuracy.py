"""q_fix against the analytic ball fixation: the stage-1 policy's gaze alone and polished by the detector servo.

    python benchmarks/qfix_accuracy.py --stages runs/touch/seed0/stages [--iterations 3] [--held-out 16]

``--stages``: a seed's stage cache (``autoencoder_64.pt`` and ``stage1/object_fixation.pt``; or name them
with ``--autoencoder`` / ``--artifact``). Both paths fixate the same ball from the same 10 starts in one
episode: the policy's gaze is what ``q_fix_servo=0`` (the paper) uses, the servo continues from it
(``stagewise_trl.stages.qfix.servo_to_detection``). ``--held-out``: also the first N of ``ball=random``'s
held-out test positions (0: none). ``--scenes``: also stage 1's own task, ``object_fixation`` (random
objects above the table, each robot its own scene: one Jacobian, one intercept per robot), on N
held-out scenes (seed ``--seed`` + 50 000, as stage 1's test), the policy alone and then the servo in
the same episodes. Last line:
``qfix_accuracy: policy_error_deg=<deg> servo_error_deg=<deg> [held_out_policy_median_deg=<deg>
held_out_servo_median_deg=<deg>] [scenes_policy_median_px=<px> scenes_servo_median_px=<px>] servo_s=<s>``
(errors: the 3-joint angle to the analytic fixation; px: both cameras' median final error; servo_s: the
servo call's seconds beyond the policy-alone call's, at the fixed ball).
"""

from __future__ import annotations

# mujoco picks its GL backend when it is first imported: stagewise_trl sets the headless default.
import stagewise_trl  # noqa: F401

# isort: split
import argparse
import time
from pathlib import Path

import torch
from torchrl.envs import ExplorationType, set_exploration_type
from torchrl.envs.utils import step_mdp

from stagewise_trl.evaluation import FixationError, fixation_summary
from stagewise_trl.stages.fixation import (
    TEST_SEED_OFFSET,
    load_fixation_policy,
    make_policy_env,
    policy_config,
)
from stagewise_trl.stages.qfix import (
    compute_q_fix,
    compute_q_fix_pool,
    servo_detector,
    servo_episode_length,
    servo_to_detection,
)
from stagewise_trl.stages.touch import TouchConfig, ball_positions


def scene_errors(artifact: Path, autoencoder: Path, iterations: int, scenes: int, seed: int) -> dict[str, dict]:
    """Final pixel errors on ``scenes`` object_fixation scenes: the policy alone, and the policy then the servo."""
    actor, payload = load_fixation_policy(artifact, "object")
    steps = payload["env"]["episode_length"]
    cfg = policy_config(payload, episode_length=servo_episode_length(steps, iterations))
    detector = servo_detector(payload, cfg, autoencoder, str(artifact), iterations)
    scene_seed = seed + TEST_SEED_OFFSET
    evaluation = FixationError(lambda: make_policy_env(cfg, seed=scene_seed, num_envs=min(scenes, 10),
                                                       keep_privileged=True, detector=detector),
                               target="object", max_steps=steps, image_size=cfg.image_size)
    generator = torch.Generator().manual_seed(seed)

    def servo(env, roll):
        return servo_to_detection(env, step_mdp(roll[:, -1]), iterations, position_keys=detector.position_keys,
                                  confidence_keys=detector.confidence_keys, image_size=cfg.image_size,
                                  same_scene=False, generator=generator)["state"]

    with set_exploration_type(ExplorationType.DETERMINISTIC):
        alone = evaluation.final_errors(actor, episodes=scenes, seed=scene_seed)
        polished = evaluation.final_errors(actor, episodes=scenes, seed=scene_seed, finish=servo)
    evaluation.close()
    return {"policy": fixation_summary(alone), "servo": fixation_summary(polished)}


def add_stage1_arguments(parser: argparse.ArgumentParser) -> None:
    """``--stages`` / ``--artifact`` / ``--autoencoder``: where a benchmark reads stages 0-1 (:func:`stage1_paths`)."""
    parser.add_argument("--stages", type=Path, help="a seed's stage cache folder")
    parser.add_argument("--artifact", type=Path, help="the stage-1 artifact (default: <stages>/stage1/object_fixation.pt, "
                                                      "else the one stage1-<tag>/ folder's)")
    parser.add_argument("--autoencoder", type=Path, help="the stage-0 artifact (default <stages>/autoencoder_64.pt)")


def stage1_paths(parser: argparse.ArgumentParser, args: argparse.Namespace) -> tuple[Path, Path]:
    """(stage 1's artifact, stage 0's) from :func:`add_stage1_arguments`' options."""
    if args.stages is None and (args.artifact is None or args.autoencoder is None):
        parser.error("give --stages, or both --artifact and --autoencoder")
    artifact = args.artifact
    if artifact is None:  # a stage 1 of non-default settings lives in a tagged folder
        default = args.stages / "stage1" / "object_fixation.pt"
        found = [default] if default.is_file() else sorted(args.stages.glob("stage1-*/object_fixation.pt"))
        if len(found) != 1:
            parser.error(f"{len(found)} stage-1 artifacts under {args.stages} ({[str(p) for p in found]}): "
                         "name one with --artifact")
        artifact = found[0]
    return artifact, args.autoencoder or args.stages / "autoencoder_64.pt"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_stage1_arguments(parser)
    parser.add_argument("--iterations", type=int, default=3, help="servo iterations (the laptop budget's q_fix_servo)")
    parser.add_argument("--held-out", type=int, default=16, help="held-out ball positions of ball=random (0: none)")
    parser.add_argument("--scenes", type=int, default=0, help="object_fixation held-out scenes (0: none)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the starts (the stage's seed)")
    args = parser.parse_args()
    artifact, autoencoder = stage1_paths(parser, args)
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    alone = compute_q_fix(artifact, seed=args.seed)
    alone_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    servo = compute_q_fix(artifact, seed=args.seed, servo_iterations=args.iterations, autoencoder=autoencoder)
    servo_s = time.perf_counter() - t0 - alone_s
    assert servo["policy"]["q_fix"] == alone["q_fix"]  # the servo continues the policy's own episode
    print(f"fixed ball: the policy's gaze {alone['error_deg']:.3f} deg off, after the servo {servo['error_deg']:.3f} deg "
          f"(per joint {[round(v, 3) for v in servo['error_deg_per_joint']]})")
    line = f"qfix_accuracy: policy_error_deg={alone['error_deg']:.3f} servo_error_deg={servo['error_deg']:.3f}"
    if args.held_out:
        held_out = ball_positions(TouchConfig(ball="random"))["test"][: args.held_out]
        pool = compute_q_fix_pool(artifact, held_out, seed=args.seed, servo_iterations=args.iterations,
                                  autoencoder=autoencoder)
        print(f"{len(held_out)} held-out positions: the policy's median {pool['policy']['median_error_deg']:.3f} "
              f"(p90 {pool['policy']['p90_error_deg']:.3f}) deg, after the servo {pool['median_error_deg']:.3f} "
              f"(p90 {pool['p90_error_deg']:.3f}) deg")
        line += (f" held_out_policy_median_deg={pool['policy']['median_error_deg']:.3f}"
                 f" held_out_servo_median_deg={pool['median_error_deg']:.3f}")
    if args.scenes:
        errors = scene_errors(artifact, autoencoder, args.iterations, args.scenes, args.seed)
        medians = {}
        for name, e in errors.items():
            medians[name] = (e["final_median_px_left"] + e["final_median_px_right"]) / 2
            print(f"{args.scenes} object_fixation scenes, {name}: median {e['final_median_px_left']:.2f} / "
                  f"{e['final_median_px_right']:.2f} px, p90 {e['final_p90_px_left']:.2f} / "
                  f"{e['final_p90_px_right']:.2f} px (left / right), within 2 px in both {e['within_2px_both']:.1%}, "
                  f"lost {e['lost_share']:.1%}")
        line += f" scenes_policy_median_px={medians['policy']:.2f} scenes_servo_median_px={medians['servo']:.2f}"
    print(f"{line} servo_s={servo_s:.2f}")


if __name__ == "__main__":
    main()
