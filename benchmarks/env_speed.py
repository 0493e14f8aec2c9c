"""Env throughput per task: the TorchRL env against raw MuJoCo on the same model, in one run.

    python benchmarks/env_speed.py [--quick]

The raw baseline does the physics and rendering work a step needs and nothing else — no
Python task logic, no TensorDicts: ``mj_step`` with the task's substeps on the same episodes
(touch: 100-step episodes from the P1 pose, uniform actions over the bounds), or setting
the head, kinematics and rendering both cameras with one reused renderer (fixation; twice
around the finger move for hand fixation). Steps are robot-steps: an env call with
``num_envs`` robots counts ``num_envs`` steps. Baseline and env alternate in repeats, and the
best repeat of each is kept (the least disturbed by other processes).
The touch task is measured twice against the same raw baseline: ``make_env``'s default path
(``touch``: 32 dm_control environments) and the vectorised batch path (``touch_vectorized``:
``make_env("touch", num_envs=32, vectorized=True)``, one ``mujoco.batch.Batch``), alternating.
Last line: ``env_speed: object_fixation=<steps/s> hand_fixation=<steps/s> touch=<steps/s> ratio_min=<f>
touch_vectorized=<steps/s> touch_vectorized_ratio=<f>`` (``ratio_min`` over the three default paths,
as before; the two vectorised fields come last). ``--only touch`` measures the touch task alone;
``--clock cpu`` times with the process's CPU time instead of wall time (for a shared machine).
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
# Wall time by default; --clock cpu uses this process's CPU time, which leaves out the time spent
# waiting for a core on a shared machine (contention still slows the CPU work itself a little).
CLOCK = time.perf_counter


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
        start = CLOCK()
        for i, a in enumerate(actions):
            if i % task.episode_length == 0:
                mujoco.mj_resetData(model, data)
                data.qpos[idx.arm_qpos] = q_home
                data.ctrl[idx.arm_act] = q_home
                data.qpos[ball:ball + 7] = initial_ball
                mujoco.mj_forward(model, data)
            data.ctrl[idx.arm_act] = data.qpos[idx.arm_qpos] + a
            mujoco.mj_step(model, data, task.n_sub_steps)
        return steps / (CLOCK() - start)
    renderer = mujoco.Renderer(model, task.image_size, task.image_size)
    head = scene.fixation_angles(np.array([0.6, 0.0, 0.9]))
    renders = 2 if name == "hand_fixation" else 1
    start = CLOCK()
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
    elapsed = CLOCK() - start
    renderer.close()
    return steps / elapsed


def env_steps_per_s(name: str, steps: int, vectorized: bool = False) -> float:
    num_envs = NUM_ENVS[name]
    env = make_env(name, num_envs=num_envs, seed=0, **({"vectorized": True} if vectorized else {}))
    td = env.reset()
    generator = torch.Generator().manual_seed(0)
    low, high = env.action_spec.space.low, env.action_spec.space.high
    calls = max(1, steps // num_envs)
    actions = low + (high - low) * torch.rand((calls, *low.shape), generator=generator)
    start = CLOCK()
    for action in actions:
        td["action"] = action
        _, td = env.step_and_maybe_reset(td)
    elapsed = CLOCK() - start
    env.close()
    return calls * num_envs / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="fewer steps and repeats (< 60 s)")
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--only", choices=tuple(NUM_ENVS), default=None, help="measure one task only")
    parser.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                        help="wall time (default) or this process's CPU time (for a shared machine)")
    args = parser.parse_args()
    global CLOCK
    CLOCK = time.perf_counter if args.clock == "wall" else time.process_time
    torch.set_num_threads(1)
    repeats = args.repeats or (2 if args.quick else 3)
    steps = {"touch": 1600 if args.quick else 6400, "object_fixation": 200 if args.quick else 800,
             "hand_fixation": 100 if args.quick else 400}
    nan = float("nan")
    env_rate, ratios = dict.fromkeys(NUM_ENVS, nan), dict.fromkeys(NUM_ENVS, nan)
    for name in NUM_ENVS if args.only is None else (args.only,):  # ball_fixation renders like object_fixation
        raw, wrapped, vectorized = [], [], []
        for _ in range(repeats):
            raw.append(raw_steps_per_s(name, steps[name]))
            wrapped.append(env_steps_per_s(name, steps[name]))
            if name == "touch":
                vectorized.append(env_steps_per_s(name, steps[name], vectorized=True))
        env_rate[name], raw_rate = max(wrapped), max(raw)
        ratios[name] = env_rate[name] / raw_rate
        print(f"{name:16s} env={env_rate[name]:8.1f} robot-steps/s (num_envs={NUM_ENVS[name]})  "
              f"raw={raw_rate:8.1f} steps/s  ratio={ratios[name]:.3f}", flush=True)
        if vectorized:
            env_rate["touch_vectorized"] = max(vectorized)
            ratios["touch_vectorized"] = env_rate["touch_vectorized"] / raw_rate
            print(f"{'touch vectorized':16s} env={env_rate['touch_vectorized']:8.1f} robot-steps/s "
                  f"(num_envs={NUM_ENVS[name]})  raw={raw_rate:8.1f} steps/s  "
                  f"ratio={ratios['touch_vectorized']:.3f}", flush=True)
    measured = [ratios[name] for name in NUM_ENVS if ratios[name] == ratios[name]]
    print(f"env_speed: object_fixation={env_rate['object_fixation']:.1f} hand_fixation={env_rate['hand_fixation']:.1f} "
          f"touch={env_rate['touch']:.1f} ratio_min={min(measured):.3f} "
          f"touch_vectorized={env_rate.get('touch_vectorized', nan):.1f} "
          f"touch_vectorized_ratio={ratios.get('touch_vectorized', nan):.3f}")


if __name__ == "__main__":
    main()
