"""The scene and its TorchRL envs: specs, determinism, bounds, contacts, projections, poses."""

from __future__ import annotations

import inspect
import warnings

import mujoco
import numpy as np
import pytest
import torch
from dm_control import suite
from palm_control import jacobian_step
from torchrl.envs import SerialEnv
from torchrl.envs.utils import check_env_specs

from stagewise_trl.tasks import (
    TASKS,
    DMControlBatchEnv,
    SimulationWarning,
    common,
    make_env,
    make_task,
    scene,
)
from stagewise_trl.tasks import env as batch_env_module

torch.set_num_threads(1)


@pytest.mark.parametrize("name", TASKS)
def test_check_env_specs_single_and_batched(name):
    check_env_specs(make_env(name, seed=0, image_size=32))
    batched = make_env(name, num_envs=2, seed=0, image_size=32)
    assert batched.batch_size == torch.Size([2])
    check_env_specs(batched)


def test_serial_env_of_touch_envs():
    env = SerialEnv(2, lambda: make_env("touch"))
    check_env_specs(env)
    env.close()


def test_observation_keys_and_dtypes():
    obj = make_env("object_fixation", seed=0).reset()
    assert obj["pixels_left"].dtype == torch.uint8 and obj["pixels_left"].shape == (64, 64, 3)
    assert obj["q_camera"].dtype == torch.float32 and obj["q_camera"].shape == (3,)
    hand = make_env("hand_fixation", seed=0).reset()
    for key in ("pixels_left", "pixels_right", "pixels_left_after", "pixels_right_after"):
        assert hand[key].shape == (64, 64, 3)
    assert hand["q_robot"].shape == (7,)
    touch = make_env("touch", seed=0).reset()
    assert set(touch.keys()) >= {"q_camera", "q_robot", "palm_touch", "blocked", "privileged"}
    assert "pixels_left" not in touch.keys()  # no rendering unless asked
    assert "pixels_left" in make_env("touch", seed=0, render=True).reset().keys()


@pytest.mark.parametrize("name", TASKS)
def test_same_seed_same_episode(name):
    options = {"protocol": "P2"} if name == "touch" else {}  # P1 starts from one fixed pose

    def episode(seed):
        env = make_env(name, seed=seed, image_size=32, **options)
        generator = torch.Generator().manual_seed(123)
        td = env.reset()
        low, high = env.action_spec.space.low, env.action_spec.space.high
        keys = [k for k in env.observation_spec.keys() if k != "privileged"]
        frames = [td.select(*keys).clone()]
        for _ in range(8):
            td["action"] = low + (high - low) * torch.rand(low.shape, generator=generator)
            td = env.step(td)["next"]
            frames.append(td.select(*keys).clone())
        return torch.stack(frames)

    a, b, c = episode(7), episode(7), episode(8)
    assert (a == b).all()
    assert not (a == c).all()


def test_fixation_actions_clipped_and_head_limits_respected():
    env = make_env("object_fixation", seed=0, image_size=16, episode_length=200)
    td = env.reset()
    bound = env.action_spec.space.high
    for step in range(120):
        previous = td["q_camera"].clone()
        td["action"] = torch.full((3,), 10.0 if step < 60 else -10.0)  # far out of bounds
        td = env.step(td)["next"]
        change = (td["q_camera"] - previous).abs()
        assert (change <= bound + 1e-6).all()
        assert (td["q_camera"] >= torch.tensor(scene.HEAD_LOW, dtype=torch.float32) - 1e-6).all()
        assert (td["q_camera"] <= torch.tensor(scene.HEAD_HIGH, dtype=torch.float32) + 1e-6).all()
    assert torch.allclose(td["q_camera"], torch.tensor(scene.HEAD_LOW, dtype=torch.float32), atol=1e-6)


