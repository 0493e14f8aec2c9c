"""The trainer on the project's touch env (P1) with a test-local Cartesian shaping reward.

Slow (minutes): it checks that the engine learns on the real task, not only on the toy env.
The reward here is ours, for the test only (-|palm - ball| in metres + 1 on palm touch); the
method's rewards are transforms of their own (stagewise_trl.transforms).
"""

import pytest
import torch
from tensordict import TensorDictBase
from torchrl.envs import TransformedEnv
from torchrl.envs.transforms import Transform

from stagewise_trl.evaluation import EpisodeSuccess
from stagewise_trl.exploration import make_exploration, touch_sigma
from stagewise_trl.models import make_touch_actor, make_touch_critic
from stagewise_trl.objectives.update import DDPGConfig, make_ddpg_update
from stagewise_trl.trainer import OffPolicyTrainer, TrainerConfig

torch.set_num_threads(1)


class _CartesianTestReward(Transform):
    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        priv = next_tensordict["privileged"]
        dist = torch.linalg.norm(priv["palm_pos"] - priv["object_pos"], dim=-1, keepdim=True)
        next_tensordict.set("reward", -dist + next_tensordict["palm_touch"].float())
        return next_tensordict


def _touch_env(perturbation_deg=0.0, seed=0):
    from stagewise_trl.tasks import make_env

    env = make_env("touch", num_envs=1, protocol="P1", seed=seed, p1_perturbation_deg=perturbation_deg)
    return TransformedEnv(env, _CartesianTestReward())


@pytest.mark.slow
def test_touch_p1_learns_beyond_random(tmp_path):
    # P1 is deterministic: evaluate from initial joints perturbed by up to 3 degrees so episodes differ
    eval_env = _touch_env(3.0, seed=1)
    random_hits = sum(bool(eval_env.rollout(100, break_when_any_done=True)["next", "palm_touch"].any())
                      for _ in range(20)) / 20
    spec = eval_env.action_spec
    actor, critic = make_touch_actor(spec), make_touch_critic(spec)
    cfg = TrainerConfig(total_frames=6000, frames_per_batch=100, init_random_frames=1000, eval_every_frames=1000,
                        eval_episodes=5, checkpoint_every_frames=3000, out_dir=str(tmp_path / "run"),
                        wandb_mode="disabled", progress=False)
    update = make_ddpg_update(actor, critic, spec, DDPGConfig(tau=0.005, actor_lr=1e-4, critic_lr=1e-3))
    trainer = OffPolicyTrainer(cfg, _touch_env, actor, update, exploration=make_exploration(spec, touch_sigma()),
                               evaluation=EpisodeSuccess(lambda: _touch_env(3.0, seed=1), max_steps=100))
    summary = trainer.train()
    print(f"touch P1: random={random_hits:.2f} history={summary['eval_history']} "
          f"episodes={summary['episodes']}")
    assert summary["best_score"] >= 0.6 and random_hits <= 0.2
