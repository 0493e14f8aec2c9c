"""Stage 0: train the convolutional autoencoder of the object-free scene (paper §III-C).

A thin command line over :func:`stagewise_trl.stages.autoencoder.run`:

    .venv/bin/python recipes/pretrain_autoencoder.py out=artifacts/autoencoder_64.pt
    .venv/bin/python recipes/pretrain_autoencoder.py num_images=800 epochs=3   # smoke run
    .venv/bin/python recipes/pretrain_autoencoder.py --help                    # every field

If the artifact already exists and was made with the same config, the recipe stops at once
(``overwrite=true`` retrains); a change of calibration settings only recalibrates. Hydra's own files
(``.hydra/``, the log) go to ``<log_dir>/<exp_name>``, beside the CSV log.
"""

from __future__ import annotations

# mujoco picks its GL backend when it is first imported: stagewise_trl sets the headless default.
import stagewise_trl  # noqa: F401

# isort: split
import logging

from stagewise_trl.hydra_config import recipe
from stagewise_trl.stages.autoencoder import PretrainAutoencoderConfig, run


def main(cfg: PretrainAutoencoderConfig) -> dict:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    metrics = run(cfg)
    state = "reused" if metrics["reused"] else "saved"
    print(f"{state} {metrics['artifact']}: " + ", ".join(f"{k}={v:.4g}" for k, v in metrics.items()
                                                      if isinstance(v, float)))
    return metrics


cli = recipe("pretrain_autoencoder", PretrainAutoencoderConfig, run_dir="${log_dir}/${exp_name}",
             description=__doc__)(main)

if __name__ == "__main__":
    cli()
