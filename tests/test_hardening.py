"""The public surface fails loudly and early: recipe --help, damaged artifacts, detectors without inputs."""

from __future__ import annotations

import dataclasses
import io
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, TransformedEnv

from stagewise_trl.artifacts import ArtifactError, load_artifact, save_artifact, upgrade_artifact
from stagewise_trl.config import build_parser, param, parse_config
from stagewise_trl.models import ConvAutoencoder
from stagewise_trl.tasks import make_env
from stagewise_trl.transforms import AnomalyDetector, DifferenceDetector, FixationReward

ROOT = Path(__file__).resolve().parents[1]
RECIPES = sorted((ROOT / "recipes").glob("*.py"))


# -- 1. --help ------------------------------------------------------------------------------------

@dataclasses.dataclass
class PercentConfig:
    """A config whose help holds a literal percent sign."""

    share: float = param(0.95, "quantile (5 % of empty views 'sure'); 100% means all")


def test_help_strings_keep_a_literal_percent():
    text = build_parser(PercentConfig).format_help()
    assert "5 % of empty views 'sure'); 100% means all" in text.replace("\n", " ").replace("  ", " ")
    assert "(default: 0.95)" in text                                 # argparse's own %(default)s still works
    assert parse_config(PercentConfig, ["--share", "0.5"]).share == 0.5


def _optional_modules() -> set[str]:
    """Import names of the optional extras' packages other than the test tools (``plots``, ``bench``)."""
    import tomllib

    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    names = {re.split(r"[<>=!~\[; ]", req, maxsplit=1)[0] for name, reqs in extras.items() if name != "test"
             for req in reqs}
    return {n.lower().replace("-", "_") for n in names}


@pytest.mark.parametrize("recipe", RECIPES, ids=[r.name for r in RECIPES])
def test_every_recipe_prints_its_help(recipe):
    # this checkout's package first, whatever stagewise_trl the interpreter has installed
    path = os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "PYTHONPATH": path}
    run = subprocess.run([sys.executable, str(recipe), "--help"], capture_output=True, text=True, timeout=300,
                         env=env, cwd=ROOT)
    missing = re.search(r"ModuleNotFoundError: No module named '([\w.]+)'", run.stderr)
    if run.returncode and missing and missing.group(1).split(".")[0] in _optional_modules():
        pytest.skip(f"{recipe.name} needs {missing.group(1)} (an optional extra) even for --help")
    assert run.returncode == 0, f"{recipe.name} --help exited {run.returncode}:\n{run.stderr[-3000:]}"
    assert "usage:" in run.stdout


# -- 2. artifacts carry a checksum ------------------------------------------------------------------

N = 100_000


@pytest.fixture
def artifact(tmp_path):
    weights = torch.arange(N, dtype=torch.float32)
    path = save_artifact(tmp_path / "weights.pt", {"w": weights, "step": 7}, kind="checkpoint", config={"lr": 1e-3})
    return path, weights


def test_good_artifact_loads(artifact):
    path, weights = artifact
    blob = load_artifact(path, kind="checkpoint", expected_config={"lr": 1e-3}, required=("w",))
    assert torch.equal(blob["payload"]["w"], weights) and blob["payload"]["step"] == 7
    assert blob["config"] == {"lr": 1e-3}
    with pytest.raises(ArtifactError, match="weights.pt was made with another configuration: lr"):
        load_artifact(path, kind="checkpoint", expected_config={"lr": 1e-4})


def test_flipped_bytes_in_the_tensor_data_are_caught(artifact):
    path, weights = artifact
    data = bytearray(path.read_bytes())
    at = data.find(weights.numpy().tobytes()[:4096])                 # where the raw tensor bytes lie
    assert at > 0
    middle = at + 4 * N // 2
    for i in range(middle - 1000, middle + 1000):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))
    # the damage is of the silent kind: torch itself loads the payload, with wrong weights
    torch_bytes = bytes(data[data.find(b"PK\x03\x04"):])
    silently = torch.load(io.BytesIO(torch_bytes), weights_only=False)["payload"]["w"]
    assert (silently - weights).abs().max() > 1e3
    with pytest.raises(ArtifactError, match=r"checkpoint artifact .*weights\.pt is corrupt: its SHA-256 checksum"):
        load_artifact(path, kind="checkpoint")


