"""Typed config dataclasses: one field per hyperparameter, with its help and its start-up check.

Each hyperparameter is a dataclass field whose ``metadata["help"]`` says what it is and where
its value comes from ("paper" or "our choice"); ``__post_init__`` of each config validates values so
a bad setting fails at start-up, not an hour into training.

The recipes read these dataclasses as Hydra structured configs (``key=value`` overrides, ``-m``
grids: :mod:`stagewise_trl.hydra_config`). ``parse_config(Cls, argv)`` reads one dataclass from plain
``--name value`` / ``--name=value`` flags (a nested config as ``--node.field``), for a script that is
not a Hydra app (the test helpers' subprocess scripts use it).

What a result depends on is marked where each field is defined, and every key that decides whether
an artifact or a checkpoint may be reused is derived from those marks (:func:`result_key`):

* ``affects_result=False``: how fast, where or how visibly a run goes (threads, folders, loggers,
  progress bars, a compiled update that computes the same numbers); left out of every key.
* ``legacy=<value>``: a field added after artifacts existed, with the value that reproduces the
  behaviour from before it; at that value it is left out of a stage's key, so the older artifact
  still matches, and any other value makes a new one.
* ``resume_may_change=True``: it changes the result, yet a resumed run may change it (a run's
  length: train a finished run further).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import typing
from collections.abc import Callable, Mapping
from typing import Any, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value is invalid; the message names the field and what is valid."""


_NO_LEGACY = object()  # the field existed from the start


def param(default: Any, help: str, *, affects_result: bool = True, legacy: Any = _NO_LEGACY,
          resume_may_change: bool = False, **kwargs: Any) -> Any:
    """A dataclass field with its one-line documentation and its part in result keys (module docstring)."""
    if isinstance(default, (list, dict, set)):
        raise TypeError("use a tuple for sequence defaults")
    return dataclasses.field(default=default, metadata=_marks(help, affects_result, legacy, resume_may_change),
                             **kwargs)


def node(factory: Callable[[], Any], help: str) -> Any:
    """A nested config field (e.g. ``ddpg: DDPGConfig``), built by ``factory`` (a class or a lambda)."""
    return dataclasses.field(default_factory=factory, metadata=_marks(help, True, _NO_LEGACY, False))


def _marks(help: str, affects_result: bool, legacy: Any, resume_may_change: bool) -> dict[str, Any]:
    marks: dict[str, Any] = {"help": help, "affects_result": bool(affects_result),
                             "resume_may_change": bool(resume_may_change)}
    if legacy is not _NO_LEGACY:
        marks["legacy"] = list(legacy) if isinstance(legacy, tuple) else legacy
    return marks


def affects_result(f: dataclasses.Field) -> bool:
    """Whether field ``f`` enters result keys (fields made without :func:`param` do)."""
    return f.metadata.get("affects_result", True)


def non_result_fields(cls: type) -> tuple[str, ...]:
    """The fields of config class ``cls`` marked ``affects_result=False``."""
    return tuple(f.name for f in dataclasses.fields(cls) if not affects_result(f))


def result_key(config: Any, *, leave_out_legacy: bool = True, resumable: bool = False) -> dict[str, Any]:
    """The values of ``config``'s fields that its result depends on, as a flat dict by field name.

    A nested config (a :func:`node`) enters by its own fields' names, which must not repeat a parent's:
    the DDPG settings of a stage read ``gamma``, ``tau``, ... in its key, whether they are declared in
    the stage or in its ``ddpg`` node. ``leave_out_legacy``: a field at its ``legacy`` value is left
    out. ``resumable``: also leave out the fields a resumed run may change (``resume_may_change``).
    """
    items: list[tuple[str, Any]] = []
    for f in dataclasses.fields(config):
        if not affects_result(f) or (resumable and f.metadata.get("resume_may_change", False)):
            continue
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            items += result_key(value, leave_out_legacy=leave_out_legacy, resumable=resumable).items()
            continue
        value = list(value) if isinstance(value, tuple) else value
        if not (leave_out_legacy and "legacy" in f.metadata and value == f.metadata["legacy"]):
            items.append((f.name, value))
    out = dict(items)
    if len(out) < len(items):
        names = [name for name, _ in items]
        raise TypeError(f"{type(config).__name__}: a nested config repeats the fields "
                        f"{sorted({n for n in names if names.count(n) > 1})}")
    return out


