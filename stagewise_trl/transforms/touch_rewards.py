"""Stage-3 touch rewards (paper §III-E eqs. 8-10, §IV-B) as transforms.

* :class:`SparsePenalty` — r_sparsePen: 1 on a palm touch, -0.0125 otherwise (§IV-B).
* :class:`CameraSpaceShaping` — r_cam = c_cam * ||q_fix - q_virt||_2 + r_sparse (eqs. 9-10), the
  method's weakly supervised reward: q_virt = f_eta(q_robot) comes from :class:`HandEyeLookup`,
  q_fix from the stage-1 object fixation. It reads no privileged key.
* :class:`FollowingCameraSpaceShaping` — r_cam whose target moves as the gaze at the object moves
  (ours, for pushing: the paper's target stays where the object lay), with an optional second term
  that draws the gaze at the object to the gaze at the push's goal.
* :class:`CartesianShaping` — r_cart = c_cart * ||X_palm - X_target||_2 + r_sparse (§IV-B), the
  baseline that needs 3-D positions: the one reward that reads ``privileged``.

Each shaping reward takes ``contact_key`` (ours, for pushing): at a step where that flag is set (the
palm on the ball, ``"palm_touch"``) the shaping term is 0, so the shaping brings the palm to the object
and leaves the rest to the terminal event instead of pulling the hand back to where the object lay.

r_sparse (eq. 8) is 1 on a palm touch, 0 otherwise. ``||.||_2`` is the Euclidean norm, not its
square (as in eqs. 6-7). Each reward is computed from the observation after the step (the palm
touch and the arm pose that the action led to), so a replay batch relabelled with ``forward`` gets
the reward at ``("next", "reward")`` exactly as the env gave it.
"""

from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite

from stagewise_trl.checks import check_key, check_real, torchrl_keys
from stagewise_trl.transforms._offline import require_shape
from stagewise_trl.transforms._reward import RewardTransform

__all__ = ["SPARSE_SUCCESS", "SPARSE_PENALTY", "C_CAM", "C_CART", "sparse_reward",
           "SparsePenalty", "CameraSpaceShaping", "FollowingCameraSpaceShaping", "CartesianShaping"]

SPARSE_SUCCESS = 1.0      # paper eq. 8 and §IV-B: the reward of a palm touch
SPARSE_PENALTY = -0.0125  # paper §IV-B (r_sparsePen): every step without a palm touch
C_CAM = -1.0 / 30.0       # paper Table I: slope of the camera-space shaping term (eq. 9)
C_CART = -1.0 / 40.0      # paper Table I: slope of the Cartesian shaping term (r_cart)


def sparse_reward(touch: torch.Tensor) -> torch.Tensor:
    """Eq. 8: (..., 1) bool palm touch -> (..., 1) float32, 1 on a touch and 0 otherwise."""
    return touch.to(torch.float32) * SPARSE_SUCCESS


def _check_slope(value: float, name: str, paper: float) -> float:
    return check_real(name, value, lt=0.0, note=f"paper: {name} < 0, Table I: {paper:.6g}")


def _camera_angles(name: str, value, *, shape_hint: str = "") -> torch.Tensor:
    """A (3,) float32 copy of camera angles (rad: tilt, pan_left, pan_right), or an error naming ``name``
    (``shape_hint`` added to a wrong shape's message)."""
    try:
        q = torch.as_tensor(value, dtype=torch.float32).detach().clone()
    except (TypeError, ValueError, RuntimeError) as err:  # torch's message names no argument
        raise ValueError(f"{name} must be 3 finite numbers (rad: tilt, pan_left, pan_right), got {value!r} "
                         f"({type(err).__name__}: {err})") from err
    if q.shape != (3,):
        raise ValueError(f"{name} must have shape (3,) (tilt, pan_left, pan_right), got {tuple(q.shape)}{shape_hint}")
    if not torch.isfinite(q).all():
        raise ValueError(f"{name} must be finite, got {q.tolist()}")
    return q


