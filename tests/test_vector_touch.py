"""The vectorised touch env (``make_env("touch", vectorized=True)``) against the task's definition.

``DMControlBatchEnv`` over ``TouchTask`` environments is the definition; ``VectorTouchEnv`` steps
the same robots as one ``mujoco.batch.Batch``. Both are driven in lockstep with the same seed and
actions, and every key of every output (steps, automatic and custom partial resets) must be
*exactly* equal: same physics calls in the same order, and the same numpy formulas over arrays
of the same shapes, so no tolerance is needed anywhere.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from palm_control import jacobian_step
from torchrl.envs import SerialEnv
from torchrl.envs.utils import check_env_specs, step_mdp

from stagewise_trl.tasks import SimulationWarning, make_env, scene
from stagewise_trl.tasks.vector_touch import VectorTouchEnv

torch.set_num_threads(1)


def _pair(num_envs: int, seed: int, **options):
    return (make_env("touch", num_envs=num_envs, seed=seed, **options),
            make_env("touch", num_envs=num_envs, seed=seed, vectorized=True, **options))


def assert_same(reference, vectorized, where: str) -> None:
    keys = set(reference.keys(True, True))
    assert keys == set(vectorized.keys(True, True)), (where, keys ^ set(vectorized.keys(True, True)))
    for key in keys:
        a, b = reference[key], vectorized[key]
        assert a.dtype == b.dtype and a.shape == b.shape, (where, key, a.dtype, b.dtype, a.shape, b.shape)
        if not torch.equal(a, b):
            rows = (a != b).reshape(a.shape[0], -1).any(-1).nonzero().flatten().tolist() if a.ndim > 1 else []
            raise AssertionError(f"{where}: {key} differs (robots {rows}):\n{a}\n{b}")


def assert_same_random_episodes(a, b, *, steps: int, seed: int) -> None:
    """The same uniform random actions on both envs, with automatic resets: every step's output and
    the next step's input equal."""
    td_a, td_b = a.reset(), b.reset()
    generator = torch.Generator().manual_seed(seed)
    low, high = a.action_spec.space.low, a.action_spec.space.high
    for step in range(steps):
        action = low + (high - low) * torch.rand(low.shape, generator=generator)
        td_a["action"], td_b["action"] = action, action.clone()
        out_a, td_a = a.step_and_maybe_reset(td_a)
        out_b, td_b = b.step_and_maybe_reset(td_b)
        assert_same(out_a, out_b, f"step {step}")
        assert_same(td_a, td_b, f"after step {step}")


