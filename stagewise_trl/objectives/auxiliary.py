"""Weakly supervised representation learning for the fixation policies: regress the detector's output.

A pixel DDPG agent whose encoder is trained by the critic's TD loss alone learned nothing in 15 CPU
minutes on this task (README, "The representation"). The reward of stages 1-2 is computed from a detector (the
autoencoder's anomaly, the finger-move difference); the same detector outputs, stored with every
transition, are a free training signal for the policy's image encoder: where the target is in each
camera, and whether it is seen. This is weak supervision of the same kind as the reward, never a
privileged truth, and the detector is never a policy *input*: at acting time the policy sees only
images and ``q_camera`` (our choice; in the spirit of auxiliary tasks in pixel RL, e.g. UNREAL,
SAC-AE).

:class:`AuxiliaryUpdate` runs any :class:`~stagewise_trl.objectives.update.Update` and then one step of an
auxiliary loss on the same batch, with an optimizer of its own; both are checkpointed.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from torch import nn

from stagewise_trl.models.cache import feature_scope
from stagewise_trl.objectives.update import NonFiniteError, linear_decay

__all__ = ["DetectorRegression", "AuxiliaryUpdate"]


class DetectorRegression(nn.Module):
    """Loss of a :class:`~stagewise_trl.models.TargetEncoder` against detector outputs in the batch.

    Position: mean squared error in normalised image coordinates ((px - centre) / (size / 2)) on the
    cameras whose detection confidence is at least ``min_confidence``; visibility: binary
    cross-entropy of the encoder's logit against "confidence >= min_confidence".

    Args:
        encoder: the encoder, called as ``encoder(left, right) -> (..., 6)``.
        image_keys: the policy's images (the encoder's inputs).
        position_keys / confidence_keys: the detector's outputs per camera (e.g. ``object_px_*``).
        detector_image_size: the images the detector ran on (its pixel coordinates), e.g. 64.
        min_confidence: a detection counts as "seen" from here (our choice: 0.5, FixationReward's).
        visibility_weight: weight of the cross-entropy term (our choice: 0.1).
    """

    def __init__(self, encoder: nn.Module, *, image_keys: Sequence[str] = ("pixels_left", "pixels_right"),
                 position_keys: Sequence[str] = ("object_px_left", "object_px_right"),
                 confidence_keys: Sequence[str] = ("object_conf_left", "object_conf_right"),
                 detector_image_size: int = 64, min_confidence: float = 0.5,
                 visibility_weight: float = 0.1) -> None:
        super().__init__()
        if detector_image_size < 2:
            raise ValueError(f"detector_image_size must be >= 2, got {detector_image_size}")
        if not 0.0 <= min_confidence <= 1.0 or visibility_weight < 0:
            raise ValueError("min_confidence must lie in [0, 1] and visibility_weight be >= 0")
        self.encoder = encoder
        self.image_keys, self.position_keys = list(image_keys), list(position_keys)
        self.confidence_keys = list(confidence_keys)
        self.half = detector_image_size / 2.0
        self.centre = (detector_image_size - 1) / 2.0
        self.min_confidence, self.visibility_weight = float(min_confidence), float(visibility_weight)

    @property
    def label_keys(self) -> list[str]:
        return [*self.position_keys, *self.confidence_keys]

    def forward(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        missing = [k for k in (*self.image_keys, *self.label_keys) if k not in batch.keys()]
        if missing:
            raise KeyError(f"DetectorRegression: the batch has no {missing} (store the detector outputs in the "
                           f"replay buffer); keys: {sorted(map(str, batch.keys()))}")
        out = self.encoder(*(batch.get(k) for k in self.image_keys))
        pos_err, vis_loss, seen_share = [], [], []
        for cam, (pk, ck) in enumerate(zip(self.position_keys, self.confidence_keys, strict=True)):
            pred = out[..., 3 * cam:3 * cam + 3]
            target = (batch.get(pk).float() - self.centre) / self.half
            seen = (batch.get(ck) >= self.min_confidence).float()
            sq = (pred[..., :2] - target).pow(2).sum(-1, keepdim=True)
            pos_err.append((sq * seen).sum() / seen.sum().clamp_min(1.0))
            vis_loss.append(F.binary_cross_entropy_with_logits(pred[..., 2:3], seen))
            seen_share.append(seen.mean())
        position = torch.stack(pos_err).mean()
        visibility = torch.stack(vis_loss).mean()
        return {"loss_aux": position + self.visibility_weight * visibility, "aux_position_mse": position.detach(),
                "aux_visibility_bce": visibility.detach(), "aux_seen_share": torch.stack(seen_share).mean()}


class AuxiliaryUpdate:
    """``update(batch)`` then one Adam step of ``aux_loss(batch)["loss_aux"]`` (own optimizer).

    Args:
        update: the RL update (e.g. :func:`~stagewise_trl.objectives.update.make_ddpg_update`).
        aux_loss: a module returning ``{"loss_aux": ..., <more 0-dim metrics>}``; its parameters are
            what the auxiliary optimizer trains (e.g. the shared encoder).
        lr: the auxiliary Adam learning rate (our choice: 1e-3).
        lr_final_share: the auxiliary rate at the end of training as a share of ``lr``, reached linearly
            with the trainer's progress (1.0: constant, our choice).
    """

    def __init__(self, update: Any, aux_loss: nn.Module, *, lr: float = 1e-3, lr_final_share: float = 1.0) -> None:
        if lr <= 0:
            raise ValueError(f"lr must be > 0, got {lr}")
        if not 0.0 < lr_final_share <= 1.0:
            raise ValueError(f"lr_final_share must be in (0, 1], got {lr_final_share}")
        self.update, self.aux_loss, self.lr = update, aux_loss, float(lr)
        self.lr_final_share = float(lr_final_share)
        self.optimizer = torch.optim.Adam(list(aux_loss.parameters()), lr=lr)

    @property
    def count(self) -> int:
        return self.update.count

    def __call__(self, batch: TensorDictBase, *, frame: int | None = None) -> dict[str, torch.Tensor]:
        # One feature scope (models.cache) for both: the auxiliary loss runs the encoder with its graph,
        # the RL loss reads the same features detached. The RL step changes no encoder weight (its
        # features are detached), so this is the RL update followed by the auxiliary one, with one
        # encoder pass fewer; autograd's version check would refuse a step that had changed them.
        with feature_scope():
            aux = self.aux_loss(batch)
            out = dict(self.update(batch, frame=frame).items())
        if not bool(torch.isfinite(aux["loss_aux"])):
            raise NonFiniteError(f"non-finite auxiliary loss at update {self.count} (frame {frame})")
        self.optimizer.zero_grad(set_to_none=True)
        aux["loss_aux"].backward()
        self.optimizer.step()
        out.update({k: v.detach() for k, v in aux.items()})
        return out

    def set_progress(self, progress: float) -> None:
        self.update.set_progress(progress)  # the RL update's decay, then the auxiliary rate's own
        for group in self.optimizer.param_groups:
            group["lr"] = self.lr * linear_decay(self.lr_final_share, progress)

    def hparams(self) -> dict:
        decay = {"aux_lr_final_share": self.lr_final_share} if self.lr_final_share != 1.0 else {}  # keys from before
        return {**self.update.hparams(), "aux_lr": self.lr, **decay, "aux": type(self.aux_loss).__name__}

    def state_dict(self) -> dict:
        return {"update": self.update.state_dict(), "aux_optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.update.load_state_dict(state["update"])
        self.optimizer.load_state_dict(state["aux_optimizer"])