def test_touch_actions_clipped_and_joint_limits_respected():
    env = make_env("touch", protocol="P2", seed=3, episode_length=400)
    td = env.reset()
    bound = float(env.action_spec.space.high[0])
    dm_env = env.dm_envs[0]
    idx = dm_env.physics.index
    limit = np.deg2rad(scene.ARM_RANGE_DEG)
    signs = torch.tensor([1.0, -1.0, 1.0, -1.0, 1.0, 1.0, -1.0])
    for step in range(150):
        td["action"] = 100.0 * signs * (1 if step < 75 else -1)
        q_before = dm_env.physics.data.qpos[idx.arm_qpos].copy()
        td = env.step(td)["next"]
        servo_target = dm_env.physics.data.ctrl[idx.arm_act]
        # Servo targets stay within one action bound of the joint angle measured before the step.
        assert np.all(np.abs(servo_target - q_before) <= bound + 1e-9)
        assert np.all(np.abs(td["q_robot"].numpy()) <= limit + np.deg2rad(1.0))
        if td["done"].item():
            td = env.reset()


def _lower_palm_onto_ball(episode_length: int = 100):
    """Put the ball under the palm of the P1 pose (privileged data), then lower the palm onto it.

    Returns the last observation and the index of the last step taken.
    """
    probe = make_env("touch", seed=0)
    palm = probe.reset()["privileged", "palm_pos"].numpy()
    env = make_env("touch", seed=0, ball_xy=(float(palm[0]), float(palm[1])), episode_length=episode_length)
    td = env.reset()
    physics = env.dm_envs[0].physics
    bound = float(env.action_spec.space.high[0])
    for step in range(100):  # noqa: B007  (read after the loop)
        td["action"] = torch.as_tensor(jacobian_step(physics, np.array([0.0, 0.0, -0.01]), bound),
                                       dtype=torch.float32)
        td = env.step(td)["next"]
        if td["done"].item():
            break
    return td, step


def test_scripted_palm_touch_is_flagged_and_terminates():
    td, step = _lower_palm_onto_ball()
    assert td["palm_touch"].item(), "palm never touched the ball"
    assert td["terminated"].item() and not td["truncated"].item()
    assert td["privileged", "palm_facing_object"].item()
    assert step < 60


def test_touch_on_the_time_limit_step_is_terminated_not_truncated():
    # dm_control reports the time-limit step with discount 1 even when the task terminates on it.
    _, touch_step = _lower_palm_onto_ball()
    td, step = _lower_palm_onto_ball(episode_length=touch_step + 1)
    assert step == touch_step and td["palm_touch"].item()
    assert td["terminated"].item() and not td["truncated"].item()
    td, step = _lower_palm_onto_ball(episode_length=touch_step)  # one step short: time runs out first
    assert step == touch_step - 1 and not td["palm_touch"].item()
    assert td["truncated"].item() and not td["terminated"].item()


def _corners_of_the_ball_region(margin: float = 1e-3) -> list[tuple[float, float]]:
    """The corners of check_ball_xy's region (x ≥ x_min, |y| ≤ y_max, r_min ≤ √(x² + y²) ≤ r_max), just inside."""
    x_min, y_max, (r_min, r_max) = common.BALL_X_MIN, common.BALL_Y_MAX, common.BALL_DISTANCE
    corners = [(x_min + margin, y_max - margin), (np.sqrt(r_max**2 - y_max**2) - margin, y_max - margin),
               (r_max - margin, 0.0), (x_min + margin, np.sqrt(r_min**2 - x_min**2) + margin), (r_min + margin, 0.0)]
    return [(float(x), float(y)) for x, y in corners] + [(float(x), -float(y)) for x, y in corners if y]


@pytest.mark.parametrize("ball_xy", _corners_of_the_ball_region())
def test_the_palm_touches_the_ball_from_above_at_every_corner_of_the_valid_region(ball_xy):
    # A scripted palm (privileged positions): over the ball from P1, facing down, then down onto it.
    env = make_env("touch", seed=0, ball_xy=ball_xy, episode_length=250)
    td = env.reset()
    physics = env.dm_envs[0].physics
    bound = float(env.action_spec.space.high[0])
    ball = td["privileged", "object_pos"].numpy().astype(np.float64)
    for _ in range(250):
        offset = ball[:2] - td["privileged", "palm_pos"].numpy()[:2]
        distance = float(np.linalg.norm(offset))
        velocity = np.array([*offset, 0.0]) * min(1.0, 0.01 / distance) if distance > 0.01 else np.array([*offset, -0.01])
        td["action"] = torch.as_tensor(jacobian_step(physics, velocity, bound), dtype=torch.float32)
        td = env.step(td)["next"]
        if td["done"].item():
            break
    assert td["palm_touch"].item() and td["terminated"].item(), td["privileged", "palm_pos"]
    assert td["privileged", "palm_facing_object"].item()