@pytest.mark.parametrize("touch_event", ["palm", "strict"])
def test_same_episodes_step_by_step(touch_event):
    """Random and palm-lowering actions from perturbed P1 poses over a ball under the palm: touches
    (palm and strict), blocked and other-link contacts, time limits, a MuJoCo instability, automatic
    partial resets, a custom partial reset and steps of ended robots without a reset."""
    n, steps = 6, 260
    options = dict(protocol="P1", p1_perturbation_deg=8.0, ball_xy=(0.66, 0.0), episode_length=45,
                   touch_event=touch_event)
    ref, vec = _pair(n, seed=11, **options)
    td_ref, td_vec = ref.reset(), vec.reset()
    assert_same(td_ref, td_vec, "first reset")
    bound = float(ref.action_spec.space.high.max())
    # A joint step that lowers the palm from P1 (so that robots 0-3 come down onto the ball or the table).
    down = torch.as_tensor(jacobian_step(ref.dm_envs[0].physics, np.array([0.0, 0.0, -0.012]), bound),
                           dtype=torch.float32)
    generator = torch.Generator().manual_seed(5)
    seen = dict.fromkeys(["palm_touch", "palm_touch_strict", "blocked", "other_contact_object",
                          "terminated", "truncated", "instability", "edge_touch"], 0)
    for step in range(steps):
        noise = (2 * torch.rand((n, 7), generator=generator) - 1) * bound
        action = noise.clone()
        action[:4] = 0.5 * noise[:4] + down
        if step == 57:  # blow up robot 4's physics in both envs
            ref.dm_envs[4].physics.data.ptr.qvel[:] = 1e9
            vec.batch.bind("qvel")[4] = 1e9
        td_ref["action"], td_vec["action"] = action, action.clone()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", SimulationWarning)
            if 150 <= step < 170:  # plain steps: ended robots are stepped without a reset (they restart)
                out_ref, out_vec = ref.step(td_ref), vec.step(td_vec)
                next_ref, next_vec = step_mdp(out_ref), step_mdp(out_vec)
            else:
                out_ref, next_ref = ref.step_and_maybe_reset(td_ref)
                out_vec, next_vec = vec.step_and_maybe_reset(td_vec)
        unstable = [w for w in caught if issubclass(w.category, SimulationWarning)]
        assert len(unstable) % 2 == 0 and [str(w.message) for w in unstable[:len(unstable) // 2]] == \
            [str(w.message) for w in unstable[len(unstable) // 2:]], [str(w.message) for w in unstable]
        seen["instability"] += len(unstable) // 2
        assert_same(out_ref, out_vec, f"step {step}")
        assert_same(next_ref, next_vec, f"after step {step}")
        if step == 90:  # a custom partial reset of robots 1 and 2 mid-episode
            mask = torch.tensor([False, True, True, False, False, False])[:, None]
            next_ref = ref.reset(next_ref.set("_reset", mask.clone()))
            next_vec = vec.reset(next_vec.set("_reset", mask.clone()))
            assert_same(next_ref, next_vec, f"custom partial reset at {step}")
        td_ref, td_vec = next_ref, next_vec
        nxt = out_ref["next"]
        for key in ("palm_touch", "palm_touch_strict", "blocked", "terminated", "truncated"):
            seen[key] += int(nxt[key].sum())
        seen["other_contact_object"] += int(nxt["privileged", "other_contact_object"].sum())
        seen["edge_touch"] += int((nxt["palm_touch"] & ~nxt["palm_touch_strict"]).sum())
    # The run covered what it is meant to compare.
    for key in ("palm_touch", "palm_touch_strict", "blocked", "other_contact_object", "terminated", "truncated"):
        assert seen[key] > 0, seen
    assert seen["instability"] == 1, seen


@pytest.mark.parametrize("mode, touch_event", [("down", "palm"), ("swipe", "palm"), ("swipe", "strict")])
def test_scripted_strict_touch_and_edge_swipe_are_equal_in_both_paths(mode, touch_event):
    """The scripted touches of tests/test_tasks.py (palm lowered onto the ball; a sideways swipe that
    meets the ball with the pad's edge), with actions computed on the reference and replayed. With
    ``touch_event="strict"`` the edge touch does not end the episode: the swipe goes on."""
    ball_xy = (0.6626, 0.0) if mode == "down" else (0.78, 0.0)  # under the P1 palm / beside its path
    ref, vec = _pair(1, seed=0, ball_xy=ball_xy, episode_length=150, touch_event=touch_event)
    td_ref, td_vec = ref.reset(), vec.reset()
    assert_same(td_ref, td_vec, f"{mode} reset")
    physics = ref.dm_envs[0].physics
    bound = float(ref.action_spec.space.high.max())
    height = scene.TABLE_HEIGHT + scene.BALL_RADIUS * (1 + np.sin(np.deg2rad(37.0)))
    touches = []
    for step in range(150):
        palm = td_ref["privileged", "palm_pos"].numpy().astype(np.float64)
        if mode == "down":
            velocity = np.array([0.0, 0.0, -0.01])
        else:
            dz = float(np.clip(height - palm[2], -0.01, 0.01))
            velocity = np.array([0.004 if abs(height - palm[2]) < 0.002 else 0.0, -0.5 * palm[1], dz])
        action = torch.as_tensor(jacobian_step(physics, velocity, bound), dtype=torch.float32)
        td_ref["action"], td_vec["action"] = action, action.clone()
        out_ref, out_vec = ref.step(td_ref)["next"], vec.step(td_vec)["next"]
        assert_same(out_ref, out_vec, f"{mode} step {step}")
        td_ref, td_vec = out_ref, out_vec
        if out_ref["palm_touch"].item():
            touches.append((out_ref["palm_touch_strict"].item(), out_ref["terminated"].item()))
        if out_ref["done"].item() or len(touches) == 5:
            break
    assert touches, mode
    strict, terminated = touches[0]
    assert strict == (mode == "down")
    assert terminated == (strict or touch_event == "palm")
    if touch_event == "strict":
        assert len(touches) == 5 and not any(t for _, t in touches[:-1])  # the swipe went on after the edge touch


POOL = dict(ball_pool=((0.55, 0.05), (0.65, 0.15), (0.6, 0.0)),
            camera_pool=((0.61, -0.36, -0.25), (0.55, -0.22, -0.11), (0.58, -0.4, -0.29)))


@pytest.mark.parametrize("num_envs, options", [(1, {}), (3, POOL)], ids=["one_robot", "ball_pool"])
def test_single_robot_and_p2_episodes_are_equal(num_envs, options):
    ref, vec = _pair(num_envs, seed=4, protocol="P2", episode_length=12, **options)
    assert ref.batch_size == vec.batch_size == (torch.Size([]) if num_envs == 1 else torch.Size([num_envs]))
    assert_same_random_episodes(ref, vec, steps=40, seed=1)


def test_p2_resets_redraw_contact_poses_alike():
    # P2 poses that start in contact with the table or ball are redrawn, from each robot's own stream.
    ref, vec = _pair(16, seed=21, protocol="P2")
    draws = [0]
    for task in vec.tasks:
        sample = task.sample_initial_arm

        def counted(sample=sample):
            draws[0] += 1
            return sample()
        task.sample_initial_arm = counted
    for k in range(6):
        assert_same(ref.reset(), vec.reset(), f"reset {k}")
    assert draws[0] > 6 * 16, "no pose was redrawn: the check did not run"
    for a, b in zip(ref.tasks, vec.tasks):  # the streams are at the same place: the same draws were made
        state_a, state_b = a.random.get_state(), b.random.get_state()
        assert np.array_equal(state_a[1], state_b[1]) and state_a[2:] == state_b[2:]


def test_threads_give_the_same_episodes():
    # mujoco.batch: bit-identical results at any thread count.
    one = VectorTouchEnv(num_envs=4, seed=3, protocol="P2", episode_length=15)
    two = VectorTouchEnv(num_envs=4, seed=3, protocol="P2", episode_length=15, num_threads=2)
    assert_same_random_episodes(one, two, steps=35, seed=2)


@pytest.mark.parametrize("num_envs", [1, 3])
def test_check_env_specs(num_envs):
    env = make_env("touch", num_envs=num_envs, seed=0, vectorized=True)
    assert isinstance(env, VectorTouchEnv)
    check_env_specs(env)
    reference = make_env("touch", num_envs=num_envs, seed=0)
    assert env.observation_spec == reference.observation_spec
    assert env.action_spec == reference.action_spec and env.done_spec == reference.done_spec


def test_serial_env_of_vectorized_touch_envs():
    env = SerialEnv(2, lambda: make_env("touch", num_envs=2, vectorized=True))
    check_env_specs(env)
    env.close()


def test_set_seed_gives_the_episodes_of_a_fresh_env_with_that_seed():
    env = make_env("touch", num_envs=3, seed=1, protocol="P2", vectorized=True)
    env.reset()
    env.set_seed(7)
    reseeded = env.reset()
    fresh_ref, fresh_vec = _pair(3, seed=7, protocol="P2")
    assert_same(fresh_ref.reset(), reseeded, "reseeded")
    assert (fresh_vec.reset() == reseeded).all()


def test_set_seed_mid_episode_then_steps_and_a_partial_reset_are_equal():
    # set_seed reseeds the draws of the next episodes; running episodes go on until a reset, which
    # then restarts every robot whatever its "_reset" mask (as DMControlBatchEnv does).
    ref, vec = _pair(3, seed=2, protocol="P2", episode_length=30)
    td_ref, td_vec = ref.reset(), vec.reset()
    generator = torch.Generator().manual_seed(3)
    low, high = ref.action_spec.space.low, ref.action_spec.space.high
    for step in range(12):
        if step == 4:
            ref.set_seed(9)
            vec.set_seed(9)
        if step == 8:
            mask = torch.tensor([True, False, False])[:, None]
            td_ref, td_vec = ref.reset(td_ref.set("_reset", mask.clone())), vec.reset(td_vec.set("_reset", mask.clone()))
            assert_same(td_ref, td_vec, f"partial reset after set_seed at {step}")
        action = low + (high - low) * torch.rand(low.shape, generator=generator)
        td_ref["action"], td_vec["action"] = action, action.clone()
        out_ref, out_vec = ref.step(td_ref)["next"], vec.step(td_vec)["next"]
        assert_same(out_ref, out_vec, f"step {step}")
        td_ref, td_vec = out_ref, out_vec


def test_instability_truncates_with_warning_and_the_robot_restarts():
    env = make_env("touch", num_envs=2, seed=0, vectorized=True)
    td = env.reset()
    env.batch.bind("qvel")[1] = 1e9  # blow up robot 1 only
    td["action"] = torch.zeros(2, 7)
    with pytest.warns(SimulationWarning, match="env 1: MuJoCo instability"):
        out = env.step(td)["next"]
    assert out["truncated"].squeeze(-1).tolist() == [False, True]
    assert torch.isfinite(out["q_robot"]).all()
    out["action"] = torch.full((2, 7), 0.01)
    again = env.step(out)["next"]  # no reset in between: robot 1 restarts, as dm_control does after LAST
    assert not again["done"].any()
    np.testing.assert_allclose(np.rad2deg(again["q_robot"][1].numpy()), scene.P1_DEG, atol=1e-4)


@pytest.mark.parametrize("kwargs, match", [
    (dict(name="object_fixation"), "vectorized=True is available for the task.s. touch, not 'object_fixation'"),
    (dict(name="touch", render=True), "render=True is not vectorised"),
    (dict(name="touch", vectorized="yes"), "vectorized must be True or False, got 'yes'"),
    (dict(name="touch", touch_event="x"), "unknown touch_event 'x'; valid: palm, strict, push"),
])
def test_bad_arguments_fail_clearly(kwargs, match):
    kwargs = {"vectorized": True, **kwargs}
    with pytest.raises(ValueError, match=match):
        make_env(**kwargs)
