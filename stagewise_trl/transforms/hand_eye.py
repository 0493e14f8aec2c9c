"""q_robot -> q_virt through the learned hand-eye map f_eta (paper §III-D, eq. 5; used by eq. 9)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from stagewise_trl.checks import check_key, torchrl_keys
from stagewise_trl.transforms._offline import (
    require_keys,
    require_shape,
    require_spec_keys,
    write_root_and_next,
)

__all__ = ["HandEyeLookup"]


class HandEyeLookup(Transform):
    """Writes q_virt = f_eta(q_robot): the camera angles that would fixate the hand.

    f_eta is frozen: it is put in eval mode, its parameters stop requiring gradients (in place:
    pass a copy if you keep training the original) and it runs under ``torch.no_grad``. It is a
    submodule, so it follows ``env.to(device)`` and is saved in the transform's ``state_dict``.

    ``q_virt`` is an observation, ``Unbounded`` float32 (*batch, 3) (the size is f_eta's, read by one
    probe through the network when the specs are built): written at reset and at every step inside
    a ``TransformedEnv`` (also within a ``Compose``), and by ``forward`` at the root and under
    ``"next"`` of a replay batch, so a batch stored without it can be relabelled (then
    :class:`CameraSpaceShaping` after it).

    Args:
        hand_eye: an ``nn.Module`` mapping (..., 7) joint angles to (..., 3) camera angles, e.g.
            ``stagewise_trl.models.HandEyeMLP``.
        in_key: arm joints (default ``"q_robot"``).
        out_key: the virtual camera angles (default ``"q_virt"``).
        in_keys / out_keys: TorchRL's spelling of the same keys (``[in_key]`` / ``[out_key]``).

    Examples:
        >>> from stagewise_trl.models import HandEyeMLP
        >>> from stagewise_trl.tasks import make_env
        >>> from torchrl.envs import TransformedEnv
        >>> env = TransformedEnv(make_env("touch", num_envs=2), HandEyeLookup(HandEyeMLP()))
        >>> env.reset()["q_virt"].shape
        torch.Size([2, 3])
    """

    def __init__(self, hand_eye: nn.Module, in_key: NestedKey = "q_robot", out_key: NestedKey = "q_virt", *,
                 in_keys: Sequence[NestedKey] | None = None, out_keys: Sequence[NestedKey] | None = None):
        if not isinstance(hand_eye, nn.Module):
            raise TypeError(f"hand_eye must be an nn.Module mapping (..., 7) -> (..., 3), got {type(hand_eye).__name__}")
        (in_key,) = torchrl_keys("HandEyeLookup", "in_keys", in_keys, [("in_key", in_key, "q_robot")])
        (out_key,) = torchrl_keys("HandEyeLookup", "out_keys", out_keys, [("out_key", out_key, "q_virt")])
        super().__init__(in_keys=[check_key("in_key", in_key)], out_keys=[check_key("out_key", out_key)])
        self.in_key, self.out_key = self.in_keys[0], self.out_keys[0]
        self.hand_eye = hand_eye.eval().requires_grad_(False)

    def train(self, mode: bool = True) -> HandEyeLookup:
        # frozen means frozen: TransformedEnv.train() must not switch f_eta's dropout or
        # batch-norm statistics back on
        super().train(mode)
        self.hand_eye.eval()
        return self

    @torch.no_grad()
    def lookup(self, q_robot: torch.Tensor) -> torch.Tensor:
        """f_eta on (..., 7) joint angles -> (..., D) float32 on ``q_robot``'s device."""
        param = next(self.hand_eye.parameters(), None)
        x = q_robot if param is None else q_robot.to(device=param.device, dtype=param.dtype)
        return self.hand_eye(x).to(device=q_robot.device, dtype=torch.float32)

    def _refused(self, shape: tuple, err: RuntimeError) -> ValueError:
        return ValueError(f"HandEyeLookup: f_eta does not accept {self.in_key!r} of shape {tuple(shape)}: {err}")

    def _write(self, tensordict: TensorDictBase) -> TensorDictBase:
        require_keys(tensordict, self.in_keys, type(self).__name__)
        # a replay batch's shapes are not checked by the spec: (*batch, D) joints, D what f_eta takes
        q_robot = require_shape(tensordict, self.in_key, ("D",), type(self).__name__)
        try:
            q_virt = self.lookup(q_robot)
        except RuntimeError as err:  # torch's 'mat1 and mat2 shapes cannot be multiplied' names no key
            raise self._refused(q_robot.shape, err) from err
        tensordict.set(self.out_key, q_virt)
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._write(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        # the base _reset does not call _call: without this q_virt would be missing after reset
        return self._write(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return write_root_and_next(tensordict, self.in_keys, self._write, root=True, what=type(self).__name__)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        require_spec_keys(observation_spec, self.in_keys, "HandEyeLookup")
        src = observation_spec[self.in_key]
        # One probe through f_eta gives the output size and catches a network of the wrong
        # shape when the env is built, rather than at the first step.
        try:
            probe = self.lookup(src.zero())
        except RuntimeError as err:
            raise self._refused(src.shape, err) from err
        if probe.shape[:-1] != src.shape[:-1]:
            raise ValueError(f"HandEyeLookup: f_eta maps {self.in_key!r} of shape {tuple(src.shape)} to "
                             f"{tuple(probe.shape)}; it must keep the leading dims and map the last one")
        observation_spec[self.out_key] = Unbounded(shape=probe.shape, dtype=torch.float32, device=src.device)
        return observation_spec

    def __repr__(self) -> str:
        return f"HandEyeLookup({self.in_key!r} -> {self.out_key!r}, hand_eye={type(self.hand_eye).__name__})"
