"""OffPolicyTrainer: learning, evaluation/best policy, logging, resume after SIGKILL, bad input."""

import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import Compose, Transform
from toy_env import PointReachEnv, make_toy_models, make_toy_trainer

from stagewise_trl.artifacts import ArtifactError, load_artifact
from stagewise_trl.averaging import ParameterAverage
from stagewise_trl.config import ConfigError
from stagewise_trl.evaluation import EpisodeSuccess, TrainSuccessCounter
from stagewise_trl.exploration import make_exploration
from stagewise_trl.objectives.update import DDPGConfig, DDPGUpdate, NonFiniteError
from stagewise_trl.trainer import TrainerConfig, load_policy, make_replay_buffer

torch.set_num_threads(1)  # two threads spin-wait when other jobs share the 2 cores
HERE = Path(__file__).parent
ROOT = HERE.parent


def _config(tmp_path, **kw):
    base = dict(total_frames=1000, frames_per_batch=100, init_random_frames=200, eval_every_frames=500,
                eval_episodes=5, checkpoint_every_frames=500, log_every_frames=100, out_dir=str(tmp_path / "run"),
                wandb_mode="disabled", progress=False)
    base.update(kw)
    return TrainerConfig(**base)


def _random_success(episodes=200, seed=0):
    env = PointReachEnv()
    env.set_seed(seed)
    hits = 0
    for _ in range(episodes):
        roll = env.rollout(30, break_when_any_done=True)  # no policy: uniform random actions
        hits += bool(roll["next", "success"].any())
    return hits / episodes


def test_training_reaches_success_a_random_policy_does_not(tmp_path):
    torch.manual_seed(0)
    actor, critic = make_toy_models()
    cfg = _config(tmp_path, total_frames=3000, eval_every_frames=500, eval_episodes=20)
    counter = TrainSuccessCounter("success", window=20)
    trainer = make_toy_trainer(cfg, models=(actor, critic), on_batch=[counter])
    untrained = trainer.evaluate(episodes=20, seed=123)["success_rate"]
    summary = trainer.train()
    random_rate = _random_success()
    best = summary["best_score"]
    assert summary["score_name"] == "success_rate"
    assert summary["on_batch.0.TrainSuccessCounter"]["episodes"] == summary["episodes"]
    print(f"random={random_rate:.3f} untrained={untrained:.2f} best={best:.2f} history={summary['eval_history']}")
    assert random_rate < 0.15 and untrained < 0.2
    assert best >= 0.8
    assert summary["frames"] == 3000 and summary["updates"] == 3000 - 200 + 100
    # the best policy is its own artifact and reproduces its score
    payload = load_policy(tmp_path / "run" / "best_policy.pt", actor)
    assert payload["success_rate"] == best and payload["score_name"] == "success_rate"
    # CSV logs exist for the documented metrics
    scalars = tmp_path / "run" / "logs" / "ddpg" / "scalars"
    for name in ("eval/success_rate", "eval/best_success_rate", "eval/drop_from_best", "train/loss_value",
                 "time/frames_per_s", "train/success_rate_last20", "train/q_mean"):
        assert (scalars / f"{name}.csv").is_file(), name


