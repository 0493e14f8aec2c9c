"""Property-based tests: generated bad values at every public entry point fail by name, leaving nothing behind.

Entry points: ``make_env`` (task names, options, ``num_envs``/``seed``/``device``), ``env.step`` actions,
the transforms' constructors and inputs, every recipe's command line (its Hydra overrides through
``hydra_config.compose`` and its config dataclass through ``parse_config``), and ``load_artifact`` /
``load_autoencoder`` on random, truncated and flipped bytes of a real small artifact.

The property everywhere: the call either succeeds or raises a *named* error — ``ValueError`` (``ConfigError``,
OmegaConf's ``ValidationError``), ``KeyError``, ``ArtifactError``, Hydra's errors, a ``TypeError`` raised on
purpose, or argparse's ``SystemExit`` with a message — whose message names the argument, option, key or
file at fault; a NaN never passes as a number; and the working directory (an empty temporary one) stays
empty. A bare ``TypeError``/``AttributeError``/``IndexError``/``RuntimeError`` from deep inside fails the
property. Defects found this way and not fixed yet are ``xfail(strict=True)`` cases naming them
(``DEFECTS``), so a fix turns them into an XPASS that asks for the mark to go.

Reproducible (``derandomize=True``, no example database), no shrinking (a failure reports its first
example; the xfail cases stay cheap), sized to run in well under a minute on 2 CPU cores.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import importlib.util
import io
import logging
import math
import os
import re
import shutil
import sys
import tempfile
import traceback
import typing
from pathlib import Path
from typing import Any, Callable

# Hypothesis keeps a cache (.hypothesis/) in the working directory: not in the checkout.
os.environ.setdefault("HYPOTHESIS_STORAGE_DIRECTORY", os.path.join(tempfile.gettempdir(), "stagewise_trl_hypothesis"))

# isort: split
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, Phase, example, given, settings
from hypothesis import strategies as st
from recipe_loader import load_recipe
from tensordict import TensorDict

from stagewise_trl.artifacts import ArtifactError, load_artifact, save_artifact
from stagewise_trl.config import build_parser, parse_config
from stagewise_trl.models import ConvAutoencoder, HandEyeMLP, load_autoencoder, save_autoencoder
from stagewise_trl.tasks import TASK_OPTIONS, TASKS, make_env
from stagewise_trl.transforms import (
    AnomalyDetector,
    CameraSpaceShaping,
    CartesianShaping,
    ContactBacktrack,
    DifferenceDetector,
    FixationReward,
    HandEyeLookup,
    SparsePenalty,
)
from stagewise_trl.transforms.images import DownsampleImages

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"


# FUZZ_SHRINK=1 shrinks a failure to a minimal example (slower; how the examples in DEFECTS were found);
PHASES = (Phase.explicit, Phase.generate) + ((Phase.shrink,) if os.environ.get("FUZZ_SHRINK") else ())


# FUZZ_SCALE=10 runs ten times the examples (a deeper search than CI's, e.g. before a release).
SCALE = float(os.environ.get("FUZZ_SCALE", "1"))


def fuzz(max_examples: int):
    return settings(max_examples=max(1, round(max_examples * SCALE)), deadline=None, derandomize=True, database=None, phases=PHASES,
                    suppress_health_check=list(HealthCheck), print_blob=False)


# -- the property --------------------------------------------------------------------------------------------
NAMED = (ValueError, KeyError, ArtifactError, SystemExit)  # ConfigError and OmegaConf's ValidationError are ValueErrors


def _hydra_errors() -> tuple[type, ...]:
    out: list[type] = []
    with contextlib.suppress(ImportError):
        from hydra.errors import HydraException
        out.append(HydraException)
    with contextlib.suppress(ImportError):
        from omegaconf.errors import OmegaConfBaseException
        out.append(OmegaConfBaseException)
    return tuple(out)


def _messages(err: BaseException) -> str:
    """The error's text with its causes' (Hydra wraps the OmegaConf error that names the key)."""
    parts, seen = [], set()
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        parts.append(f"{type(err).__name__}: {err}")
        err = err.__cause__ or err.__context__
    return "\n".join(parts)


def _where(err: BaseException) -> str:
    frame = traceback.extract_tb(err.__traceback__)[-1]
    path = frame.filename.split("site-packages/")[-1].replace(str(ROOT) + "/", "")
    return f"{path}:{frame.lineno} in {frame.name}"


def _deliberate(err: BaseException) -> bool:
    """Raised on purpose by this project (a ``raise`` statement in stagewise_trl or a recipe), whose message
    says what is wrong even where it does not repeat the argument's name (e.g. '0 cameras, 2 position keys')."""
    frames = traceback.extract_tb(err.__traceback__)
    if not frames:
        return False
    top = frames[-1]
    ours = top.filename.startswith((str(ROOT / "stagewise_trl"), str(ROOT / "recipes")))
    return ours and (top.line or "").lstrip().startswith("raise ")


class Defect(AssertionError):
    """The call broke the property (its message says how and where)."""


