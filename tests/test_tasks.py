"""The scene and its three TorchRL envs: specs, determinism, bounds, contacts, projections, poses."""

from __future__ import annotations

import warnings

import mujoco
import numpy as np
import pytest
import torch
from torchrl.envs import SerialEnv
from torchrl.envs.utils import check_env_specs

from stagewise_trl.tasks import TASKS, SimulationWarning, make_env, make_task, scene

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


def _jacobian_step(physics, target_velocity, bound):
    """Joint step (rad) moving the palm at ``target_velocity`` (m/step) without rotating it."""
    model, data = physics.model.ptr, physics.data.ptr
    idx = physics.index
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    mujoco.mj_jacSite(model, data, jacp, jacr, idx.palm_site)
    jac = np.vstack([jacp[:, idx.arm_dof], jacr[:, idx.arm_dof]])
    dq = np.linalg.lstsq(jac, np.concatenate([target_velocity, np.zeros(3)]), rcond=None)[0]
    return np.clip(dq, -bound, bound)


def test_scripted_palm_touch_is_flagged_and_terminates():
    # Put the ball under the palm of the P1 pose (privileged data), then lower the palm onto it.
    probe = make_env("touch", seed=0)
    palm = probe.reset()["privileged", "palm_pos"].numpy()
    env = make_env("touch", seed=0, ball_xy=(float(palm[0]), float(palm[1])))
    td = env.reset()
    physics = env.dm_envs[0].physics
    bound = float(env.action_spec.space.high[0])
    for step in range(100):  # noqa: B007  (read after the loop)
        td["action"] = torch.as_tensor(_jacobian_step(physics, np.array([0.0, 0.0, -0.01]), bound),
                                       dtype=torch.float32)
        td = env.step(td)["next"]
        if td["done"].item():
            break
    assert td["palm_touch"].item(), "palm never touched the ball"
    assert td["terminated"].item() and not td["truncated"].item()
    assert td["privileged", "palm_facing_object"].item()
    assert step < 60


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
    (dict(name="grasp"), "unknown task 'grasp'; valid: object_fixation, hand_fixation, touch"),
    (dict(name="touch", protocol="P3"), "unknown protocol 'P3'; valid: P1, P2"),
    (dict(name="touch", colour="red"), r"unknown option\(s\) \['colour'\]"),
    (dict(name="object_fixation", image_size=0), "image_size must be an int in 1..1024"),
    (dict(name="object_fixation", image_size=5000), "image_size must be an int in 1..1024"),
    (dict(name="touch", num_envs=0), "num_envs must be ≥ 1"),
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
