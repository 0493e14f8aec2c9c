"""Fixation policy and critic from the two head-camera images and the camera joints.

Inputs: ``pixels_left``, ``pixels_right`` (uint8, [..., H, W, 3]) and ``q_camera`` ([..., 3]);
output: Δq_camera (3). The paper does not give this architecture; it is our choice, sized for
a 2-core CPU: the two images are stacked into 6 channels and go through 3 stride-2 3x3
convolutions with 16 channels (separate encoders, or 32 channels, halve the DDPG updates per
second a 2-core CPU runs), then one linear layer to a small feature vector.

The actor *shares the critic's encoder* and reads it without gradient (detached): the
encoder is trained by the critic's TD loss only, as in many pixel DDPG/SAC agents (e.g.
SAC-AE, DrQ), because (1) one conv stack per update instead of two roughly halves the cost of
an update here, and (2) the actor's -Q gradient through a shared encoder destabilises the
critic's features. The actor still holds the encoder as a submodule, so a saved actor is a
complete policy; optimizers must therefore take the shared parameters once (the trainer does).
Within one loss evaluation the encoder runs once per observation (``models.cache``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn
from torchrl.modules import Actor, ValueOperator

from stagewise_trl.config import choice
from stagewise_trl.models.autoencoder import to_float_image
from stagewise_trl.models.cache import cached
from stagewise_trl.models.mlp import MLP, _small_last_layer

__all__ = ["StereoEncoder", "FixationCriticNet", "FixationActorNet", "make_fixation_critic",
           "make_fixation_actor", "make_fixation_actor_critic", "TargetEncoder", "TargetActorNet",
           "TargetCriticNet", "make_target_fixation_actor_critic", "DetectorFeatures",
           "make_detector_fixation_actor_critic", "CONV_PRECISIONS", "resolve_conv_precision"]

CONV_PRECISIONS = ("auto", "fp32", "bf16")


def resolve_conv_precision(precision: str) -> str:
    """``fp32`` or ``bf16``: ``auto`` is bf16 where the CPU computes it natively (AMX or AVX512-BF16
    convolutions in oneDNN), else fp32 (emulated bf16 would be slower than fp32)."""
    choice("conv precision", precision, CONV_PRECISIONS)
    if precision != "auto":
        return precision
    native = torch.backends.mkldnn.is_available() and (torch.cpu._is_amx_tile_supported()
                                                       or torch.cpu._is_avx512_bf16_supported())
    return "bf16" if native else "fp32"


class StereoEncoder(nn.Module):
    """Two uint8 HWC images -> feature vector: 3 stride-2 convs (16 ch) + linear + LayerNorm (our choice)."""

    def __init__(self, image_size: Sequence[int] = (64, 64), channels: int = 16, num_layers: int = 3,
                 feature_dim: int = 64) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = 6
        for _ in range(num_layers):
            layers += [nn.Conv2d(width, channels, 3, stride=2, padding=1), nn.ReLU()]
            width = channels
        self.convs = nn.Sequential(*layers)
        with torch.no_grad():
            flat = self.convs(torch.zeros(1, 6, *image_size)).numel()
        self.image_size = tuple(image_size)
        self.head = nn.Sequential(nn.Linear(flat, feature_dim), nn.LayerNorm(feature_dim))
        self.feature_dim = feature_dim

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        # computed once per loss evaluation for Q(s,a), pi(s) and Q(s,pi(s)) (see models.cache)
        return cached(self, (left, right), lambda: self._encode(left, right))

    def _encode(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        lead = left.shape[:-3]
        x = torch.cat([left, right], -1).reshape(-1, *left.shape[-3:-1], 6)
        x = to_float_image(x)  # uint8 HWC -> float CHW in [0, 1]
        feat = self.head(self.convs(x).flatten(1))
        return feat.reshape(*lead, self.feature_dim)


class FixationCriticNet(nn.Module):
    """Q(I_left, I_right, q_camera, a) = MLP([encoder(I), q_camera, a]); hidden 200 (our choice)."""

    def __init__(self, image_size: Sequence[int] = (64, 64), channels: int = 16, feature_dim: int = 64,
                 camera_dim: int = 3, action_dim: int = 3, hidden: Sequence[int] = (200,)) -> None:
        super().__init__()
        self.encoder = StereoEncoder(image_size, channels, 3, feature_dim)
        self.q = MLP(feature_dim + camera_dim + action_dim, hidden, 1)
        _small_last_layer(self.q, 3e-3)

    def forward(self, left, right, q_camera, action):
        return self.q(torch.cat([self.encoder(left, right), q_camera, action], -1))


class FixationActorNet(nn.Module):
    """pi(I_left, I_right, q_camera) -> Δq_camera, linear output; reads the critic's encoder detached."""

    def __init__(self, encoder: StereoEncoder, camera_dim: int = 3, action_dim: int = 3,
                 hidden: Sequence[int] = (200,)) -> None:
        super().__init__()
        self.encoder = encoder
        self.pi = MLP(encoder.feature_dim + camera_dim, hidden, action_dim)
        _small_last_layer(self.pi, 3e-3)

    def forward(self, left, right, q_camera):
        with torch.no_grad():  # shared encoder: trained by the critic only (see module docstring)
            feat = self.encoder(left, right)
        return self.pi(torch.cat([feat, q_camera], -1))


