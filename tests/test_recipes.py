"""The main job runs end to end on a tiny configuration and rejects bad settings at start-up."""

from __future__ import annotations

import dataclasses
import json
import logging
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


def test_touch_recipe_runs_the_whole_chain_and_reuses_its_stages(tmp_path, caplog, monkeypatch):
    from stagewise_trl.stages import autoencoder as stage0

    touch = _load("touch")
    stage0_calls = []
    real_run = stage0.run
    monkeypatch.setattr(stage0, "run", lambda c: stage0_calls.append(c) or real_run(c))  # records, runs the real one
    cfg = compose("touch", [f"out_dir={tmp_path}", *TINY_CHAIN])
    caplog.set_level(logging.INFO, logger="stagewise_trl.chain")
    summary = touch.main(cfg)
    assert isinstance(stage0_calls[0], stage0.PretrainAutoencoderConfig) and stage0_calls[0].num_images == 40
    run_dir = tmp_path / "seed0" / "r_cam_P1_ddpg_tiny"
    written = json.loads((run_dir / "summary.json").read_text())
    assert set(written["stages"]) == {"0", "1", "2", "q_fix", "3"}
    for name in ("seed0/stages/autoencoder_32_tiny.pt", "seed0/stages/stage1_tiny/object_fixation.pt",
                 "seed0/stages/stage2_tiny/hand_fixation.pt", "seed0/r_cam_P1_ddpg_tiny/results.json"):
        assert (tmp_path / name).is_file(), name
    for stage in ("stage1_tiny", "stage2_tiny"):  # a built stage keeps its artifact, not its training checkpoint
        assert not (tmp_path / "seed0" / "stages" / stage / "train" / "checkpoint.pt").exists(), stage
    from stagewise_trl.stages.play import play_fixation

    replay = play_fixation(tmp_path / "seed0" / "stages" / "stage1_tiny", stage=1, episodes=2,
                           video=tmp_path / "stage1.mp4")  # the stage's policy replayed from its artifact alone
    assert replay["final_median_px_left"] >= 0 and (tmp_path / "stage1.mp4").stat().st_size > 0
    test = summary["stages"]["3"]["test"]["last"]
    assert set(test) == {"exact", "perturbed"} and all(0 <= t["success_rate"] <= 1 for t in test.values())
    assert len(summary["stages"]["q_fix"]["q_fix"]) == 3
    assert written["config"]["touch"]["train_episodes"] == 4 and written["machine"]["cores"] >= 1
    assert "test success (r_cam, P1" in caplog.text
    record = json.loads((run_dir / "chain.json").read_text())  # the chain on one page
    assert set(record["stages"]) == {"0", "1", "2", "q_fix", "3"} and record["budget"] == "tiny"
    assert record["policy_input"] == {"stage1": "pixels", "stage2": "pixels"} and record["commit"]
    assert record["command"].startswith("python ")  # what made the page (here pytest's own command line)
    assert record["stages"]["0"]["train_time_s"] > 0 and not record["stages"]["1"]["reused"]
    assert record["stages"]["2"]["median_px_left"] == written["stages"]["2"]["test"]["final_median_px_left"]
    assert record["stages"]["1"]["sure_share"] == written["stages"]["1"]["test"]["sure_share"]  # stage 1's split
    assert "sure_share" not in record["stages"]["2"]  # stage 2's detector needs finger moves: no first-frame split
    assert record["stages"]["q_fix"]["error_deg"] == summary["stages"]["q_fix"]["error_deg"]
    assert record["stages"]["3"]["test_success"]["last"]["exact"] == test["exact"]["success_rate"]
    # stage 2 trained in a second process, beside stage 1: stages 0-2 took less than their sum
    assert record["stages"]["2"]["beside"] and record["stages"]["2"]["wall_s"] > 0
    assert record["stages_wall_s"] < sum(record["stages"][k]["wall_s"] for k in ("0", "1", "2"))  # they overlapped
    from stagewise_trl.stages.fixation import run_hand_fixation

    beside = run_hand_fixation(cfg.stage2)  # the artifact the second process wrote, reused
    here = run_hand_fixation(dataclasses.replace(cfg.stage2, out_dir=str(tmp_path / "stage2_here")))
    assert beside["reused"] and not here["reused"] and here["test"] == beside["test"]  # the same stage, to the bit
    assert all(torch.equal(v, beside["hand_eye"]["model"][k]) for k, v in here["hand_eye"]["model"].items())
    again = touch.main(cfg)  # the same command: every stage's artifact is reused, stage 3 resumes at its end
    assert all(again["stages"][k]["reused"] for k in ("0", "1", "2"))

    # ball=random on the same stages: q_fix by stage 1 at every ball of the pool, of the held-out tests and of
    # the periodic evaluations, each gaze polished by the detector servo (the laptop budget's; tiny's q_fix is
    # the policy's alone)
    random_dir = tmp_path / "random_ball"
    pool = ["ball=random", "touch.ball_pool_size=3", "touch.test_ball_positions=2", "touch.eval_ball_positions=1",
            f"run_dir={random_dir}", "q_fix_servo=1"]
    summary = touch.main(compose("touch", [f"out_dir={tmp_path}", *TINY_CHAIN, *pool]))
    assert all(summary["stages"][k]["reused"] for k in ("0", "1", "2"))
    fix = summary["stages"]["q_fix"]
    assert [len(fix[part]["q_fix"]) for part in ("train", "test", "eval")] == [3, 2, 1]
    assert all(fix[part]["servo_iterations"] == 1 and len(fix[part]["policy"]["error_deg"]) == n
               for part, n in (("train", 3), ("test", 2), ("eval", 1)))
    results = json.loads((random_dir / "results.json").read_text())
    train, test = (results["ball_positions"][part] for part in ("train", "test"))
    assert len(train) == 3 and len(test) == 2 and not {tuple(p) for p in train} & {tuple(p) for p in test}
    assert results["q_fix"]["test"] == fix["test"]["q_fix"]  # the held-out balls' gazes are stage 1's
    assert results["q_fix"]["eval"] == fix["eval"]["q_fix"] and len(results["ball_positions"]["eval"]) == 1
    assert set(results["test"]["last"]) == {"exact", "perturbed"}
    pool_record = json.loads((random_dir / "chain.json").read_text())["stages"]["q_fix"]
    assert pool_record["test_median_error_deg"] == fix["test"]["median_error_deg"] and pool_record["wall_s"] > 0


