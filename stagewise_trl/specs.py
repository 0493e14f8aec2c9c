"""Helpers on TorchRL specs shared by the losses and the exploration noise.

Inverting gradients scale the action's gradient by the room left to the bounds, and the exploration
noise clips to them: both read the bounds here. Only torch is imported, so that the transforms and
the losses can use it without the simulator.
"""

from __future__ import annotations

from typing import Any

import torch

__all__ = ["action_bounds"]


def action_bounds(spec: Any, action_key: Any = "action") -> tuple[torch.Tensor, torch.Tensor]:
    """(low, high) float tensors from a Bounded spec or a Composite holding ``action_key``."""
    if spec is None:
        raise ValueError("inverting gradients needs a bounded action spec (pass action_spec= or an Actor with spec)")
    leaf = spec
    if hasattr(spec, "keys") and action_key in spec.keys(True, True):
        leaf = spec[action_key]
    space = getattr(leaf, "space", None)
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    if low is None or high is None:
        raise ValueError(f"action spec {type(leaf).__name__} has no bounds; inverting gradients needs Bounded")
    low, high = low.detach().clone().float(), high.detach().clone().float()
    if not (torch.isfinite(low).all() and torch.isfinite(high).all()) or high.abs().max() > 1e30:
        raise ValueError(f"action spec {type(leaf).__name__} has no finite bounds; inverting gradients needs Bounded")
    while low.ndim > 1:  # spec of a batched env: [num_envs, ..., action_dim], same bounds per env
        if not (torch.equal(low, low[:1].expand_as(low)) and torch.equal(high, high[:1].expand_as(high))):
            raise ValueError("the batched action spec has different bounds per env; pass low/high explicitly")
        low, high = low[0], high[0]
    if not torch.all(high > low):
        raise ValueError(f"action spec needs high > low everywhere, got low={low.tolist()} high={high.tolist()}")
    return low, high