class SparsePenalty(RewardTransform):
    """r_sparsePen (paper §IV-B): 1 on a palm touch, ``penalty`` otherwise.

    Args:
        touch_key: bool (1,) palm-touch flag (the touch env's ``palm_touch``).
        penalty: the reward of a step without a palm touch (paper: -0.0125, which "penalizes each
            unsuccessful movement"); 0 gives the pure sparse reward r_sparse (eq. 8), an ablation.
        out_key: ``"reward"`` or an observation key (see :class:`RewardTransform`).
        in_keys / out_keys: TorchRL's spelling: ``[touch_key]`` / ``[out_key]``.

    The flag may live in the done spec (``touch_key="terminated"``: a touch ends the episode).

    Spec: ``Bounded`` [penalty, 1], float32 (1,).

    Examples:
        >>> from stagewise_trl.tasks import make_env
        >>> from torchrl.envs import TransformedEnv
        >>> env = TransformedEnv(make_env("touch", num_envs=2), SparsePenalty())
        >>> env.rollout(3)["next", "reward"].shape
        torch.Size([2, 3, 1])
    """

    input_hints = {"palm_touch": "the touch env emits 'palm_touch'"}

    def __init__(self, touch_key: NestedKey = "palm_touch", *, penalty: float = SPARSE_PENALTY,
                 out_key: NestedKey = "reward", in_keys: Sequence[NestedKey] | None = None,
                 out_keys: Sequence[NestedKey] | None = None):
        penalty = check_real("penalty", penalty, le=0.0, note=f"paper: {SPARSE_PENALTY}")
        (touch_key,) = torchrl_keys("SparsePenalty", "in_keys", in_keys, [("touch_key", touch_key, "palm_touch")])
        (out_key,) = torchrl_keys("SparsePenalty", "out_keys", out_keys, [("out_key", out_key, "reward")])
        super().__init__([check_key("touch_key", touch_key)], out_key)
        self.touch_key = self.in_keys[0]
        self.penalty = penalty

    def reward(self, tensordict: TensorDictBase) -> torch.Tensor:
        touch = require_shape(tensordict, self.touch_key, (1,), self._what)
        return torch.where(touch.bool(), SPARSE_SUCCESS, self.penalty).to(torch.float32)

    def reward_range(self) -> tuple[float, float]:
        return self.penalty, SPARSE_SUCCESS