def test_a_stage_2_failing_in_its_process_is_logged_at_once_and_raised_after_stage_1(tmp_path, caplog, monkeypatch):
    import threading

    from stagewise_trl.stages import chain

    touch = _load("touch")
    (tmp_path / "a_file").write_text("not a folder")
    cfg = compose("touch", [f"out_dir={tmp_path}", *TINY_CHAIN, f"stage2.out_dir={tmp_path}/a_file/stage2"])
    caplog.set_level(logging.INFO, logger="stagewise_trl.chain")
    said = threading.Event()

    class Failure(logging.Handler):
        def emit(self, record):
            if record.levelno == logging.ERROR and "[stage 2] failed" in record.getMessage():
                said.set()

    logging.getLogger("stagewise_trl.chain").addHandler(handler := Failure())
    real_stage1 = chain.run_object_fixation
    # stage 1 starts once the failure was said (or after a minute): the error must come while stage 1 is on
    said_before_stage1 = []
    monkeypatch.setattr(chain, "run_object_fixation",
                        lambda *a, **k: (said_before_stage1.append(said.wait(60)), real_stage1(*a, **k))[1])
    try:
        with pytest.raises(NotADirectoryError) as err:  # the second process's own error, its traceback as cause
            touch.main(cfg)
    finally:
        logging.getLogger("stagewise_trl.chain").removeHandler(handler)
    assert said_before_stage1 == [True]
    assert "a_file" in str(err.value) and "in stage 2's process" in str(err.value.__cause__)
    assert (tmp_path / "seed0" / "stages" / "stage1_tiny" / "object_fixation.pt").is_file()  # kept for the rerun


