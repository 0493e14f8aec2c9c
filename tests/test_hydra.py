"""Hydra configs: the library dataclasses as structured configs, their wiring, launchers and bad input."""

from __future__ import annotations

import dataclasses
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose as hydra_compose
from hydra import initialize
from hydra.errors import MissingConfigException
from recipe_loader import load_recipe

from stagewise_trl.config import ConfigError, parse_config
from stagewise_trl.hydra_config import compose, cpu_jobs, field_help
from stagewise_trl.stages.autoencoder import PretrainAutoencoderConfig
from stagewise_trl.stages.fixation import HandFixationConfig, ObjectFixationConfig
from stagewise_trl.stages.touch import TouchConfig

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"


_load = load_recipe


@pytest.fixture(scope="module")
def touch():
    return _load("touch")


def _hydra_cfg(name: str, overrides: list[str]):
    with initialize(version_base=None):
        return hydra_compose(config_name=name, overrides=overrides, return_hydra_config=True)


def _cli(*args: str, timeout: int = 300) -> subprocess.CompletedProcess:
    path = os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "PYTHONPATH": path}
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=timeout, env=env, cwd=ROOT)


# -- the structured configs ------------------------------------------------------------------------------------
def test_overrides_reach_the_library_dataclasses_of_every_stage(touch):
    cfg = compose("touch", ["reward=r_cart", "protocol=P2", "seed=1", "touch.batch_size=64", "out_dir=runs/x"])
    assert isinstance(cfg, touch.TouchRecipeConfig)
    assert (type(cfg.stage0), type(cfg.stage1), type(cfg.stage2), type(cfg.touch)) == (
        PretrainAutoencoderConfig, ObjectFixationConfig, HandFixationConfig, TouchConfig)
    assert (cfg.touch.reward, cfg.touch.protocol, cfg.touch.seed, cfg.touch.batch_size) == ("r_cart", "P2", 1, 64)
    assert cfg.stage0.seed == cfg.stage1.seed == cfg.stage2.seed == 1
    assert cfg.stages_dir == "runs/x/seed1/stages" and cfg.run_dir.startswith("runs/x/seed1/r_cart_P2_td3-")
    assert cfg.stage0.out == "runs/x/seed1/stages/autoencoder_64.pt"
    assert (cfg.stage1.out_dir, cfg.stage2.out_dir, cfg.touch.out_dir) == (
        "runs/x/seed1/stages/stage1", "runs/x/seed1/stages/stage2", cfg.run_dir)
    assert list(cfg.touch.ball_xy) == [0.6, 0.1]
    # the laptop budget (P2: 6000 episodes), and the fixation schedule that follows total_frames (1/8 evals, 1/4 checkpoints)
    assert (cfg.stage0.num_images, cfg.stage1.total_frames, cfg.touch.train_episodes) == (12_000, 24_000, 6000)
    assert (cfg.stage1.eval_every_frames, cfg.stage1.checkpoint_every_frames) == (3000, 6000)
    longer = compose("touch", ["stage1.total_frames=48000"])
    assert (longer.stage1.eval_every_frames, longer.stage2.eval_every_frames) == (6000, 3000)


def test_budgets_set_every_stage(touch):
    p1, p2 = (compose("touch", ["budget=paper", f"protocol={p}"]) for p in ("P1", "P2"))
    assert (p1.touch.train_episodes, p2.touch.train_episodes) == (4000, 40_000)  # paper Table II
    assert (p1.stage0.num_images, p1.stage0.epochs, p1.stage1.total_frames) == (12_000, 50, 48_000)
    tiny = compose("touch", ["budget=tiny", "touch.train_episodes=8"])  # the command line still wins
    assert tiny.image_size == tiny.stage0.image_size == tiny.stage1.image_size == 32
    assert tiny.touch.train_episodes == 8 and tiny.stage1.total_frames == 240
    # the laptop budget polishes q_fix with the detector servo; the paper's q_fix is the policy's gaze alone
    assert compose("touch", []).q_fix_servo == 3 and compose("touch", ["budget=paper"]).q_fix_servo == 0


