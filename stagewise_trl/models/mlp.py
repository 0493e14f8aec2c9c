"""Fully connected networks of the touch stage and the hand-eye map (sizes from the paper)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn
from torchrl.modules import Actor, ValueOperator

from stagewise_trl.checks import check_choice

__all__ = ["MLP", "TouchActorNet", "TouchCriticNet", "HandEyeMLP", "HAND_EYE_ACTIVATIONS", "make_touch_actor",
           "make_touch_critic"]


class MLP(nn.Sequential):
    """Linear layers with ReLU between them and a linear output (no squashing)."""

    def __init__(self, in_features: int, hidden: Sequence[int], out_features: int,
                 activation: type[nn.Module] = nn.ReLU) -> None:
        layers: list[nn.Module] = []
        width = in_features
        for h in hidden:
            layers += [nn.Linear(width, h), activation()]
            width = h
        layers.append(nn.Linear(width, out_features))
        super().__init__(*layers)

    def stacked_forward(self, params: dict[str, torch.Tensor], x: torch.Tensor) -> torch.Tensor:
        """The network under ``n`` stacked parameter sets at once: ``params[name]`` is (n, *shape) for each
        of ``named_parameters()``; x (B, in) -> (n, B, out). One batched product per layer (TD3's twin
        critics: a faster pass than ``vmap`` over ``functional_call``)."""
        h = None
        for i, layer in enumerate(self):
            if isinstance(layer, nn.Linear):
                weight, bias = params[f"{i}.weight"], params[f"{i}.bias"]
                h = (torch.baddbmm(bias.unsqueeze(1), x.expand(weight.shape[0], *x.shape), weight.transpose(1, 2))
                     if h is None else torch.baddbmm(bias.unsqueeze(1), h, weight.transpose(1, 2)))
            else:
                h = layer(h)
        return h


def _small_last_layer(net: nn.Sequential, scale: float) -> None:
    # Lillicrap et al. (2016) start the output layer near zero so initial actions/Q are ~0 (our choice).
    last = net[-1]
    nn.init.uniform_(last.weight, -scale, scale)
    nn.init.uniform_(last.bias, -scale, scale)


class TouchActorNet(nn.Module):
    """pi(q_camera, q_robot) -> Δq_robot: 10 -> 200 -> 150 -> 7, linear output (paper; inverting gradients)."""

    def __init__(self, obs_dims: Sequence[int] = (3, 7), action_dim: int = 7,
                 hidden: Sequence[int] = (200, 150), init_scale: float = 3e-3) -> None:
        super().__init__()
        self.net = MLP(sum(obs_dims), hidden, action_dim)
        _small_last_layer(self.net, init_scale)

    def forward(self, *obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs[0] if len(obs) == 1 else torch.cat(obs, -1))


class TouchCriticNet(nn.Module):
    """Q(q_camera, q_robot, a): (10 + 7) -> 250 -> 200 -> 1 (paper). The last input is the action."""

    def __init__(self, obs_dims: Sequence[int] = (3, 7), action_dim: int = 7,
                 hidden: Sequence[int] = (250, 200), init_scale: float = 3e-3) -> None:
        super().__init__()
        self.net = MLP(sum(obs_dims) + action_dim, hidden, 1)
        _small_last_layer(self.net, init_scale)

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat(inputs, -1))

    def stacked_forward(self, params: dict[str, torch.Tensor], *inputs: torch.Tensor) -> torch.Tensor:
        """Q under ``n`` stacked parameter sets (names as ``named_parameters()``): (n, B, 1)."""
        return self.net.stacked_forward({k[len("net."):]: v for k, v in params.items()}, torch.cat(inputs, -1))


HAND_EYE_ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU}


class HandEyeMLP(nn.Module):
    """f_eta: q_robot (7) -> q_camera (3), hidden 10 and 5 (paper), tanh (our choice; the paper names none).

    With ReLU, the 5-unit layer lost 4 units for good (dead: zero for every pose of D) in one of
    three seeds and f_eta stalled at an 11° error; tanh has no dead units and, refitted on two
    seeds' D, a lower error in every one of 3 initialisations. ``activation="relu"`` rebuilds the
    f_eta of artifacts made before (they carry no activation name).
    """

    def __init__(self, in_features: int = 7, hidden: Sequence[int] = (10, 5), out_features: int = 3,
                 activation: str = "tanh") -> None:
        super().__init__()
        self.activation = check_choice("activation", activation, tuple(HAND_EYE_ACTIVATIONS))
        self.net = MLP(in_features, hidden, out_features, activation=HAND_EYE_ACTIVATIONS[activation])

    def forward(self, q_robot: torch.Tensor) -> torch.Tensor:
        return self.net(q_robot)


def _dim(spec: Any) -> int:
    return int(spec.shape[-1])


def make_touch_actor(action_spec: Any, obs_keys: Sequence[Any] = ("q_camera", "q_robot"),
                     obs_dims: Sequence[int] = (3, 7), action_key: Any = "action",
                     hidden: Sequence[int] = (200, 150)) -> Actor:
    """``Actor`` reading ``obs_keys`` (concatenated inside the net) and writing ``action_key``."""
    net = TouchActorNet(obs_dims, _dim(action_spec), hidden)
    return Actor(net, in_keys=list(obs_keys), out_keys=[action_key], spec=action_spec)


def make_touch_critic(action_spec: Any, obs_keys: Sequence[Any] = ("q_camera", "q_robot"),
                      obs_dims: Sequence[int] = (3, 7), action_key: Any = "action",
                      hidden: Sequence[int] = (250, 200)) -> ValueOperator:
    """``ValueOperator`` reading ``obs_keys`` + action and writing ``state_action_value``."""
    net = TouchCriticNet(obs_dims, _dim(action_spec), hidden)
    return ValueOperator(net, in_keys=[*obs_keys, action_key])
