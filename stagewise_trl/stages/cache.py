"""Stage artifacts keyed by their configuration: reuse a matching one, rebuild anything else.

A stage writes one artifact (atomically, through :func:`~stagewise_trl.artifacts.save_artifact`)
holding its outputs and the configuration that made them. :func:`cached_stage` returns that
artifact when it exists with the same configuration; otherwise (missing, corrupt, another config)
it runs the stage, which resumes from its own checkpoint where it has one.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from stagewise_trl.artifacts import ArtifactError, load_artifact, save_artifact

__all__ = ["cached_stage", "StageArtifactError", "load_stage_artifact"]

log = logging.getLogger("stagewise_trl.stages")


class StageArtifactError(ArtifactError):
    """A stage's artifact is missing or does not fit the stage that needs it (names the file and the fix)."""


def cached_stage(path: str | Path, *, kind: str, config: Mapping[str, Any],
                 build: Callable[[], dict[str, Any]], overwrite: bool = False) -> dict[str, Any]:
    """The payload of ``path`` if it holds a ``kind`` artifact of ``config``; else ``build()``, saved there."""
    path = Path(path)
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
