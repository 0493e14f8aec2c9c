"""The main job runs end to end on a tiny configuration and rejects bad settings at start-up."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch
from recipe_loader import load_recipe

from stagewise_trl.config import ConfigError
from stagewise_trl.hydra_config import compose
from stagewise_trl.models import HandEyeMLP

RECIPES = Path(__file__).parents[1] / "recipes"


_load = load_recipe


TINY_CHAIN = ["budget=tiny"]  # image_size 32, 40 renders x 1 epoch, 240 fixation frames, 4 touch episodes


def test_touch_recipe_runs_the_whole_chain_and_reuses_its_stages(tmp_path, capsys, monkeypatch):
    from stagewise_trl.stages import autoencoder as stage0

    touch = _load("touch")
    stage0_calls = []
    real_run = stage0.run
    monkeypatch.setattr(stage0, "run", lambda c: stage0_calls.append(c) or real_run(c))  # records, runs the real one
    cfg = compose("touch", [f"out_dir={tmp_path}", *TINY_CHAIN])
    summary = touch.main(cfg)
    assert isinstance(stage0_calls[0], stage0.PretrainAutoencoderConfig) and stage0_calls[0].num_images == 40
    run_dir = tmp_path / "seed0" / "r_cam_P1_ddpg"
    written = json.loads((run_dir / "summary.json").read_text())
    assert set(written["stages"]) == {"0", "1", "2", "q_fix", "3"}
    for name in ("seed0/stages/autoencoder_32.pt", "seed0/stages/stage1/object_fixation.pt",
                 "seed0/stages/stage2/hand_fixation.pt", "seed0/r_cam_P1_ddpg/results.json"):
        assert (tmp_path / name).is_file(), name
    test = summary["stages"]["3"]["test"]["last"]
    assert set(test) == {"exact", "perturbed"} and all(0 <= t["success_rate"] <= 1 for t in test.values())
    assert len(summary["stages"]["q_fix"]["q_fix"]) == 3
    assert written["config"]["touch"]["train_episodes"] == 4 and written["machine"]["cores"] >= 1
    assert "test success (r_cam, P1" in capsys.readouterr().out
    again = touch.main(cfg)  # the same command: every stage's artifact is reused, stage 3 resumes at its end
    assert all(again["stages"][k]["reused"] for k in ("0", "1", "2"))

    # ball=random on the same stages: q_fix by stage 1 at every ball of the pool, tests on held-out balls
    random_dir = tmp_path / "random_ball"
    pool = ["ball=random", "touch.ball_pool_size=3", "touch.test_ball_positions=2", f"run_dir={random_dir}"]
    summary = touch.main(compose("touch", [f"out_dir={tmp_path}", *TINY_CHAIN, *pool]))
    assert all(summary["stages"][k]["reused"] for k in ("0", "1", "2"))
    fix = summary["stages"]["q_fix"]
    assert [len(fix[part]["q_fix"]) for part in ("train", "test")] == [3, 2]
    results = json.loads((random_dir / "results.json").read_text())
    train, test = (results["ball_positions"][part] for part in ("train", "test"))
    assert len(train) == 3 and len(test) == 2 and not {tuple(p) for p in train} & {tuple(p) for p in test}
    assert results["q_fix"]["test"] == fix["test"]["q_fix"]  # the held-out balls' gazes are stage 1's
    assert set(results["test"]["last"]) == {"exact", "perturbed"}


def test_touch_recipe_baselines_need_no_learned_stage(tmp_path):
    touch = _load("touch")
    summary = touch.main(compose("touch", [f"out_dir={tmp_path}", "reward=r_cart", *TINY_CHAIN]))
    assert set(summary["stages"]) == {"3"} and not (tmp_path / "seed0" / "stages").exists()
    assert (tmp_path / "seed0" / "r_cart_P1_ddpg" / "results.json").is_file()


def test_strict_touch_event_is_the_terminal_event_the_sparse_reward_and_the_success(tmp_path):
    from stagewise_trl.stages.touch import make_reward

    shaping = make_reward("r_cart", touch_key="palm_touch_strict")[-1]
    assert "palm_touch_strict" in shaping.in_keys
    touch = _load("touch")
    touch.main(compose("touch", [f"out_dir={tmp_path}", "reward=r_sparsePen", "touch.touch_event=strict",
                                 *TINY_CHAIN]))
    results = json.loads((tmp_path / "seed0" / "r_sparsePen_P1_ddpg" / "results.json").read_text())
    assert results["touch_event"] == "strict" and results["config"]["touch_event"] == "strict"
    assert all("strict_touch_share" in t for t in results["test"]["last"].values())


def test_random_ball_baseline_holds_the_head_at_the_analytic_gaze_of_each_ball(tmp_path):
    import numpy as np

    from stagewise_trl.stages.touch import BALL_REGION, run_touch
    from stagewise_trl.tasks import scene

    touch = _load("touch")
    cfg = compose("touch", [f"out_dir={tmp_path}", "reward=r_cart", "ball=random", "touch.ball_pool_size=4",
                            "touch.test_ball_positions=2", *TINY_CHAIN])
    touch.main(cfg)
    results = json.loads((tmp_path / "seed0" / "r_cart_P1_ddpg" / "results.json").read_text())
    for part in ("train", "test"):
        xy = np.array(results["ball_positions"][part])
        assert ((xy >= [BALL_REGION[0][0], BALL_REGION[1][0]]) & (xy <= [BALL_REGION[0][1], BALL_REGION[1][1]])).all()
        analytic = [scene.fixation_angles(np.array([x, y, scene.TABLE_HEIGHT + scene.BALL_RADIUS])) for x, y in xy]
        assert np.allclose(results["q_fix"][part], analytic, atol=1e-6)
    with pytest.raises(ValueError, match=r"ball=random with r_cam needs q_fix = \{'train'"):
        run_touch(dataclasses.replace(cfg.touch, reward="r_cam"), q_fix=torch.zeros(3), f_eta=HandEyeMLP())


@pytest.mark.parametrize("overrides, message", [
    (["reward=r_dense"], "unknown reward 'r_dense'; valid: 'r_cam', 'r_cam_oracle', 'r_cart', 'r_sparsePen'"),
    (["protocol=P3"], "unknown protocol 'P3'; valid: 'P1', 'P2'"),
    (["image_size=-4"], "image_size -4 must be a positive multiple of 16"),
    (["algorithm=sac"], "unknown algorithm 'sac'; valid: 'ddpg', 'td3'"),
    (["ball_xy=[5,5]"], "ball_xy"),
    (["ball=anywhere"], "unknown ball 'anywhere'; valid: 'fixed', 'random'"),
    (["touch.train_episodes=0"], "train_episodes must be an int >= 1"),
    (["stage1.image_size=32"], "stage1.image_size=32 differs from image_size=64: set image_size=... at the top level"),
    (["touch.reward=r_cart"], "touch.reward='r_cart' differs from reward='r_cam'"),
])
def test_touch_recipe_rejects_bad_config_at_start_up(overrides, message):
    _load("touch")
    with pytest.raises(ValueError) as err:  # ConfigError, or make_env's check of the ball
        compose("touch", overrides)
    assert message in str(err.value)


def test_touch_recipe_rejects_an_image_size_stage_0_cannot_use_before_creating_anything(tmp_path):
    _load("touch")
    with pytest.raises(ConfigError, match="image_size 40 must be a positive multiple of 16"):
        compose("touch", ["image_size=40", f"out_dir={tmp_path / 'run'}"])
    assert not (tmp_path / "run").exists()


def test_stage_3_trains_and_tests_alike_on_the_vectorized_and_the_dm_control_env(tmp_path):
    # the vectorised env is a speed setting: the same episodes, so the same training, bit for bit
    from stagewise_trl.artifacts import load_artifact

    touch = _load("touch")
    results = {}
    for vectorized in (True, False):
        run = tmp_path / str(vectorized)
        touch.main(compose("touch", [f"out_dir={run}", "reward=r_cart", "protocol=P2", *TINY_CHAIN,
                                     f"touch.vectorized={str(vectorized).lower()}", "touch.video_episodes=0",
                                     "touch.init_random_episodes=1"]))
        run_dir = run / "seed0" / "r_cart_P2_ddpg"
        checkpoint = load_artifact(run_dir / "train" / "checkpoint.pt", kind="checkpoint")["payload"]
        results[vectorized] = (json.loads((run_dir / "results.json").read_text()), checkpoint)
    (fast, fast_ckpt), (slow, slow_ckpt) = results[True], results[False]
    assert fast["config"]["vectorized"] and not slow["config"]["vectorized"]
    for key in ("frames", "updates", "train_episodes", "test", "eval_history", "train_curve",
                "random_policy_touch_rate"):
        assert fast[key] == slow[key], key
    assert fast["frames"] > 0 and fast["updates"] > 0
    fast_params, slow_params = fast_ckpt["update"]["loss"], slow_ckpt["update"]["loss"]
    assert fast_params.keys() == slow_params.keys()
    assert all(torch.equal(fast_params[k], slow_params[k]) for k in fast_params)
