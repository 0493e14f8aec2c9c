"""Hydra configs for the recipes: the library's config dataclasses as structured configs.

Every recipe is a Hydra app (TorchRL's convention for its sota scripts): its schema is a dataclass
registered in Hydra's ``ConfigStore`` — the library's own ``PretrainAutoencoderConfig``,
``ObjectFixationConfig``, ``HandFixationConfig``, ``TouchConfig``, or a recipe dataclass nesting them —
so a command line is a list of ``key=value`` overrides checked against the field types, and ``-m``
sweeps them through a Hydra launcher::

    python recipes/touch.py reward=r_cart protocol=P2 seed=1 touch.batch_size=64
    python recipes/touch.py -m reward=r_cam,r_cart protocol=P1,P2 seed=0,1,2

:func:`recipe` turns a ``main(cfg)`` into such an app. The composed ``DictConfig`` becomes the schema's
dataclass through ``OmegaConf.to_object``, which runs every ``__post_init__`` (nested ones first), so a bad
value fails before any stage starts, naming the field and what is valid. Each field's one-line help
(``param(default, help)``, "paper" / "our choice") is printed by ``--help``; ``--cfg job`` prints the
composed config. Hydra does not change the working directory (``hydra.job.chdir=false``) and writes its
own files (``.hydra/``, ``<recipe>.log``) into the run's folder.

Multiruns use the ``local`` launcher by default: joblib processes, one per ``threads`` torch threads of
this machine's cores (``hydra/launcher=submitit_slurm`` sends the jobs to Slurm instead).
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import hashlib
import json
import logging
import os
import sys
import typing
from collections.abc import Callable, Mapping, Sequence
from typing import Any, TypeVar

from omegaconf import DictConfig, ListConfig, OmegaConf

from stagewise_trl.artifacts import ConfigMismatchError
from stagewise_trl.config import ConfigError, affects_result, usable_cores

__all__ = ["recipe", "register", "compose", "to_config", "field_help", "check_overrides", "cpu_jobs", "DEFAULT_LAUNCHER"]

log = logging.getLogger("stagewise_trl.hydra_config")

T = TypeVar("T")

DEFAULT_LAUNCHER = "local"  # joblib, sized to this machine (registered below)


# -- resolvers (usable in any config value: ${every:...}) --------------------------------------------------
def cpu_jobs(threads: int = 1) -> int:
    """Parallel jobs this machine runs at ``threads`` torch threads each: usable cores // threads (≥ 1)."""
    return max(1, usable_cores() // max(1, int(threads)))


def _alone_or_shared(alone: Any, shared: Any) -> Any:
    """``shared`` in a job of a Hydra multirun whose launcher runs several jobs at once on this machine (joblib's
    ``n_jobs`` other than 1), else ``alone``: a chain's use of every core (stage0.threads, stage2_beside) follows it."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    if not HydraConfig.initialized() or HydraConfig.get().mode != RunMode.MULTIRUN:
        return alone
    n_jobs = OmegaConf.select(HydraConfig.get(), "launcher.n_jobs", default=None)  # none: one job per node
    return alone if n_jobs is None or int(n_jobs) == 1 else shared


def _every(total: int, batch: int, parts: int) -> int:
    """1/parts of ``total``, rounded down to a multiple of ``batch`` (at least one batch): a schedule."""
    total, batch, parts = int(total), int(batch), int(parts)
    return max(batch, total // parts // batch * batch)


def _relpath(path: str, start: str) -> str:
    return os.path.relpath(path, start)


# presets (e.g. touch.py's budget=laptop|paper|tiny): recipe -> preset field -> option -> {dotted key: value}
_PRESETS: dict[str, dict[str, dict[str, dict[str, Any]]]] = {}
_PRESET_DEFAULTS: dict[str, dict[str, Any]] = {}  # recipe -> {dotted key: the schema's default}


def _by(root: Any, key: str) -> Any:
    """The config value a preset's ``{"by": key, ...}`` picks on: a top-level key, or a dotted one."""
    return OmegaConf.select(root, key, throw_on_missing=True) if "." in key else root[key]


def _preset(recipe: str, name: str, key: str, *, _root_: Any) -> Any:
    """The value of ``key`` under the option the config's field ``name`` holds (the schema default if unset).

    A value ``{"by": "protocol", "P1": a, "P2": b}`` depends on another key, top-level or dotted (and ``a``
    may itself depend on a third).
    """
    option = _root_[name]
    options = _PRESETS[recipe][name]
    if option not in options:
        raise ConfigError(f"unknown {name} {option!r}; valid: {', '.join(map(repr, options))}")
    value = options[option].get(key, _PRESET_DEFAULTS[recipe].get(key))
    while isinstance(value, Mapping) and "by" in value:
        by = _by(_root_, value["by"])
        if by not in value:  # a value the preset does not know is one the field itself refuses: say so as it would
            valid = ", ".join(repr(k) for k in value if k != "by")
            raise ConfigError(f"unknown {value['by']} {by!r}; valid: {valid} ({name}={option} sets {key} by it)")
        value = value[by]
    return value


def _plain(value: Any) -> Any:
    """A config value as plain JSON data (tuples and OmegaConf containers as lists and dicts)."""
    if isinstance(value, (DictConfig, ListConfig)):
        value = OmegaConf.to_container(value, resolve=True)
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    return value


def _result_leaves(schema: type, prefix: str = "") -> list[str]:
    """The dotted keys of every scalar field of ``schema`` a result depends on (``param``'s mark)."""
    hints = typing.get_type_hints(schema)
    out: list[str] = []
    for f in dataclasses.fields(schema):
        if affects_result(f):
            nested = dataclasses.is_dataclass(hints[f.name])
            out += _result_leaves(hints[f.name], f"{prefix}{f.name}.") if nested else [prefix + f.name]
    return out


# result tags: recipe -> {dotted key: schema default} of the result-affecting fields that no wiring sets
# (a wired field follows a top-level key, which is tagged in its place), and the presets' default options
_TAG_LEAVES: dict[str, dict[str, Any]] = {}
_PRESET_DEFAULT_OPTIONS: dict[str, dict[str, str]] = {}


def _option_value(recipe: str, field: str, option: str, key: str, root: Any, default: Any = None) -> Any:
    """What preset ``field``'s ``option`` sets ``key`` to (``default`` if it sets nothing there)."""
    value = _PRESETS[recipe][field].get(option, {}).get(key, default)
    while isinstance(value, Mapping) and "by" in value:
        value = value.get(_by(root, value["by"]), default)
    return _plain(value)


def _result_tag(recipe: str, *paths: str, _root_: Any) -> str:
    """A folder-name suffix that tells apart every setting under ``paths`` that changes a result.

    Empty for the defaults; ``_<option>`` for a preset at another option than its default that sets
    a key under ``paths`` (``budget=tiny``: ``_tiny``); then ``-<8 hex>``, a hash of the keys under
    ``paths`` whose values differ from their defaults under the chosen presets (``touch.batch_size=64``).
    So a sweep over any result-changing field never shares a folder, and runs at the defaults keep
    their plain names.
    """
    covered = [k for k in _TAG_LEAVES[recipe] if any(k == p or k.startswith(p + ".") for p in paths)]
    presets = _PRESETS.get(recipe, {})
    tag, differ = "", {}
    for field in presets:
        option, default_option = _root_[field], _PRESET_DEFAULT_OPTIONS[recipe][field]
        if option != default_option and any(_option_value(recipe, field, option, k, _root_)
                                            != _option_value(recipe, field, default_option, k, _root_)
                                            for k in covered):
            tag += f"_{option}"
    for key in covered:
        default = _TAG_LEAVES[recipe][key]
        for field in presets:
            default = _option_value(recipe, field, _root_[field], key, _root_, default)
        value = _plain(OmegaConf.select(_root_, key))
        if value != default:
            differ[key] = value
    if differ:
        tag += "-" + hashlib.sha1(json.dumps(differ, sort_keys=True).encode()).hexdigest()[:8]
    return tag


_RESOLVERS = {"cpu_jobs": cpu_jobs, "alone_or_shared": _alone_or_shared, "every": _every, "relpath": _relpath, "preset": _preset,
              "result_tag": _result_tag}
for _name, _fn in _RESOLVERS.items():
    if not OmegaConf.has_resolver(_name):
        OmegaConf.register_new_resolver(_name, _fn)


# -- field help ----------------------------------------------------------------------------------------------
def _type_name(tp: Any) -> str:
    if isinstance(tp, type):
        return tp.__name__
    return str(tp).replace("typing.", "")


def field_help(cls: type, prefix: str = "") -> list[tuple[str, str, Any, str]]:
    """(dotted name, type, default, help) of every field of dataclass ``cls``, nested dataclasses walked."""
    out = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(tp):
            out += field_help(tp, name + ".")
            continue
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else "???")
        out.append((name, _type_name(tp), default, f.metadata.get("help", "")))
    return out


