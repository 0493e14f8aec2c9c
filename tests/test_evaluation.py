"""The touch evaluations step the env as TorchRL's rollout does, and count what it would have counted.

``first_episode_steps`` replaces ``env.rollout(max_steps, policy, break_when_any_done=False)`` in the
periodic evaluation and the tests without stacking the steps; a change there must not move a single episode
(the evaluations' draws continue from one rollout to the next), so each step is checked against the
rollout's, on the real vectorised touch env, with episodes shorter than the rollout so that auto-resets happen.
"""

import pytest
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from stagewise_trl.evaluation import EpisodeSuccess, first_episode_steps, touch_test
from stagewise_trl.exploration import is_plain_actor
from stagewise_trl.models import make_touch_actor
from stagewise_trl.tasks import make_env

torch.set_num_threads(1)
ROBOTS, EPISODE, ROLLOUT = 8, 30, 70  # each robot ends 2 episodes per rollout: the later ones' resets draw


class SeededSweepPolicy(TensorDictModuleBase):
    """Each joint at one of its two bounds, redrawn for a robot with probability 0.1 per step, from the policy's
    own stream (not a plain actor: it goes through ``policy(td)``). Such sweeps touch the ball from the P1 pose
    in a few first episodes, so touches and misses are both counted; a fresh draw per step would jitter in place."""

    def __init__(self, spec, seed: int):
        super().__init__()
        self.in_keys, self.out_keys = ["q_robot"], ["action"]
        self.low, self.high = spec.space.low, spec.space.high
        self.generator = torch.Generator().manual_seed(seed)
        self.at_high = None

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        draw = torch.rand((*td.batch_size, *self.low.shape), generator=self.generator) < 0.5
        keep = torch.rand(td.batch_size, generator=self.generator) > 0.1
        self.at_high = draw if self.at_high is None else torch.where(keep[..., None], self.at_high, draw)
        return td.set("action", torch.where(self.at_high, self.high, self.low))


def _env(seed: int = 3):
    return make_env("touch", num_envs=ROBOTS, protocol="P1", seed=seed, episode_length=EPISODE,
                    p1_perturbation_deg=3.0, vectorized=True)


def _one_robot_spec():
    return make_env("touch", protocol="P1").action_spec


def _policies():
    spec = _one_robot_spec()
    torch.manual_seed(0)
    actor = make_touch_actor(spec)
    for p in actor.parameters():  # large weights: an untrained net's near-zero actions would leave the arm still
        p.data.mul_(20.0)
    return {"plain actor": lambda: actor, "policy(td)": lambda: SeededSweepPolicy(spec, seed=1)}


def _first_episode_mask(roll: TensorDictBase) -> torch.Tensor:
    """[robots, steps]: the steps of a stacked rollout up to and including each robot's first done."""
    done = roll["next", "done"].squeeze(-1)
    return (done.cumsum(-1) - done.long()) == 0


def _reference_rollouts(policy, rounds: int, seed: int = 11) -> list[TensorDictBase]:
    env = _env()
    env.set_seed(seed)
    rolls = [env.rollout(ROLLOUT, policy, break_when_any_done=False) for _ in range(rounds)]
    env.close()
    return rolls


@pytest.mark.parametrize("which", ["plain actor", "policy(td)"])
def test_first_episode_steps_takes_the_rollouts_steps_and_masks_each_robots_first_episode(which):
    make_policy = _policies()[which]
    assert is_plain_actor(make_policy()) == (which == "plain actor")
    reference = _reference_rollouts(make_policy(), rounds=2)
    env = _env()
    env.set_seed(11)
    policy = make_policy()
    for roll in reference:
        steps = list(first_episode_steps(env, policy, ROLLOUT))
        assert len(steps) == ROLLOUT
        for key in ("q_robot", "q_camera", "done", "palm_touch", ("privileged", "object_pos")):
            stepped = torch.stack([nxt.get(key) for nxt, _ in steps], dim=1)
            assert torch.equal(stepped, roll["next", key]), key  # the second round: the streams continued alike
        assert torch.equal(torch.stack([mask for _, mask in steps], dim=1), _first_episode_mask(roll))
        assert roll["next", "done"].sum() >= 2 * ROBOTS  # later episodes ran: their resets are part of what must match
    env.close()


