"""Stage 0: the convolutional autoencoder of the object-free scene (paper §III-C).

Collects renders of the stage-1 scene *without* object from random camera poses (each reset
draws a random gaze, then random camera actions widen it), trains a :class:`ConvAutoencoder`
on them, calibrates the anomaly detector's confidence reference on held-out renders, logs the
loss to CSV (torchrl ``CSVLogger``) and writes an atomic artifact holding the weights,
architecture, image size, config and metrics. The artifact is what ``AnomalyDetector`` /
``load_autoencoder`` read.

:func:`run` is the stage, cached by its configuration: an artifact of the same training config is
reused, one that differs only in calibration settings is recalibrated without retraining, and
anything else (another config, a corrupt file) is retrained.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path
from types import SimpleNamespace

import torch
from tqdm import tqdm

from stagewise_trl.artifacts import ArtifactError, load_artifact
from stagewise_trl.config import (
    ConfigError,
    choice,
    from_dict,
    param,
    require,
    result_key,
    to_dict,
    usable_cores,
)
from stagewise_trl.loggers import WANDB_MODES, RunLoggers
from stagewise_trl.models import ConvAutoencoder, load_autoencoder, save_autoencoder, to_float_image
from stagewise_trl.stages.cache import stage_lock
from stagewise_trl.tasks import make_env
from stagewise_trl.transforms import AnomalyDetector

__all__ = ["PretrainAutoencoderConfig", "run", "collect_object_free_images", "train", "calibrate", "recalibrate",
           "artifact_key"]

log = logging.getLogger("stagewise_trl.stages.autoencoder")


@dataclasses.dataclass
class PretrainAutoencoderConfig:
    """Stage 0: object-free autoencoder for the anomaly-based object detector."""

    image_size: int = param(64, "camera image size in pixels (our choice; must match the fixation envs)")
    num_images: int = param(12000, "object-free renders to collect, both cameras counted (our choice)")
    steps_per_episode: int = param(10, "random camera actions after each reset while collecting (our choice): "
                                       "covers gazes the fixation policy reaches, not only the reset's")
    head_range_share: float = param(0.0, "share of the renders whose episode starts from a gaze uniform over the "
                                         "head's whole joint range (ours: the autoencoder then knows every view a "
                                         "fixation policy can reach, so none shows it a confident false anomaly; "
                                         "0: gazes near the objects' places only)", legacy=0.0)
    num_envs: int = param(4, "envs stepped as one batch while collecting (our choice)")
    val_fraction: float = param(0.1, "held-out share of the renders for the validation loss (our choice)")
    channels: tuple[int, ...] = param((16, 32, 64, 128),
                                      "conv channels per stride-2 layer (our choice; paper gives none)")
    latent_dim: int = param(128, "dense bottleneck size (our choice): small enough not to reconstruct new objects")
    loss: str = param("l1", "reconstruction loss 'l1' or 'mse' (our choice: l1 matches the |I - AE(I)| error used)")
    epochs: int = param(50, "passes over the training renders (our choice: the detector's object p90 error is "
                            "1.1-1.4 px after 50 at a constant rate; 30 on the cosine schedule, the laptop budget's, "
                            "give 1.2-1.8 px in 40 % less time: benchmarks/RESULTS.md)")
    batch_size: int = param(64, "minibatch size (our choice)")
    lr: float = param(1e-3, "Adam learning rate, the peak of a cosine schedule (our choice; cosine: 2e-3)")
    lr_schedule: str = param("constant", "learning rate over the updates: constant | cosine (annealed to 0 by the last "
                                         "update, so fewer epochs end settled: epochs=30 lr=2e-3 lr_schedule=cosine; "
                                         "a run of a few hundred updates learns better at a constant rate). Our "
                                         "choice: constant", legacy="constant")
    bandwidth: float = param(2.5, "KDE bandwidth (px) of the detector calibrated here (our choice, "
                                  "= AnomalyDetector's default)")
    opening_radius: int = param(1, "error-map opening of that detector (= AnomalyDetector's default)")
    calibration_quantile: float = param(0.95, "object-free peak-mass quantile stored as the detector's "
                                              "confidence-0.5 reference: that share of empty views comes out "
                                              "unsure (our choice; the trade-off against missed objects is in "
                                              "the README)")
    seed: int = param(1, "seed of the envs and of the training")
    threads: int = param(1, "torch threads; 0: one per core (our choice: 1, the fastest on a shared CPU; on idle "
                            "cores 2 threads train 1.6-2x faster here; the weights are the same to the bit, or to float "
                            "rounding on CPUs whose convolution kernels split a reduction by thread)",
                         affects_result=False)
    out: str = param("artifacts/autoencoder_64.pt", "artifact path", affects_result=False)
    log_dir: str = param("runs", "CSVLogger folder", affects_result=False)
    exp_name: str = param("pretrain_autoencoder", "CSVLogger experiment name", affects_result=False)
    wandb_mode: str = param("offline", "wandb: offline | online | disabled (the losses; offline: no account needed)",
                            affects_result=False)
    wandb_group: str = param("", "wandb group (our choice: none)", affects_result=False)
    wandb_project: str = param("stagewise_trl", "wandb project (our choice)", affects_result=False)
    wandb_entity: str = param("", "wandb entity: a user or team (empty: wandb's default)", affects_result=False)
    overwrite: bool = param(False, "retrain even if --out already holds an artifact of this config",
                            affects_result=False)
    progress: bool = param(True, "tqdm progress bars (our choice)", affects_result=False)

    def __post_init__(self):
        down = 2 ** len(self.channels)
        require(self.image_size > 0 and self.image_size % down == 0,
                f"image_size {self.image_size} must be a positive multiple of {down} (2 ** len(channels))")
        require(self.num_images >= 20, f"num_images {self.num_images} must be >= 20")
        require(self.steps_per_episode >= 0, "steps_per_episode must be >= 0")
        require(0.0 <= self.head_range_share <= 1.0, f"head_range_share must lie in [0, 1], got {self.head_range_share}")
        require(self.num_envs >= 1, "num_envs must be >= 1")
        require(0.0 < self.val_fraction < 0.5, f"val_fraction {self.val_fraction} must lie in (0, 0.5)")
        require(self.latent_dim > 0 and all(c > 0 for c in self.channels), "latent_dim and channels must be > 0")
        require(self.loss in ("l1", "mse"), f"unknown loss {self.loss!r}; valid: 'l1', 'mse'")
        require(self.epochs >= 1 and self.batch_size >= 1 and self.lr > 0, "epochs, batch_size, lr must be > 0")
        choice("lr_schedule", self.lr_schedule, LR_SCHEDULES)
        require(self.bandwidth > 0, "bandwidth must be > 0")
        require(self.threads >= 0, f"threads must be >= 0 (0: one per core), got {self.threads}")
        require(0.5 <= self.calibration_quantile < 1.0,
                f"calibration_quantile {self.calibration_quantile} must lie in [0.5, 1)")
        require(self.opening_radius >= 0, "opening_radius must be >= 0")
        choice("wandb_mode", self.wandb_mode, WANDB_MODES)


LR_SCHEDULES = ("constant", "cosine")

# fields that change only the post-training calibration: a change recalibrates, no retraining
_CALIBRATION_ONLY = ("calibration_quantile", "bandwidth", "opening_radius")


def artifact_key(saved_config: dict) -> dict:
    """What an artifact's autoencoder depends on, from its saved config: a field added since the artifact was
    made reads as its ``legacy`` value (what it was made with) and, there, is left out, so the artifact keeps
    the key it had (stage 1's cache key holds this too)."""
    try:
        return result_key(from_dict(PretrainAutoencoderConfig, saved_config))
    except (ConfigError, TypeError) as err:  # a config this version no longer accepts
        raise ArtifactError(f"stage-0 config of another version ({err})") from err


def recalibrate(cfg: PretrainAutoencoderConfig, out: Path, metrics: dict) -> dict:
    """Redo the calibration of a trained artifact on the same validation renders (same seed)."""
    log.info("%s: same training config, new calibration settings: recalibrating (no retraining)", out)
    model = load_autoencoder(out, image_size=cfg.image_size)
    _, val, _ = split(cfg, collect_object_free_images(cfg))
    metrics = {**metrics, **calibrate(model, val, cfg)}
    save_autoencoder(out, model, config=to_dict(cfg), metrics=metrics)
    log.info("saved %s: reference_mass=%.4g", out, metrics["reference_mass"])
    return metrics


def collect_object_free_images(cfg: PretrainAutoencoderConfig) -> torch.Tensor:
    """(N, H, W, 3) uint8 renders of the scene without object, both cameras, random gazes.

    ``head_range_share`` of them come last, from episodes that start anywhere in the head's range."""
    wide = int(round(cfg.head_range_share * cfg.num_images))
    frames: list[torch.Tensor] = []
    # the random camera actions come from torch's global generator (the action spec's rand()): seed it
    # here, in a forked state, so the same config collects the same renders whatever ran before
    with torch.random.fork_rng(devices=[]), tqdm(total=cfg.num_images, desc="stage 0 collect", unit="img",
                                                 disable=not cfg.progress) as bar:
        torch.manual_seed(cfg.seed)
        for gaze, count in (("near_target", cfg.num_images - wide), ("head_range", wide)):
            if count == 0:
                continue
            env = make_env("object_fixation", num_envs=cfg.num_envs, image_size=cfg.image_size, seed=cfg.seed,
                           with_object=False, initial_gaze=gaze)
            n = 0
            while n < count:
                # rollout resets first (a new random gaze), then takes random camera actions
                td = env.rollout(cfg.steps_per_episode + 1, break_when_any_done=False)
                imgs = torch.stack([td["pixels_left"], td["pixels_right"]], 0).reshape(
                    -1, cfg.image_size, cfg.image_size, 3)[: count - n]
                frames.append(imgs)
                n += imgs.shape[0]
                bar.update(imgs.shape[0])
            env.close()
    return torch.cat(frames)


def _loss(cfg, recon, x):
    return (recon - x).abs().mean() if cfg.loss == "l1" else (recon - x).pow(2).mean()


@torch.no_grad()
def validation_loss(model: ConvAutoencoder, images: torch.Tensor, cfg: PretrainAutoencoderConfig) -> float:
    model.eval()
    total = 0.0
    for chunk in images.split(256):
        x = to_float_image(chunk)
        total += float(_loss(cfg, model(x), x)) * chunk.shape[0]
    return total / images.shape[0]


def calibrate(model: ConvAutoencoder, images: torch.Tensor, cfg: PretrainAutoencoderConfig) -> dict[str, float]:
    """Store the detector's confidence reference in the model; report the object-free noise floor."""
    masses = AnomalyDetector.calibrate(model, images, cfg.calibration_quantile, bandwidth=cfg.bandwidth,
                                       opening_radius=cfg.opening_radius)
    return {"object_free_peak_mass_p50": float(masses.quantile(0.5)),
            "object_free_peak_mass_p90": float(masses.quantile(0.9)),
            "object_free_peak_mass_p99": float(masses.quantile(0.99)),
            "object_free_peak_mass_max": float(masses.max()),
            "reference_mass": float(model.object_free_peak_mass)}


def split(cfg: PretrainAutoencoderConfig, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Generator]:
    """(train, validation) renders, the same for the same seed; and the generator for shuffling."""
    gen = torch.Generator().manual_seed(cfg.seed)
    perm = torch.randperm(images.shape[0], generator=gen)
    n_val = max(1, int(round(cfg.val_fraction * images.shape[0])))
    return images[perm[n_val:]], images[perm[:n_val]], gen


def train(cfg: PretrainAutoencoderConfig, images: torch.Tensor, logger=None) -> tuple[ConvAutoencoder, dict]:
    tr, val, gen = split(cfg, images)
    torch.manual_seed(cfg.seed)
    model = ConvAutoencoder(cfg.image_size, cfg.channels, cfg.latent_dim)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    steps_per_epoch = (tr.shape[0] + cfg.batch_size - 1) // cfg.batch_size
    schedule = (torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.epochs * steps_per_epoch)
                if cfg.lr_schedule == "cosine" else None)
    step, t0 = 0, time.perf_counter()
    bar = tqdm(total=cfg.epochs * steps_per_epoch, desc="stage 0 train", unit="batch", disable=not cfg.progress)
    for epoch in range(cfg.epochs):
        model.train()
        order = torch.randperm(tr.shape[0], generator=gen)
        for idx in order.split(cfg.batch_size):
            x = to_float_image(tr[idx])
            loss = _loss(cfg, model(x), x)
            opt.zero_grad()
            loss.backward()
            opt.step()
            if schedule is not None:
                schedule.step()
            step += 1
            bar.update(1)
            if logger is not None and step % 10 == 0:
                logger.log_scalar("train/loss", loss.item(), step=step)
        val_loss = validation_loss(model, val[:512], cfg)
        bar.set_postfix(epoch=epoch, loss=f"{loss.item():.4f}", val=f"{val_loss:.4f}")
        if logger is not None:
            logger.log_scalar("val/loss", val_loss, step=step)
    bar.close()
    train_time = time.perf_counter() - t0
    metrics = {"val_loss": validation_loss(model, val, cfg), **calibrate(model, val, cfg)}
    metrics.update(train_time_s=train_time, train_loss=float(loss.item()), num_train_images=int(tr.shape[0]),
                   num_val_images=int(val.shape[0]), updates=step,
                   num_params=sum(p.numel() for p in model.parameters()))
    return model.eval().requires_grad_(False), metrics