def test_forearm_contact_is_blocked_not_touch():
    env = make_env("touch", seed=0)
    td = env.reset()
    physics = env.dm_envs[0].physics
    data, idx = physics.data.ptr, physics.index
    # Teleport the ball (privileged access) onto the top of the forearm capsule (link4).
    forearm = physics.model.ptr.geom("link4_geom").id
    centre = data.geom_xpos[forearm].copy()
    axis = data.geom_xmat[forearm].reshape(3, 3)[:, 2]
    up = np.array([0.0, 0.0, 1.0]) - axis[2] * axis  # world-up, perpendicular to the capsule axis
    up /= np.linalg.norm(up)
    radius = physics.model.ptr.geom_size[forearm][0]
    data.qpos[idx.ball_qpos:idx.ball_qpos + 3] = centre + up * (radius + scene.BALL_RADIUS - 0.001)
    data.qvel[idx.ball_dof:idx.ball_dof + 6] = 0.0
    mujoco.mj_forward(physics.model.ptr, data)
    td["action"] = torch.zeros(7)
    td = env.step(td)["next"]
    assert td["blocked"].item()
    assert not td["palm_touch"].item()
    assert td["privileged", "other_contact_object"].item()
    assert not td["done"].item()


def test_touch_episode_truncates_after_episode_length():
    env = make_env("touch", seed=0)
    rollout = env.rollout(200, policy=lambda td: td.set("action", torch.zeros(7)))
    assert rollout.shape == (100,)
    assert rollout["next", "truncated"][-1].item() and not rollout["next", "terminated"][-1].item()


def test_object_projection_matches_rendered_colour_centroid():
    env = make_env("touch", seed=0, render=True)
    task = env.dm_envs[0].task
    checked = 0
    for offset in ([0, 0, 0], [4, 6, -3], [-5, -8, 7], [8, 2, 2]):
        # Aim the head near the ball (privileged fixation angles + an offset) so it lands off-centre.
        fix = scene.fixation_angles(np.array([*task.ball_xy, scene.TABLE_HEIGHT + scene.BALL_RADIUS]))
        task.camera_pose = fix + np.deg2rad(offset)
        td = env.reset()
        for camera in scene.CAMERAS:
            rgb = td[f"pixels_{camera}"].numpy().astype(int)
            ball = (rgb[..., 2] > 140) & (rgb[..., 0] < 90) & (rgb[..., 1] < 140)
            rows, cols = np.nonzero(ball)
            assert len(rows) > 10
            centroid = np.array([cols.mean(), rows.mean()])
            truth = td["privileged", f"object_px_{camera}"].numpy()
            assert np.linalg.norm(centroid - truth) <= 1.5, (camera, offset, centroid, truth)
            checked += 1
    assert checked == 8


def test_fixation_object_projection_matches_segmentation_and_visibility():
    env = make_env("object_fixation", seed=5)
    dm_env = env.dm_envs[0]
    physics = dm_env.physics
    seg = mujoco.Renderer(physics.model.ptr, 64, 64)
    seg.enable_segmentation_rendering()
    errors = []
    for _ in range(20):
        td = env.reset()
        geom = physics.index.object_geom[dm_env.task._shape]
        for camera, cam_id in zip(scene.CAMERAS, physics.index.cameras):
            seg.update_scene(physics.data.ptr, camera=cam_id)
            mask = seg.render()[..., 0] == geom
            visible = td["privileged", f"object_visible_{camera}"].item()
            if mask.sum() >= 8 and visible:
                rows, cols = np.nonzero(mask)
                truth = td["privileged", f"object_px_{camera}"].numpy()
                errors.append(np.linalg.norm(np.array([cols.mean(), rows.mean()]) - truth))
            if mask.sum() == 0:
                assert not visible  # hidden or out of view must not be flagged visible
    seg.close()
    assert len(errors) >= 15
    assert np.median(errors) <= 1.0 and max(errors) <= 2.5


