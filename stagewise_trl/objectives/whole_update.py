"""The DDPG or TD3 losses and their gradients as one compiled function; Adam and the targets follow eagerly.

For the paper's small touch networks on a CPU an update is bound by per-operation overhead
(Python, the autograd engine), not by arithmetic. Compiling the loss alone (forward and backward
through AOTAutograd) left that overhead in place and measured no gain; tracing the gradients
themselves removes it: ``torch.func.grad`` gives them inside the traced function, so inductor
emits one kernel sequence for both losses and all gradients. Adam stays the optimizer's own
fused step: inductor's code for Adam's rule measured 2-2.5x slower than ``torch.optim.Adam(fused=True)``
on the twin critics' tensors (0.38-0.52 against 0.16-0.23 ms per step). ``benchmarks/ddpg_speed.py``
and ``benchmarks/touch_speed.py`` report the ratios.

What it computes is the losses' lean paths, on the same tensors:

* DDPG (:class:`WholeDDPGStep`, ``InvertingGradientDDPGLoss``): critic
  ``distance(Q(s, a), r + gamma (1 - terminated) Q'(s', pi'(s')))``, mean; actor: the gradient of
  ``-Q(s, pi(s))`` (critic held fixed) at the action, inverted at the bounds as
  :class:`~stagewise_trl.objectives.InvertGradientFn` does, carried back through pi;
* TD3 (:class:`WholeTD3Step`, ``InvertingGradientTD3Loss``): both critics against
  ``r + gamma (1 - terminated) min(Q'_1, Q'_2)(s', clip(pi'(s') + noise))``, the noise drawn outside the
  compiled code by the loss itself (the eager draw, so both paths see the same numbers); the actor on
  ``-Q_1(s, pi(s))``, its gradient only on an actor turn (TD3's delayed policy update: the turn is a
  static argument, so two graphs are compiled).

Each returns the losses, the critic's prediction and target, and the gradients by parameter name;
:class:`~stagewise_trl.objectives.update.DDPGUpdate` checks the losses, then steps its optimizer and
the soft targets, as its eager update does: one optimizer, one checkpoint format.
"""

from __future__ import annotations

from typing import Any

import torch
from torch.func import functional_call, grad, grad_and_value

from stagewise_trl.objectives.inverting_ddpg import critic_inputs, inverted_gradient

__all__ = ["WholeDDPGStep", "WholeTD3Step"]


class _WholeStep:
    """What both compiled steps share: the trained parameters by name (grad-free aliases, the traced
    function's inputs), refreshed when the loss's lean cache is rebuilt (a resume replaces the tensors).

    A subclass names its lean modules' parameters (``_networks``) and traces the gradients (``_step``).
    """

    def __init__(self, loss: Any) -> None:
        self.loss = loss
        actor, critic, _ = self._networks(loss.lean())
        if {id(p) for p in actor.values()} & {id(p) for p in critic.values()}:
            raise ValueError("the compiled update needs an actor and a critic without shared parameters "
                             "(the touch networks); run this update eagerly (compile=False)")
        self._refs: tuple | None = None
        self._fn = torch.compile(self._step, fullgraph=True, dynamic=False)

    def _networks(self, lean: dict) -> tuple[dict, dict, tuple[dict, dict]]:
        """(actor parameters by name, critic parameters by name, (target actor, target critic) tensors)."""
        raise NotImplementedError

    def _step(self, *args: Any) -> tuple:
        raise NotImplementedError

    def parameters(self) -> tuple[dict, dict]:
        """The trained parameters by name, (actor, critic): what the returned gradients belong to."""
        return self._references()[1]

    def _references(self) -> tuple:
        lean = self.loss.lean()
        if self._refs is None or self._refs[0] is not lean:
            actor, critic, targets = self._networks(lean)
            aliases = tuple({n: p.detach() for n, p in named.items()} for named in (actor, critic, *targets))
            self._refs = (lean, (actor, critic), aliases)
        return self._refs

    def _call(self, *extra: Any) -> tuple:
        aliases = self._references()[2]
        gamma = float(self.loss._value_estimator.gamma)  # read per call, as the lean loss does
        return self._fn(*aliases, gamma, *extra)


