"""Stage 3 scene: palm-touch a blue ball on the table (paper §III-E, §IV-C).

State q = (q_camera, q_robot); action Δq_robot (7, bounded). The arm is driven by position
servos whose target is the *measured* joint angle plus the action, so a blocked arm cannot wind
up its target (a target that ran ahead of a blocked joint would fling the arm once it is freed). The ball is a free body resting on the table: a push can roll it.
The episode ends on the touch event (terminated) or after ``episode_length`` steps. The event is
the paper's palm-pad ↔ ball contact (``touch_event="palm"``) or, stricter, such a contact whose
normal is within 45° of the pad's outward normal (``"strict"``, what a tactile palm sensor would
report: a swipe of the pad's edge into the ball does not count). Both flags are observed either way.

``touch_event="push"`` makes it a pushing task instead (beyond the paper, whose conclusion expects such
a task to need only another terminal reward): the event is the ball moved at least ``push_distance``
from its start along ``push_direction`` on the table, with the palm pad the last link that touched it
(``ball_pushed``; the privileged ``ball_displacement`` is that distance, for evaluation only).

This class is the definition of the task; ``vector_touch.VectorTouchEnv`` steps a batch of it in
one MuJoCo call and must give the same observations and episodes (tests/test_vector_touch.py).
"""

from __future__ import annotations

import collections
import dataclasses

import mujoco
import numpy as np
from dm_env import specs

from stagewise_trl.checks import check_bool, check_choice, check_float32, check_real
from stagewise_trl.tasks import scene
from stagewise_trl.tasks.common import (
    SceneTask,
    TaskOptions,
    check_ball_xy,
    check_head_pose,
    check_pool,
    flag,
    image,
    privileged,
    vector,
)

PROTOCOLS = ("P1", "P2")
# touch_event -> the observed flag that is that event (it ends an episode as terminated; module docstring)
EVENT_FLAGS = {"palm": "palm_touch", "strict": "palm_touch_strict", "push": "ball_pushed"}
TOUCH_EVENTS = tuple(EVENT_FLAGS)
ACTION_BOUND_DEG = 5.0  # our choice: Δq up to 5° a joint and step (the paper gives no bound)
CONTROL_SUBSTEPS = 10  # our choice: 0.05 s control period (10 × 5 ms)
DEFAULT_BALL_XY = scene.DEFAULT_BALL_XY
# Our choice: the gaze that cameras hold during touch learning when no q_fix is given; the
# pipeline replaces it with the stage-1 fixation (q_fix) on this scene.
DEFAULT_CAMERA_POSE = tuple(float(q) for q in np.deg2rad([35.0, -10.0, -10.0]))
MAX_INITIAL_TRIES = 50
COS_FACING = float(np.cos(np.deg2rad(45.0)))  # "palm faced the ball": normal within 45° (our choice)
# Our choice: a strict touch is a palm-pad ↔ ball contact whose normal is within 45° of the pad's normal.
COS_STRICT = float(np.cos(np.deg2rad(45.0)))
PUSH_DISTANCE = 0.05  # our choice: a push moves the ball 5 cm (about one ball diameter)
# Our choice: sideways, to the robot's left (+y). A palm-down hand rolling the ball away (+x) meets it with
# its fingers after ≈ 3 cm, which is no palm push; sideways the pad alone moves it (tests/test_push.py).
PUSH_DIRECTION = (0.0, 1.0)


def check_push(distance, direction, ball_xy) -> tuple[float, tuple[float, float]]:
    """A push of ``distance`` (m, > 0) along ``direction`` (a non-zero (x, y), made unit) from ``ball_xy``
    whose end stays on the table, a ball radius from its edge."""
    distance = check_real("push_distance", distance, "m", gt=0.0)
    try:
        u = np.asarray(direction, dtype=np.float64).reshape(2)
    except (TypeError, ValueError):
        raise ValueError(f"push_direction must be 2 numbers (x, y) on the table, got {direction!r}") from None
    norm = float(np.hypot(u[0], u[1]))
    if not (np.isfinite(u).all() and norm > 0):
        raise ValueError(f"push_direction must be a finite, non-zero (x, y), got {direction!r}")
    u = u / norm
    end = np.asarray(ball_xy, dtype=np.float64) + distance * u
    margin = scene.BALL_RADIUS
    if not (scene.TABLE_X[0] + margin <= end[0] <= scene.TABLE_X[1] - margin
            and scene.TABLE_Y[0] + margin <= end[1] <= scene.TABLE_Y[1] - margin):
        raise ValueError(f"a push of {distance:g} m along {tuple(np.round(u, 3))} from the ball at {tuple(ball_xy)} "
                         f"ends at {tuple(np.round(end, 3))}, off the table (x {scene.TABLE_X[0]:g}–"
                         f"{scene.TABLE_X[1]:g}, y ±{scene.TABLE_Y[1]:g} m, less a ball radius): shorten "
                         "push_distance or turn push_direction")
    return distance, (float(u[0]), float(u[1]))


