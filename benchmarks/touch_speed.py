"""Stage 3's cost per training episode: the paper-faithful loop against the default, side by side.

    python benchmarks/touch_speed.py [--quick] [--episodes N] [--rounds R] [--upf F] [--batch B] [--num-envs N]
        [--no-compile] [--loop-env vectorized|dm_control] [--loop-frames N]

Both settings train the same P2 episodes of ``stages.touch`` for r_cart (no stage 0-2 needed; the env,
networks, trainer and evaluations of every reward) in this one process, alternating for ``--rounds`` rounds
(the machine's speed drifts by 20-30 % over minutes; alternating exposes both to the same drift), each
reporting its fastest round:

* ``ours``: stage 3 of ``python recipes/touch.py protocol=P2`` (the laptop budget, composed here as the
  recipe composes it: TD3, its updates per robot-step, batch, robots per env call, rates, the averaged
  actor, the compiled update and its periodic evaluations), shortened to ``--episodes``; ``--upf``,
  ``--batch``, ``--num-envs`` and ``--no-compile`` change one part of it. A compiled run's one-off
  compilation (``compile_s``) is reported apart and left out of its per-1000-episode figure, which is what
  a long run pays;
* ``paper``: the same with the paper's learner: DDPG at its own rates (actor 1e-4, tau 0.001, constant),
  one update of batch 32 per robot-step (the paper's N_b), 4 robots per env call, no average, eager. The
  paper evaluates only after training; this loop pays the default's periodic evaluations as well, so the
  ratio is the one a user of the recipe sees.

Then our TD3 loop against Stable-Baselines3's TD3 (the ``bench`` extra; ``nan`` without it) on the same
P2 touch env through the gymnasium adapter, both at one update of batch 32 per step on one robot; ours
eagerly and compiled (the compile lever alone: ``compile_speedup``), SB3 against the compiled one. The
compiled loop and SB3's alternate for ``--rounds`` rounds as well, fastest of each. The env is ``--loop-env``:
``vectorized`` (default: the MuJoCo-batch env stage 3 trains on, here with one robot) or ``dm_control``
(the suite env it is bit-equal to, slower per step: a cost both loops share, which pulls the ratio toward 1);
``--loop-frames 0`` leaves this comparison out.

The default 200 episodes time the loops before either learns (every episode runs to its 100-step cap); a
run's later episodes end at the touch, sooner for the learner that has learned: ``--episodes 6000`` times
the budget's whole P2 run (``*_frames_per_episode`` shows how long each loop's episodes were).

Whether ``ours`` learns no worse per episode is a training question, answered by test success at a fixed
episode count on 3 seeds with the recipe (``benchmarks/RESULTS.md``), not by this timing.

Last line: ``touch_speed: paper_s_per_1000=<s> ours_s_per_1000=<s> compile_s=<s> speedup_vs_paper_loop=<x>
speedup_per_round=<x>,... paper_frames_per_episode=<f> ours_frames_per_episode=<f> td3_eager_steps_per_s=<f>
td3_steps_per_s=<f> compile_speedup=<x> sb3_td3_steps_per_s=<f> td3_ratio_vs_sb3=<x> td3_ratio_per_round=<x>,... loop_env=<env> ours=<setting>``
(the ratios: the fastest of each; per round: each pair's own).
"""

from __future__ import annotations

# mujoco picks its GL backend when it is first imported: stagewise_trl sets the headless default.
import stagewise_trl  # noqa: F401

# isort: split
import argparse
import dataclasses
import tempfile
import time

import numpy as np
import torch

from stagewise_trl.exploration import make_exploration, touch_sigma
from stagewise_trl.hydra_config import compose
from stagewise_trl.models import make_touch_actor, make_touch_critic
from stagewise_trl.objectives.update import DDPGConfig, make_td3_update
from stagewise_trl.stages import touch as stage3
from stagewise_trl.stages.chain import register_touch_recipe
from stagewise_trl.stages.touch import TouchConfig
from stagewise_trl.tasks import make_env
from stagewise_trl.trainer import OffPolicyTrainer, TrainerConfig, make_replay_buffer


def default_p2_touch(episodes: int) -> TouchConfig:
    """Stage 3 of ``python recipes/touch.py protocol=P2 reward=r_cart`` as the recipe composes it (the laptop
    budget), for ``episodes`` training episodes, one test episode and no video, logging off (its ``out_dir``
    is set per run by :func:`seconds_per_1000_episodes`)."""
    register_touch_recipe()
    touch = compose("touch", ["protocol=P2", "reward=r_cart", "seed=5"]).touch
    return dataclasses.replace(touch, train_episodes=episodes, test_episodes=1, video_episodes=0,
                               wandb_mode="disabled", progress=False)


