"""The training loop's loggers: TorchRL's CSVLogger always, its WandbLogger unless wandb is disabled.

Metrics are scalars under ``train/``, ``eval/`` and ``time/`` (TorchRL's sota convention), logged to
every logger at once. A new run logs its configuration as hyperparameters; a resumed run does not
log them again. wandb runs are offline by default (``wandb sync`` uploads them later).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from stagewise_trl.config import flat_dict

__all__ = ["RunLoggers"]


class RunLoggers:
    """CSV (``<out_dir>/logs``) and wandb (``<out_dir>/wandb``) loggers of one trainer run.

    ``config`` is the trainer's (``out_dir``, ``exp_name``, ``seed`` and the ``wandb_*`` fields);
    ``full_config`` the run's whole configuration, logged once as hyperparameters.
    """

    def __init__(self, loggers: list[Any] | None = None) -> None:
        self.loggers: list[Any] = list(loggers or [])  # none until a run opens them

    @classmethod
    def open(cls, config: Any, full_config: Mapping[str, Any], *, new_run: bool) -> RunLoggers:
        from torchrl.record.loggers import CSVLogger

        out_dir = Path(config.out_dir)
        loggers: list[Any] = [CSVLogger(config.exp_name, log_dir=str(out_dir / "logs"))]
        if config.wandb_mode != "disabled":
            from torchrl.record.loggers import WandbLogger

            loggers.append(WandbLogger(config.wandb_name or f"{config.exp_name}/seed{config.seed}",
                                       offline=config.wandb_mode == "offline", save_dir=str(out_dir),
                                       project=config.wandb_project, group=config.wandb_group or None,
                                       log_env_packages=False, config=dict(full_config)))
        if new_run:
            for lg in loggers:
                lg.log_hparams(flat_dict(full_config))
        return cls(loggers)

    def log(self, metrics: Mapping[str, float], step: int) -> None:
        for lg in self.loggers:
            for name, value in metrics.items():
                lg.log_scalar(name, float(value), step=step)

    def close(self) -> None:
        for lg in self.loggers:
            exp = getattr(lg, "experiment", None)
            if hasattr(exp, "finish"):
                exp.finish()
        self.loggers = []