class _DistanceShaping(RewardTransform):
    """slope * ||target - point||_2 + r_sparse, the form r_cam and r_cart share.

    ``point`` is read from ``point_key``; the target from ``target_key``, or from :meth:`target`
    where a subclass holds it as a constant. The value is at most 1 (slope < 0, r_sparse <= 1) and
    unbounded below, so its spec is ``Unbounded``.
    """

    slope_name = "slope"
    paper_slope = float("nan")

    #: the subclass's argument names of point_key and target_key, for the error messages
    key_names = ("point_key", "target_key")

    def __init__(self, point_key: NestedKey, target_key: NestedKey | None, *, slope: float,
                 touch_key: NestedKey, out_key: NestedKey, contact_key: NestedKey | None = None):
        slope = _check_slope(slope, self.slope_name, self.paper_slope)
        keys = [check_key(self.key_names[0], point_key)]
        keys += [] if target_key is None else [check_key(self.key_names[1], target_key)]
        keys += [check_key("touch_key", touch_key)]
        keys += [] if contact_key is None else [check_key("contact_key", contact_key)]
        super().__init__(keys, out_key)
        self.point_key = self.in_keys[0]
        self.target_key = None if target_key is None else self.in_keys[1]
        self.touch_key = self.in_keys[1 if target_key is None else 2]
        self.contact_key = None if contact_key is None else self.in_keys[-1]
        self.slope = slope

    def target(self, tensordict: TensorDictBase) -> torch.Tensor:
        """(..., D) target the point is drawn to."""
        return tensordict.get(self.target_key)

    def _target_dim(self, observation_spec: Composite) -> int:
        return int(observation_spec[self.target_key].shape[-1])

    def _point(self, tensordict: TensorDictBase) -> torch.Tensor:
        # a replay batch's shapes are not checked by the spec: the point (*batch, D) with the target's D
        if self.target_key is None:
            return require_shape(tensordict, self.point_key, (int(self.target(tensordict).shape[-1]),), self._what)
        point = require_shape(tensordict, self.point_key, ("D",), self._what)
        require_shape(tensordict, self.target_key, (point.shape[-1],), self._what, lead=point.shape[:-1],
                      like=self.point_key)
        return point

    def distance(self, tensordict: TensorDictBase) -> torch.Tensor:
        """(*batch, 1) Euclidean distance between the point and the target (not squared)."""
        point = self._point(tensordict).to(torch.float32)
        target = self.target(tensordict).to(device=point.device, dtype=torch.float32)
        return torch.linalg.vector_norm(target - point, dim=-1, keepdim=True)

    def reward(self, tensordict: TensorDictBase) -> torch.Tensor:
        distance = self.distance(tensordict)
        touch = require_shape(tensordict, self.touch_key, (1,), self._what, lead=distance.shape[:-1],
                              like=self.point_key)
        shaping = self.slope * distance
        if self.contact_key is not None:
            contact = require_shape(tensordict, self.contact_key, (1,), self._what, lead=distance.shape[:-1],
                                    like=self.point_key)
            shaping = torch.where(contact.to(torch.bool), torch.zeros_like(shaping), shaping)
        return shaping + sparse_reward(touch)

    def reward_range(self) -> tuple[None, float]:
        return None, SPARSE_SUCCESS

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec = super().transform_observation_spec(observation_spec)  # checks the keys
        point_dim, target_dim = int(observation_spec[self.point_key].shape[-1]), self._target_dim(observation_spec)
        if point_dim != target_dim:
            raise ValueError(f"{type(self).__name__}: {self.point_key!r} has {point_dim} values per robot, "
                             f"the target has {target_dim}; they must match")
        return observation_spec


