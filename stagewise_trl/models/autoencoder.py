"""Stage 0: a small convolutional autoencoder of the scene *without* the object.

Trained on object-free renders (random camera poses), it reconstructs the table, the arm and the
room but not a ball it has never seen, so the ball shows up in the reconstruction error
|I - AE(I)| (paper §III-C). The dense bottleneck is deliberate: a fully convolutional or U-Net
autoencoder learns something close to the identity and reconstructs the ball as well.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import torch
from torch import nn

from stagewise_trl.artifacts import ArtifactError, load_artifact, save_artifact

ARTIFACT_KIND = "autoencoder"


def to_float_image(pixels: torch.Tensor, channels_last: bool = True) -> torch.Tensor:
    """uint8 (..., H, W, 3) or float in [0, 1] -> float32 (..., 3, H, W) in [0, 1]."""
    x = pixels.float() / 255.0 if pixels.dtype == torch.uint8 else pixels.float()
    return x.movedim(-1, -3) if channels_last else x


class ConvAutoencoder(nn.Module):
    """Conv encoder (stride-2 4x4 convs) -> dense latent -> mirrored transposed-conv decoder.

    Input and output: float (N, 3, H, W) in [0, 1] (sigmoid output). ``image_size`` must be
    divisible by ``2 ** len(channels)``. Architecture sizes are our choice (the paper gives none).
    """

    def __init__(self, image_size: int = 64, channels: Sequence[int] = (16, 32, 64, 128), latent_dim: int = 128):
        super().__init__()
        channels = tuple(int(c) for c in channels)
        down = 2 ** len(channels)
        if image_size <= 0 or image_size % down:
            raise ValueError(f"image_size {image_size} must be a positive multiple of {down} "
                             f"(2 ** number of conv layers {len(channels)})")
        if latent_dim <= 0 or not channels or min(channels) <= 0:
            raise ValueError(f"latent_dim ({latent_dim}) and channels ({channels}) must be positive")
        self.image_size = int(image_size)
        self.channels = channels
        self.latent_dim = int(latent_dim)
        self._grid = image_size // down
        # Calibration of the anomaly detector (NaN until measured): the peak error mass that this
        # autoencoder leaves on object-free scenes (see AnomalyDetector.calibrate). A buffer, so it
        # travels with the weights.
        self.register_buffer("object_free_peak_mass", torch.tensor(float("nan")))

        enc: list[nn.Module] = []
        prev = 3
        for c in channels:
            enc += [nn.Conv2d(prev, c, 4, stride=2, padding=1), nn.ReLU()]
            prev = c
        flat = channels[-1] * self._grid * self._grid
        self.encoder = nn.Sequential(*enc, nn.Flatten(), nn.Linear(flat, latent_dim))

        dec: list[nn.Module] = [nn.Linear(latent_dim, flat), nn.ReLU(),
                                nn.Unflatten(1, (channels[-1], self._grid, self._grid))]
        rev = channels[::-1]
        for c_in, c_out in zip(rev, rev[1:], strict=False):
            dec += [nn.ConvTranspose2d(c_in, c_out, 4, stride=2, padding=1), nn.ReLU()]
        dec += [nn.ConvTranspose2d(rev[-1], 3, 4, stride=2, padding=1), nn.Sigmoid()]
        self.decoder = nn.Sequential(*dec)

    @property
    def model_config(self) -> dict[str, Any]:
        return {"image_size": self.image_size, "channels": list(self.channels), "latent_dim": self.latent_dim}

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-3:] != (3, self.image_size, self.image_size):
            raise ValueError(f"ConvAutoencoder expects (N, 3, {self.image_size}, {self.image_size}) images, "
                             f"got {tuple(x.shape)}")
        return self.decoder(self.encoder(x))

    @torch.no_grad()
    def reconstruction_error(self, pixels: torch.Tensor, channels_last: bool = True,
                             chunk: int = 1024) -> torch.Tensor:
        """Per-pixel error |I - AE(I)| summed over channels: (..., H, W, 3) -> (..., H, W)."""
        x = to_float_image(pixels, channels_last)
        lead = x.shape[:-3]
        flat = x.reshape(-1, *x.shape[-3:])
        # chunks bound memory on large replay-buffer batches
        err = torch.cat([(f - self(f)).abs().sum(-3) for f in flat.split(chunk)]) if flat.shape[0] else \
            flat.new_zeros((0, *flat.shape[-2:]))
        return err.reshape(*lead, *err.shape[-2:])


def save_autoencoder(path: str | Path, model: ConvAutoencoder, *, config: dict[str, Any] | None = None,
                     metrics: dict[str, Any] | None = None) -> Path:
    """Write the weights, architecture, image size and metrics atomically (one schema, next to the loader)."""
    payload = {**autoencoder_payload(model), "metrics": dict(metrics or {})}
    return save_artifact(path, payload, kind=ARTIFACT_KIND, config=config)


def autoencoder_payload(model: ConvAutoencoder) -> dict[str, Any]:
    """Weights, architecture and image size: what :func:`autoencoder_from_payload` rebuilds the model from."""
    return {"state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
            "model_config": model.model_config, "image_size": model.image_size}


#: what rebuilds a frozen autoencoder: its artifact's payload, or a copy of it held by another artifact
AUTOENCODER_FIELDS = ("state_dict", "model_config", "image_size")


def load_autoencoder(path: str | Path, image_size: int | None = None) -> ConvAutoencoder:
    """Load a frozen (eval, no grad) autoencoder; ``image_size`` checks it matches the env's images.

    Raises :class:`~stagewise_trl.artifacts.ArtifactError` naming the file when it is missing,
    corrupt, of another kind, or made for another image size.
    """
    blob = load_artifact(path, kind=ARTIFACT_KIND, required=AUTOENCODER_FIELDS)
    return autoencoder_from_payload(blob["payload"], f"autoencoder artifact {path}", image_size)


def autoencoder_from_payload(payload: dict[str, Any], source: str, image_size: int | None = None) -> ConvAutoencoder:
    """The frozen autoencoder of ``payload`` (:data:`AUTOENCODER_FIELDS`); errors name ``source``."""
    missing = [k for k in AUTOENCODER_FIELDS if k not in payload]
    if missing:
        raise ArtifactError(f"{source} does not hold a ConvAutoencoder: it lacks {missing}")
    saved = payload["image_size"]
    # int(saved) would turn None or '' into a bare TypeError/ValueError that names no file, 16.7 into 16
    if isinstance(saved, bool) or not isinstance(saved, int):
        raise ArtifactError(f"{source} does not hold a valid ConvAutoencoder "
                            f"(image_size {saved!r} is not an int)")
    if image_size is not None and int(image_size) != saved:
        raise ArtifactError(f"{source} was trained on {saved}x{saved} images, "
                            f"but the env renders {image_size}x{image_size}: retrain it with "
                            f"--image_size {image_size} or use a matching artifact")
    try:
        model = ConvAutoencoder(**payload["model_config"])
        if model.image_size != saved:
            raise ValueError(f"its model_config is for {model.image_size}x{model.image_size} images, "
                             f"its image_size says {saved}")
        state = dict(payload["state_dict"])
        # artifacts written before the calibration buffer existed load as uncalibrated
        state.setdefault("object_free_peak_mass", model.object_free_peak_mass)
        model.load_state_dict(state)
    except (TypeError, ValueError, RuntimeError) as err:
        raise ArtifactError(f"{source} does not hold a valid ConvAutoencoder "
                            f"({type(err).__name__}: {err})") from err
    return model.eval().requires_grad_(False)


def autoencoder_metrics(path: str | Path) -> dict[str, Any]:
    """The metrics stored with an autoencoder artifact (training time, losses, ...)."""
    return dict(load_artifact(path, kind=ARTIFACT_KIND, required=("metrics",))["payload"]["metrics"])
