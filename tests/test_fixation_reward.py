"""FixationReward: eqs. 6/7 with the Euclidean norm, summed over cameras, low-confidence fallback."""

from __future__ import annotations

import math

import pytest
import torch
from _perception_synth import BlobEnv
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import check_env_specs

from stagewise_trl.transforms import DifferenceDetector, FixationReward, fixation_reward

torch.set_num_threads(1)


@pytest.mark.parametrize("size", [64, 32, (48, 80)])
def test_one_at_centre_minus_one_at_farthest_pixel(size):
    h, w = (size, size) if isinstance(size, int) else size
    centre = torch.tensor([(w - 1) / 2, (h - 1) / 2])
    corners = torch.tensor([[0.0, 0.0], [w - 1.0, 0.0], [0.0, h - 1.0], [w - 1.0, h - 1.0]])
    assert fixation_reward(centre, size).item() == pytest.approx(1.0)
    torch.testing.assert_close(fixation_reward(corners, size), -torch.ones(4, 1))
    # every pixel lies in [-1, 1]
    rows, cols = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    grid = torch.stack([cols, rows], -1).float()
    r = fixation_reward(grid, size)
    assert r.shape == (h, w, 1) and r.min() >= -1 - 1e-6 and r.max() <= 1 + 1e-6


def test_euclidean_norm_not_squared():
    d_max = math.hypot(31.5, 31.5)
    centre = torch.tensor([31.5, 31.5])
    quarter = centre + torch.tensor([d_max / 4, 0.0])
    half_diag = centre + torch.tensor([1.0, 1.0]) * (d_max / 2) / math.sqrt(2)
    assert fixation_reward(quarter, 64).item() == pytest.approx(0.5, abs=1e-5)   # linear in distance
    assert fixation_reward(half_diag, 64).item() == pytest.approx(0.0, abs=1e-5)


def _td(pl, pr, cl=1.0, cr=1.0, batch=()):
    return TensorDict({"object_px_left": torch.tensor(pl).expand(*batch, 2),
                       "object_px_right": torch.tensor(pr).expand(*batch, 2),
                       "object_conf_left": torch.full((*batch, 1), cl),
                       "object_conf_right": torch.full((*batch, 1), cr)}, batch_size=batch)


def test_sum_over_cameras_and_fallback():
    t = FixationReward(64)
    c, corner = [31.5, 31.5], [0.0, 63.0]
    assert t(_td(c, c))["reward"].item() == pytest.approx(2.0)
    assert t(_td(corner, corner))["reward"].item() == pytest.approx(-2.0)
    assert t(_td(c, corner))["reward"].item() == pytest.approx(0.0)
    # a centred but unsure detection is not rewarded: that camera counts -1
    assert t(_td(c, c, cl=0.2))["reward"].item() == pytest.approx(0.0)
    assert t(_td(c, c, cl=0.2, cr=0.1))["reward"].item() == pytest.approx(-2.0)
    lenient = FixationReward(64, fallback=0.0, min_confidence=0.1)
    assert lenient(_td(c, c, cl=0.05))["reward"].item() == pytest.approx(1.0)
    trusting = FixationReward(64, confidence_keys=None)
    assert trusting(_td(c, c, cl=0.0, cr=0.0))["reward"].item() == pytest.approx(2.0)


def test_hand_target_keys_and_dtype():
    t = FixationReward(32, target="hand")
    assert t.in_keys == ["hand_px_left", "hand_px_right", "hand_conf_left", "hand_conf_right"]
    td = TensorDict({"hand_px_left": torch.full((5, 2), 15.5), "hand_px_right": torch.full((5, 2), 15.5),
                     "hand_conf_left": torch.ones(5, 1), "hand_conf_right": torch.ones(5, 1)}, batch_size=[5])
    r = t(td)["reward"]
    assert r.shape == (5, 1) and r.dtype == torch.float32 and torch.allclose(r, torch.full((5, 1), 2.0))


def test_forward_on_transition_batch():
    c, corner = [31.5, 31.5], [0.0, 0.0]
    batch = _td(corner, corner, batch=(4,))
    batch["next"] = _td(c, c, batch=(4,))
    out = FixationReward(64)(batch)
    assert torch.allclose(out["next", "reward"], torch.full((4, 1), 2.0))
    assert "reward" not in out.keys()                              # a reward belongs to the transition
    obs = FixationReward(64, out_key="fixation_reward")(batch)
    assert torch.allclose(obs["fixation_reward"], torch.full((4, 1), -2.0))
    assert torch.allclose(obs["next", "fixation_reward"], torch.full((4, 1), 2.0))
    with pytest.raises(KeyError, match="object_px_left"):
        FixationReward(64)(TensorDict({"q_camera": torch.zeros(3)}, batch_size=[]))


def test_reward_spec_and_observation_spec():
    env = TransformedEnv(BlobEnv(image_size=32), Compose(DifferenceDetector(), FixationReward(32, target="hand")))
    check_env_specs(env)
    spec = env.full_reward_spec["reward"]
    assert isinstance(spec, Bounded) and spec.space.low.item() == -2 and spec.space.high.item() == 2
    env2 = TransformedEnv(BlobEnv(image_size=32),
                          Compose(DifferenceDetector(), FixationReward(32, target="hand", out_key="fix_r")))
    check_env_specs(env2)
    assert env2.reward_key == "reward" and "fix_r" in env2.observation_spec.keys()


def test_validation():
    with pytest.raises(ValueError, match="fallback"):
        FixationReward(64, fallback=-3.0)
    with pytest.raises(ValueError, match="target"):
        FixationReward(64, target="ball")
    with pytest.raises(ValueError, match="confidence key"):
        FixationReward(64, position_keys=("a", "b"), confidence_keys=("c",))
