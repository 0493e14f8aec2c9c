"""Typed config dataclasses: one field per hyperparameter, with its help and its start-up check.

Each hyperparameter is a dataclass field whose ``metadata["help"]`` says what it is and where
its value comes from ("paper" or "our choice"); ``__post_init__`` of each config validates values so
a bad setting fails at start-up, not an hour into training.

The recipes read these dataclasses as Hydra structured configs (``key=value`` overrides, ``-m``
grids: :mod:`stagewise_trl.hydra_config`). ``parse_config(Cls, argv)`` is the plain ``--name value`` /
``--name=value`` reader of one dataclass, kept for the benchmarks and for tests.
"""

from __future__ import annotations

import argparse
import dataclasses
import typing
from typing import Any, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value is invalid; the message names the field and what is valid."""


def param(default: Any, help: str, **kwargs: Any) -> Any:
    """A dataclass field with its one-line documentation."""
    if isinstance(default, (list, dict, set)):
        raise TypeError("use a tuple for sequence defaults")
    return dataclasses.field(default=default, metadata={"help": help}, **kwargs)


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
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        conv, nargs = _converter(hints[f.name])
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        # argparse %-formats help strings (for "%(default)s"): a literal "%" must reach it as "%%"
        text = f.metadata.get("help", "").replace("%", "%%")
        flags = dict.fromkeys([f"--{f.name}", f"--{f.name.replace('_', '-')}"])  # one flag when no "_"
        parser.add_argument(*flags, dest=f.name, type=conv, nargs=nargs, default=default, help=text)
    return parser


def parse_config(cls: type[T], argv: list[str] | None = None, description: str | None = None) -> T:
    """Build ``cls`` from command-line arguments; invalid values raise ``SystemExit`` with the reason."""
    parser = build_parser(cls, description)
    ns = parser.parse_args(argv)
    values = {k: (tuple(v) if isinstance(v, list) else v) for k, v in vars(ns).items()}
    try:
        return cls(**values)
    except ValueError as err:  # ConfigError, and the library checks a __post_init__ runs (e.g. make_env's)
        parser.error(str(err))


def to_dict(config: Any) -> dict[str, Any]:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(config).items()}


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
