"""Per-dimension Gaussian exploration: sigma per joint, clipped, off when deterministic, resumable."""

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.data import Bounded
from torchrl.envs import ExplorationType, set_exploration_type

from stagewise_trl.exploration import NoisyActor, PerDimGaussianNoise, touch_sigma
from stagewise_trl.models import make_touch_actor

SPEC = Bounded(low=-0.5, high=0.5, shape=(7,))


def _td(n):
    return TensorDict({"action": torch.zeros(n, 7)}, [n])


def test_sigma_per_dimension_and_paper_values():
    sigma = touch_sigma()
    assert torch.allclose(sigma, torch.tensor([0.01] * 4 + [0.04] * 3))
    noise = PerDimGaussianNoise(SPEC, sigma, seed=0)
    with set_exploration_type(ExplorationType.RANDOM):
        a = noise(_td(20000))["action"]
    assert torch.allclose(a.std(0), sigma, rtol=0.05)
    assert a.mean(0).abs().max() < 3e-3


def test_noise_off_when_deterministic_and_actions_clipped():
    noise = PerDimGaussianNoise(SPEC, 1.0, seed=0)
    td = _td(100)
    td["action"][:, 0] = 2.0  # outside: clipped even without noise
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = noise(td.clone())["action"]
    assert torch.all(out[:, 0] == 0.5) and torch.all(out[:, 1:] == 0.0)
    with set_exploration_type(ExplorationType.RANDOM):
        noisy = noise(_td(1000))["action"]
    assert noisy.abs().max() <= 0.5 and (noisy.abs() == 0.5).any() and noisy.std() > 0.3


def test_appended_to_actor_and_state_restores_the_noise_sequence():
    actor = make_touch_actor(SPEC)
    noise = PerDimGaussianNoise(SPEC, touch_sigma(), seed=3)
    policy = TensorDictSequential(actor, noise)
    obs = TensorDict({"q_camera": torch.zeros(4, 3), "q_robot": torch.zeros(4, 7)}, [4])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        clean = policy(obs.clone())["action"]
    state = noise.state_dict()
    with set_exploration_type(ExplorationType.RANDOM):
        first = policy(obs.clone())["action"]
        noise.load_state_dict(state)
        again = policy(obs.clone())["action"]
    assert not torch.allclose(first, clean) and torch.equal(first, again)


def test_noisy_actor_equals_sequential():
    actor = make_touch_actor(SPEC)
    noise = PerDimGaussianNoise(SPEC, touch_sigma(), seed=5)
    fused, seq = NoisyActor(actor, noise), TensorDictSequential(actor, noise)
    assert NoisyActor.supports(actor, noise)
    obs = TensorDict({"q_camera": torch.randn(6, 3), "q_robot": torch.randn(6, 7)}, [6])
    for mode in (ExplorationType.RANDOM, ExplorationType.DETERMINISTIC):
        state = noise.state_dict()
        with set_exploration_type(mode):
            a = fused(obs.clone())["action"]
            noise.load_state_dict(state)
            b = seq(obs.clone())["action"]
        assert torch.equal(a, b)


def test_only_an_actor_whose_output_is_its_module_on_its_in_keys_is_called_on_tensors():
    """is_plain_actor decides where NoisyActor and the evaluations call the network directly: any mapping the
    TensorDictModule would do between keys and the network (keywords, a method, a projection) keeps it whole."""
    from tensordict.nn import TensorDictModule
    from torch import nn
    from torchrl.modules import Actor

    from stagewise_trl.exploration import is_plain_actor

    net = make_touch_actor(SPEC).module
    assert is_plain_actor(make_touch_actor(SPEC))
    assert not is_plain_actor(TensorDictSequential(make_touch_actor(SPEC)))
    assert not is_plain_actor(Actor(net, in_keys=["q_camera", "q_robot"], spec=SPEC, safe=True))
    assert not is_plain_actor(TensorDictModule(net, in_keys={"camera": "q_camera", "robot": "q_robot"},
                                               out_keys=["action"]))
    assert not is_plain_actor(TensorDictModule(nn.Linear(10, 7), in_keys=["x"], out_keys=["action"], method="forward"))
    assert not is_plain_actor(TensorDictModule(nn.Linear(10, 14), in_keys=["x"], out_keys=["action", "scale"]))
