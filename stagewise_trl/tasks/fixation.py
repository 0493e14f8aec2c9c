"""Stage 1 and stage 2 scenes: the head moves, nothing else does.

The fixation tasks share the MDP of the paper (§III-C/D): state (I_left, I_right, q_camera), action
Δq_camera. Arm, fingers and object are placed kinematically at the start of an episode; the
physics is still stepped (one 5 ms step per control step, which costs ~15 µs) so the tasks stay
ordinary dm_control tasks.
"""

from __future__ import annotations

import collections
import colorsys
import dataclasses

import numpy as np
from dm_env import specs

from stagewise_trl.checks import check_bool, check_choice, check_float32, check_real
from stagewise_trl.tasks import scene
from stagewise_trl.tasks.common import (
    BALL_DISTANCE,
    BALL_X_MIN,
    BALL_Y_MAX,
    SceneTask,
    TaskOptions,
    check_ball_xy,
    check_pool,
    flag,
    image,
    privileged,
    vector,
)

# Our choice: at most ≈5.7° per step per head joint, so a fixation takes a few to ~15 steps.
CAMERA_ACTION_BOUND = 0.1


GAZES = ("near_target", "uniform", "head_range")


@dataclasses.dataclass(frozen=True)
class FixationOptions(TaskOptions):
    """Options of the fixation tasks (``image_size`` and ``episode_length``: see ``TaskOptions``)."""

    action_bound: float = CAMERA_ACTION_BOUND  # our choice: max |Δq_camera| per joint and step (rad)
    initial_gaze: str = "near_target"  # our choice: "near_target", "uniform" or "head_range" (SceneTask.initial_head)

    def __post_init__(self):
        super().__post_init__()
        bound = check_real("action_bound", self.action_bound, "rad", gt=0.0)
        self._set("action_bound", check_float32("action_bound", bound, "rad"))  # the action spec is float32
        self._set("initial_gaze", check_choice("initial_gaze", self.initial_gaze, GAZES))


@dataclasses.dataclass(frozen=True)
class ObjectFixationOptions(FixationOptions):
    with_object: bool = True  # our choice: False gives the same scenes without the object (stage 0's images)
    # our choice: the share of episodes whose object is the touch task's ball resting on the table at a
    # random reachable place (the scene q_fix is taken on); 0: random objects only
    ball_share: float = 0.0

    def __post_init__(self):
        super().__post_init__()
        self._set("with_object", check_bool("with_object", self.with_object))
        self._set("ball_share", check_real("ball_share", self.ball_share, ge=0.0, le=1.0))


@dataclasses.dataclass(frozen=True)
class BallFixationOptions(FixationOptions):
    ball_xy: tuple[float, float] = scene.DEFAULT_BALL_XY  # our choice, as the touch task's (m; check_ball_xy)
    # our choice: episode k's ball at ball_sequence[k mod n] instead of ball_xy (one env fixates a pool of
    # positions in turn: ball=random's q_fix); empty: ball_xy in every episode
    ball_sequence: tuple[tuple[float, float], ...] = ()

    def __post_init__(self):
        super().__post_init__()
        self._set("ball_xy", check_ball_xy(self.ball_xy))
        self._set("ball_sequence", check_pool("ball_sequence", self.ball_sequence, lambda _, xy: check_ball_xy(xy)))


