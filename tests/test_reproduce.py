"""recipes/reproduce.py: the paper's grid as touch.py multiruns over a shared stage cache, and its table."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from recipe_loader import load_recipe

from stagewise_trl import report
from stagewise_trl.config import ConfigError
from stagewise_trl.hydra_config import compose

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def reproduce():
    return load_recipe("reproduce")


def test_the_grid_is_every_reward_protocol_and_seed_with_sparse_once(reproduce):
    cfg = compose("reproduce", ["name=g1"])
    assert cfg.out_dir == "runs/g1"
    sweeps = reproduce.sweeps(cfg)
    assert sweeps == [
        ["out_dir=runs/g1", "budget=laptop", "wandb_group=g1", "reward=r_cam,r_cart,r_cam_oracle",
         "protocol=P1,P2", "seed=0,1,2"],
        ["out_dir=runs/g1", "budget=laptop", "wandb_group=g1", "reward=r_sparsePen",
         "protocol=P1,P2", "seed=0"],
        ["out_dir=runs/g1", "budget=laptop", "wandb_group=g1", "touch.touch_event=push",  # the second task
         "reward=r_cam,r_cart,r_cam_oracle,r_sparsePen", "protocol=P1", "seed=0,1,2"]]
    jobs = reproduce.jobs(cfg)
    assert len(jobs) == 3 * 2 * 3 + 2 + 4 * 3 and len({tuple(j) for j in jobs}) == len(jobs)
    every = reproduce.validate_jobs(cfg)  # every job's touch.py config, validated before any run
    assert len({r.run_dir for r in every}) == len(every)  # the push runs in folders of their own
    pushes = [r for r in every if r.touch.touch_event == "push"]
    assert len(pushes) == 12 and {(r.protocol, r.algorithm, r.touch.train_episodes) for r in pushes} == {("P1", "td3", 3000)}
    runs = [r for r in every if r.touch.touch_event == "palm"]
    dirs = sorted(r.run_dir for r in runs)
    assert "runs/g1/seed0/r_sparsePen_P2_td3" in dirs and "runs/g1/seed1/r_sparsePen_P1_ddpg" not in dirs
    # no algorithm given: each protocol's is the budget's (laptop: DDPG in P1, TD3 in P2); one given: every run's
    assert {(r.protocol, r.algorithm) for r in runs} == {("P1", "ddpg"), ("P2", "td3")}
    assert {r.algorithm for r in reproduce.validate_jobs(compose("reproduce", ["algorithm=ddpg", "events=[]"]))} == {"ddpg"}
    assert {r.stages_dir for r in runs if r.seed == 2} == {"runs/g1/seed2/stages"}  # one cache per seed
    assert all(r.wandb_group == "g1" and r.touch.wandb_group == "g1" for r in runs)
    cmds = reproduce.multirun_commands(cfg, ["hydra/launcher=submitit_slurm", "hydra.launcher.partition=cpu"])
    assert all(c[1:3] == [str(ROOT / "recipes" / "touch.py"), "-m"] and c[-1] == "hydra.launcher.partition=cpu"
               for c in cmds)


@pytest.mark.parametrize("overrides, message", [
    (["rewards=[r_dense]"], "unknown reward 'r_dense'"),
    (["protocols=[P3]"], "unknown protocol 'P3'"),
    (["seeds=[0,0]"], "seeds holds a value twice"),
    (["rewards=[]", "sparse_seeds=[]"], "nothing to run"),
    (["name=a/b"], "must be a non-empty word"),
    (["events=[palm]"], "unknown event 'palm'; valid: 'strict', 'push'"),
])
def test_a_bad_grid_fails_at_start_up(reproduce, overrides, message):
    with pytest.raises(ConfigError, match=message):
        compose("reproduce", overrides)


def test_a_bad_touch_override_fails_before_any_run(reproduce):
    cfg = compose("reproduce", ['overrides=["touch.batch_size=0"]'])
    with pytest.raises(ConfigError, match="batch_size must be > 0"):
        reproduce.validate_jobs(cfg)


def _fake_run(out: Path, reward: str, protocol: str, seed: int, success: float, built: bool,
              event: str | None = None, algorithm: str = "ddpg", episodes: int = 20, stage0_epochs: int = 40) -> None:
    """A stage-3 run's results.json and the touch recipe's summary.json, as touch.py writes them."""
    run = out / f"seed{seed}" / f"{reward}_{protocol}_{algorithm}{'-' + event if event else ''}"
    run.mkdir(parents=True)
    test = ({"exact": {"success_rate": success, "episodes": 300, "palm_facing_share": 0.9,
                       "other_link_contact_rate": 0.1},
             "perturbed": {"success_rate": success / 2, "episodes": 300, "palm_facing_share": float("nan"),
                           "other_link_contact_rate": 0.0}} if protocol == "P1" else
            {"random_initial": {"success_rate": success, "episodes": 1000, "palm_facing_share": 0.8,
                                "other_link_contact_rate": 0.2}})
    curve = [min(1.0, success * i / 20) for i in range(1, 21 + seed)]
    (run / "results.json").write_text(json.dumps({
        "reward": reward, "protocol": protocol, "algorithm": algorithm, "seed": seed, "train_episodes": episodes,
        "frames": 2000, "wall_s": 60.0 + seed, "test": {"last": test, "best": test},
        "random_policy_touch_rate": 0.03, "train_curve": curve, "eval_history": [],
        **({"touch_event": event} if event else {})}))
    stages = {"3": {}}
    if reward == "r_cam":
        stages.update({k: {"reused": not built, "wall_s": 100.0} for k in ("0", "1", "2")})
        stages["q_fix"] = {"error_deg": 0.1 + seed / 100 + (1 if event else 0), "policy": {"error_deg": 3.0 + seed}}
    (run / "summary.json").write_text(json.dumps({
        "config": {"reward": reward, "seed": seed, "q_fix_servo": 3, "image_size": 64, "stage0": {"num_images": 2400, "epochs": stage0_epochs},
                   "stage1": {"total_frames": 24000}, "stage2": {"total_frames": 24000}},
        "machine": {"cpu": "Test CPU", "cores": 2, "gpu": "none", "platform": "Linux", "python": "3.11",
                    "torch": "2.13.0"},
        "stages": stages, "wall_s": 400.0}))


def test_aggregation_writes_the_table_the_summary_and_the_curves(reproduce, tmp_path):
    grid = tmp_path / "grid"
    for protocol in ("P1", "P2"):
        for seed in (0, 1, 2):
            # P2's r_cam with TD3 alone (the laptop budget's): its runs keep the reward's key
            _fake_run(grid, "r_cam", protocol, seed, 0.95 if seed == 1 else 0.9, built=protocol == "P1",
                      algorithm="td3" if protocol == "P2" else "ddpg")
            _fake_run(grid, "r_cart", protocol, seed, 1.0, built=False)
        _fake_run(grid, "r_sparsePen", protocol, 0, 0.0, built=False)
    _fake_run(grid, "r_cart", "P2", 0, 0.5, built=False, algorithm="td3")  # beside DDPG's r_cart: kept apart
    for seed in (0, 1):  # another terminal event's runs in the same folder: summarised apart, never mixed in
        _fake_run(grid, "r_cam", "P1", seed, 0.5, built=False, event="push")
    _fake_run(grid, "r_sparsePen", "P1", 0, 0.0, built=False, event="push")
    # a push run copied in from elsewhere, read first, on other stages: the budget line keeps the table's
    _fake_run(grid / "a_copied", "r_cam", "P1", 0, 0.5, built=False, event="push", stage0_epochs=50)
    (grid / "seed0" / "stages").mkdir()
    (grid / "seed0" / "stages" / "results.json").write_text("{}")  # not a stage-3 result: skipped
    paper = tmp_path / "paper"  # a second grid in the paper's setting: shown beside this one
    _fake_run(paper, "r_cart", "P2", 0, 0.96, built=False)
    _fake_run(paper, "r_cam", "P2", 0, 0.9, built=False, episodes=30)
    _fake_run(paper, "r_cam", "P2", 1, 0.9, built=False, episodes=25)  # seeds of different lengths: a range
    (paper / "seed0" / "r_cart_P2_ddpg" / "test_video.mp4").write_bytes(b"mp4")
    (grid / "seed0" / "r_cam_P1_ddpg-push" / "test_video.mp4").write_bytes(b"push")
    paper_p1 = tmp_path / "paper_p1"  # the paper setting's P1 runs in a folder of their own: joined by ':'
    _fake_run(paper_p1, "r_cam", "P1", 0, 1.0, built=False)
    out = tmp_path / "results"
    cfg = compose("reproduce", ["name=g", f"out_dir={grid}", f"results_dir={out}", "run=false",
                                f"paper_setting_dir={paper}:{paper_p1}"])
    summary = reproduce.main(cfg, launcher=[], command="python recipes/reproduce.py name=g")
    written = json.loads((out / "summary.json").read_text())
    assert written == json.loads(json.dumps(summary, default=str).replace("NaN", "null"))
    assert set(written) == {"P1", "P2", "push", "paper_setting"} and set(written["P1"]) == {"cam", "cart", "sparse_pen"}
    assert written["paper_setting"]["P2"]["cart"]["test_success"] == [0.96]
    assert written["paper_setting"]["P1"]["cam"]["test_success"] == [1.0]
    with pytest.raises(FileNotFoundError, match="paper_setting_dir .*no finished touch run"):
        report.aggregate(grid, tmp_path / "r2", paper_setting_dir=tmp_path / "empty")
    with pytest.raises(FileNotFoundError, match=f"paper_setting_dir {tmp_path / 'empty'}: no finished"):
        report.aggregate(grid, tmp_path / "r2", paper_setting_dir=[paper, tmp_path / "empty"])
    push = written["push"]["P1"]  # the push experiment's schema: cam, cart, sparse
    assert set(written["push"]) == {"P1"} and set(push) == {"cam", "sparse"}
    assert push["cam"]["test_success"] == [0.5, 0.5, 0.5] and push["cam"]["test_success_perturbed"] == [0.25] * 3
    assert push["sparse"]["test_success"] == [0.0] and push["cam"]["episodes"] == 20
    cam = written["P1"]["cam"]
    assert cam["test_success"] == [0.9, 0.95, 0.9] and cam["seeds"] == [0, 1, 2] and cam["episodes"] == 20
    assert cam["wall_s"] == [60.0, 61.0, 62.0] and cam["stages_wall_s"] == [300.0] * 3
    assert cam["palm_facing_share"] == [0.9] * 3 and cam["test_success_perturbed"] == [0.45, 0.475, 0.45]
    assert written["P2"]["cam"]["stages_wall_s"] == [None] * 3  # P1's runs built the stages, P2's reused them
    assert written["P1"]["sparse_pen"]["test_success"] == [0.0] and written["P2"]["cart"]["test_episodes"] == 1000
    assert set(written["P2"]) == {"cam", "cart", "cart_td3", "sparse_pen"} and written["P2"]["cam"]["algorithm"] == "td3"
    assert written["P2"]["cart"]["test_success"] == [1.0] * 3 and written["P2"]["cart_td3"]["test_success"] == [0.5]
    readme = (out / "README.md").read_text()
    for text in ("94.9 %", "95.4 %", "100 %", "≈ 0", "python recipes/reproduce.py name=g", "| P2 | ddpg, td3 | ddpg | 20 | 40000 |",
                 "| `r_cart` (td3) | not run |  | — | 50.0 ± 0.0 % | 50 | — |",
                 "| `r_cart` | P2 | paper setting (ddpg) | 20 | 96.0 ± 0.0 % | 96 | 96 | 80.0 % | — | 50.0 min | 95.4 % |",
                 "- [paper_setting_P2_cart_seed0.mp4](videos/paper_setting_P2_cart_seed0.mp4)",
                 "| `r_cart` | P2 | ours (ddpg) | 20 | 100.0 ± 0.0 % | 100, 100, 100 | 100, 100, 100 |",
                 "| `r_cam` | P2 | paper setting (ddpg) | 25–30 | 90.0 ± 0.0 % | 90, 90 | 90, 90 |",
                 "Test CPU, 2 cores", "| `r_cam` | 91.7 ± 2.9 % | 90, 95, 90 | 91.7 ± 2.9 % | 90, 95, 90 |", "wandb sync", "`r_sparsePen`", "91.7 ± 2.9 %",
                 "## Another terminal event: `touch_event=push`", "| `r_cam` | P1 | ddpg | 50.0 ± 0.0 % | 50, 50, 50 | 50, 50, 50 | 25.0 % | 20 |",
                 "stage 0 2400 renders, 40 epoch(s)",
                 "q_fix (stage 1's gaze at the ball), seeds 0, 1, 2: 0.10, 0.11, 0.12° off the analytic fixation, after "
                 "3 detector-servo iterations (`q_fix_servo`; the policy's own gaze: 3.00, 4.00, 5.00°)."):
        assert text in readme, text
    assert "× P1/P2 × 3 seeds" in readme
    p2_only = tmp_path / "p2_only"  # a grid of one protocol projects the paper's budget of that protocol only
    _fake_run(p2_only, "r_cart", "P2", 0, 1.0, built=False)
    report.aggregate(p2_only, tmp_path / "p2_results")
    assert "× P2 × 3 seeds" in (tmp_path / "p2_results" / "README.md").read_text()
    if importlib.util.find_spec("matplotlib") is not None:
        assert (out / "curves_P1.png").stat().st_size > 1000 and (out / "curves_P2.png").is_file()
        assert "![curves_P1](curves_P1.png)" in readme
        assert (out / "paper_setting_curves_P2.png").is_file() and (out / "paper_setting_curves_P1.png").is_file()
        assert (out / "push_curves_P1.png").is_file() and "![push_curves_P1](push_curves_P1.png)" in readme
    assert (out / "videos" / "paper_setting_P2_cart_seed0.mp4").read_bytes() == b"mp4"
    # the push's video: its own run's (the first seed), never the touch run's of that seed and reward
    assert (out / "videos" / "push_P1_cam_seed0.mp4").read_bytes() == b"push"
    assert "- [push_P1_cam_seed0.mp4](videos/push_P1_cam_seed0.mp4)" in readme


def test_a_tiny_grid_shares_one_stage_cache_and_is_aggregated(tmp_path):
    """CI's grid: a two-job multirun (r_cam in P1 and P2, seed 0) over one empty stage cache, then the table."""
    path = os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "PYTHONPATH": path, "OMP_NUM_THREADS": "1"}
    grid, results = tmp_path / "grid", tmp_path / "results"
    t0 = time.perf_counter()
    run = subprocess.run([sys.executable, "recipes/reproduce.py", "budget=tiny", "name=ci", f"out_dir={grid}",
                          f"results_dir={results}", "rewards=[r_cam]", "protocols=[P1,P2]", "seeds=[0]",
                          "sparse_seeds=[]", "events=[]", "hydra.launcher.n_jobs=2"],
                         capture_output=True, text=True, timeout=900, env=env, cwd=ROOT)
    wall = time.perf_counter() - t0
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-5000:]
    assert "python recipes/touch.py -m" in run.stdout and "hydra.launcher.n_jobs=2" in run.stdout
    summaries = [json.loads((grid / "seed0" / f"r_cam_{p}_ddpg_tiny" / "summary.json").read_text()) for p in ("P1", "P2")]
    # two jobs at once: each chain keeps to one core (no stage 0 on every core, no stage 2 in a second process)
    assert all(s["config"]["stage0"]["threads"] == 1 and not s["config"]["stage2_beside"] for s in summaries)
    for k in ("0", "1", "2"):  # one run trained each stage, the other waited for it and reused it
        assert sorted(s["stages"][k]["reused"] for s in summaries) == [False, True], k
    stages = grid / "seed0" / "stages"
    assert sorted(p.name for p in stages.glob("**/*.pt") if p.parent.name != "train") == [
        "autoencoder_32_tiny.pt", "hand_fixation.pt", "object_fixation.pt"]
    for p in ("P1", "P2"):
        run_dir = grid / "seed0" / f"r_cam_{p}_ddpg_tiny"
        assert (run_dir / ".hydra" / "config.yaml").is_file() and (run_dir / "results.json").is_file()
    summary = json.loads((results / "summary.json").read_text())
    assert set(summary) == {"P1", "P2"} and all(set(summary[p]) == {"cam"} for p in summary)
    assert len(summary["P1"]["cam"]["test_success"]) == 1 and summary["P2"]["cam"]["episodes"] >= 4
    assert "budget=tiny" in (results / "README.md").read_text()
    print(f"tiny grid: {wall:.0f} s")


