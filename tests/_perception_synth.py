"""Synthetic scenes for the perception tests: images we draw ourselves, with known blob positions.

``BlobEnv`` is a small TorchRL env with the same observation layout as the fixation envs
(``pixels_left/right`` and ``*_after`` uint8 (H, W, 3)): a two-tone "table edge" background whose
height depends on a per-episode offset (the "camera pose"), a red blob the action moves, and,
in the "after" images, a second small blob near the first (the "finger move"). Its true blob
positions are exposed under ``privileged`` like the real envs do.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from stagewise_trl.models import ConvAutoencoder, to_float_image

BLOB_RGB = (0.9, 0.1, 0.1)


def background(offset: torch.Tensor, size: int) -> torch.Tensor:
    """(..., size, size, 3) float background: grey floor below a row that moves with ``offset``."""
    rows = torch.arange(size, dtype=torch.float32)
    edge = size * (0.35 + 0.3 * offset)                               # (...,)
    below = torch.sigmoid(rows - edge[..., None]).view(*offset.shape, size, 1, 1)  # smooth edge
    sky = torch.tensor([0.55, 0.65, 0.8])
    floor = torch.tensor([0.45, 0.4, 0.35])
    img = sky + below * (floor - sky)
    return img.expand(*offset.shape, size, size, 3).clone()


def draw_blob(img: torch.Tensor, xy: torch.Tensor, radius: float, rgb=BLOB_RGB) -> torch.Tensor:
    """Anti-aliased disc of ``radius`` px centred at ``xy`` (..., 2) = (x=col, y=row) pixel coords."""
    size_h, size_w = img.shape[-3], img.shape[-2]
    rows = torch.arange(size_h, dtype=torch.float32).view(size_h, 1)
    cols = torch.arange(size_w, dtype=torch.float32).view(1, size_w)
    x = xy[..., 0, None, None]
    y = xy[..., 1, None, None]
    dist = torch.sqrt((cols - x) ** 2 + (rows - y) ** 2)
    cover = (radius + 0.5 - dist).clamp(0, 1)[..., None]              # 1 inside, linear rim
    return img * (1 - cover) + cover * torch.tensor(rgb)


def to_uint8(img: torch.Tensor) -> torch.Tensor:
    return (img.clamp(0, 1) * 255).round().to(torch.uint8)


def train_tiny_autoencoder(size: int = 32, steps: int = 300, seed: int = 0) -> ConvAutoencoder:
    """A small ConvAutoencoder trained on blob-free ``background`` images (a few seconds on CPU)."""
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    ae = ConvAutoencoder(image_size=size, channels=(8, 16), latent_dim=8)
    opt = torch.optim.Adam(ae.parameters(), lr=3e-3)
    for _ in range(steps):
        imgs = to_uint8(background(torch.rand(32, generator=g), size))
        x = to_float_image(imgs)
        loss = (ae(x) - x).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return ae.eval().requires_grad_(False)


class BlobEnv(EnvBase):
    """Blob on a synthetic background; action (2,) moves the blob in both cameras (pixels/step)."""

    def __init__(self, image_size: int = 32, batch_size=(), seed: int = 0, with_blob: bool = True):
        super().__init__(batch_size=torch.Size(batch_size))
        self.size = image_size
        self.with_blob = with_blob
        bs = tuple(self.batch_size)
        img = Bounded(low=0, high=255, shape=(*bs, image_size, image_size, 3), dtype=torch.uint8)
        self.observation_spec = Composite(
            pixels_left=img.clone(), pixels_right=img.clone(),
            pixels_left_after=img.clone(), pixels_right_after=img.clone(),
            privileged=Composite(
                blob_px_left=Unbounded(shape=(*bs, 2)), blob_px_right=Unbounded(shape=(*bs, 2)),
                blob_visible_left=Binary(n=1, shape=(*bs, 1), dtype=torch.bool),
                blob_visible_right=Binary(n=1, shape=(*bs, 1), dtype=torch.bool), shape=bs),
            # the env's state, carried as observations so that step_mdp hands it to the next step
            blob=Unbounded(shape=(*bs, 2, 2)), offset=Unbounded(shape=(*bs, 1)),
            shape=bs)
        self.action_spec = Bounded(low=-2.0, high=2.0, shape=(*bs, 2))
        self.reward_spec = Unbounded(shape=(*bs, 1))
        self._set_seed(seed)

    def _set_seed(self, seed):
        self.rng = torch.Generator().manual_seed(int(seed or 0))

    def _render(self, blob: torch.Tensor, offset: torch.Tensor) -> TensorDict:
        bg = background(offset[..., 0], self.size)
        out = {}
        for cam, name in enumerate(("left", "right")):
            img = draw_blob(bg, blob[..., cam, :], 2.5) if self.with_blob else bg
            after = draw_blob(img, blob[..., cam, :] + torch.tensor([2.0, 0.0]), 1.5, (0.1, 0.9, 0.1))
            out[f"pixels_{name}"] = to_uint8(img)
            out[f"pixels_{name}_after"] = to_uint8(after)
        lo, hi = -0.5, self.size - 0.5
        priv = {}
        for cam, name in enumerate(("left", "right")):
            priv[f"blob_px_{name}"] = blob[..., cam, :].clone()
            inside = ((blob[..., cam, :] >= lo) & (blob[..., cam, :] <= hi)).all(-1, keepdim=True)
            priv[f"blob_visible_{name}"] = inside & self.with_blob
        out["privileged"] = TensorDict(priv, batch_size=self.batch_size)
        out["blob"] = blob
        out["offset"] = offset
        return TensorDict(out, batch_size=self.batch_size)

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        bs = tuple(self.batch_size)
        margin = 4.0
        blob = margin + torch.rand(*bs, 2, 2, generator=self.rng) * (self.size - 1 - 2 * margin)
        offset = torch.rand(*bs, 1, generator=self.rng)
        return self._render(blob, offset)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        blob = (tensordict["blob"] + tensordict["action"].unsqueeze(-2)).clamp(0, self.size - 1)
        out = self._render(blob, tensordict["offset"])
        out["reward"] = torch.zeros(*self.batch_size, 1)
        out["done"] = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        out["terminated"] = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return out
