"""The transforms' argument checks: each returns the value (normalised) or raises a ``ValueError``
naming the argument, what was given and what is valid.

Without them a bad key or number fails later and elsewhere: a ``None`` key as tensordict's
``'key should be a Sequence<NestedKey>'``, ``0`` as a key list as ``'int' object is not iterable``,
a NaN bandwidth not at all (``nan <= 0`` is False) but as NaN positions at every step. The env
options have the same kind of checks in ``tasks/common.py``; these stay here so the transforms do
not import the simulator.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["check_key", "check_keys", "check_real", "check_int", "check_bool"]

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


def _is_bool(value: Any) -> bool:
    return isinstance(value, (bool, np.bool_))


def _finite(value: Any) -> bool:
    if _is_bool(value) or not isinstance(value, (int, float, np.integer, np.floating)):
        return False  # a bool, complex, tensor, array or str is not "a number" here
    try:
        return math.isfinite(value)
    except OverflowError:  # an int beyond float's range
        return False


def check_real(name: str, value: Any, *, gt: float | None = None, lt: float | None = None,
               ge: float | None = None, le: float | None = None, note: str = "") -> float:
    """A finite real number (not a bool) within the given bounds, as a ``float``.

    ``note`` is appended to the message (e.g. the paper's value).
    """
    ok = (_finite(value) and (gt is None or value > gt) and (lt is None or value < lt)
          and (ge is None or value >= ge) and (le is None or value <= le))
    if not ok:
        if ge is not None and le is not None:
            valid = f"in [{ge:g}, {le:g}]"
        else:
            valid = " and ".join(f"{op} {b:g}" for op, b in ((">", gt), (">=", ge), ("<", lt), ("<=", le))
                                 if b is not None)
        raise ValueError(f"{name} must be finite and {valid} (a real number{note}), got {value!r}")
    return float(value)


def check_int(name: str, value: Any, low: int) -> int:
    """An int (numpy's too; not a bool, whose True would count as 1) ``>= low``."""
    if isinstance(value, (int, np.integer)) and not _is_bool(value) and value >= low:
        return int(value)
    raise ValueError(f"{name} must be an int >= {low}, got {value!r}")


def check_bool(name: str, value: Any) -> bool:
    """True or False (numpy's too); not a truthy object, whose ``bool()`` may fail or mislead."""
    if not _is_bool(value):
        raise ValueError(f"{name} must be True or False, got {value!r}")
    return bool(value)
