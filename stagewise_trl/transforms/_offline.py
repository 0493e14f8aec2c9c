"""Applying a transform to a stored batch (replay buffer, offline data) rather than inside an env."""

from __future__ import annotations

from typing import Callable, Sequence

import torch
from tensordict import TensorDictBase


def has_keys(tensordict: TensorDictBase, keys: Sequence) -> bool:
    present = tensordict.keys(include_nested=True)
    return all(k in present for k in keys)


def present_keys(tensordict: TensorDictBase) -> list:
    """The leaf keys of ``tensordict`` (nested ones as tuples), for error messages."""
    return sorted(tensordict.keys(include_nested=True, leaves_only=True), key=str)


def require_keys(tensordict: TensorDictBase, keys: Sequence, what: str) -> None:
    """Raise a ``KeyError`` naming the missing ``keys`` and those present.

    Needed because ``TensorDict.get`` returns ``None`` for a missing key in tensordict 0.14: without
    this check a missing input shows up later as an ``AttributeError`` on ``None``.
    """
    present = tensordict.keys(include_nested=True)
    missing = [k for k in keys if k not in present]
    if missing:
        raise KeyError(f"{what}: missing input key(s) {missing}; the tensordict holds {present_keys(tensordict)}")


def require_shape(tensordict: TensorDictBase, key, tail: Sequence[int | str], what: str, *,
                  lead: Sequence[int] | None = None, like=None) -> torch.Tensor:
    """``tensordict[key]``, checked to be (*batch, *tail), or (*lead, *tail) when ``lead`` is given
    (the leading dims of ``like``, an input read before, e.g. the other camera's image).

    An int in ``tail`` is that size, a name (``"H"``) any size >= 1. An env's inputs are checked
    once, against its spec; a replay batch's are not, and a wrong shape would otherwise fail deep
    inside (a broadcast, a matmul, an ``IndexError``) without naming the key.
    """
    value = tensordict.get(key)
    shape, batch, tail = tuple(value.shape), tuple(tensordict.batch_size), tuple(tail)
    if lead is None:
        ok = len(shape) >= len(batch) + len(tail)
        expected = f"(*batch, {', '.join(map(str, tail))}) with batch {batch}"
    else:
        lead = tuple(lead)
        ok = len(shape) == len(lead) + len(tail) and shape[:len(lead)] == lead
        expected = f"({', '.join(map(str, lead + tail))})" + (f", as {like!r}" if like is not None else "")
    trailing = shape[len(shape) - len(tail):]
    if not ok or any(size != want if isinstance(want, int) else size < 1
                     for size, want in zip(trailing, tail, strict=True)):
        names = [n for n in tail if isinstance(n, str)]
        raise ValueError(f"{what}: {key!r} has shape {shape}; expected {expected}"
                         + (f" and {', '.join(names)} >= 1" if names else ""))
    return value


def require_spec_keys(spec, keys: Sequence, what: str) -> None:
    """The same check on a ``Composite`` spec, so that a wrong key or a missing upstream transform
    fails when the env is built, not at the first step."""
    present = spec.keys(include_nested=True)
    missing = [k for k in keys if k not in present]
    if missing:
        leaves = sorted(spec.keys(include_nested=True, leaves_only=True), key=str)
        raise KeyError(f"{what}: missing input key(s) {missing} in the observation spec; it holds {leaves}")


def write_root_and_next(tensordict: TensorDictBase, in_keys: Sequence,
                        write: Callable[[TensorDictBase], TensorDictBase], *, root: bool, what: str
                        ) -> TensorDictBase:
    """Run ``write`` on the ``"next"`` entry and, if ``root``, on the root, wherever ``in_keys`` are.

    A transition batch holds the observation at t at its root and at t+1 under ``"next"``; a
    batch holding the inputs in neither place raises a ``KeyError`` naming them, ``what`` and the
    keys the batch holds.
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
        places = [tensordict.keys(include_nested=True)]
        if isinstance(nxt, TensorDictBase):
            places.append(nxt.keys(include_nested=True))
        missing = [k for k in in_keys if not any(k in p for p in places)] or list(in_keys)
        raise KeyError(f"{what}: missing input key(s) {missing}: it needs {list(in_keys)} together at the "
                       f"root or under 'next'; the tensordict holds {present_keys(tensordict)}")
    return tensordict
