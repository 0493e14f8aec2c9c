"""The recipes and benchmarks are scripts, not a package: tests load them by path, once per process."""

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"
BENCHMARKS = ROOT / "benchmarks"


def _load_script(folder: Path, name: str):
    """``<folder>/<name>.py`` as module ``name`` (the one already loaded from that file, if any)."""
    module = sys.modules.get(name)
    if module is not None and getattr(module, "__file__", None) == str(folder / f"{name}.py"):
        return module
    spec = importlib.util.spec_from_file_location(name, folder / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def load_recipe(name: str):
    """``recipes/<name>.py`` as module ``name``; loading it registers its Hydra config."""
    return _load_script(RECIPES, name)


def load_benchmark(name: str):
    """``benchmarks/<name>.py`` as module ``name`` (its ``main`` is not run)."""
    return _load_script(BENCHMARKS, name)