def named(call: Callable[[], Any], names: tuple[str, ...], what: str, *, allowed: tuple[type, ...] = NAMED,
          type_error_ok: bool = True) -> tuple[bool, Any]:
    """Run ``call``: (True, result), or (False, error) for an allowed error naming one of ``names``.

    The error must name one of ``names`` or be raised on purpose by this project (see :func:`_deliberate`);
    a ``TypeError`` counts only then. Anything else raises :class:`Defect` with the error, where it came
    from and what was called.
    """
    try:
        return True, call()
    except Defect:
        raise
    except BaseException as err:  # noqa: B036 (SystemExit from argparse is one of the outcomes)
        text = _messages(err)
        if isinstance(err, (KeyboardInterrupt, MemoryError)):
            raise
        kinds = allowed + ((TypeError,) if type_error_ok else ())
        if isinstance(err, kinds) and (not names or any(n in text for n in names) or _deliberate(err)):
            return False, err
        why = ("is not raised on purpose and does not name " + " / ".join(map(repr, names))
               if isinstance(err, kinds) else "is not a named error")
        raise Defect(f"{what} raised {type(err).__name__} ({why}) at {_where(err)}: {str(err)[:300]}") from err


@contextlib.contextmanager
def empty_workdir():
    """An empty current directory for the call; afterwards it must still be empty (no partial output)."""
    old = os.getcwd()
    path = Path(tempfile.mkdtemp(prefix="fuzz_"))
    os.chdir(path)
    try:
        yield path
        left = sorted(str(p.relative_to(path)) for p in path.rglob("*"))
        if left:
            raise Defect(f"left files behind: {left[:10]}")
    finally:
        os.chdir(old)
        shutil.rmtree(path, ignore_errors=True)


def is_nan(value: Any) -> bool:
    """Whether ``value`` is a number (or numbers) holding a NaN; None, text and objects are not."""
    if value is None or isinstance(value, (str, bytes, bool)):
        return False
    try:
        array = np.asarray(value)
    except Exception:
        return False
    return array.dtype.kind in "fc" and bool(np.isnan(array).any())


# -- generated values -----------------------------------------------------------------------------------------
SPECIAL = [float("nan"), float("inf"), -float("inf"), np.float32("nan"), np.float64("inf"), np.int64(-1),
           torch.tensor(float("nan")), torch.tensor(2.0), torch.tensor([1.0, 2.0]), np.array([0.5, np.nan]),
           0, -1, 1, 2**63, -(2**63), 1e308, -1e-308, 1j]
numbers = st.one_of(st.sampled_from(SPECIAL), st.floats(allow_nan=True, allow_infinity=True),
                    st.integers(-(2**70), 2**70))
small_ints = st.integers(-3, 3)
junk = st.one_of(st.none(), st.booleans(), st.text(max_size=4), st.binary(max_size=3),
                 st.lists(st.one_of(st.integers(-2, 70), st.text(max_size=2), st.none()), max_size=4).map(tuple),
                 st.lists(st.floats(allow_nan=True), max_size=4),
                 st.dictionaries(st.text(max_size=2), st.integers(), max_size=2),
                 st.just(object()), st.just(np.zeros((2, 2))))
bad_values = st.one_of(numbers, junk)
bad_keys = st.one_of(st.none(), st.integers(-2, 3), st.floats(allow_nan=True), st.just(()), st.just([]),
                     st.lists(st.one_of(st.integers(), st.none(), st.floats()), min_size=1, max_size=3),
                     st.tuples(st.text(max_size=2), st.integers()), st.just(object()))
bad_key_lists = st.one_of(bad_keys, st.lists(bad_keys, min_size=1, max_size=3), st.just([]),
                          st.lists(st.text(min_size=1, max_size=3), min_size=1, max_size=4))

# ==============================================================================================================
# make_env and env.step
# ==============================================================================================================
OPTION_VALUES = {
    "num_envs": st.one_of(junk, st.floats(allow_nan=True), st.integers(-(2**70), 2), st.sampled_from(SPECIAL[:10])),
}


def _make_kwargs(task: str, option: str, value: Any) -> dict:
    kwargs: dict[str, Any] = {"image_size": 16} if option != "image_size" else {}
    kwargs[option] = value
    return kwargs


def _check_make_env(task: str, option: str, value: Any) -> None:
    with empty_workdir():
        ok, env = named(lambda: make_env(task, **_make_kwargs(task, option, value)), (option,),
                        f"make_env({task!r}, {option}={value!r})")
        if ok:
            try:
                if is_nan(value):
                    raise Defect(f"make_env({task!r}, {option}={value!r}) accepted a NaN")
            finally:
                env.close()


@fuzz(60)
@given(data=st.data())
def test_make_env_option_values(data):
    task = data.draw(st.sampled_from(TASKS), "task")
    option = data.draw(st.sampled_from(sorted(TASK_OPTIONS[task]) + ["num_envs", "seed"]), "option")
    value = data.draw(OPTION_VALUES.get(option, bad_values), "value")
    _check_make_env(task, option, value)


@fuzz(25)
@given(name=st.one_of(st.text(max_size=12), junk))
def test_make_env_task_names(name):
    with empty_workdir():
        ok, env = named(lambda: make_env(name, image_size=16), ("task",), f"make_env({name!r})")
        if ok:
            assert name in TASKS
            env.close()


identifiers = st.from_regex(r"[a-z_][a-z0-9_]{0,12}", fullmatch=True)