@dataclasses.dataclass(frozen=True)
class TouchOptions(TaskOptions):
    """Options of the touch task (``image_size``: see ``TaskOptions``; used only with ``render``)."""

    episode_length: int = 100  # paper: N_eps = 100 steps
    protocol: str = "P1"  # paper: P1 one fixed initial pose, P2 uniform initial joints
    ball_xy: tuple[float, float] = DEFAULT_BALL_XY  # our choice (m; valid range: check_ball_xy)
    camera_pose: tuple[float, float, float] = DEFAULT_CAMERA_POSE  # our choice until q_fix (rad; head range)
    action_bound_deg: float = ACTION_BOUND_DEG  # our choice: max |Δq_robot| per joint and step (degrees)
    p1_perturbation_deg: float = 0.0  # our choice: U(±x°) on the P1 joints (the perturbed test; touch.train_perturbation_deg)
    render: bool = False  # our choice: also emit pixels_left/right (touch learning needs no images)
    touch_event: str = "palm"  # paper: "palm" (pad contact); ours: "strict" (normal ≤ 45°), "push" (module doc)
    push_distance: float = PUSH_DISTANCE  # our choice (m): the ball's travel that is a push (touch_event="push")
    push_direction: tuple[float, float] = PUSH_DIRECTION  # our choice: (x, y) on the table, made unit
    # Our choice (beyond the paper): a new ball each episode, drawn uniformly from these (x, y) positions,
    # the head held at the matching gaze of camera_pool (stage 1's q_fix of that ball); () = ball_xy, camera_pose.
    ball_pool: tuple[tuple[float, float], ...] = ()
    camera_pool: tuple[tuple[float, float, float], ...] = ()

    def __post_init__(self):
        super().__post_init__()
        self._set("protocol", check_choice("protocol", self.protocol, PROTOCOLS))
        self._set("touch_event", check_choice("touch_event", self.touch_event, TOUCH_EVENTS))
        self._set("ball_xy", check_ball_xy(self.ball_xy))
        self._set("camera_pose", check_head_pose("camera_pose", self.camera_pose))
        bound = check_real("action_bound_deg", self.action_bound_deg, "degrees", gt=0.0)
        # the action spec holds it in radians, as float32
        self._set("action_bound_deg", check_float32("action_bound_deg", bound, "degrees", scale=float(np.deg2rad(1.0)),
                                                    stored_unit="rad"))
        self._set("p1_perturbation_deg", check_real("p1_perturbation_deg", self.p1_perturbation_deg, "degrees",
                                                    ge=0.0))
        self._set("render", check_bool("render", self.render))
        self._set("ball_pool", check_pool("ball_pool", self.ball_pool, lambda _, xy: check_ball_xy(xy)))
        self._set("camera_pool", check_pool("camera_pool", self.camera_pool, check_head_pose))
        if len(self.camera_pool) != len(self.ball_pool):
            raise ValueError(f"camera_pool needs one gaze per ball_pool position: {len(self.ball_pool)} positions, "
                             f"{len(self.camera_pool)} gazes")
        for xy in self.ball_pool or (self.ball_xy,):  # every ball the task may start from can be pushed
            distance, direction = check_push(self.push_distance, self.push_direction, xy)
        self._set("push_distance", distance)
        self._set("push_direction", direction)


