"""Every public transform's and env factory's ``Examples:`` block runs (real envs, real rendering)."""

from __future__ import annotations

import doctest
import importlib

import pytest

MODULES = ["stagewise_trl.transforms.touch_rewards", "stagewise_trl.transforms.hand_eye",
           "stagewise_trl.transforms.backtrack", "stagewise_trl.transforms.images",
           "stagewise_trl.transforms.detection", "stagewise_trl.transforms.fixation", "stagewise_trl.tasks.suite"]
PUBLIC = ["SparsePenalty", "CameraSpaceShaping", "CartesianShaping", "HandEyeLookup", "ContactBacktrack",
          "DownsampleImages", "AnomalyDetector", "DifferenceDetector", "FixationReward", "make_env"]


@pytest.mark.parametrize("name", MODULES)
def test_the_examples_run(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples failed in {name}"


def test_every_public_transform_and_env_factory_has_examples():
    import stagewise_trl.tasks as tasks
    import stagewise_trl.transforms as transforms

    for name in PUBLIC:
        obj = getattr(transforms, name, None) or getattr(tasks, name)
        assert "Examples:" in (obj.__doc__ or "") and ">>> " in obj.__doc__, name
