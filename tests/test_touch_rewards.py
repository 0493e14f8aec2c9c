"""Stage-3 rewards (r_sparsePen, r_cam, r_cart) and the contact backtrack, on the touch env.

Scripted arms from the P1 pose (measured on this scene): "press" (+5 deg a step on the shoulder
pitch j2) pushes the hand into the table and is ``blocked`` after about 10 steps; "reach" (yaw
j1 by 4.5 deg until 8 deg, then j2 +5 deg, j6 -1 deg) touches the ball with the palm after about
11 steps, which ends that robot's episode.
"""

from __future__ import annotations

import functools
import math
from collections import deque

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import (
    Bounded,
    LazyTensorStorage,
    SamplerWithoutReplacement,
    TensorDictReplayBuffer,
    Unbounded,
)
from torchrl.envs import (
    Compose,
    ExcludeTransform,
    ExplorationType,
    ParallelEnv,
    SerialEnv,
    TransformedEnv,
    set_exploration_type,
)
from torchrl.envs.utils import check_env_specs

from stagewise_trl.tasks import make_env
from stagewise_trl.transforms import (
    C_CAM,
    C_CART,
    CameraSpaceShaping,
    CartesianShaping,
    ContactBacktrack,
    FollowingCameraSpaceShaping,
    HandEyeLookup,
    SparsePenalty,
)

torch.set_num_threads(1)

STEP = math.radians(5.0)               # the touch env's default action bound
Q_FIX = (0.5764, -0.2909, -0.1778)     # analytic fixation of the default ball (rad)
PRESS, REACH, STILL = "press", "reach", "still"


class Scripted(nn.Module):
    """Per-robot open-loop arms (see the module docstring); a fresh action tensor every call."""

    def __init__(self, kinds):
        super().__init__()
        self.kinds = list(kinds)

    def forward(self, q_robot):
        q = q_robot.reshape(-1, 7)
        a = torch.zeros_like(q)
        for i, kind in enumerate(self.kinds):
            if kind == PRESS:
                a[i, 1] = STEP
            elif kind == REACH:
                if q[i, 0] < math.radians(8.0):
                    a[i, 0] = math.radians(4.5)
                else:
                    a[i, 1], a[i, 5] = STEP, -math.radians(1.0)
        return a.reshape(q_robot.shape)


def scripted(*kinds):
    return TensorDictModule(Scripted(kinds), in_keys=["q_robot"], out_keys=["action"])


def hand_eye():
    """A fixed linear stand-in for f_eta: q_virt moves with every joint, so r_cam varies."""
    torch.manual_seed(0)
    return nn.Linear(7, 3)


# transforms are built per env (a transform has one parent); module-level for ParallelEnv workers
def r_sparse_pen():
    return SparsePenalty()


def r_cam():
    return Compose(HandEyeLookup(hand_eye()), CameraSpaceShaping(Q_FIX))


def r_cam_observation():
    return Compose(HandEyeLookup(hand_eye()), CameraSpaceShaping(Q_FIX, out_key="r_cam"))


def r_cam_oracle():
    return CameraSpaceShaping(q_fix_key=("privileged", "object_fixation_q_camera"),
                              q_virt_key=("privileged", "hand_fixation_q_camera"))


def r_cam_following():
    # stage 1's q_fix 0.05 rad off the analytic gaze at the ball's start, as a learned one is
    return Compose(HandEyeLookup(hand_eye()),
                   FollowingCameraSpaceShaping([q + 0.05 for q in Q_FIX], Q_FIX))


def r_cart():
    return CartesianShaping()


REWARDS = [r_sparse_pen, r_cam, r_cam_observation, r_cam_oracle, r_cam_following, r_cart]
WRITES = {r_sparse_pen: [("next", "reward")], r_cam: ["q_virt", ("next", "q_virt"), ("next", "reward")],
          r_cam_following: ["q_virt", ("next", "q_virt"), ("next", "reward")],
          r_cam_observation: ["q_virt", ("next", "q_virt"), "r_cam", ("next", "r_cam")],
          r_cam_oracle: [("next", "reward")], r_cart: [("next", "reward")]}


def transformed_touch(make_transform, num_envs=1, seed=0, **options):
    return TransformedEnv(make_env("touch", num_envs=num_envs, seed=seed, **options), make_transform())


