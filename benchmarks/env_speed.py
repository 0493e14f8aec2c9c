"""Env throughput per task: the TorchRL env against raw MuJoCo on the same model, in one run.

    python benchmarks/env_speed.py [--quick]

The raw baseline does the physics and rendering work a step needs and nothing else — no
Python task logic, no TensorDicts: ``mj_step`` with the task's substeps on the same episodes
(touch: 100-step episodes from the P1 pose, uniform actions over the bounds), or setting
the head, kinematics and rendering both cameras with one reused renderer (fixation; twice
around the finger move for hand fixation). Steps are robot-steps: an env call with
``num_envs`` robots counts ``num_envs`` steps. Baseline and env alternate in repeats, and the
best repeat of each is kept (the least disturbed by other processes).
Last line: ``env_speed: object_fixation=<steps/s> hand_fixation=<steps/s> touch=<steps/s> ratio_min=<f>``.
"""

from __future__ import annotations

# mujoco picks its GL backend when it is first imported: stagewise_trl sets the headless default.
import stagewise_trl  # noqa: F401

# isort: split
import argparse
import time

import mujoco
import numpy as np
import torch

from stagewise_trl.tasks import make_env, make_task, scene

NUM_ENVS = {"object_fixation": 4, "hand_fixation": 4, "touch": 32}  # robots per env call (the measured tasks)


def raw_steps_per_s(name: str, steps: int) -> float:
    task = make_task(name, seed=0)
    model = mujoco.MjModel.from_xml_string(scene.build_scene_xml(task.scene_options))
    data = mujoco.MjData(model)
    idx = scene.SceneIndex(model)
    q_home = np.deg2rad(scene.P1_DEG)
    data.qpos[idx.arm_qpos] = q_home
    data.ctrl[idx.arm_act] = q_home
    mujoco.mj_forward(model, data)
    rng = np.random.default_rng(0)
    if name == "touch":
        # Same workload as the env: episodes of episode_length steps from the P1 pose (ball reset too),
        # uniform actions over the bounds, servo target = measured angle + action.
        bound = task.action_bound
        actions = rng.uniform(-bound, bound, size=(steps, 7))
        ball = idx.ball_qpos
        initial_ball = data.qpos[ball:ball + 7].copy()
        start = time.perf_counter()
        for i, a in enumerate(actions):
            if i % task.episode_length == 0:
                mujoco.mj_resetData(model, data)
                data.qpos[idx.arm_qpos] = q_home
                data.ctrl[idx.arm_act] = q_home
                data.qpos[ball:ball + 7] = initial_ball
                mujoco.mj_forward(model, data)
            data.ctrl[idx.arm_act] = data.qpos[idx.arm_qpos] + a
            mujoco.mj_step(model, data, task.n_sub_steps)
        return steps / (time.perf_counter() - start)
    renderer = mujoco.Renderer(model, task.image_size, task.image_size)
    head = scene.fixation_angles(np.array([0.6, 0.0, 0.9]))
    renders = 2 if name == "hand_fixation" else 1
    start = time.perf_counter()
    for _ in range(steps):
        head = np.clip(head + rng.uniform(-0.02, 0.02, 3), scene.HEAD_LOW, scene.HEAD_HIGH)
        data.qpos[idx.head_qpos] = head
        mujoco.mj_step(model, data, task.n_sub_steps)
        for _ in range(renders):
            mujoco.mj_kinematics(model, data)
            mujoco.mj_camlight(model, data)
            for cam in idx.cameras:
                renderer.update_scene(data, camera=cam)
                renderer.render()
    elapsed = time.perf_counter() - start
    renderer.close()
    return steps / elapsed


def env_steps_per_s(name: str, steps: int) -> float:
    num_envs = NUM_ENVS[name]
    env = make_env(name, num_envs=num_envs, seed=0)
    td = env.reset()
    generator = torch.Generator().manual_seed(0)
    low, high = env.action_spec.space.low, env.action_spec.space.high
    calls = max(1, steps // num_envs)
    actions = low + (high - low) * torch.rand((calls, *low.shape), generator=generator)
    start = time.perf_counter()
    for action in actions:
        td["action"] = action
        _, td = env.step_and_maybe_reset(td)
    elapsed = time.perf_counter() - start
    env.close()
    return calls * num_envs / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="fewer steps and repeats (< 60 s)")
    parser.add_argument("--repeats", type=int, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    repeats = args.repeats or (2 if args.quick else 3)
    steps = {"touch": 1600 if args.quick else 6400, "object_fixation": 200 if args.quick else 800,
             "hand_fixation": 100 if args.quick else 400}
    env_rate, ratios = {}, {}
    for name in NUM_ENVS:  # ball_fixation renders like object_fixation: not measured twice
        raw, wrapped = [], []
        for _ in range(repeats):
            raw.append(raw_steps_per_s(name, steps[name]))
            wrapped.append(env_steps_per_s(name, steps[name]))
        env_rate[name], raw_rate = max(wrapped), max(raw)
        ratios[name] = env_rate[name] / raw_rate
        print(f"{name:16s} env={env_rate[name]:8.1f} robot-steps/s (num_envs={NUM_ENVS[name]})  "
              f"raw={raw_rate:8.1f} steps/s  ratio={ratios[name]:.3f}", flush=True)
    print(f"env_speed: object_fixation={env_rate['object_fixation']:.1f} hand_fixation={env_rate['hand_fixation']:.1f} "
          f"touch={env_rate['touch']:.1f} ratio_min={min(ratios.values()):.3f}")


if __name__ == "__main__":
    main()
