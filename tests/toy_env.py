"""A tiny TorchRL env for trainer tests: a point in the plane must reach a goal.

Observation ``goal`` (2,) and ``pos`` (2,), action Δpos in [-0.1, 0.1]^2, reward -distance,
episode terminated with ``success`` when within 0.1 of the goal, truncated after ``max_steps``.
A uniformly random policy rarely succeeds (a random walk of 0.1-steps), a learned one always can.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase


class PointReachEnv(EnvBase):
    def __init__(self, max_steps: int = 30, nan_reward_after: int | None = None, seed: int = 0):
        super().__init__(batch_size=torch.Size([]))
        self.max_steps = max_steps
        self.nan_reward_after = nan_reward_after
        self.total_steps = 0
        self.observation_spec = Composite(
            goal=Bounded(low=-1.0, high=1.0, shape=(2,)),
            pos=Unbounded(shape=(2,)),
            success=Categorical(2, shape=(1,), dtype=torch.bool),
        )
        self.action_spec = Bounded(low=-0.1, high=0.1, shape=(2,))
        self.reward_spec = Unbounded(shape=(1,))
        self.done_spec = Composite(
            done=Categorical(2, shape=(1,), dtype=torch.bool),
            terminated=Categorical(2, shape=(1,), dtype=torch.bool),
            truncated=Categorical(2, shape=(1,), dtype=torch.bool),
        )
        self._set_seed(seed)

    def _set_seed(self, seed):
        self.rng = torch.Generator().manual_seed(int(seed or 0))

    def _obs(self, success: bool) -> TensorDict:
        return TensorDict(goal=self.goal.clone(), pos=self.pos.clone(), success=torch.tensor([success]))

    def _reset(self, tensordict=None):
        self.pos = torch.rand(2, generator=self.rng) * 2 - 1
        self.goal = torch.rand(2, generator=self.rng) * 2 - 1
        self.t = 0
        out = self._obs(False)
        out.update({k: torch.zeros(1, dtype=torch.bool) for k in ("done", "terminated", "truncated")})
        return out

    def _step(self, tensordict):
        action = tensordict["action"].clamp(-0.1, 0.1)
        self.pos = (self.pos + action).clamp(-1.5, 1.5)
        self.t += 1
        self.total_steps += 1
        dist = float(torch.linalg.norm(self.pos - self.goal))
        success = dist < 0.1
        truncated = self.t >= self.max_steps and not success
        reward = -dist + (1.0 if success else 0.0)
        if self.nan_reward_after is not None and self.total_steps > self.nan_reward_after:
            reward = float("nan")
        out = self._obs(success)
        out.set("reward", torch.tensor([reward], dtype=torch.float32))
        out.set("terminated", torch.tensor([success]))
        out.set("truncated", torch.tensor([truncated]))
        out.set("done", torch.tensor([success or truncated]))
        return out


def make_toy_models(hidden=(64, 64)):
    from stagewise_trl.models import make_touch_actor, make_touch_critic

    spec = PointReachEnv().action_spec
    actor = make_touch_actor(spec, obs_keys=("goal", "pos"), obs_dims=(2, 2), hidden=hidden)
    critic = make_touch_critic(spec, obs_keys=("goal", "pos"), obs_dims=(2, 2), hidden=hidden)
    return actor, critic


def make_toy_trainer(config, env_fn=None, *, sigma=0.03, models=None, ddpg=None, **kwargs):
    """The trainer on the toy env as every stage builds it: DDPG update, Gaussian noise, success eval."""
    from stagewise_trl.evaluation import EpisodeSuccess
    from stagewise_trl.exploration import make_exploration
    from stagewise_trl.objectives.update import DDPGConfig, make_ddpg_update
    from stagewise_trl.trainer import OffPolicyTrainer

    env_fn = env_fn or (lambda: PointReachEnv())
    actor, critic = models or make_toy_models()
    spec = PointReachEnv().action_spec
    ddpg = ddpg or DDPGConfig(tau=0.005, actor_lr=1e-3, critic_lr=1e-3)
    kwargs.setdefault("evaluation", EpisodeSuccess(lambda: PointReachEnv(), success_key="success", max_steps=30))
    return OffPolicyTrainer(config, env_fn, actor, make_ddpg_update(actor, critic, spec, ddpg),
                            exploration=make_exploration(spec, sigma, seed=config.seed + 1), **kwargs)