class CameraSpaceShaping(_DistanceShaping):
    """r_cam (paper eqs. 9-10): c_cam * ||q_fix - q_virt||_2 + r_sparse.

    q_virt = f_eta(q_robot) is where the cameras would have to look to see the hand
    (:class:`HandEyeLookup` writes it); q_fix is the camera pose that fixates the ball (stage 1).
    The shaping term is 0 when the hand is where the cameras fixate the ball and grows linearly
    with the angular distance; r_sparse (eq. 8) adds 1 on a palm touch.

    Args:
        q_fix: (3,) camera angles (rad: tilt, pan_left, pan_right) fixating the object, held as a
            registered buffer (it follows ``.to(device)`` and the transform's ``state_dict``). One
            target for all robots (paper: the object position is kept fixed). Our choice: a
            per-robot (N, 3) buffer is refused, because a replay batch does not say which robot a
            transition came from; give per-robot or per-episode targets with ``q_fix_key``.
        q_fix_key: read q_fix from this observation key instead (it is then stored with every
            transition). Exactly one of ``q_fix`` and ``q_fix_key``.
        c_cam: slope, < 0 (paper Table I: -1/30).
        q_virt_key: the hand's virtual camera angles (default ``"q_virt"``). The ``r_cam_oracle``
            ablation uses ``("privileged", "hand_fixation_q_camera")`` with q_fix the analytic ball
            fixation (e.g. ``q_fix_key=("privileged", "object_fixation_q_camera")``).
        touch_key: bool (1,) palm-touch flag (an observation, or a done key such as ``"terminated"``).
        out_key: ``"reward"`` or an observation key.
        contact_key: a bool (1,) flag at whose steps the shaping term is 0 (ours, for pushing: the palm on
            the ball, ``"palm_touch"``, while ``touch_key`` is the push event); ``None`` (the paper's): never.
        in_keys / out_keys: TorchRL's spelling: ``[q_virt_key, touch_key]`` with a constant q_fix,
            ``[q_virt_key, q_fix_key, touch_key]`` without one / ``[out_key]`` (``contact_key`` is named only).

    Spec: ``Unbounded`` float32 (1,) (at most 1; no lower bound since q_virt is unbounded).

    Examples:
        >>> from stagewise_trl.models import HandEyeMLP
        >>> from stagewise_trl.tasks import make_env
        >>> from stagewise_trl.transforms import HandEyeLookup
        >>> from torchrl.envs import Compose, TransformedEnv
        >>> env = TransformedEnv(make_env("touch", num_envs=2),
        ...                      Compose(HandEyeLookup(HandEyeMLP()), CameraSpaceShaping(q_fix=[0.5, 0.1, -0.1])))
        >>> env.rollout(3)["next", "reward"].shape
        torch.Size([2, 3, 1])
    """

    slope_name = "c_cam"
    paper_slope = C_CAM
    key_names = ("q_virt_key", "q_fix_key")
    input_hints = {"q_virt": "put HandEyeLookup before it for 'q_virt'",
                   "palm_touch": "the touch env emits 'palm_touch'"}

    def __init__(self, q_fix: torch.Tensor | Sequence[float] | None = None, *, q_fix_key: NestedKey | None = None,
                 c_cam: float = C_CAM, q_virt_key: NestedKey = "q_virt", touch_key: NestedKey = "palm_touch",
                 out_key: NestedKey = "reward", contact_key: NestedKey | None = None,
                 in_keys: Sequence[NestedKey] | None = None, out_keys: Sequence[NestedKey] | None = None):
        named = [("q_virt_key", q_virt_key, "q_virt")] + ([("q_fix_key", q_fix_key, None)] if q_fix is None else [])
        keys = torchrl_keys("CameraSpaceShaping", "in_keys", in_keys, [*named, ("touch_key", touch_key, "palm_touch")])
        q_virt_key, touch_key = keys[0], keys[-1]
        q_fix_key = keys[1] if len(keys) == 3 else q_fix_key
        (out_key,) = torchrl_keys("CameraSpaceShaping", "out_keys", out_keys, [("out_key", out_key, "reward")])
        if (q_fix is None) == (q_fix_key is None):
            raise ValueError("give exactly one of q_fix (a (3,) constant) and q_fix_key (an observation key); "
                             f"got q_fix={q_fix!r}, q_fix_key={q_fix_key!r}")
        super().__init__(q_virt_key, q_fix_key, slope=c_cam, touch_key=touch_key, out_key=out_key,
                         contact_key=contact_key)
        hint = "; for a per-robot or per-episode target give q_fix_key instead"
        self.register_buffer("q_fix", None if q_fix is None else _camera_angles("q_fix", q_fix, shape_hint=hint))

    # the paper's names for the shared attributes (read-only, so they cannot drift apart)
    q_virt_key = property(lambda self: self.point_key)
    q_fix_key = property(lambda self: self.target_key)
    c_cam = property(lambda self: self.slope)

    def target(self, tensordict: TensorDictBase) -> torch.Tensor:
        return self.q_fix if self.q_fix_key is None else super().target(tensordict)

    def _target_dim(self, observation_spec: Composite) -> int:
        return 3 if self.q_fix_key is None else super()._target_dim(observation_spec)


