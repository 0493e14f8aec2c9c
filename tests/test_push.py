"""The push task: a new terminal event on the touch scene, and nothing else new (paper §V's claim).

The event: the ball moved ``push_distance`` along ``push_direction`` with the palm pad the last link
that touched it. Scripted pushes (privileged positions) check its geometry in both env paths, bit for
bit; the unchanged rewards compose with it through their touch-flag key.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from palm_control import jacobian_step
from test_vector_touch import assert_same
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import check_env_specs

from stagewise_trl.config import ConfigError
from stagewise_trl.models import HandEyeMLP
from stagewise_trl.stages.touch import TouchConfig, make_reward, push_goal_q
from stagewise_trl.tasks import make_env, scene
from stagewise_trl.tasks.touch import EVENT_FLAGS
from stagewise_trl.transforms import C_CAM, CameraSpaceShaping, FollowingCameraSpaceShaping


def _palm_xy() -> tuple[float, float]:
    palm = make_env("touch", seed=0).reset()["privileged", "palm_pos"].numpy()
    return float(palm[0]), float(palm[1])


def _scripted_push(velocity, direction, steps: int = 160, keep_all: bool = False):
    """Lower the P1 palm onto a ball under it, then move it by ``velocity`` (m per step), in both env paths.

    Returns the last observation (``keep_all``: every transition, stacked as a replay batch) and the last step."""
    options = dict(seed=0, ball_xy=_palm_xy(), touch_event="push", push_direction=direction, episode_length=steps)
    ref, vec = make_env("touch", **options), make_env("touch", vectorized=True, **options)
    td_ref, td_vec = ref.reset(), vec.reset()
    physics, bound = ref.dm_envs[0].physics, float(ref.action_spec.space.high[0])
    pressed, transitions = False, []
    for step in range(steps):
        pressed = pressed or td_ref["palm_touch"].item()
        v = np.asarray(velocity if pressed else (0.0, 0.0, -0.01))
        action = torch.as_tensor(jacobian_step(physics, v, bound), dtype=torch.float32)
        td_ref["action"], td_vec["action"] = action, action.clone()
        full = ref.step(td_ref)
        out_ref, out_vec = full["next"], vec.step(td_vec)["next"]
        assert_same(out_ref, out_vec, f"push step {step}")  # the event is bit-equal in both paths
        transitions.append(full.exclude("reward").clone())  # a stored transition: its reward under "next"
        td_ref, td_vec = out_ref, out_vec
        if out_ref["done"].item():
            break
    return (torch.stack(transitions) if keep_all else td_ref), step


def test_a_sideways_palm_push_is_the_event_and_ends_the_episode():
    td, step = _scripted_push((0.0, 0.004, -0.004), direction=(0.0, 1.0))
    assert td["ball_pushed"].item() and td["terminated"].item() and step < 150
    assert 0.05 <= td["privileged", "ball_displacement"].item() < 0.06
    assert not td["privileged", "other_contact_object"].item()


def test_a_push_along_another_direction_is_no_push():
    td, _ = _scripted_push((0.0, 0.004, -0.004), direction=(1.0, 0.0), steps=120)  # sideways, scored along +x
    assert not td["ball_pushed"].any() and not td["terminated"].item()
    assert abs(td["privileged", "ball_displacement"].item()) < 0.05


def test_a_push_finished_by_the_fingers_is_no_palm_push():
    # rolling the ball away (+x) under a palm-down hand: the fingers meet it after ≈ 3 cm, then carry it on
    td, _ = _scripted_push((0.004, 0.0, -0.004), direction=(1.0, 0.0), steps=150)
    assert td["privileged", "ball_displacement"].item() >= 0.05  # moved far enough ...
    assert not td["ball_pushed"].item() and not td["terminated"].item()  # ... but another link touched it last


@pytest.mark.parametrize("reward", ["r_cam", "r_cart", "r_sparsePen"])
def test_the_unchanged_rewards_compose_with_the_push_event(reward):
    env = make_env("touch", num_envs=2, seed=0, touch_event="push")
    transforms = make_reward(reward, q_fix=torch.tensor([0.5, -0.2, -0.1]), f_eta=HandEyeMLP(),
                             touch_key=EVENT_FLAGS["push"])
    env = TransformedEnv(env, Compose(*transforms))
    check_env_specs(env)
    assert EVENT_FLAGS["push"] in env.transform[-1].in_keys
    assert torch.isfinite(env.rollout(5)["next", "reward"]).all()


@pytest.mark.parametrize("options, message", [
    (dict(touch_event="pull"), "unknown touch_event 'pull'; valid: palm, strict, push"),
    (dict(touch_event="push", push_distance=0.0), "push_distance"),
    (dict(touch_event="push", push_distance=-1.0), "push_distance"),
    (dict(touch_event="push", push_direction=(0.0, 0.0)), "finite, non-zero"),
    (dict(touch_event="push", push_direction=(1.0,)), "2 numbers"),
    (dict(touch_event="push", push_distance=0.5), "off the table"),
    (dict(touch_event="push", ball_xy=(0.6, 0.3), push_direction=(0.0, 1.0), push_distance=0.2), "off the table"),
])
def test_a_bad_push_fails_at_construction_naming_what_is_valid(options, message):
    with pytest.raises(ValueError, match=message):
        make_env("touch", **options)


def test_the_following_target_stays_with_the_pushed_ball():
    # the paper's r_cam target stays where the ball lay; the following one moves with the ball, so the
    # palm pushing it is nearer the following target (analytic gazes at the hand and ball: no f_eta)
    td, _ = _scripted_push((0.0, 0.004, 0.0), (0.0, 1.0))
    assert td["ball_pushed"].item()
    start = torch.as_tensor(scene.fixation_angles(np.array([*_palm_xy(), scene.TABLE_HEIGHT + scene.BALL_RADIUS])),
                            dtype=torch.float32)
    hand = ("privileged", "hand_fixation_q_camera")
    fixed = CameraSpaceShaping(start, q_virt_key=hand, touch_key="ball_pushed")
    following = FollowingCameraSpaceShaping(start, start, q_virt_key=hand, touch_key="ball_pushed")
    moved = float(torch.linalg.vector_norm(td["privileged", "object_fixation_q_camera"] - start))
    assert moved > 0.05                                    # the push moved the gaze at the ball
    assert following.distance(td).item() < fixed.distance(td).item() - 0.5 * moved


def test_the_following_target_is_r_cams_with_a_fixed_ball_only():
    with pytest.raises(ConfigError, match=r"target_follows_ball.*reward='r_cart'"):
        TouchConfig(reward="r_cart", target_follows_ball=True)
    with pytest.raises(ConfigError, match=r"target_follows_ball.*ball='random'"):
        TouchConfig(ball="random", target_follows_ball=True)
    transforms = make_reward("r_cam", q_fix=torch.zeros(3), f_eta=HandEyeMLP(), q_start=torch.zeros(3))
    assert isinstance(transforms[-1], FollowingCameraSpaceShaping)


@pytest.mark.parametrize("reward", ["r_cam", "r_cam_oracle", "r_cart"])
def test_shaping_off_in_contact_lifts_only_the_shaping_at_the_steps_the_palm_touches_the_ball(reward):
    # a scripted push: the palm on the ball for a stretch of steps, then the push event
    td, _ = _scripted_push((0.0, 0.004, 0.0), (0.0, 1.0), keep_all=True)
    contact = td["next", "palm_touch"]
    assert contact.any() and not contact.all()  # both kinds of step are in the rollout
    options = dict(q_fix=torch.tensor([0.5, -0.2, -0.1]), f_eta=HandEyeMLP(), touch_key=EVENT_FLAGS["push"])
    paper, gated = (TransformedEnv(make_env("touch", touch_event="push"),  # specs: the gate adds an input only
                                   Compose(*make_reward(reward, **options, contact_key=key)))
                    for key in (None, "palm_touch"))
    check_env_specs(gated)
    assert gated.transform[-1].in_keys == [*paper.transform[-1].in_keys, "palm_touch"]
    # relabelled from the stored transitions, as a replay batch is
    base, lifted = (env.transform(td.clone())["next", "reward"] for env in (paper, gated))
    sparse = td["next", "ball_pushed"].float()
    assert torch.equal(lifted[~contact], base[~contact])    # away from the ball: the paper's reward
    assert torch.equal(lifted[contact], sparse[contact])    # on it: only the event's r_sparse
    assert (base[contact] < sparse[contact]).all()          # where the paper's shaping still pulled


def test_shaping_off_in_contact_is_for_a_shaped_push_only():
    with pytest.raises(ConfigError, match=r"shaping_off_in_contact.*touch_event='palm'.*valid: touch_event='push'"):
        TouchConfig(shaping_off_in_contact=True)
    with pytest.raises(ConfigError, match=r"shaping_off_in_contact.*reward='r_sparsePen'"):
        TouchConfig(touch_event="push", reward="r_sparsePen", shaping_off_in_contact=True)
    assert TouchConfig(touch_event="push", reward="r_cart", shaping_off_in_contact=True).shaping_off_in_contact


def test_the_goal_term_grows_as_the_ball_travels_to_the_push_goal():
    # a scripted push along +y: the gaze at the ball moves to the gaze at the goal 5 cm further
    batch, _ = _scripted_push((0.0, 0.004, 0.0), (0.0, 1.0), keep_all=True)
    cfg = TouchConfig(ball_xy=_palm_xy(), touch_event="push", push_direction=(0.0, 1.0), target_follows_ball=True,
                      push_goal_term=True)
    goal = push_goal_q(cfg)
    start = torch.as_tensor(scene.fixation_angles(np.array([*_palm_xy(), scene.TABLE_HEIGHT + scene.BALL_RADIUS])),
                            dtype=torch.float32)
    options = dict(q_virt_key=("privileged", "hand_fixation_q_camera"), touch_key="ball_pushed")
    hand_only = FollowingCameraSpaceShaping(start, start, **options)
    with_goal = FollowingCameraSpaceShaping(start, start, q_goal=goal, **options)
    gaze = batch["next", "privileged", "object_fixation_q_camera"]
    distance = torch.linalg.vector_norm(goal - gaze, dim=-1, keepdim=True)
    assert distance[-1].item() < 0.2 * distance[0].item()  # the pushed ball ends near the goal ...
    assert distance[0].item() > 0.05                        # ... which is seen a few degrees from its start
    rewards = [t(batch.clone())["next", "reward"] for t in (hand_only, with_goal)]  # relabelled as a replay batch
    torch.testing.assert_close(rewards[1] - rewards[0], C_CAM * distance)
    env = TransformedEnv(make_env("touch", touch_event="push", ball_xy=_palm_xy()), Compose(with_goal))
    check_env_specs(env)
    td = env.rollout(3)
    expected = with_goal.reward(td["next"].exclude("reward"))
    torch.testing.assert_close(td["next", "reward"], expected)  # the env's reward is the relabelled one


def test_the_goal_term_is_for_r_cams_following_target_at_pushing():
    with pytest.raises(ConfigError, match=r"push_goal_term.*touch_event='palm'.*valid: touch_event='push'"):
        TouchConfig(push_goal_term=True)
    with pytest.raises(ConfigError, match=r"push_goal_term.*target_follows_ball=False"):
        TouchConfig(touch_event="push", push_goal_term=True)
    with pytest.raises(ValueError, match="c_goal"):
        FollowingCameraSpaceShaping(torch.zeros(3), torch.zeros(3), q_goal=torch.zeros(3), c_goal=0.5)
    with pytest.raises(ConfigError, match="push_goal_slope must be < 0"):
        TouchConfig(touch_event="push", target_follows_ball=True, push_goal_term=True, push_goal_slope=0.0)
    transforms = make_reward("r_cam", q_fix=torch.zeros(3), f_eta=HandEyeMLP(), q_start=torch.zeros(3),
                             q_goal=torch.ones(3), c_goal=-0.5)
    assert torch.equal(transforms[-1].q_goal, torch.ones(3)) and transforms[-1].c_goal == -0.5