def test_analytic_fixation_angles_centre_the_target():
    env = make_env("object_fixation", seed=1)
    dm_env = env.dm_envs[0]
    for _ in range(5):
        td = env.reset()
        q_fix = td["privileged", "object_fixation_q_camera"]
        dm_env.task.set_head(dm_env.physics, q_fix.double().numpy())
        dm_env.task.update_kinematics(dm_env.physics)
        td["action"] = torch.zeros(3)
        td = env.step(td)["next"]
        for camera in scene.CAMERAS:
            assert torch.allclose(td["privileged", f"object_px_{camera}"], torch.tensor([31.5, 31.5]), atol=0.05)


def test_finger_move_changes_the_image_at_the_hand():
    env = make_env("hand_fixation", seed=0)
    moved = 0
    for _ in range(10):
        td = env.reset()
        for camera in scene.CAMERAS:
            if not td["privileged", f"hand_visible_{camera}"].item():
                continue
            diff = (td[f"pixels_{camera}"].int() - td[f"pixels_{camera}_after"].int()).abs().sum(-1)
            rows, cols = torch.nonzero(diff > 30, as_tuple=True)
            assert len(rows) > 0
            truth = td["privileged", f"hand_px_{camera}"]
            centroid = torch.stack([cols.float().mean(), rows.float().mean()])
            assert torch.linalg.norm(centroid - truth) < 8.0
            moved += 1
    assert moved >= 10


def test_initial_pose_distributions_match_the_amplitudes():
    n = 4000
    for name, options, centre, amplitude in (
        ("hand_fixation", {}, scene.HOME_DEG, scene.HAND_FIXATION_AMPLITUDE_DEG),
        ("touch", {"protocol": "P2"}, scene.HOME_DEG, scene.P2_AMPLITUDE_DEG),
    ):
        task = make_task(name, seed=0, **options)
        sampler = task.sample_arm if name == "hand_fixation" else task.sample_initial_arm
        q = np.rad2deg(np.stack([sampler() for _ in range(n)]))
        half = amplitude / 2
        assert np.all(q >= centre - half - 1e-9) and np.all(q <= centre + half + 1e-9)
        np.testing.assert_allclose(q.max(0) - q.min(0), amplitude, atol=0.05 * amplitude.max())
        np.testing.assert_allclose(q.std(0), amplitude / np.sqrt(12), atol=0.03 * amplitude.max())
    p1 = make_env("touch", seed=0).reset()["q_robot"].numpy()
    np.testing.assert_allclose(np.rad2deg(p1), scene.P1_DEG, atol=1e-4)


def test_env_resets_use_the_sampled_arm_pose():
    env = make_env("hand_fixation", seed=4, image_size=16)
    for _ in range(5):
        q = np.rad2deg(env.reset()["q_robot"].numpy())
        assert np.all(np.abs(q - scene.HOME_DEG) <= scene.HAND_FIXATION_AMPLITUDE_DEG / 2 + 1e-3)