class FollowingCameraSpaceShaping(_DistanceShaping):
    """r_cam with a target that follows the object (ours): c_cam * ||q_fix + (q_obj - q_obj0) - q_virt||_2 + r_sparse,
    and with ``q_goal`` the goal term c_goal * ||q_goal - q_obj||_2 added.

    The paper's r_cam draws the hand to q_fix, the gaze at the object where it lay. That suits a
    touch; a push moves the object, and then the fixed target pulls the hand back to the push's
    start. Here the target is stage 1's q_fix moved by as much as the gaze at the object moved since
    the start (q_obj now minus q_obj0 at the start), so stage 1's own error is kept and only the
    motion is added: the camera-space counterpart of r_cart, whose target is the object's position
    now. A weakly supervised q_obj is the head tracking the object with stage 1's policy, which needs
    the renders at every step; the touch env's ``("privileged", "object_fixation_q_camera")``
    (the analytic gaze at the ball) stands in for it, so this reward reads one privileged key.

    The goal term (ours, for pushing) is the push's progress seen in camera space: the distance from
    the gaze at the object now to ``q_goal``, the gaze at where the push should leave it. The hand
    term alone says where to put the palm, never which way the object should go; this one grows
    less negative as the object travels towards the goal, whoever moves it. It is not gated by
    ``contact_key``: the push happens while the palm is on the object.

    Args:
        q_fix: (3,) stage 1's gaze at the object at the start (rad), a buffer.
        q_start: (3,) the gaze at the object at the start as ``object_gaze_key`` reports it (with the
            analytic key: the analytic fixation of the ball's start), a buffer.
        object_gaze_key: the gaze at the object now (default ``("privileged", "object_fixation_q_camera")``).
        q_goal: (3,) the gaze at the push's goal (rad), a buffer; None (default): no goal term.
        c_goal: the goal term's slope, < 0 (our choice: c_cam's -1/30, so a radian of gaze counts the
            same for the hand and the object).
        c_cam, q_virt_key, touch_key, out_key, contact_key: as :class:`CameraSpaceShaping`.
        in_keys / out_keys: TorchRL's spelling: ``[q_virt_key, object_gaze_key, touch_key]`` / ``[out_key]``.

    Spec: ``Unbounded`` float32 (1,) (at most 1).

    Examples:
        >>> from stagewise_trl.models import HandEyeMLP
        >>> from stagewise_trl.tasks import make_env
        >>> from stagewise_trl.transforms import HandEyeLookup
        >>> from torchrl.envs import Compose, TransformedEnv
        >>> shaping = FollowingCameraSpaceShaping(q_fix=[0.5, 0.1, -0.1], q_start=[0.5, 0.1, -0.1])
        >>> env = TransformedEnv(make_env("touch", num_envs=2), Compose(HandEyeLookup(HandEyeMLP()), shaping))
        >>> env.rollout(3)["next", "reward"].shape
        torch.Size([2, 3, 1])
    """

    slope_name = "c_cam"
    paper_slope = C_CAM
    key_names = ("q_virt_key", "object_gaze_key")
    input_hints = CameraSpaceShaping.input_hints

    def __init__(self, q_fix: torch.Tensor | Sequence[float], q_start: torch.Tensor | Sequence[float], *,
                 object_gaze_key: NestedKey = ("privileged", "object_fixation_q_camera"), c_cam: float = C_CAM,
                 q_virt_key: NestedKey = "q_virt", touch_key: NestedKey = "palm_touch", out_key: NestedKey = "reward",
                 contact_key: NestedKey | None = None, q_goal: torch.Tensor | Sequence[float] | None = None,
                 c_goal: float = C_CAM, in_keys: Sequence[NestedKey] | None = None,
                 out_keys: Sequence[NestedKey] | None = None):
        q_virt_key, object_gaze_key, touch_key = torchrl_keys(
            "FollowingCameraSpaceShaping", "in_keys", in_keys,
            [("q_virt_key", q_virt_key, "q_virt"),
             ("object_gaze_key", object_gaze_key, ("privileged", "object_fixation_q_camera")),
             ("touch_key", touch_key, "palm_touch")])
        (out_key,) = torchrl_keys("FollowingCameraSpaceShaping", "out_keys", out_keys, [("out_key", out_key, "reward")])
        super().__init__(q_virt_key, object_gaze_key, slope=c_cam, touch_key=touch_key, out_key=out_key,
                         contact_key=contact_key)
        self.register_buffer("q_fix", _camera_angles("q_fix", q_fix))
        self.register_buffer("q_start", _camera_angles("q_start", q_start))
        self.register_buffer("q_goal", None if q_goal is None else _camera_angles("q_goal", q_goal))
        self.c_goal = _check_slope(c_goal, "c_goal", C_CAM)

    q_virt_key = property(lambda self: self.point_key)
    object_gaze_key = property(lambda self: self.target_key)
    c_cam = property(lambda self: self.slope)

    def target(self, tensordict: TensorDictBase) -> torch.Tensor:
        gaze = super().target(tensordict).to(torch.float32)
        return self.q_fix.to(gaze.device) + (gaze - self.q_start.to(gaze.device))

    def goal_distance(self, tensordict: TensorDictBase) -> torch.Tensor:
        """(*batch, 1) distance from the gaze at the object to ``q_goal`` (rad)."""
        gaze = super().target(tensordict).to(torch.float32)
        return torch.linalg.vector_norm(self.q_goal.to(gaze.device) - gaze, dim=-1, keepdim=True)

    def reward(self, tensordict: TensorDictBase) -> torch.Tensor:
        value = super().reward(tensordict)
        return value if self.q_goal is None else value + self.c_goal * self.goal_distance(tensordict)