def _build_that_logs(cfg):  # a stage for the second process below: importable by name, so picklable
    if cfg.fail:
        from stagewise_trl.artifacts import ConfigMismatchError

        raise ConfigMismatchError("made with another configuration", ["lr"])
    logging.getLogger("stagewise_trl.stages.fixation").info("built %s", cfg.name)
    return {"reused": False}


@pytest.mark.parametrize("fail", [False, True])
def test_the_second_process_logs_once_to_the_runs_file_and_sends_back_its_outcome(tmp_path, fail):
    import os
    import pickle
    import subprocess
    import sys
    from types import SimpleNamespace

    log_file, job = tmp_path / "touch.log", tmp_path / "job.pkl"
    job.write_bytes(pickle.dumps((_build_that_logs, SimpleNamespace(name="stage x", fail=fail), "stage 2",
                                  os.getpid(), [str(log_file)])))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), str(RECIPES.parent)])}
    run = subprocess.run([sys.executable, "-c", "from stagewise_trl.stages.chain import second_process_main; "
                          f"second_process_main({str(job)!r})"], env=env, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-3000:]
    outcome = pickle.loads((tmp_path / "job.pkl.out").read_bytes())
    if fail:  # the error itself, whole (its differences too), with the traceback as text
        assert outcome["error"].differences == ["lr"] and "ConfigMismatchError" in outcome["traceback"]
    else:
        assert outcome["reused"] is False and outcome["wall_s"] >= 0
        assert log_file.read_text().count("[stage 2, second process] built stage x") == 1
        assert run.stderr.count("built stage x") == 1  # once on the terminal too, whatever imports set up


def test_a_job_folder_left_by_a_killed_chain_is_removed_by_the_next_and_a_live_ones_is_kept(tmp_path):
    import os
    import subprocess
    import sys

    from stagewise_trl.stages.chain import JOB_FOLDER_PREFIX, remove_orphaned_job_folders

    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()  # its pid is now free (a reuse within the test would keep the folder: the safe side)
    orphan, live = tmp_path / f"{JOB_FOLDER_PREFIX}{gone.pid}_abc", tmp_path / f"{JOB_FOLDER_PREFIX}{os.getpid()}_def"
    other = tmp_path / "stagewise_trl_hypothesis"  # another folder of the project's: not a job folder
    for folder in (orphan, live, other):
        folder.mkdir()
        (folder / "job.pkl").write_bytes(b"x")
    assert remove_orphaned_job_folders(tmp_path) == [orphan]
    assert not orphan.exists() and live.is_dir() and other.is_dir()


def test_touch_recipe_baselines_need_no_learned_stage(tmp_path):
    touch = _load("touch")
    summary = touch.main(compose("touch", [f"out_dir={tmp_path}", "reward=r_cart", *TINY_CHAIN]))
    assert set(summary["stages"]) == {"3"} and not (tmp_path / "seed0" / "stages").exists()
    assert (tmp_path / "seed0" / "r_cart_P1_ddpg_tiny" / "results.json").is_file()


def test_strict_touch_event_is_the_terminal_event_the_sparse_reward_and_the_success(tmp_path):
    from stagewise_trl.stages.touch import make_reward

    shaping = make_reward("r_cart", touch_key="palm_touch_strict")[-1]
    assert "palm_touch_strict" in shaping.in_keys
    touch = _load("touch")
    cfg = compose("touch", [f"out_dir={tmp_path}", "reward=r_sparsePen", "touch.touch_event=strict", *TINY_CHAIN])
    touch.main(cfg)
    results = json.loads((Path(cfg.run_dir) / "results.json").read_text())
    assert results["touch_event"] == "strict" and results["config"]["touch_event"] == "strict"
    assert all("strict_touch_share" in t for t in results["test"]["last"].values())