# -- values against hand computation ----------------------------------------------------------------
def _obs(**values):
    batch = next(iter(values.values())).shape[:-1]
    return TensorDict({k: torch.as_tensor(v) for k, v in values.items()}, batch_size=batch)


def test_sparse_penalty_values_and_spec():
    td = _obs(palm_touch=torch.tensor([[True], [False]]))
    r = SparsePenalty()(td)["reward"]
    assert r.dtype == torch.float32 and torch.equal(r, torch.tensor([[1.0], [-0.0125]]))
    assert torch.equal(SparsePenalty(penalty=0.0)(td)["reward"], torch.tensor([[1.0], [0.0]]))  # r_sparse (eq. 8)
    env = transformed_touch(r_sparse_pen)
    spec = env.full_reward_spec["reward"]
    assert isinstance(spec, Bounded) and spec.dtype == torch.float32
    assert spec.space.low.item() == pytest.approx(-0.0125) and spec.space.high.item() == 1.0


def test_camera_space_shaping_euclidean_plus_sparse():
    q_fix = torch.tensor(Q_FIX)
    # offsets of norm 0.5 (3-4-5) and 2.0: the term is linear in the distance, not squared
    q_virt = torch.stack([q_fix + torch.tensor([0.3, 0.4, 0.0]), q_fix + torch.tensor([0.0, 0.0, 2.0]), q_fix])
    td = _obs(q_virt=q_virt, palm_touch=torch.tensor([[False], [False], [True]]))
    r = CameraSpaceShaping(Q_FIX)(td)["reward"]
    torch.testing.assert_close(r, torch.tensor([[-0.5 / 30], [-2.0 / 30], [1.0]]))
    assert C_CAM == pytest.approx(-1 / 30)
    td["palm_touch"] = torch.tensor([[True], [True], [True]])          # touch: +1 on top of the shaping
    torch.testing.assert_close(CameraSpaceShaping(Q_FIX)(td)["reward"], torch.tensor([[1 - 0.5 / 30], [1 - 2.0 / 30], [1.0]]))
    torch.testing.assert_close(CameraSpaceShaping(Q_FIX, c_cam=-0.1)(td)["reward"][0], torch.tensor([0.95]))


def test_camera_space_shaping_nested_keys_and_key_target():
    # the r_cam_oracle ablation: both angles read from privileged, a per-robot target
    fix = torch.tensor([[0.1, 0.2, 0.3], [0.0, 0.0, 0.0]])
    hand = torch.tensor([[0.1, 0.2, 0.3], [0.0, 0.6, 0.8]])
    td = TensorDict({"privileged": {"object_fixation_q_camera": fix, "hand_fixation_q_camera": hand},
                     "palm_touch": torch.zeros(2, 1, dtype=torch.bool)}, batch_size=[2])
    t = r_cam_oracle()
    assert t.in_keys == [("privileged", "hand_fixation_q_camera"), ("privileged", "object_fixation_q_camera"),
                         "palm_touch"]
    torch.testing.assert_close(t(td)["reward"], torch.tensor([[0.0], [-1.0 / 30]]))
    assert t.q_fix is None and t.q_fix_key == ("privileged", "object_fixation_q_camera")


def test_following_target_moves_as_the_gaze_at_the_object_moves():
    # q_fix keeps stage 1's offset from the analytic start gaze; the target moves by the gaze's motion
    q_start, q_fix = torch.tensor(Q_FIX), torch.tensor(Q_FIX) + torch.tensor([0.0, 0.1, 0.0])
    moved = torch.tensor([0.0, 0.3, 0.4])
    gaze = torch.stack([q_start, q_start + moved])
    q_virt = torch.stack([q_fix, q_fix])                   # the hand where the ball lay
    td = TensorDict({"q_virt": q_virt, "privileged": {"object_fixation_q_camera": gaze},
                     "ball_pushed": torch.tensor([[False], [True]])}, batch_size=[2])
    t = FollowingCameraSpaceShaping(q_fix, q_start, touch_key="ball_pushed")
    # at the start the term is 0; after the ball's gaze moved by 0.5 rad the hand is 0.5 rad behind
    torch.testing.assert_close(t(td)["reward"], torch.tensor([[0.0], [1.0 - 0.5 / 30]]))
    assert t.in_keys == ["q_virt", ("privileged", "object_fixation_q_camera"), "ball_pushed"]
    assert set(dict(t.named_buffers())) == {"q_fix", "q_start"} and t.c_cam == pytest.approx(C_CAM)
    with pytest.raises(ValueError, match=r"q_start must have shape \(3,\).*got \(2,\)"):
        FollowingCameraSpaceShaping(Q_FIX, [0.0, 0.0])


