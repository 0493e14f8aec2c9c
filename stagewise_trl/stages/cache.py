"""Stage artifacts keyed by their configuration: reuse a matching one, rebuild anything else.

A stage writes one artifact (atomically, through :func:`~stagewise_trl.artifacts.save_artifact`)
holding its outputs and the configuration that made them. :func:`cached_stage` returns that
artifact when it exists with the same configuration; otherwise (missing, corrupt, another config)
it runs the stage, which resumes from its own checkpoint where it has one.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

from stagewise_trl.artifacts import ArtifactError, load_artifact, save_artifact

__all__ = ["cached_stage", "stage_lock", "StageArtifactError", "load_stage_artifact"]

log = logging.getLogger("stagewise_trl.stages")


class StageArtifactError(ArtifactError):
    """A stage's artifact is missing or does not fit the stage that needs it (names the file and the fix)."""


@contextlib.contextmanager
def stage_lock(path: str | Path) -> Iterator[None]:
    """Hold an exclusive lock on ``<path>.lock`` while a stage decides whether to build ``path`` and builds it.

    Two runs asking for the same stage artifact at once (a grid of runs sharing one cache) take turns:
    the second waits until the first has written the artifact, then finds it and reuses it, instead
    of training the stage twice or reading a half-built state. ``flock`` locks are released by the
    kernel when a process dies, so a killed run never leaves the cache locked.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path.with_name(path.name + ".lock"), os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log.info("waiting for another run building %s", path)
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def cached_stage(path: str | Path, *, kind: str, config: Mapping[str, Any],
                 build: Callable[[], dict[str, Any]], overwrite: bool = False) -> dict[str, Any]:
    """The payload of ``path`` if it holds a ``kind`` artifact of ``config``; else ``build()``, saved there.

    Runs under :func:`stage_lock`, so concurrent runs build a stage once.
    """
    with stage_lock(path):
        return _cached_stage(Path(path), kind, config, build, overwrite)


def _cached_stage(path: Path, kind: str, config: Mapping[str, Any], build: Callable[[], dict[str, Any]],
                  overwrite: bool) -> dict[str, Any]:
    if path.exists() and not overwrite:
        try:
            payload = load_artifact(path, kind=kind, expected_config=dict(config))["payload"]
        except ArtifactError as err:
            log.warning("rebuilding %s: %s", kind, err)
        else:
            log.info("%s: reusing %s (same configuration)", kind, path)
            return {**payload, "reused": True}
    payload = build()
    save_artifact(path, payload, kind=kind, config=dict(config))
    return {**payload, "reused": False}


def load_stage_artifact(path: str | Path, *, kind: str, stage: str, command: str,
                        required: tuple[str, ...] = ()) -> dict[str, Any]:
    """Load the artifact a later stage needs; a missing or broken one names the stage, file and command."""
    try:
        return load_artifact(path, kind=kind, required=required)
    except ArtifactError as err:
        raise StageArtifactError(f"{stage} artifact unusable: {err}. Make it with: {command}") from err
