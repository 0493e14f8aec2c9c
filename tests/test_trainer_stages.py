"""One trainer for every stage and algorithm: a 3-D camera stage, the 7-D touch stage, an injected TD3."""

import pytest
import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.transforms import Transform
from torchrl.objectives import SoftUpdate, TD3Loss
from toy_env import PointReachEnv, make_toy_models

from stagewise_trl.evaluation import EpisodeSuccess, FixationError, TrainSuccessCounter
from stagewise_trl.exploration import make_exploration
from stagewise_trl.models import make_fixation_actor_critic, make_touch_actor, make_touch_critic
from stagewise_trl.objectives.update import make_ddpg_update
from stagewise_trl.tasks import make_env
from stagewise_trl.trainer import OffPolicyTrainer, TrainerConfig, make_replay_buffer
from stagewise_trl.transforms import DifferenceDetector, FixationReward

torch.set_num_threads(1)


def _cfg(tmp_path, **kw):
    base = dict(total_frames=200, frames_per_batch=50, init_random_frames=50, eval_every_frames=100,
                eval_episodes=2, checkpoint_every_frames=100, log_every_frames=50, out_dir=str(tmp_path / "run"),
                wandb_mode="disabled", progress=False)
    base.update(kw)
    return TrainerConfig(**base)


def test_a_camera_action_stage_trains_through_the_trainer(tmp_path):
    size = 32

    def env_fn():
        return TransformedEnv(make_env("hand_fixation", image_size=size, episode_length=10, seed=3),
                              Compose(DifferenceDetector(), FixationReward(size, target="hand")))

    spec = env_fn().action_spec
    assert spec.shape[-1] == 3
    actor, critic = make_fixation_actor_critic(spec, image_size=(size, size))
    evaluation = FixationError(lambda: make_env("hand_fixation", image_size=size, episode_length=10, seed=99),
                               target="hand", max_steps=10)
    trainer = OffPolicyTrainer(_cfg(tmp_path), env_fn, actor, make_ddpg_update(actor, critic, spec),
                               exploration=make_exploration(spec, 0.05), replay_buffer=make_replay_buffer(500),
                               evaluation=evaluation)
    summary = trainer.train()
    trainer.close()
    assert summary["frames"] == 200 and summary["updates"] == 200  # updates from the first batch on
    assert summary["score_name"] == "neg_fixation_error_px" and summary["best_score"] <= 0
    last = summary["eval_history"][-1]
    assert 0 <= last["final_median_px_left"] and 0 <= last["within_2px_both"] <= 1
    assert (tmp_path / "run" / "best_policy.pt").is_file()


class _PalmDistance(Transform):
    # a test-local reward; the method's touch rewards are transforms of their own
    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        priv = next_tensordict["privileged"]
        dist = torch.linalg.norm(priv["palm_pos"] - priv["object_pos"], dim=-1, keepdim=True)
        next_tensordict.set("reward", -dist + next_tensordict["palm_touch"].float())
        return next_tensordict


def test_the_touch_stage_trains_through_the_same_trainer(tmp_path):
    def env_fn():
        return TransformedEnv(make_env("touch", num_envs=2, seed=0), _PalmDistance())

    spec = make_env("touch").action_spec
    actor, critic = make_touch_actor(spec), make_touch_critic(spec)
    counter = TrainSuccessCounter("palm_touch")
    trainer = OffPolicyTrainer(_cfg(tmp_path), env_fn, actor, make_ddpg_update(actor, critic, spec),
                               exploration=make_exploration(spec, (0.01,) * 4 + (0.04,) * 3),
                               evaluation=EpisodeSuccess(lambda: make_env("touch", seed=5), max_steps=20),
                               on_batch=[counter])
    summary = trainer.train()
    trainer.close()
    assert summary["frames"] == 200 and summary["score_name"] == "success_rate"
    assert 0.0 <= summary["best_score"] <= 1.0 and counter.episodes == summary["episodes"]