def test_q_fix_is_a_buffer():
    t = CameraSpaceShaping(Q_FIX)
    assert "q_fix" in dict(t.named_buffers()) and t.state_dict()["q_fix"].tolist() == pytest.approx(list(Q_FIX))
    assert t.q_fix.dtype == torch.float32 and t.c_cam == pytest.approx(C_CAM)
    given = torch.tensor(Q_FIX)
    t2 = CameraSpaceShaping(given)
    given.zero_()                                       # the caller's tensor is copied, not aliased
    assert t2.q_fix.tolist() == pytest.approx(list(Q_FIX))


def test_cartesian_shaping_values():
    palm = torch.tensor([[0.6, 0.0, 1.0], [0.6, 0.1, 0.84]])
    ball = torch.tensor([[0.6, 0.1, 0.795], [0.6, 0.1, 0.795]])
    td = TensorDict({"privileged": {"palm_pos": palm, "object_pos": ball},
                     "palm_touch": torch.tensor([[False], [True]])}, batch_size=[2])
    expected = torch.tensor([[-math.hypot(0.1, 0.205) / 40], [1 - 0.045 / 40]])
    torch.testing.assert_close(CartesianShaping()(td)["reward"], expected)
    assert C_CART == pytest.approx(-1 / 40)


def test_validation_errors_name_the_value():
    with pytest.raises(ValueError, match=r"c_cam must be a finite number < 0 \(paper: c_cam < 0, Table I: .*\), got 0.1"):
        CameraSpaceShaping(Q_FIX, c_cam=0.1)
    with pytest.raises(ValueError, match="c_cam"):
        CameraSpaceShaping(Q_FIX, c_cam=0.0)
    with pytest.raises(ValueError, match=r"c_cart .*got 0.025"):
        CartesianShaping(c_cart=0.025)
    with pytest.raises(ValueError, match=r"shape \(3,\).*got \(2, 3\)"):
        CameraSpaceShaping(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="finite"):
        CameraSpaceShaping([0.0, float("nan"), 0.0])
    with pytest.raises(ValueError, match="exactly one"):
        CameraSpaceShaping()
    with pytest.raises(ValueError, match="exactly one"):
        CameraSpaceShaping(Q_FIX, q_fix_key="q_fix")
    with pytest.raises(ValueError, match=r"penalty .*got 0.5"):
        SparsePenalty(penalty=0.5)


def test_missing_input_key_names_it_and_the_keys_present():
    td = _obs(q_robot=torch.zeros(2, 7), palm_touch=torch.zeros(2, 1, dtype=torch.bool))
    with pytest.raises(KeyError, match=r"HandEyeLookup.*missing input key\(s\) \['q_virt'\].*"
                                       r"holds \['palm_touch', 'q_robot'\]"):
        CameraSpaceShaping(Q_FIX)(td)
    with pytest.raises(KeyError, match=r"missing input key\(s\) \[\('privileged', 'palm_pos'\), "
                                       r"\('privileged', 'object_pos'\)\].*q_robot"):
        CartesianShaping()(td)
    # in an env it fails when the specs are built, not at the first step
    with pytest.raises(KeyError, match=r"q_virt.*in the observation spec"):
        check_env_specs(TransformedEnv(make_env("touch"), CameraSpaceShaping(Q_FIX)))
    with pytest.raises(ValueError, match=r"'q_robot' has 7 values.*target has 3"):
        check_env_specs(TransformedEnv(make_env("touch"), CameraSpaceShaping(Q_FIX, q_virt_key="q_robot")))


