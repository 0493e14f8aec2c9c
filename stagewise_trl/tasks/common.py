"""What the tasks share: options, head kinematics, stereo rendering, privileged projections, specs.

Tasks are dm_control suite-style: a ``base.Task`` drives a ``mujoco.Physics``; all randomness
comes from the task's ``random`` (``np.random.RandomState``), so reseeding it reproduces
episodes. Observations are declared once per task in ``observations()`` (name → spec), from
which both ``observation_spec`` and the TorchRL specs are built. Observation names are flat, as
dm_control expects; a name ``"privileged/<key>"`` is a privileged simulator truth, which the
TorchRL env nests as ``td["privileged", "<key>"]``.

Each task class declares its options beside its code: a frozen ``TaskOptions`` dataclass holding
the defaults, whose ``__post_init__`` validates every value (``ValueError`` naming the option, the
bad value and what is valid). ``SceneTask.validate_options`` is the one entry point.
"""

from __future__ import annotations

# First: gl sets its fork-safe driver defaults before dm_control (imported below) initialises EGL.
from stagewise_trl.tasks import gl  # noqa: F401

# isort: split
import collections
import dataclasses
import math
from typing import Any, ClassVar

import mujoco
import numpy as np
from dm_control.mujoco import Physics
from dm_control.rl import control
from dm_control.suite import base
from dm_env import specs

# The option checks live in stagewise_trl.checks (shared with the transforms, which must not import the simulator).
from stagewise_trl.checks import check_int, check_vector
from stagewise_trl.tasks import scene

MAX_IMAGE_SIZE = 1024  # offscreen buffers above this fail on common GL drivers
PRIVILEGED = "privileged/"  # prefix of the observation names that are privileged simulator truths


def vector(n: int, low=None, high=None, dtype=np.float32) -> specs.Array:
    if low is None:
        return specs.Array((n,), dtype)
    return specs.BoundedArray((n,), dtype, np.broadcast_to(low, (n,)).astype(dtype),
                              np.broadcast_to(high, (n,)).astype(dtype))


def flag() -> specs.Array:
    return specs.Array((1,), bool)


def image(size: int) -> specs.BoundedArray:
    return specs.BoundedArray((size, size, 3), np.uint8, 0, 255)


def privileged(**entries) -> collections.OrderedDict:
    """``entries`` with their names under the ``privileged/`` prefix."""
    return collections.OrderedDict((PRIVILEGED + k, v) for k, v in entries.items())


# Where the palm reaches the ball from above (our choice of region; tests/test_tasks.py touches each corner).
BALL_X_MIN = 0.35  # m
BALL_Y_MAX = 0.35  # m, |y|
BALL_DISTANCE = (0.45, 0.80)  # m, horizontal distance from the arm base


def check_ball_xy(value) -> tuple[float, float]:
    """Ball centre (x, y) in metres, where the palm can touch it from above.

    Valid: x ≥ 0.35, |y| ≤ 0.35 and 0.45 ≤ √(x² + y²) ≤ 0.8 from the arm base (inside the table top,
    which spans x 0.15–0.95, y ±0.5). A scripted palm coming from above
    touches the ball at every corner of this region (tests/test_tasks.py) and misses it at 0.40 m and
    0.90 m straight ahead. Our choice: refuse a ball elsewhere (off the table or out of reach) rather
    than train on a task that may have no solution; ``ball_fixation`` uses the same region, since its
    q_fix serves the touch task.
    """
    x, y = xy = check_vector("ball_xy", value, 2, "m")
    distance = math.hypot(x, y)
    if not (x >= BALL_X_MIN and abs(y) <= BALL_Y_MAX and BALL_DISTANCE[0] <= distance <= BALL_DISTANCE[1]):
        on_table = scene.TABLE_X[0] <= x <= scene.TABLE_X[1] and scene.TABLE_Y[0] <= y <= scene.TABLE_Y[1]
        where = "is out of the palm's reach" if on_table else (
            f"puts the ball off the table (x {scene.TABLE_X[0]:g}–{scene.TABLE_X[1]:g}, y ±{scene.TABLE_Y[1]:g} m)")
        raise ValueError(f"ball_xy={xy} {where}: valid x ≥ {BALL_X_MIN:g} m, |y| ≤ {BALL_Y_MAX:g} m and "
                         f"{BALL_DISTANCE[0]:g} ≤ √(x² + y²) ≤ {BALL_DISTANCE[1]:g} m from the arm base "
                         f"(got {distance:.3g} m), where the palm reaches the ball from above")
    return xy