def _escape(text: str) -> str:
    """Text shown verbatim in Hydra's help: '$' is read by string.Template ('$$' escapes it), '${' by OmegaConf."""
    return text.replace("${", "{").replace("$", "$$")


def _help_template(name: str, schema: type, usage: str, description: str) -> str:
    rows = field_help(schema)
    width = min(38, max(len(n) for n, *_ in rows))
    lines = [f"  {n:<{width}} {t}: {_escape(h)}" for n, t, _, h in rows]
    text = "\n".join([
        f"usage: python recipes/{name}.py [KEY=VALUE ...]   (-m KEY=A,B ... runs a grid: one job per combination)",
        "", _escape(description.strip()), "",
        "== Fields (KEY: type: help; 'paper' = the paper's value, 'our choice' = ours) ==", *lines, "",
        "== Current config (python recipes/" + name + ".py --cfg job prints it alone) ==", "$CONFIG",
        "Multirun launchers: hydra/launcher=local (default: joblib, one job per core per torch thread) | "
        "joblib | submitit_local | submitit_slurm (+ hydra.launcher.partition=... etc.).",
        "Hydra's own flags: --cfg job|hydra|all, --info, --hydra-help, --multirun/-m.",
    ])
    return text


# -- registration --------------------------------------------------------------------------------------------
_REGISTERED: dict[str, type] = {}