class MinimalTD3Update:
    """TD3 (Fujimoto et al. 2018) on TorchRL's TD3Loss: twin critics, target smoothing, delayed actor."""

    def __init__(self, actor, critic, spec, *, policy_delay=2, lr=1e-3, tau=0.005):
        self.loss = TD3Loss(actor, critic, action_spec=spec, num_qvalue_nets=2, policy_noise=0.02, noise_clip=0.05)
        self.loss.make_value_estimator(gamma=0.99)
        self.actor_opt = torch.optim.Adam(list(self.loss.actor_network_params.values(True, True)), lr=lr)
        self.critic_opt = torch.optim.Adam(list(self.loss.qvalue_network_params.values(True, True)), lr=lr)
        self.targets = SoftUpdate(self.loss, tau=tau)
        self.policy_delay, self.count, self.actor_steps = policy_delay, 0, 0
        self._hp = {"algorithm": "td3", "policy_delay": policy_delay, "lr": lr, "tau": tau}

    def __call__(self, batch, *, frame=None):
        out = self.loss(batch)
        actor_turn = self.count % self.policy_delay == 0
        total = out["loss_qvalue"] + (out["loss_actor"] if actor_turn else 0.0)
        self.actor_opt.zero_grad(set_to_none=True)
        self.critic_opt.zero_grad(set_to_none=True)
        total.backward()  # both backwards before any step: the actor graph reads the critic's weights
        self.critic_opt.step()
        if actor_turn:
            self.actor_opt.step()
            self.targets.step()
            self.actor_steps += 1
        self.count += 1
        return out

    def hparams(self):
        return dict(self._hp)

    def state_dict(self):
        return {"loss": self.loss.state_dict(), "actor_opt": self.actor_opt.state_dict(),
                "critic_opt": self.critic_opt.state_dict(), "count": self.count, "actor_steps": self.actor_steps}

    def load_state_dict(self, state):
        self.loss.load_state_dict(state["loss"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.count, self.actor_steps = state["count"], state["actor_steps"]


def test_an_injected_td3_update_trains_and_resumes_without_editing_the_trainer(tmp_path):
    torch.manual_seed(0)
    actor, critic = make_toy_models()
    spec = PointReachEnv().action_spec
    actor.module.net[-1] = nn.Sequential(actor.module.net[-1], nn.Tanh(), _Scale(0.1))  # TD3's bounded actor
    update = MinimalTD3Update(actor, critic, spec)
    cfg = _cfg(tmp_path, total_frames=2500, frames_per_batch=100, init_random_frames=200, eval_every_frames=500,
               eval_episodes=20, checkpoint_every_frames=500, log_every_frames=500)
    evaluation = EpisodeSuccess(lambda: PointReachEnv(), success_key="success", max_steps=30)
    trainer = OffPolicyTrainer(cfg, lambda: PointReachEnv(), actor, update,
                               exploration=make_exploration(spec, 0.03), evaluation=evaluation)
    summary = trainer.train()
    assert summary["updates"] == 2500 - 200 + 100 and update.actor_steps == (summary["updates"] + 1) // 2
    assert summary["best_score"] >= 0.6, summary["eval_history"]
    # the TD3 state is checkpointed: a longer run resumes from it
    longer = OffPolicyTrainer(_cfg(tmp_path, **{**cfg.__dict__, "total_frames": 2600}), lambda: PointReachEnv(),
                              actor, MinimalTD3Update(actor, critic, spec), exploration=make_exploration(spec, 0.03),
                              evaluation=evaluation)
    resumed = longer.train()
    assert resumed["resumed_from"] == 2500 and longer.update.count == summary["updates"] + 100


class _Scale(nn.Module):
    def __init__(self, scale):
        super().__init__()
        self.scale = scale

    def forward(self, x):
        return x * self.scale


@pytest.mark.parametrize("bad", [(0.1, 0.2, 0.3, 0.4), (-0.1,)])
def test_exploration_for_a_camera_action_names_the_action_size(bad):
    spec = make_env("object_fixation", image_size=16).action_spec
    with pytest.raises(ValueError, match="noise sigma"):
        make_exploration(spec, bad)


def test_make_td3_update_delays_the_actor_and_learns_the_toy_task(tmp_path):
    from stagewise_trl.objectives.update import DDPGConfig, make_td3_update

    torch.manual_seed(0)
    actor, critic = make_toy_models()
    spec = PointReachEnv().action_spec
    update = make_td3_update(actor, critic, spec, DDPGConfig(tau=0.005, actor_lr=1e-3, critic_lr=1e-3))
    cfg = _cfg(tmp_path, total_frames=2500, frames_per_batch=100, init_random_frames=200, eval_every_frames=500,
               eval_episodes=20, checkpoint_every_frames=2500, log_every_frames=500)
    trainer = OffPolicyTrainer(cfg, lambda: PointReachEnv(), actor, update, exploration=make_exploration(spec, 0.03),
                               evaluation=EpisodeSuccess(lambda: PointReachEnv(), success_key="success", max_steps=30))
    before = [p.detach().clone() for p in actor.parameters()]
    batch = PointReachEnv().rollout(40, break_when_any_done=False)
    update(batch)  # update 0: actor turn
    moved = [not torch.equal(a, p) for a, p in zip(before, actor.parameters())]
    held = [p.detach().clone() for p in actor.parameters()]
    update(batch)  # update 1: critics only
    assert any(moved) and all(torch.equal(a, p) for a, p in zip(held, actor.parameters()))
    summary = trainer.train()
    assert summary["best_score"] >= 0.6, summary["eval_history"]
    assert trainer.full_config["update"]["algorithm"] == "td3"


def test_lr_final_share_decays_both_learning_rates_over_the_runs_progress(tmp_path):
    from toy_env import make_toy_trainer

    from stagewise_trl.config import ConfigError
    from stagewise_trl.objectives.update import DDPGConfig

    with pytest.raises(ConfigError, match=r"lr_final_share must be in \(0, 1\], got 0"):
        DDPGConfig(lr_final_share=0)
    ddpg = DDPGConfig(tau=0.005, actor_lr=1e-3, critic_lr=2e-3, lr_final_share=0.1)
    cfg = _cfg(tmp_path, total_frames=400, frames_per_batch=100, init_random_frames=100)
    trainer = make_toy_trainer(cfg, ddpg=ddpg)
    update = trainer.update
    assert update.hparams()["lr_final_share"] == 0.1  # a resume under another decay is refused
    for progress, factor in ((0.0, 1.0), (0.5, 0.55), (1.0, 0.1), (3.0, 0.1)):
        update.set_progress(progress)
        assert [g["lr"] for g in update.optimizer.param_groups] == pytest.approx([1e-3 * factor, 2e-3 * factor])
    update.set_progress(0.0)
    trainer.train()
    # the last update phase follows the last batch: progress 400 / 400 frames (no episode bound), the final rates
    assert [g["lr"] for g in update.optimizer.param_groups] == pytest.approx([1e-4, 2e-4])
    # at the default (1: constant rates, the paper's) the update's resume key is the one from before the option
    assert "lr_final_share" not in make_toy_trainer(_cfg(tmp_path / "b")).update.hparams()
