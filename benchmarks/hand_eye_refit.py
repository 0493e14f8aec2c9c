"""f_η refitted on its own D: does more fitting, or a fresh fit, beat the stage's f_η?

    python benchmarks/hand_eye_refit.py --stages runs/touch/seed0/stages [--steps 20000] [--poses 500] [--hidden 10x5]

``--stages``: a seed's stage cache (``stage2/hand_fixation.pt``; or name it with ``--artifact``). Stage 2's
artifact keeps D, the (q_robot, q_camera) pairs of the hand fixations its reward accepted. On that D, all
scored by stage 2's own test (``hand_eye_error_deg``: the 3-D angle to the analytic hand fixation on
``--poses`` held-out arm poses, the stage's seed):

* ``stage``: the stage's f_η as it is;
* ``continued``: the same net, ``--steps`` more steps at a tenth of the stage's rate and 4× its batch;
* ``fresh``: a new net, ``--steps`` steps at the stage's rate and 4× its batch, the rate on a cosine
  schedule to a hundredth; ``--hidden`` its hidden sizes (default the paper's 10 and 5: does a wider f_η
  fit D's targets closer, and the analytic angles?).

``d_rms_deg``: the root-mean-square residual per joint of the fresh fit on D itself, the scatter of D's
targets around what one net can fit. Last line:
``hand_eye_refit: pairs=<n> hidden=<sizes> stage_deg=<deg> continued_deg=<deg> fresh_deg=<deg> d_rms_deg=<deg>
best_refit_vs_stage=<x>`` (x < 1: a refit is closer to the analytic angles than the stage's f_η).
"""

from __future__ import annotations

# mujoco picks its GL backend when it is first imported: stagewise_trl sets the headless default.
import stagewise_trl  # noqa: F401

# isort: split
import argparse
import copy
from pathlib import Path

import torch

from stagewise_trl.artifacts import load_artifact
from stagewise_trl.hand_eye import HandEyeLearner, hand_eye_error_deg, hand_eye_from_artifact
from stagewise_trl.models.mlp import HandEyeMLP
from stagewise_trl.stages.fixation import ARTIFACT_KIND, HandFixationConfig


def add_stage2_arguments(parser: argparse.ArgumentParser) -> None:
    """``--stages`` / ``--artifact``: where a benchmark reads stage 2's artifact (:func:`stage2_artifact`)."""
    parser.add_argument("--stages", default="runs/touch/seed0/stages", help="a seed's stage cache")
    parser.add_argument("--artifact", default="", help="stage 2's artifact (default: <stages>/stage2/hand_fixation.pt)")


def stage2_artifact(args: argparse.Namespace) -> Path:
    return Path(args.artifact) if args.artifact else Path(args.stages) / "stage2" / "hand_fixation.pt"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_stage2_arguments(parser)
    parser.add_argument("--steps", type=int, default=20_000, help="steps of each refit")
    parser.add_argument("--poses", type=int, default=500, help="held-out arm poses of the test (stage 2's: 500)")
    parser.add_argument("--hidden", default="10x5", help="the fresh net's hidden sizes, e.g. 32x32 (default: the paper's)")
    parser.add_argument("--quick", action="store_true", help="a smoke run: 50 steps, 20 poses")
    args = parser.parse_args()
    steps, poses = (50, 20) if args.quick else (args.steps, args.poses)
    torch.set_num_threads(1)

    artifact = load_artifact(stage2_artifact(args), kind=ARTIFACT_KIND["hand"])
    config, hand_eye = artifact["config"], artifact["payload"]["hand_eye"]
    data = hand_eye["dataset"]
    seed = int(config.get("seed", 0))
    defaults = HandFixationConfig()
    batch = 4 * int(config.get("hand_eye_batch", defaults.hand_eye_batch))
    lr = float(config.get("hand_eye_lr", defaults.hand_eye_lr))
    activation = hand_eye.get("activation", "relu")

    hidden = tuple(int(size) for size in args.hidden.split("x"))

    def learner(model=None, rate=lr) -> HandEyeLearner:
        out = HandEyeLearner(batch_size=batch, lr=rate, seed=seed + 3, model=model, activation=activation)
        out.q_robot, out.q_camera = data["q_robot"].float(), data["q_camera"].float()
        return out

    def error(model) -> float:  # the stage's own test poses (fixation.py: seed + 60 000)
        return hand_eye_error_deg(model, poses=poses, seed=seed + 60_000)["median_deg"]

    stage = hand_eye_from_artifact(hand_eye)
    continuing = learner(copy.deepcopy(stage), rate=lr / 10)
    continuing.fit(steps)
    torch.manual_seed(seed + 3)  # the initial weights HandEyeLearner(seed=seed + 3) gives a net of its own
    refitting = learner(HandEyeMLP(hidden=hidden, activation=activation))
    refitting.fit(steps, final_lr_share=0.01)
    continued, fresh = continuing.model, refitting.model
    with torch.no_grad():
        rms = torch.rad2deg((fresh(data["q_robot"].float()) - data["q_camera"].float()).pow(2).mean().sqrt())
    stage_deg, continued_deg, fresh_deg = error(stage), error(continued), error(fresh)
    print(f"hand_eye_refit: pairs={data['q_robot'].shape[0]} hidden={args.hidden} stage_deg={stage_deg:.3f} "
          f"continued_deg={continued_deg:.3f} fresh_deg={fresh_deg:.3f} d_rms_deg={float(rms):.3f} "
          f"best_refit_vs_stage={min(continued_deg, fresh_deg) / stage_deg:.3f}")


if __name__ == "__main__":
    main()