def usable_cores() -> int:
    """The CPU cores this process may run on (its affinity where the OS tells it): what ``threads=0`` means."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def require(condition: bool, message: str) -> None:
    if not condition:
        raise ConfigError(message)


def choice(name: str, value: str, valid: typing.Iterable[str]) -> None:
    valid = tuple(valid)
    if value not in valid:
        raise ConfigError(f"unknown {name} {value!r}; valid: {', '.join(map(repr, valid))}")


def _parse_bool(text: str) -> bool:
    low = text.lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected a boolean (true/false), got {text!r}")


def _converter(tp: Any):
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is bool:
        return _parse_bool, None
    if tp in (int, float, str):
        return tp, None
    if origin is tuple:
        item = args[0] if args else float
        return item, "+"
    if origin is typing.Union or str(origin) == "types.UnionType":  # Optional[X]
        inner = [a for a in args if a is not type(None)][0]
        conv, nargs = _converter(inner)

        def optional(text: str):
            return None if text.lower() == "none" else conv(text)

        return optional, nargs
    raise TypeError(f"unsupported config field type {tp!r}")


def build_parser(cls: type, description: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=description or cls.__doc__,
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    _add_fields(parser, cls, "", None)
    return parser


def _add_fields(parser: argparse.ArgumentParser, cls: type, prefix: str, defaults: Any) -> None:
    """One flag per field; a nested config's fields as ``--node.field``, defaulting to the node's values."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if defaults is not None:
            default = getattr(defaults, f.name)
        else:
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if dataclasses.is_dataclass(hints[f.name]):
            _add_fields(parser, hints[f.name], f"{prefix}{f.name}.", default)
            continue
        conv, nargs = _converter(hints[f.name])
        # argparse %-formats help strings (for "%(default)s"): a literal "%" must reach it as "%%"
        text = f.metadata.get("help", "").replace("%", "%%")
        name = prefix + f.name
        flags = dict.fromkeys([f"--{name}", f"--{name.replace('_', '-')}"])  # one flag when no "_"
        parser.add_argument(*flags, dest=name, type=conv, nargs=nargs, default=default, help=text)


def _build(cls: type[T], values: dict[str, Any]) -> T:
    """``cls`` from flat ``{"field": v, "node.field": v}`` values, nested configs built first."""
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            inner = {k[len(f.name) + 1:]: v for k, v in values.items() if k.startswith(f.name + ".")}
            kwargs[f.name] = _build(hints[f.name], inner)
        else:
            kwargs[f.name] = values[f.name]
    return cls(**kwargs)


def parse_config(cls: type[T], argv: list[str] | None = None, description: str | None = None) -> T:
    """Build ``cls`` from command-line arguments; invalid values raise ``SystemExit`` with the reason."""
    parser = build_parser(cls, description)
    ns = parser.parse_args(argv)
    values = {k: (tuple(v) if isinstance(v, list) else v) for k, v in vars(ns).items()}
    try:
        return _build(cls, values)
    except ValueError as err:  # ConfigError, and the library checks a __post_init__ runs (e.g. make_env's)
        parser.error(str(err))


def to_dict(config: Any) -> dict[str, Any]:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(config).items()}


def from_dict(cls: type[T], saved: Mapping[str, Any]) -> T:
    """``cls`` rebuilt from a saved ``to_dict`` (a run's record): keys it no longer has are dropped, a field
    the record lacks takes its ``legacy`` value (what older runs ran with) or else its default."""
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            kwargs[f.name] = from_dict(hints[f.name], saved.get(f.name) or {})
        elif f.name in saved:
            value = saved[f.name]
            kwargs[f.name] = tuple(value) if isinstance(value, list) else value
        elif "legacy" in f.metadata:
            legacy = f.metadata["legacy"]
            kwargs[f.name] = tuple(legacy) if isinstance(legacy, list) else legacy
    return cls(**kwargs)


def flat_dict(d: Mapping[str, Any], prefix: str = "", keep_lists: bool = False) -> dict:
    """A nested config dict as dotted keys ("trainer.batch_size"); values that are not plain become strings."""
    out = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flat_dict(v, name + ".", keep_lists))
        elif isinstance(v, (int, float, str, bool)) or v is None or (keep_lists and isinstance(v, (list, tuple))):
            out[name] = list(v) if isinstance(v, tuple) else v
        else:
            out[name] = str(v)
    return out


def config_diff(saved: dict[str, Any], current: dict[str, Any], ignore: typing.Iterable[str] = ()) -> list[str]:
    """Human-readable differences between two config dicts (for mismatched checkpoints)."""
    ignore = set(ignore)
    out = []
    for key in sorted(set(saved) | set(current)):
        if key in ignore:
            continue
        a, b = saved.get(key, "<missing>"), current.get(key, "<missing>")
        if isinstance(a, tuple):
            a = list(a)
        if isinstance(b, tuple):
            b = list(b)
        if a != b:
            out.append(f"{key}: saved={a!r} current={b!r}")
    return out
