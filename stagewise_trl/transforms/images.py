"""Smaller policy images: area-average downsampling of uint8 HWC camera images, in place.

The detectors need full-resolution images (a 4-9 px object at 64x64); the fixation policy does
not, and its convolutions cost 4x less at half the size (our choice: 64 -> 32 for the policy).
TorchRL's ``Resize`` works on float channels-first images; the envs and replay buffers here keep
uint8 HWC (4x less memory than float), so this transform keeps that layout and dtype.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torchrl.data import Bounded, Composite
from torchrl.envs.transforms import Transform

from stagewise_trl.checks import check_int, check_keys
from stagewise_trl.transforms._offline import require_shape, write_root_and_next

__all__ = ["DownsampleImages"]


class DownsampleImages(Transform):
    """uint8 (..., H, W, 3) -> uint8 (..., H/f, W/f, 3): the mean of each f x f block, rounded.

    Args:
        in_keys: image keys (default both head cameras).
        factor: integer downsampling factor; H and W must be multiples of it.
        out_keys: where the small images go (default: ``in_keys``, replaced in place).

    Examples:
        >>> from stagewise_trl.tasks import make_env
        >>> from torchrl.envs import TransformedEnv
        >>> env = TransformedEnv(make_env("object_fixation", num_envs=2, image_size=32),
        ...                      DownsampleImages(out_keys=["small_left", "small_right"]))
        >>> td = env.reset()
        >>> td["pixels_left"].shape, td["small_left"].shape
        (torch.Size([2, 32, 32, 3]), torch.Size([2, 16, 16, 3]))
    """

    def __init__(self, in_keys: Sequence[str] = ("pixels_left", "pixels_right"), factor: int = 2,
                 out_keys: Sequence[str] | None = None) -> None:
        factor = check_int("factor", factor, 1)
        in_keys = check_keys("in_keys", in_keys)
        out_keys = list(in_keys) if out_keys is None else check_keys("out_keys", out_keys)
        if len(out_keys) != len(in_keys):
            raise ValueError(f"DownsampleImages: one out_key per in_key: {in_keys} vs {out_keys}")
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.factor = factor

    def _call(self, next_tensordict):
        # a replay batch's shapes are not checked by the spec: (*batch, H, W, C) images
        present = next_tensordict.keys(include_nested=True)
        for key in self.in_keys:
            if key in present:
                require_shape(next_tensordict, key, ("H", "W", "C"), "DownsampleImages")
        return super()._call(next_tensordict)

    def _apply_transform(self, image: torch.Tensor) -> torch.Tensor:
        if self.factor == 1:
            return image
        h, w = image.shape[-3:-1]
        if h % self.factor or w % self.factor:
            raise ValueError(f"image of {h}x{w} px is not a multiple of factor {self.factor}")
        lead = image.shape[:-3]
        x = image.reshape(-1, h, w, image.shape[-1]).movedim(-1, 1).float()
        x = F.avg_pool2d(x, self.factor)
        return x.round_().clamp_(0, 255).to(torch.uint8).movedim(1, -1).reshape(
            *lead, h // self.factor, w // self.factor, image.shape[-1])

    def _reset(self, tensordict, tensordict_reset):
        return self._call(tensordict_reset)

    def forward(self, tensordict):
        return write_root_and_next(tensordict, self.in_keys, self._call, root=True, what="DownsampleImages")

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key, out_key in zip(self.in_keys, self.out_keys):
            if key not in observation_spec.keys(True):
                raise KeyError(f"DownsampleImages: no {key!r} in the observation spec; keys: "
                               f"{sorted(map(str, observation_spec.keys(True, True)))}")
            src = observation_spec[key]
            h, w, c = src.shape[-3:]
            if h % self.factor or w % self.factor:
                raise ValueError(f"{key}: {h}x{w} px is not a multiple of factor {self.factor}")
            shape = (*src.shape[:-3], h // self.factor, w // self.factor, c)
            observation_spec[out_key] = Bounded(low=0, high=255, shape=shape, dtype=torch.uint8, device=src.device)
        return observation_spec