def test_post_init_validation_runs_at_start_up_for_nested_and_top_level_fields(touch):
    with pytest.raises(ConfigError, match="sample_threshold 2.5 must lie in"):
        compose("touch", ["stage2.sample_threshold=2.5"])  # HandFixationConfig.__post_init__
    with pytest.raises(ConfigError, match="calibration_quantile"):
        compose("touch", ["stage0.calibration_quantile=0.2"])  # PretrainAutoencoderConfig.__post_init__
    with pytest.raises(ConfigError, match="q_fix_starts must be ≥ 1"):
        compose("touch", ["q_fix_starts=0"])  # TouchRecipeConfig.__post_init__
    with pytest.raises(ConfigError, match=r"q_fix_servo must be ≥ 0 \(0: the policy's gaze alone\), got -1"):
        compose("touch", ["q_fix_servo=-1"])


def test_an_override_that_names_no_field_names_the_valid_ones(touch):
    with pytest.raises(ConfigError) as err:
        compose("touch", ["touch.batchsize=64"])
    text = str(err.value)
    assert "'batchsize' is not a field of TouchConfig" in text and "Did you mean 'touch.batch_size'?" in text
    assert "batch_size" in text.split("Valid keys there:")[1] and "sigma_rot" in text
    with pytest.raises(ConfigError, match=r"Did you mean 'reward'\?[\s\S]*budget"):
        compose("touch", ["rewrd=r_cart"])  # the top level's fields named
    _load("fixate_hand")
    with pytest.raises(ConfigError, match="Valid keys there: .*total_frames"):
        compose("fixate_hand", ["total_frame=10"])


def test_a_wrong_type_fails_with_hydras_error_and_an_unknown_budget_names_the_valid_ones(touch):
    from hydra.errors import ConfigCompositionException

    with pytest.raises(ConfigCompositionException, match="seed=abc"):
        compose("touch", ["seed=abc"])
    with pytest.raises(ConfigError, match="unknown budget 'nope'; valid: 'laptop', 'paper', 'tiny'"):
        compose("touch", ["budget=nope"])


def test_one_recipes_preset_does_not_shadow_another_recipes_field(touch):
    """Hydra's config groups are process-wide: touch's budget is a field (with presets), not a group."""
    _load("reproduce")
    assert compose("reproduce", ["budget=paper"]).budget == "paper"
    assert compose("touch", ["budget=paper"]).budget == "paper"


def test_field_help_keeps_each_fields_documentation(touch):
    rows = {name: (tp, help_) for name, tp, _, help_ in field_help(touch.TouchRecipeConfig)}
    assert rows["touch.batch_size"] == ("int", "minibatch N_b (paper)")
    assert "our choice" in rows["stage1.noise_sigma"][1] and rows["stage0.channels"][0] == "tuple[int, ...]"
    assert "reward" in rows and "stage2.sample_threshold" in rows


