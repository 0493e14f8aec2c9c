"""DDPG speed: (a) one update of the library vs plain PyTorch, (b) the touch training loop vs SB3.

(a) ``DDPGUpdate`` (InvertingGradientDDPGLoss + fused Adam + FastSoftUpdate, the trainer's own
    update) against plain-PyTorch DDPG updates of the same networks (touch sizes: actor
    10-200-150-7, critic 17-250-200-1) on the same pre-built batch of 32, with the same inverting
    gradients. Three plain variants: textbook (critic step, then actor step) with default Adam,
    the same with fused Adam, and one fused backward with fused Adam (the work DDPGLoss does).
    Variants run interleaved in rounds; the headline ratio is the median over rounds of
    ours / (fastest plain variant of that round), so load changes on a shared machine cancel.
(b) Steps/s of the whole training loop on the touch env (``OffPolicyTrainer``: Collector +
    replay buffer + one update per frame) against Stable-Baselines3 DDPG (same network sizes,
    batch, warm-up, buffer, one gradient step per env step) on the same env through the public
    gymnasium adapter over the TorchRL touch env (``stagewise_trl.gym_env.GymAdapter``, headline).
    Also printed: SB3 with a subclass of it that steps the dm_control environment directly (SB3
    then pays no TorchRL env cost: the stricter comparison) and, with ``--vec_envs N``, both with
    N robots per step (TorchRL batched env / SB3 DummyVecEnv of direct adapters), one update per
    transition. ``nan`` when stable-baselines3 is not installed.

(c) The same update with ``compile=True`` (``torch.compile`` of the losses and their
    gradients in one graph, the fused Adam and the soft targets after it), its compilation time measured at the first call, and stage 1's
    pixel update against its plain-PyTorch twin, against itself with the detector regression's
    own encoder pass (the order before ``AuxiliaryUpdate`` shared one feature scope), and with its
    convolutions in bf16 (``conv_precision="bf16"``; fp32 otherwise). The encoder has stage 1's
    sizes (``ObjectFixationConfig``: 8 channels, 8 keypoints; earlier, 16 channels).

Usage: ``python benchmarks/ddpg_speed.py [--quick]``. The last line is
``ddpg_speed: update_ratio_vs_plain=<f> loop_steps_per_s=<f> loop_ratio_vs_sb3=<f or nan> ...`` (then the
pixel update's and the compiled update's ratios, the compilation seconds, and the loop with the
compiled update — its compilation inside its wall time — against the same SB3 figure).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from stagewise_trl.exploration import make_exploration, touch_sigma  # noqa: E402
from stagewise_trl.models import make_touch_actor, make_touch_critic  # noqa: E402
from stagewise_trl.objectives import InvertingGradientDDPGLoss, invert_gradients  # noqa: E402
from stagewise_trl.objectives.update import DDPGUpdate, make_ddpg_update  # noqa: E402
from stagewise_trl.trainer import OffPolicyTrainer, TrainerConfig, make_replay_buffer  # noqa: E402

B = 32


def _touch_spec():
    from torchrl.data import Bounded

    bound = math.radians(5.0)
    return Bounded(low=-bound, high=bound, shape=(7,))


def touch_batch(gen: torch.Generator, size: int = B) -> TensorDict:
    """A random replay batch of the touch task's keys (the updates' input; benchmarks/seeds_vmap.py too)."""
    def r(*s):
        return torch.randn(*s, generator=gen)

    return TensorDict({"q_camera": r(size, 3), "q_robot": r(size, 7), "action": r(size, 7) * 0.05,
                       "next": {"q_camera": r(size, 3), "q_robot": r(size, 7), "reward": r(size, 1),
                                "done": r(size, 1) > 1.5, "terminated": r(size, 1) > 1.5}}, [size])


class PlainDDPG:
    """Textbook DDPG in plain PyTorch: critic step, then actor step through the updated critic."""

    def __init__(self, actor_net, critic_net, low, high, *, fused: bool, fused_backward: bool = False,
                 gamma=0.99, tau=0.001):
        self.actor, self.critic = actor_net, critic_net
        self.target_actor, self.target_critic = copy.deepcopy(actor_net), copy.deepcopy(critic_net)
        for p in [*self.target_actor.parameters(), *self.target_critic.parameters()]:
            p.requires_grad_(False)
        kw = {"fused": True} if fused else {}
        self.opt_a = torch.optim.Adam(self.actor.parameters(), lr=1e-4, **kw)
        self.opt_c = torch.optim.Adam(self.critic.parameters(), lr=1e-3, **kw)
        self.low, self.high, self.gamma, self.tau = low, high, gamma, tau
        self.fused_backward = fused_backward
        self.targets = [*self.target_actor.parameters(), *self.target_critic.parameters()]
        self.sources = [*self.actor.parameters(), *self.critic.parameters()]
        self.critic_params = list(self.critic.parameters())

    def __call__(self, obs, act, next_obs, reward, terminated):
        with torch.no_grad():
            not_term = (~terminated).float()
            y = reward + self.gamma * not_term * self.target_critic(*next_obs, self.target_actor(*next_obs))
        loss_c = (self.critic(*obs, act) - y).pow(2).mean()
        if self.fused_backward:  # one backward, critic frozen for the actor term (what DDPGLoss computes)
            for p in self.critic_params:
                p.requires_grad_(False)
            loss_a = -self.critic(*obs, invert_gradients(self.actor(*obs), self.low, self.high)).mean()
            for p in self.critic_params:
                p.requires_grad_(True)
            self.opt_a.zero_grad()
            self.opt_c.zero_grad()
            (loss_a + loss_c).backward()
            self.opt_c.step()
            self.opt_a.step()
        else:
            self.opt_c.zero_grad()
            loss_c.backward()
            self.opt_c.step()
            loss_a = -self.critic(*obs, invert_gradients(self.actor(*obs), self.low, self.high)).mean()
            self.opt_a.zero_grad()
            loss_a.backward()
            self.opt_a.step()
        with torch.no_grad():
            torch._foreach_lerp_(self.targets, self.sources, self.tau)


def _interleaved_rates(fns: dict, rounds: int, n: int, warmup: int) -> dict[str, list[float]]:
    """Calls per second of each function, in ``rounds`` rounds that alternate between them (load drifts alike)."""
    rates: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            for _ in range(warmup):
                fn()
            t = time.perf_counter()
            for _ in range(n):
                fn()
            rates[name].append(n / (time.perf_counter() - t))
    return rates


def bench_update(rounds: int, n: int, warmup: int = 50) -> dict:
    torch.manual_seed(0)
    spec = _touch_spec()
    gen = torch.Generator().manual_seed(0)
    td = touch_batch(gen)
    actor, critic = make_touch_actor(spec), make_touch_critic(spec)
    loss = InvertingGradientDDPGLoss(actor, critic)
    loss.make_value_estimator(gamma=0.99)
    ours = DDPGUpdate(loss, actor_lr=1e-4, critic_lr=1e-3, tau=0.001)
    low, high = loss.action_low, loss.action_high
    obs = (td["q_camera"], td["q_robot"])
    nxt = (td["next", "q_camera"], td["next", "q_robot"])
    args = (obs, td["action"], nxt, td["next", "reward"], td["next", "terminated"])
    plains = {
        "plain": PlainDDPG(copy.deepcopy(actor.module), copy.deepcopy(critic.module), low, high, fused=False),
        "plain_fusedadam": PlainDDPG(copy.deepcopy(actor.module), copy.deepcopy(critic.module), low, high,
                                     fused=True),
        "plain_fusedall": PlainDDPG(copy.deepcopy(actor.module), copy.deepcopy(critic.module), low, high,
                                    fused=True, fused_backward=True),
    }
    loss_torchrl = InvertingGradientDDPGLoss(copy.deepcopy(actor), copy.deepcopy(critic), fast=False)
    loss_torchrl.make_value_estimator(gamma=0.99)
    ours_torchrl_path = DDPGUpdate(loss_torchrl, actor_lr=1e-4, critic_lr=1e-3, tau=0.001)
    loss_compiled = InvertingGradientDDPGLoss(copy.deepcopy(actor), copy.deepcopy(critic))
    loss_compiled.make_value_estimator(gamma=0.99)
    ours_compiled = DDPGUpdate(loss_compiled, actor_lr=1e-4, critic_lr=1e-3, tau=0.001, compile=True)
    t = time.perf_counter()
    ours_compiled(td)  # compiles the whole update (or falls back to eager with a warning)
    compile_s = time.perf_counter() - t
    fns = {"ours": lambda: ours(td), "ours_compiled": lambda: ours_compiled(td),
           "ours_torchrl_path": lambda: ours_torchrl_path(td),
           **{k: (lambda p=p: p(*args)) for k, p in plains.items()}}
    rates = _interleaved_rates(fns, rounds, n, warmup)
    ratio = {k: statistics.median(o / p for o, p in zip(rates["ours"], rates[k], strict=True))
             for k in rates if k != "ours"}
    # headline: against the fastest plain variant of each round (the strictest comparison)
    best_plain = [max(rates[k][i] for k in plains) for i in range(rounds)]
    ratio["best_plain"] = statistics.median(o / p for o, p in zip(rates["ours"], best_plain, strict=True))
    ratio["compiled_vs_best_plain"] = statistics.median(
        o / p for o, p in zip(rates["ours_compiled"], best_plain, strict=True))
    return {"rates": {k: statistics.median(v) for k, v in rates.items()}, "ratios": ratio,
            "compile_s": compile_s, "compiled": ours_compiled.compiled}


# -- (b) the whole loop on the touch env ---------------------------------------------------------
def _touch_env_fn(seed=0, num_envs=1):
    from stagewise_trl.tasks import make_env

    return lambda: make_env("touch", num_envs=num_envs, protocol="P1", seed=seed)


def bench_loop_ours(frames: int, warmup: int, buffer: int, num_envs: int = 1, compile: bool = False) -> tuple:
    """(steps/s of the whole loop, seconds of its update's compilation or None); the wall time includes it."""
    from stagewise_trl.models import make_touch_actor, make_touch_critic
    from stagewise_trl.objectives.update import DDPGConfig

    env_fn = _touch_env_fn(num_envs=num_envs)
    spec = _touch_env_fn()().action_spec
    actor, critic = make_touch_actor(spec), make_touch_critic(spec)
    with tempfile.TemporaryDirectory() as out:
        cfg = TrainerConfig(total_frames=frames, frames_per_batch=100, init_random_frames=warmup,
                            updates_per_frame=1.0, buffer_size=buffer, eval_episodes=0,
                            eval_every_frames=frames, checkpoint_every_frames=frames, log_every_frames=frames,
                            out_dir=out, wandb_mode="disabled", progress=False)
        update = make_ddpg_update(actor, critic, spec, DDPGConfig(compile=compile))
        trainer = OffPolicyTrainer(cfg, env_fn, actor, update,
                                   exploration=make_exploration(spec, touch_sigma()),
                                   replay_buffer=make_replay_buffer(buffer))
        t = time.perf_counter()
        summary = trainer.train()
        wall = time.perf_counter() - t
        trainer.close()
    assert summary["frames"] == frames
    return frames / wall, update.compile_seconds


def bench_loop_sb3(frames: int, warmup: int, buffer: int, num_envs: int = 1, direct: bool = False) -> float:
    try:
        import gymnasium as gym
        from stable_baselines3 import DDPG
        from stable_baselines3.common.noise import NormalActionNoise, VectorizedActionNoise
        from stable_baselines3.common.vec_env import DummyVecEnv
    except ImportError:
        return float("nan")

    from stagewise_trl.gym_env import GymAdapter

    class DirectTouchGym(GymAdapter):
        """The public adapter's spaces and seeding, but stepping the dm_control environment itself
        (SB3 then pays no TorchRL env cost: the stricter comparison)."""

        def reset(self, *, seed=None, options=None):
            gym.Env.reset(self, seed=seed)
            if seed is not None:
                self.env.set_seed(seed)  # seeds the task that the dm_control environment runs
            return self._obs(self.env.dm_envs[0].reset()), {}

        @staticmethod
        def _obs(ts):
            return np.concatenate([ts.observation["q_camera"], ts.observation["q_robot"]]).astype(np.float32)

        def step(self, action):
            dm = self.env.dm_envs[0]
            ts = dm.step(np.asarray(action, dtype=np.float32))
            last = ts.last()
            term = bool(last and (ts.discount == 0.0 or getattr(dm.task, "touched", False)))
            return self._obs(ts), float(ts.reward or 0.0), term, bool(last and not term), {}

    def make(seed=0):
        # the same env as our loop's (_touch_env_fn), seen through the public gymnasium adapter
        adapter = DirectTouchGym if direct else GymAdapter
        return adapter(_touch_env_fn(seed)(), obs_keys=("q_camera", "q_robot"), flatten=True, info_keys=())

    env = make() if num_envs == 1 else DummyVecEnv([lambda i=i: make(i) for i in range(num_envs)])
    bound = float(np.max(env.action_space.high))
    sigma = np.array([0.01] * 4 + [0.04] * 3) / bound  # SB3 adds noise in its [-1, 1] action scale
    noise = NormalActionNoise(np.zeros(7), sigma)
    if num_envs > 1:
        noise = VectorizedActionNoise(noise, num_envs)
    # gradient_steps=-1: as many updates as transitions collected (num_envs per step), i.e. UTD 1
    model = DDPG("MlpPolicy", env, learning_rate=1e-3, buffer_size=buffer, learning_starts=warmup, batch_size=32,
                 tau=0.001, gamma=0.99, train_freq=1, gradient_steps=1 if num_envs == 1 else -1,
                 action_noise=noise,
                 policy_kwargs={"net_arch": {"pi": [200, 150], "qf": [250, 200]}}, device="cpu", verbose=0, seed=0)
    t = time.perf_counter()
    model.learn(total_timesteps=frames)
    return frames / (time.perf_counter() - t)


# -- (c) the fixation stages' pixel update ------------------------------------------------------------
def _pixel_batch(gen: torch.Generator, size: int = 32, detector_size: int = 64) -> TensorDict:
    def img():
        return torch.randint(0, 256, (B, size, size, 3), generator=gen, dtype=torch.uint8)

    def obs():
        return {"pixels_left": img(), "pixels_right": img(), "q_camera": torch.randn(B, 3, generator=gen) * 0.3,
                **{f"object_px_{c}": torch.rand(B, 2, generator=gen) * (detector_size - 1) for c in ("left", "right")},
                **{f"object_conf_{c}": torch.rand(B, 1, generator=gen) for c in ("left", "right")}}

    return TensorDict({**obs(), "action": torch.randn(B, 3, generator=gen) * 0.05,
                       "next": {**obs(), "reward": torch.randn(B, 1, generator=gen),
                                "done": torch.zeros(B, 1, dtype=torch.bool),
                                "terminated": torch.zeros(B, 1, dtype=torch.bool)}}, [B])


class PlainPixelUpdate:
    """The same pixel update in plain PyTorch: the encoder once on s (with its graph), DDPG (one
    backward, fused Adam) on its detached keypoint features, soft targets by one _foreach_lerp_,
    then one Adam step of the detector regression on the same encoder output."""

    def __init__(self, actor_net, critic_net, low, high, *, gamma=0.9, tau=0.005, detector_size=64):
        from stagewise_trl.models.fixation import _features_of, _target_features

        self.features, self.features_of = _target_features, _features_of
        self.actor, self.critic = actor_net, critic_net
        self.target_actor, self.target_critic = copy.deepcopy((actor_net, critic_net))
        for p in [*self.target_actor.parameters(), *self.target_critic.parameters()]:
            p.requires_grad_(False)
        enc = set(map(id, critic_net.encoder.parameters()))
        heads = [p for p in [*actor_net.parameters(), *critic_net.parameters()] if id(p) not in enc]
        self.opt = torch.optim.Adam(heads, lr=1e-3, fused=True)
        self.aux_opt = torch.optim.Adam(critic_net.encoder.parameters(), lr=1e-3)
        self.low, self.high, self.gamma, self.tau = low, high, gamma, tau
        self.targets = [*self.target_actor.parameters(), *self.target_critic.parameters()]
        self.sources = [*self.actor.parameters(), *self.critic.parameters()]
        self.q_params = list(critic_net.q.parameters())
        self.half, self.centre = detector_size / 2, (detector_size - 1) / 2

    def __call__(self, td):
        left, right, qc = td["pixels_left"], td["pixels_right"], td["q_camera"]
        nxt = td["next"]
        out = self.critic.encoder(left, right)  # with its graph, for the regression below; DDPG reads it detached
        with torch.no_grad():
            f = self.features_of(out)
            nf = self.features(self.target_critic.encoder, nxt["pixels_left"], nxt["pixels_right"])
            na = self.target_actor.pi(torch.cat([nf, nxt["q_camera"]], -1))
            nq = self.target_critic.q(torch.cat([nf, nxt["q_camera"], na], -1))
            y = nxt["reward"] + self.gamma * (~nxt["terminated"]).float() * nq
        loss_c = (self.critic.q(torch.cat([f, qc, td["action"]], -1)) - y).pow(2).mean()
        for p in self.q_params:
            p.requires_grad_(False)
        a = invert_gradients(self.actor.pi(torch.cat([f, qc], -1)), self.low, self.high)
        loss_a = -self.critic.q(torch.cat([f, qc, a], -1)).mean()
        for p in self.q_params:
            p.requires_grad_(True)
        self.opt.zero_grad()
        (loss_a + loss_c).backward()
        self.opt.step()
        with torch.no_grad():
            torch._foreach_lerp_(self.targets, self.sources, self.tau)
        loss = 0.0
        for cam, c in enumerate(("left", "right")):
            target = (td[f"object_px_{c}"] - self.centre) / self.half
            seen = (td[f"object_conf_{c}"] >= 0.5).float()
            pred = out[..., 3 * cam:3 * cam + 3]
            loss = loss + ((pred[..., :2] - target).pow(2).sum(-1, keepdim=True) * seen).sum() / seen.sum().clamp_min(1)
            loss = loss + 0.1 * torch.nn.functional.binary_cross_entropy_with_logits(pred[..., 2:3], seen)
        self.aux_opt.zero_grad()
        (loss / 2).backward()
        self.aux_opt.step()


def bench_pixel_update(rounds: int, n: int, warmup: int = 10) -> dict:
    """Stage 1's update (AuxiliaryUpdate over DDPGUpdate, TargetEncoder nets, 2x32x32 images) vs plain PyTorch."""
    from torchrl.data import Bounded

    from stagewise_trl.objectives.auxiliary import AuxiliaryUpdate, DetectorRegression
    from stagewise_trl.stages.fixation import ObjectFixationConfig, build_networks

    torch.manual_seed(0)
    spec = Bounded(low=-0.1, high=0.1, shape=(3,))
    td = _pixel_batch(torch.Generator().manual_seed(0))
    stage = ObjectFixationConfig()  # the networks and update settings stage 1 trains with (fp32 convolutions)
    actor, critic, encoder = build_networks(stage, spec, None)  # the pixel policy reads no detector
    actor_copy, critic_copy = copy.deepcopy((actor.module, critic.module))
    plain = PlainPixelUpdate(actor_copy, critic_copy, spec.space.low, spec.space.high)
    ours = AuxiliaryUpdate(make_ddpg_update(actor, critic, spec, stage.ddpg),
                           DetectorRegression(encoder))
    # the order before the shared feature scope: the RL update, then the regression's own encoder pass
    separate_nets = copy.deepcopy((actor, critic, encoder))
    separate_rl = make_ddpg_update(*separate_nets[:2], spec, stage.ddpg)
    separate_aux = DetectorRegression(separate_nets[2])
    separate_opt = torch.optim.Adam(list(separate_aux.parameters()), lr=1e-3)

    def separate(batch):
        separate_rl(batch)
        loss = separate_aux(batch)["loss_aux"]
        separate_opt.zero_grad(set_to_none=True)
        loss.backward()
        separate_opt.step()

    # the same update with the encoder's convolutions in bf16 (what conv_precision=auto picks where the CPU
    # has native bf16), from the same initial weights
    bf16_nets = build_networks(dataclasses.replace(stage, conv_precision="bf16"), spec, None)
    for twin, source in zip(bf16_nets[:2], (actor, critic), strict=True):
        twin.load_state_dict(source.state_dict())
    ours_bf16 = AuxiliaryUpdate(make_ddpg_update(*bf16_nets[:2], spec, stage.ddpg),
                                DetectorRegression(bf16_nets[2]))
    fns = {"ours": lambda: ours(td.clone()), "plain": lambda: plain(td), "separate_passes": lambda: separate(td.clone()),
           "ours_bf16": lambda: ours_bf16(td.clone())}
    rates = _interleaved_rates(fns, rounds, n, warmup)

    def ratio(a, b):
        return statistics.median(x / y for x, y in zip(rates[a], rates[b], strict=True))

    return {"rates": {k: statistics.median(v) for k, v in rates.items()}, "ratio": ratio("ours", "plain"),
            "speedup": ratio("ours", "separate_passes"), "bf16_speedup": ratio("ours_bf16", "separate_passes")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="short run (< 3 min)")
    parser.add_argument("--skip_loop", action="store_true", help="only the update benchmark")
    parser.add_argument("--vec_envs", type=int, default=4,
                        help="also compare both loops with this many robots per env step (0: skip)")
    args = parser.parse_args()
    torch.set_num_threads(1)  # two threads spin-wait on a shared 2-core machine
    rounds, n = (5, 300) if args.quick else (11, 1000)
    frames, warmup, buffer = (3000, 500, 100_000) if args.quick else (20_000, 1000, 100_000)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, load avg {os.getloadavg()}")
    # the update benchmark (it compiles) runs last: inductor's compilation could disturb what follows
    pixel = bench_pixel_update(3 if args.quick else 7, 30 if args.quick else 100)
    for k, v in pixel["rates"].items():
        print(f"pixel update {k:12s} {v:8.1f} updates/s (stage 1: batch {B}, two 32x32 images, keypoint encoder)")
    print(f"ratio pixel ours / plain       {pixel['ratio']:.3f}")
    print(f"ratio pixel ours / the same update with the regression's own encoder pass (before) {pixel['speedup']:.3f}")
    print(f"ratio pixel ours with bf16 convolutions / that same 'before'                       {pixel['bf16_speedup']:.3f}")
    loop, sb3, loop_compiled, compile_s = float("nan"), float("nan"), float("nan"), None
    if not args.skip_loop:
        loop, _ = bench_loop_ours(frames, warmup, buffer)
        print(f"loop ours (OffPolicyTrainer, touch P1): {loop:.1f} steps/s over {frames} frames ({warmup} warm-up)")
        sb3 = bench_loop_sb3(frames, warmup, buffer)
        print(f"loop SB3 DDPG (gymnasium adapter over the same TorchRL touch env): {sb3:.1f} steps/s")
        # the first compilation in this process: its seconds are the headline compile_s
        loop_compiled, compile_s = bench_loop_ours(frames, warmup, buffer, compile=True)
        steady = frames / (frames / loop_compiled - (compile_s or 0.0))
        print(f"loop ours, compiled update: {loop_compiled:.1f} steps/s over {frames} frames with its compilation "
              f"({compile_s or float('nan'):.1f} s), {steady:.1f} without; ours / SB3 {loop_compiled / sb3:.3f}")
        sb3_direct = bench_loop_sb3(frames, warmup, buffer, direct=True)
        print(f"loop SB3 DDPG (adapter stepping the dm_control env directly, no TorchRL): {sb3_direct:.1f} "
              f"steps/s; ours / that {loop / sb3_direct:.3f}")
        if args.vec_envs > 1:
            v_ours, _ = bench_loop_ours(frames, warmup, buffer, args.vec_envs)
            v_sb3 = bench_loop_sb3(frames, warmup, buffer, args.vec_envs, direct=True)
            print(f"loop with {args.vec_envs} robots per step: ours {v_ours:.1f} steps/s (batched TorchRL env), "
                  f"SB3 {v_sb3:.1f} steps/s (DummyVecEnv of direct dm_control adapters, gradient_steps=-1); "
                  f"ratio {v_ours / v_sb3:.3f}")
    res = bench_update(rounds, n)
    for k, v in res["rates"].items():
        print(f"update {k:18s} {v:8.1f} updates/s (median of {rounds} rounds x {n})")
    for k, v in res["ratios"].items():
        if k != "compiled_vs_best_plain":
            print(f"ratio ours / {k:18s} {v:.3f}")
    print(f"ratio compiled / best_plain      {res['ratios']['compiled_vs_best_plain']:.3f}")
    compile_s = res["compile_s"] if compile_s is None else compile_s  # --skip_loop: the update's own
    print(f"compiled update: first call {res['compile_s']:.1f} s (0 when the loop compiled the same graph); "
          f"{'compiled' if res['compiled'] else 'compilation FAILED, eager fallback'}")
    print(f"load avg after {os.getloadavg()}")
    print(f"ddpg_speed: update_ratio_vs_plain={res['ratios']['best_plain']:.3f} loop_steps_per_s={loop:.1f} "
          f"loop_ratio_vs_sb3={loop / sb3 if sb3 == sb3 else float('nan'):.3f} "
          f"pixel_update_ratio_vs_plain={pixel['ratio']:.3f} pixel_updates_per_s={pixel['rates']['ours']:.1f} "
          f"pixel_speedup_vs_separate_passes={pixel['speedup']:.3f} pixel_bf16_speedup_vs_separate_passes="
          f"{pixel['bf16_speedup']:.3f} pixel_bf16_updates_per_s={pixel['rates']['ours_bf16']:.1f} "
          f"compiled_update_ratio_vs_plain={res['ratios']['compiled_vs_best_plain']:.3f} compile_s={compile_s:.1f} "
          f"compiled_loop_steps_per_s={loop_compiled:.1f} compiled_loop_ratio_vs_sb3="
          f"{loop_compiled / sb3 if sb3 == sb3 else float('nan'):.3f}")


if __name__ == "__main__":
    main()
