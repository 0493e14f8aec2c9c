"""The hand-eye map f_η: q_robot -> q_camera, learned online from the hand fixations (paper §III-D).

"During learning, training pairs (q_robot, q_camera) are added to D when the reward is above a fixed
threshold. When the number of samples in D is higher than the batch size N_bf, we train f_η on random
batches of D as soon as a new sample is added to D." :class:`HandEyeLearner` is exactly that, as an
``on_batch`` hook of the stage-2 trainer: it reads the collected transitions (the *next* step's
reward, arm and head joints: the pair the reward scored), keeps D, and takes one Adam step per new
sample. It reads no privileged key; :func:`hand_eye_error_deg` scores a map against the analytic
hand-fixation angles, for evaluation only.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
from tensordict import TensorDictBase

from stagewise_trl.models import HandEyeMLP

__all__ = ["HandEyeLearner", "hand_eye_error_deg", "hand_eye_from_artifact"]


class HandEyeLearner:
    """D and f_η, grown and fitted online from stage-2 transitions.

    Args:
        threshold: a pair joins D when the fixation reward at that step is above it (our choice:
            1.7 of the eq.-7 reward's maximum 2: the two cameras' offsets sum to < 6.7 px at 64x64).
        batch_size: N_bf, the f_η minibatch (paper: 32).
        lr: f_η's Adam learning rate (our choice: 1e-3).
        capacity: the largest D kept, oldest pairs dropped first (our choice: 200 000).
        seed: the generator that draws f_η's minibatches (and f_η's initial weights).
        model: f_η to fit (default a new ``HandEyeMLP(activation=activation)``).
        activation: the default f_η's hidden activation (``HandEyeMLP``: tanh | relu).
        reward_key / q_robot_key / q_camera_key: where the transitions hold them (under ``next``).
    """

    def __init__(self, threshold: float = 1.7, *, batch_size: int = 32, lr: float = 1e-3, capacity: int = 200_000,
                 seed: int = 0, model: HandEyeMLP | None = None, activation: str = "tanh", reward_key: str = "reward",
                 q_robot_key: str = "q_robot", q_camera_key: str = "q_camera") -> None:
        if not -2.0 <= threshold < 2.0:
            raise ValueError(f"threshold {threshold} must lie in [-2, 2), the fixation reward's range "
                             "(r_left + r_right, eq. 7): at 2 no sample could ever join D")
        if batch_size < 1 or lr <= 0 or capacity < batch_size:
            raise ValueError("batch_size must be >= 1, lr > 0 and capacity >= batch_size")
        self.threshold, self.batch_size, self.lr, self.capacity = float(threshold), int(batch_size), float(lr), capacity
        self.keys = (reward_key, q_robot_key, q_camera_key)
        torch.manual_seed(seed)  # f_η's initial weights follow the stage's seed
        self.model = model or HandEyeMLP(activation=activation)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=lr)
        self.generator = torch.Generator().manual_seed(seed)
        self.q_robot = torch.empty(0, 7)
        self.q_camera = torch.empty(0, 3)
        self.candidates = 0
        self.rejected = 0
        self.updates = 0
        self.last_loss = float("nan")

    def __len__(self) -> int:
        return self.q_robot.shape[0]

    def __call__(self, data: TensorDictBase) -> dict[str, float]:
        reward_key, q_robot_key, q_camera_key = self.keys
        nxt = data.get("next")
        for key in self.keys:
            if key not in nxt.keys():
                raise KeyError(f"HandEyeLearner: no ('next', {key!r}) in the batch; keys: {sorted(map(str, nxt.keys()))}")
        reward = nxt.get(reward_key).reshape(-1)
        keep = reward > self.threshold
        self.candidates += reward.numel()
        self.rejected += int((~keep).sum())
        new_robot = nxt.get(q_robot_key).reshape(-1, 7)[keep].float()
        new_camera = nxt.get(q_camera_key).reshape(-1, 3)[keep].float()
        for i in range(new_robot.shape[0]):  # one f_η step per new sample, as in the paper
            self.q_robot = torch.cat([self.q_robot, new_robot[i:i + 1]])[-self.capacity:]
            self.q_camera = torch.cat([self.q_camera, new_camera[i:i + 1]])[-self.capacity:]
            if len(self) >= self.batch_size:
                self._step(self.batch_size)
        return {"hand_eye/dataset_size": len(self), "hand_eye/rejected": self.rejected,
                "hand_eye/loss": self.last_loss}

    def _step(self, batch_size: int) -> None:
        idx = torch.randint(len(self), (batch_size,), generator=self.generator)
        loss = (self.model(self.q_robot[idx]) - self.q_camera[idx]).pow(2).mean()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.updates += 1
        self.last_loss = float(loss.detach())

    def fit(self, steps: int, *, batch_size: int | None = None, final_lr_share: float = 1.0) -> float:
        """More f_η steps on D as it is (our choice, after stage 2: D no longer grows).

        ``batch_size``: their minibatch (default N_bf, the online one). The rate falls on a cosine from
        ``lr`` to ``lr * final_lr_share`` over the steps (1: constant): the online fit's last iterate
        carries the noise of its constant rate, which the falling rate anneals out.
        """
        if not 0.0 < final_lr_share <= 1.0:
            raise ValueError(f"final_lr_share {final_lr_share} must lie in (0, 1]: the share of lr the fit ends at")
        if len(self) < self.batch_size:
            raise ValueError(f"D holds {len(self)} pairs, fewer than the batch size {self.batch_size}: "
                             "stage 2 found too few fixations above the threshold")
        batch_size = batch_size or self.batch_size
        group = self.optimizer.param_groups[0]
        for step in range(steps):
            cosine = 0.5 * (1.0 + math.cos(math.pi * step / steps))
            group["lr"] = self.lr * (final_lr_share + (1.0 - final_lr_share) * cosine)
            self._step(batch_size)
        group["lr"] = self.lr
        return self.last_loss

    def summary(self) -> dict[str, float]:
        return {"dataset_size": len(self), "candidates": self.candidates, "rejected": self.rejected,
                "updates": self.updates, "last_loss": self.last_loss}

    def state_dict(self) -> dict:
        return {"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                "generator": self.generator.get_state(), "q_robot": self.q_robot.clone(),
                "q_camera": self.q_camera.clone(), "candidates": self.candidates, "rejected": self.rejected,
                "updates": self.updates, "last_loss": self.last_loss}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
        self.q_robot, self.q_camera = state["q_robot"].clone(), state["q_camera"].clone()
        self.candidates, self.rejected = int(state["candidates"]), int(state["rejected"])
        self.updates, self.last_loss = int(state["updates"]), float(state["last_loss"])


def hand_eye_from_artifact(hand_eye: dict[str, Any]) -> HandEyeMLP:
    """f_η from a stage-2 artifact's ``payload["hand_eye"]`` (artifacts from before the activation field: ReLU)."""
    model = HandEyeMLP(activation=hand_eye.get("activation", "relu"))
    model.load_state_dict(hand_eye["model"])
    return model


