"""The main job: the stage-wise pipeline of the paper, stage by stage.

    python recipes/touch.py                      # laptop-CPU defaults
    python recipes/touch.py --out_dir runs/touch --ae_num_images 12000 --ae_epochs 50   # full stage 0

Stages (paper §III; each a library function in stagewise_trl.stages):
  0  autoencoder of the object-free scene                      stages.autoencoder.run
  1  object fixation policy from pixels (DDPG, eq. 6)          not implemented yet
  2  hand fixation policy (DDPG, eq. 7) + hand-eye map f_η      not implemented yet
  3  touch policy with r_cam (DDPG + inverting gradients)       not implemented yet

What runs today: stage 0, then a check of what stage 1 will need — the autoencoder-anomaly
detector locating objects on fresh stage-1 scenes, scored against the privileged projection.
The stages that do not exist yet are listed at the end; nothing is faked. Each stage's
artifact is written atomically under ``out_dir``; a rerun with the same settings reuses it.
"""

from __future__ import annotations

# mujoco picks its GL backend when it is first imported: stagewise_trl sets the headless default.
import stagewise_trl  # noqa: F401

# isort: split
import dataclasses
import json
from pathlib import Path

import torch

from stagewise_trl.artifacts import atomic_write_text
from stagewise_trl.config import choice, param, parse_config, require, to_dict
from stagewise_trl.evaluation import score_detector
from stagewise_trl.models import load_autoencoder
from stagewise_trl.stages import autoencoder as stage0
from stagewise_trl.tasks import PROTOCOLS, make_env
from stagewise_trl.transforms import AnomalyDetector

REWARDS = ("r_cam", "r_cart", "r_sparsePen")
MISSING_STAGES = (
    "stage 1: object fixation policy from pixels (DDPG with the eq. 6 reward) and q_fix on the touch scene",
    "stage 2: hand fixation policy (eq. 7 reward) and the hand-eye map f_eta learned from its fixations",
    "stage 3: touch policy with r_cam / r_cart / r_sparsePen, the P1/P2 protocols and the paper's table",
)


@dataclasses.dataclass
class TouchPipelineConfig:
    """Stage-wise palm-touch learning (de La Bourdonnaye et al., 2018)."""

    out_dir: str = param("runs/touch", "folder for every stage's artifacts and logs")
    reward: str = param("r_cam", "touch reward: r_cam (paper's method) | r_cart | r_sparsePen (baselines)")
    protocol: str = param("P1", "touch protocol: P1 (one initial pose) | P2 (uniform initial joints) (paper)")
    image_size: int = param(64, "camera image size (our choice)")
    seed: int = param(0, "seed of every stage")
    ae_num_images: int = param(2400, "stage 0: object-free renders (our choice; small for a laptop CPU, "
                                     "the full run uses 12000)")
    ae_epochs: int = param(40, "stage 0: training epochs (our choice; the full run uses 50)")
    check_scenes: int = param(40, "detection check: fresh object-fixation scenes (our choice)")
    threads: int = param(1, "torch threads (1 is fastest on a shared 2-core CPU)")
    progress: bool = param(True, "tqdm progress bars (our choice)")

    def __post_init__(self):
        choice("reward", self.reward, REWARDS)
        choice("protocol", self.protocol, PROTOCOLS)
        require(self.image_size > 0, f"image_size must be > 0, got {self.image_size}")
        require(self.ae_num_images >= 20 and self.ae_epochs >= 1, "ae_num_images ≥ 20 and ae_epochs ≥ 1")
        require(self.check_scenes >= 1, f"check_scenes must be ≥ 1, got {self.check_scenes}")
        self.stage0_config()  # every stage's config is validated now, before any stage runs

    def stage0_config(self) -> stage0.PretrainAutoencoderConfig:
        out = Path(self.out_dir)
        return stage0.PretrainAutoencoderConfig(
            image_size=self.image_size, num_images=self.ae_num_images, epochs=self.ae_epochs, seed=self.seed,
            threads=self.threads, out=str(out / f"autoencoder_{self.image_size}.pt"), log_dir=str(out / "logs"),
            progress=self.progress)


@torch.no_grad()
def check_object_detection(cfg: TouchPipelineConfig, autoencoder_path: Path) -> dict:
    """Pixel error of the anomaly detector on fresh stage-1 scenes (objects in view only).

    The privileged projection scores the detector here; nothing of it reaches the detector.
    """
    detector = AnomalyDetector(load_autoencoder(autoencoder_path, image_size=cfg.image_size))
    env = make_env("object_fixation", num_envs=4, seed=cfg.seed + 10_000, image_size=cfg.image_size)
    scenes = torch.cat([env.reset() for _ in range(max(1, cfg.check_scenes // 4))])
    env.close()
    score = score_detector(detector, scenes, "object")
    return {k: score[k] for k in ("visible_views", "median", "p90", "visible_unsure")}


def main(cfg: TouchPipelineConfig) -> dict:
    torch.set_num_threads(cfg.threads)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    print(f"[stage 0] autoencoder of the object-free scene -> {out}")
    ae_path = Path(stage0.run(cfg.stage0_config())["artifact"])
    print("[check] anomaly detection on fresh stage-1 scenes (privileged truth for scoring only)")
    detection = check_object_detection(cfg, ae_path)
    print("        " + ", ".join(f"{k}={v:.3g}" for k, v in detection.items()))
    summary = {"config": to_dict(cfg), "stage0_artifact": str(ae_path), "object_detection": detection,
               "missing": list(MISSING_STAGES)}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    print(f"\nNot implemented yet (no result is reported for them; requested reward {cfg.reward}, "
          f"protocol {cfg.protocol}):")
    for line in MISSING_STAGES:
        print(f"  - {line}")
    print(f"summary: {out / 'summary.json'}")
    return summary


if __name__ == "__main__":
    main(parse_config(TouchPipelineConfig))
