"""The main job: the paper's stage-wise pipeline, stage 0 to stage 3, on one command.

    python recipes/touch.py                                   # laptop-CPU defaults, the whole chain
    python recipes/touch.py --reward r_cart --protocol P2     # a baseline (needs no stage 0-2)

Stages (paper §III; each a cached, resumable library function in ``stagewise_trl.stages``):
  0  autoencoder of the object-free scene                   stages.autoencoder.run
  1  object fixation from pixels (eq. 6)                     stages.fixation.run_object_fixation
  2  hand fixation from pixels (eq. 7), D and f_η            stages.fixation.run_hand_fixation
  q_fix  stage 1's policy fixating the ball                  stages.qfix.compute_q_fix
  3  touching with r_cam / r_cam_oracle / r_cart / r_sparsePen   stages.touch.run_touch

Only r_cam needs stages 0-2. Every stage's artifact lives under ``out_dir`` and is reused when its
configuration matches; a killed run (even with SIGKILL) continues where it stopped when the same
command is run again. The result: ``out_dir/summary.json``, the stage-3 ``results.json`` and
``touch_curve.png``, and the test success printed at the end.
"""

from __future__ import annotations

# mujoco picks its GL backend when it is first imported: stagewise_trl sets the headless default.
import stagewise_trl  # noqa: F401

# isort: split
import dataclasses
import json
import logging
import time
from pathlib import Path

import torch

from stagewise_trl.artifacts import atomic_write_text
from stagewise_trl.config import choice, param, parse_config, require, to_dict
from stagewise_trl.models import HandEyeMLP
from stagewise_trl.stages import autoencoder as stage0
from stagewise_trl.stages.fixation import (
    HandFixationConfig,
    ObjectFixationConfig,
    run_hand_fixation,
    run_object_fixation,
)
from stagewise_trl.stages.qfix import compute_q_fix
from stagewise_trl.stages.touch import ALGORITHMS, REWARDS, TouchConfig, needs_stages, run_touch
from stagewise_trl.tasks import PROTOCOLS