def test_a_policy_average_is_what_stage_3_keeps_and_tests(tmp_path):
    touch = _load("touch")
    cfg = compose("touch", [f"out_dir={tmp_path}", "reward=r_cart", "touch.policy_average=0.01",
                            "touch.init_random_episodes=1", *TINY_CHAIN])
    touch.main(cfg)
    run = Path(cfg.run_dir)
    results = json.loads((run / "results.json").read_text())
    trained = json.loads((run / "train" / "summary.json").read_text())
    assert results["config"]["policy_average"] == 0.01 and run.name.startswith("r_cart_P1_ddpg_tiny-")
    assert trained["updates"] > 0 and trained["policy_average"] == {"rate": 0.01, "updates": trained["updates"]}
    assert set(results["test"]["last"]) == {"exact", "perturbed"}


def test_random_ball_baseline_holds_the_head_at_the_analytic_gaze_of_each_ball(tmp_path):
    import numpy as np

    from stagewise_trl.stages.touch import BALL_REGION, run_touch
    from stagewise_trl.tasks import scene

    touch = _load("touch")
    cfg = compose("touch", [f"out_dir={tmp_path}", "reward=r_cart", "ball=random", "touch.ball_pool_size=4",
                            "touch.test_ball_positions=2", *TINY_CHAIN])
    touch.main(cfg)
    results = json.loads((Path(cfg.run_dir) / "results.json").read_text())
    for part in ("train", "test"):
        xy = np.array(results["ball_positions"][part])
        assert ((xy >= [BALL_REGION[0][0], BALL_REGION[1][0]]) & (xy <= [BALL_REGION[0][1], BALL_REGION[1][1]])).all()
        analytic = [scene.fixation_angles(np.array([x, y, scene.TABLE_HEIGHT + scene.BALL_RADIUS])) for x, y in xy]
        assert np.allclose(results["q_fix"][part], analytic, atol=1e-6)
    assert "eval" not in results["ball_positions"]  # tiny's periodic evaluations: on the training pool
    with pytest.raises(ValueError, match=r"ball=random with r_cam needs q_fix = \{'train'"):
        run_touch(dataclasses.replace(cfg.touch, reward="r_cam"), q_fix=torch.zeros(3), f_eta=HandEyeMLP())


def test_random_ball_periodic_evaluations_start_from_positions_neither_trained_nor_tested_on():
    import numpy as np

    from stagewise_trl.stages.touch import BallPlan, _TouchRun, ball_positions, make_reward

    cfg = compose("touch", ["reward=r_cart", "ball=random", "touch.ball_pool_size=4", "touch.test_ball_positions=2",
                            "touch.eval_ball_positions=3", *TINY_CHAIN]).touch
    positions = ball_positions(cfg)
    without = ball_positions(dataclasses.replace(cfg, eval_ball_positions=0))
    assert set(without) == {"train", "test"}  # the pool and the tests are those drawn without evaluation positions
    assert all(np.array_equal(positions[k], without[k]) for k in without) and len(positions["eval"]) == 3
    seen = {tuple(xy) for k in ("train", "test") for xy in positions[k].tolist()}
    assert not seen & {tuple(xy) for xy in positions["eval"].tolist()}
    run = _TouchRun(cfg, BallPlan.of(cfg, None), make_reward("r_cart"))
    try:
        env = run.trainer.evaluation.env_fn()
        starts = torch.cat([env.reset()["privileged", "object_pos"][:, :2] for _ in range(4)]).double().numpy()
        env.close()
    finally:
        run.trainer.close()
    # every evaluation episode's ball lies on one of the evaluation positions
    gap = np.abs(starts[:, None, :] - positions["eval"][None]).max(-1).min(1)
    assert (gap < 1e-6).all(), gap


