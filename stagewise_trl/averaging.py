"""An exponential moving average of a module's parameters: the policy a run evaluates and keeps.

Weight averaging steadies an off-policy actor whose updates swing it between neighbouring
evaluations (Nikishin et al., 2018, "Improving stability in deep reinforcement learning with weight
averaging"): the average changes slowly where the actor itself oscillates around a good policy.
"""

from __future__ import annotations

import copy
from typing import Any, Mapping

import torch
from torch import nn

from stagewise_trl.checks import check_real

__all__ = ["ParameterAverage"]


class ParameterAverage:
    """Keeps ``module``'s average: after each of the source's updates, avg <- avg + rate * (param - avg).

    Args:
        source: the module being trained (its parameters are read, never written).
        rate: the weight of one update, in (0, 1); the average spans about ``1 / rate`` updates.

    ``module`` is the averaged copy (no gradients; its buffers follow the source's). ``state_dict`` /
    ``load_state_dict`` make it part of a checkpoint.
    """

    def __init__(self, source: nn.Module, rate: float):
        self.rate = check_real("policy_average", rate, gt=0.0, lt=1.0, note="the weight of one update")
        self.source = source
        self.module = copy.deepcopy(source).requires_grad_(False)
        self.updates = 0

    @torch.no_grad()
    def update(self, n: int = 1) -> None:
        """Fold in the source's parameters as if after each of ``n`` updates at once (one lerp)."""
        if n <= 0:
            return
        weight = 1.0 - (1.0 - self.rate) ** n
        torch._foreach_lerp_(list(self.module.parameters()), [p.detach() for p in self.source.parameters()], weight)
        for mine, theirs in zip(self.module.buffers(), self.source.buffers()):
            mine.copy_(theirs)
        self.updates += n

    def state_dict(self) -> dict[str, Any]:
        return {"module": self.module.state_dict(), "updates": self.updates}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.module.load_state_dict(state["module"])
        self.updates = int(state["updates"])

    def summary(self) -> dict[str, Any]:
        return {"rate": self.rate, "updates": self.updates}
