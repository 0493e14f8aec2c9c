"""TorchRL's conventions on every public transform: in_keys= / out_keys=, clone(), done-spec inputs."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import check_env_specs

from stagewise_trl.models import ConvAutoencoder, HandEyeMLP
from stagewise_trl.tasks import make_env
from stagewise_trl.transforms import (
    AnomalyDetector,
    CameraSpaceShaping,
    CartesianShaping,
    ContactBacktrack,
    DifferenceDetector,
    DownsampleImages,
    FixationReward,
    FollowingCameraSpaceShaping,
    HandEyeLookup,
    SparsePenalty,
)

AE = ConvAutoencoder(image_size=32)
# each transform built by name and by TorchRL's in_keys / out_keys: the same keys either way
SPELLINGS = [
    (lambda: HandEyeLookup(HandEyeMLP(), "q", "v"), lambda: HandEyeLookup(HandEyeMLP(), in_keys=["q"], out_keys=["v"])),
    (lambda: SparsePenalty("t", out_key="r"), lambda: SparsePenalty(in_keys="t", out_keys=["r"])),
    (lambda: CameraSpaceShaping([0.0, 0.0, 0.0], q_virt_key="v", touch_key="t"),
     lambda: CameraSpaceShaping([0.0, 0.0, 0.0], in_keys=["v", "t"])),
    (lambda: CameraSpaceShaping(q_fix_key="f", q_virt_key="v"), lambda: CameraSpaceShaping(in_keys=["v", "f", "palm_touch"])),
    (lambda: FollowingCameraSpaceShaping([0.0] * 3, [0.0] * 3, q_virt_key="v", object_gaze_key="g", touch_key="t"),
     lambda: FollowingCameraSpaceShaping([0.0] * 3, [0.0] * 3, in_keys=["v", "g", "t"])),
    (lambda: CartesianShaping("p", ("a", "b"), touch_key="t"), lambda: CartesianShaping(in_keys=["p", ("a", "b"), "t"])),
    (lambda: ContactBacktrack(q_key="q", blocked_key="b", flag_key="f"),
     lambda: ContactBacktrack(in_keys=["q", "b"], out_keys=["f"])),
    (lambda: DownsampleImages(["a", "b"]), lambda: DownsampleImages(in_keys=["a", "b"], out_keys=["a", "b"])),
    (lambda: AnomalyDetector(AE, position_keys=["p1", "p2"], confidence_keys=["c1", "c2"]),
     lambda: AnomalyDetector(AE, out_keys=["p1", "p2", "c1", "c2"])),
    (lambda: DifferenceDetector(["b1", "b2"], ["a1", "a2"], ["p1", "p2"], ["c1", "c2"]),
     lambda: DifferenceDetector(in_keys=["b1", "b2", "a1", "a2"], out_keys=["p1", "p2", "c1", "c2"])),
    (lambda: FixationReward(32, ["p1", "p2"], ["c1", "c2"], out_key="r"),
     lambda: FixationReward(32, in_keys=["p1", "p2", "c1", "c2"], out_keys=["r"])),
]


@pytest.mark.parametrize("by_name, by_convention", SPELLINGS)
def test_in_keys_and_out_keys_name_the_same_keys_as_the_named_arguments(by_name, by_convention):
    a, b = by_name(), by_convention()
    assert (a.in_keys, a.out_keys) == (b.in_keys, b.out_keys)


@pytest.mark.parametrize("build, message", [
    (lambda: HandEyeLookup(HandEyeMLP(), in_key="x", in_keys=["y"]), "in_keys=.* or by name \\(in_key=...\\)"),
    (lambda: SparsePenalty(in_keys=["a", "b"]), "in_keys holds 2 key\\(s\\), expected 1: touch_key"),
    (lambda: CartesianShaping(in_keys=["a"]), "expected 3: palm_key, target_key, touch_key"),
    (lambda: DifferenceDetector(in_keys=["a", "b"]), "expected 4: before_keys \\(2\\), after_keys \\(2\\)"),
    (lambda: ContactBacktrack(q_key="x", in_keys=["a", "b"]), "not both"),
    (lambda: DownsampleImages(["a"], out_keys=["b", "c"]), "one out_key per in_key"),
])
def test_a_wrong_in_keys_names_the_layout(build, message):
    with pytest.raises(ValueError, match=message):
        build()


def test_a_cloned_contact_backtrack_has_its_own_buffers():
    env = TransformedEnv(make_env("touch", num_envs=2, seed=0), ContactBacktrack())
    env.rollout(5)
    assert env.transform.counts.tolist() == [5, 5]
    clone = env.transform.clone()
    eval_env = TransformedEnv(make_env("touch", num_envs=2, seed=1), clone)
    eval_env.reset()
    assert clone.counts.tolist() == [1, 1] and env.transform.counts.tolist() == [5, 5]
    eval_env.rollout(2)  # the clone fills its own buffers
    assert clone.counts.tolist() == [3, 3] and env.transform.counts.tolist() == [5, 5]


@pytest.mark.parametrize("reward", [lambda: SparsePenalty(touch_key="terminated"),
                                    lambda: CartesianShaping(touch_key="terminated"),
                                    lambda: CameraSpaceShaping([0.5, 0.1, -0.1], touch_key="terminated"),
                                    lambda: FollowingCameraSpaceShaping([0.5, 0.1, -0.1], [0.5, 0.1, -0.1],
                                                                        touch_key="terminated")])
def test_a_reward_reads_a_touch_flag_from_the_done_spec(reward):
    base = make_env("touch", num_envs=2, seed=0)
    needs_q_virt = isinstance(reward(), (CameraSpaceShaping, FollowingCameraSpaceShaping))
    transforms = [HandEyeLookup(HandEyeMLP())] if needs_q_virt else []
    env = TransformedEnv(base, Compose(*transforms, reward()))
    check_env_specs(env)
    td = env.rollout(3)
    assert td["next", "reward"].shape == (2, 3, 1) and torch.isfinite(td["next", "reward"]).all()


def test_the_palm_touch_hint_appears_only_where_palm_touch_is_an_input():
    env = make_env("object_fixation", image_size=32)
    with pytest.raises(KeyError, match="the touch env emits 'palm_touch'"):
        _ = TransformedEnv(env, SparsePenalty()).reward_spec
    with pytest.raises(KeyError) as err:
        _ = TransformedEnv(make_env("object_fixation", image_size=32), SparsePenalty("my_flag")).reward_spec
    assert "palm_touch" not in str(err.value) and "my_flag" in str(err.value)