def test_p1_training_from_a_perturbed_pose_perturbs_the_training_starts_only():
    import numpy as np

    from stagewise_trl.stages.touch import BallPlan, _TouchRun, make_reward
    from stagewise_trl.tasks import scene

    _load("touch")
    cfg = compose("touch", ["reward=r_cart", "protocol=P1", "touch.train_perturbation_deg=3", *TINY_CHAIN]).touch
    run = _TouchRun(cfg, BallPlan.of(cfg, None), make_reward("r_cart"))
    try:
        train, periodic = run.train_env(), run.trainer.evaluation.env_fn()
        starts = {name: np.rad2deg(torch.cat([env.reset()["q_robot"] for _ in range(3)]).double().numpy())
                  for name, env in (("train", train), ("periodic", periodic))}
        exact = np.rad2deg(run.eval_env(0.0, num_envs=2)().reset()["q_robot"].double().numpy())
    finally:
        run.trainer.close()
    assert np.allclose(exact, scene.P1_DEG, atol=1e-4)  # the exact test: P1's pose
    for name, q in starts.items():  # training and the periodic evaluations: within ±3° of it, and spread
        offset = q - scene.P1_DEG
        assert (np.abs(offset) <= 3 + 1e-4).all() and offset.std(0).min() > 0.5, (name, offset)
    with pytest.raises(ValueError, match=r"train_perturbation_deg.*protocol='P2'.*valid: 0, or protocol='P1'"):
        compose("touch", ["reward=r_cart", "protocol=P2", "touch.train_perturbation_deg=3", *TINY_CHAIN])
    with pytest.raises(ValueError, match="p1_perturbation_deg"):
        compose("touch", ["reward=r_cart", "touch.train_perturbation_deg=-1", *TINY_CHAIN])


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
        cfg = compose("touch", [f"out_dir={run}", "reward=r_cart", "protocol=P2", *TINY_CHAIN,
                                f"touch.vectorized={str(vectorized).lower()}", "touch.video_episodes=0",
                                "touch.init_random_episodes=1"])
        touch.main(cfg)
        run_dir = Path(cfg.run_dir)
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


def test_a_parallel_sweep_over_a_result_setting_gives_each_job_its_own_folder_and_record(tmp_path):
    """`-m touch.batch_size=32,64`, two jobs at once: two folders, each whose Hydra config matches its results."""
    import subprocess
    import sys

    import yaml

    cmd = [sys.executable, str(RECIPES / "touch.py"), "-m", "budget=tiny", "reward=r_cart", "touch.batch_size=32,64",
           f"out_dir={tmp_path}", "hydra.launcher.n_jobs=2"]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=RECIPES.parent)
    assert run.returncode == 0, run.stderr[-3000:]
    folders = sorted(p.parent for p in tmp_path.glob("seed0/*/results.json"))
    assert [f.name for f in folders][0] == "r_cart_P1_ddpg_tiny"  # batch 32 is the default: the plain name
    assert len(folders) == 2 and folders[1].name.startswith("r_cart_P1_ddpg_tiny-")
    sizes = set()
    for folder in folders:
        hydra_cfg = yaml.safe_load((folder / ".hydra" / "config.yaml").read_text())
        results = json.loads((folder / "results.json").read_text())
        assert results["config"]["batch_size"] == hydra_cfg["touch"]["batch_size"]
        hydra_run = yaml.safe_load((folder / ".hydra" / "hydra.yaml").read_text())["hydra"]["runtime"]
        assert hydra_run["output_dir"] == str(folder)
        sizes.add(results["config"]["batch_size"])
        chain = json.loads((folder / "summary.json").read_text())["config"]  # two jobs at once: one core each
        assert chain["stage0"]["threads"] == chain["threads"] == 1 and chain["stage2_beside"] is False
    assert sizes == {32, 64}


def test_a_run_that_meets_another_configurations_checkpoint_says_so_in_one_line(tmp_path):
    import subprocess
    import sys

    base = [sys.executable, str(RECIPES / "touch.py"), "budget=tiny", "reward=r_cart", f"out_dir={tmp_path}",
            f"run_dir={tmp_path / 'one'}"]
    assert subprocess.run(base, capture_output=True, timeout=600, cwd=RECIPES.parent).returncode == 0
    chain = json.loads((tmp_path / "one" / "summary.json").read_text())["config"]  # a run alone: every core
    assert chain["stage0"]["threads"] == 0 and chain["stage2_beside"] is True
    run = subprocess.run([*base, "touch.batch_size=64"], capture_output=True, text=True, timeout=600,
                         cwd=RECIPES.parent)
    assert run.returncode == 1 and "Traceback" not in run.stderr
    last = run.stderr.strip().splitlines()[-1]
    assert "made with another configuration" in last and "batch_size: saved=32 current=64" in last
    assert "run_dir=" in last