@torch.no_grad()
def hand_eye_error_deg(model: Callable[[torch.Tensor], torch.Tensor], poses: int = 500, seed: int = 123,
                       image_size: int = 16) -> dict[str, Any]:
    """f_η against the analytic hand-fixation angles on ``poses`` held-out stage-2 arm poses (degrees)."""
    from stagewise_trl.tasks import make_env

    env = make_env("hand_fixation", num_envs=min(poses, 50), seed=seed, image_size=image_size)
    q_robot, truth = [], []
    while sum(t.shape[0] for t in q_robot) < poses:
        td = env.reset()
        q_robot.append(td["q_robot"].reshape(-1, 7))
        truth.append(td["privileged", "hand_fixation_q_camera"].reshape(-1, 3))
    env.close()
    q_robot, truth = torch.cat(q_robot)[:poses], torch.cat(truth)[:poses]
    err = torch.rad2deg((model(q_robot) - truth).abs())  # (poses, 3): tilt, pan_left, pan_right
    norm = torch.rad2deg((model(q_robot) - truth).norm(dim=-1))
    return {"poses": poses, "median_deg": float(norm.median()), "p90_deg": float(norm.quantile(0.9)),
            "median_deg_per_joint": err.median(0).values.tolist(), "p90_deg_per_joint": err.quantile(0.9, 0).tolist()}
