"""GymAdapter: the tasks as gymnasium envs, with the TorchRL spec's bounds, seeding and privileged info."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from stagewise_trl.gym_env import GymAdapter
from stagewise_trl.tasks import make_env

FLAT = dict(obs_keys=("q_camera", "q_robot"), flatten=True)


def _warnings_of(fn, *args, **kwargs) -> list[str]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fn(*args, **kwargs)
    return [f"{w.category.__name__}: {w.message}" for w in caught]


def test_touch_flat_box_has_the_spec_bounds():
    env = GymAdapter("touch", **FLAT)
    spec = env.env.observation_spec
    space = env.observation_space
    assert isinstance(space, gym.spaces.Box) and space.shape == (10,) and space.dtype == np.float32
    low = torch.cat([spec["q_camera"].space.low, spec["q_robot"].space.low]).numpy()
    high = torch.cat([spec["q_camera"].space.high, spec["q_robot"].space.high]).numpy()
    assert np.array_equal(space.low, low) and np.array_equal(space.high, high)
    assert np.isfinite(space.low).all() and np.isfinite(space.high).all()
    bound = np.float32(np.deg2rad(5.0))
    assert env.action_space.shape == (7,) and np.allclose(env.action_space.high, bound)
    assert np.allclose(env.action_space.low, -bound)
    obs, info = env.reset(seed=0)
    assert obs.shape == (10,) and obs.dtype == np.float32 and space.contains(obs)
    env.close()


@pytest.mark.parametrize("make", [
    lambda: GymAdapter("touch", **FLAT),
    lambda: GymAdapter("touch", protocol="P2"),                       # Dict: floats and bool flags
    lambda: GymAdapter("touch", obs_keys="q_robot"),                  # one key: its own Box
    lambda: GymAdapter("object_fixation", image_size=16),             # uint8 images
], ids=["touch-flat", "touch-dict", "touch-one-key", "object-fixation-images"])
def test_gymnasium_env_checker_passes_without_warnings(make):
    env = make()
    assert _warnings_of(check_env, env, skip_render_check=True) == []
    env.close()


def test_sb3_env_checker_passes():
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    env = GymAdapter("touch", protocol="P2", **FLAT)
    # the env's action bound is ±5°: SB3 only recommends [-1, 1], which it rescales to itself
    caught = _warnings_of(sb3_checker.check_env, env)
    assert len(caught) == 1 and "symmetric and normalized Box action space" in caught[0], caught
    # gymnasium's RescaleAction gives it [-1, 1]: then nothing is left to say
    one = np.ones(7, dtype=np.float32)                              # float32 bounds: no precision warning
    assert _warnings_of(lambda: sb3_checker.check_env(gym.wrappers.RescaleAction(env, -one, one))) == []
    assert _warnings_of(lambda: sb3_checker.check_env(gym.wrappers.RescaleAction(GymAdapter("touch"), -one, one))) == []


def test_reset_seed_reproduces_the_episode():
    env = GymAdapter("touch", protocol="P2", **FLAT)               # P2: random initial joints
    actions = np.random.default_rng(0).uniform(env.action_space.low, env.action_space.high, (5, 7))

    def episode(adapter, seed):
        obs = [adapter.reset(seed=seed)[0]]
        obs += [adapter.step(a.astype(np.float32))[0] for a in actions]
        return np.stack(obs)

    first = episode(env, 7)
    episode(env, 8)
    assert np.array_equal(episode(env, 7), first)
    fresh = GymAdapter("touch", protocol="P2", seed=123, **FLAT)   # the reset's seed wins over history
    assert np.array_equal(episode(fresh, 7), first)
    assert not np.allclose(episode(env, 8)[0], first[0])
    env.reset()                                                    # unseeded: a new draw, not a replay
    assert not np.allclose(env.reset()[0], first[0])


def test_privileged_values_are_only_in_info():
    env = GymAdapter("touch")
    obs, info = env.reset(seed=3)
    assert set(obs) == {"q_camera", "q_robot", "palm_touch", "palm_touch_strict", "ball_pushed", "blocked"}
    torchrl_td = make_env("touch", seed=3).reset()
    assert np.array_equal(info["privileged"]["palm_pos"], torchrl_td["privileged", "palm_pos"].numpy())
    assert np.array_equal(obs["q_robot"], torchrl_td["q_robot"].numpy())
    assert obs["palm_touch"].dtype == np.int8 and env.observation_space.contains(obs)
    with pytest.raises(ValueError, match="'privileged' holds simulator truths.*info"):
        GymAdapter("touch", obs_keys=("q_robot", "privileged"))
    quiet = GymAdapter("touch", info_keys=())
    assert quiet.reset(seed=3)[1] == {}


def test_reward_function_and_episode_end():
    def minus_distance(transition):
        nxt = transition["next", "privileged"]
        return -float(torch.linalg.norm(nxt["palm_pos"] - nxt["object_pos"]))

    env = GymAdapter("touch", reward_fn=minus_distance, episode_length=3, **FLAT)
    env.reset(seed=0)
    zero = np.zeros(7, dtype=np.float32)
    for step in range(3):
        _, reward, terminated, truncated, info = env.step(zero)
        p = info["privileged"]
        assert reward == pytest.approx(-np.linalg.norm(p["palm_pos"] - p["object_pos"]), rel=1e-6)
        assert reward < -0.05 and not terminated and truncated == (step == 2)
    plain = GymAdapter("touch", **FLAT)                             # the env's own reward: 0 (README)
    plain.reset(seed=0)
    assert plain.step(zero)[1] == 0.0


def test_observations_stay_in_the_space_at_the_joint_limits():
    env = GymAdapter("touch", episode_length=150, **FLAT)
    low = env.env.observation_spec["q_robot"].space.low.numpy()
    env.reset(seed=0)
    passed_range = False
    for _ in range(150):                                            # the first joint passes it at step ~100
        obs, *_ = env.step(env.action_space.low)                    # drive every joint to its lower limit
        passed_range |= bool((env._td["q_robot"].numpy() < low).any())
        assert env.observation_space.contains(obs)
    assert passed_range, "the arm no longer passes its joint range at the limit: the clip is not exercised"


def test_bad_arguments_are_refused_with_the_valid_values():
    with pytest.raises(ValueError, match="batch size \\(2,\\).*num_envs=1"):
        GymAdapter(make_env("touch", num_envs=2))
    with pytest.raises(KeyError, match="unknown observation key.*'q_head'.*'q_camera'"):
        GymAdapter("touch", obs_keys=("q_head",))
    with pytest.raises(ValueError, match="flatten=True concatenates 1-D float vectors.*pixels_left"):
        GymAdapter("object_fixation", image_size=16, flatten=True)
    with pytest.raises(ValueError, match="only when env is a task name"):
        GymAdapter(make_env("touch"), protocol="P2")
    with pytest.raises(ValueError, match="unknown task 'reach'"):
        GymAdapter("reach")


def test_sb3_ddpg_runs_on_adapters():
    sb3 = pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.vec_env import DummyVecEnv

    vec = DummyVecEnv([lambda i=i: GymAdapter("touch", seed=i, **FLAT) for i in range(2)])
    model = sb3.DDPG("MlpPolicy", vec, learning_starts=10, batch_size=8, buffer_size=100, device="cpu",
                     policy_kwargs={"net_arch": [16]}, seed=0)
    model.learn(total_timesteps=24)
    assert model.num_timesteps >= 24 and model.replay_buffer.size() > 0
    vec.close()