# -- bad input ----------------------------------------------------------------------------------
@pytest.mark.parametrize("kwargs, match", [
    (dict(name="grasp"), "unknown task 'grasp'; valid: object_fixation, hand_fixation, touch, ball_fixation$"),
    (dict(name="touch", protocol="P3"), "unknown protocol 'P3'; valid: P1, P2"),
    (dict(name="touch", colour="red"), r"unknown option\(s\) \['colour'\]"),
    (dict(name="object_fixation", image_size=0), "image_size must be an int in 1..1024"),
    (dict(name="object_fixation", image_size=5000), "image_size must be an int in 1..1024"),
    (dict(name="touch", num_envs=0), "num_envs must be an int ≥ 1, got 0"),
])
def test_bad_options_fail_at_construction(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_env(**kwargs)


def test_large_image_sizes_fit_the_offscreen_buffer():
    td = make_env("object_fixation", seed=0, image_size=400).reset()
    assert td["pixels_left"].shape == (400, 400, 3)


def test_bad_actions_raise_clear_errors():
    env = make_env("touch", seed=0)
    td = env.reset()
    td["action"] = torch.zeros(6)
    with pytest.raises(ValueError, match=r"action has shape \(6,\); this env expects \(7,\)"):
        env.step(td)
    td["action"] = torch.tensor([0.0, float("nan"), 0, 0, 0, 0, 0])
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(td)


def test_simulator_instability_truncates_with_warning():
    env = make_env("touch", num_envs=2, seed=0)
    td = env.reset()
    data = env.dm_envs[1].physics.data.ptr
    data.qvel[:] = 1e9  # blow up robot 1 only
    td["action"] = torch.zeros(2, 7)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = env.step(td)["next"]
    assert any(issubclass(w.category, SimulationWarning) for w in caught)
    assert out["truncated"].squeeze(-1).tolist() == [False, True]
    assert torch.isfinite(out["q_robot"]).all()
    # The collector-style partial reset brings robot 1 back.
    out["_reset"] = out["done"].clone()
    fresh = env.reset(out)
    assert torch.isfinite(fresh["q_robot"]).all()
    out = env.step(fresh.set("action", torch.zeros(2, 7)))["next"]
    assert not out["done"].any()


def test_a_robot_stepped_after_an_instability_without_reset_starts_a_new_episode():
    env = make_env("touch", num_envs=2, seed=0)
    td = env.reset()
    env.dm_envs[1].physics.data.ptr.qvel[:] = 1e9
    td["action"] = torch.zeros(2, 7)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SimulationWarning)
        out = env.step(td)["next"]
    assert out["truncated"].squeeze(-1).tolist() == [False, True]
    out["action"] = torch.full((2, 7), 0.01)
    again = env.step(out)["next"]  # no reset in between: robot 1 restarts, as dm_control does after LAST
    assert not again["done"].any()
    np.testing.assert_allclose(np.rad2deg(again["q_robot"][1].numpy()), scene.P1_DEG, atol=1e-4)
    assert not np.allclose(np.rad2deg(again["q_robot"][0].numpy()), scene.P1_DEG, atol=1e-2)  # robot 0 moved on


@pytest.mark.parametrize("name, options", [("object_fixation", {}), ("touch", {"protocol": "P2"})])
def test_set_seed_gives_the_episodes_of_a_fresh_env_with_that_seed(name, options):
    env = make_env(name, num_envs=2, seed=1, image_size=16, **options)
    env.reset()
    env.set_seed(7)
    reseeded = env.reset()
    fresh = make_env(name, num_envs=2, seed=7, image_size=16, **options).reset()
    assert (reseeded == fresh).all()
    assert not (make_env(name, num_envs=2, seed=8, image_size=16, **options).reset() == fresh).all()


def test_the_batch_env_knows_no_task_and_wraps_any_dm_control_environment():
    source = inspect.getsource(batch_env_module)
    assert not [name for name in TASKS if name in source]
    env = DMControlBatchEnv(lambda i: suite.load("cartpole", "balance", task_kwargs={"random": i}), num_envs=2)
    check_env_specs(env)
    assert set(env.observation_spec.keys()) == {"position", "velocity"}
    env.set_seed(3)
    first = env.reset()
    env.set_seed(3)
    assert (env.reset() == first).all()
    env.close()


# -- ball_fixation ------------------------------------------------------------------------------
def _look(env, q: np.ndarray):
    """The observation after setting the head to ``q`` (a zero action keeps it there)."""
    dm_env = env.dm_envs[0]
    td = env.reset()
    dm_env.task.set_head(dm_env.physics, q)
    dm_env.task.update_kinematics(dm_env.physics)
    td["action"] = torch.zeros(env.action_spec.shape)
    return env.step(td)["next"]