def test_episode_success_and_touch_test_count_the_first_episodes_of_the_rollouts():
    """The counts of both evaluations equal those read off the stacked rollouts (each robot's first episode)."""
    spec = _one_robot_spec()
    rounds = 3
    reference = _reference_rollouts(SeededSweepPolicy(spec, seed=1), rounds)
    succ, length, facing, other, table = [], [], [], [], []
    for roll in reference:
        first = _first_episode_mask(roll)
        ball = roll["next", "privileged", "other_contact_object"].squeeze(-1)
        table += (roll["next", "blocked"].squeeze(-1) & ~ball & first).any(-1).tolist()
        touch = roll["next", "palm_touch"].squeeze(-1) & first
        face = roll["next", "privileged", "palm_facing_object"].squeeze(-1)
        succ += touch.any(-1).tolist()
        length += first.sum(-1).tolist()
        facing += [bool(f[t].any()) for f, t in zip(face, touch) if t.any()]
        other += (roll["next", "privileged", "other_contact_object"].squeeze(-1) & first).any(-1).tolist()
    episodes = rounds * ROBOTS
    assert 0 < sum(succ) < episodes  # touches and misses both counted

    def env_fn():
        env = _env()
        env.set_seed(11)
        return env

    periodic = EpisodeSuccess(env_fn, max_steps=ROLLOUT)(SeededSweepPolicy(spec, seed=1), episodes=episodes, seed=11)
    assert periodic == {"success_rate": sum(succ) / episodes, "episode_length": sum(length) / episodes}
    tested = touch_test(SeededSweepPolicy(spec, seed=1), env_fn, episodes=episodes, seed=11, max_steps=ROLLOUT)
    assert tested["success_rate"] == periodic["success_rate"]
    assert tested["episode_length"] == periodic["episode_length"]
    assert tested["palm_facing_share"] == pytest.approx(sum(facing) / len(facing))
    assert tested["other_link_contact_rate"] == pytest.approx(sum(other) / episodes)
    split = {"failed_other_link": [not s and o for s, o in zip(succ, other)],
             "failed_table": [not s and not o and t for s, o, t in zip(succ, other, table)],
             "failed_free": [not s and not o and not t for s, o, t in zip(succ, other, table)]}
    assert all(any(flags) for flags in split.values())  # each kind of failure occurs in these rollouts
    for key, flags in split.items():
        assert tested[key] == pytest.approx(sum(flags) / episodes), key
    assert tested["success_rate"] + sum(tested[k] for k in split) == pytest.approx(1.0)


def test_the_last_rollout_stops_with_the_episodes_it_counts_and_changes_no_count():
    """``stop_after``: the steps stop once the counted robots' first episodes have ended; an evaluation whose last
    rollout stops so counts what full rollouts count, and so does the next one (the env is reseeded per call)."""
    spec = _one_robot_spec()
    reference = _reference_rollouts(SeededSweepPolicy(spec, seed=1), rounds=1)[0]
    first = _first_episode_mask(reference)
    env = _env()
    env.set_seed(11)
    steps = list(first_episode_steps(env, SeededSweepPolicy(spec, seed=1), ROLLOUT, stop_after=3))
    env.close()
    assert len(steps) == int(first[:3].sum(-1).max()) < ROLLOUT  # the step that ended the last of the 3 counted
    for step, (nxt, mask) in enumerate(steps):
        assert torch.equal(nxt.get("q_robot"), reference["next", "q_robot"][:, step])
        assert torch.equal(mask, first[:, step])

    episodes = 2 * ROBOTS + 3  # the last of 3 rollouts counts 3 robots
    evaluation = EpisodeSuccess(_env, max_steps=ROLLOUT)
    for seed in (11, 12):  # the second evaluation follows an early-stopped one on the same env
        rolls = _reference_rollouts(SeededSweepPolicy(spec, seed=seed), rounds=3, seed=seed)
        masks = [_first_episode_mask(roll) for roll in rolls]
        succ = torch.cat([(roll["next", "palm_touch"].squeeze(-1) & m).any(-1) for roll, m in zip(rolls, masks)])
        length = torch.cat([m.sum(-1) for m in masks])
        expected = {"success_rate": succ[:episodes].float().mean().item(),
                    "episode_length": length[:episodes].float().mean().item()}
        got = evaluation(SeededSweepPolicy(spec, seed=seed), episodes=episodes, seed=seed)
        assert got == pytest.approx(expected, abs=1e-12)
        tested = touch_test(SeededSweepPolicy(spec, seed=seed), _env, episodes=episodes, seed=seed, max_steps=ROLLOUT)
        assert (tested["success_rate"], tested["episode_length"]) == pytest.approx(tuple(expected.values()), abs=1e-12)
    evaluation.close()