def check_pool(name: str, value, check) -> tuple[tuple[float, ...], ...]:
    """A sequence of values each passing ``check(item_name, value)``, as a tuple of tuples."""
    try:
        items = list(value)
    except TypeError:
        raise ValueError(f"{name} must be a sequence of positions, got {value!r}") from None
    out = []
    for i, item in enumerate(items):
        try:
            out.append(check(f"{name}[{i}]", item))
        except ValueError as err:
            where = f"{name}[{i}]"
            raise ValueError(str(err) if str(err).startswith(where) else f"{where}: {err}") from None
    return tuple(out)


# A pose read back from a float32 observation at a joint limit can exceed the float64 limit by ~1e-7.
HEAD_POSE_TOLERANCE = 1e-6  # rad


def check_head_pose(name: str, value) -> tuple[float, float, float]:
    """Head joints (tilt, pan_left, pan_right) in radians, inside the head's joint range."""
    q = np.array(check_vector(name, value, 3, "rad: tilt, pan_left, pan_right"))
    if np.any(q < scene.HEAD_LOW - HEAD_POSE_TOLERANCE) or np.any(q > scene.HEAD_HIGH + HEAD_POSE_TOLERANCE):
        ranges = ", ".join(f"{joint} in [{lo:.4f}, {hi:.4f}] rad ([{np.rad2deg(lo):g}, {np.rad2deg(hi):g}]°)"
                           for joint, lo, hi in zip(scene.HEAD_JOINTS, scene.HEAD_LOW, scene.HEAD_HIGH))
        raise ValueError(f"{name}={tuple(float(v) for v in q)} is outside the head's joint range: {ranges}")
    return tuple(float(v) for v in np.clip(q, scene.HEAD_LOW, scene.HEAD_HIGH))


@dataclasses.dataclass(frozen=True)
class TaskOptions:
    """Options every task has. Subclasses add theirs; ``__post_init__`` validates and normalises."""

    image_size: int = 64  # our choice: camera images are image_size² (the paper does not say)
    episode_length: int = 30  # steps per episode (fixation: our choice; touch overrides it with the paper's 100)

    def __post_init__(self):
        self._set("image_size", check_int("image_size", self.image_size, 1, MAX_IMAGE_SIZE))
        self._set("episode_length", check_int("episode_length", self.episode_length, 1))

    def _set(self, name: str, value: Any) -> None:
        object.__setattr__(self, name, value)  # frozen dataclass: normalise values once, at construction

    @classmethod
    def from_dict(cls, options: dict[str, Any], task: str) -> TaskOptions:
        valid = sorted(f.name for f in dataclasses.fields(cls))
        unknown = sorted(set(options) - set(valid))
        if unknown:
            raise ValueError(f"unknown option(s) {unknown} for task {task!r}; valid: {valid}")
        return cls(**options)

    def as_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


class ScenePhysics(Physics):
    """Physics with the scene's ids resolved once (dm_control's named indexing is slow in hot loops)."""

    @property
    def index(self) -> scene.SceneIndex:
        idx = getattr(self, "_scene_index", None)
        if idx is None:
            idx = self._scene_index = scene.SceneIndex(self.model.ptr)
        return idx


