"""The main job runs end to end on a tiny configuration and rejects bad settings at start-up."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

from stagewise_trl.config import parse_config

RECIPES = Path(__file__).parents[1] / "recipes"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, RECIPES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_touch_recipe_runs_what_exists_and_lists_what_is_missing(tmp_path, capsys):
    touch = _load("touch")
    cfg = parse_config(touch.TouchPipelineConfig, ["--out_dir", str(tmp_path), "--ae_num_images", "48",
                                                   "--ae_epochs", "1", "--check_scenes", "4"])
    summary = touch.main(cfg)
    written = json.loads((tmp_path / "summary.json").read_text())
    assert written["missing"] == list(touch.MISSING_STAGES) and len(written["missing"]) == 3
    assert (tmp_path / "autoencoder_64.pt").is_file()
    assert summary["object_detection"]["visible_views"] > 0
    assert "Not implemented yet" in capsys.readouterr().out


@pytest.mark.parametrize("argv, message", [
    (["--reward", "r_dense"], "unknown reward 'r_dense'; valid: 'r_cam', 'r_cart', 'r_sparsePen'"),
    (["--protocol", "P3"], "unknown protocol 'P3'; valid: 'P1', 'P2'"),
    (["--image_size", "-4"], "image_size must be > 0"),
])
def test_touch_recipe_rejects_bad_config_at_start_up(argv, message, capsys):
    touch = _load("touch")
    with pytest.raises(SystemExit):
        parse_config(touch.TouchPipelineConfig, argv)
    assert message in capsys.readouterr().err


def test_touch_recipe_rejects_an_image_size_stage_0_cannot_use_before_creating_anything(tmp_path, capsys):
    touch = _load("touch")
    with pytest.raises(SystemExit):
        parse_config(touch.TouchPipelineConfig, ["--image_size", "40", "--out_dir", str(tmp_path / "run")])
    assert "image_size 40 must be a positive multiple of 16" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_touch_recipe_runs_stage_0_through_the_library_function(tmp_path, monkeypatch):
    from stagewise_trl.stages import autoencoder as stage0

    touch = _load("touch")
    calls = []
    real_run = stage0.run

    def recording_run(cfg):
        calls.append(cfg)
        return real_run(cfg)

    monkeypatch.setattr(stage0, "run", recording_run)
    cfg = parse_config(touch.TouchPipelineConfig, ["--out_dir", str(tmp_path), "--ae_num_images", "40",
                                                   "--ae_epochs", "1", "--check_scenes", "4", "--progress", "false"])
    touch.main(cfg)
    assert len(calls) == 1 and isinstance(calls[0], stage0.PretrainAutoencoderConfig)
    assert calls[0].out == str(tmp_path / "autoencoder_64.pt") and calls[0].num_images == 40
