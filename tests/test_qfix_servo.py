"""q_fix's detector servo: probe the head, fit the detected target's image Jacobian, move to its zero.

The servo's geometry is tested with the ideal detector, the scene's own projection of the ball (the
privileged truth in place of the autoencoder's detection), so a trained stage 0 is not needed; the
servo's use on a real detector is measured in benchmarks/RESULTS.md.
"""

import pytest
import torch

from stagewise_trl.stages.qfix import servo_to_detection
from stagewise_trl.tasks import make_env

TRUTH = {"position_keys": [("privileged", "object_px_left"), ("privileged", "object_px_right")],
         "confidence_keys": [("privileged", "object_visible_left"), ("privileged", "object_visible_right")]}


def _angle_deg(a, b):
    return float(torch.rad2deg((a - b).norm(dim=-1)).max())


@pytest.mark.parametrize("robots", [1, 4])
def test_the_servo_brings_every_head_onto_the_ball_from_random_gazes(robots):
    env = make_env("ball_fixation", num_envs=robots, seed=3, image_size=32, episode_length=60)
    state = env.reset()
    analytic = state["privileged", "object_fixation_q_camera"]
    start = _angle_deg(state["q_camera"], analytic)
    out = servo_to_detection(env, state, 3, image_size=32, probes=-(-4 // robots),
                             generator=torch.Generator().manual_seed(0), **TRUTH)
    env.close()
    final = out["state"]
    assert start > 3.0  # the reset's gaze is off the ball
    assert _angle_deg(final["q_camera"], analytic) < 0.05  # exact projections: the fit's zero is the fixation
    assert len(out["history"]) == 3 and out["history"][-1]["offset_px"] < 0.05
    centre = (32 - 1) / 2
    for key in TRUTH["position_keys"]:
        assert (final[key] - centre).abs().max() < 0.05


def test_the_servo_stops_with_a_warning_when_the_detector_is_never_sure():
    env = make_env("ball_fixation", num_envs=2, seed=0, image_size=32, episode_length=60)
    state = env.reset()
    keys = {**TRUTH, "confidence_keys": ["unsure_left", "unsure_right"]}
    for key in keys["confidence_keys"]:
        state[key] = torch.zeros(2, 1)
    before = state["q_camera"].clone()
    with pytest.warns(RuntimeWarning, match=r"servo stopped after 0 of 2 iterations: 0 sure detections"):
        out = servo_to_detection(env, state, 2, image_size=32, probes=2, **keys)
    env.close()
    assert out["history"] == []
    assert (out["state"]["q_camera"] - before).abs().max() <= 2 * 0.02 + 1e-6  # only the two probes moved them


def test_robots_on_their_own_scenes_each_reach_their_own_target():
    """same_scene=False: one Jacobian (the cameras'), one intercept per robot: object_fixation's scenes differ."""
    env = make_env("object_fixation", num_envs=4, seed=5, image_size=32, episode_length=60)
    state = env.reset()
    analytic = state["privileged", "object_fixation_q_camera"]
    assert _angle_deg(analytic[0], analytic[1]) > 1.0  # the robots' targets differ
    visible = (state["privileged", "object_visible_left"] & state["privileged", "object_visible_right"])[:, 0]
    out = servo_to_detection(env, state, 3, image_size=32, same_scene=False,
                             generator=torch.Generator().manual_seed(0), **TRUTH)
    env.close()
    reached = torch.rad2deg((out["state"]["q_camera"] - analytic).norm(dim=-1))
    assert visible.any() and (reached[visible] < 0.05).all(), reached