def test_the_laptop_budget_runs_p2_with_td3_at_its_learning_rates_and_p1_with_the_papers_ddpg(touch):
    p1, p2 = compose("touch", []), compose("touch", ["protocol=P2"])
    assert (p1.algorithm, p1.touch.train_episodes, p1.touch.ddpg.actor_lr, p1.touch.ddpg.tau) == ("ddpg", 600, 1e-4, 0.001)
    assert (p2.algorithm, p2.touch.train_episodes, p2.touch.ddpg.actor_lr, p2.touch.ddpg.tau) == ("td3", 6000, 1e-3, 0.005)
    # P2's cheaper updates, its averaged actor and its longer evaluations; P1 keeps the paper's update, its rates decayed as P2's
    assert (p2.touch.updates_per_frame, p2.touch.batch_size, p2.touch.num_envs) == (0.125, 128, 16)
    assert (p2.touch.ddpg.lr_final_share, p2.touch.ddpg.compile, p2.touch.policy_average) == (0.01, "true", 0.001)
    assert (p2.touch.eval_every_episodes, p2.touch.eval_episodes) == (100, 40)
    assert (p1.touch.updates_per_frame, p1.touch.batch_size, p1.touch.num_envs) == (1.0, 32, 4)
    assert (p1.touch.ddpg.lr_final_share, p1.touch.ddpg.compile, p1.touch.eval_episodes) == (0.01, "auto", 20)
    assert p1.touch.policy_average == 0.0
    assert p2.run_dir == "runs/touch/seed0/r_cam_P2_td3"  # the budget's own values: no tag
    ddpg = compose("touch", ["protocol=P2", "algorithm=ddpg"])  # DDPG keeps its own settings
    assert (ddpg.touch.algorithm, ddpg.touch.ddpg.actor_lr, ddpg.touch.ddpg.tau) == ("ddpg", 1e-4, 0.001)
    paper = compose("touch", ["protocol=P2", "budget=paper"])  # the paper's budget is the paper's setting
    assert (paper.algorithm, paper.touch.train_episodes, paper.touch.ddpg.actor_lr) == ("ddpg", 40_000, 1e-4)
    # a random ball (a target that moves between episodes) trains with P2's stage-3 setting in either protocol
    reference = dataclasses.asdict(p2.touch)
    for protocol in ("P1", "P2"):
        moving = compose("touch", ["ball=random", f"protocol={protocol}"])
        assert moving.touch.protocol == protocol
        differ = {k for k, v in dataclasses.asdict(moving.touch).items() if v != reference[k]}
        assert differ <= {"protocol", "ball", "out_dir", "eval_ball_positions"}, differ
        assert moving.touch.eval_ball_positions == 16  # the best policy picked on balls of its own
    assert p1.touch.eval_ball_positions == p2.touch.eval_ball_positions == 0  # a fixed ball: nothing to hold out
    assert compose("touch", ["ball=random", "budget=paper"]).algorithm == "ddpg"  # the paper's budget: the paper's


def test_a_push_in_p1_trains_with_td3_on_its_own_schedule(touch):
    push = compose("touch", ["touch.touch_event=push"])  # the setting of results/' push rows
    assert (push.algorithm, push.touch.train_episodes, push.touch.ddpg.actor_lr, push.touch.ddpg.tau) == ("td3", 3000, 1e-3, 0.005)
    assert (push.touch.updates_per_frame, push.touch.batch_size, push.touch.num_envs) == (0.25, 128, 16)
    assert (push.touch.ddpg.lr_final_share, push.touch.ddpg.compile, push.touch.policy_average) == (0.1, "true", 0.0)
    assert (push.touch.eval_every_episodes, push.touch.eval_episodes, push.touch.train_perturbation_deg) == (50, 20, 3.0)
    p2_push = compose("touch", ["touch.touch_event=push", "protocol=P2"])  # P2 keeps P2's setting
    assert (p2_push.touch.train_episodes, p2_push.touch.ddpg.lr_final_share, p2_push.touch.policy_average) == (6000, 0.01, 0.001)
    assert p2_push.touch.train_perturbation_deg == 0.0  # P2's initial joints are uniform already
    strict = compose("touch", ["touch.touch_event=strict"])  # a touch of another kind stays P1's paper DDPG
    assert (strict.algorithm, strict.touch.train_episodes, strict.touch.batch_size) == ("ddpg", 600, 32)
    assert strict.touch.train_perturbation_deg == 0.0  # the paper's exact P1 pose
    with pytest.raises(ConfigError, match="unknown touch.touch_event 'poke'; valid: 'palm', 'strict', 'push'"):
        compose("touch", ["touch.touch_event=poke"])


def _folders(overrides):
    cfg = compose("touch", ["out_dir=r", *overrides])
    return (cfg.run_dir, cfg.stage0.out, cfg.stage1.out_dir, cfg.stage2.out_dir)