@dataclasses.dataclass
class TouchPipelineConfig:
    """Stage-wise palm-touch learning (de La Bourdonnaye et al., 2018), stages 0-3."""

    out_dir: str = param("runs/touch", "folder for every stage's artifacts and logs")
    reward: str = param("r_cam", "touch reward: " + " | ".join(REWARDS) + " (r_cam: the paper's method)")
    protocol: str = param("P1", "touch protocol: " + " | ".join(PROTOCOLS) + " (paper)")
    algorithm: str = param("ddpg", "stage-3 algorithm: " + " | ".join(ALGORITHMS) + " (paper: ddpg)")
    image_size: int = param(64, "camera image size of stages 0-2 (our choice)")
    seed: int = param(0, "seed of every stage")
    ae_num_images: int = param(2400, "stage 0: object-free renders (our choice for a laptop; full: 12000)")
    ae_epochs: int = param(40, "stage 0: training epochs (our choice for a laptop; full: 50)")
    fixation_frames: int = param(24_000, "stages 1 and 2: env steps each (our choice for a laptop; "
                                         "recipes/fixate_*.py default 48 000)")
    fixation_test_scenes: int = param(200, "stages 1 and 2: held-out test scenes of the final evaluation (issue: 200)")
    q_fix_starts: int = param(10, "q_fix: initial gazes the stage-1 policy fixates the ball from (our choice)")
    touch_episodes: int = param(600, "stage 3: training episodes (our choice; paper P1 4000, P2 40 000)")
    test_episodes: int = param(0, "stage 3: test episodes, 0 = the paper's (P1 300 + 300 perturbed, P2 1000)")
    ball_xy: tuple[float, ...] = param((0.6, 0.1), "ball position on the table, m (our choice)")
    threads: int = param(1, "torch threads (1 is fastest on a shared 2-core CPU)")
    wandb_mode: str = param("offline", "wandb: offline | online | disabled")
    progress: bool = param(True, "tqdm progress bars (our choice)")

    def __post_init__(self):
        choice("reward", self.reward, REWARDS)
        choice("protocol", self.protocol, PROTOCOLS)
        require(self.image_size > 0, f"image_size must be > 0, got {self.image_size}")
        require(self.ae_num_images >= 20 and self.ae_epochs >= 1, "ae_num_images ≥ 20 and ae_epochs ≥ 1")
        require(self.q_fix_starts >= 1, f"q_fix_starts must be ≥ 1, got {self.q_fix_starts}")
        # every stage's config is validated now, before any stage runs (bad values fail at start-up)
        self.stage0_config()
        self.object_config()
        self.hand_config()
        self.touch_config()

    def _fixation_common(self) -> dict:
        frames = self.fixation_frames
        batch = ObjectFixationConfig.frames_per_batch  # evaluations and checkpoints on its multiples
        return dict(image_size=self.image_size, total_frames=frames, seed=self.seed, threads=self.threads,
                    wandb_mode=self.wandb_mode, progress=self.progress, test_scenes=self.fixation_test_scenes,
                    eval_every_frames=max(batch, frames // 8 // batch * batch),
                    checkpoint_every_frames=max(batch, frames // 4 // batch * batch))

    def stage0_config(self) -> stage0.PretrainAutoencoderConfig:
        out = Path(self.out_dir)
        return stage0.PretrainAutoencoderConfig(
            image_size=self.image_size, num_images=self.ae_num_images, epochs=self.ae_epochs, seed=self.seed,
            threads=self.threads, out=str(out / f"autoencoder_{self.image_size}.pt"), log_dir=str(out / "logs"),
            progress=self.progress)

    def object_config(self) -> ObjectFixationConfig:
        return ObjectFixationConfig(out_dir=str(Path(self.out_dir) / "stage1"), **self._fixation_common())

    def hand_config(self) -> HandFixationConfig:
        return HandFixationConfig(out_dir=str(Path(self.out_dir) / "stage2"), **self._fixation_common())

    def touch_config(self) -> TouchConfig:
        return TouchConfig(out_dir=str(Path(self.out_dir) / f"stage3_{self.reward}_{self.protocol}_{self.algorithm}"),
                           reward=self.reward, protocol=self.protocol, algorithm=self.algorithm,
                           train_episodes=self.touch_episodes, test_episodes=self.test_episodes,
                           ball_xy=tuple(self.ball_xy), seed=self.seed, threads=self.threads,
                           wandb_mode=self.wandb_mode, progress=self.progress)


def main(cfg: TouchPipelineConfig) -> dict:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    torch.set_num_threads(cfg.threads)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary: dict = {"config": to_dict(cfg), "stages": {}}
    t0 = time.perf_counter()
    q_fix = f_eta = None
    if needs_stages(cfg.reward):
        print(f"[stage 0] autoencoder of the object-free scene -> {out}")
        s0 = stage0.run(cfg.stage0_config())
        summary["stages"]["0"] = {"artifact": s0["artifact"], "reused": s0["reused"], "val_loss": s0.get("val_loss")}
        print("[stage 1] object fixation from pixels")
        s1 = run_object_fixation(cfg.object_config(), s0["artifact"])
        summary["stages"]["1"] = {"artifact": s1["artifact"], "reused": s1["reused"], "test": s1["test"]["policy"]}
        print("[stage 2] hand fixation from pixels, D and f_eta")
        s2 = run_hand_fixation(cfg.hand_config())
        hand_eye = {k: v for k, v in s2["hand_eye"].items() if k not in ("model", "dataset")}
        summary["stages"]["2"] = {"artifact": s2["artifact"], "reused": s2["reused"], "test": s2["test"]["policy"],
                                  "hand_eye": hand_eye}
        print("[q_fix] stage-1 policy fixating the ball on the touch scene")
        fix = compute_q_fix(s1["artifact"], ball_xy=tuple(cfg.ball_xy), starts=cfg.q_fix_starts, seed=cfg.seed)
        summary["stages"]["q_fix"] = fix
        q_fix = torch.tensor(fix["q_fix"])
        f_eta = HandEyeMLP()
        f_eta.load_state_dict(s2["hand_eye"]["model"])
        print(f"        q_fix = {[round(v, 2) for v in fix['q_fix_deg']]} deg, {fix['error_deg']:.2f} deg from the "
              f"analytic fixation; f_eta median error {hand_eye['error']['median_deg']:.2f} deg")
    print(f"[stage 3] touching with {cfg.reward}, protocol {cfg.protocol}, {cfg.algorithm}")
    results = run_touch(cfg.touch_config(), q_fix=q_fix, f_eta=f_eta)
    summary["stages"]["3"] = {k: results[k] for k in ("test", "train_episodes", "wall_s", "random_policy_touch_rate")}
    summary["wall_s"] = time.perf_counter() - t0
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1))
    print(f"\ntest success ({cfg.reward}, {cfg.protocol}; random policy "
          f"{results['random_policy_touch_rate']:.1%}):")
    for which, tests in results["test"].items():
        for name, t in tests.items():
            print(f"  {which:>4} policy, {name:>14}: {t['success_rate']:6.1%} of {t['episodes']} episodes "
                  f"(palm facing {t['palm_facing_share']:.0%} of touches, other-link contact {t['other_link_contact_rate']:.0%})")
    print(f"summary: {out / 'summary.json'}  ({summary['wall_s'] / 60:.1f} min)")
    return summary


if __name__ == "__main__":
    main(parse_config(TouchPipelineConfig))
