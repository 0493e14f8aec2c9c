"""Reuse of encoder features within one loss evaluation.

One DDPG loss evaluation runs the critic's image encoder on the same observation up to three
times: Q(s, a) (with gradient), the actor pi(s) (reads the shared encoder without gradient) and
Q(s, pi(s)) with detached critic weights. Inside :func:`feature_scope` (the loss opens one per
call) an encoder wrapped with :func:`cached` computes each (input tensors, weights) pair once.
The scope ends with the call, so an optimizer step can never leave stale features behind.
A scope opened inside another joins it: :class:`~stagewise_trl.objectives.auxiliary.AuxiliaryUpdate`
opens one around its auxiliary loss and the RL update, whose step leaves the encoder's weights as
they are, so the encoder runs once on the batch's observation for both.
"""

from __future__ import annotations

import contextlib
import contextvars
from collections.abc import Callable, Iterator, Sequence

import torch
from torch import nn

__all__ = ["feature_scope", "cached"]

_SCOPE: contextvars.ContextVar[dict | None] = contextvars.ContextVar("stagewise_feature_scope", default=None)


@contextlib.contextmanager
def feature_scope() -> Iterator[None]:
    if _SCOPE.get() is not None:  # inside an open scope: join it
        yield
        return
    token = _SCOPE.set({})
    try:
        yield
    finally:
        _SCOPE.reset(token)


def cached(module: nn.Module, inputs: Sequence[torch.Tensor], compute: Callable[[], torch.Tensor]) -> torch.Tensor:
    """``compute()``, memoised inside a :func:`feature_scope` on the inputs and the weights' storage.

    A caller that needs no gradient (no-grad mode, or weights that do not require grad, e.g. a
    detached copy sharing storage) gets the features detached; a caller that needs gradient
    gets features with their graph (recomputed if only a detached version was cached).
    """
    scope = _SCOPE.get()
    if scope is None or torch.compiler.is_compiling():
        # under torch.compile the memo's id()/data_ptr() keys would recompile every call; the
        # compiled graph is traced whole instead
        return compute()
    params = list(module.parameters())
    key = (tuple(id(x) for x in inputs), tuple(p.data_ptr() for p in params))
    wants_graph = torch.is_grad_enabled() and any(p.requires_grad for p in params)
    hit = scope.get(key)
    if hit is not None and all(a is b for a, b in zip(hit[0], inputs, strict=True)):
        feat = hit[1]
        if not wants_graph:
            return feat.detach()
        if feat.requires_grad:
            return feat
    feat = compute()
    scope[key] = (tuple(inputs), feat)
    return feat if wants_graph else feat.detach()