# -- specs: TransformedEnv, Compose, SerialEnv, ParallelEnv -------------------------------------------
@pytest.mark.parametrize("make_transform", REWARDS)
@pytest.mark.parametrize("num_envs", [1, 3])
def test_specs_in_transformed_env(make_transform, num_envs):
    env = transformed_touch(make_transform, num_envs=num_envs)
    check_env_specs(env)
    assert env.reward_key == "reward"                    # never a second reward key
    # Bounded where the range is known (r_sparsePen), else Unbounded (the shaping terms; the
    # observation variant leaves the env's own reward spec)
    expected = Bounded if make_transform is r_sparse_pen else Unbounded
    spec = env.full_reward_spec["reward"]
    assert isinstance(spec, expected) and spec.shape == (*env.batch_size, 1) and spec.dtype == torch.float32
    if make_transform is r_cam_observation:
        spec = env.observation_spec["r_cam"]
        assert isinstance(spec, Unbounded) and spec.shape == (*env.batch_size, 1) and spec.dtype == torch.float32


@pytest.mark.parametrize("make_transform", REWARDS)
def test_specs_in_serial_and_parallel_env(make_transform):
    make = functools.partial(transformed_touch, make_transform)
    serial = SerialEnv(2, make)
    check_env_specs(serial)
    serial.close()
    parallel = ParallelEnv(2, make, mp_start_method="fork")
    try:
        check_env_specs(parallel)
        out = parallel.rollout(3, scripted(PRESS, STILL))
        assert out["next", "reward"].shape == (2, 3, 1)
    finally:
        parallel.close()


def test_all_touch_transforms_in_one_compose():
    t = Compose(HandEyeLookup(hand_eye()), CameraSpaceShaping(Q_FIX, out_key="r_cam"),
                CartesianShaping(out_key="r_cart"), SparsePenalty(), ContactBacktrack())
    env = TransformedEnv(make_env("touch", num_envs=2, seed=0), t)
    check_env_specs(env)
    out = env.rollout(14, scripted(PRESS, REACH), break_when_any_done=False)
    nxt = out["next"]
    # the reward is r_sparsePen; r_cam and r_cart are observations computed as by hand
    assert torch.equal(nxt["reward"].unique(), torch.tensor([-0.0125, 1.0]))
    dist = torch.linalg.vector_norm(torch.tensor(Q_FIX) - nxt["q_virt"], dim=-1, keepdim=True)
    torch.testing.assert_close(nxt["r_cam"], C_CAM * dist + nxt["palm_touch"].float())
    dist = torch.linalg.vector_norm(nxt["privileged", "palm_pos"] - nxt["privileged", "object_pos"], dim=-1,
                                    keepdim=True)
    torch.testing.assert_close(nxt["r_cart"], C_CART * dist + nxt["palm_touch"].float())
    assert nxt["backtracked"][0].any() and not nxt["backtracked"][1].any()


# -- replay batches give the online values ------------------------------------------------------------
@pytest.mark.parametrize("make_transform", REWARDS)
def test_replay_relabel_equals_online(make_transform):
    env = transformed_touch(make_transform, num_envs=2)
    online = env.rollout(25, scripted(PRESS, REACH), break_when_any_done=False).reshape(-1)
    assert online["next", "palm_touch"].any()             # the compared data holds a touch (+1)
    written = WRITES[make_transform]
    stored = online.exclude(*written)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), sampler=SamplerWithoutReplacement(shuffle=False),
                                transform=make_transform(), batch_size=online.numel())
    rb.extend(stored)
    batch = rb.sample()
    expected = online[batch["index"]]
    for key in written:
        if make_transform in (r_cam, r_cam_observation, r_cam_following):
            # f_eta's matmul on 50 rows may round differently from the env's 2 rows (BLAS
            # blocking): equal to float32 rounding, not bit for bit
            torch.testing.assert_close(batch[key], expected[key], rtol=1e-6, atol=1e-7, msg=str(key))
        else:
            assert torch.equal(batch[key], expected[key]), key
    if make_transform is not r_cam_observation:
        assert "reward" not in batch.keys()                # a reward belongs to the transition ("next")
    touched = expected["next", "palm_touch"].squeeze(-1)
    reward_key = ("next", "r_cam") if make_transform is r_cam_observation else ("next", "reward")
    assert (batch[reward_key][touched] > 0.9).all() and (batch[reward_key][~touched] < 0).all()