@pytest.mark.parametrize("keep", [0, 20, 52, 4 * N // 2, -1])
def test_truncated_artifact_is_caught(artifact, keep):
    path, _ = artifact
    data = path.read_bytes()
    path.write_bytes(data[:keep] if keep >= 0 else data[:keep])
    with pytest.raises(ArtifactError, match=r"weights\.pt is corrupt"):
        load_artifact(path, kind="checkpoint")


def test_appended_bytes_are_caught(artifact):
    path, _ = artifact
    path.write_bytes(path.read_bytes() + b"\0")
    with pytest.raises(ArtifactError, match=r"weights\.pt is corrupt: longer than written"):
        load_artifact(path, kind="checkpoint")


def test_format1_artifact_is_refused_then_upgraded(tmp_path):
    path = tmp_path / "old.pt"
    weights = torch.randn(10)
    torch.save({"format_version": 1, "kind": "autoencoder", "config": {"a": 1}, "payload": {"w": weights}}, path)
    with pytest.raises(ArtifactError, match=r"old\.pt is a bare torch.save file: an artifact of format 1.*"
                                            r"upgrade_artifact"):
        load_artifact(path, kind="autoencoder")
    assert upgrade_artifact(path) == path
    blob = load_artifact(path, kind="autoencoder", expected_config={"a": 1})
    assert torch.equal(blob["payload"]["w"], weights)
    before = path.read_bytes()
    upgrade_artifact(path)                                           # a current file is left as it is
    assert path.read_bytes() == before
    other = tmp_path / "other.pt"
    torch.save({"w": weights}, other)
    with pytest.raises(ArtifactError, match="not a format-1 stagewise_trl artifact"):
        upgrade_artifact(other)


# -- 3. detectors check their inputs when the env is built ----------------------------------------

def _ae(size=64):
    return ConvAutoencoder(image_size=size, channels=(8, 16), latent_dim=8)


@pytest.mark.parametrize("task, make_detector, missing", [
    ("touch", lambda: AnomalyDetector(_ae()), ["pixels_left", "pixels_right"]),
    ("object_fixation", DifferenceDetector, ["pixels_left_after", "pixels_right_after"]),
])
@pytest.mark.parametrize("how", ["direct", "compose", "append"])
def test_detector_without_its_inputs_fails_when_the_env_is_built(task, make_detector, missing, how):
    base = make_env(task, image_size=16)
    with pytest.raises(KeyError) as info:
        if how == "direct":
            TransformedEnv(base, make_detector())
        elif how == "compose":
            TransformedEnv(base, Compose(make_detector(), FixationReward(16)))
        else:
            TransformedEnv(base).append_transform(make_detector())
    message = str(info.value)
    assert type(make_detector()).__name__ in message and str(missing) in message
    assert "'q_camera'" in message                                   # what the env does have


def test_detector_for_another_image_size_fails_when_the_env_is_built():
    with pytest.raises(ValueError, match="trained on 32x32 images but the images are 16x16"):
        TransformedEnv(make_env("object_fixation", image_size=16), AnomalyDetector(_ae(32)))


def test_detector_with_its_inputs_still_builds_and_runs():
    env = TransformedEnv(make_env("hand_fixation", image_size=16, seed=0),
                         Compose(DifferenceDetector(bandwidth=2.0), FixationReward(16, target="hand")))
    roll = env.rollout(2)
    assert roll["next", "hand_px_left"].shape == (2, 2) and roll["next", "reward"].shape == (2, 1)


def test_forward_on_a_batch_without_the_inputs_names_them():
    images = {k: torch.zeros(2, 16, 16, 3, dtype=torch.uint8) for k in ("pixels_left", "pixels_right")}
    batch = TensorDict({**images, "next": dict(images)}, batch_size=[2])
    with pytest.raises(KeyError) as info:
        DifferenceDetector()(batch)
    message = str(info.value)
    assert message.startswith("\"DifferenceDetector") and "'pixels_left_after'" in message
