"""HandEyeLookup: q_robot -> q_virt = f_eta(q_robot), frozen, at reset, every step and on replay batches."""

from __future__ import annotations

import functools
import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import LazyTensorStorage, SamplerWithoutReplacement, TensorDictReplayBuffer, Unbounded
from torchrl.envs import Compose, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from stagewise_trl.models import HandEyeMLP
from stagewise_trl.tasks import make_env
from stagewise_trl.transforms import CameraSpaceShaping, HandEyeLookup

torch.set_num_threads(1)

STEP = math.radians(5.0)


def affine():
    """f_eta with known weights: q_virt_i = sum_j (i + 1) * q_j / 7 + 0.1 * i."""
    net = nn.Linear(7, 3)
    with torch.no_grad():
        net.weight.copy_(torch.arange(1.0, 4.0)[:, None].expand(3, 7) / 7)
        net.bias.copy_(torch.tensor([0.0, 0.1, 0.2]))
    return net


def by_hand(q_robot):
    return torch.stack([q_robot.sum(-1) * (i + 1) / 7 + 0.1 * i for i in range(3)], -1)


def sweep(td):
    """Every joint moves (+5 deg on the even joints, -5 on the odd ones): q_virt changes every step."""
    a = torch.full(td["q_robot"].shape, STEP)
    a[..., 1::2] = -STEP
    return td.set("action", a)


def lookup_env(num_envs=1, make_net=affine, **kwargs):
    return TransformedEnv(make_env("touch", num_envs=num_envs, seed=0), HandEyeLookup(make_net(), **kwargs))


def hand_eye_mlp():
    torch.manual_seed(0)
    return HandEyeMLP()


@pytest.mark.parametrize("num_envs", [1, 3])
def test_q_virt_at_reset_and_every_step(num_envs):
    env = lookup_env(num_envs)
    check_env_specs(env)
    spec = env.observation_spec["q_virt"]
    assert isinstance(spec, Unbounded) and spec.dtype == torch.float32 and spec.shape == (*env.batch_size, 3)
    reset = env.reset()
    torch.testing.assert_close(reset["q_virt"], by_hand(reset["q_robot"]))
    out = env.rollout(6, sweep)
    for where in [(), ("next",)]:
        torch.testing.assert_close(out[(*where, "q_virt")], by_hand(out[(*where, "q_robot")]))
    assert out["next", "q_virt"].diff(dim=-2).abs().min() > 0     # it follows the arm


def test_frozen_no_grad_and_kept_in_eval():
    net = nn.Sequential(nn.Linear(7, 3), nn.Dropout(0.9))
    t = HandEyeLookup(net)
    assert not any(p.requires_grad for p in net.parameters()) and not net.training
    q = torch.randn(4, 7, requires_grad=True)
    out = t(TensorDict({"q_robot": q}, batch_size=[4]))["q_virt"]
    assert not out.requires_grad
    env = TransformedEnv(make_env("touch", seed=0), t)
    env.train()                                            # must not switch dropout back on
    assert not net.training
    a, b = env.reset()["q_virt"], env.reset()["q_virt"]
    assert torch.equal(a, b)
    assert "hand_eye.0.weight" in t.state_dict()


def test_hand_eye_mlp_custom_keys_and_float64_net():
    env = TransformedEnv(make_env("touch", num_envs=2, seed=0),
                         HandEyeLookup(hand_eye_mlp().double(), in_key="q_robot", out_key=("method", "q_virt")))
    check_env_specs(env)
    out = env.rollout(3, sweep)
    assert out["next", "method", "q_virt"].dtype == torch.float32 and out["next", "method", "q_virt"].shape == (2, 3, 3)


def test_in_compose_with_camera_space_shaping():
    q_fix = (0.5764, -0.2909, -0.1778)
    env = TransformedEnv(make_env("touch", num_envs=2, seed=0),
                         Compose(HandEyeLookup(affine()), CameraSpaceShaping(q_fix)))
    check_env_specs(env)
    out = env.rollout(5, sweep)
    dist = torch.linalg.vector_norm(by_hand(out["next", "q_robot"]) - torch.tensor(q_fix), dim=-1, keepdim=True)
    torch.testing.assert_close(out["next", "reward"], -dist / 30)


def _lookup_touch():
    return lookup_env(1, hand_eye_mlp)


def test_in_serial_and_parallel_env():
    serial = SerialEnv(2, _lookup_touch)
    check_env_specs(serial)
    serial.close()
    parallel = ParallelEnv(2, functools.partial(lookup_env, 1, hand_eye_mlp), mp_start_method="fork")
    try:
        check_env_specs(parallel)
        out = parallel.rollout(3, sweep)
        torch.testing.assert_close(out["next", "q_virt"], hand_eye_mlp()(out["next", "q_robot"]))
    finally:
        parallel.close()


def test_replay_batch_root_and_next_equal_online():
    env = lookup_env(2)
    online = env.rollout(10, sweep).reshape(-1)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(50), sampler=SamplerWithoutReplacement(shuffle=False),
                                transform=HandEyeLookup(affine()), batch_size=online.numel())
    rb.extend(online.exclude("q_virt", ("next", "q_virt")))
    batch = rb.sample()
    expected = online[batch["index"]]
    for key in ["q_virt", ("next", "q_virt")]:
        # 20 rows in one matmul may round differently from the env's 2 (BLAS blocking)
        torch.testing.assert_close(batch[key], expected[key], rtol=1e-6, atol=1e-7)


def test_errors_name_the_problem():
    with pytest.raises(TypeError, match="nn.Module"):
        HandEyeLookup(lambda q: q[..., :3])
    with pytest.raises(ValueError, match=r"does not accept 'q_robot' of shape \(2, 7\)"):
        check_env_specs(lookup_env(2, lambda: nn.Linear(5, 3)))
    with pytest.raises(ValueError, match=r"keep the leading dims"):
        check_env_specs(lookup_env(2, lambda: nn.Flatten(0)))
    with pytest.raises(KeyError, match=r"missing input key\(s\) \['q_arm'\] in the observation spec.*q_robot"):
        check_env_specs(lookup_env(1, in_key="q_arm"))
    td = TensorDict({"q_camera": torch.zeros(3)}, batch_size=[])
    with pytest.raises(KeyError, match=r"missing input key\(s\) \['q_robot'\].*holds \['q_camera'\]"):
        HandEyeLookup(affine())(td)

