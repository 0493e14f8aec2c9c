"""Argument checks shared by the tasks' options, ``make_env`` and the transforms.

Each returns the value (normalised) or raises a ``ValueError`` naming the argument, what was given
and what is valid. Without them a bad value fails later and elsewhere: a NaN bandwidth not at all
(``nan <= 0`` is False) but as NaN positions at every step, ``True`` as a size silently as 1, a
``None`` key as tensordict's ``'key should be a Sequence<NestedKey>'``, ``device='x'`` as torch's
error deep inside the env's constructor.

This module imports only the standard library, numpy and torch, so that the transforms can use it
without importing the simulator (``stagewise_trl.tasks`` imports mujoco and dm_control).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

__all__ = ["torchrl_keys", "FLOAT32_MAX", "is_bool", "is_finite_number", "check_int", "check_real", "check_float32",
           "check_choice", "check_bool", "check_vector", "check_key", "check_keys", "check_device"]

FLOAT32_MAX = float(np.finfo(np.float32).max)  # the largest finite float32 (≈ 3.40282e+38)


def is_bool(value: Any) -> bool:
    """A Python or numpy bool (bool is an int subclass: ``True`` as a size or a count is a mistake, not 1)."""
    return isinstance(value, (bool, np.bool_))


def is_finite_number(value: Any) -> bool:
    """A finite real number: a Python or numpy int or float, not a bool, complex, tensor, array or str."""
    if is_bool(value) or not isinstance(value, (int, float, np.integer, np.floating)):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:  # an int beyond float's range
        return False


# -- numbers, choices, flags ---------------------------------------------------------------------------------
def check_int(name: str, value: Any, low: int, high: int | None = None) -> int:
    """An int (numpy's too; not a bool) in ``low..high`` (``high=None``: no upper bound)."""
    if isinstance(value, (int, np.integer)) and not is_bool(value) and low <= value and (high is None or value <= high):
        return int(value)
    valid = f"an int in {low}..{high}" if high is not None else f"an int ≥ {low}"
    raise ValueError(f"{name} must be {valid}, got {value!r}")


def check_real(name: str, value: Any, unit: str = "", *, gt: float | None = None, ge: float | None = None,
               lt: float | None = None, le: float | None = None, note: str = "") -> float:
    """A finite real number (not a bool) within the given bounds, as a ``float``.

    The message reads ``{name} must be a finite number {bounds} ({unit}; {note}), got {value!r}``,
    e.g. ``action_bound must be a finite number > 0 (rad), got inf``; ``note`` adds context such as
    the paper's value.
    """
    ok = (is_finite_number(value) and (gt is None or value > gt) and (ge is None or value >= ge)
          and (lt is None or value < lt) and (le is None or value <= le))
    if not ok:
        if ge is not None and le is not None and gt is None and lt is None:
            valid = f" in [{ge:g}, {le:g}]"
        else:
            bounds = [f"{op} {bound:g}" for op, bound in ((">", gt), ("≥", ge), ("<", lt), ("≤", le)) if bound is not None]
            valid = f" {' and '.join(bounds)}" if bounds else ""
        context = "; ".join(part for part in (unit, note) if part)
        raise ValueError(f"{name} must be a finite number{valid}{f' ({context})' if context else ''}, got {value!r}")
    return float(value)


def check_float32(name: str, value: float, unit: str, *, scale: float = 1.0, stored_unit: str = "",
                  where: str = "the action spec") -> float:
    """``value`` (a finite float) whose float32 cast — of ``value * scale``, in ``stored_unit`` — stays finite.

    dm_env and TorchRL specs hold bounds as float32: a larger value would become ±inf there (numpy's
    'overflow encountered in cast').
    """
    if abs(value) * scale <= FLOAT32_MAX:
        return value
    limit = FLOAT32_MAX / scale
    stored = f" ({abs(value) * scale:g} {stored_unit})" if scale != 1.0 else ""
    raise ValueError(f"{name}={value!r} {unit}{stored} overflows float32, the dtype of {where}: valid "
                     f"|{name}| ≤ {limit:g} {unit}")


def check_choice(name: str, value: Any, choices: tuple[str, ...]) -> str:
    if isinstance(value, str) and value in choices:
        return value
    raise ValueError(f"unknown {name} {value!r}; valid: {', '.join(choices)}")


def check_bool(name: str, value: Any) -> bool:
    """True or False (numpy's too); not a truthy object, whose ``bool()`` may fail or mislead."""
    if not is_bool(value):
        raise ValueError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def check_vector(name: str, value: Any, n: int, unit: str) -> tuple[float, ...]:
    """``n`` finite numbers (a sequence, a numpy array or a tensor) as a tuple of floats."""
    try:
        raw = np.asarray(value)
    except (TypeError, ValueError, RuntimeError):
        raw = None
    if raw is None or raw.shape != (n,) or raw.dtype.kind not in "iuf" or not np.all(np.isfinite(raw)):
        raise ValueError(f"{name} must be {n} finite numbers ({unit}), got {value!r}")
    return tuple(float(v) for v in raw)


# -- tensordict keys -----------------------------------------------------------------------------------------
_KEY = "a key (a non-empty str, or a non-empty tuple of them for a nested key)"


def _is_key(key: Any) -> bool:
    if isinstance(key, str):
        return bool(key)
    return isinstance(key, tuple) and bool(key) and all(_is_key(k) for k in key)


def check_key(name: str, key: Any) -> Any:
    """A tensordict key: a non-empty ``str`` or a non-empty tuple of such (a list is not a key)."""
    if not _is_key(key):
        raise ValueError(f"{name} must be {_KEY}, got {key!r}")
    return key


def check_keys(name: str, keys: Any) -> list:
    """A non-empty list or tuple of keys (a ``str`` is one key, not a list of its characters)."""
    if not (isinstance(keys, (list, tuple)) and keys and all(_is_key(k) for k in keys)):
        raise ValueError(f"{name} must be a non-empty list or tuple, each item {_KEY}, got {keys!r}")
    return list(keys)


def torchrl_keys(owner: str, which: str, given: Any, named: Sequence[tuple[str, Any, Any]]) -> list:
    """TorchRL's ``in_keys=`` / ``out_keys=`` mapped onto a transform's own key arguments.

    ``named`` lists the arguments ``which`` stands for, in order: (name, value given, its default);
    a value is a key or a list of keys (a group, e.g. one per camera). Without ``given`` the values
    are returned as they are; with it, ``given`` (a key, or a list of them: TorchRL reads a str or a
    tuple as one key) is split over the arguments by their sizes, and an argument also set by name
    is refused, so the two spellings never disagree.
    """
    if given is None:
        return [value for _, value, _ in named]
    keys = [given] if isinstance(given, (str, tuple)) else list(given)
    sizes = [len(value) if isinstance(value, list) else 1 for _, value, _ in named]
    layout = ", ".join(f"{name} ({size})" if isinstance(value, list) else name
                       for (name, value, _), size in zip(named, sizes))
    if len(keys) != sum(sizes):
        raise ValueError(f"{owner}: {which} holds {len(keys)} key(s), expected {sum(sizes)}: {layout}")
    both = [name for name, value, default in named if value != default]
    if both:
        raise ValueError(f"{owner}: give the keys as {which}=[...] or by name ({', '.join(both)}=...), not both")
    out, start = [], 0
    for (name, value, _), size in zip(named, sizes):
        part = keys[start:start + size]
        out.append(check_keys(f"{which} ({name})", part) if isinstance(value, list) else check_key(which, part[0]))
        start += size
    return out


# -- devices -------------------------------------------------------------------------------------------------
def check_device(name: str, value: Any) -> torch.device:
    """A torch device this machine has: the CPU, or a CUDA device when CUDA is available.

    ``torch.device`` alone accepts ``'cuda:7'`` on a machine without it (the error comes at the first
    tensor) and refuses ``'x'``, ``1.5`` or ``-1`` with a RuntimeError or TypeError that does not name
    the argument.
    """
    device = None
    if not is_bool(value):  # torch.device(True) would be cuda:1
        try:
            device = torch.device(value)
        except (RuntimeError, TypeError, ValueError):
            pass
    cuda = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if device is not None and (device.type == "cpu" or (device.type == "cuda" and cuda
                                                        and (device.index is None or device.index < cuda))):
        return device
    valid = (f"'cpu', 'cuda' or 'cuda:0'..'cuda:{cuda - 1}'" if cuda else "'cpu' (this machine has no CUDA device)")
    raise ValueError(f"{name} must be a torch device of this machine: {valid}; got {value!r}")
