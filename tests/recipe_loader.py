"""The recipes are scripts, not a package: tests load them from ``recipes/`` by path, once per process."""

import importlib.util
import sys
from pathlib import Path

RECIPES = Path(__file__).resolve().parents[1] / "recipes"


def load_recipe(name: str):
    """``recipes/<name>.py`` as module ``name``; loading it registers its Hydra config."""
    module = sys.modules.get(name)
    if module is not None and getattr(module, "__file__", None) == str(RECIPES / f"{name}.py"):
        return module
    spec = importlib.util.spec_from_file_location(name, RECIPES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module