class _FixationTask(SceneTask):
    Options = FixationOptions

    def __init__(self, random=None, **options):
        super().__init__(random=random, **options)
        self.initial_gaze = self.options.initial_gaze
        self.action_bound = self.options.action_bound
        self._arm_q = np.deg2rad(scene.HOME_DEG)

    def action_spec(self, physics):
        return specs.BoundedArray((3,), np.float32, -self.action_bound, self.action_bound, name="delta_q_camera")

    def place_arm(self, physics, q_arm: np.ndarray, fingers: float = scene.FINGER_OPEN) -> None:
        idx = physics.index
        data = physics.data
        data.qpos[idx.arm_qpos] = q_arm
        data.qvel[idx.arm_dof] = 0.0
        data.ctrl[idx.arm_act] = q_arm  # hold the pose if anything integrates
        data.qpos[idx.finger_qpos] = fingers
        data.qvel[idx.finger_dof] = 0.0
        data.ctrl[idx.finger_act] = fingers

    def before_step(self, action, physics):
        delta = np.clip(np.asarray(action, dtype=np.float64), -self.action_bound, self.action_bound)
        self.set_head(physics, self._head_q + delta)

    def after_step(self, physics):
        self.place_arm(physics, self._arm_q)
        super().after_step(physics)

    def _common_observations(self):
        n = self.image_size
        return collections.OrderedDict(
            pixels_left=image(n), pixels_right=image(n),
            q_camera=vector(3, scene.HEAD_LOW, scene.HEAD_HIGH),
        )

    @staticmethod
    def _privileged_target(prefix: str) -> dict:
        return {
            f"{prefix}_px_left": vector(2), f"{prefix}_px_right": vector(2),
            f"{prefix}_visible_left": flag(), f"{prefix}_visible_right": flag(),
            f"{prefix}_fixation_q_camera": vector(3),
        }

    def _target_privileged(self, physics, prefix: str, point: np.ndarray, target_geoms) -> dict:
        proj = self.project(physics, point, target_geoms)
        return {
            f"{prefix}_px_left": proj["left"][0], f"{prefix}_px_right": proj["right"][0],
            f"{prefix}_visible_left": np.array([proj["left"][1]]),
            f"{prefix}_visible_right": np.array([proj["right"][1]]),
            f"{prefix}_fixation_q_camera": scene.fixation_angles(point).astype(np.float32),
        }


class _ObjectSceneTask(_FixationTask):
    """The stage-1 scene (table, arm at home, mocap objects) with at most one object shown per episode."""

    def __init__(self, random=None, **options):
        super().__init__(random=random, **options)
        self.scene_options = scene.SceneOptions(with_table=True, with_fixation_objects=True,
                                                image_size=self.image_size)
        self._shape = None
        self._object_pos = scene.PARK_POS.copy()

    def draw_object(self) -> tuple[str | None, np.ndarray, tuple, np.ndarray, np.ndarray]:
        """The episode's (shape or None for no object, size, rgb, position, quaternion); the gaze aims at position."""
        raise NotImplementedError

    def initialize_episode(self, physics):
        idx = physics.index
        model, data = physics.model.ptr, physics.data.ptr
        for shape in scene.OBJECT_SHAPES:
            data.mocap_pos[idx.object_mocap[shape]] = scene.PARK_POS
            model.geom_group[idx.object_geom[shape]] = scene.PARKED_GEOM_GROUP
        shape, size, rgb, position, quat = self.draw_object()
        self._shape = shape
        self._object_pos = scene.PARK_POS.copy()
        if shape is not None:
            geom = idx.object_geom[shape]
            model.geom_size[geom] = size
            model.geom_rgba[geom][:3] = rgb
            model.geom_group[geom] = 0
            self._object_pos = position
            data.mocap_pos[idx.object_mocap[shape]] = position
            data.mocap_quat[idx.object_mocap[shape]] = quat
        self.place_arm(physics, self._arm_q)
        self.set_head(physics, self.initial_head(position))
        self.update_kinematics(physics)
        super().initialize_episode(physics)

    def observations(self):
        obs = self._common_observations()
        obs.update(privileged(**self._privileged_target("object"), object_pos=vector(3)))
        return obs

    def get_observation(self, physics):
        left, right = self.render_pair(physics)
        targets = {physics.index.object_geom[self._shape]} if self._shape is not None else set()
        values = self._target_privileged(physics, "object", self._object_pos, targets)
        obs = collections.OrderedDict(pixels_left=left, pixels_right=right, q_camera=self._head_q.astype(np.float32))
        obs.update(privileged(**values, object_pos=self._object_pos.astype(np.float32)))
        return obs


def touch_ball(xy) -> tuple[str, np.ndarray, tuple, np.ndarray, np.ndarray]:
    """The touch scene's ball as a fixation object: (shape, size, rgb, position, quaternion) at ``xy``."""
    position = np.array([xy[0], xy[1], scene.TABLE_HEIGHT + scene.BALL_RADIUS])
    # same radius, colour and (identity) orientation, which fixes the sphere's tessellation as it renders there
    return "sphere", np.full(3, scene.BALL_RADIUS), scene.BALL_RGBA[:3], position, np.array([1.0, 0.0, 0.0, 0.0])


