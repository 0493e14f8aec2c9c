"""Applying a transform to a stored batch (replay buffer, offline data) rather than inside an env."""

from __future__ import annotations

from typing import Callable, Sequence

from tensordict import TensorDictBase


def has_keys(tensordict: TensorDictBase, keys: Sequence) -> bool:
    present = tensordict.keys(include_nested=True)
    return all(k in present for k in keys)


def write_root_and_next(tensordict: TensorDictBase, in_keys: Sequence,
                        write: Callable[[TensorDictBase], TensorDictBase], *, root: bool, what: str
                        ) -> TensorDictBase:
    """Run ``write`` on the ``"next"`` entry and, if ``root``, on the root, wherever ``in_keys`` are.

    A transition batch holds the observation at t at its root and at t+1 under ``"next"``; a
    batch holding the inputs in neither place raises a ``KeyError`` naming them and ``what``.
    """
    done_any = False
    nxt = tensordict.get("next", None)
    if isinstance(nxt, TensorDictBase) and has_keys(nxt, in_keys):
        write(nxt)
        done_any = True
    if root and has_keys(tensordict, in_keys):
        write(tensordict)
        done_any = True
    if not done_any:
        raise KeyError(f"{what}: the tensordict holds {list(in_keys)} neither at its root nor under 'next'")
    return tensordict