def _segmentation(env, geom: int) -> dict[str, np.ndarray]:
    physics = env.dm_envs[0].physics
    size = env.dm_envs[0].task.image_size
    renderer = mujoco.Renderer(physics.model.ptr, size, size)
    renderer.enable_segmentation_rendering()
    masks = {}
    for camera, cam_id in zip(scene.CAMERAS, physics.index.cameras):
        renderer.update_scene(physics.data.ptr, camera=cam_id)
        ids = renderer.render()
        masks[camera] = (ids[..., 0] == geom) & (ids[..., 1] == mujoco.mjtObj.mjOBJ_GEOM)
    renderer.close()
    return masks


BALL_CENTRE = np.array([*scene.DEFAULT_BALL_XY, scene.TABLE_HEIGHT + scene.BALL_RADIUS])
GAZE_OFFSETS_DEG = ([0, 0, 0], [6, -9, 4], [-12, 18, 20], [20, 24, -26])  # the last ones put the ball near the image edges


def test_ball_fixation_images_equal_the_object_free_scene_but_on_the_ball():
    # Stage 0's autoencoder learnt object_fixation with_object=False: only the ball may be new to it.
    ball_env = make_env("ball_fixation", seed=0)
    empty_env = make_env("object_fixation", seed=0, with_object=False)
    sphere = ball_env.dm_envs[0].physics.index.object_geom["sphere"]
    ball_pixels = 0
    for offset in GAZE_OFFSETS_DEG:
        q = scene.fixation_angles(BALL_CENTRE) + np.deg2rad(offset)
        with_ball, without = _look(ball_env, q), _look(empty_env, q)
        assert torch.equal(with_ball["q_camera"], without["q_camera"])
        masks = _segmentation(ball_env, sphere)
        for camera in scene.CAMERAS:
            differs = (with_ball[f"pixels_{camera}"] != without[f"pixels_{camera}"]).any(-1).numpy()
            assert not (differs & ~masks[camera]).any(), (offset, camera, np.argwhere(differs & ~masks[camera]))
            assert differs.sum() >= 0.9 * masks[camera].sum()  # the ball does show where it is
            ball_pixels += int(masks[camera].sum())
    assert ball_pixels > 100


@pytest.mark.parametrize("name", ["object_fixation", "ball_fixation"])
def test_parked_objects_are_left_out_of_the_renders_without_changing_a_pixel(name, monkeypatch):
    def images(env):
        env.set_seed(3)
        torch.manual_seed(3)  # rand_step's actions
        out = []
        for step in range(24):  # a new scene every 4 steps, head moves in between
            td = env.reset() if step % 4 == 0 else env.rand_step()["next"]
            out.append(torch.stack([td[f"pixels_{camera}"] for camera in scene.CAMERAS]))
        return out

    def parked_groups(env):
        physics = env.dm_envs[0].physics
        return {int(physics.model.geom_group[g]) for g in physics.index.object_geom.values()} - {0}

    skipping = make_env(name, seed=0, num_envs=2)
    skipped = images(skipping)
    assert parked_groups(skipping) == {scene.PARKED_GEOM_GROUP}  # four of the five shapes wait unseen
    monkeypatch.setattr(scene, "PARKED_GEOM_GROUP", 0)  # drawn under the floor, as before
    drawing = make_env(name, seed=0, num_envs=2)
    drawn = images(drawing)
    assert parked_groups(drawing) == set()
    for a, b in zip(skipped, drawn, strict=True):
        assert torch.equal(a, b)


def test_ball_fixation_ball_looks_as_in_the_touch_scene():
    q = scene.fixation_angles(BALL_CENTRE) + np.deg2rad([4, -6, 5])
    ball_env = make_env("ball_fixation", seed=0)
    touch_env = make_env("touch", seed=0, render=True, camera_pose=tuple(q))
    fixation = _look(ball_env, q)
    touch = touch_env.reset()
    ball_masks = _segmentation(ball_env, ball_env.dm_envs[0].physics.index.object_geom["sphere"])
    touch_masks = _segmentation(touch_env, touch_env.dm_envs[0].physics.index.ball_geom)
    for camera in scene.CAMERAS:
        both = ball_masks[camera] & touch_masks[camera]
        assert both.sum() >= 0.9 * max(ball_masks[camera].sum(), touch_masks[camera].sum()) > 10
        np.testing.assert_array_equal(fixation[f"pixels_{camera}"].numpy()[both], touch[f"pixels_{camera}"].numpy()[both])
        np.testing.assert_allclose(fixation["privileged", f"object_px_{camera}"], touch["privileged", f"object_px_{camera}"],
                                   atol=1e-4)
    np.testing.assert_allclose(fixation["privileged", "object_fixation_q_camera"],
                               touch["privileged", "object_fixation_q_camera"], atol=1e-6)


