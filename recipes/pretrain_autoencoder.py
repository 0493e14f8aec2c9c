"""Stage 0: train the convolutional autoencoder of the object-free scene (paper §III-C).

A thin command line over :func:`stagewise_trl.stages.autoencoder.run`:

    .venv/bin/python recipes/pretrain_autoencoder.py --out artifacts/autoencoder_64.pt
    .venv/bin/python recipes/pretrain_autoencoder.py --num_images 800 --epochs 3   # smoke run

If the artifact already exists and was made with the same config, the recipe stops at once
(``--overwrite true`` retrains); a change of calibration settings only recalibrates.
"""

from __future__ import annotations

# mujoco picks its GL backend when it is first imported: stagewise_trl sets the headless default.
import stagewise_trl  # noqa: F401

# isort: split
import logging

from stagewise_trl.config import parse_config
from stagewise_trl.stages.autoencoder import PretrainAutoencoderConfig, run


def main(argv: list[str] | None = None) -> dict:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    metrics = run(parse_config(PretrainAutoencoderConfig, argv))
    state = "reused" if metrics["reused"] else "saved"
    print(f"{state} {metrics['artifact']}: " + ", ".join(f"{k}={v:.4g}" for k, v in metrics.items()
                                                      if isinstance(v, float)))
    return metrics


if __name__ == "__main__":
    main()
