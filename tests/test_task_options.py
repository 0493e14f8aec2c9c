"""Task options: declared once per task (defaults and checks), validated by make_env before building."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from stagewise_trl.tasks import REGISTRY, TASK_OPTIONS, TASKS, load, make_env, make_task, scene

NAN, INF = float("nan"), float("inf")
ALL_TASKS = "object_fixation, hand_fixation, touch, ball_fixation"


def test_registry_task_names_and_defaults_come_from_the_task_classes():
    assert TASKS == ("object_fixation", "hand_fixation", "touch", "ball_fixation")
    for name, cls in REGISTRY.items():
        assert cls.name == name
        fields = {f.name: f.default for f in dataclasses.fields(cls.Options)}
        assert TASK_OPTIONS[name] == fields
        # The declared defaults pass their own checks unchanged.
        assert cls.validate_options(TASK_OPTIONS[name]).as_dict() == TASK_OPTIONS[name]
    assert TASK_OPTIONS["touch"]["episode_length"] == 100 and TASK_OPTIONS["object_fixation"]["episode_length"] == 30
    assert TASK_OPTIONS["ball_fixation"]["ball_xy"] == TASK_OPTIONS["touch"]["ball_xy"] == scene.DEFAULT_BALL_XY


BAD_OPTIONS = [
    (dict(name="grasp"), f"unknown task 'grasp'; valid: {ALL_TASKS}"),
    (dict(name="touch", colour="red"), r"unknown option\(s\) \['colour'\] for task 'touch'; valid: \['action_bound_deg'"),
    (dict(name="ball_fixation", with_object=False), r"unknown option\(s\) \['with_object'\] for task 'ball_fixation'"),
    (dict(name="touch", protocol="P3"), "unknown protocol 'P3'; valid: P1, P2"),
    (dict(name="ball_fixation", initial_gaze="random"), "unknown initial_gaze 'random'; valid: near_target, uniform"),
    (dict(name="object_fixation", action_bound=NAN), r"action_bound must be a finite number > 0 \(rad\), got nan"),
    (dict(name="hand_fixation", action_bound=INF), r"action_bound must be a finite number > 0 \(rad\), got inf"),
    (dict(name="ball_fixation", action_bound=-0.1), r"action_bound must be a finite number > 0 \(rad\), got -0.1"),
    (dict(name="touch", action_bound_deg=NAN), r"action_bound_deg must be a finite number > 0 \(degrees\), got nan"),
    (dict(name="touch", action_bound_deg=INF), r"action_bound_deg must be a finite number > 0 \(degrees\), got inf"),
    (dict(name="touch", ball_xy=(5, 5)),
     r"ball_xy=\(5.0, 5.0\) puts the ball off the table \(x 0.15–0.95, y ±0.5 m\): valid x ≥ 0.35 m, \|y\| ≤ 0.35 m "
     r"and 0.45 ≤ √\(x² \+ y²\) ≤ 0.8 m from the arm base \(got 7.07 m\)"),
    (dict(name="ball_fixation", ball_xy=(0.6, 0.45)), r"ball_xy=\(0.6, 0.45\) is out of the palm's reach: valid x ≥ 0.35"),
    (dict(name="touch", ball_xy=(0.36, 0.0)), r"ball_xy=\(0.36, 0.0\) is out of the palm's reach: .* \(got 0.36 m\)"),
    (dict(name="touch", ball_xy=(0.9, 0.0)), r"ball_xy=\(0.9, 0.0\) is out of the palm's reach"),
    (dict(name="touch", ball_xy=(NAN, 0.1)), r"ball_xy must be 2 finite numbers \(m\), got \(nan, 0.1\)"),
    (dict(name="ball_fixation", ball_xy=(0.6,)), r"ball_xy must be 2 finite numbers \(m\), got \(0.6,\)"),
    (dict(name="touch", camera_pose=(0.0, 2.0, 0.0)),
     r"camera_pose=\(0.0, 2.0, 0.0\) is outside the head's joint range: head_tilt in \[-1.0472, 1.3963\] rad "
     r"\(\[-60, 80\]°\), head_pan_left in \[-1.0472, 1.0472\] rad \(\[-60, 60\]°\)"),
    (dict(name="touch", camera_pose=(0.1, 0.2)), r"camera_pose must be 3 finite numbers \(rad: tilt, pan_left, pan_right\)"),
    (dict(name="touch", episode_length=2.5), "episode_length must be an int ≥ 1, got 2.5"),
    (dict(name="object_fixation", episode_length=0), "episode_length must be an int ≥ 1, got 0"),
    (dict(name="touch", p1_perturbation_deg=-3), r"p1_perturbation_deg must be a finite number ≥ 0 \(degrees\), got -3"),
    (dict(name="touch", p1_perturbation_deg=NAN), r"p1_perturbation_deg must be a finite number ≥ 0 \(degrees\), got nan"),
    (dict(name="object_fixation", image_size=True), "image_size must be an int in 1..1024, got True"),
    (dict(name="touch", image_size=32.0), "image_size must be an int in 1..1024, got 32.0"),
    (dict(name="object_fixation", image_size=0), "image_size must be an int in 1..1024, got 0"),
    (dict(name="touch", render="yes"), "render must be True or False, got 'yes'"),
    (dict(name="object_fixation", with_object=1), "with_object must be True or False, got 1"),
    (dict(name="touch", num_envs=2.0), "num_envs must be an int ≥ 1, got 2.0"),
    (dict(name="touch", num_envs=True), "num_envs must be an int ≥ 1, got True"),
    (dict(name="touch", num_envs=0), "num_envs must be an int ≥ 1, got 0"),
    (dict(name="touch", seed=-1), r"seed must be an int in 0..4294967295, got -1"),
    (dict(name="touch", seed=1.5, num_envs=2), r"seed must be an int in 0..4294967294, got 1.5"),
    (dict(name="touch", ball_pool=((0.6, 0.1), (5, 5)), camera_pool=((0.5, -0.3, -0.2),) * 2),
     r"ball_pool\[1\]: ball_xy=\(5.0, 5.0\) puts the ball off the table"),
    (dict(name="touch", ball_pool=((0.6, 0.1),), camera_pool=((0.5, 2.0, -0.2),)),
     r"camera_pool\[0\]=\(0.5, 2.0, -0.2\) is outside the head's joint range"),
    (dict(name="touch", ball_pool=((0.6, 0.1), (0.55, 0.0)), camera_pool=((0.5, -0.3, -0.2),)),
     "camera_pool needs one gaze per ball_pool position: 2 positions, 1 gazes"),
    (dict(name="touch", ball_pool=0.6, camera_pool=()), r"ball_pool must be a sequence of positions, got 0.6"),
    (dict(name="hand_fixation", action_bound=1e39),
     r"action_bound=1e\+39 rad overflows float32, the dtype of the action spec: valid \|action_bound\| ≤ 3.40282e\+38 rad"),
    (dict(name="touch", action_bound_deg=1e41),
     r"action_bound_deg=1e\+41 degrees \(1.74533e\+39 rad\) overflows float32, the dtype of the action spec: "
     r"valid \|action_bound_deg\| ≤ 1.94967e\+40 degrees"),
    (dict(name="touch", device="x"), r"device must be a torch device of this machine: 'cpu'.*; got 'x'"),
    (dict(name="object_fixation", device=1.5), r"device must be a torch device of this machine: 'cpu'.*; got 1.5"),
]


@pytest.mark.parametrize("kwargs, match", BAD_OPTIONS)
def test_bad_options_fail_in_make_env_before_anything_is_built(kwargs, match):
    with pytest.raises(ValueError, match=match) as caught:
        make_env(**kwargs)
    # Raised by make_env's own checks: no robot's environment was being built.
    frames = {entry.name for entry in caught.traceback}
    assert "make_env" in frames and not frames & {"build", "load", "make_task", "make_environment"}, frames
    assert not any(str(entry.path).endswith("tasks/env.py") for entry in caught.traceback)  # DMControlBatchEnv


@pytest.mark.parametrize("kwargs, match", [kw for kw in BAD_OPTIONS if not {"num_envs", "seed", "device"} & set(kw[0])])
def test_the_same_checks_guard_make_task_and_load(kwargs, match):
    kwargs = dict(kwargs)
    name = kwargs.pop("name")
    with pytest.raises(ValueError, match=match):
        make_task(name, **kwargs)
    with pytest.raises(ValueError, match=match):
        load(name, **kwargs)


def test_option_values_are_normalised():
    task = make_task("touch", ball_xy=np.array([0.5, -0.2]), camera_pose=torch.tensor([0.5, -0.1, 0.1]),
                     image_size=np.int64(32))
    assert task.options.ball_xy == (0.5, -0.2) and all(type(v) is float for v in task.options.ball_xy)
    assert task.options.camera_pose == pytest.approx((0.5, -0.1, 0.1))
    assert task.image_size == 32 and type(task.image_size) is int
    assert np.array_equal(task.ball_xy, [0.5, -0.2])


def test_camera_pose_read_back_as_float32_at_a_joint_limit_is_accepted_and_clipped():
    # A q_fix taken from a float32 observation can exceed the float64 limit by float32 rounding.
    limit = np.float32(scene.HEAD_HIGH[1])
    assert float(limit) > scene.HEAD_HIGH[1]
    task = make_task("touch", camera_pose=(0.5, float(limit), 0.0))
    assert task.camera_pose[1] == scene.HEAD_HIGH[1]
    with pytest.raises(ValueError, match="outside the head's joint range"):
        make_task("touch", camera_pose=(0.5, scene.HEAD_HIGH[1] + 1e-3, 0.0))


def test_step_without_action_names_the_missing_key():
    env = make_env("touch", seed=0)
    td = env.reset()
    with pytest.raises(KeyError, match=r"env.step needs the key 'action' in its TensorDict; it has: ball_pushed, blocked, done, .*privileged/palm_pos, "
                       r"q_camera, q_robot"):
        env.step(td)


POOL = ((0.55, 0.05), (0.65, 0.15), (0.6, 0.0))


@pytest.mark.parametrize("vectorized", [False, True])
def test_a_ball_pool_draws_each_episode_s_ball_and_holds_the_head_at_its_gaze(vectorized):
    gazes = tuple(tuple(float(v) for v in scene.fixation_angles(np.array([x, y, scene.TABLE_HEIGHT + scene.BALL_RADIUS])))
                  for x, y in POOL)
    env = make_env("touch", num_envs=4, seed=3, episode_length=2, ball_pool=POOL, camera_pool=gazes,
                   vectorized=vectorized)
    roll = env.rollout(12, break_when_any_done=False)  # 6 episodes per robot
    balls = roll["privileged", "object_pos"][..., :2].reshape(-1, 2)
    heads = roll["q_camera"].reshape(-1, 3)
    index = (balls[:, None] - torch.tensor(POOL, dtype=torch.float32)).norm(dim=-1).argmin(1)
    assert torch.allclose(balls, torch.tensor(POOL, dtype=torch.float32)[index], atol=1e-4)  # pool balls only
    assert torch.allclose(heads, torch.tensor(gazes, dtype=torch.float32)[index])  # each with its own gaze
    assert len(set(index.tolist())) == len(POOL)  # every ball drawn within 24 episodes