def paper_learner(touch: TouchConfig) -> TouchConfig:
    """``touch`` with the paper's learner: DDPG at its own rates (DDPGConfig's defaults), one update of batch 32
    per robot-step on 4 robots, no average, eager."""
    return dataclasses.replace(touch, algorithm="ddpg", updates_per_frame=1.0, batch_size=32, num_envs=4,
                               policy_average=0.0, ddpg=DDPGConfig(compile="false"))


def seconds_per_1000_episodes(cfg: TouchConfig) -> tuple[float, dict, float]:
    """Train stage 3 with ``cfg`` in a fresh folder; (wall per 1000 episodes without the one-off compilation, summary,
    compilation seconds)."""
    with tempfile.TemporaryDirectory() as out:
        cfg = dataclasses.replace(cfg, out_dir=out)
        run = stage3._TouchRun(cfg, stage3.BallPlan.of(cfg, None), stage3.make_reward(cfg.reward))
        t0 = time.perf_counter()
        summary = run.trainer.train()
        compile_s = run.trainer.update.compile_seconds or 0.0
        wall = time.perf_counter() - t0 - compile_s
        run.trainer.close()
    return wall / summary["episodes"] * 1000, summary, compile_s


def td3_loop_steps_per_s(frames: int, warmup: int, compile: str, vectorized: bool) -> float:
    """Our TD3 loop on one P2 touch robot: one update of batch 32 per step, no evaluation (compilation left out)."""
    spec = make_env("touch").action_spec
    actor, critic = make_touch_actor(spec), make_touch_critic(spec)
    with tempfile.TemporaryDirectory() as out:
        cfg = TrainerConfig(total_frames=frames, frames_per_batch=100, init_random_frames=warmup, batch_size=32,
                            updates_per_frame=1.0, buffer_size=frames, eval_episodes=0, eval_every_frames=frames,
                            checkpoint_every_frames=frames, log_every_frames=frames, out_dir=out,
                            wandb_mode="disabled", progress=False)
        update = make_td3_update(actor, critic, spec, DDPGConfig(actor_lr=1e-3, tau=0.005, compile=compile))
        trainer = OffPolicyTrainer(cfg, lambda: make_env("touch", protocol="P2", seed=0, vectorized=vectorized),
                                   actor, update,
                                   exploration=make_exploration(spec, touch_sigma()),
                                   replay_buffer=make_replay_buffer(frames))
        t0 = time.perf_counter()
        trainer.train()
        wall = time.perf_counter() - t0 - (update.compile_seconds or 0.0)
        trainer.close()
    return frames / wall