def test_every_folder_tells_apart_the_settings_that_change_its_result(touch):
    plain = ("r/seed0/r_cam_P1_ddpg", "r/seed0/stages/autoencoder_64.pt", "r/seed0/stages/stage1",
             "r/seed0/stages/stage2")
    assert _folders([]) == plain
    assert _folders(["threads=2", "progress=false", "wandb_mode=disabled", "touch.train_episodes=600"]) == plain
    assert _folders(["budget=tiny"]) == ("r/seed0/r_cam_P1_ddpg_tiny", "r/seed0/stages/autoencoder_32_tiny.pt",
                                         "r/seed0/stages/stage1_tiny", "r/seed0/stages/stage2_tiny")
    run, *stages = _folders(["touch.batch_size=64"])  # a stage-3 setting: only stage 3's folder
    assert re.fullmatch(r"r/seed0/r_cam_P1_ddpg-[0-9a-f]{8}", run) and stages == list(plain[1:])
    assert _folders(["touch.batch_size=64", "budget=tiny"])[0] == "r/seed0/r_cam_P1_ddpg_tiny" + run[-9:]
    assert _folders(["touch.batch_size=48"])[0] != run
    tagged = _folders(["stage1.total_frames=48000"])  # stage 1 and what follows it, not stages 0 and 2
    assert tagged[0] != plain[0] and tagged[2] != plain[2] and (tagged[1], tagged[3]) == (plain[1], plain[3])
    # the paper's budget trains stage 0 for the stage's 50 constant epochs, the laptop's for 30 cosine ones:
    # two autoencoders, each in its own file
    paper = _folders(["budget=paper"])
    assert paper[1] == "r/seed0/stages/autoencoder_64_paper.pt" != plain[1]
    assert paper[0] == "r/seed0/r_cam_P1_ddpg_paper" and paper[2].endswith("stage1_paper")
    constant = _folders(["stage0.epochs=50", "stage0.lr=0.001", "stage0.lr_schedule=constant"])
    assert constant[1] != plain[1] and constant[3] == plain[3]  # stage 2 does not read stage 0


# -- Hydra's settings: folders, launchers ------------------------------------------------------------------------
def test_hydra_writes_into_the_run_folder_and_keeps_the_working_directory(touch):
    cfg = _hydra_cfg("touch", ["out_dir=runs/g", "seed=2", "reward=r_cart"])
    h = cfg.hydra
    assert h.job.chdir is False and h.job.name == "touch"
    assert h.run.dir == "runs/g/seed2/r_cart_P1_ddpg"  # at the defaults: no result tag
    assert (h.sweep.dir, h.sweep.subdir) == ("runs/g", "seed2/r_cart_P1_ddpg")  # multirun: the same folder


def test_the_default_launcher_is_local_processes_sized_to_the_machine(touch):
    launcher = _hydra_cfg("touch", [])["hydra"]["launcher"]
    assert launcher._target_.endswith("JoblibLauncher") and launcher.n_jobs == cpu_jobs(1) >= 1
    assert _hydra_cfg("touch", ["threads=2"])["hydra"]["launcher"].n_jobs == max(1, cpu_jobs(1) // 2)
    slurm = _hydra_cfg("touch", ["hydra/launcher=submitit_slurm", "hydra.launcher.partition=cpu"])["hydra"]["launcher"]
    assert slurm._target_.endswith("SlurmLauncher") and slurm.partition == "cpu"


@pytest.mark.parametrize("recipe", ["touch", "reproduce"])
def test_an_unknown_launcher_fails_with_hydras_error_naming_the_valid_ones(touch, recipe):
    _load(recipe)
    with pytest.raises(MissingConfigException) as err:
        _hydra_cfg(recipe, ["hydra/launcher=nope"])
    for name in ("basic", "joblib", "local", "submitit_local", "submitit_slurm"):
        assert f"\t{name}\n" in str(err.value), name


def test_command_line_errors_and_the_composed_config(tmp_path):
    """The real command line (one process per check): an unknown launcher, a bad value, --cfg job."""
    run = _cli("recipes/touch.py", "-m", "hydra/launcher=nope", "reward=r_cart", f"out_dir={tmp_path}")
    assert run.returncode != 0 and "Available options in 'hydra/launcher'" in run.stderr
    assert "submitit_slurm" in run.stderr and not any(tmp_path.iterdir())
    run = _cli("recipes/touch.py", "image_size=40", f"out_dir={tmp_path}")
    assert run.returncode == 1
    assert "touch: invalid configuration: image_size 40 must be a positive multiple of 16" in run.stderr
    assert not any(tmp_path.iterdir())  # validated before Hydra made the run folder: nothing left behind
    run = _cli("recipes/touch.py", "touch.batchsize=3")
    assert run.returncode == 1 and "Did you mean 'touch.batch_size'?" in run.stderr
    run = _cli("recipes/touch.py", "--cfg", "job", "--resolve", "reward=r_cart", "seed=3")
    assert run.returncode == 0, run.stderr
    assert "reward: r_cart" in run.stdout and "out_dir: runs/touch/seed3/r_cart_P1_ddpg" in run.stdout


# -- every recipe uses the one mechanism --------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["touch", "fixate_object", "fixate_hand", "pretrain_autoencoder",
                                  "random_touch_rate", "show_scene", "show_detection", "reproduce"])
