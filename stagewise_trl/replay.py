"""The replay buffer of the off-policy stages, and its minibatches checked for NaN/inf.

Uniform replay, as the paper's DDPG. A minibatch phase of ``n`` updates draws ``n x batch_size``
transitions in one ``sample()`` (same distribution as ``n`` draws: uniform with replacement, and
nothing enters the buffer during an update phase): one index/gather, one transform call and one
finite check instead of ``n`` (sampling was the loop's largest cost after the env step, ~1 ms per
minibatch).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, RandomSampler, TensorDictReplayBuffer

from stagewise_trl.config import require
from stagewise_trl.objectives.update import NonFiniteError

__all__ = ["make_replay_buffer", "find_nonfinite", "sample_minibatches", "replay_state", "load_replay_state"]


def find_nonfinite(td: TensorDictBase) -> list[Any]:
    """Keys of floating-point leaves of ``td`` that hold NaN or inf."""
    bad = []
    for key, value in td.items(True, True):
        if torch.is_tensor(value) and value.is_floating_point() and not bool(torch.isfinite(value).all()):
            bad.append(key)
    return bad


def make_replay_buffer(capacity: int, *, transform: Any = None, scratch_dir: str | Path | None = None
                       ) -> TensorDictReplayBuffer:
    """Uniform replay (as the paper): in RAM, or memory-mapped under ``scratch_dir`` (pixel stages)."""
    require(capacity > 0, f"replay capacity must be > 0, got {capacity}")
    storage = (LazyTensorStorage(capacity) if scratch_dir is None
               else LazyMemmapStorage(capacity, scratch_dir=str(scratch_dir), existsok=True))
    return TensorDictReplayBuffer(storage=storage, sampler=RandomSampler(), transform=transform)


def _with_rows(flat: Any, rows: int, fn) -> Any:
    """A TensorDict state (flat keys, ``_metadata`` holding each level's batch size) with ``fn`` applied to
    every tensor and ``rows`` as the leading batch size."""
    out = copy.copy(flat)  # keeps _metadata
    for key, value in flat.items():
        if torch.is_tensor(value):
            out[key] = fn(value)
    out._metadata = type(flat._metadata)(
        (level, {**meta, "batch_size": torch.Size([rows, *meta["batch_size"][1:]])})
        for level, meta in flat._metadata.items())
    return out


def replay_state(replay: TensorDictReplayBuffer) -> dict[str, Any]:
    """The buffer's ``state_dict`` with only its filled rows: a checkpoint's size follows the fill, not the
    preallocated capacity (a stage-3 buffer of 1 000 000 rows is 142 MB whatever holds it)."""
    state = replay.state_dict()
    storage = state["_storage"]
    filled, capacity = int(storage.get("_len", 0)), getattr(replay._storage, "max_size", None)
    if storage.get("initialized") and capacity and filled < capacity and hasattr(storage["_storage"], "_metadata"):
        storage["_storage"] = _with_rows(storage["_storage"], filled, lambda x: x[:filled].clone())
        storage["capacity"] = capacity
    return state


def load_replay_state(replay: TensorDictReplayBuffer, state: dict[str, Any]) -> None:
    """Load a :func:`replay_state` (or a full ``state_dict``) into a buffer of the same capacity."""
    storage = dict(state["_storage"])
    capacity = storage.pop("capacity", None)
    if capacity is not None:
        if capacity != replay._storage.max_size:
            raise ValueError(f"the saved replay buffer had capacity {capacity}, this one {replay._storage.max_size}")

        def grow(x: torch.Tensor) -> torch.Tensor:
            full = torch.zeros((capacity, *x.shape[1:]), dtype=x.dtype)
            full[: x.shape[0]] = x
            return full

        storage["_storage"] = _with_rows(storage["_storage"], capacity, grow)
    replay.load_state_dict({**state, "_storage": storage})


def sample_minibatches(replay: Any, n: int, batch_size: int, *, first_update: int, frame: int,
                       checkpoint: str | Path, keys: Sequence[Any] | None = None) -> list[TensorDictBase]:
    """``n`` minibatches from one ``sample()``, cut to ``keys`` (the entries the update reads; None: all);
    NaN/inf anywhere in them raises :class:`NonFiniteError` naming the update it would have fed
    (``first_update`` + its index), the frame, the keys and the last checkpoint."""
    big = replay.sample(batch_size=n * batch_size)
    if keys is not None:  # splitting costs per entry; a buffer may hold entries the update never reads
        big = big.select(*keys, strict=False)
    floats = [v for v in big.values(True, True) if torch.is_tensor(v) and v.is_floating_point()]
    if floats and not bool(torch.stack([torch.isfinite(v).all() for v in floats]).all()):
        keys = find_nonfinite(big)
        rows = torch.zeros(n * batch_size, dtype=torch.bool)
        for k in keys:
            rows |= ~torch.isfinite(big.get(k)).reshape(n * batch_size, -1).all(-1)
        first = int(rows.nonzero()[0, 0]) // batch_size
        raise NonFiniteError(f"non-finite values in sampled batch at update {first_update + first} "
                             f"(frame {frame}): keys {keys}; last good checkpoint: {checkpoint}")
    return list(big.reshape(n, batch_size).unbind(0))