class ObjectFixationTask(_ObjectSceneTask):
    """A random object (shape, size, colour) at a random place above the table; random gaze.

    With ``ball_share`` > 0, that share of the episodes shows the touch task's ball instead, resting on
    the table at a uniform place of the region the palm reaches (``check_ball_xy``): the scene that
    ``ball_fixation`` and stage 3 use, so that a policy trained here fixates it too.
    """

    name = "object_fixation"
    Options = ObjectFixationOptions

    def __init__(self, random=None, **options):
        super().__init__(random=random, **options)
        self.with_object = self.options.with_object
        self.ball_share = self.options.ball_share

    def _reachable_xy(self) -> np.ndarray:
        while True:  # rejection sampling: about 2 draws on average
            xy = np.array([self.random.uniform(BALL_X_MIN, BALL_DISTANCE[1]), self.random.uniform(-BALL_Y_MAX, BALL_Y_MAX)])
            if BALL_DISTANCE[0] <= np.hypot(*xy) <= BALL_DISTANCE[1]:
                return xy

    def draw_object(self):
        # no draw at all when ball_share is 0, so the random stream (and stage 0's images) stay as they were
        if self.ball_share > 0 and self.random.uniform() < self.ball_share:
            shape, size, rgb, position, quat = touch_ball(self._reachable_xy())
            return (shape if self.with_object else None), size, rgb, position, quat
        # The object is drawn even without it in the scene, so the gaze (and the random stream)
        # follows the same distribution in the autoencoder's object-free images.
        shape = scene.OBJECT_SHAPES[self.random.randint(len(scene.OBJECT_SHAPES))]
        extent = self.random.uniform(0.03, 0.06)  # our choice: 3-6 cm, ≈ 4-9 px at 64×64
        size = extent * self.random.uniform(0.6, 1.0, size=3)
        size[0] = extent
        rgb = colorsys.hsv_to_rgb(self.random.uniform(), self.random.uniform(0.6, 1.0), self.random.uniform(0.6, 1.0))
        # Our choice: anywhere over the table where the arm can reach, up to 30 cm above it.
        position = np.array([self.random.uniform(0.35, 0.85), self.random.uniform(-0.35, 0.35),
                             scene.TABLE_HEIGHT + extent + self.random.uniform(0.0, 0.30)])
        angle = self.random.uniform(0, 2 * np.pi)
        quat = np.array([np.cos(angle / 2), 0, 0, np.sin(angle / 2)])
        return (shape if self.with_object else None), size, rgb, position, quat


class BallFixationTask(_ObjectSceneTask):
    r"""Object fixation on the touch scene's ball: the task that gives q_fix for stage 3.

    The MDP of ``object_fixation`` (action Δq_camera; observations ``pixels_left/right``, ``q_camera``;
    privileged ``object_px_left/right``, ``object_visible_left/right``, ``object_fixation_q_camera``,
    ``object_pos``), with the touch task's blue ball (radius ``scene.BALL_RADIUS`` = 0.045 m, colour
    ``scene.BALL_RGBA``) resting on the table at ``ball_xy`` and the arm held still at the home pose.
    Only the initial gaze is random. The stage-1 policy run here reaches q_fix, the camera pose the
    touch task holds (its ``camera_pose`` option).

    The scene is the object-fixation scene, the sphere object given the ball's size, colour and
    place, so its images equal stage 0's object-free renders (``object_fixation`` with
    ``with_object=False``) at the same head pose everywhere but on the ball's pixels: the stage-0
    autoencoder sees nothing new but the ball, as in stage 1.

    | option | default | meaning |
    |---|---|---|
    | ``image_size`` | 64 | images are ``image_size²`` (our choice) |
    | ``episode_length`` | 30 | steps per episode (our choice, as the fixation tasks) |
    | ``action_bound`` | 0.1 rad | max \|Δq_camera\| per joint and step (our choice) |
    | ``initial_gaze`` | ``near_target`` | ``near_target``: analytic fixation of the ball + U(±20°) per head joint; ``uniform``: U over (10…40°, −45…5°, −45…5°) (our choice) |
    | ``ball_xy`` | (0.6, 0.1) m | ball centre on the table, as the touch task's (our choice; valid range: ``check_ball_xy``) |
    | ``ball_sequence`` | () | episode k's ball at ``ball_sequence[k mod n]`` instead of ``ball_xy`` (our choice: one env fixates a pool in turn) |
    """

    name = "ball_fixation"
    Options = BallFixationOptions

    def __init__(self, random=None, **options):
        super().__init__(random=random, **options)
        self.ball_xy = np.asarray(self.options.ball_xy, dtype=np.float64)
        self._sequence = [np.asarray(xy, dtype=np.float64) for xy in self.options.ball_sequence]
        self._episodes = 0

    def draw_object(self):
        if self._sequence:
            self.ball_xy = self._sequence[self._episodes % len(self._sequence)]
        self._episodes += 1
        return touch_ball(self.ball_xy)


