"""Each benchmark still runs against the library it measures (a smoke run: ``--quick``; its figures are not checked).

A benchmark that only runs by hand breaks silently when an API it calls changes; these runs are slow-marked
(they build real envs and train for seconds) and run in CI's slow pass.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]

# the benchmarks that need no artifact
QUICK_RUNS = {
    "collect_overlap": ["--quick"],
    "env_speed": ["--quick"],
    "eval_speed": ["--quick"],
    "fixation_speed": ["--quick", "--robots", ""],
    "seeds_vmap": ["--quick"],
    "touch_profile": ["--quick"],
    "touch_speed": ["--quick"],
}


def _assert_runs_and_prints_its_summary_line(name: str, *args: str) -> None:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "PYTHONPATH": str(ROOT)}
    run = subprocess.run([sys.executable, str(ROOT / "benchmarks" / f"{name}.py"), *args], cwd=ROOT,
                         env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-4000:]
    last = run.stdout.strip().splitlines()[-1]
    assert last.startswith(f"{name}: "), last  # the one line a reader greps for
    assert all("=" in item for item in last.split()[1:]) and len(last.split()) > 1, last  # key=value figures


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(QUICK_RUNS))
def test_the_benchmark_runs_and_prints_its_summary_line(name):
    _assert_runs_and_prints_its_summary_line(name, *QUICK_RUNS[name])


@pytest.fixture(scope="module")
def tiny_stages(tmp_path_factory):
    """A tiny stage 0 and stage 1 at 32 px (seconds to train; their accuracy is not what is run here)."""
    from stagewise_trl.stages import autoencoder as stage0
    from stagewise_trl.stages.fixation import ObjectFixationConfig, run_object_fixation

    folder = tmp_path_factory.mktemp("stages")
    autoencoder = folder / "ae_32.pt"
    stage0.run(stage0.PretrainAutoencoderConfig(image_size=32, num_images=40, epochs=1, steps_per_episode=2,
                                                num_envs=2, out=str(autoencoder), log_dir=str(folder),
                                                progress=False))
    stage1 = run_object_fixation(ObjectFixationConfig(
        out_dir=str(folder / "s1"), image_size=32, policy_image_size=16, num_envs=2, episode_length=8,
        total_frames=32, frames_per_batch=16, init_random_frames=32, eval_every_frames=32, eval_episodes=1,
        test_scenes=2, checkpoint_every_frames=32, buffer_size=100, batch_size=8, channels=4, keypoints=2,
        wandb_mode="disabled", progress=False), autoencoder)
    return {"autoencoder": str(autoencoder), "stage1": stage1["artifact"]}


@pytest.mark.slow
def test_the_benchmarks_that_read_a_trained_stage_run_on_one(tiny_stages):
    _assert_runs_and_prints_its_summary_line("detection_accuracy", "--autoencoder", tiny_stages["autoencoder"],
                                             "--image_size", "32", "--num_scenes", "8", "--num_envs", "2")
    _assert_runs_and_prints_its_summary_line("qfix_pool_speed", "--artifact", tiny_stages["stage1"],
                                             "--positions", "2", "--starts", "2")
    _assert_runs_and_prints_its_summary_line("qfix_accuracy", "--artifact", tiny_stages["stage1"], "--autoencoder",
                                             tiny_stages["autoencoder"], "--iterations", "1", "--held-out", "2",
                                             "--scenes", "2")
    _assert_runs_and_prints_its_summary_line("fixation_residual", "--artifact", tiny_stages["stage1"],
                                             "--autoencoder", tiny_stages["autoencoder"], "--scenes", "3")


@pytest.mark.slow
def test_the_hand_eye_benchmarks_run_on_a_stage_2_artifact(tmp_path):
    from stagewise_trl.stages.fixation import HandFixationConfig, run_hand_fixation

    stage2 = run_hand_fixation(HandFixationConfig(
        out_dir=str(tmp_path / "s2"), sample_threshold=-2.0, hand_eye_batch=4, hand_eye_final_steps=5,
        hand_eye_test_poses=4, image_size=32, policy_image_size=16, num_envs=2, episode_length=8, total_frames=64,
        frames_per_batch=16, init_random_frames=32, eval_every_frames=32, eval_episodes=2, test_scenes=2,
        checkpoint_every_frames=32, buffer_size=500, batch_size=8, channels=4, keypoints=2, wandb_mode="disabled",
        progress=False))
    _assert_runs_and_prints_its_summary_line("hand_eye_refit", "--artifact", stage2["artifact"], "--quick")
    _assert_runs_and_prints_its_summary_line("hand_eye_targets", "--artifact", stage2["artifact"], "--quick")


def test_touch_speed_times_the_recipes_own_p2_stage_3_against_the_papers_learner():
    """The benchmark's "ours" is `python recipes/touch.py protocol=P2`'s stage 3 (only its length, test and
    logging shortened), so a change to the budget changes what it times; "paper" differs only in the learner."""
    import dataclasses

    from recipe_loader import load_benchmark

    from stagewise_trl.hydra_config import compose
    from stagewise_trl.objectives.update import DDPGConfig
    from stagewise_trl.stages.chain import register_touch_recipe

    touch_speed = load_benchmark("touch_speed")
    ours = touch_speed.default_p2_touch(50)
    register_touch_recipe()
    recipe = compose("touch", ["protocol=P2", "reward=r_cart", "seed=5"]).touch
    shortened = {"train_episodes": 50, "test_episodes": 1, "video_episodes": 0, "wandb_mode": "disabled",
                 "progress": False}
    assert ours == dataclasses.replace(recipe, **shortened)
    assert (ours.algorithm, ours.updates_per_frame, ours.eval_every_episodes, ours.eval_episodes) == ("td3", 0.125, 100, 40)
    paper = touch_speed.paper_learner(ours)
    learner = {"algorithm": "ddpg", "updates_per_frame": 1.0, "batch_size": 32, "num_envs": 4, "policy_average": 0.0,
               "ddpg": DDPGConfig(compile="false")}
    assert paper == dataclasses.replace(ours, **learner)
    assert (paper.ddpg.actor_lr, paper.ddpg.tau, paper.ddpg.lr_final_share) == (1e-4, 0.001, 1.0)  # the paper's