def sb3_td3_steps_per_s(frames: int, warmup: int, vectorized: bool) -> float:
    """Stable-Baselines3's TD3 on the same env through ``GymAdapter``: one update of batch 32 per step."""
    try:
        from stable_baselines3 import TD3
        from stable_baselines3.common.noise import NormalActionNoise
    except ImportError:
        return float("nan")
    from stagewise_trl.gym_env import GymAdapter

    env = GymAdapter(make_env("touch", protocol="P2", seed=0, vectorized=vectorized), obs_keys=("q_camera", "q_robot"),
                     flatten=True, info_keys=())
    bound = float(np.max(env.action_space.high))
    noise = NormalActionNoise(np.zeros(7), np.array([0.01] * 4 + [0.04] * 3) / bound)  # SB3's [-1, 1] scale
    model = TD3("MlpPolicy", env, learning_rate=1e-3, buffer_size=frames, learning_starts=warmup, batch_size=32,
                tau=0.005, gamma=0.99, train_freq=1, gradient_steps=1, action_noise=noise,
                policy_kwargs={"net_arch": {"pi": [200, 150], "qf": [250, 200]}}, device="cpu", verbose=0, seed=0)
    t0 = time.perf_counter()
    model.learn(total_timesteps=frames)
    return frames / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="a smoke run: 40 episodes, at most 2000 loop steps, 1 round")
    parser.add_argument("--episodes", type=int, default=200, help="training episodes per setting and round")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds of each comparison")
    parser.add_argument("--upf", type=float, default=None, help="ours: updates per robot-step (default: the budget's)")
    parser.add_argument("--batch", type=int, default=None, help="ours: minibatch size (default: the budget's)")
    parser.add_argument("--num-envs", type=int, default=None, help="ours: robots per env call (default: the budget's)")
    parser.add_argument("--no-compile", action="store_true", help="ours: the eager update")
    parser.add_argument("--loop-frames", type=int, default=6000,
                        help="steps of the TD3 vs SB3 loops (0: leave that comparison out, its figures nan)")
    parser.add_argument("--loop-env", choices=("vectorized", "dm_control"), default="vectorized",
                        help="the one-robot env of the TD3 vs SB3 loops")
    args = parser.parse_args()
    torch.set_num_threads(1)
    episodes, loop_frames, rounds = ((40, min(args.loop_frames, 2000), 1) if args.quick
                                     else (args.episodes, args.loop_frames, args.rounds))
    ours_cfg = default_p2_touch(episodes)
    changed = {name: value for name, value in (("updates_per_frame", args.upf), ("batch_size", args.batch),
                                               ("num_envs", args.num_envs)) if value is not None}
    ours_cfg = dataclasses.replace(ours_cfg, **changed)
    if args.no_compile:
        ours_cfg = dataclasses.replace(ours_cfg, ddpg=dataclasses.replace(ours_cfg.ddpg, compile="false"))
    setting = (f"{ours_cfg.algorithm},upf{ours_cfg.updates_per_frame:g},batch{ours_cfg.batch_size},"
               f"robots{ours_cfg.num_envs},compile_{ours_cfg.ddpg.compile}")
    paper_rounds, ours_rounds, compile_s = [], [], 0.0
    for _ in range(rounds):
        paper_s, s_paper, _ = seconds_per_1000_episodes(paper_learner(ours_cfg))
        ours_s, s_ours, compiled = seconds_per_1000_episodes(ours_cfg)
        compile_s = max(compile_s, compiled)  # paid once per process: later rounds reuse the graphs
        paper_rounds.append(paper_s)
        ours_rounds.append(ours_s)
        print(f"paper loop (DDPG, 1 update of batch 32 per robot-step, eager): {paper_s:.1f} s per 1000 episodes "
              f"({s_paper['updates']} updates, {s_paper['frames']} frames); ours ({setting}, evaluations "
              f"{ours_cfg.eval_episodes} every {ours_cfg.eval_every_episodes} episodes): {ours_s:.1f} s "
              f"({s_ours['updates']} updates, {s_ours['frames']} frames)", flush=True)
    paper, ours = min(paper_rounds), min(ours_rounds)
    if loop_frames > 0:
        warmup = loop_frames // 10
        vectorized = args.loop_env == "vectorized"
        td3_eager = td3_loop_steps_per_s(loop_frames, warmup, "false", vectorized)
        loops = [(td3_eager if args.no_compile else td3_loop_steps_per_s(loop_frames, warmup, "true", vectorized),
                  sb3_td3_steps_per_s(loop_frames, warmup, vectorized)) for _ in range(rounds)]
        td3, sb3 = (max(r) for r in zip(*loops))
        print(f"TD3 loop, one robot of the {args.loop_env} env, 1 update of batch 32 per step: ours eager "
              f"{td3_eager:.1f} steps/s; rounds (ours compiled, Stable-Baselines3): "
              f"{', '.join(f'{a:.1f} / {b:.1f}' for a, b in loops)}")
    else:
        td3_eager = td3 = sb3 = float("nan")
        loops = [(td3, sb3)]
    frames_per_episode = {name: s["frames"] / s["episodes"] for name, s in (("paper", s_paper), ("ours", s_ours))}
    print(f"touch_speed: paper_s_per_1000={paper:.1f} ours_s_per_1000={ours:.1f} compile_s={compile_s:.1f} "
          f"speedup_vs_paper_loop={paper / ours:.3f} "
          f"speedup_per_round={','.join(f'{a / b:.2f}' for a, b in zip(paper_rounds, ours_rounds))} "
          f"paper_frames_per_episode={frames_per_episode['paper']:.1f} "
          f"ours_frames_per_episode={frames_per_episode['ours']:.1f} "
          f"td3_eager_steps_per_s={td3_eager:.1f} td3_steps_per_s={td3:.1f} "
          f"compile_speedup={td3 / td3_eager:.3f} sb3_td3_steps_per_s={sb3:.1f} td3_ratio_vs_sb3={td3 / sb3:.3f} "
          f"td3_ratio_per_round={','.join(f'{a / b:.2f}' for a, b in loops)} loop_env={args.loop_env} ours={setting}")


if __name__ == "__main__":
    main()
