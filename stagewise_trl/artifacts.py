"""Atomic, self-describing artifacts and checkpoints.

Every file the library writes goes through :func:`save_artifact`: the payload is written to a
temporary file in the same folder, flushed to disk and renamed over the target, so a crash never
leaves a half-written file. Each artifact carries its ``kind`` (e.g. ``"autoencoder"``,
``"checkpoint"``) and the config that produced it; :func:`load_artifact` checks both and raises
:class:`ArtifactError` naming the file when it is missing, corrupt, of another kind or from
another configuration.
"""

from __future__ import annotations

import io
import os
import tempfile
from pathlib import Path
from typing import Any

import torch

from stagewise_trl.config import config_diff

FORMAT_VERSION = 1


class ArtifactError(RuntimeError):
    """An artifact is missing, corrupt, of the wrong kind or from another configuration."""


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def save_artifact(path: str | os.PathLike, payload: dict[str, Any], *, kind: str,
                  config: dict[str, Any] | None = None) -> Path:
    """Write ``payload`` (tensors, state dicts, plain data) atomically with its kind and config."""
    buffer = io.BytesIO()
    torch.save({"format_version": FORMAT_VERSION, "kind": kind, "config": config or {}, "payload": payload},
               buffer)
    return atomic_write_bytes(path, buffer.getvalue())


def load_artifact(path: str | os.PathLike, *, kind: str, expected_config: dict[str, Any] | None = None,
                  ignore_config_keys: tuple[str, ...] = (), required: tuple[str, ...] = ()) -> dict[str, Any]:
    """Read an artifact written by :func:`save_artifact`, checking kind, config and required keys.

    Returns ``{"config": ..., "payload": ...}``.
    """
    path = Path(path)
    if not path.is_file():
        raise ArtifactError(f"{kind} artifact not found: {path}")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # torch raises many types for truncated/garbled files
        raise ArtifactError(f"{kind} artifact {path} is corrupt or unreadable ({type(err).__name__}: {err})") from err
    if not isinstance(blob, dict) or "kind" not in blob or "payload" not in blob:
        raise ArtifactError(f"{path} is not a stagewise_trl artifact (expected a {kind!r} artifact)")
    if blob["kind"] != kind:
        raise ArtifactError(f"{path} holds a {blob['kind']!r} artifact, expected {kind!r}")
    if blob.get("format_version") != FORMAT_VERSION:
        raise ArtifactError(f"{path} has format version {blob.get('format_version')}, expected {FORMAT_VERSION}")
    missing = [k for k in required if k not in blob["payload"]]
    if missing:
        raise ArtifactError(f"{kind} artifact {path} lacks {missing}")
    if expected_config is not None:
        diff = config_diff(blob["config"], expected_config, ignore=ignore_config_keys)
        if diff:
            raise ArtifactError(f"{kind} artifact {path} was made with another configuration: " + "; ".join(diff))
    return {"config": blob["config"], "payload": blob["payload"]}