def _register_launchers() -> None:
    from hydra.core.config_store import ConfigStore

    try:
        from hydra_plugins.hydra_joblib_launcher.config import JobLibLauncherConf
    except ImportError:  # without the joblib launcher, -m falls back to Hydra's sequential launcher
        return
    ConfigStore.instance().store(
        group="hydra/launcher", name=DEFAULT_LAUNCHER, provider="stagewise_trl",
        node=JobLibLauncherConf(n_jobs="${cpu_jobs:${oc.select:threads,1}}"))  # type: ignore[arg-type]


def _flatten(node: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in node.items():
        if isinstance(v, Mapping) and "by" not in v:
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _nest(flat: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, v in flat.items():
        *parents, leaf = key.split(".")
        node = out
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = v
    return out


def _merge(a: Mapping[str, Any], b: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(a)
    for k, v in b.items():
        if k in out and isinstance(out[k], Mapping) and isinstance(v, Mapping):
            out[k] = _merge(out[k], v)
        elif k in out:
            raise ValueError(f"{k!r} is set twice (wiring and a preset)")
        else:
            out[k] = v
    return out


def register(name: str, schema: type, *, run_dir: str, sweep_dir: str | None = None, sweep_subdir: str | None = None,
             values: Mapping[str, Any] | None = None,
             presets: Mapping[str, Mapping[str, Mapping[str, Any]]] | None = None,
             usage: str = "", description: str = "") -> None:
    """Store recipe ``name`` in Hydra's ConfigStore: its schema and a primary config wiring it.

    ``values`` are the primary config's own values over the schema's defaults (interpolations that tie
    nested stages to the top-level keys). ``presets`` maps a top-level ``str`` field of the schema (e.g.
    ``budget``) to its options, each a partial config (``{"stage0": {"epochs": 1}}``): every key an option
    sets follows the field (``budget=tiny``) through a ``${preset:...}`` interpolation, and a command-line
    override of the key still wins. (Presets are fields, not Hydra config groups: groups live in one
    process-wide ConfigStore, where one recipe's group would shadow another recipe's field of that name.)
    ``run_dir`` is where a single run writes (Hydra's ``.hydra/`` and log included); a multirun's job
    writes to ``sweep_dir/sweep_subdir``.
    """
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    _register_launchers()
    values = dict(values or {})
    wired = set(_flatten(values))
    defaults = OmegaConf.structured(schema)  # a nested node's defaults are its factory's, not its class's
    _TAG_LEAVES[name] = {k: _plain(OmegaConf.select(defaults, k)) for k in _result_leaves(schema) if k not in wired}
    _PRESET_DEFAULT_OPTIONS[name] = {field: getattr(schema, field, None) for field in presets or {}}
    if presets:
        fields = typing.get_type_hints(schema)
        _PRESETS[name], _PRESET_DEFAULTS[name] = {}, {}
        for field, options in presets.items():
            if fields.get(field) is not str:
                raise TypeError(f"preset {field!r} must be a str field of {schema.__name__}")
            flat = {option: _flatten(node) for option, node in options.items()}
            _PRESETS[name][field] = flat
            keys = sorted({k for node in flat.values() for k in node})
            for key in keys:
                if OmegaConf.select(defaults, key, default="<none>") == "<none>":
                    raise KeyError(f"preset {field}: {key!r} is not a field of {schema.__name__}")
                _PRESET_DEFAULTS[name][key] = OmegaConf.select(defaults, key)
            values = _merge(values, _nest({k: f"${{preset:{name},{field},{k}}}" for k in keys}))
    cs.store(name=f"{name}_schema", node=schema, provider="stagewise_trl")
    defaults: list[Any] = [f"{name}_schema", "_self_", {"override hydra/launcher": DEFAULT_LAUNCHER}]
    hydra_node = {
        "job": {"chdir": False, "name": name},
        "run": {"dir": run_dir},
        "sweep": {"dir": sweep_dir or run_dir, "subdir": sweep_subdir or "${hydra.job.num}"},
        "help": {"app_name": name, "template": _help_template(name, schema, usage, description or schema.__doc__ or "")},
    }
    cs.store(name=name, node={"defaults": defaults, **values, "hydra": hydra_node}, provider="stagewise_trl")
    _REGISTERED[name] = schema


# -- overrides that name no field -------------------------------------------------------------------------------
def check_overrides(name: str, overrides: Sequence[str]) -> None:
    """Reject an override whose key names no field of recipe ``name``'s schema, naming the valid ones.

    Hydra's own error for it ("Key 'batchsize' not in 'TouchConfig'") names only the bad key; this one
    lists the fields that exist there and the closest match.
    """
    from hydra.core.override_parser.overrides_parser import OverridesParser

    schema = _REGISTERED[name]
    for ov in OverridesParser.create().parse_overrides(list(overrides)):
        key = ov.key_or_group
        if ov.is_hydra_override() or key.startswith("hydra/") or ov.is_delete():
            continue
        cls, path = schema, []
        for part in key.split("."):
            if not dataclasses.is_dataclass(cls):
                break  # inside a dict / list / Any field: free-form
            fields = typing.get_type_hints(cls)
            if part not in fields:
                where = ".".join(path) or "the top level"
                valid = sorted(fields)
                near = difflib.get_close_matches(part, valid, n=1)
                hint = f" Did you mean {'.'.join([*path, near[0]])!r}?" if near else ""
                raise ConfigError(f"Could not override {key!r}: {part!r} is not a field of {cls.__name__} "
                                  f"({where}).{hint}\nValid keys there: {', '.join(valid)}")
            cls, path = fields[part], [*path, part]


# -- from DictConfig to the dataclass --------------------------------------------------------------------------
def to_config(cfg: DictConfig) -> Any:
    """The schema's dataclass of ``cfg``: every ``__post_init__`` runs (a bad value raises ``ConfigError``)."""
    from omegaconf.errors import InterpolationResolutionError

    try:
        return OmegaConf.to_object(cfg)
    except InterpolationResolutionError as err:  # a resolver's own ConfigError (an unknown preset option)
        text = str(err)
        marker = "ConfigError raised while resolving interpolation: "
        if marker in text:
            raise ConfigError(text.split(marker, 1)[1].split("\n", 1)[0]) from None
        raise


def compose(name: str, overrides: Sequence[str] = (), *, validate: bool = True) -> Any:
    """Recipe ``name``'s config from ``overrides``, as the command line would build it (for tests, drivers).

    Returns the validated dataclass (``validate=False``: the composed ``DictConfig``). Works inside a
    running Hydra app too.
    """
    from hydra import compose as hydra_compose
    from hydra import initialize
    from hydra.core.global_hydra import GlobalHydra

    check_overrides(name, overrides)
    if GlobalHydra.instance().is_initialized():
        cfg = hydra_compose(config_name=name, overrides=list(overrides))
    else:
        with initialize(version_base=None):
            cfg = hydra_compose(config_name=name, overrides=list(overrides))
    return to_config(cfg) if validate else cfg


def _sweep_jobs(overrides: Sequence[str]) -> list[list[str]]:
    """The single-run overrides each job of a ``-m`` sweep gets (Hydra's basic sweeper's expansion)."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parsed = OverridesParser.create().parse_overrides(list(overrides))
    return BasicSweeper.split_arguments(parsed, None)[0]


def _check_launcher(overrides: Sequence[str]) -> None:
    """``hydra/launcher=submitit_*`` without its plugin: say which extra brings it (Hydra's own error does not)."""
    import importlib.util

    for override in overrides:
        key, _, value = override.lstrip("+~").partition("=")
        if key == "hydra/launcher" and value.startswith("submitit_"):
            try:
                found = importlib.util.find_spec("hydra_plugins.hydra_submitit_launcher") is not None
            except ModuleNotFoundError:
                found = False
            if not found:
                raise SystemExit(f"hydra/launcher={value} needs Hydra's submitit launcher, which is not installed: "
                                 "pip install -e .[sweep]")


class _RecipeTables:
    """A registered recipe's preset and tag tables, installed wherever they are unpickled.

    A multirun's job resolves its folder (``${result_tag:...}``) before the task runs; in a worker
    process the registration never ran, so unpickling the task's copy of the tables installs them.
    """

    _TABLES = ("_PRESETS", "_PRESET_DEFAULTS", "_TAG_LEAVES", "_PRESET_DEFAULT_OPTIONS")

    def __init__(self, name: str) -> None:
        self.name = name
        self.tables = {t: globals()[t].get(name) for t in self._TABLES}

    def install(self) -> None:
        for table, value in self.tables.items():  # a class pickled by reference: its module's own globals
            if value is not None:
                globals()[table].setdefault(self.name, value)

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.install()


def recipe(name: str, schema: type[T], **register_kwargs: Any) -> Callable[[Callable[[T], Any]], Callable[[], Any]]:
    """Register recipe ``name`` (see :func:`register`) and make ``main(cfg: schema)`` its Hydra entry point.

    The returned function takes the command line (``sys.argv``); call the undecorated ``main`` with a
    config object (from :func:`compose`) to run a recipe from Python.
    """
    register(name, schema, **register_kwargs)

    # the recipe's tables travel with the task: a launcher's worker process (joblib, submitit) unpickles
    # the task without running the recipe's registration, and resolves the config (its folder first) there
    tables = _RecipeTables(name)

    def wrap(main: Callable[[T], Any]) -> Callable[[], Any]:
        import hydra

        def task(cfg: DictConfig) -> Any:
            from hydra.core.hydra_config import HydraConfig
            from hydra.types import RunMode

            tables.install()  # done already where the task was unpickled; here for a task run in place
            try:
                obj = to_config(cfg)
            except ValueError as err:  # ConfigError, or a library check (make_env's) run by __post_init__
                if HydraConfig.get().mode == RunMode.RUN:
                    raise SystemExit(f"{name}: invalid configuration: {err}") from None
                raise
            try:
                return main(obj)
            except ConfigMismatchError as err:  # another configuration's run in this folder: one line, no traceback
                if HydraConfig.get().mode != RunMode.RUN:
                    raise
                where = register_kwargs["run_dir"]  # "${run_dir}": the field that names the folder
                field = where[2:-1] if where.startswith("${") and where.count("$") == 1 else "hydra.run.dir"
                raise SystemExit(f"{name}: {err}. Give this run its own folder ({field}=...), "
                                 "or remove that one to start over") from None

        hydra_main = hydra.main(version_base=None, config_path=None, config_name=name)(task)

        @functools.wraps(main)
        def entry() -> Any:
            from hydra._internal.utils import get_args_parser

            args, _ = get_args_parser().parse_known_args(sys.argv[1:])
            try:
                check_overrides(name, args.overrides)
            except ConfigError as err:
                raise SystemExit(f"{name}: {err}") from None
            except Exception:  # a syntax error: Hydra's own parser reports it below
                pass
            _check_launcher(args.overrides)
            if not (args.help or args.hydra_help or args.cfg or args.info or args.shell_completion):
                # validate every run (each job of a sweep) before Hydra makes a folder or launches a job,
                # so a rejected value leaves nothing and a sweep with one bad value launches none
                app = [o for o in args.overrides if not o.lstrip("+~").startswith(("hydra.", "hydra/"))]
                for job in _sweep_jobs(app) if args.multirun else [app]:
                    try:
                        compose(name, job)
                    except ValueError as err:  # ConfigError, a library check run by __post_init__
                        which = f" (sweep job {' '.join(job)}; no job was launched)" if args.multirun else ""
                        raise SystemExit(f"{name}: invalid configuration{which}: {err}") from None
                    except Exception:  # noqa: BLE001 (a type or syntax error: Hydra reports it, creating nothing)
                        break
            return hydra_main()

        return entry

    return wrap