def test_ball_fixation_privileged_truths_and_still_scene():
    xy = (0.5, -0.2)
    env = make_env("ball_fixation", seed=2, ball_xy=xy)
    td = env.reset()
    centre = np.array([*xy, scene.TABLE_HEIGHT + scene.BALL_RADIUS], dtype=np.float32)
    np.testing.assert_array_equal(td["privileged", "object_pos"].numpy(), centre)
    td = _look(env, td["privileged", "object_fixation_q_camera"].double().numpy())
    for camera in scene.CAMERAS:
        assert torch.allclose(td["privileged", f"object_px_{camera}"], torch.tensor([31.5, 31.5]), atol=0.05)
        assert td["privileged", f"object_visible_{camera}"].item()
    physics = env.dm_envs[0].physics
    for _ in range(5):  # the head moves, the arm (at home) and the ball do not
        td["action"] = torch.full((3,), 0.05)
        td = env.step(td)["next"]
    np.testing.assert_allclose(physics.data.qpos[physics.index.arm_qpos], np.deg2rad(scene.HOME_DEG), atol=1e-9)
    np.testing.assert_array_equal(td["privileged", "object_pos"].numpy(), centre)


# -- the strict touch event (palm_touch_strict, touch_event) ------------------------------------
def _pad_contact_angle_deg(physics) -> float:
    """Angle between the palm_pad ↔ ball contact normal (pad → ball) and the pad's outward normal."""
    data, idx = physics.data.ptr, physics.index
    for c in range(data.ncon):
        pair = (int(data.contact.geom1[c]), int(data.contact.geom2[c]))
        if set(pair) == {idx.palm_pad, idx.ball_geom}:
            normal = data.contact.frame[c, :3] * (1.0 if pair[0] == idx.palm_pad else -1.0)
            return float(np.rad2deg(np.arccos(normal @ data.site_xmat[idx.palm_site][2::3])))
    raise AssertionError("no palm_pad ↔ ball contact")


def _swipe_into_ball(elevation_deg: float, **options):
    """Palm facing down (P1) held so that its pad face is r·sin(elevation) above the centre of a
    ball resting on the table, then moved sideways (+x, the palm's −x side, between two fingers)
    into the ball: the pad's edge meets it with the ball centre ``elevation_deg`` below the pad
    plane, i.e. a contact normal 90° − elevation from the pad's normal. The palm box, 5 mm wider
    than the pad, shields the edge below ≈30°; at 45° and above the pad's face takes the contact.

    Returns the observation of the first step with a contact, and the env.
    """
    env = make_env("touch", seed=0, ball_xy=(0.78, 0.0), episode_length=150, **options)
    td = env.reset()
    physics = env.dm_envs[0].physics
    bound = float(env.action_spec.space.high[0])
    height = scene.TABLE_HEIGHT + scene.BALL_RADIUS * (1 + np.sin(np.deg2rad(elevation_deg)))
    for _ in range(150):
        palm = td["privileged", "palm_pos"].numpy().astype(np.float64)
        dz = float(np.clip(height - palm[2], -0.01, 0.01))
        sideways = 0.004 if abs(height - palm[2]) < 0.002 else 0.0  # level first, then swipe
        td["action"] = torch.as_tensor(jacobian_step(physics, np.array([sideways, -0.5 * palm[1], dz]), bound),
                                       dtype=torch.float32)
        td = env.step(td)["next"]
        if td["palm_touch"].item() or td["blocked"].item():
            return td, env
    raise AssertionError("the swipe never reached the ball")


