"""Stage 1: learn to fixate an object from raw pixels (paper §III-C).

A thin command line over :func:`stagewise_trl.stages.fixation.run_object_fixation`; stage 0 (the
object-free autoencoder whose anomaly is the object) is trained first if its artifact is absent,
through the same cached stage function that ``recipes/touch.py`` uses.

    python recipes/fixate_object.py                       # ≈15 min on 2 CPU cores, after stage 0
    python recipes/fixate_object.py total_frames=2400 test_scenes=20   # a smoke run
    python recipes/fixate_object.py --help                # every field
"""

from __future__ import annotations

# mujoco picks its GL backend when it is first imported: stagewise_trl sets the headless default.
import stagewise_trl  # noqa: F401

# isort: split
import dataclasses
import json
import logging

from stagewise_trl.config import param, require
from stagewise_trl.hydra_config import recipe
from stagewise_trl.plots import plot_fixation_curve
from stagewise_trl.stages import autoencoder as stage0
from stagewise_trl.stages.fixation import ObjectFixationConfig, run_object_fixation


@dataclasses.dataclass
class FixateObjectRecipe(ObjectFixationConfig):
    """Stage 1 (object fixation from pixels), with stage 0 made first when needed."""

    autoencoder: str = param("artifacts/autoencoder_64.pt", "stage-0 artifact (made here if absent)")
    ae_num_images: int = param(12_000, "stage 0, if it must be made: object-free renders (stage 0's default)")
    ae_epochs: int = param(50, "stage 0, if it must be made: epochs (stage 0's default)")

    def __post_init__(self) -> None:
        super().__post_init__()
        require(self.ae_num_images >= 20 and self.ae_epochs >= 1, "ae_num_images >= 20 and ae_epochs >= 1")
        self.stage0_config()

    def stage0_config(self) -> stage0.PretrainAutoencoderConfig:
        # one seed for the chain, as in recipes/touch.py: seed 0 here reuses touch.py's seed-0 stage 0
        return stage0.PretrainAutoencoderConfig(image_size=self.image_size, num_images=self.ae_num_images,
                                                epochs=self.ae_epochs, seed=self.seed, threads=self.threads,
                                                out=self.autoencoder,
                                                log_dir=f"{self.out_dir}/stage0", progress=self.progress)


def main(cfg: FixateObjectRecipe) -> dict:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    stage0.run(cfg.stage0_config())
    out = run_object_fixation(cfg, cfg.autoencoder)
    report = {"artifact": out["artifact"], "reused": out["reused"], "train": out["train"], "test": out["test"]}
    print(json.dumps({"test": out["test"], "wall_s": out["train"].get("wall_s")}, indent=1))
    plot_fixation_curve(out["train"]["eval_history"], f"{cfg.out_dir}/learning_curve.png", "stage 1: object")
    return report


cli = recipe("fixate_object", FixateObjectRecipe, run_dir="${out_dir}", description=__doc__)(main)

if __name__ == "__main__":
    cli()