def test_a_sweep_with_one_invalid_value_launches_no_job(tmp_path):
    import subprocess
    import sys

    cmd = [sys.executable, str(RECIPES / "touch.py"), "-m", "budget=tiny", "reward=r_cart", "touch.batch_size=32,0",
           f"out_dir={tmp_path / 'grid'}"]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=RECIPES.parent)
    assert run.returncode == 1 and "touch.batch_size=0" in run.stderr and "no job was launched" in run.stderr
    assert not (tmp_path / "grid").exists()


def _wandb_summary_value(record_file: Path, key: str):
    """A summary value from an offline wandb run's record file (its protobuf: the key, then value_json)."""
    data = record_file.read_bytes()
    at = data.rfind(key.encode() + b"\x82\x01")  # SummaryItem: key, then field 16 (value_json)
    assert at >= 0, f"{key} is not in the wandb summary"
    start = at + len(key) + 2
    return json.loads(data[start + 1:start + 1 + data[start]])


def test_wandb_gets_the_test_results_the_video_and_the_curve_and_the_log_file_the_results(tmp_path):
    import subprocess
    import sys

    run_dir = tmp_path / "run"
    cmd = [sys.executable, str(RECIPES / "touch.py"), "budget=tiny", "reward=r_cart", f"out_dir={tmp_path}",
           f"run_dir={run_dir}", "wandb_mode=offline", "wandb_project=my_project", "touch.wandb_name=my_run",
           "touch.video_episodes=1", "progress=true"]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=RECIPES.parent)
    assert run.returncode == 0, run.stderr[-3000:]
    results = json.loads((run_dir / "results.json").read_text())
    (wandb_run,) = (run_dir / "train" / "wandb").glob("offline-run-*")
    (record,) = wandb_run.glob("run-*.wandb")
    assert _wandb_summary_value(record, "test/last/exact/success") == results["test"]["last"]["exact"]["success_rate"]
    assert _wandb_summary_value(record, "test/random_policy_touch_rate") == results["random_policy_touch_rate"]
    assert b"my_project" in record.read_bytes() and b"my_run" in record.read_bytes()
    assert list(wandb_run.glob("files/media/videos/test/video_*.mp4")) and results["video"]
    assert list(wandb_run.glob("files/media/images/test/curve_*.png"))
    # the stage header and the results reach Hydra's log file, and a share with nothing to count reads "—"
    text = (run_dir / "touch.log").read_text()
    assert "[stage 3] touching with r_cart" in text and "test success (r_cart, P1" in text
    if results["test"]["last"]["exact"]["success_rate"] == 0:
        assert "palm facing — of touches" in text
    # the training bar counts episodes (the run's budget), the tests have bars of their own
    assert "4/4 [" in run.stderr and "episode/s" in run.stderr and "test last policy, exact" in run.stderr


def test_play_replays_a_finished_run_and_names_what_a_folder_lacks(tmp_path):
    import subprocess
    import sys

    from stagewise_trl.stages.play import play_touch

    touch = _load("touch")
    cfg = compose("touch", [f"out_dir={tmp_path}", "reward=r_cart", *TINY_CHAIN])
    touch.main(cfg)
    out = play_touch(cfg.run_dir, episodes=4, policy="last", video=tmp_path / "last.mp4")
    assert 0.0 <= out["success_rate"] <= 1.0 and out["episodes"] == 4 and Path(out["video"]).stat().st_size > 0
    with pytest.raises(FileNotFoundError, match="no best_policy.pt .* use policy=last"):  # 4 episodes: no evaluation
        play_touch(cfg.run_dir, policy="best")
    with pytest.raises(FileNotFoundError, match="expected results.json"):
        play_touch(tmp_path / "empty")
    run = subprocess.run([sys.executable, str(RECIPES / "play.py"), f"run_dir={tmp_path / 'nowhere'}",
                          f"hydra.run.dir={tmp_path / 'hydra'}"], capture_output=True, text=True, timeout=300)
    assert run.returncode == 1 and "nowhere is not a finished stage-3 run" in run.stderr
    assert "Traceback" not in run.stderr
