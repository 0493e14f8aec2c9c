"""The training-time contact trick of the touch stage (paper §IV-C), as an action transform.

Paper: "we record contact-less positions through a short-sized circular buffer. In case of
contact, we pick the oldest position in the buffer, compute the action to go to this position,
and apply it." Test episodes do not use it ("when the robot is blocked, it just computes its next
action with the policy").
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Categorical, Composite
from torchrl.envs.transforms import Transform
from torchrl.envs.utils import ExplorationType, exploration_type

from stagewise_trl.checks import check_bool, check_int, check_key, torchrl_keys
from stagewise_trl.transforms._offline import require_keys, require_spec_keys

__all__ = ["DEFAULT_BUFFER_SIZE", "ContactBacktrack"]

DEFAULT_BUFFER_SIZE = 5  # our choice: the paper says "short-sized" only; 5 steps of <= 5 deg per joint


class ContactBacktrack(Transform):
    """Replace the action of a blocked robot by the move back to its oldest recent contact-free pose.

    Per robot (every batch element of the env: ``batch_size`` [N], [W, N] or []) a circular buffer
    holds the last ``buffer_size`` poses ``q_key`` observed without ``blocked_key``. When the
    current observation says blocked, the action entering the env becomes
    clip(oldest - q_robot, action bounds); with an empty buffer (a blocked reset pose) the policy's
    action stays. The buffers are filled from the observations at reset and after every step; a
    partial reset (``"_reset"``) clears only the robots it resets.

    **The stored action is the executed one.** ``TransformedEnv.step`` hands inverse transforms a
    shallow clone of the caller's TensorDict, so a plain ``set`` would change the action the env
    gets but not the one the collector stores at the root — DDPG would then learn Q(s, a_policy)
    for a transition that a_backtrack produced. The replacement is therefore written *in place*
    into the action tensor, which the clone shares with the caller's TensorDict.
    ``("next", flag_key)`` (bool (1,), default ``"backtracked"``) says whether the root action of
    that transition is a backtrack; at reset it is False.

    **Where it sits.** On the env the collector steps, last in its ``Compose`` (inverse transforms
    run last-to-first, so it sees the policy's action first and before any transform that
    replaces the action tensor): ``TransformedEnv(make_env("touch", num_envs=N), Compose(...,
    ContactBacktrack()))``, or around a batched env, ``TransformedEnv(ParallelEnv(W, make),
    ContactBacktrack())``. Inside a ``SerialEnv``/``ParallelEnv`` worker the in-place write would
    land in the worker's copy, so building one there raises. Likewise a collector whose policy
    runs on another device than the env copies the TensorDict between them, and the stored action
    would be the policy's: keep policy and env on one device (the trainer does). The action must
    be Δq in the units of ``q_key`` (the touch env's own action); the action spec must be bounded.

    **Training only.** Inactive when ``enabled`` is False or the exploration type is not RANDOM
    (or unset): the trainer's collector runs under RANDOM, its noise-free evaluation under
    DETERMINISTIC, so test episodes keep the policy's action as in the paper. The buffers are
    filled either way.

    ``forward`` (a replay batch) leaves the batch unchanged: it already holds the executed action.

    Args:
        buffer_size: contact-free poses kept per robot (our choice: 5).
        enabled: a switch on top of the exploration type.
        q_key: arm joints (default ``"q_robot"``); blocked_key: bool (1,) "blocked by a contact
            other than the palm's touch" (default ``"blocked"``); action_key: Δq_robot.
        flag_key: the bool observation saying an action was replaced.
        in_keys / out_keys: TorchRL's spelling: ``[q_key, blocked_key]`` / ``[flag_key]``.

    ``clone()`` gives a transform with its own (empty) buffers, allocated at its env's first reset,
    so an evaluation env built from a clone never touches the training env's buffers.

    Examples:
        >>> import torch
        >>> from stagewise_trl.tasks import make_env
        >>> from torchrl.envs import TransformedEnv
        >>> env = TransformedEnv(make_env("touch", num_envs=2), ContactBacktrack())
        >>> td = env.rollout(4)
        >>> td["next", "backtracked"].dtype, env.transform.counts.tolist()
        (torch.bool, [5, 5])
    """

    def __init__(self, buffer_size: int = DEFAULT_BUFFER_SIZE, *, enabled: bool = True,
                 q_key: NestedKey = "q_robot", blocked_key: NestedKey = "blocked",
                 action_key: NestedKey = "action", flag_key: NestedKey = "backtracked",
                 in_keys: Sequence[NestedKey] | None = None, out_keys: Sequence[NestedKey] | None = None):
        buffer_size = check_int("buffer_size", buffer_size, 1)
        q_key, blocked_key = torchrl_keys("ContactBacktrack", "in_keys", in_keys,
                                          [("q_key", q_key, "q_robot"), ("blocked_key", blocked_key, "blocked")])
        (flag_key,) = torchrl_keys("ContactBacktrack", "out_keys", out_keys, [("flag_key", flag_key, "backtracked")])
        enabled = check_bool("enabled", enabled)
        q_key, blocked_key = check_key("q_key", q_key), check_key("blocked_key", blocked_key)
        action_key, flag_key = check_key("action_key", action_key), check_key("flag_key", flag_key)
        super().__init__(in_keys=[q_key, blocked_key], out_keys=[flag_key])
        self.q_key, self.blocked_key = self.in_keys
        self.flag_key = self.out_keys[0]
        self.action_key = unravel_key(action_key)
        self.buffer_size = buffer_size
        self.enabled = enabled
        # Per-robot state, allocated at the first reset (the batch shape is known then); buffers
        # so that it follows env.to(device), non-persistent because it is runtime state, not a
        # setting to restore from a checkpoint.
        for name in ("_poses", "_count", "_head", "_low", "_high"):
            self.register_buffer(name, None, persistent=False)

    def clone(self) -> ContactBacktrack:
        # TorchRL's clone is shallow: the copy would share the buffer table, so a reset of the
        # clone's env would reallocate (or clear) the original's ring buffers
        copy = super().clone()
        copy._buffers = {name: None for name in self._buffers}
        return copy

    @property
    def active(self) -> bool:
        """Whether a blocked robot's action is replaced now (``enabled`` and exploring)."""
        mode = exploration_type()
        return self.enabled and (mode is None or mode is ExplorationType.RANDOM)

    # -- the circular buffers ---------------------------------------------------------------------
    def _allocate(self, q: torch.Tensor) -> None:
        parent = self.parent
        if parent is None:
            raise RuntimeError("ContactBacktrack acts on an env's actions: use it inside a TransformedEnv")
        bounds = parent.full_action_spec[self.action_key].space
        if bounds.low.shape[-1] != q.shape[-1]:
            raise ValueError(f"ContactBacktrack: the action {self.action_key!r} has {bounds.low.shape[-1]} "
                             f"values, {self.q_key!r} has {q.shape[-1]}; the action must be a move of q")
        batch, dof = q.shape[:-1], q.shape[-1]
        self._poses = q.new_zeros(*batch, self.buffer_size, dof)
        self._count = torch.zeros(batch, dtype=torch.long, device=q.device)
        self._head = torch.zeros(batch, dtype=torch.long, device=q.device)
        self._low = bounds.low.to(q).expand_as(q).clone()
        self._high = bounds.high.to(q).expand_as(q).clone()

    def _flat(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        # views over all robots whatever the batch shape (contiguous buffers, so writes land)
        return self._poses.view(-1, *self._poses.shape[-2:]), self._head.view(-1), self._count.view(-1)

    def _push(self, q: torch.Tensor, where: torch.Tensor) -> None:
        poses, head, count = self._flat()
        rows = where.reshape(-1).nonzero().squeeze(-1)
        if rows.numel():
            poses[rows, head[rows]] = q.reshape(-1, q.shape[-1])[rows].to(poses)
            head[rows] = (head[rows] + 1) % self.buffer_size
            count[rows] = (count[rows] + 1).clamp_max(self.buffer_size)

    def oldest(self) -> torch.Tensor:
        """(*batch, dof) oldest pose in each robot's buffer (meaningless where :attr:`counts` is 0)."""
        poses, head, count = self._flat()
        idx = (head - count) % self.buffer_size
        return poses[torch.arange(poses.shape[0], device=poses.device), idx].view(self._low.shape)

    @property
    def counts(self) -> torch.Tensor | None:
        """(*batch,) number of contact-free poses held per robot (``None`` before the first reset)."""
        return None if self._count is None else self._count.clone()

    # -- env hooks --------------------------------------------------------------------------------
    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._poses is None:  # not in an env that was reset (e.g. a replay buffer's extend)
            return tensordict
        replaced = torch.zeros(self._count.shape, dtype=torch.bool, device=self._count.device)
        if self.active:
            require_keys(tensordict, [self.q_key, self.blocked_key, self.action_key], "ContactBacktrack")
            q = tensordict.get(self.q_key)
            replaced = tensordict.get(self.blocked_key).reshape(replaced.shape) & (self._count > 0)
            if replaced.any():
                action = tensordict.get(self.action_key)
                back = torch.minimum(torch.maximum(self.oldest() - q, self._low), self._high)
                executed = torch.where(replaced.unsqueeze(-1), back.to(action.dtype), action)
                # in place, so the caller's TensorDict (what collectors store) holds it too
                tensordict.set_(self.action_key, executed)
        # on the clone only: _step receives this TensorDict and moves the flag to "next"
        tensordict.set(self.flag_key, replaced.unsqueeze(-1))
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        flag = tensordict.get(self.flag_key, None)
        if flag is None:
            flag = torch.zeros((*next_tensordict.batch_size, 1), dtype=torch.bool, device=next_tensordict.device)
        next_tensordict.set(self.flag_key, flag)
        if self._poses is not None:
            require_keys(next_tensordict, self.in_keys, "ContactBacktrack")
            q = next_tensordict.get(self.q_key)
            blocked = next_tensordict.get(self.blocked_key).reshape(self._count.shape)
            self._push(q, ~blocked)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        require_keys(tensordict_reset, self.in_keys, "ContactBacktrack")
        q = tensordict_reset.get(self.q_key)
        blocked = tensordict_reset.get(self.blocked_key)
        shape = q.shape[:-1]
        fresh = self._poses is None or self._poses.shape[:-2] != shape
        if fresh:
            self._allocate(q)
        reset = None if fresh else tensordict.get("_reset", None)
        mask = torch.ones(shape, dtype=torch.bool, device=q.device) if reset is None else reset.reshape(shape)
        self._count.masked_fill_(mask, 0)
        self._head.masked_fill_(mask, 0)
        self._push(q, mask & ~blocked.reshape(shape))
        tensordict_reset.set(self.flag_key, torch.zeros_like(blocked))
        return tensordict_reset

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict

    def _check_batched_worker_compat(self) -> None:
        raise RuntimeError(
            "ContactBacktrack cannot live inside a SerialEnv/ParallelEnv worker: it writes the executed "
            "action in place into the TensorDict the collector stores, and a worker only sees a copy. "
            "Place it on the outer env instead: TransformedEnv(ParallelEnv(N, make_env), ContactBacktrack()).")

    # -- specs ----------------------------------------------------------------------------------
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        require_spec_keys(observation_spec, self.in_keys, "ContactBacktrack")
        src = observation_spec[self.blocked_key]
        observation_spec[self.flag_key] = Categorical(2, shape=src.shape, dtype=torch.bool, device=src.device)
        return observation_spec

    def transform_action_spec(self, action_spec: Composite) -> Composite:
        spec = action_spec[self.action_key] if isinstance(action_spec, Composite) else action_spec
        space = getattr(spec, "space", None)
        if getattr(space, "low", None) is None or not torch.isfinite(space.low).all() \
                or not torch.isfinite(space.high).all():
            raise ValueError(f"ContactBacktrack clips its action to the action bounds: {self.action_key!r} "
                             f"must have a Bounded spec, got {type(spec).__name__}")
        return action_spec

    def __repr__(self) -> str:
        return (f"ContactBacktrack(buffer_size={self.buffer_size}, enabled={self.enabled}, "
                f"q_key={self.q_key!r}, blocked_key={self.blocked_key!r}, flag_key={self.flag_key!r})")
