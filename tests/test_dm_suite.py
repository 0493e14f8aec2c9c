"""dm_control's own suite checks (``dm_control/suite/suite_test.py``, ``SuiteTest``) on our tasks.

``suite.load`` is pointed at ``stagewise_trl.tasks.load`` for the duration of each check, so the
checks build our ``control.Environment``s exactly as they build dm_control's. The reward
visualisation check is left out (it recolours dm_control's own materials, which we do not have).
Where a check cannot hold by design, it is skipped with the reason; for the constant-elements
check, ``test_constant_elements_are_only_the_designed_ones`` then checks every other element.
"""

from __future__ import annotations

import numpy as np
import pytest
from dm_control import suite
from dm_control.suite import suite_test

from stagewise_trl.tasks import TASKS, load

DOMAIN = "stagewise"
IMAGE_SIZE = 32  # small renders keep the module fast; the checks do not depend on the size
# suite task name → (our task, options). Touch runs twice: P1 starts every episode alike by design,
# and P2 (with images) covers the rendering path.
SUITE_TASKS = {
    "object_fixation": ("object_fixation", {}),
    "hand_fixation": ("hand_fixation", {}),
    "touch": ("touch", {}),
    "touch_p2": ("touch", {"protocol": "P2", "render": True}),
    "ball_fixation": ("ball_fixation", {}),
}
LEFT_OUT = {"test_visualize_reward"}


def _parameterized_checks() -> dict:
    """The per-task checks of ``SuiteTest``: absl expands each into one method per dm_control task,
    every one wrapping (``functools.wraps``) the same function of ``(self, domain, task)``."""
    checks = {}
    for method in vars(suite_test.SuiteTest).values():
        original = getattr(method, "__wrapped__", None)
        if original is not None:
            checks[original.__name__] = original
    return checks


CHECKS = _parameterized_checks()

# Observations constant by design over the constant-elements check's trajectory (two whole episodes
# of uniform random actions, seed 0): name → indices of the flattened array, or None for all of it.
TOUCH_CONSTANT = {
    "q_camera": None,  # the head holds camera_pose during touch episodes
    "palm_touch": None, "palm_touch_strict": None, "blocked": None,  # contacts are rare
    "privileged/other_contact_object": None,
    "ball_pushed": None, "privileged/ball_displacement": None,  # the ball rests unless pushed
    # under random actions (dm_control exempts its own touch sensors from this check for that reason)
    "privileged/object_pos": [0, 1],  # the ball rests where it was put unless the arm pushes it
}
DESIGNED_CONSTANT = {
    "object_fixation": {},
    "hand_fixation": {"q_robot": [6]},  # paper: stage-2 amplitude 0 on the last joint
    "touch": TOUCH_CONSTANT,
    # The still head sees the same background in every frame, wherever the arm does not pass.
    "touch_p2": {**TOUCH_CONSTANT, "pixels_left": None, "pixels_right": None},
    "ball_fixation": {"privileged/object_pos": None, "privileged/object_fixation_q_camera": None},  # a still ball
}

_TOUCH_WHY = ("the head holds camera_pose (q_camera), the ball rests where it was put unless pushed "
              "(object_pos x, y; ball_displacement, ball_pushed), and uniform random actions rarely make contact "
              "(palm_touch, palm_touch_strict, blocked, other_contact_object; dm_control exempts its own touch sensors from this check likewise)")
_CONSTANT_WHY = {
    "hand_fixation": "q_robot[6] is always 0 (paper: the stage-2 amplitude of the last joint is 0)",
    "touch": _TOUCH_WHY,
    "touch_p2": _TOUCH_WHY + "; the still head sees the same background wherever the arm does not pass (pixels)",
    "ball_fixation": "the ball does not move (object_pos, object_fixation_q_camera)",
}
assert set(_CONSTANT_WHY) == {task for task, constant in DESIGNED_CONSTANT.items() if constant}
SKIPS = {
    ("test_initial_state_is_randomized", "touch"):
        "by design: P1 starts every episode from one fixed arm pose, ball and head pose (paper §IV-D); "
        "touch_p2 runs this check",
    **{("test_observations_dont_contain_constant_elements", task):
       f"by design: {why}; test_constant_elements_are_only_the_designed_ones checks every other element"
       for task, why in _CONSTANT_WHY.items()},
}


def _load(domain_name, task_name, task_kwargs=None, environment_kwargs=None, visualize_reward=False):
    """``dm_control.suite.load``'s signature over our tasks."""
    assert domain_name == DOMAIN, domain_name
    del visualize_reward  # our tasks have no reward colours (the reward visualisation check is left out)
    name, options = SUITE_TASKS[task_name]
    seed = (task_kwargs or {}).get("random")
    return load(name, seed=seed, environment_kwargs=environment_kwargs, image_size=IMAGE_SIZE, **options)


@pytest.fixture
def our_suite(monkeypatch):
    monkeypatch.setattr(suite, "load", _load)
    return suite_test.SuiteTest("test_constants")  # an instance, for its assertion methods


def test_every_check_of_suite_test_is_run():
    # A check added to dm_control's SuiteTest must be run here (or left out with a reason).
    assert len(CHECKS) >= 8
    assert LEFT_OUT <= set(CHECKS)
    assert {task for task, _ in SUITE_TASKS.values()} == set(TASKS)


@pytest.mark.parametrize("check", sorted(set(CHECKS) - LEFT_OUT))
@pytest.mark.parametrize("task", SUITE_TASKS)
def test_dm_control_suite_check(our_suite, check, task):
    reason = SKIPS.get((check, task))
    if reason is not None:
        pytest.skip(reason)
    CHECKS[check](our_suite, DOMAIN, task)


@pytest.mark.parametrize("task", SUITE_TASKS)
def test_constant_elements_are_only_the_designed_ones(our_suite, task):
    # The same trajectory as dm_control's check; elements constant by design are allowed, no others.
    env = suite.load(DOMAIN, task)
    trajectory = suite_test.make_trajectory(domain=DOMAIN, task=task, seed=0, num_episodes=2,
                                            max_steps_per_episode=1000)
    observations = {name: [] for name in env.observation_spec()}
    for time_step in trajectory:
        for name, array in time_step.observation.items():
            observations[name].append(np.asarray(array).ravel())
    unexpected = {}
    for name, arrays in observations.items():
        stacked = np.stack(arrays)
        constant = np.all(stacked == stacked[0], axis=0)
        allowed = DESIGNED_CONSTANT[task].get(name, [])
        if allowed is None:
            continue
        constant[allowed] = False
        if constant.any():
            unexpected[name] = np.flatnonzero(constant)
    assert not unexpected, f"constant elements not by design: {unexpected}"


@pytest.mark.parametrize("task", SUITE_TASKS)
def test_flat_observation_conforms_to_the_flat_spec(our_suite, task):
    env = suite.load(DOMAIN, task, environment_kwargs=dict(flat_observation=True))
    spec = env.observation_spec()
    time_step = env.reset()
    our_suite._validate_observation(time_step.observation, spec)
    time_step = env.step(np.zeros(env.action_spec().shape))
    our_suite._validate_observation(time_step.observation, spec)
    nested = suite.load(DOMAIN, task)
    assert spec["observations"].shape == (sum(int(np.prod(s.shape)) for s in nested.observation_spec().values()),)