def test_strict_touch_from_above_sets_both_flags():
    td, _ = _lower_palm_onto_ball()
    assert td["palm_touch"].item() and td["palm_touch_strict"].item()
    assert td["terminated"].item()  # touch_event="palm" (the default): the paper's success


def test_edge_swipe_is_a_palm_touch_but_not_a_strict_one():
    td, env = _swipe_into_ball(37.0)
    assert td["palm_touch"].item() and not td["palm_touch_strict"].item()
    assert not td["blocked"].item() and not td["privileged", "other_contact_object"].item()  # the pad alone
    assert not td["privileged", "palm_facing_object"].item()
    assert 45.0 < _pad_contact_angle_deg(env.dm_envs[0].physics) < 60.0
    assert td["terminated"].item()  # the paper's event counts it
    # The same swipe with the ball meeting the pad's face (normal within 45°) is strict.
    td, env = _swipe_into_ball(50.0)
    assert td["palm_touch"].item() and td["palm_touch_strict"].item()
    assert _pad_contact_angle_deg(env.dm_envs[0].physics) < 45.0


def test_touch_event_strict_ends_episodes_on_strict_touches_only():
    td, env = _swipe_into_ball(37.0, touch_event="strict")
    assert td["palm_touch"].item() and not td["palm_touch_strict"].item()
    assert not td["done"].item()  # an edge touch does not end a strict episode
    probe = make_env("touch", seed=0)
    palm = probe.reset()["privileged", "palm_pos"].numpy()
    env = make_env("touch", seed=0, ball_xy=(float(palm[0]), float(palm[1])), touch_event="strict")
    td = env.reset()
    physics = env.dm_envs[0].physics
    bound = float(env.action_spec.space.high[0])
    for _ in range(100):
        td["action"] = torch.as_tensor(jacobian_step(physics, np.array([0.0, 0.0, -0.01]), bound), dtype=torch.float32)
        td = env.step(td)["next"]
        if td["done"].item():
            break
    assert td["palm_touch_strict"].item() and td["terminated"].item()


@pytest.mark.parametrize("value", ["x", "Palm", 1, None])
def test_touch_event_option_validates(value):
    with pytest.raises(ValueError, match=f"unknown touch_event {value!r}; valid: palm, strict, push$"):
        make_env("touch", touch_event=value)
    assert make_task("touch").touch_event == "palm"


def test_ball_share_shows_the_touch_ball_where_ball_fixation_does():
    from stagewise_trl.tasks import scene
    from stagewise_trl.tasks.common import check_ball_xy

    env = make_env("object_fixation", image_size=32, seed=4, ball_share=1.0)
    for _ in range(6):
        td = env.reset()
        pos = td["privileged", "object_pos"].double()
        assert abs(float(pos[2]) - (scene.TABLE_HEIGHT + scene.BALL_RADIUS)) < 1e-6  # resting on the table
        xy = tuple(float(v) for v in pos[:2])
        check_ball_xy(xy)  # where the palm reaches it
        # the very images ball_fixation renders at that place from the same gaze (float64, not the float32 obs)
        source = env.dm_envs[0].physics
        head = source.data.qpos[source.index.head_qpos].copy()
        twin = make_env("ball_fixation", image_size=32, seed=0, ball_xy=xy)
        twin.reset()
        dm_env = twin.dm_envs[0]
        dm_env.task.set_head(dm_env.physics, head)
        dm_env.task.update_kinematics(dm_env.physics)
        left, right = dm_env.task.render_pair(dm_env.physics)
        assert np.array_equal(left, td["pixels_left"].numpy()) and np.array_equal(right, td["pixels_right"].numpy())
        twin.close()
    # ball_share=0 draws nothing more: the episodes (and stage 0's object-free images) are as before
    plain, zero = (make_env("object_fixation", image_size=32, seed=5, **kw) for kw in ({}, {"ball_share": 0.0}))
    assert torch.equal(plain.reset()["pixels_left"], zero.reset()["pixels_left"])
    with pytest.raises(ValueError, match="ball_share"):
        make_env("object_fixation", ball_share=1.5)
