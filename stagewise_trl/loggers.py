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

__all__ = ["RunLoggers", "WANDB_MODES"]

WANDB_MODES = ("offline", "online", "disabled")  # every config's wandb_mode


class RunLoggers:
    """CSV (``<out_dir>/logs``) and wandb (``<out_dir>/wandb``) loggers of one trainer run.

    ``config`` is the trainer's (``out_dir``, ``exp_name``, ``seed`` and the ``wandb_*`` fields);
    ``full_config`` the run's whole configuration, logged once as hyperparameters.
    """

    def __init__(self, loggers: list[Any] | None = None) -> None:
        self.loggers: list[Any] = list(loggers or [])  # none until a run opens them

    @classmethod
    def open(cls, config: Any, full_config: Mapping[str, Any], *, new_run: bool,
             csv_dir: str | Path | None = None) -> RunLoggers:
        """``csv_dir``: the CSV logger's folder (default ``<out_dir>/logs``)."""
        from torchrl.record.loggers import CSVLogger

        out_dir = Path(config.out_dir)
        loggers: list[Any] = [CSVLogger(config.exp_name, log_dir=str(csv_dir or out_dir / "logs"))]
        if config.wandb_mode != "disabled":
            from torchrl.record.loggers import WandbLogger

            loggers.append(WandbLogger(getattr(config, "wandb_name", "") or f"{config.exp_name}/seed{config.seed}",
                                       offline=config.wandb_mode == "offline", save_dir=str(out_dir),
                                       project=config.wandb_project, group=config.wandb_group or None,
                                       entity=getattr(config, "wandb_entity", "") or None,
                                       log_env_packages=False, config=dict(full_config)))
        if new_run:
            for lg in loggers:
                lg.log_hparams(flat_dict(full_config))
        return cls(loggers)

    def log_scalar(self, name: str, value: float, step: int) -> None:
        """One scalar to every logger (TorchRL's ``Logger.log_scalar``, fanned out)."""
        self.log({name: value}, step)

    def log(self, metrics: Mapping[str, float], step: int) -> None:
        for lg in self.loggers:
            for name, value in metrics.items():
                lg.log_scalar(name, float(value), step=step)

    def summarize(self, values: Mapping[str, float | None]) -> None:
        """Put a run's results (its tests) in the wandb run's summary, where a dashboard's table reads them."""
        for exp in self._wandb_runs():
            exp.summary.update({k: v for k, v in values.items() if v is not None})

    def log_files(self, *, video: str | Path | None = None, image: str | Path | None = None,
                  step: int | None = None) -> None:
        """Attach a test video (mp4) and a curve (png) to the wandb run (``test/video``, ``test/curve``)."""
        import wandb

        media = {}
        if video is not None and Path(video).is_file():
            media["test/video"] = wandb.Video(str(video), format="mp4")
        if image is not None and Path(image).is_file():
            media["test/curve"] = wandb.Image(str(image))
        for exp in self._wandb_runs():
            if media:
                exp.log(media, step=step)

    def _wandb_runs(self) -> list[Any]:
        return [lg.experiment for lg in self.loggers if hasattr(getattr(lg, "experiment", None), "summary")]

    def close(self) -> None:
        for lg in self.loggers:
            exp = getattr(lg, "experiment", None)
            if hasattr(exp, "finish"):
                exp.finish()
        self.loggers = []