def test_no_recipe_imports_another_recipe():
    """Reporting and the chain's config live in the package: a recipe is a command line over it."""
    recipes = sorted((ROOT / "recipes").glob("*.py"))
    names = {p.stem for p in recipes}
    for path in recipes:
        text = path.read_text()
        assert "spec_from_file_location" not in text, f"{path.name} loads a file as a module"
        imported = {line.split()[1].split(".")[0] for line in text.splitlines()
                    if line.startswith(("import ", "from "))}
        assert not imported & names, f"{path.name} imports the recipe(s) {imported & names}"


def test_the_chain_config_composes_from_the_package_alone():
    code = ("from stagewise_trl.stages.chain import register_touch_recipe\n"
            "from stagewise_trl.hydra_config import compose\n"
            "register_touch_recipe()\n"
            "cfg = compose('touch', ['budget=tiny', 'seed=3'])\n"
            "print(cfg.stage1.total_frames, cfg.touch.seed, cfg.run_dir)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["240", "3", "runs/touch/seed3/r_cam_P1_ddpg_tiny"]


def test_the_recorded_commit_says_when_the_checkout_differs_from_it(tmp_path):
    def git(*args):
        subprocess.run(["git", "-c", "user.email=t@t", "-c", "user.name=t", *args], cwd=tmp_path, check=True,
                       capture_output=True)

    git("init", "-q")
    (tmp_path / "code.py").write_text("a = 1\n")
    git("add", "code.py")
    git("commit", "-q", "-m", "first")
    clean = report.git_commit(tmp_path)
    assert len(clean) >= 7 and not clean.endswith("-dirty")
    (tmp_path / "notes.txt").write_text("untracked: not part of any run\n")
    assert report.git_commit(tmp_path) == clean
    (tmp_path / "code.py").write_text("a = 2\n")
    assert report.git_commit(tmp_path) == clean + "-dirty"
    assert report.git_commit(tmp_path / "no_such_folder") == "unknown"