# -- ContactBacktrack ---------------------------------------------------------------------------------
def reference_actions(rollout, policy_actions, k, bound=STEP):
    """Independent re-computation of the executed actions from a rollout without resets."""
    q, blocked = rollout["q_robot"], rollout["blocked"].squeeze(-1)
    nq, nblocked = rollout["next", "q_robot"], rollout["next", "blocked"].squeeze(-1)
    out = policy_actions.clone()
    for robot in range(q.shape[0]):
        buf = deque(maxlen=k)
        if not blocked[robot, 0]:
            buf.append(q[robot, 0])
        for t in range(q.shape[1]):
            if blocked[robot, t] and buf:
                out[robot, t] = (buf[0] - q[robot, t]).clamp(-bound, bound)
            if not nblocked[robot, t]:
                buf.append(nq[robot, t])
    return out


def policy_actions(kinds, rollout):
    """What the scripted policy asked for at each step of a (robots, T) rollout."""
    q, policy = rollout["q_robot"], Scripted(kinds)
    return torch.stack([policy(q[:, t]) for t in range(q.shape[1])], 1)


@pytest.mark.parametrize("kinds", [(PRESS,), (PRESS, STILL)])
def test_backtrack_when_pressed_into_the_table(kinds):
    env = TransformedEnv(make_env("touch", num_envs=len(kinds), seed=0), ContactBacktrack(buffer_size=4))
    check_env_specs(env)
    out = env.rollout(20, scripted(*kinds))
    if len(kinds) == 1:
        out = out.unsqueeze(0)
    blocked, flag = out["blocked"].squeeze(-1), out["next", "backtracked"].squeeze(-1)
    assert blocked[0].any() and flag[0].any()
    assert torch.equal(flag, blocked)                      # every blocked step had a buffered pose
    wanted = policy_actions(kinds, out)
    executed = reference_actions(out, wanted, k=4)
    assert torch.equal(out["action"], executed)            # the stored action is the executed one
    assert not torch.equal(executed, wanted)
    # heading back: the shoulder that pressed down moves up, towards the older contact-free pose
    assert (out["action"][0][flag[0]][:, 1] < 0).all()
    if len(kinds) == 2:                                    # each robot has its own buffer
        assert not blocked[1].any() and not flag[1].any() and (out["action"][1] == 0).all()
    assert not out["backtracked"][:, 0].any()              # False at reset

    # The stored actions replayed open-loop (no transform) reproduce the trajectory: they are
    # what the env executed. The policy's own actions do not (so this check can fail).
    def replay(actions):
        base = make_env("touch", num_envs=len(kinds), seed=0)
        td, qs = base.reset(), []
        for t in range(actions.shape[1]):
            td = base.step(td.set("action", actions[:, t].reshape(base.action_spec.shape)))["next"]
            qs.append(td["q_robot"].reshape(len(kinds), 7))
        return torch.stack(qs, 1)

    assert torch.equal(replay(out["action"]), out["next", "q_robot"])
    assert not torch.equal(replay(wanted), out["next", "q_robot"])


@pytest.mark.parametrize("mode", ["deterministic", "disabled"])
def test_no_backtrack_in_evaluation(mode):
    env = TransformedEnv(make_env("touch", seed=0), ContactBacktrack(enabled=mode == "deterministic"))
    if mode == "deterministic":
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            out = env.rollout(20, scripted(PRESS))
    else:
        out = env.rollout(20, scripted(PRESS))
    assert out["blocked"].any() and not out["next", "backtracked"].any()
    assert torch.equal(out["action"], policy_actions([PRESS], out.unsqueeze(0))[0])


def test_collector_stores_the_executed_action():
    env = TransformedEnv(make_env("touch", num_envs=2, seed=0), ContactBacktrack())
    collector = Collector(env, scripted(PRESS, STILL), frames_per_batch=40, total_frames=40,
                          auto_register_policy_transforms=False)
    data = next(iter(collector))
    collector.shutdown()
    assert data.shape == (2, 20) and data["next", "backtracked"][0].any()
    wanted = policy_actions((PRESS, STILL), data)
    assert torch.equal(data["action"], reference_actions(data, wanted, k=5))
    flag = data["next", "backtracked"].squeeze(-1)
    assert not torch.equal(data["action"][flag], wanted[flag])