def run(cfg: PretrainAutoencoderConfig) -> dict:
    """Stage 0, cached: returns the artifact's metrics (with ``"artifact"``: its path, ``"reused"``).

    Concurrent runs asking for the same artifact take turns (:func:`~stagewise_trl.stages.cache.stage_lock`).
    """
    with stage_lock(cfg.out):
        return _run(cfg)


def _run(cfg: PretrainAutoencoderConfig) -> dict:
    torch.set_num_threads(cfg.threads or usable_cores())
    config = to_dict(cfg)
    out = Path(cfg.out)
    if out.exists() and not cfg.overwrite:
        try:
            blob = load_artifact(out, kind="autoencoder", expected_config=result_key(cfg), saved_key=artifact_key,
                                 ignore_config_keys=_CALIBRATION_ONLY)
        except ArtifactError as err:
            log.warning("retraining stage 0: %s", err)
        else:
            if all(blob["config"].get(k) == config[k] for k in _CALIBRATION_ONLY):
                log.info("%s already holds an autoencoder of this config (overwrite=true retrains)", out)
                return {**blob["payload"]["metrics"], "artifact": str(out), "reused": True}
            return {**recalibrate(cfg, out, blob["payload"]["metrics"]), "artifact": str(out), "reused": False}

    # the losses to CSV (log_dir) and wandb (<log_dir>/wandb), as the trainer's loggers
    logger = RunLoggers.open(SimpleNamespace(out_dir=cfg.log_dir, exp_name=cfg.exp_name, seed=cfg.seed,
                                             wandb_mode=cfg.wandb_mode, wandb_group=cfg.wandb_group,
                                             wandb_project=cfg.wandb_project, wandb_entity=cfg.wandb_entity),
                             config, new_run=True, csv_dir=cfg.log_dir)
    try:
        t0 = time.perf_counter()
        images = collect_object_free_images(cfg)
        collect_time = time.perf_counter() - t0
        model, metrics = train(cfg, images, logger)
        metrics["collect_time_s"] = collect_time
        logger.log({f"final/{k}": float(v) for k, v in metrics.items()}, step=0)
        logger.summarize({f"final/{k}": float(v) for k, v in metrics.items()})
    finally:
        logger.close()
    save_autoencoder(out, model, config=config, metrics=metrics)
    metrics["artifact_bytes"] = out.stat().st_size
    return {**metrics, "artifact": str(out), "reused": False}
