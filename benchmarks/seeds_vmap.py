"""Several seeds' TD3 updates batched with ``vmap``: the lever for a grid's seeds sharing one process.

    python benchmarks/seeds_vmap.py [--quick] [--seeds K] [--batch B] [--rounds N] [--updates N]

K independent TD3 + inverting-gradient updates of the touch networks (one per seed, each its own networks
and its own batch), timed two ways in one process, rounds alternating so that a load change hits both:

* ``apart``: one ``DDPGUpdate`` with the compiled step (``ddpg.compile=true``) called K times on K batches:
  what K runs, each in its own process, pay per update (K compiled updates in one process would pay more:
  Dynamo then checks every instance's cached graph at each call);
* ``vmapped``: the same traced step (``WholeTD3Step._step``: both losses and all gradients) under
  ``torch.func.vmap`` over the seeds' stacked parameters and batches, compiled once, then one fused Adam
  step over the K seeds' stacked tensors: what one process training K seeds would pay.

Both turns of TD3 (the actor's and the critic-only one) alternate as in training. The vmapped step's
numbers are checked against the K separate updates' at the first call (losses within 1e-4).

Last line: ``seeds_vmap: seeds=K batch=B apart_ms=<ms per K updates> vmapped_ms=<ms> speedup=<x>``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from ddpg_speed import touch_batch  # this folder's scripts: the same random touch batch
from tensordict import TensorDict
from torch.func import vmap

from stagewise_trl.models import make_touch_actor, make_touch_critic
from stagewise_trl.objectives.update import DDPGConfig, make_td3_update
from stagewise_trl.tasks import make_env


class VmappedSeeds:
    """K seeds' TD3 updates as one call: the traced step vmapped over stacked parameters, one fused Adam."""

    def __init__(self, updates: list) -> None:
        self.updates = updates
        self.step = updates[0].whole_step  # its _step reads only shapes and constants from self
        named = [u.whole_step._references()[2] for u in updates]  # per seed: actor, critic, targets (by name)
        self.stacked = [{name: torch.stack([n[i][name] for n in named]).clone() for name in named[0][i]}
                        for i in range(4)]
        self.trained = [{name: t.requires_grad_(False) for name, t in part.items()} for part in self.stacked[:2]]
        flat = [t for part in self.trained for t in part.values()]
        self.optimizer = torch.optim.Adam(flat, lr=1e-3, fused=True)
        self.count = 0
        fns = {}
        for turn in (True, False):
            def one(actor_p, critic_p, ta, tc, noise, actor_in, critic_obs, action, next_in, next_obs, reward,
                    terminated, turn=turn):
                return self.step._step(actor_p, critic_p, ta, tc, 0.99, turn, noise, actor_in, critic_obs, action,
                                       next_in, next_obs, reward, terminated)
            dims = 0 if turn else (0, 0, 0, 0, 0, None, 0)  # off the actor's turn: no actor gradient
            fns[turn] = torch.compile(vmap(one, out_dims=dims), fullgraph=True, dynamic=False)
        self.fns = fns

    def __call__(self, batches: list[TensorDict], noises: list[torch.Tensor]) -> tuple:
        args = [u.loss.lean_args(b) for u, b in zip(self.updates, batches, strict=True)]
        stacked_args = [torch.stack(x) if isinstance(x[0], torch.Tensor) else [torch.stack(t) for t in zip(*x)]
                        for x in zip(*args)]
        turn = self.count % 2 == 0
        out = self.fns[turn](*self.stacked, torch.stack(noises), *stacked_args)
        *losses, actor_grads, critic_grads = out
        if not bool(torch.isfinite(losses[0].sum() + losses[1].sum())):
            raise FloatingPointError("non-finite loss")
        self.optimizer.zero_grad(set_to_none=True)
        for part, grads in zip(self.trained, (actor_grads, critic_grads), strict=True):
            if grads is not None:
                for name, tensor in part.items():
                    tensor.grad = grads[name].contiguous()
        self.optimizer.step()
        if turn:  # the soft targets on the actor's turns, as DDPGUpdate does
            for target, source in zip(self.stacked[2:], self.stacked[:2], strict=True):
                torch._foreach_lerp_(list(target.values()), list(source.values()), 0.005)
        self.count += 1
        return losses


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="a smoke run: 2 rounds of 10 updates")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--batch", type=int, default=128)
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--updates", type=int, default=200)
    args = parser.parse_args()
    torch.set_num_threads(1)
    rounds, n = (2, 10) if args.quick else (args.rounds, args.updates)
    spec = make_env("touch").action_spec
    updates = []
    for seed in range(args.seeds):
        torch.manual_seed(seed)
        updates.append(make_td3_update(make_touch_actor(spec), make_touch_critic(spec), spec,
                                       DDPGConfig(actor_lr=1e-3, tau=0.005, compile="true")))
    together = VmappedSeeds(updates)
    batches = [[touch_batch(torch.Generator().manual_seed(100 * k + i), args.batch) for k in range(args.seeds)]
               for i in range(8)]
    noises = [[u.loss.target_noise(b["action"]) for u, b in zip(updates, bs, strict=True)] for bs in batches]

    def apart(i):
        u = updates[0]
        for b, noise in zip(batches[i % 8], noises[i % 8], strict=True):
            turn = u.count % u.policy_delay == 0
            out = u.whole_step(turn, noise, *u.loss.lean_args(b))
            if not bool(torch.isfinite(out[0] + out[1])):  # the same check as the vmapped side
                raise FloatingPointError("non-finite loss")
            u.count += 1
            u.optimizer.zero_grad(set_to_none=True)
            for named, grads in zip(u.whole_step.parameters(), out[-2:], strict=True):
                if grads is not None:
                    for name, tensor in named.items():
                        tensor.grad = grads[name].contiguous()
            u.optimizer.step()
            if turn:
                u.target_updater.step()

    # the vmapped step computes what the separate steps compute (first call, same parameters and batches)
    first = together(batches[0], noises[0])
    for k, u in enumerate(updates):  # eagerly: one compiled instance in the process, as in a run of one seed
        step = u.whole_step
        alone = step._step(*step._references()[2], 0.99, True, noises[0][k], *u.loss.lean_args(batches[0][k]))
        assert torch.allclose(alone[0], first[0][k], atol=1e-4), (alone[0], first[0][k])
        assert torch.allclose(alone[1], first[1][k], atol=1e-4), (alone[1], first[1][k])
    for i in range(4):  # both turns compiled on both sides before timing
        apart(i)
        together(batches[i % 8], noises[i % 8])
    times: dict[str, list[float]] = {"apart": [], "vmapped": []}
    for _ in range(rounds):
        t0 = time.perf_counter()
        for i in range(n):
            apart(i)
        times["apart"].append((time.perf_counter() - t0) / n * 1e3)
        t0 = time.perf_counter()
        for i in range(n):
            together(batches[i % 8], noises[i % 8])
        times["vmapped"].append((time.perf_counter() - t0) / n * 1e3)
    ms = {k: statistics.median(v) for k, v in times.items()}
    print(f"{args.seeds} seeds, batch {args.batch}: apart {ms['apart']:.3f} ms per update of every seed "
          f"({ms['apart'] / args.seeds:.3f} per seed), vmapped {ms['vmapped']:.3f} ms")
    print(f"seeds_vmap: seeds={args.seeds} batch={args.batch} apart_ms={ms['apart']:.3f} "
          f"vmapped_ms={ms['vmapped']:.3f} speedup={ms['apart'] / ms['vmapped']:.3f}")


if __name__ == "__main__":
    main()
