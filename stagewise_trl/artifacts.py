"""Atomic, self-describing, checksummed artifacts and checkpoints.

Every file the library writes goes through :func:`save_artifact`: the payload is written to a
temporary file in the same folder, flushed to disk and renamed over the target, so a crash never
leaves a half-written file. Each artifact carries its ``kind`` (e.g. ``"autoencoder"``,
``"checkpoint"``) and the config that produced it; :func:`load_artifact` checks both and raises
:class:`ArtifactError` naming the file when it is missing, corrupt, of another kind or from
another configuration.

On-disk format 2: a 52-byte header, then the ``torch.save`` bytes of
``{"kind", "config", "payload"}``. The header is ``MAGIC`` (8 bytes), the format version
(uint32 LE), the payload's length (uint64 LE) and the SHA-256 of the payload (32 bytes). The
checksum covers every byte ``torch.load`` reads, so a flipped bit anywhere in the weights is
caught (torch's own zip reader checks no CRC and would load wrong numbers); the length catches
truncation. It guards against damage, not against a forged file: only load files you trust.
Format 1 (a bare ``torch.save`` file, no checksum) is refused with a clear message;
:func:`upgrade_artifact` rewrites a trusted one.
"""

from __future__ import annotations

import hashlib
import io
import os
import struct
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterable

import torch

from stagewise_trl.config import config_diff

FORMAT_VERSION = 2
MAGIC = b"\x89STWTRL\n"  # a non-ASCII first byte, as PNG does: no text file starts like this
_HEADER = struct.Struct("<8sIQ32s")  # magic, format version, payload length, sha256 of the payload
_ZIP_MAGIC = b"PK\x03\x04"  # what torch.save (so a format-1 artifact) starts with


class ArtifactError(RuntimeError):
    """An artifact is missing, corrupt, of the wrong kind or from another configuration."""


class ConfigMismatchError(ArtifactError):
    """An artifact was made with another configuration; ``differences`` names each key that differs."""

    def __init__(self, message: str, differences: list[str]) -> None:
        super().__init__(message)
        self.differences = differences

    def __reduce__(self):  # pickles whole (a stage in a second process raises it to the first)
        return type(self), (str(self), self.differences)


def _file_mode() -> int:
    mask = os.umask(0)  # read the umask (set back at once): mkstemp's 0600 would hide results from other users
    os.umask(mask)
    return 0o666 & ~mask