class TouchTask(SceneTask):
    """Palm-touch the ball from the protocol's initial arm pose, the head held at ``camera_pose``.

    The fixation angles and pixel projections of ball and palm (``derived_observations()``) are pure
    geometry that ``derive_batch`` computes for a whole batch of robots at once; a lone dm_control
    environment's observations leave them out (``TouchTask.derive_batch([task], batch_of_one)`` adds them).
    """

    name = "touch"
    Options = TouchOptions
    n_sub_steps = CONTROL_SUBSTEPS

    def __init__(self, random=None, **options):
        super().__init__(random=random, **options)
        options = self.options
        self.protocol = options.protocol
        self.ball_xy = np.asarray(options.ball_xy, dtype=np.float64)
        self.camera_pose = np.asarray(options.camera_pose, dtype=np.float64)
        self.action_bound = np.deg2rad(options.action_bound_deg)
        self.p1_perturbation = np.deg2rad(options.p1_perturbation_deg)
        self.render = options.render
        self.ball_pool = np.asarray(options.ball_pool, dtype=np.float64).reshape(-1, 2)
        self.camera_pool = np.asarray(options.camera_pool, dtype=np.float64).reshape(-1, 3)
        self.touch_event = options.touch_event
        self.push_distance = float(options.push_distance)
        self.push_direction = np.asarray(options.push_direction, dtype=np.float64)
        self._ball_start = np.zeros(2)
        self._last_contact_palm = False  # the last link that touched the ball was the palm pad
        self.scene_options = scene.SceneOptions(with_table=True, with_ball=True, image_size=self.image_size)
        self._touch = False
        self._strict_touch = False
        self._blocked = False
        self._other_ball_contact = False

    # -- episode --------------------------------------------------------------------------------
    def sample_initial_arm(self) -> np.ndarray:
        if self.protocol == "P1":
            q = scene.P1_DEG.copy()
            if self.p1_perturbation > 0:  # P1 is deterministic: its perturbed test (README)
                q = q + np.rad2deg(self.random.uniform(-self.p1_perturbation, self.p1_perturbation, size=7))
            return np.deg2rad(q)
        half = scene.P2_AMPLITUDE_DEG / 2
        return np.deg2rad(scene.HOME_DEG + self.random.uniform(-half, half))

    def draw_ball(self) -> None:
        """With a ball pool: this episode's ball and gaze, drawn first (the vectorised env draws the same)."""
        if len(self.ball_pool):
            i = self.random.randint(len(self.ball_pool))
            self.ball_xy, self.camera_pose = self.ball_pool[i].copy(), self.camera_pool[i].copy()

    def initialize_episode(self, physics):
        idx = physics.index
        data = physics.data.ptr
        model = physics.model.ptr
        self.draw_ball()
        for _ in range(MAX_INITIAL_TRIES):
            q = self.sample_initial_arm()
            self._reset_state(physics, q)
            mujoco.mj_forward(model, data)
            self._update_contacts(physics)
            # Redraw poses that start in contact with the table or ball (P2 can draw such poses).
            if not (self._touch or self._blocked):
                break
        else:
            raise RuntimeError(f"no contact-free initial pose in {MAX_INITIAL_TRIES} draws ({self.protocol})")
        mujoco.mj_camlight(model, data)
        self._ball_start = self.ball_xy.astype(np.float64).copy()
        self._last_contact_palm = False
        self._camera_poses = [(data.cam_xpos[c].copy(), data.cam_xmat[c].copy()) for c in idx.cameras]
        self._head_q32 = self._head_q.astype(np.float32)
        super().initialize_episode(physics)

    def _reset_state(self, physics, q_arm):
        idx = physics.index
        data = physics.data.ptr
        data.qpos[idx.arm_qpos] = q_arm
        data.qvel[:] = 0.0
        data.ctrl[idx.arm_act] = q_arm
        data.qpos[idx.finger_qpos] = scene.FINGER_OPEN
        data.ctrl[idx.finger_act] = scene.FINGER_OPEN
        ball = idx.ball_qpos
        data.qpos[ball:ball + 3] = [self.ball_xy[0], self.ball_xy[1], scene.TABLE_HEIGHT + scene.BALL_RADIUS]
        data.qpos[ball + 3:ball + 7] = [1.0, 0.0, 0.0, 0.0]
        self.set_head(physics, self.camera_pose)

    # -- control --------------------------------------------------------------------------------
    @property
    def needs_cameras(self) -> bool:
        return self.render

    def action_spec(self, physics):
        return specs.BoundedArray((7,), np.float32, -self.action_bound, self.action_bound, name="delta_q_robot")

    def before_step(self, action, physics):
        idx = physics.index
        data = physics.data.ptr
        # The env wrapper already clipped the action; clip again for direct dm_control users.
        target = data.qpos[idx.arm_qpos] + np.clip(action, -self.action_bound, self.action_bound)
        data.ctrl[idx.arm_act] = np.minimum(np.maximum(target, idx.arm_low), idx.arm_high)

    def after_step(self, physics):
        super().after_step(physics)
        self._update_contacts(physics)

    def _update_contacts(self, physics):
        """Contact flags from ``data.contact``: after a step, MuJoCo's contacts of its last substep."""
        idx = physics.index
        data = physics.data.ptr
        touch = strict = blocked = other_ball = False
        ncon = data.ncon
        if ncon:  # a handful of contacts: a Python loop beats numpy's per-call overhead here
            is_robot, is_table = idx.is_robot_list, idx.is_table_list
            contact = data.contact
            for c, (a, b) in enumerate(zip(contact.geom1[:ncon].tolist(), contact.geom2[:ncon].tolist())):
                if is_robot[a] == is_robot[b]:
                    continue  # robot self-contact, or ball ↔ table
                robot, other = (a, b) if is_robot[a] else (b, a)
                if other == idx.ball_geom:
                    if robot == idx.palm_pad:
                        touch = True
                        # MuJoCo's contact normal points from geom1 to geom2: turn it to point pad → ball.
                        n = contact.frame[c, :3].tolist()
                        if a != idx.palm_pad:
                            n = [-n[0], -n[1], -n[2]]
                        strict = strict or self.strict_normal(n, data.site_xmat[idx.palm_site])
                    else:
                        other_ball = blocked = True
                elif is_table[other]:
                    blocked = True
        self._touch, self._strict_touch = touch, strict
        self._blocked, self._other_ball_contact = blocked, other_ball
        if touch or other_ball:  # a step with a ball contact decides who touched it last
            self._last_contact_palm = touch and not other_ball

    def ball_displacement(self, physics) -> float:
        """How far the ball moved from its start along ``push_direction`` (m; float64, one expression)."""
        ball = physics.data.ptr.qpos[physics.index.ball_qpos:physics.index.ball_qpos + 2]
        u = self.push_direction
        return float((ball[0] - self._ball_start[0]) * u[0] + (ball[1] - self._ball_start[1]) * u[1])

    @staticmethod
    def strict_normal(normal, palm_xmat) -> bool:
        """Whether a contact normal (unit, pad → ball) is within 45° of the pad's outward normal.

        The outward normal is the palm frame's z axis (column 2 of the row-major ``palm_xmat``) at the
        observed state. One explicit float64 expression, so that a numpy batch gives the same bits.
        """
        dot = normal[0] * float(palm_xmat[2]) + normal[1] * float(palm_xmat[5]) + normal[2] * float(palm_xmat[8])
        return dot >= COS_STRICT

    def event(self, physics) -> bool:
        """Whether the last step (or reset) made the event that ends the episode."""
        if self.touch_event == "push":
            return self._last_contact_palm and self.ball_displacement(physics) >= self.push_distance
        return self._strict_touch if self.touch_event == "strict" else self._touch

    def get_termination(self, physics):
        return 0.0 if self.event(physics) else None

    # -- observations ---------------------------------------------------------------------------
    def observations(self):
        low = np.deg2rad(-scene.ARM_RANGE_DEG)
        obs = collections.OrderedDict(
            q_camera=vector(3, scene.HEAD_LOW, scene.HEAD_HIGH),
            q_robot=vector(7, low, -low),
            palm_touch=flag(),
            palm_touch_strict=flag(),
            ball_pushed=flag(),
            blocked=flag(),
        )
        if self.render:
            obs["pixels_left"] = image(self.image_size)
            obs["pixels_right"] = image(self.image_size)
        obs.update(privileged(palm_pos=vector(3), palm_normal=vector(3), object_pos=vector(3),
                              palm_facing_object=flag(), other_contact_object=flag(), ball_displacement=vector(1)))
        return obs

    def derived_observations(self):
        return privileged(object_fixation_q_camera=vector(3), hand_fixation_q_camera=vector(3),
                          object_px_left=vector(2), object_px_right=vector(2),
                          hand_px_left=vector(2), hand_px_right=vector(2))

    def get_observation(self, physics):
        idx = physics.index
        data = physics.data.ptr
        palm = data.site_xpos[idx.palm_site].astype(np.float32)
        normal = data.site_xmat[idx.palm_site][2::3].astype(np.float32)  # the palm frame's z axis
        ball = data.qpos[idx.ball_qpos:idx.ball_qpos + 3].astype(np.float32)
        to_ball = ball - palm
        facing = bool(self.facing(normal, to_ball))
        displacement = self.ball_displacement(physics)
        obs = collections.OrderedDict(
            q_camera=self._head_q32.copy(),  # a fresh array per step: observations must not alias
            q_robot=data.qpos[idx.arm_qpos].astype(np.float32),
            palm_touch=np.array([self._touch]),
            palm_touch_strict=np.array([self._strict_touch]),
            ball_pushed=np.array([self._last_contact_palm and displacement >= self.push_distance]),
            blocked=np.array([self._blocked]),
        )
        if self.render:
            obs["pixels_left"], obs["pixels_right"] = self.render_pair(physics)
        obs["privileged/palm_pos"] = palm
        obs["privileged/palm_normal"] = normal
        obs["privileged/object_pos"] = ball
        obs["privileged/palm_facing_object"] = np.array([facing])
        obs["privileged/other_contact_object"] = np.array([self._other_ball_contact])
        obs["privileged/ball_displacement"] = np.array([displacement], dtype=np.float32)
        return obs

    @staticmethod
    def facing(normal: np.ndarray, to_ball: np.ndarray) -> np.ndarray:
        """Palm normal within 45° of the direction to the ball (float32, (..., 3) arrays).

        Written out term by term (not ``@``, whose BLAS order may differ) so that one robot and a
        numpy batch give the same bits.
        """
        n, t = normal, to_ball
        dot = n[..., 0] * t[..., 0] + n[..., 1] * t[..., 1] + n[..., 2] * t[..., 2]
        norm = np.sqrt(t[..., 0] * t[..., 0] + t[..., 1] * t[..., 1] + t[..., 2] * t[..., 2])
        return dot >= np.float32(COS_FACING) * norm

    @classmethod
    def derive_batch(cls, tasks: list[TouchTask], observation: dict) -> None:
        """Privileged quantities that are pure geometry of palm/ball positions, for all robots at once.

        Per robot these few-element numpy calls would cost more than the physics step; over the
        batch they cost about as much as for one robot.
        """
        # The head is still during touch episodes: the camera poses cached at reset stay valid.
        cam_pos = np.stack([np.stack([t._camera_poses[c][0] for t in tasks]) for c in range(len(scene.CAMERAS))])
        cam_mat = np.stack([np.stack([t._camera_poses[c][1] for t in tasks]) for c in range(len(scene.CAMERAS))])
        derive_geometry(observation, cam_pos, cam_mat, tasks[0].image_size)


def derive_geometry(observation: dict, cam_pos: np.ndarray, cam_mat: np.ndarray, size: int) -> None:
    """``TouchTask.derive_batch``'s values from stacked camera poses ((cameras, robots, 3) and (…, 9)).

    One call of each geometry function for both targets and both cameras (numpy's per-call cost
    dominates at these sizes); the vectorised env calls it with the same shapes, hence the same bits.
    """
    points = np.stack([observation["privileged/object_pos"], observation["privileged/palm_pos"]])  # (2, n, 3)
    angles = scene.fixation_angles(points).astype(np.float32)  # (2, n, 3)
    px = scene.projection(cam_pos[:, None], cam_mat[:, None], points[None], size, size)[0].astype(np.float32)
    for t, target in enumerate(("object", "hand")):
        observation[f"privileged/{target}_fixation_q_camera"] = angles[t]
    for c, camera in enumerate(scene.CAMERAS):
        for t, target in enumerate(("object", "hand")):
            observation[f"privileged/{target}_px_{camera}"] = px[c, t]
