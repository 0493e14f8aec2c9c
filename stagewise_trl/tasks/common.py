"""What the three tasks share: head kinematics, stereo rendering, privileged projections, specs.

Tasks are dm_control suite-style: a ``base.Task`` drives a ``mujoco.Physics``; all randomness
comes from the task's ``random`` (``np.random.RandomState``), so ``env.set_seed`` reproduces
episodes. Observations are declared once per task in ``observations()`` (name → spec), from
which both ``observation_spec`` and the TorchRL specs are built.
"""

from __future__ import annotations

import collections
import math

import mujoco
import numpy as np
from dm_control.mujoco import Physics
from dm_control.rl import control
from dm_control.suite import base
from dm_env import specs

from stagewise_trl.tasks import scene

MAX_IMAGE_SIZE = 1024  # offscreen buffers above this fail on common GL drivers


def vector(n: int, low=None, high=None, dtype=np.float32) -> specs.Array:
    if low is None:
        return specs.Array((n,), dtype)
    return specs.BoundedArray((n,), dtype, np.broadcast_to(low, (n,)).astype(dtype),
                              np.broadcast_to(high, (n,)).astype(dtype))


def flag() -> specs.Array:
    return specs.Array((1,), bool)


def image(size: int) -> specs.BoundedArray:
    return specs.BoundedArray((size, size, 3), np.uint8, 0, 255)


class ScenePhysics(Physics):
    """Physics with the scene's ids resolved once (dm_control's named indexing is slow in hot loops)."""

    @property
    def index(self) -> scene.SceneIndex:
        idx = getattr(self, "_scene_index", None)
        if idx is None:
            idx = self._scene_index = scene.SceneIndex(self.model.ptr)
        return idx


class SceneTask(base.Task):
    """Base of the three tasks: a binocular head looking at the arm's workspace."""

    scene_options: scene.SceneOptions
    episode_length: int
    n_sub_steps: int = 1

    def __init__(self, image_size: int = 64, random=None):
        super().__init__(random=random)
        self.image_size = image_size
        self._renderer: scene.StereoRenderer | None = None
        self._head_q = np.zeros(3)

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
    GAZE_OFFSET_DEG = 20.0
    GAZE_LOW_DEG = (10.0, -45.0, -45.0)
    GAZE_HIGH_DEG = (40.0, 5.0, 5.0)
    initial_gaze = "near_target"

    def initial_head(self, target: np.ndarray) -> np.ndarray:
        if self.initial_gaze == "near_target":
            offset = np.deg2rad(self.GAZE_OFFSET_DEG)
            return scene.fixation_angles(target) + self.random.uniform(-offset, offset, size=3)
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
        """The task's observation specs (also the TorchRL env's observation spec)."""
        raise NotImplementedError

    def observation_spec(self, physics):
        return self.observations()

    @classmethod
    def derive_batch(cls, tasks: list, observation: dict) -> None:
        """Add observations computed over all robots of a batch at once (numpy arrays, in place).

        The batched env calls this after stacking the per-robot observations; keys it adds must be
        declared in ``observations()``. Default: nothing to add.
        """

    def get_reward(self, physics) -> float:
        # The method's rewards are TensorDict transforms applied on top (stagewise_trl.transforms).
        return 0.0


def make_environment(task: SceneTask) -> control.Environment:
    """A suite-style ``control.Environment`` of ``task`` with ``task.episode_length`` steps."""
    xml = scene.build_scene_xml(task.scene_options)
    physics = ScenePhysics.from_xml_string(xml)
    control_timestep = physics.timestep() * task.n_sub_steps
    # Half a step of slack: dm_control compares a float step limit with the step count.
    time_limit = (task.episode_length - 0.5) * control_timestep
    # legacy_step=False: one C call for all substeps (dm_control's legacy path loops in Python).
    return control.Environment(physics, task, time_limit=time_limit, n_sub_steps=task.n_sub_steps,
                               legacy_step=False)
