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


TINY_CHAIN = ["--image_size", "32", "--ae_num_images", "40", "--ae_epochs", "1", "--fixation_frames", "240",
              "--fixation_test_scenes", "4", "--q_fix_starts", "2", "--touch_episodes", "4", "--test_episodes", "4",
              "--wandb_mode", "disabled", "--progress", "false"]


def test_touch_recipe_runs_the_whole_chain_and_reuses_its_stages(tmp_path, capsys, monkeypatch):
    from stagewise_trl.stages import autoencoder as stage0

    touch = _load("touch")
    stage0_calls = []
    real_run = stage0.run
    monkeypatch.setattr(stage0, "run", lambda c: stage0_calls.append(c) or real_run(c))  # records, runs the real one
    cfg = parse_config(touch.TouchPipelineConfig, ["--out_dir", str(tmp_path), *TINY_CHAIN])
    summary = touch.main(cfg)
    assert isinstance(stage0_calls[0], stage0.PretrainAutoencoderConfig) and stage0_calls[0].num_images == 40
    written = json.loads((tmp_path / "summary.json").read_text())
    assert set(written["stages"]) == {"0", "1", "2", "q_fix", "3"}
    for name in ("autoencoder_32.pt", "stage1/object_fixation.pt", "stage2/hand_fixation.pt",
                 "stage3_r_cam_P1_ddpg/results.json"):
        assert (tmp_path / name).is_file(), name
    test = summary["stages"]["3"]["test"]["last"]
    assert set(test) == {"exact", "perturbed"} and all(0 <= t["success_rate"] <= 1 for t in test.values())
    assert len(summary["stages"]["q_fix"]["q_fix"]) == 3
    assert "test success (r_cam, P1" in capsys.readouterr().out
    again = touch.main(cfg)  # the same command: every stage's artifact is reused, stage 3 resumes at its end
    assert all(again["stages"][k]["reused"] for k in ("0", "1", "2"))


def test_touch_recipe_baselines_need_no_learned_stage(tmp_path):
    touch = _load("touch")
    cfg = parse_config(touch.TouchPipelineConfig, ["--out_dir", str(tmp_path), "--reward", "r_cart", *TINY_CHAIN])
    summary = touch.main(cfg)
    assert set(summary["stages"]) == {"3"} and not (tmp_path / "autoencoder_32.pt").exists()


@pytest.mark.parametrize("argv, message", [
    (["--reward", "r_dense"], "unknown reward 'r_dense'; valid: 'r_cam', 'r_cam_oracle', 'r_cart', 'r_sparsePen'"),
    (["--protocol", "P3"], "unknown protocol 'P3'; valid: 'P1', 'P2'"),
    (["--image_size", "-4"], "image_size must be > 0"),
    (["--algorithm", "sac"], "unknown algorithm 'sac'; valid: 'ddpg', 'td3'"),
    (["--ball_xy", "5", "5"], "ball_xy"),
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