class SceneTask(base.Task):
    """Base of the tasks: a binocular head looking at the arm's workspace.

    Subclasses set ``name`` (the registry name) and ``Options`` (their option dataclass), and build
    ``scene_options`` from ``self.options``.
    """

    name: ClassVar[str] = "scene"
    Options: ClassVar[type[TaskOptions]] = TaskOptions
    scene_options: scene.SceneOptions
    n_sub_steps: int = 1

    def __init__(self, random=None, **options):
        super().__init__(random=random)
        self.options = self.validate_options(options)
        self.image_size = self.options.image_size
        self.episode_length = self.options.episode_length
        self._renderer: scene.StereoRenderer | None = None
        self._head_q = np.zeros(3)

    @classmethod
    def validate_options(cls, options: dict[str, Any]) -> TaskOptions:
        """The task's options with defaults filled in; raises ValueError on unknown or bad values."""
        return cls.Options.from_dict(options, task=cls.name)

    @classmethod
    def default_options(cls) -> dict[str, Any]:
        return cls.Options().as_dict()

    # -- physics helpers (kinematic joints) ---------------------------------------------------
    def set_head(self, physics: ScenePhysics, q: np.ndarray) -> None:
        """Head joints are set kinematically: the cameras never carry dynamics."""
        idx = physics.index
        self._head_q = np.clip(q, scene.HEAD_LOW, scene.HEAD_HIGH)
        physics.data.qpos[idx.head_qpos] = self._head_q
        physics.data.qvel[idx.head_dof] = 0.0

    # Initial gaze (our choice). "near_target": the analytic fixation of the episode's target plus
    # a uniform offset of up to GAZE_OFFSET_DEG per joint, less than the 30° half field of view, so
    # the target starts in view unless occluded (no detection, hence no reward, without it).
    # "uniform": a fixed range (degrees: tilt, pan_left, pan_right) over the target region.
    # "head_range": uniform over the head's whole joint range, wherever the target is (stage 0's
    # wide views: every view a fixation policy can reach, the target mostly out of sight).
    GAZE_OFFSET_DEG = 20.0
    GAZE_LOW_DEG = (10.0, -45.0, -45.0)
    GAZE_HIGH_DEG = (40.0, 5.0, 5.0)
    initial_gaze = "near_target"

    def initial_head(self, target: np.ndarray) -> np.ndarray:
        if self.initial_gaze == "near_target":
            offset = np.deg2rad(self.GAZE_OFFSET_DEG)
            return scene.fixation_angles(target) + self.random.uniform(-offset, offset, size=3)
        if self.initial_gaze == "head_range":
            return self.random.uniform(scene.HEAD_LOW, scene.HEAD_HIGH)
        return np.deg2rad(self.random.uniform(self.GAZE_LOW_DEG, self.GAZE_HIGH_DEG))

    @staticmethod
    def update_kinematics(physics: ScenePhysics, cameras: bool = True) -> None:
        # Positions (and cameras) only: what rendering and projections need, ~10× cheaper than mj_forward.
        mujoco.mj_kinematics(physics.model.ptr, physics.data.ptr)
        if cameras:
            mujoco.mj_camlight(physics.model.ptr, physics.data.ptr)

    def after_step(self, physics: ScenePhysics) -> None:
        qvel = physics.data.ptr.qvel
        # MuJoCo resets and warns on NaN itself (dm_control turns that into PhysicsError); this also
        # catches finite-but-exploding states that slip between warnings.
        energy = float(qvel @ qvel)
        if not (math.isfinite(energy) and energy < 1e8):
            raise control.PhysicsError("simulation diverged: non-finite or exploding joint velocities")
        # The head bodies are gravity-compensated and contact-free, so nothing moves them: their
        # kinematic pose set in before_step holds without re-pinning.
        self.update_kinematics(physics, cameras=self.needs_cameras)

    @property
    def needs_cameras(self) -> bool:
        return True

    # -- rendering and projections ------------------------------------------------------------
    def renderer(self, physics: ScenePhysics) -> scene.StereoRenderer:
        if self._renderer is None or self._renderer.renderer.model is not physics.model.ptr:
            self._renderer = scene.StereoRenderer(physics.model.ptr, self.image_size)
        return self._renderer

    def render_pair(self, physics: ScenePhysics) -> tuple[np.ndarray, np.ndarray]:
        left, right = self.renderer(physics).render(physics.data.ptr, physics.index.cameras)
        return left, right

    def close(self) -> None:
        """Release the GL renderer (the task stays usable: the next render makes a new one)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def project(self, physics: ScenePhysics, point: np.ndarray, target_geoms: np.ndarray | set
                ) -> dict[str, tuple[np.ndarray, bool]]:
        """Per camera: pixel position of ``point`` and whether it is in view and unoccluded.

        Occlusion: a ray from the camera towards the point must first hit one of ``target_geoms``.
        """
        data, model = physics.data.ptr, physics.model.ptr
        out = {}
        geom_id = np.zeros(1, dtype=np.int32)
        for name, cam in zip(scene.CAMERAS, physics.index.cameras):
            pos, mat = data.cam_xpos[cam], data.cam_xmat[cam]
            px, inside = scene.projection(pos, mat, point, self.image_size, self.image_size)
            visible = False
            if bool(inside):
                direction = point - pos
                mujoco.mj_ray(model, data, pos, direction, scene.RAY_GEOM_GROUPS, 1, -1, geom_id)
                visible = int(geom_id[0]) in target_geoms
            out[name] = (px.astype(np.float32), visible)
        return out

    # -- spec -----------------------------------------------------------------------------------
    def observations(self) -> collections.OrderedDict:
        """The specs of what ``get_observation`` returns, by (flat) name."""
        raise NotImplementedError

    def observation_spec(self, physics):
        return self.observations()

    def derived_observations(self) -> collections.OrderedDict:
        """Specs of the observations ``derive_batch`` adds over a batch of robots (default: none)."""
        return collections.OrderedDict()

    @classmethod
    def derive_batch(cls, tasks: list, observation: dict) -> None:
        """Add ``derived_observations()`` computed over all robots of a batch at once (in place).

        ``observation`` maps each name of ``observations()`` to the robots' values stacked along a
        first axis (numpy arrays). The batched env calls this after stacking; a dm_control user of a
        single robot can call it with ``[task]`` and each value wrapped in a batch of one.
        """

    def get_reward(self, physics) -> float:
        # The method's rewards are TensorDict transforms applied on top (stagewise_trl.transforms).
        return 0.0


class SceneEnvironment(control.Environment):
    """``control.Environment`` with three generic additions.

    - A task termination on the time-limit step ends the episode as terminated (discount 0):
      dm_control checks the time limit first and would report such a step as a truncation
      (discount 1), e.g. a touch on the touch task's 100th step.
    - ``flat_observation=True`` also flattens the declared observation spec (dm_control only
      flattens specs it infers from observations, and our tasks declare theirs).
    - ``close()`` releases the task's renderer.
    """

    def __init__(self, physics, task, *, flat_observation: bool = False, **kwargs):
        super().__init__(physics, task, flat_observation=flat_observation, **kwargs)
        self.flat_observation = flat_observation

    def step(self, action):
        time_step = super().step(action)
        if time_step.last() and time_step.discount == 1.0:
            discount = self.task.get_termination(self.physics)
            if discount is not None:
                time_step = time_step._replace(discount=float(discount))
        return time_step

    def observation_spec(self):
        spec = super().observation_spec()
        if not self.flat_observation:
            return spec
        size = sum(int(np.prod(s.shape)) for s in spec.values())
        # np.concatenate promotes the arrays' dtypes the same way (uint8 + bool + float32 → float32).
        dtype = np.result_type(*(s.dtype for s in spec.values()))
        return collections.OrderedDict(
            {control.FLAT_OBSERVATION_KEY: specs.Array((size,), dtype, name=control.FLAT_OBSERVATION_KEY)})

    def close(self) -> None:
        close = getattr(self.task, "close", None)
        if close is not None:
            close()
        super().close()


def make_environment(task: SceneTask, **environment_kwargs) -> SceneEnvironment:
    """A suite-style environment of ``task`` with ``task.episode_length`` steps.

    ``environment_kwargs`` go to ``control.Environment`` (as with ``dm_control.suite.load``), e.g.
    ``flat_observation=True``.
    """
    xml = scene.build_scene_xml(task.scene_options)
    physics = ScenePhysics.from_xml_string(xml)
    control_timestep = physics.timestep() * task.n_sub_steps
    # Half a step of slack: dm_control compares a float step limit with the step count.
    kwargs = dict(time_limit=(task.episode_length - 0.5) * control_timestep, n_sub_steps=task.n_sub_steps,
                  # legacy_step=False: one C call for all substeps (dm_control's legacy path loops in Python).
                  legacy_step=False)
    kwargs.update(environment_kwargs)
    return SceneEnvironment(physics, task, **kwargs)
