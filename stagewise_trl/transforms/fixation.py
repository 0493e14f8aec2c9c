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
from tensordict.utils import unravel_key

from stagewise_trl.checks import check_int, check_keys, check_real, torchrl_keys
from stagewise_trl.transforms._offline import require_shape
from stagewise_trl.transforms._reward import RewardTransform

__all__ = ["fixation_reward", "FixationReward"]


def _hw(image_size: int | Sequence[int]) -> tuple[int, int]:
    """(H, W) from an int (square) or a pair; a ValueError naming ``image_size`` for anything else."""
    pair = tuple(image_size) if isinstance(image_size, (tuple, list)) else (image_size, image_size)
    try:
        if len(pair) != 2:
            raise ValueError
        h, w = (check_int("image_size", s, 1) for s in pair)
    except ValueError:
        raise ValueError(f"image_size must be an int ≥ 1 or a pair (H, W) of them, got {image_size!r}") from None
    if h == w == 1:  # d_max, the centre-to-corner distance, would be 0
        raise ValueError(f"image_size {image_size!r} has a single pixel: the reward needs at least 2")
    return h, w


def _confidence_key(position_key):
    """The detector's confidence key beside a position key: ``*_px_*`` -> ``*_conf_*`` (nested: the last part)."""
    key = unravel_key(position_key)
    return key.replace("_px_", "_conf_") if isinstance(key, str) else (*key[:-1], _confidence_key(key[-1]))


def fixation_reward(position: torch.Tensor, image_size: int | Sequence[int]) -> torch.Tensor:
    """Eq. 6/7 for one camera: position (..., 2) (x=col, y=row) -> reward (..., 1) in [-1, 1].

    ``image_size``: int (square) or (H, W).
    """
    h, w = _hw(image_size)
    centre = position.new_tensor([(w - 1) / 2.0, (h - 1) / 2.0])
    d_max = math.hypot((w - 1) / 2.0, (h - 1) / 2.0)  # > 0: _hw refuses a single pixel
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
        in_keys / out_keys: TorchRL's spelling: ``[*position_keys, *confidence_keys]`` / ``[out_key]``.

    The reward spec is ``Bounded`` [-n, n] for n cameras, [-2, 2] for the two (paper: each camera's
    term lies in [-1, 1]).

    Examples:
        >>> from stagewise_trl.tasks import make_env
        >>> from stagewise_trl.transforms import DifferenceDetector
        >>> from torchrl.envs import Compose, TransformedEnv
        >>> env = TransformedEnv(make_env("hand_fixation", num_envs=2, image_size=32),
        ...                      Compose(DifferenceDetector(bandwidth=3.0), FixationReward(32, target="hand")))
        >>> env.reward_spec.space.low.flatten().tolist(), env.rollout(2)["next", "reward"].shape
        ([-2.0, -2.0], torch.Size([2, 2, 1]))
    """

    input_hint = "run the detector first"

    def __init__(self, image_size: int | Sequence[int], position_keys: Sequence[str] | None = None,
                 confidence_keys: Sequence[str] | None | str = "auto", *, target: str = "object",
                 out_key: str = "reward", min_confidence: float = 0.5, fallback: float = -1.0,
                 in_keys: Sequence[str] | None = None, out_keys: Sequence[str] | None = None):
        # every argument is checked first: a bad one otherwise fails later, in a comparison or in tensordict
        if not (isinstance(target, str) and target in ("object", "hand")):
            raise ValueError(f"unknown target {target!r}; valid: 'object', 'hand'")
        image_size = _hw(image_size)
        position_keys = (f"{target}_px_left", f"{target}_px_right") if position_keys is None \
            else check_keys("position_keys", position_keys)
        if isinstance(confidence_keys, str) and confidence_keys == "auto":
            confidence_keys = [_confidence_key(k) for k in position_keys]
        elif confidence_keys is not None:
            confidence_keys = check_keys("confidence_keys", confidence_keys)
        if confidence_keys is not None and len(confidence_keys) != len(position_keys):
            raise ValueError(f"one confidence key per position key: {position_keys} vs {confidence_keys}")
        if in_keys is not None:  # TorchRL's spelling: positions, then confidences (if any), per camera
            default_positions = [f"{target}_px_left", f"{target}_px_right"]
            named = [("position_keys", list(position_keys), default_positions)]
            if confidence_keys is not None:
                named.append(("confidence_keys", list(confidence_keys), [_confidence_key(k) for k in default_positions]))
            position_keys, *rest = torchrl_keys("FixationReward", "in_keys", in_keys, named)
            confidence_keys = rest[0] if rest else None
        (out_key,) = torchrl_keys("FixationReward", "out_keys", out_keys, [("out_key", out_key, "reward")])
        fallback = check_real("fallback", fallback, ge=-1.0, le=1.0, note="the range of one camera's reward")
        min_confidence = check_real("min_confidence", min_confidence, ge=0.0, le=1.0)
        super().__init__(list(position_keys) + list(confidence_keys or ()), out_key)
        self.image_size = image_size
        self.position_keys = list(position_keys)
        self.confidence_keys = None if confidence_keys is None else list(confidence_keys)
        self.min_confidence = min_confidence
        self.fallback = fallback

    def reward(self, tensordict: TensorDictBase) -> torch.Tensor:
        """(*batch, 1) float32 reward from the detector outputs at ``tensordict``'s root."""
        total, lead = 0.0, None
        for cam, pk in enumerate(self.position_keys):
            # a replay batch's shapes are not checked by the spec: (*batch, 2) positions, all alike
            position = require_shape(tensordict, pk, (2,), self._what, lead=lead, like=self.position_keys[0])
            lead = position.shape[:-1]
            r = fixation_reward(position.float(), self.image_size)
            if self.confidence_keys is not None:
                ck = self.confidence_keys[cam]
                seen = require_shape(tensordict, ck, (1,), self._what, lead=lead, like=pk) >= self.min_confidence
                r = torch.where(seen, r, torch.full_like(r, self.fallback))
            total = total + r
        return total.float()

    def reward_range(self) -> tuple[float, float]:
        # fallback lies in [-1, 1], so each camera stays in [-1, 1] and the sum in [-2, 2]
        n = len(self.position_keys)
        return -float(n), float(n)