_IN = ("pixels_left", "pixels_right", "q_camera")


def make_fixation_critic(action_spec: Any, in_keys: Sequence[Any] = _IN, action_key: Any = "action",
                         image_size: Sequence[int] = (64, 64), channels: int = 16,
                         feature_dim: int = 64, hidden: Sequence[int] = (200,)) -> ValueOperator:
    net = FixationCriticNet(image_size, channels, feature_dim, 3, int(action_spec.shape[-1]), hidden)
    return ValueOperator(net, in_keys=[*in_keys, action_key])


def make_fixation_actor(action_spec: Any, critic: ValueOperator, in_keys: Sequence[Any] = _IN,
                        action_key: Any = "action", hidden: Sequence[int] = (200,)) -> Actor:
    """The actor on top of ``critic``'s encoder (shared, detached)."""
    encoder = critic.module.encoder
    net = FixationActorNet(encoder, 3, int(action_spec.shape[-1]), hidden)
    return Actor(net, in_keys=list(in_keys), out_keys=[action_key], spec=action_spec)


def make_fixation_actor_critic(action_spec: Any, **kwargs: Any) -> tuple[Actor, ValueOperator]:
    actor_kw = {k: kwargs.pop(k) for k in ("actor_hidden",) if k in kwargs}
    critic = make_fixation_critic(action_spec, **kwargs)
    in_keys = kwargs.get("in_keys", _IN)
    action_key = kwargs.get("action_key", "action")
    actor = make_fixation_actor(action_spec, critic, in_keys, action_key,
                                hidden=actor_kw.get("actor_hidden", (200,)))
    return actor, critic


# -- the perception-bottleneck fixation networks (what stages 1-2 train) ----------------------------