def test_training_stops_at_total_episodes_and_evaluates_per_episode(tmp_path):
    cfg = _config(tmp_path, total_frames=100_000, total_episodes=12, eval_every_episodes=4, checkpoint_every_frames=10_000)
    trainer = make_toy_trainer(cfg)
    summary = trainer.train()
    per_batch = cfg.frames_per_batch  # at most this many episodes end within one batch
    assert 12 <= summary["episodes"] < 12 + per_batch and summary["frames"] < 100_000
    marks = [h["episodes"] for h in summary["eval_history"]]
    # on the schedule of every 4 episodes (not 500 frames): the i-th evaluation once 4 * i episodes have ended,
    # one per point of the schedule, even where a batch ends several episodes at once
    slots = [m // 4 for m in marks]
    assert len(marks) >= 3 and all(s >= i + 1 for i, s in enumerate(slots)), marks
    assert all(b > a for a, b in zip(slots, slots[1:])), marks
    # the final checkpoint holds the stop: the same command resumes to no further training
    again = make_toy_trainer(cfg).train()
    assert (again["frames"], again["episodes"]) == (summary["frames"], summary["episodes"])


def test_a_batch_passing_a_point_of_the_schedule_evaluates_once_and_keeps_the_schedule(tmp_path):
    trainer = make_toy_trainer(_config(tmp_path, total_episodes=40, eval_every_episodes=4))
    trainer.episodes, trainer.next_eval = 13, 8  # a batch ended episodes 8 to 13: the points 8 and 12 passed
    trainer._evaluate_if_due()
    assert len(trainer.eval_history) == 1 and trainer.next_eval == 16
    trainer._evaluate_if_due()  # nothing more is due before episode 16
    assert len(trainer.eval_history) == 1
    # the checkpoints keep their schedule by the same rule: a batch past two points saves once
    saved = []
    trainer.save_checkpoint = lambda: saved.append(trainer.frames)
    trainer.frames, trainer.next_checkpoint = 1300, 500  # checkpoint_every_frames=500: 500 and 1000 passed
    trainer._checkpoint_if_due(finished=False)
    trainer._checkpoint_if_due(finished=False)
    assert saved == [1300] and trainer.next_checkpoint == 1500


def test_collapse_is_logged_and_warned(tmp_path):
    trainer = make_toy_trainer(_config(tmp_path))
    trainer.best_score = 1.0  # as if an earlier evaluation had been perfect
    with pytest.warns(RuntimeWarning, match="collapsed"):
        metrics = trainer._run_eval()  # the untrained actor barely moves: ~0 success
    assert metrics["eval/drop_from_best"] >= 0.5 and metrics["eval/best_success_rate"] == 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a second collapsed evaluation warns no more: once per run
        trainer._run_eval()
    assert trainer.collapse_warned


def test_a_drop_within_the_evaluations_noise_is_no_collapse(tmp_path):
    trainer = make_toy_trainer(_config(tmp_path))
    trainer.evaluation.collapse_drop = 0.1
    trainer.best_score = 0.3  # 5 episodes at p = 0.3: two scores differ by up to ±0.58 (2 sd) by chance
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        metrics = trainer._run_eval()
    assert 0.1 <= metrics["eval/drop_from_best"] <= 0.3 and not trainer.collapse_warned


def test_the_best_policy_is_picked_on_the_mean_of_the_last_evaluations(tmp_path):
    trainer = make_toy_trainer(_config(tmp_path, best_window=3))
    trainer.eval_history = [{"success_rate": 1.0}, {"success_rate": 1.0}]  # two perfect evaluations before
    metrics = trainer._run_eval()  # the untrained actor: ~0 now
    mean = (2.0 + metrics["eval/success_rate"]) / 3
    assert metrics["eval/score"] == pytest.approx(mean) and trainer.best_score == pytest.approx(mean)
    assert trainer.eval_history[-1]["score"] == pytest.approx(mean)


class ScriptedScores:
    """An evaluation reading its scores off a list: the selection rule under test sees chosen values."""

    score_name, collapse_drop = "success_rate", 0.5

    def __init__(self, scores):
        self.scores = list(scores)

    def __call__(self, policy, *, episodes, seed):
        return {"success_rate": self.scores.pop(0)}


@pytest.mark.parametrize("pick, kept", [("latest", 4), ("window_best", 2)])
def test_a_window_whose_mean_rose_as_a_poor_evaluation_left_keeps_its_best_member(tmp_path, pick, kept):
    # evaluations 0.0 0.0 0.8 0.7 0.1: the mean of 3 peaks at the last one (0.533), as a 0.0 leaves the window;
    # latest keeps the policy that just read 0.1, window_best the one that read 0.8
    trainer = make_toy_trainer(_config(tmp_path, best_window=3, best_pick=pick),
                               evaluation=ScriptedScores([0.0, 0.0, 0.8, 0.7, 0.1]))
    marker = next(trainer.actor.parameters())
    for i in range(5):
        with torch.no_grad():
            marker.fill_(float(i))  # each evaluation sees a policy of its own
        trainer.frames = 100 * (i + 1)
        trainer._run_eval()
        if i == 3 and pick == "window_best":  # a resumed run keeps the window's policies
            trainer.save_checkpoint()
            trainer.window_policies = []
            trainer.load_checkpoint()
    assert trainer.best_score == pytest.approx(1.6 / 3)
    best = load_policy(tmp_path / "run" / "best_policy.pt", trainer.actor)
    assert float(marker.detach().flatten()[0]) == float(kept) and best["frames"] == 100 * (kept + 1)
    with pytest.raises(ConfigError, match="best_pick"):
        _config(tmp_path, best_pick="first")


def test_no_evaluation_runs_before_eval_after_frames(tmp_path):
    cfg = _config(tmp_path, total_frames=1000, eval_every_frames=200, eval_after_frames=500, eval_episodes=2)
    summary = make_toy_trainer(cfg).train()
    # on the eval_every_frames schedule, from its first point at or after 500 frames
    assert [h["frames"] for h in summary["eval_history"]] == [600, 800, 1000]
    assert [h["frames"] for h in make_toy_trainer(_config(tmp_path / "all", eval_every_frames=200, eval_episodes=2)
                                                  ).train()["eval_history"]] == [200, 400, 600, 800, 1000]
    with pytest.raises(ConfigError, match=r"eval_after_frames=2000 must lie in \[0, total_frames=1000\]"):
        _config(tmp_path, eval_after_frames=2000)


def test_callbacks_replay_transform_and_wandb_offline(tmp_path):
    seen = []

    class ZeroReward(Transform):
        def forward(self, td: TensorDictBase) -> TensorDictBase:
            td["next", "reward"] = torch.zeros_like(td["next", "reward"])
            return td

    def on_batch(data):
        seen.append(data.batch_size.numel())
        return {"custom_metric": 1.5}

    cfg = _config(tmp_path, total_frames=400, eval_every_frames=400, wandb_mode="offline")
    trainer = make_toy_trainer(cfg, on_batch=[on_batch], replay_buffer=make_replay_buffer(1000, transform=ZeroReward()))
    trainer.train()
    assert seen == [100] * 4
    assert torch.all(trainer.replay.sample(32)["next", "reward"] == 0)
    assert (tmp_path / "run" / "logs" / "ddpg" / "scalars" / "train" / "custom_metric.csv").is_file()
    assert list((tmp_path / "run" / "wandb").glob("offline-run-*"))


def _checkpoint_frames(path):
    try:
        return load_artifact(path, kind="checkpoint")["payload"]["frames"]
    except ArtifactError:
        return None


def test_resume_after_sigkill_ends_with_same_total_frames(tmp_path):
    out = tmp_path / "run"
    args = ["--total_frames", "3000", "--frames_per_batch", "100", "--init_random_frames", "200",
            "--checkpoint_every_frames", "500", "--eval_every_frames", "1000", "--eval_episodes", "2",
            "--wandb_mode", "disabled", "--progress", "false", "--out_dir", str(out)]
    cmd = [sys.executable, str(HERE / "resume_run.py"), *args]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    ckpt = out / "checkpoint.pt"
    deadline = time.time() + 120
    killed_at = None
    while time.time() < deadline and proc.poll() is None:
        frames = _checkpoint_frames(ckpt) if ckpt.exists() else None
        if frames is not None and frames >= 1000:
            proc.send_signal(signal.SIGKILL)
            killed_at = frames
            break
        time.sleep(0.2)
    proc.wait(timeout=30)
    assert killed_at is not None and proc.returncode == -signal.SIGKILL, proc.stdout.read().decode()[-2000:]
    assert not (out / "summary.json").exists()
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    line = [ln for ln in done.stdout.splitlines() if ln.startswith("DONE")][-1]
    frames, updates, resumed_from = line.split()[1:]
    assert int(frames) == 3000
    assert int(resumed_from) >= killed_at and int(resumed_from) < 3000
    assert int(updates) == 3000 - 200 + 100  # no update lost or repeated across the restart
    assert _checkpoint_frames(ckpt) == 3000


def test_nan_in_sampled_batch_stops_with_clear_error_and_keeps_checkpoint(tmp_path):
    cfg = _config(tmp_path, total_frames=1000, checkpoint_every_frames=100, init_random_frames=200)
    trainer = make_toy_trainer(cfg, lambda: PointReachEnv(nan_reward_after=300))
    with pytest.raises(NonFiniteError, match=r"sampled batch at update \d+ \(frame 400\).*'next', 'reward'"):
        trainer.train()
    saved = load_artifact(tmp_path / "run" / "checkpoint.pt", kind="checkpoint")["payload"]
    assert saved["frames"] == 300
    assert all(torch.isfinite(v).all() for v in saved["update"]["loss"].values() if v.is_floating_point())


def test_sampled_minibatches_are_cut_to_what_the_update_reads(tmp_path):
    from tensordict import TensorDict

    from stagewise_trl.replay import sample_minibatches

    rows = TensorDict({"obs": torch.randn(64, 3), "unread": torch.full((64, 2), float("nan")),
                       "next": {"obs": torch.randn(64, 3), "reward": torch.randn(64, 1)}}, [64])
    replay = make_replay_buffer(64)
    replay.extend(rows)
    kw = dict(first_update=0, frame=64, checkpoint=tmp_path / "ckpt.pt")
    batches = sample_minibatches(replay, 3, 8, keys=["obs", ("next", "reward"), "absent"], **kw)
    assert len(batches) == 3 and all(b.batch_size == torch.Size([8]) for b in batches)
    assert set(batches[0].keys(True, True)) == {"obs", ("next", "reward")}  # an absent key is no error
    with pytest.raises(NonFiniteError, match="'unread'"):  # without keys every entry is sampled and checked
        sample_minibatches(replay, 3, 8, **kw)

    # the trainer hands the update only the loss's entries (TorchRL's LossModule.in_keys)
    torch.manual_seed(0)
    trainer = make_toy_trainer(_config(tmp_path, total_frames=400, init_random_frames=200))
    seen, sample = [], trainer._sample_batches

    def recorded(n):
        batches = sample(n)
        seen.extend(set(b.keys(True, True)) for b in batches)
        return batches

    trainer._sample_batches = recorded
    trainer.train()
    stored = set(trainer.replay.sample(4).keys(True, True)) - {"index"}
    read = stored & set(trainer.update.in_keys)
    assert stored == read == seen[0] and all(keys == read for keys in seen)  # only what the update reads is stored

    # a replay transform may read any entry: then every entry is stored, and the update still gets its own
    torch.manual_seed(0)
    with_transform = make_toy_trainer(_config(tmp_path / "t", total_frames=400, init_random_frames=200),
                                      replay_buffer=make_replay_buffer(1000, transform=Compose()))
    with_transform.replay.append_transform(lambda td: td)
    with_transform.train()
    assert {"success", ("next", "success")} <= set(with_transform.replay.sample(4).keys(True, True))
    cut, whole = trainer.actor.state_dict(), with_transform.actor.state_dict()
    assert all(torch.equal(cut[k], whole[k]) for k in cut)  # the same training, to the bit

    # a buffer resumed from a checkpoint that stored every entry: the new rows' read entries are whole
    resumed = make_toy_trainer(_config(tmp_path / "r", total_frames=400, init_random_frames=200))
    resumed.replay.extend(PointReachEnv().rollout(50, break_when_any_done=False))
    resumed.train()
    assert len(resumed.replay) == 450 and resumed.update.count > 0
    new_rows = resumed.replay[50:450]
    assert all(bool(torch.isfinite(new_rows.get(k)).all()) for k in read if new_rows.get(k).is_floating_point())


def test_nan_loss_stops_before_the_optimizer_step(tmp_path):
    actor, critic = make_toy_models()
    trainer = make_toy_trainer(_config(tmp_path), models=(actor, critic))
    env = PointReachEnv()
    batch = env.rollout(40, break_when_any_done=False)
    with torch.no_grad():
        critic.module.net[0].weight[0, 0] = float("nan")
    before = actor.module.net[0].weight.detach().clone()
    with pytest.raises(NonFiniteError, match="non-finite loss"):
        trainer.update(batch, frame=7)
    assert torch.equal(before, actor.module.net[0].weight)
    assert isinstance(trainer.update, DDPGUpdate)


def test_checkpoint_from_another_configuration_is_refused(tmp_path):
    small = dict(total_frames=200, init_random_frames=100, checkpoint_every_frames=100, eval_every_frames=100,
                 eval_episodes=1)
    make_toy_trainer(_config(tmp_path, **small)).train()
    other = make_toy_trainer(_config(tmp_path, **small, batch_size=64))
    with pytest.raises(ArtifactError, match=r"another configuration.*trainer.batch_size: saved=32 current=64"):
        other.train()
    # the update's hyperparameters are part of the configuration too
    other_lr = make_toy_trainer(_config(tmp_path, **small), ddpg=DDPGConfig(tau=0.005, actor_lr=2e-3, critic_lr=1e-3))
    with pytest.raises(ArtifactError, match=r"update.actor_lr: saved=0.001 current=0.002"):
        other_lr.train()
    # cosmetic fields (progress bar, wandb mode) may change on resume
    same = make_toy_trainer(_config(tmp_path, **small, progress=True))
    assert same.train()["resumed_from"] == 200


def test_the_parameter_average_moves_by_its_rate_per_update():
    source = torch.nn.Linear(2, 1)
    average = ParameterAverage(source, 0.1)
    start = average.module.weight.clone()
    with torch.no_grad():
        source.weight.add_(1.0)                          # the source jumps; the average follows geometrically
    average.update(3)
    expected = source.weight + (1 - 0.1) ** 3 * (start - source.weight)
    torch.testing.assert_close(average.module.weight, expected)
    assert not average.module.weight.requires_grad and average.updates == 3
    with pytest.raises(ValueError, match=r"policy_average must be a finite number > 0 and < 1.*got 1.0"):
        ParameterAverage(source, 1.0)


def test_a_run_with_a_policy_average_evaluates_keeps_and_resumes_the_average(tmp_path):
    cfg = _config(tmp_path, policy_average=0.02)
    trainer = make_toy_trainer(cfg)
    summary = trainer.train()
    averaged, online = trainer.kept_actor.state_dict(), trainer.actor.state_dict()
    assert trainer.kept_actor is not trainer.actor and summary["policy_average"]["updates"] == summary["updates"]
    assert any(not torch.equal(averaged[k], online[k]) for k in online.keys())
    last = load_artifact(tmp_path / "run" / "last_policy.pt", kind="policy")["payload"]["actor"]
    assert all(torch.equal(last[k], averaged[k]) for k in averaged.keys())     # the average is the last policy
    seed = 99
    on_average = trainer.evaluation(trainer.kept_actor, episodes=5, seed=seed)["success_rate"]
    assert trainer.evaluate(episodes=5, seed=seed)["success_rate"] == on_average
    trainer.close()
    resumed = make_toy_trainer(_config(tmp_path, policy_average=0.02))
    resumed.load_checkpoint()
    assert all(torch.equal(resumed.kept_actor.state_dict()[k], averaged[k]) for k in averaged.keys())
    with pytest.raises(ConfigError, match=r"policy_average must lie in \[0, 1\), got 1.5"):
        _config(tmp_path, policy_average=1.5)


def test_config_errors_fail_at_start(tmp_path):
    with pytest.raises(ConfigError, match="multiple of frames_per_batch"):
        _config(tmp_path, total_frames=1050)
    with pytest.raises(ConfigError, match="wandb_mode"):
        _config(tmp_path, wandb_mode="cloud")
    with pytest.raises(ConfigError, match="unknown loss_function 'huber'"):
        DDPGConfig(loss_function="huber")
    with pytest.raises(ConfigError, match="noise sigma has 3 values, the action has 2 dims"):
        make_exploration(PointReachEnv().action_spec, (0.1, 0.1, 0.1))
    with pytest.raises(ValueError, match="collapse_drop"):
        EpisodeSuccess(lambda: PointReachEnv(), collapse_drop=0.0)


def test_train_finishes_its_wandb_run_unless_asked_to_keep_it(tmp_path):
    # a wandb run left open would take the process's next run's logs
    trainer = make_toy_trainer(_config(tmp_path, total_frames=200, eval_every_frames=200, wandb_mode="offline"))
    trainer.train()
    assert trainer.loggers.loggers == []
    kept = make_toy_trainer(_config(tmp_path / "kept", total_frames=200, eval_every_frames=200, wandb_mode="offline"))
    kept.train(keep_loggers_open=True)
    assert kept.loggers.loggers  # the caller logs its results, then close() finishes the run
    kept.close()
    assert kept.loggers.loggers == []