@fuzz(25)
@given(task=st.sampled_from(TASKS), option=identifiers, value=st.integers(0, 3))
def test_make_env_unknown_options(task, option, value):
    known = set(TASK_OPTIONS[task]) | {"num_envs", "seed", "device", "vectorized", "name"}
    if option in known:
        return
    with empty_workdir():
        ok, env = named(lambda: make_env(task, **{option: value}), (option,), f"make_env({task!r}, {option}=...)")
        assert not ok, f"make_env({task!r}) accepted the unknown option {option!r}"


@fuzz(10)
@given(device=st.sampled_from(["x", 1.5, -1, "cuda:7", object(), "cpu:x", True, "cpu"]))
@example(device="x")
def test_make_env_device(device):
    """make_env checks ``device`` before building (checks.check_device): a ValueError naming it and what is valid."""
    with empty_workdir():
        ok, env = named(lambda: make_env("touch", device=device), ("device",), f"make_env('touch', device={device!r})")
        if ok:
            assert device == "cpu" or torch.cuda.is_available(), f"make_env accepted device={device!r} without CUDA"
            env.close()


@fuzz(6)
@given(case=st.sampled_from([("object_fixation", "action_bound"), ("hand_fixation", "action_bound"),
                             ("touch", "action_bound_deg")]),
       value=st.floats(min_value=3.5e38, allow_infinity=False))
@example(case=("object_fixation", "action_bound"), value=1e39)
def test_make_env_action_bounds_fit_the_action_spec(case, value):
    """A bound whose float32 cast (touch: of its radians) is infinite is refused (checks.check_float32)."""
    task, option = case
    with empty_workdir():
        ok, env = named(lambda: make_env(task, **_make_kwargs(task, option, value)), (option,),
                        f"make_env({task!r}, {option}={value!r})")
        if ok:
            space = env.action_spec.space
            env.close()
            assert torch.isfinite(space.low).all() and torch.isfinite(space.high).all(), \
                f"make_env({task!r}, {option}={value!r}): infinite action bounds {space.high.tolist()}"


@pytest.fixture(scope="module")
def stepped_envs():
    envs = {"object_fixation": make_env("object_fixation", image_size=16, seed=0),
            "touch": make_env("touch", num_envs=2, seed=0)}
    yield envs
    for env in envs.values():
        env.close()


DTYPES = [torch.float32, torch.float64, torch.float16, torch.int64, torch.int32, torch.uint8, torch.bool]