class TargetEncoder(nn.Module):
    """Per camera, where the target is: uint8 images -> (x, y, visibility logit) per camera, (..., 6).

    Our choice (the paper gives no architecture; a plain strided conv encoder trained by the critic
    alone learned nothing in 15 CPU minutes, README "The representation"): a spatial soft-argmax
    (keypoint) encoder, which outputs image coordinates directly, shared by both cameras (they see
    the same kind of scene). Two convolutions (the first stride 2), ``keypoints`` softmax maps
    whose expected (x, y) go through one linear layer to the target's position in normalised image
    coordinates ((px - centre) / (size / 2), so about [-1, 1]) and a visibility logit.

    It is trained by regression on the reward's own detector outputs (weak supervision, see
    :class:`~stagewise_trl.objectives.auxiliary.DetectorRegression`), never on privileged truths.

    ``conv_precision="bf16"`` runs the convolutions (forward and backward) under bfloat16 autocast,
    weights kept in float32 and the soft-argmax in float32 (our choice where the CPU has native
    bf16: the convolutions are most of a pixel update, and 2-3x faster so); ``auto`` resolves it
    (:func:`resolve_conv_precision`).
    """

    def __init__(self, image_size: int = 32, channels: int = 16, keypoints: int = 8,
                 conv_precision: str = "fp32") -> None:
        super().__init__()
        if image_size % 2:
            raise ValueError(f"image_size must be even, got {image_size}")
        self.conv_precision = resolve_conv_precision(conv_precision)
        self.image_size, self.keypoints = int(image_size), int(keypoints)
        self.convs = nn.Sequential(
            nn.Conv2d(3, channels, 5, stride=2, padding=2), nn.ReLU(),
            nn.Conv2d(channels, channels, 3, padding=1), nn.ReLU(),
            nn.Conv2d(channels, keypoints, 1))
        side = image_size // 2
        grid = (torch.arange(side, dtype=torch.float32) + 0.5) / side * 2 - 1  # feature-cell centres in [-1, 1]
        self.register_buffer("grid", grid)
        self.head = nn.Linear(2 * keypoints, 3)
        self.out_dim = 6

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        return cached(self, (left, right), lambda: self._encode(left, right))

    def features(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        """Detached (x, y, visibility probability) per camera: the policy's view of the target."""
        return _target_features(self, left, right)

    def keypoints_xy(self, images: torch.Tensor) -> torch.Tensor:
        """(N, H, W, 3) uint8 -> (N, K, 2) expected keypoint coordinates in [-1, 1]."""
        with torch.autocast(images.device.type, dtype=torch.bfloat16, enabled=self.conv_precision == "bf16"):
            maps = self.convs(to_float_image(images))  # (N, K, h, w)
        maps = maps.float()  # the soft-argmax in float32
        n, k, h, w = maps.shape
        prob = torch.softmax(maps.reshape(n, k, h * w), -1).reshape(n, k, h, w)
        x = (prob.sum(-2) * self.grid[:w]).sum(-1)
        y = (prob.sum(-1) * self.grid[:h]).sum(-1)
        return torch.stack([x, y], -1)

    def _encode(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        if left.shape[-3:-1] != (self.image_size, self.image_size):
            raise ValueError(f"TargetEncoder expects {self.image_size}x{self.image_size} images, "
                             f"got {tuple(left.shape[-3:-1])}")
        lead = left.shape[:-3]
        both = torch.cat([left.reshape(-1, *left.shape[-3:]), right.reshape(-1, *right.shape[-3:])])
        out = self.head(self.keypoints_xy(both).flatten(1))  # (2N, 3)
        n = out.shape[0] // 2
        return torch.cat([out[:n], out[n:]], -1).reshape(*lead, 6)


def _features_of(out: torch.Tensor) -> torch.Tensor:
    """Encoder output (x, y, visibility logit per camera) -> (x, y, visibility probability) per camera."""
    return torch.cat([out[..., 0:2], torch.sigmoid(out[..., 2:3]), out[..., 3:5], torch.sigmoid(out[..., 5:6])], -1)


def _target_features(encoder: TargetEncoder, left, right) -> torch.Tensor:
    """Detached (x, y, visibility probability) per camera: the policy's view of the target."""
    with torch.no_grad():
        return _features_of(encoder(left, right))


class DetectorFeatures(nn.Module):
    """The detector's own outputs as the policy's view of the target: (x, y, confidence) per camera, (..., 6).

    The policy input of ``policy_input=detector`` (our choice, beside the paper's pixel policy): the
    reward's detector already says where the target is, so the policy reads its positions (in the
    :class:`TargetEncoder`'s normalised coordinates, (px - centre) / (size / 2)) and confidences
    directly instead of learning to regress them from the images. Still weakly supervised: the
    detector needs no label. No parameters; inputs: position (..., 2) and confidence (..., 1) per
    camera, left then right.
    """

    out_dim = 6

    def __init__(self, detector_image_size: int = 64) -> None:
        super().__init__()
        if detector_image_size < 2:
            raise ValueError(f"detector_image_size must be >= 2, got {detector_image_size}")
        self.half, self.centre = detector_image_size / 2.0, (detector_image_size - 1) / 2.0

    def features(self, position_left, confidence_left, position_right, confidence_right) -> torch.Tensor:
        return torch.cat([(position_left - self.centre) / self.half, confidence_left,
                          (position_right - self.centre) / self.half, confidence_right], -1)


class TargetActorNet(nn.Module):
    """pi(observation, q_camera) -> Δq_camera: MLP on [target features, q_camera], linear output.

    ``encoder`` turns the observation into the target's features (:class:`TargetEncoder` from the
    images, detached; :class:`DetectorFeatures` from the detector's outputs). ``reads_q_camera=False``:
    the MLP sees the features only (q_camera is still taken, and ignored): a servo from the image alone,
    which cannot learn a pull towards the typical gaze of the training scenes."""

    def __init__(self, encoder: nn.Module, camera_dim: int = 3, action_dim: int = 3,
                 hidden: Sequence[int] = (200, 150), reads_q_camera: bool = True) -> None:
        super().__init__()
        self.encoder, self.reads_q_camera = encoder, bool(reads_q_camera)
        self.pi = MLP(encoder.out_dim + (camera_dim if self.reads_q_camera else 0), hidden, action_dim)
        _small_last_layer(self.pi, 3e-3)

    def forward(self, *observation_and_q_camera):
        *observation, q_camera = observation_and_q_camera
        features = self.encoder.features(*observation)
        return self.pi(torch.cat([features, q_camera], -1) if self.reads_q_camera else features)


class TargetCriticNet(nn.Module):
    """Q(observation, q_camera, a): MLP on [target features, q_camera, a] (features detached);
    ``reads_q_camera=False``: on [target features, a] (q_camera taken and ignored)."""

    def __init__(self, encoder: nn.Module, camera_dim: int = 3, action_dim: int = 3,
                 hidden: Sequence[int] = (250, 200), reads_q_camera: bool = True) -> None:
        super().__init__()
        self.encoder, self.reads_q_camera = encoder, bool(reads_q_camera)
        self.q = MLP(encoder.out_dim + (camera_dim if self.reads_q_camera else 0) + action_dim, hidden, 1)
        _small_last_layer(self.q, 3e-3)

    def forward(self, *observation_q_camera_and_action):
        *observation, q_camera, action = observation_q_camera_and_action
        features = self.encoder.features(*observation)
        inputs = [features, q_camera, action] if self.reads_q_camera else [features, action]
        return self.q(torch.cat(inputs, -1))


# Which of the fixation networks read q_camera beside the target's features (``q_camera_input``).
Q_CAMERA_INPUTS = {"both": (True, True), "critic": (False, True), "none": (False, False)}


def make_target_fixation_actor_critic(action_spec: Any, *, image_size: int = 32, channels: int = 16,
                                      keypoints: int = 8, in_keys: Sequence[Any] = _IN,
                                      action_key: Any = "action", actor_hidden: Sequence[int] = (200, 150),
                                      critic_hidden: Sequence[int] = (250, 200), conv_precision: str = "fp32",
                                      q_camera_input: str = "both") -> tuple[Actor, ValueOperator, TargetEncoder]:
    """Actor and critic of stages 1-2 sharing one :class:`TargetEncoder` (returned third); ``q_camera_input``:
    which of them read q_camera (:data:`Q_CAMERA_INPUTS`)."""
    actor_reads, critic_reads = Q_CAMERA_INPUTS[q_camera_input]
    encoder = TargetEncoder(image_size, channels, keypoints, conv_precision=conv_precision)
    dim = int(action_spec.shape[-1])
    actor = Actor(TargetActorNet(encoder, 3, dim, actor_hidden, reads_q_camera=actor_reads),
                  in_keys=list(in_keys), out_keys=[action_key], spec=action_spec)
    critic = ValueOperator(TargetCriticNet(encoder, 3, dim, critic_hidden, reads_q_camera=critic_reads),
                           in_keys=[*in_keys, action_key])
    return actor, critic, encoder


def make_detector_fixation_actor_critic(action_spec: Any, *, detector_image_size: int,
                                        position_keys: Sequence[Any], confidence_keys: Sequence[Any],
                                        camera_key: Any = "q_camera", action_key: Any = "action",
                                        actor_hidden: Sequence[int] = (200, 150),
                                        critic_hidden: Sequence[int] = (250, 200),
                                        q_camera_input: str = "both") -> tuple[Actor, ValueOperator]:
    """Actor and critic of stages 1-2 on the detector's outputs (``policy_input=detector``).

    ``position_keys`` / ``confidence_keys``: the detector's outputs per camera (left, right), e.g.
    ``AnomalyDetector().position_keys``; the same networks as the pixel policy's above its encoder.
    """
    if len(position_keys) != 2 or len(confidence_keys) != 2:
        raise ValueError(f"one position and one confidence key per camera (left, right): got {list(position_keys)}, "
                         f"{list(confidence_keys)}")
    actor_reads, critic_reads = Q_CAMERA_INPUTS[q_camera_input]
    features = DetectorFeatures(detector_image_size)
    in_keys = [position_keys[0], confidence_keys[0], position_keys[1], confidence_keys[1], camera_key]
    dim = int(action_spec.shape[-1])
    actor = Actor(TargetActorNet(features, 3, dim, actor_hidden, reads_q_camera=actor_reads), in_keys=in_keys,
                  out_keys=[action_key], spec=action_spec)
    critic = ValueOperator(TargetCriticNet(features, 3, dim, critic_hidden, reads_q_camera=critic_reads),
                           in_keys=[*in_keys, action_key])
    return actor, critic