def test_every_recipe_composes_and_validates_its_default_config(name):
    if name == "show_detection":
        pytest.importorskip("matplotlib")
    module = _load(name)
    cfg = compose(name, [])
    assert callable(module.cli) and type(cfg).__name__ != "DictConfig"


def test_single_stage_recipes_keep_their_flat_keys():
    _load("fixate_object")
    cfg = compose("fixate_object", ["total_frames=2400", "ae_epochs=3", "image_size=32"])
    assert (cfg.total_frames, cfg.stage0_config().epochs, cfg.stage0_config().image_size) == (2400, 3, 32)
    # the chain's one seed, as in touch.py (stage 0 alone defaults to another)
    assert compose("fixate_object", ["seed=4"]).stage0_config().seed == 4
    _load("pretrain_autoencoder")
    assert compose("pretrain_autoencoder", ["num_images=800"]).num_images == 800


# -- wandb: one grid grouped, each run named --------------------------------------------------------------------
def test_wandb_group_and_run_name_reach_the_trainer(touch, tmp_path, monkeypatch):
    import torchrl.record.loggers as loggers

    sys.path.insert(0, str(ROOT / "tests"))
    from toy_env import make_toy_trainer

    from stagewise_trl.trainer import TrainerConfig

    cfg = compose("touch", ["wandb_group=grid7", "seed=2", "protocol=P2", "wandb_project=proj", "wandb_entity=team"])
    for stage in (cfg.stage1, cfg.stage2, cfg.touch):
        assert stage.trainer_config().wandb_group == "grid7"
    made = {}

    class FakeWandb:
        def __init__(self, exp_name, **kwargs):
            made.update(kwargs, name=exp_name)

        def log_hparams(self, *_):
            pass

    monkeypatch.setattr(loggers, "WandbLogger", FakeWandb)
    tc = cfg.touch.trainer_config()
    trainer = make_toy_trainer(TrainerConfig(total_frames=100, frames_per_batch=50, init_random_frames=0,
                                             eval_every_frames=50, checkpoint_every_frames=100,
                                             log_every_frames=50, out_dir=str(tmp_path), exp_name=tc.exp_name,
                                             seed=tc.seed, wandb_group=tc.wandb_group, wandb_project=tc.wandb_project,
                                             wandb_entity=tc.wandb_entity, progress=False))
    trainer._open_loggers()
    assert made["name"] == "touch_r_cam_P2_td3/seed2" and made["group"] == "grid7" and made["offline"] is True
    assert (made["project"], made["entity"]) == ("proj", "team")
    assert made["save_dir"] == str(tmp_path)  # <run>/train/wandb/offline-run-*: `wandb sync` reads them


# -- parse_config stays for the library dataclasses (benchmarks, fuzz tests) ------------------------------------
def test_parse_config_still_reads_a_library_dataclass():
    cfg = parse_config(TouchConfig, ["--reward", "r_cart", "--ball_xy", "0.6", "0.1", "--train_episodes", "8"])
    assert (cfg.reward, cfg.ball_xy, cfg.train_episodes) == ("r_cart", (0.6, 0.1), 8)


def test_the_slurm_launcher_without_its_plugin_says_which_extra_to_install(monkeypatch):
    import importlib.util

    from stagewise_trl import hydra_config

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "hydra_plugins.hydra_submitit_launcher" else real(name, *a))
    with pytest.raises(SystemExit, match=r"hydra/launcher=submitit_slurm needs .* pip install -e \.\[sweep\]"):
        hydra_config._check_launcher(["seed=1", "hydra/launcher=submitit_slurm"])
    hydra_config._check_launcher(["hydra/launcher=local"])  # the project's own launcher needs nothing more