def test_partial_reset_clears_only_that_robots_buffer():
    t = ContactBacktrack(buffer_size=5)
    env = TransformedEnv(make_env("touch", num_envs=2, seed=0), t)
    assert t.counts is None
    env.rollout(8, scripted(STILL, STILL))
    assert t.counts.tolist() == [5, 5]
    out = env.reset(TensorDict({"_reset": torch.tensor([[True], [False]])}, batch_size=[2]))
    assert t.counts.tolist() == [1, 5] and not out["backtracked"].any()
    env.reset()
    assert t.counts.tolist() == [1, 1]


def test_backtrack_around_batched_envs_and_not_inside():
    make = functools.partial(make_env, "touch", seed=0)
    cases = [(SerialEnv(2, make), (PRESS, STILL)), (ParallelEnv(2, make, mp_start_method="fork"), (PRESS, STILL)),
             # batch [2, 2]: two workers of two robots each, every robot its own buffer
             (SerialEnv(2, functools.partial(make, num_envs=2)), (PRESS, STILL, STILL, PRESS))]
    for batched, kinds in cases:
        env = TransformedEnv(batched, ContactBacktrack())
        try:
            check_env_specs(env)
            out = env.rollout(20, scripted(*kinds)).reshape(len(kinds), 20)
            flag = out["next", "backtracked"].squeeze(-1)
            assert [bool(f.any()) for f in flag] == [k == PRESS for k in kinds]
            assert torch.equal(out["action"], reference_actions(out, policy_actions(kinds, out), k=5))
        finally:
            env.close()
    with pytest.raises(RuntimeError, match="outer env"):
        inside = SerialEnv(2, functools.partial(transformed_touch, ContactBacktrack))
        check_env_specs(inside)


def test_backtrack_validation_and_replay_batches():
    with pytest.raises(ValueError, match="buffer_size"):
        ContactBacktrack(buffer_size=0)
    env = TransformedEnv(make_env("touch", num_envs=2, seed=0), ContactBacktrack())
    out = env.rollout(15, scripted(PRESS, STILL))
    stored = out.clone()
    assert torch.equal(ContactBacktrack()(stored)["action"], out["action"])   # a batch is left as stored
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(50), transform=ContactBacktrack(), batch_size=30)
    rb.extend(out.reshape(-1))
    assert torch.equal(rb[:]["action"], out.reshape(-1)["action"])


# -- the r_cam pipeline never reads privileged ---------------------------------------------------------
def without_privileged(env):
    """ExcludeTransform of every leaf under "privileged" (it takes leaf keys, not a sub-spec)."""
    return ExcludeTransform(*[k for k in env.observation_spec.keys(True, True) if k[0] == "privileged"])


def privileged_leaves(td):
    return [k for k in td.keys(True, True) if "privileged" in (k if isinstance(k, tuple) else (k,))]


def r_cam_pipeline(blind: bool):
    base = make_env("touch", num_envs=2, seed=0)
    steps = [HandEyeLookup(hand_eye()), CameraSpaceShaping(Q_FIX), ContactBacktrack()]
    if blind:
        steps.insert(0, without_privileged(base))
    return TransformedEnv(base, Compose(*steps))


def test_r_cam_pipeline_reads_no_privileged_key():
    blind, full = r_cam_pipeline(True), r_cam_pipeline(False)
    check_env_specs(blind)
    assert not privileged_leaves(blind.observation_spec)
    runs = [env.rollout(30, scripted(PRESS, REACH), break_when_any_done=False) for env in (blind, full)]
    assert not privileged_leaves(runs[0]) and privileged_leaves(runs[1])
    # the run exercises every path: shaping, a palm touch (+1) and backtracks
    assert runs[1]["next", "palm_touch"].any() and runs[1]["next", "backtracked"].any()
    assert runs[1]["next", "reward"].unique().numel() > 10
    for key in ["action", ("next", "reward"), ("next", "q_virt"), ("next", "backtracked")]:
        assert torch.equal(runs[0][key], runs[1][key]), key
    # a transform that did read privileged would fail loudly in the blind env, not fall back
    base = make_env("touch")
    with pytest.raises(KeyError, match="palm_pos"):
        check_env_specs(TransformedEnv(base, Compose(without_privileged(base), CartesianShaping())))
