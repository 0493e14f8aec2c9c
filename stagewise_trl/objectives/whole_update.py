"""The whole DDPG update as one compiled function: losses, gradients, Adam, soft targets.

For the paper's small touch networks on a CPU an update is bound by per-operation overhead
(Python, the autograd engine, the optimizer's loops), not by arithmetic. Compiling the loss
alone (forward and backward through AOTAutograd) left that overhead in place and measured no
gain; compiling the update whole removes it: ``torch.func.grad`` gives the gradients inside
the traced function, and Adam's rule and the soft target update follow in the same graph, so
inductor emits one kernel sequence per update (``benchmarks/ddpg_speed.py`` reports the ratio).

What it computes is :class:`~stagewise_trl.objectives.update.DDPGUpdate`'s eager update on the loss's
lean path (``InvertingGradientDDPGLoss``), on the same tensors:

* critic: ``distance(Q(s, a), r + gamma (1 - terminated) Q'(s', pi'(s')))``, mean;
* actor: the gradient of ``-Q(s, pi(s))`` (critic held fixed) at the action, inverted at the
  bounds as :class:`~stagewise_trl.objectives.InvertGradientFn` does, carried back through pi;
* Adam (``torch.optim.Adam``'s rule, the optimizer's own ``step`` / ``exp_avg`` /
  ``exp_avg_sq`` tensors, so checkpoints are the eager update's and a run resumes either way);
* targets: ``target <- target + tau (source - target)``.

A non-finite loss leaves every tensor as it was (the step is applied under ``torch.where``), and
the caller raises on the returned losses, as the eager update stops before its optimizer step.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn
from torch.func import functional_call, grad, grad_and_value

from stagewise_trl.objectives.inverting_ddpg import critic_inputs, inverted_gradient

__all__ = ["WholeDDPGStep"]


def _alias(module: nn.Module) -> dict[str, torch.Tensor]:
    """Name -> a grad-free alias of each parameter (same storage: in-place updates reach the module)."""
    return {name: p.detach() for name, p in module.named_parameters()}


class WholeDDPGStep:
    """``torch.compile`` of one DDPG + inverting-gradients update of ``loss`` with ``optimizer``.

    ``loss`` is an ``InvertingGradientDDPGLoss`` on its lean path whose actor and critic share no
    parameter (the touch networks); ``optimizer`` is the update's Adam, group 0 the actor's
    parameters and group 1 the critic's; ``tau`` the soft update rate. Call with the loss's lean
    inputs (``loss.lean_args(batch)``); returns ``(loss_value, loss_actor, pred, target)``.
    Compilation happens at the first call (its errors surface there, before anything changed).
    """

    def __init__(self, loss: Any, optimizer: torch.optim.Adam, tau: float) -> None:
        lean = loss.lean()
        self.loss, self.optimizer, self.tau = loss, optimizer, float(tau)
        self.actor, self.critic, self.action_pos = lean["actor"], lean["critic"], lean["action_pos"]
        actor_ids = {id(p) for p in self.actor.parameters()}
        critic_ids = {id(p) for p in self.critic.parameters()}
        if actor_ids & critic_ids:
            raise ValueError("the compiled update needs an actor and a critic without shared parameters "
                             "(the touch networks); run this update eagerly (compile=False)")
        groups = optimizer.param_groups
        if (len(groups) != 2 or {id(p) for p in groups[0]["params"]} != actor_ids
                or {id(p) for p in groups[1]["params"]} != critic_ids):
            raise ValueError("the compiled update needs Adam with the actor's parameters in group 0 and the "
                             "critic's in group 1 (as DDPGUpdate builds it)")
        for group in groups:
            unsupported = [k for k in ("amsgrad", "maximize", "capturable", "differentiable") if group.get(k)]
            if unsupported:
                raise ValueError(f"the compiled update implements plain Adam; unsupported: {', '.join(unsupported)}")
        self._refs: tuple | None = None
        self._fn = torch.compile(self._step, fullgraph=True, dynamic=False)

    def invalidate(self) -> None:
        """Forget the tensors held (after a ``load_state_dict`` replaced them); the compiled code is kept."""
        self._refs = None

    def _state(self, p: torch.Tensor) -> dict:
        state = self.optimizer.state[p]
        if not state:  # as Adam's lazy initialisation (fused: a float32 step tensor on the parameter's device)
            state["step"] = torch.zeros((), dtype=torch.float32, device=p.device)
            state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
        return state

    def _references(self) -> tuple:
        lean = self.loss.lean()
        if self._refs is None or self._refs[0] is not lean:
            names = {"actor": {id(p): n for n, p in self.actor.named_parameters()},
                     "critic": {id(p): n for n, p in self.critic.named_parameters()}}
            params, states = {}, {}
            for group, net in zip(self.optimizer.param_groups, ("actor", "critic"), strict=True):
                ordered = group["params"]
                params[net] = {names[net][id(p)]: p.detach() for p in ordered}
                st = [self._state(p) for p in ordered]
                states[net] = ([s["step"] for s in st], [s["exp_avg"] for s in st], [s["exp_avg_sq"] for s in st])
            targets = (_alias(lean["target_actor"]), _alias(lean["target_critic"]))
            self._refs = (lean, params, states, targets)
        return self._refs

    def _hyper(self) -> tuple:
        # Read per call, as the eager optimizer does (a changed lr recompiles: its value is a constant here).
        g = self.optimizer.param_groups
        return tuple((float(x["lr"]), *map(float, x["betas"]), float(x["eps"]), float(x["weight_decay"])) for x in g)

    def __call__(self, *lean_args: Any) -> tuple[torch.Tensor, ...]:
        _, params, states, targets = self._references()
        gamma = float(self.loss._value_estimator.gamma)  # read per call, as the lean loss does
        return self._fn(params["actor"], params["critic"], targets[0], targets[1], states["actor"], states["critic"],
                        self._hyper(), gamma, *lean_args)

    # -- the traced function ----------------------------------------------------------------------
    def _step(self, actor_p, critic_p, target_actor_p, target_critic_p, actor_state, critic_state, hyper, gamma,
              actor_in, critic_obs, action, next_actor_in, next_critic_obs, reward, terminated):
        loss, actor, critic, action_pos = self.loss, self.actor, self.critic, self.action_pos
        low, high = loss.action_low, loss.action_high

        def with_action(obs, a):
            return critic_inputs(obs, a, action_pos)

        with torch.no_grad():
            next_action = functional_call(actor, target_actor_p, tuple(next_actor_in))
            next_q = functional_call(critic, target_critic_p, with_action(next_critic_obs, next_action))
            target = (reward + gamma * (~terminated).to(next_q.dtype) * next_q).squeeze(-1)
        fixed_critic = {k: v.detach() for k, v in critic_p.items()}

        def actor_objective(a):  # -Q(s, a) with the critic held fixed: its gradient at pi(s) is dL/da
            return -functional_call(critic, fixed_critic, with_action(critic_obs, a)).mean()

        def objective(a_params, c_params):
            pred = functional_call(critic, c_params, with_action(critic_obs, action)).squeeze(-1)
            loss_value = loss._distance(pred, target).mean()
            pi = functional_call(actor, a_params, tuple(actor_in))
            pi_fixed = pi.detach()
            dl_da, loss_actor = grad_and_value(actor_objective)(pi_fixed)
            inverted = inverted_gradient(dl_da, pi_fixed, low, high)
            # d/dθ of (inverted · pi) is inverted carried back through pi: InvertGradientFn's chain rule
            return loss_value + (inverted.detach() * pi).sum(), (loss_value, loss_actor, pred.detach())

        grads, (loss_value, loss_actor, pred) = grad(objective, argnums=(0, 1), has_aux=True)(actor_p, critic_p)
        finite = torch.isfinite(loss_value) & torch.isfinite(loss_actor)
        with torch.no_grad():
            for p, g, (steps, exp_avgs, exp_avg_sqs), (lr, beta1, beta2, eps, wd) in zip(
                    (actor_p, critic_p), grads, (actor_state, critic_state), hyper, strict=True):
                for k, (name, param) in enumerate(p.items()):
                    g_k = g[name] if wd == 0.0 else g[name] + wd * param
                    step = steps[k] + 1
                    exp_avg = exp_avgs[k].lerp(g_k, 1 - beta1)
                    exp_avg_sq = exp_avg_sqs[k] * beta2 + (1 - beta2) * g_k * g_k
                    denom = (exp_avg_sq.sqrt() / (1 - beta2 ** step).sqrt()) + eps
                    new = param - (lr / (1 - beta1 ** step)) * exp_avg / denom
                    param.copy_(torch.where(finite, new, param))
                    exp_avgs[k].copy_(torch.where(finite, exp_avg, exp_avgs[k]))
                    exp_avg_sqs[k].copy_(torch.where(finite, exp_avg_sq, exp_avg_sqs[k]))
                    steps[k].copy_(torch.where(finite, step, steps[k]))
            tau = self.tau
            for tgt, src in ((target_actor_p, actor_p), (target_critic_p, critic_p)):
                for name, t in tgt.items():
                    t.copy_(torch.where(finite, t.lerp(src[name], tau), t))
        return loss_value, loss_actor, pred, target