class HandFixationTask(_FixationTask):
    """No table, no object; a random still arm pose per episode; images around a finger move.

    Each observation carries the images with the fingers open (``pixels_left``/``pixels_right``,
    the policy's input) and the same view after the pre-defined move to closed fingers
    (``pixels_left_after``/``pixels_right_after``), from which the hand is found by differencing.
    """

    name = "hand_fixation"
    # "uniform" gaze range: the hand hovers about the head's height, to its right (our choice).
    GAZE_LOW_DEG = (-30.0, -50.0, -50.0)
    GAZE_HIGH_DEG = (30.0, 0.0, 0.0)

    def __init__(self, random=None, **options):
        super().__init__(random=random, **options)
        self.scene_options = scene.SceneOptions(with_table=False, image_size=self.image_size)
        self._hand_geoms: set[int] | None = None

    def sample_arm(self) -> np.ndarray:
        half = scene.HAND_FIXATION_AMPLITUDE_DEG / 2
        return np.deg2rad(scene.HOME_DEG + self.random.uniform(-half, half))

    def initialize_episode(self, physics):
        self._arm_q = self.sample_arm()
        self.place_arm(physics, self._arm_q)
        self.update_kinematics(physics)
        palm = physics.data.site_xpos[physics.index.palm_site].copy()
        self.set_head(physics, self.initial_head(palm))
        self.update_kinematics(physics)
        super().initialize_episode(physics)

    def observations(self):
        obs = self._common_observations()
        n = self.image_size
        obs["pixels_left_after"] = image(n)
        obs["pixels_right_after"] = image(n)
        idx_low = np.deg2rad(-scene.ARM_RANGE_DEG)
        obs["q_robot"] = vector(7, idx_low, -idx_low)
        obs.update(privileged(**self._privileged_target("hand"), palm_pos=vector(3)))
        return obs

    def get_observation(self, physics):
        idx = physics.index
        if self._hand_geoms is None:
            model = physics.model.ptr
            hand_bodies = {model.body(b).id for b in ("palm", *scene.FINGERS)}
            self._hand_geoms = {g for g in range(model.ngeom) if model.geom_bodyid[g] in hand_bodies}
        left, right = self.render_pair(physics)
        self.place_arm(physics, self._arm_q, fingers=scene.FINGER_CLOSED)
        self.update_kinematics(physics)
        left_after, right_after = self.render_pair(physics)
        self.place_arm(physics, self._arm_q, fingers=scene.FINGER_OPEN)
        self.update_kinematics(physics)
        palm = physics.data.site_xpos[idx.palm_site].copy()
        values = self._target_privileged(physics, "hand", palm, self._hand_geoms)
        obs = collections.OrderedDict(
            pixels_left=left, pixels_right=right, q_camera=self._head_q.astype(np.float32),
            pixels_left_after=left_after, pixels_right_after=right_after,
            q_robot=physics.data.qpos[idx.arm_qpos].astype(np.float32))
        obs.update(privileged(**values, palm_pos=palm.astype(np.float32)))
        return obs
