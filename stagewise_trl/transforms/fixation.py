"""Fixation reward of stages 1 and 2 (paper eqs. 6 and 7).

Per camera c: r_c = 2 * (d_max / 2 - ||P_i - P_c||) / d_max = 1 - 2 ||P_i - P_c|| / d_max, with the
Euclidean norm (not its square), P_i the image centre ((W-1)/2, (H-1)/2) and d_max the largest
centre-to-pixel distance (centre to a corner pixel centre); r_c is 1 at the centre and -1 at the
farthest pixel. The reward is r_left + r_right in [-2, 2].

Low-confidence detections (our choice): a camera whose detection confidence is below
``min_confidence`` gets ``fallback`` (default -1, the minimum: "the target is not seen" is the
worst case) instead of a reward computed from a position that is only noise.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict import TensorDictBase

from stagewise_trl.transforms._reward import RewardTransform

__all__ = ["fixation_reward", "FixationReward"]


def _hw(image_size: int | Sequence[int]) -> tuple[int, int]:
    if isinstance(image_size, int):
        return image_size, image_size
    h, w = (int(s) for s in image_size)
    return h, w


def fixation_reward(position: torch.Tensor, image_size: int | Sequence[int]) -> torch.Tensor:
    """Eq. 6/7 for one camera: position (..., 2) (x=col, y=row) -> reward (..., 1) in [-1, 1].

    ``image_size``: int (square) or (H, W).
    """
    h, w = _hw(image_size)
    centre = position.new_tensor([(w - 1) / 2.0, (h - 1) / 2.0])
    d_max = math.hypot((w - 1) / 2.0, (h - 1) / 2.0)
    if d_max == 0:
        raise ValueError(f"image size {image_size} has a single pixel: d_max is 0")
    dist = torch.linalg.vector_norm(position - centre, dim=-1, keepdim=True)
    return 2.0 * (d_max / 2.0 - dist) / d_max


class FixationReward(RewardTransform):
    """Sum over cameras of eq. 6/7, computed from the detector outputs.

    Args:
        image_size: int or (H, W) of the camera images (fixes P_i and d_max).
        position_keys: detector positions per camera (default: the object's; use
            ``target="hand"`` for stage 2's ``hand_px_*``).
        confidence_keys: detector confidences, or ``None`` to trust every detection.
        out_key: ``"reward"`` (replaces the env reward) or another key, then registered as an
            observation (a second reward key would make ``env.reward_key`` ambiguous).
        min_confidence: below it a camera counts as "target not seen" (our choice, 0.5).
        fallback: that camera's reward then, in [-1, 1] (our choice: -1, the minimum).

    The reward spec is ``Bounded`` [-n, n] for n cameras, [-2, 2] for the two (paper: each camera's
    term lies in [-1, 1]).
    """

    input_hint = "run the detector first"

    def __init__(self, image_size: int | Sequence[int], position_keys: Sequence[str] | None = None,
                 confidence_keys: Sequence[str] | None | str = "auto", *, target: str = "object",
                 out_key: str = "reward", min_confidence: float = 0.5, fallback: float = -1.0):
        if target not in ("object", "hand"):
            raise ValueError(f"unknown target {target!r}; valid: 'object', 'hand'")
        if position_keys is None:
            position_keys = (f"{target}_px_left", f"{target}_px_right")
        if confidence_keys == "auto":
            confidence_keys = tuple(k.replace("_px_", "_conf_") for k in position_keys)
        if confidence_keys is not None and len(confidence_keys) != len(position_keys):
            raise ValueError(f"one confidence key per position key: {position_keys} vs {confidence_keys}")
        if not -1.0 <= fallback <= 1.0:
            raise ValueError(f"fallback {fallback} must lie in [-1, 1] (the range of one camera's reward)")
        if not 0.0 <= min_confidence <= 1.0:
            raise ValueError(f"min_confidence {min_confidence} must lie in [0, 1]")
        super().__init__(list(position_keys) + list(confidence_keys or ()), out_key)
        self.image_size = _hw(image_size)
        self.position_keys = list(position_keys)
        self.confidence_keys = None if confidence_keys is None else list(confidence_keys)
        self.min_confidence = float(min_confidence)
        self.fallback = float(fallback)

    def reward(self, tensordict: TensorDictBase) -> torch.Tensor:
        """(*batch, 1) float32 reward from the detector outputs at ``tensordict``'s root."""
        total = 0.0
        for cam, pk in enumerate(self.position_keys):
            r = fixation_reward(tensordict.get(pk).float(), self.image_size)
            if self.confidence_keys is not None:
                seen = tensordict.get(self.confidence_keys[cam]) >= self.min_confidence
                r = torch.where(seen, r, torch.full_like(r, self.fallback))
            total = total + r
        return total.float()

    def reward_range(self) -> tuple[float, float]:
        # fallback lies in [-1, 1], so each camera stays in [-1, 1] and the sum in [-2, 2]
        n = len(self.position_keys)
        return -float(n), float(n)