class CartesianShaping(_DistanceShaping):
    """r_cart (paper §IV-B): c_cart * ||X_palm - X_target||_2 + r_sparse.

    The baseline "closest to r_cam" whose shaping term "requires forward kinematics and 3D object
    pose information": it reads the simulator's privileged positions — the only reward allowed to.

    Args:
        palm_key: palm pad centre (m, world frame), default ``("privileged", "palm_pos")``.
        target_key: X_target, default ``("privileged", "object_pos")``, the ball centre (our
            choice: the paper gives no target pose; the pad touches the ball's surface, so the
            distance stays at least a ball radius, 0.045 m, and the term below c_cart * 0.045).
        c_cart: slope, < 0 (paper Table I: -1/40, chosen so the term takes about the values of
            r_cam's).
        touch_key: bool (1,) palm-touch flag (an observation, or a done key such as ``"terminated"``).
        out_key: ``"reward"`` or an observation key.
        contact_key: as :class:`CameraSpaceShaping`.
        in_keys / out_keys: TorchRL's spelling: ``[palm_key, target_key, touch_key]`` / ``[out_key]``.

    Spec: ``Unbounded`` float32 (1,) (at most 1).

    Examples:
        >>> from stagewise_trl.tasks import make_env
        >>> from torchrl.envs import TransformedEnv
        >>> env = TransformedEnv(make_env("touch", num_envs=2), CartesianShaping())
        >>> bool((env.rollout(3)["next", "reward"] < 0).all())  # no touch: minus a slope times a distance
        True
    """

    slope_name = "c_cart"
    paper_slope = C_CART
    key_names = ("palm_key", "target_key")
    input_hints = {("privileged", "palm_pos"): "the touch env emits them under 'privileged'",
                   "palm_touch": "the touch env emits 'palm_touch'"}

    def __init__(self, palm_key: NestedKey = ("privileged", "palm_pos"),
                 target_key: NestedKey = ("privileged", "object_pos"), *, c_cart: float = C_CART,
                 touch_key: NestedKey = "palm_touch", out_key: NestedKey = "reward",
                 contact_key: NestedKey | None = None, in_keys: Sequence[NestedKey] | None = None,
                 out_keys: Sequence[NestedKey] | None = None):
        palm_key, target_key, touch_key = torchrl_keys(
            "CartesianShaping", "in_keys", in_keys,
            [("palm_key", palm_key, ("privileged", "palm_pos")), ("target_key", target_key, ("privileged", "object_pos")),
             ("touch_key", touch_key, "palm_touch")])
        (out_key,) = torchrl_keys("CartesianShaping", "out_keys", out_keys, [("out_key", out_key, "reward")])
        super().__init__(palm_key, target_key, slope=c_cart, touch_key=touch_key, out_key=out_key,
                         contact_key=contact_key)

    palm_key = property(lambda self: self.point_key)
    c_cart = property(lambda self: self.slope)