class WholeDDPGStep(_WholeStep):
    """``torch.compile`` of DDPG + inverting gradients' losses and gradients for ``loss``.

    ``loss`` is an ``InvertingGradientDDPGLoss`` on its lean path whose actor and critic share no
    parameter (the touch networks). Call with the loss's lean inputs (``loss.lean_args(batch)``);
    returns ``(loss_value, loss_actor, pred, target, actor_grads, critic_grads)``. Compilation happens
    at the first call (its errors surface there, before anything changed).
    """

    def __init__(self, loss: Any) -> None:
        lean = loss.lean()
        self.actor, self.critic, self.action_pos = lean["actor"], lean["critic"], lean["action_pos"]
        super().__init__(loss)

    def _networks(self, lean: dict) -> tuple[dict, dict, tuple[dict, dict]]:
        return (dict(self.actor.named_parameters()), dict(self.critic.named_parameters()),
                (dict(lean["target_actor"].named_parameters()), dict(lean["target_critic"].named_parameters())))

    def __call__(self, *lean_args: Any) -> tuple:
        return self._call(*lean_args)

    # -- the traced function ----------------------------------------------------------------------
    def _step(self, actor_p, critic_p, target_actor_p, target_critic_p, gamma,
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
        return loss_value, loss_actor, pred, target, grads[0], grads[1]


class WholeTD3Step(_WholeStep):
    """``torch.compile`` of TD3 + inverting gradients' losses and gradients for ``loss``.

    ``loss`` is an ``InvertingGradientTD3Loss`` on its lean path (twin critics held stacked). Call
    with ``actor_turn`` (whether this update steps the actor: TD3's delayed policy update), the
    target-policy noise (``loss.target_noise(action)``) and the loss's lean inputs; returns
    ``(loss_qvalue, loss_actor, next_q, pred, target, actor_grads, critic_grads)``, ``actor_grads``
    None off the actor's turn (its loss is then only reported, as the eager update does).
    """

    def __init__(self, loss: Any) -> None:
        lean = loss.lean()
        self.actor, self.critic = lean["actor"], lean["critic"]
        super().__init__(loss)

    def _networks(self, lean: dict) -> tuple[dict, dict, tuple[dict, dict]]:
        return (dict(self.actor.named_parameters()), dict(lean["params"]),
                (dict(lean["target_actor"].named_parameters()), dict(lean["target_params"])))

    def __call__(self, actor_turn: bool, noise: torch.Tensor, *lean_args: Any) -> tuple:
        return self._call(bool(actor_turn), noise, *lean_args)

    # -- the traced function ----------------------------------------------------------------------
    def _step(self, actor_p, critic_p, target_actor_p, target_critic_p, gamma,
              actor_turn, noise, actor_in, critic_obs, action, next_actor_in, next_critic_obs, reward, terminated):
        loss, actor, critic = self.loss, self.actor, self.critic
        low, high = loss.action_low, loss.action_high
        with torch.no_grad():
            next_action = (functional_call(actor, target_actor_p, tuple(next_actor_in)) + noise).clamp(
                loss.min_action, loss.max_action)
            next_q = critic.stacked_forward(target_critic_p, *next_critic_obs, next_action).squeeze(-1).min(0)[0]
            target = reward.squeeze(-1) + gamma * (~terminated).squeeze(-1).to(next_q.dtype) * next_q
        first_fixed = {k: v[:1].detach() for k, v in critic_p.items()}  # Q_1 alone, held fixed

        def actor_objective(a):  # -Q_1(s, a): its gradient at pi(s) is dL/da
            return -critic.stacked_forward(first_fixed, *critic_obs, a)[0].squeeze(-1).mean()

        def critic_objective(c_params):
            pred = critic.stacked_forward(c_params, *critic_obs, action).squeeze(-1)  # (n, B)
            return loss._distance(pred, target.expand_as(pred)).sum(0).mean(), pred.detach()

        if not actor_turn:
            critic_grads, (loss_qvalue, pred) = grad_and_value(critic_objective, has_aux=True)(critic_p)
            with torch.no_grad():
                loss_actor = actor_objective(functional_call(actor, actor_p, tuple(actor_in)))
            return loss_qvalue, loss_actor, next_q, pred, target, None, critic_grads

        def objective(a_params, c_params):
            loss_qvalue, pred = critic_objective(c_params)
            pi = functional_call(actor, a_params, tuple(actor_in))
            pi_fixed = pi.detach()
            dl_da, loss_actor = grad_and_value(actor_objective)(pi_fixed)
            inverted = inverted_gradient(dl_da, pi_fixed, low, high)
            return loss_qvalue + (inverted.detach() * pi).sum(), (loss_qvalue, loss_actor, pred)

        grads, (loss_qvalue, loss_actor, pred) = grad(objective, argnums=(0, 1), has_aux=True)(actor_p, critic_p)
        return loss_qvalue, loss_actor, next_q, pred, target, grads[0], grads[1]