def _atomic_write(path: str | os.PathLike, chunks: Iterable[bytes | memoryview]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            for chunk in chunks:
                fh.write(chunk)
            fh.flush()
            os.fchmod(fh.fileno(), _file_mode())
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    return _atomic_write(path, (data,))


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def save_artifact(path: str | os.PathLike, payload: dict[str, Any], *, kind: str,
                  config: dict[str, Any] | None = None) -> Path:
    """Write ``payload`` (tensors, state dicts, plain data) atomically with its kind, config and checksum."""
    buffer = io.BytesIO()
    torch.save({"kind": kind, "config": config or {}, "payload": payload}, buffer)
    data = buffer.getbuffer()  # a view: a checkpoint with its replay buffer is not copied again
    header = _HEADER.pack(MAGIC, FORMAT_VERSION, len(data), hashlib.sha256(data).digest())
    return _atomic_write(path, (header, data))


def _read_verified(path: Path, kind: str) -> bytes:
    """The payload bytes of artifact ``path`` after checking its header, length and checksum."""
    with open(path, "rb") as fh:
        head = fh.read(_HEADER.size)
        if not head.startswith(MAGIC):
            if head.startswith(_ZIP_MAGIC):
                raise ArtifactError(
                    f"{kind} artifact {path} is a bare torch.save file: an artifact of format 1 (before "
                    f"checksums) or not a stagewise_trl artifact; this version reads format {FORMAT_VERSION}. "
                    f"Re-create it, or convert a format-1 file you trust with "
                    f"stagewise_trl.artifacts.upgrade_artifact({str(path)!r})")
            raise ArtifactError(f"{kind} artifact {path} is corrupt or not a stagewise_trl artifact "
                                f"(it does not start with the artifact header)")
        if len(head) < _HEADER.size:
            raise ArtifactError(f"{kind} artifact {path} is corrupt: truncated inside its header "
                                f"({len(head)} of {_HEADER.size} bytes)")
        _, version, size, digest = _HEADER.unpack(head)
        if version != FORMAT_VERSION:
            raise ArtifactError(f"{kind} artifact {path} has format version {version}; this version of "
                                f"stagewise_trl reads {FORMAT_VERSION} (or the header is corrupt)")
        actual = os.fstat(fh.fileno()).st_size - _HEADER.size
        if actual != size:
            how = "truncated" if actual < size else "longer than written"
            raise ArtifactError(f"{kind} artifact {path} is corrupt: {how} (payload of {actual} bytes, "
                                f"its header says {size})")
        data = fh.read(size)
    computed = hashlib.sha256(data).digest()
    if computed != digest:
        raise ArtifactError(f"{kind} artifact {path} is corrupt: its SHA-256 checksum does not match its "
                            f"contents (stored {digest.hex()[:16]}..., computed {computed.hex()[:16]}...); "
                            f"re-create it or restore a good copy")
    return data


def load_artifact(path: str | os.PathLike, *, kind: str, expected_config: dict[str, Any] | None = None,
                  ignore_config_keys: tuple[str, ...] = (), required: tuple[str, ...] = (),
                  saved_key: Callable[[dict[str, Any]], dict[str, Any]] | None = None) -> dict[str, Any]:
    """Read an artifact written by :func:`save_artifact`, checking kind, config and required keys.

    ``saved_key`` turns the saved config into what ``expected_config`` is compared with (e.g. a stage's
    key, where a field added since the artifact was made reads as its legacy value).
    Returns ``{"config": ..., "payload": ...}``.
    """
    path = Path(path)
    if not path.is_file():
        raise ArtifactError(f"{kind} artifact not found: {path}")
    data = _read_verified(path, kind)
    try:
        # BytesIO over a bytes object shares its buffer: no second copy of a large checkpoint
        blob = torch.load(io.BytesIO(data), map_location="cpu", weights_only=False)
    except Exception as err:  # the checksum matched, so this file was written unreadable
        raise ArtifactError(f"{kind} artifact {path} is corrupt or unreadable ({type(err).__name__}: {err})") from err
    if not isinstance(blob, dict) or "kind" not in blob or "payload" not in blob:
        raise ArtifactError(f"{path} is not a stagewise_trl artifact (expected a {kind!r} artifact)")
    if blob["kind"] != kind:
        raise ArtifactError(f"{path} holds a {blob['kind']!r} artifact, expected {kind!r}")
    if required and not isinstance(blob["payload"], dict):  # `k in payload` would be a bare TypeError
        raise ArtifactError(f"{kind} artifact {path} holds a {type(blob['payload']).__name__}, not a dict "
                            f"with {list(required)}")
    missing = [k for k in required if k not in blob["payload"]]
    if missing:
        raise ArtifactError(f"{kind} artifact {path} lacks {missing}")
    if expected_config is not None:
        saved = saved_key(blob["config"]) if saved_key is not None else blob["config"]
        diff = config_diff(saved, expected_config, ignore=ignore_config_keys)
        if diff:
            raise ConfigMismatchError(f"{kind} artifact {path} was made with another configuration: "
                                      + "; ".join(diff), diff)
    return {"config": blob["config"], "payload": blob["payload"]}


def upgrade_artifact(path: str | os.PathLike) -> Path:
    """Rewrite a format-1 artifact (no checksum) in place in the current format; a current one is left as is.

    Format 1 carries no checksum, so damage it already has cannot be detected: convert only files
    you trust (e.g. ``artifacts/autoencoder_64.pt`` from an earlier run, to avoid retraining).
    """
    path = Path(path)
    if not path.is_file():
        raise ArtifactError(f"artifact not found: {path}")
    with open(path, "rb") as fh:
        if fh.read(len(MAGIC)) == MAGIC:
            return path
    try:
        blob = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:
        raise ArtifactError(f"{path} is not a readable format-1 artifact ({type(err).__name__}: {err})") from err
    if not (isinstance(blob, dict) and blob.get("format_version") == 1 and {"kind", "payload"} <= blob.keys()):
        raise ArtifactError(f"{path} is not a format-1 stagewise_trl artifact (a dict with format_version 1, "
                            f"kind and payload)")
    return save_artifact(path, blob["payload"], kind=blob["kind"], config=blob.get("config"))