@fuzz(40)
@given(data=st.data())
def test_env_step_actions(stepped_envs, data):
    task = data.draw(st.sampled_from(sorted(stepped_envs)), "task")
    env = stepped_envs[task]
    batch, expected = tuple(env.batch_size), tuple(env.action_spec.shape)
    trailing = st.lists(st.integers(0, 4), max_size=2).map(tuple)
    shape = data.draw(st.one_of(st.just(expected), trailing.map(lambda t: batch + t)), "shape")
    dtype = data.draw(st.sampled_from(DTYPES), "dtype")
    values = data.draw(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=1, max_size=4),
                       "values")
    n = int(np.prod(shape))
    flat = torch.tensor((values * (n // len(values) + 1))[:n], dtype=torch.float64)
    if dtype.is_floating_point:
        action = flat.to(dtype).reshape(shape)
    else:
        action = torch.nan_to_num(flat, nan=0.0, posinf=1.0, neginf=-1.0).clamp(-1, 1).to(dtype).reshape(shape)
    td = env.reset()
    td.set("action", action)
    with empty_workdir():
        ok, _ = named(lambda: env.step(td), ("action",), f"{task} env.step(action {tuple(shape)} {dtype})")
    if ok and bool(torch.isnan(action.double()).any()):
        raise Defect(f"{task} env.step accepted a NaN action")


# ==============================================================================================================
# transforms: constructors
# ==============================================================================================================
def _ae16() -> ConvAutoencoder:
    return ConvAutoencoder(image_size=16, channels=(8, 16), latent_dim=8)


_AE = _ae16()
_KEYS = st.one_of(bad_keys, st.text(max_size=3))
# (class, how to call it with one argument changed, {argument: (strategy, numeric?)})
CONSTRUCTORS: dict[str, tuple[Callable[..., Any], dict[str, tuple[st.SearchStrategy, bool]]]] = {
    "FixationReward": (lambda **k: FixationReward(k.pop("image_size", 16), **k), {
        "image_size": (st.one_of(bad_values, st.tuples(small_ints, small_ints)), True),
        "position_keys": (bad_key_lists, False), "confidence_keys": (bad_key_lists, False),
        "target": (st.one_of(st.text(max_size=6), junk), False), "out_key": (_KEYS, False),
        "min_confidence": (numbers, True), "fallback": (numbers, True)}),
    "AnomalyDetector": (lambda **k: AnomalyDetector(k.pop("autoencoder", _AE), **k), {
        "autoencoder": (st.one_of(junk, numbers), False),
        "in_keys": (bad_key_lists, False), "position_keys": (bad_key_lists, False),
        "confidence_keys": (bad_key_lists, False),
        "bandwidth": (bad_values, True), "iterations": (bad_values, True), "reference_mass": (bad_values, True),
        "opening_radius": (bad_values, True), "channels_last": (junk, False)}),
    "DifferenceDetector": (DifferenceDetector, {
        "before_keys": (bad_key_lists, False), "after_keys": (bad_key_lists, False),
        "position_keys": (bad_key_lists, False), "confidence_keys": (bad_key_lists, False),
        "bandwidth": (bad_values, True), "iterations": (bad_values, True), "reference_mass": (bad_values, True),
        "opening_radius": (bad_values, True)}),
    "CameraSpaceShaping": (lambda **k: CameraSpaceShaping(**({} if {"q_fix", "q_fix_key"} & set(k)
                                                                else {"q_fix": (0.6, -0.2, -0.2)}), **k), {
        "q_fix": (st.one_of(bad_values, st.lists(numbers, max_size=4)), True), "q_fix_key": (_KEYS, False),
        "c_cam": (bad_values, True), "q_virt_key": (_KEYS, False), "touch_key": (_KEYS, False),
        "out_key": (_KEYS, False)}),
    "CartesianShaping": (CartesianShaping, {
        "palm_key": (_KEYS, False), "target_key": (_KEYS, False), "c_cart": (bad_values, True),
        "touch_key": (_KEYS, False), "out_key": (_KEYS, False)}),
    "SparsePenalty": (SparsePenalty, {
        "touch_key": (_KEYS, False), "penalty": (bad_values, True), "out_key": (_KEYS, False)}),
    "HandEyeLookup": (lambda **k: HandEyeLookup(k.pop("hand_eye", HandEyeMLP()), **k), {
        "hand_eye": (st.one_of(junk, numbers), False), "in_key": (_KEYS, False), "out_key": (_KEYS, False)}),
    "ContactBacktrack": (ContactBacktrack, {
        "buffer_size": (bad_values, True), "enabled": (junk, False), "q_key": (_KEYS, False),
        "blocked_key": (_KEYS, False), "action_key": (_KEYS, False), "flag_key": (_KEYS, False)}),
    "DownsampleImages": (DownsampleImages, {"in_keys": (bad_key_lists, False), "factor": (bad_values, True)}),
}

# (class, argument) -> a defect the generated values found and not fixed yet (an xfail strict case until
# fixed), with the minimal examples FUZZ_SHRINK=1 gave and the line that raised. None open now.
DEFECTS: dict[tuple[str, str], str] = {}

# Found by these tests and fixed since (kept as regressions), each case's minimal failing value, run first
# (Phase.explicit) whatever the number of generated examples: a None, 0 or [] key or key list raised
# tensordict's 'key should be a Sequence<NestedKey>' or "'int' object is not iterable" (now
# transforms/_checks.py check_key / check_keys); a NaN bandwidth or reference_mass was accepted (NaN
# positions) and a NaN iterations or opening_radius raised 'cannot convert float NaN to integer' (check_real /
# check_int); an array as channels_last / enabled / target 'The truth value of an array ... is ambiguous'
# (check_bool); object() as q_fix torch's 'must be real number'; 1j as min_confidence / fallback a '<='
# TypeError; None as image_size "'NoneType' object is not iterable", as autoencoder an AttributeError.
_ARRAY = np.zeros((2, 2))
DEFECT_EXAMPLES: dict[tuple[str, str], Any] = {
    **{(cls, arg): None for cls, (_, args) in CONSTRUCTORS.items() for arg in args},
    ("FixationReward", "position_keys"): 0, ("FixationReward", "confidence_keys"): 0,
    ("CameraSpaceShaping", "q_fix_key"): [], ("CartesianShaping", "target_key"): [],
    **{(cls, arg): float("nan") for cls in ("AnomalyDetector", "DifferenceDetector")
       for arg in ("bandwidth", "iterations", "reference_mass", "opening_radius")},
    ("AnomalyDetector", "channels_last"): _ARRAY, ("ContactBacktrack", "enabled"): _ARRAY,
    ("CameraSpaceShaping", "q_fix"): object(),
    ("FixationReward", "min_confidence"): 1j, ("FixationReward", "fallback"): 1j, ("FixationReward", "target"): _ARRAY,
}


def _case_ids() -> list:
    out = []
    for cls, (_, args) in CONSTRUCTORS.items():
        for arg in args:
            marks = [pytest.mark.xfail(strict=True, reason=f"DEFECT {cls}({arg}=...): {DEFECTS[cls, arg]}")] \
                if (cls, arg) in DEFECTS else []
            out.append(pytest.param(cls, arg, marks=marks, id=f"{cls}-{arg}"))
    return out


@pytest.mark.parametrize("cls, arg", _case_ids())
def test_transform_constructor_arguments(cls, arg):
    build, args = CONSTRUCTORS[cls]
    strategy, numeric = args[arg]

    @fuzz(10)
    @given(value=strategy)
    def check(value):
        with empty_workdir():
            ok, _ = named(lambda: build(**{arg: value}), (arg,), f"{cls}({arg}={value!r})")
            if ok and numeric and is_nan(value):
                raise Defect(f"{cls}({arg}={value!r}) accepted a NaN")

    if (cls, arg) in DEFECT_EXAMPLES:
        check = example(value=DEFECT_EXAMPLES[cls, arg])(check)
    check()


# ==============================================================================================================
# transforms: inputs (a TensorDict with missing keys, wrong shapes or dtypes)
# ==============================================================================================================
@st.composite
def images(draw, batch=(2,)):
    ndim = draw(st.integers(1, 4))
    shape = tuple(draw(st.lists(st.integers(0, 9), min_size=ndim, max_size=ndim)))
    dtype = draw(st.sampled_from([torch.uint8, torch.float32, torch.int64, torch.bool, torch.float64]))
    return torch.zeros(*batch, *shape, dtype=dtype)


@st.composite
def tensors(draw, batch=(2,)):
    shape = tuple(draw(st.lists(st.integers(0, 4), max_size=3)))
    dtype = draw(st.sampled_from([torch.float32, torch.float64, torch.int64, torch.bool, torch.uint8]))
    fill = draw(st.floats(allow_nan=True, allow_infinity=True, width=32))
    t = torch.full((*batch, *shape), fill, dtype=torch.float64)
    return t.to(dtype) if dtype.is_floating_point else torch.nan_to_num(t).clamp(0, 1).to(dtype)


def _input_case(name: str, make: Callable[[], Any], keys: list, values: st.SearchStrategy):
    return pytest.param(name, make, keys, values, id=name)


INPUTS = [
    _input_case("DifferenceDetector", lambda: DifferenceDetector(bandwidth=2.0),
                ["pixels_left", "pixels_right", "pixels_left_after", "pixels_right_after"], images()),
    _input_case("AnomalyDetector", lambda: AnomalyDetector(_AE), ["pixels_left", "pixels_right"], images()),
    _input_case("FixationReward", lambda: FixationReward(16, out_key="fix"),
                ["object_px_left", "object_px_right", "object_conf_left", "object_conf_right"], tensors()),
    _input_case("DownsampleImages", lambda: DownsampleImages(factor=2), ["pixels_left", "pixels_right"], images()),
    _input_case("SparsePenalty", lambda: SparsePenalty(out_key="pen"), ["palm_touch"], tensors()),
    _input_case("CameraSpaceShaping", lambda: CameraSpaceShaping((0.6, -0.2, -0.2), out_key="cam"),
                ["q_virt", "palm_touch"], tensors()),
    _input_case("CartesianShaping", lambda: CartesianShaping(palm_key="palm_pos", target_key="object_pos",
                                                             out_key="cart"),
                ["palm_pos", "object_pos", "palm_touch"], tensors()),
    _input_case("HandEyeLookup", lambda: HandEyeLookup(HandEyeMLP()), ["q_robot"], tensors()),
]
# name -> a defect found in the transform's inputs and not fixed yet (xfail strict until fixed). None open now.
# Found and fixed since (kept as regressions, INPUT_EXAMPLES below, run first): a replay batch's wrong shapes
# failed deep inside without naming the key (images of shape (2, 0): IndexError in movedim; before/after or
# the two cameras of different sizes: a broadcast or torch.stack RuntimeError; positions, confidences,
# q_virt or palm_touch of the wrong size: 'The size of tensor a must match'; q_robot of shape (2,): 'mat1 and
# mat2 shapes cannot be multiplied'); each transform now checks them where it reads them
# (transforms/_offline.py require_shape), naming the key, its shape and the expected one.
INPUT_DEFECTS: dict[str, str] = {}


_U8, _F32 = torch.uint8, torch.float32
INPUT_EXAMPLES = {
    "DifferenceDetector": {k: ((0,), _U8) for k in ("pixels_left", "pixels_right", "pixels_left_after",
                                                    "pixels_right_after")},
    "AnomalyDetector": {k: ((0,), _U8) for k in ("pixels_left", "pixels_right")},
    "FixationReward": {"object_px_left": ((), _F32), "object_px_right": ((0,), _F32), "object_conf_left": ((), _F32),
                       "object_conf_right": ((), _F32)},
    "DownsampleImages": {"pixels_left": ((0,), _U8), "pixels_right": ((0,), _U8)},
    "CameraSpaceShaping": {"q_virt": ((), _F32), "palm_touch": ((), _F32)},
    "CartesianShaping": {"palm_pos": ((), _F32), "object_pos": ((0,), _F32), "palm_touch": ((), _F32)},
    "HandEyeLookup": {"q_robot": ((), _F32)},
}


@pytest.mark.parametrize("name, make, keys, values", [
    pytest.param(*p.values, marks=[pytest.mark.xfail(strict=True, reason=f"DEFECT {p.id} inputs: {INPUT_DEFECTS[p.id]}")]
                 if p.id in INPUT_DEFECTS else [], id=p.id) for p in INPUTS])
def test_transform_inputs(name, make, keys, values):
    transform = make()
    if name in INPUT_EXAMPLES:  # the fixed defect's minimal example first (see DEFECT_EXAMPLES)
        td = TensorDict({k: torch.zeros(2, *shape, dtype=dtype) for k, (shape, dtype) in INPUT_EXAMPLES[name].items()},
                        batch_size=[2])
        with empty_workdir():
            named(lambda: transform(td.clone()), tuple(keys) + ("image", "shape", "size", "dtype"),
                  f"{name}() on {INPUT_EXAMPLES[name]}")

    @fuzz(15)
    @given(data=st.data())
    def check(data):
        present = data.draw(st.lists(st.sampled_from(keys), unique=True, max_size=len(keys)), "present keys")
        td = TensorDict({k: data.draw(values, k) for k in present}, batch_size=[2])
        with empty_workdir():
            named(lambda: transform(td.clone()), tuple(keys) + ("image", "shape", "size", "dtype"),
                  f"{name}() on {{{', '.join(f'{k}: {tuple(td[k].shape)} {td[k].dtype}' for k in present)}}}")

    check()


# ==============================================================================================================
# recipes: the command line (Hydra overrides and the config dataclasses' parse_config)
# ==============================================================================================================
def _recipe_schemas() -> dict[str, dict]:
    """recipe file -> {"hydra": name or None, "schemas": [dataclass names given to parse_config / recipe]}."""
    out = {}
    for path in sorted(RECIPES.glob("*.py")):
        text = path.read_text()
        hydra = re.findall(r"\brecipe\(\s*\"(\w+)\"\s*,\s*(\w+)", text)
        parsed = re.findall(r"\bparse_config\(\s*(\w+)", text)
        out[path.stem] = {"hydra": hydra[0] if hydra else None, "schemas": sorted({*(s for _, s in hydra), *parsed})}
    return out


RECIPE_INFO = _recipe_schemas()


def _leaf_fields(cls: type, prefix: str = "") -> list[tuple[str, Any]]:
    """(dotted name, type) of every non-dataclass field, nested dataclasses walked."""
    out = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            out += _leaf_fields(tp, f"{prefix}{f.name}.")
        else:
            out.append((f"{prefix}{f.name}", tp))
    return out


CLI_TEXT = st.one_of(st.sampled_from(["nan", "inf", "-inf", "-1", "0", "-0", "1e400", "1.5", "abc", "None", "null",
                                      "true", "maybe", "2", "99999999999999999999", "[1,2,3]", "[nan,0.1]", "[]",
                                      "P3", "r_dense", "-1e-9"]),
                     st.text(alphabet="abc019.-_ ", max_size=6))


@pytest.fixture(scope="module")
def recipe_modules():
    return {name: load_recipe(name) for name in RECIPE_INFO}


def _float_field(tp: Any) -> bool:
    return tp is float or typing.get_origin(tp) is tuple and float in typing.get_args(tp)


HYDRA_RECIPES = [name for name, info in RECIPE_INFO.items() if info["hydra"]]


# Found by these tests and fixed since (kept as regressions): with recipes/touch.py registered in the same
# process, its top-level config group 'budget' shadowed ReproduceConfig's field 'budget' (compose('reproduce',
# ['budget=paper']) raised "Could not override 'budget'. No match in the defaults list").
@pytest.mark.parametrize("value", ["paper", "nan"])
def test_reproduce_budget_override_with_touch_registered(recipe_modules, value):
    from stagewise_trl.hydra_config import compose

    if ("reproduce", "budget") not in {(r, f) for r in HYDRA_RECIPES for f, _ in
                                       _leaf_fields(getattr(recipe_modules[r], RECIPE_INFO[r]["hydra"][1]))}:
        pytest.skip("no reproduce recipe with a budget field")
    with empty_workdir():
        ok, cfg = named(lambda: compose("reproduce", [f"budget={value}"]), ("budget",), f"reproduce: budget={value}",
                        allowed=NAMED + _hydra_errors(), type_error_ok=False)
    if value == "paper":
        assert ok and cfg.budget == "paper", "a valid budget was refused"


@pytest.mark.parametrize("recipe", HYDRA_RECIPES)
def test_recipe_command_line_overrides(recipe_modules, recipe):
    """``key=value`` overrides, as ``python recipes/<recipe>.py key=value`` gets them, composed in-process."""
    from stagewise_trl.hydra_config import compose

    name, schema_name = RECIPE_INFO[recipe]["hydra"]
    schema = getattr(recipe_modules[recipe], schema_name)
    fields = _leaf_fields(schema)
    allowed = NAMED + _hydra_errors()

    @fuzz(6)
    @given(field=st.sampled_from(fields), value=CLI_TEXT)
    def check(field, value):
        key, tp = field
        override = f"{key}={value}"
        with empty_workdir():
            ok, cfg = named(lambda: compose(name, [override]), (key.rsplit(".", 1)[-1], value), f"{recipe}: {override}",
                            allowed=allowed, type_error_ok=False)
            if ok and _float_field(tp) and "nan" in value.lower():
                got = cfg
                for part in key.split("."):
                    got = getattr(got, part)
                if is_nan(got):
                    raise Defect(f"{recipe}: {override} accepted a NaN")

    check()


# Found by this test and fixed since (kept as a regression): Hydra made the run folder (.hydra/, the log)
# before the recipe validated, so `recipes/fixate_object.py frames_per_batch=0` left runs/fixate_object/.
@fuzz(10)
@given(data=st.data())
def test_recipe_rejecting_a_value_leaves_nothing_behind(recipe_modules, data):
    """The real entry point (``cli()``, as ``python recipes/<recipe>.py key=value`` runs it), in-process."""
    from stagewise_trl.hydra_config import compose

    recipe = data.draw(st.sampled_from(HYDRA_RECIPES), "recipe")
    name, schema_name = RECIPE_INFO[recipe]["hydra"]
    key, _ = data.draw(st.sampled_from(_leaf_fields(getattr(recipe_modules[recipe], schema_name))), "field")
    override = f"{key}={data.draw(CLI_TEXT, 'value')}"
    try:
        compose(name, [override])
        return  # a valid config: running it would train
    except Exception:  # noqa: BLE001 (rejected: what the command line does with it is the question)
        pass
    argv, handlers, level = sys.argv, logging.root.handlers[:], logging.root.level
    sys.argv = [str(RECIPES / f"{recipe}.py"), override]
    try:
        with empty_workdir():
            with pytest.raises(SystemExit):
                recipe_modules[recipe].cli()
    finally:
        sys.argv = argv
        for handler in logging.root.handlers[:]:  # Hydra's job logging (a file in the run folder, stdout)
            if handler not in handlers:
                logging.root.removeHandler(handler)
                handler.close()
        logging.root.setLevel(level)


# The library's own config dataclasses (the recipes nest them), beside the recipes' schemas.
LIBRARY_SCHEMAS = {"stagewise_trl.stages.autoencoder": "PretrainAutoencoderConfig",
                   "stagewise_trl.stages.fixation": ("ObjectFixationConfig", "HandFixationConfig"),
                   "stagewise_trl.stages.touch": "TouchConfig", "stagewise_trl.trainer": "TrainerConfig",
                   "stagewise_trl.objectives.update": "DDPGConfig"}
PARSE_CONFIG_SCHEMAS = []
for _recipe, _info in RECIPE_INFO.items():
    for _schema in _info["schemas"]:
        PARSE_CONFIG_SCHEMAS.append(pytest.param(_recipe, _schema, id=f"{_recipe}-{_schema}"))
for _module, _names in LIBRARY_SCHEMAS.items():
    for _schema in (_names,) if isinstance(_names, str) else _names:
        PARSE_CONFIG_SCHEMAS.append(pytest.param(_module, _schema, id=f"{_module.rsplit('.', 1)[-1]}-{_schema}"))
# (schema, field) with a known defect, left out of the generated draws and tested on its own. None open now.
PARSE_CONFIG_DEFECTS: set[tuple[str, str]] = set()


def _schema(recipe_modules: dict, where: str, name: str) -> type:
    module = recipe_modules[where] if where in recipe_modules else importlib.import_module(where)
    return getattr(module, name)


# Found by these tests and fixed since (kept as a regression): parse_config(TouchConfig, ['--ball_xy', '5', '5'])
# let the ValueError of make_env's check_ball_xy (run by TouchConfig.__post_init__) through instead of the
# SystemExit with the reason: it turned only ConfigError into parser.error.
@pytest.mark.parametrize("argv", [["--ball_xy", "5", "5"], ["--ball_xy", "0.2", "0.0"]])
def test_parse_config_turns_library_checks_into_a_message(argv):
    from stagewise_trl.stages.touch import TouchConfig

    stderr = io.StringIO()
    with empty_workdir(), contextlib.redirect_stderr(stderr), pytest.raises(SystemExit):
        parse_config(TouchConfig, argv)
    assert "ball_xy" in stderr.getvalue()


@pytest.mark.parametrize("recipe, schema_name", PARSE_CONFIG_SCHEMAS)
def test_config_dataclass_command_line(recipe_modules, recipe, schema_name):
    """``parse_config(Cls, ["--field", value])``: a config or ``SystemExit`` with the reason on stderr."""
    schema = _schema(recipe_modules, recipe, schema_name)
    try:
        build_parser(schema)
    except TypeError:
        pytest.skip(f"{schema_name} nests dataclasses: parse_config cannot read it (its recipe uses Hydra)")
    fields = [(f.name, typing.get_type_hints(schema)[f.name]) for f in dataclasses.fields(schema)
              if (schema_name, f.name) not in PARSE_CONFIG_DEFECTS]

    @fuzz(12)
    @given(field=st.sampled_from(fields), values=st.lists(CLI_TEXT, min_size=1, max_size=3))
    def check(field, values):
        key, tp = field
        argv = [f"--{key}", *values] if typing.get_origin(tp) is tuple else [f"--{key}", values[0]]
        stderr = io.StringIO()
        with empty_workdir(), contextlib.redirect_stderr(stderr):
            ok, cfg = named(lambda: parse_config(schema, argv), (), f"parse_config({schema_name}, {argv})",
                            allowed=(SystemExit,), type_error_ok=False)
        if not ok and "error:" not in stderr.getvalue():
            raise Defect(f"parse_config({schema_name}, {argv}) exited without a message on stderr")
        if ok and _float_field(tp) and is_nan(getattr(cfg, key)):
            raise Defect(f"parse_config({schema_name}, {argv}) accepted a NaN")

    check()


# ==============================================================================================================
# artifacts
# ==============================================================================================================
@pytest.fixture(scope="module")
def small_artifact(tmp_path_factory):
    path = tmp_path_factory.mktemp("artifact") / "weights.pt"
    save_artifact(path, {"w": torch.arange(64, dtype=torch.float32), "step": 3}, kind="checkpoint",
                  config={"lr": 1e-3})
    return path.read_bytes()


def _load_bytes(data: bytes, **kwargs) -> None:
    with empty_workdir() as here:
        (here / "a.pt").write_bytes(data)
        try:
            ok, _ = named(lambda: load_artifact(here / "a.pt", **{"kind": "checkpoint", **kwargs}), ("a.pt",),
                          f"load_artifact({len(data)} bytes)", allowed=(ArtifactError,), type_error_ok=False)
        finally:
            (here / "a.pt").unlink()
    if ok:
        raise Defect(f"load_artifact accepted damaged bytes ({len(data)} bytes)")


@fuzz(25)
@given(data=st.binary(max_size=200))
def test_load_artifact_random_bytes(data):
    _load_bytes(data)


@fuzz(30)
@given(data=st.data())
def test_load_artifact_truncated_or_flipped(small_artifact, data):
    raw = bytearray(small_artifact)
    how = data.draw(st.sampled_from(["truncate", "flip", "append"]), "how")
    if how == "truncate":
        raw = raw[:data.draw(st.integers(0, len(raw) - 1), "keep")]
    elif how == "flip":
        for at in data.draw(st.lists(st.integers(0, len(raw) - 1), min_size=1, max_size=3, unique=True), "at"):
            raw[at] ^= data.draw(st.integers(1, 255), "mask")
    else:
        raw += data.draw(st.binary(min_size=1, max_size=8), "tail")
    _load_bytes(bytes(raw))


@fuzz(20)
@given(kind=st.text(max_size=8), required=st.lists(st.text(max_size=4), max_size=2),
       expected=st.dictionaries(st.text(max_size=3), st.integers(), max_size=2))
def test_load_artifact_wrong_kind_config_or_keys(small_artifact, kind, required, expected):
    with empty_workdir() as here:
        (here / "a.pt").write_bytes(small_artifact)
        ok, _ = named(lambda: load_artifact(here / "a.pt", kind=kind, required=tuple(required),
                                            expected_config=expected), ("a.pt",),
                      f"load_artifact(kind={kind!r}, required={required}, expected_config={expected})",
                      allowed=(ArtifactError,), type_error_ok=False)
        (here / "a.pt").unlink()
    if ok:
        assert kind == "checkpoint" and set(required) <= {"w", "step"} and expected == {"lr": 1e-3}


payload_junk = st.one_of(st.none(), st.integers(), st.text(max_size=3), st.lists(st.integers(), max_size=2),
                         st.dictionaries(st.sampled_from(["w", "state_dict", "image_size", "model_config"]),
                                         st.one_of(st.none(), st.integers(-2, 70), st.text(max_size=2),
                                                   st.dictionaries(st.text(max_size=3), st.integers(), max_size=2)),
                                         max_size=4))


# Found by this test and fixed since (kept as a regression): load_artifact(required=...) on an intact artifact
# whose payload is not a dict (None, an int, a list) raised a bare TypeError from 'k not in payload'.
@fuzz(25)
@given(payload=payload_junk)
@example(payload=None)
def test_load_artifact_payload_of_the_wrong_shape(payload):
    with empty_workdir() as here:
        save_artifact(here / "a.pt", payload, kind="checkpoint")
        ok, _ = named(lambda: load_artifact(here / "a.pt", kind="checkpoint", required=("w",)), ("a.pt",),
                      f"load_artifact(payload={payload!r}, required=('w',))", allowed=(ArtifactError,),
                      type_error_ok=False)
        (here / "a.pt").unlink()
    if ok:
        assert isinstance(payload, dict) and "w" in payload


# Found by this test and fixed since (kept as a regression): an image_size of None or '' in an intact
# 'autoencoder' artifact raised int()'s TypeError / ValueError, naming no file (int() ran outside the try).
@fuzz(25)
@given(payload=st.fixed_dictionaries({"state_dict": st.one_of(st.none(), st.integers(), st.just({})),
                                      "model_config": st.one_of(st.none(), st.integers(), st.text(max_size=2),
                                                                st.just({}), st.just({"image_size": 16,
                                                                                      "channels": (8, 16),
                                                                                      "latent_dim": 8})),
                                      "image_size": st.one_of(st.none(), st.text(max_size=2), st.integers(-2, 70),
                                                              st.floats(allow_nan=True))}),
       image_size=st.one_of(st.none(), st.sampled_from([16, 32])))
@example(payload={"state_dict": None, "model_config": None, "image_size": None}, image_size=None)
def test_load_autoencoder_bad_payloads(payload, image_size):
    """An intact artifact of the right kind and keys, holding values that make no autoencoder."""
    with empty_workdir() as here:
        save_artifact(here / "ae.pt", payload, kind="autoencoder")
        named(lambda: load_autoencoder(here / "ae.pt", image_size=image_size), ("ae.pt",),
              f"load_autoencoder(payload={payload!r}, image_size={image_size})", allowed=(ArtifactError,),
              type_error_ok=False)
        (here / "ae.pt").unlink()


def test_a_real_autoencoder_artifact_still_loads(tmp_path):
    """The property's positive side: what save_autoencoder writes, load_autoencoder reads."""
    model = _ae16()
    save_autoencoder(tmp_path / "ae.pt", model)
    assert load_autoencoder(tmp_path / "ae.pt", image_size=16).image_size == 16
    assert math.isnan(float(load_autoencoder(tmp_path / "ae.pt").object_free_peak_mass))
