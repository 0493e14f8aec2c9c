"""Stage 2: learn to fixate the hand from raw pixels, and the hand-eye map f_η (paper §III-D).

A thin command line over :func:`stagewise_trl.stages.fixation.run_hand_fixation`: DDPG on
``hand_fixation`` with the finger-move difference detector; every (q_robot, q_camera) whose fixation
reward is above ``sample_threshold`` joins D, and f_η (MLP 7-10-5-3, batch 32) is fitted online.

    python recipes/fixate_hand.py                          # ≈15 min on 2 CPU cores
    python recipes/fixate_hand.py total_frames=2400 test_scenes=20     # a smoke run
    python recipes/fixate_hand.py --help                   # every field
"""

from __future__ import annotations

# mujoco picks its GL backend when it is first imported: stagewise_trl sets the headless default.
import stagewise_trl  # noqa: F401

# isort: split
import json
import logging

from stagewise_trl.hydra_config import recipe
from stagewise_trl.plots import plot_fixation_curve
from stagewise_trl.stages.fixation import HandFixationConfig, run_hand_fixation


def main(cfg: HandFixationConfig) -> dict:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    out = run_hand_fixation(cfg)
    hand_eye = {k: v for k, v in out["hand_eye"].items() if k not in ("model", "dataset")}
    print(json.dumps({"test": out["test"], "hand_eye": hand_eye, "wall_s": out["train"].get("wall_s")}, indent=1))
    plot_fixation_curve(out["train"]["eval_history"], f"{cfg.out_dir}/learning_curve.png", "stage 2: hand")
    return {"artifact": out["artifact"], "reused": out["reused"], "train": out["train"], "test": out["test"],
            "hand_eye": hand_eye}


cli = recipe("fixate_hand", HandFixationConfig, run_dir="${out_dir}", description=__doc__)(main)

if __name__ == "__main__":
    cli()
