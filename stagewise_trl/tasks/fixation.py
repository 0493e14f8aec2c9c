"""Stage 1 and stage 2 scenes: the head moves, nothing else does.

Both tasks share the MDP of the paper (§III-C/D): state (I_left, I_right, q_camera), action
Δq_camera. Arm, fingers and object are placed kinematically at the start of an episode; the
physics is still stepped (one 5 ms step per control step, which costs ~15 µs) so the tasks stay
ordinary dm_control tasks.
"""

from __future__ import annotations

import collections
import colorsys

import numpy as np
from dm_env import specs

from stagewise_trl.tasks import scene
from stagewise_trl.tasks.common import SceneTask, flag, image, vector

# Our choice: at most ≈5.7° per step per head joint, so a fixation takes a few to ~15 steps.
CAMERA_ACTION_BOUND = 0.1


GAZES = ("near_target", "uniform")


class _FixationTask(SceneTask):
    def __init__(self, image_size=64, episode_length=30, action_bound=CAMERA_ACTION_BOUND,
                 initial_gaze="near_target", random=None):
        super().__init__(image_size=image_size, random=random)
        if initial_gaze not in GAZES:
            raise ValueError(f"unknown initial_gaze {initial_gaze!r}; valid: {GAZES}")
        self.initial_gaze = initial_gaze
        self.episode_length = episode_length
        self.action_bound = action_bound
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
    def _privileged_target(prefix: str):
        return collections.OrderedDict(**{
            f"{prefix}_px_left": vector(2), f"{prefix}_px_right": vector(2),
            f"{prefix}_visible_left": flag(), f"{prefix}_visible_right": flag(),
            f"{prefix}_fixation_q_camera": vector(3),
        })

    def _target_privileged(self, physics, prefix: str, point: np.ndarray, target_geoms) -> dict:
        proj = self.project(physics, point, target_geoms)
        return {
            f"{prefix}_px_left": proj["left"][0], f"{prefix}_px_right": proj["right"][0],
            f"{prefix}_visible_left": np.array([proj["left"][1]]),
            f"{prefix}_visible_right": np.array([proj["right"][1]]),
            f"{prefix}_fixation_q_camera": scene.fixation_angles(point).astype(np.float32),
        }


class ObjectFixationTask(_FixationTask):
    """A random object (shape, size, colour) at a random place above the table; random gaze."""

    def __init__(self, image_size=64, episode_length=30, action_bound=CAMERA_ACTION_BOUND,
                 initial_gaze="near_target", with_object=True, random=None):
        super().__init__(image_size=image_size, episode_length=episode_length, action_bound=action_bound,
                         initial_gaze=initial_gaze, random=random)
        self.with_object = with_object
        self.scene_options = scene.SceneOptions(with_table=True, with_fixation_objects=True,
                                                image_size=image_size)
        self._shape = None
        self._object_pos = scene.PARK_POS.copy()

    def initialize_episode(self, physics):
        idx = physics.index
        model, data = physics.model.ptr, physics.data.ptr
        for shape in scene.OBJECT_SHAPES:
            data.mocap_pos[idx.object_mocap[shape]] = scene.PARK_POS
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
        self._shape = None
        self._object_pos = scene.PARK_POS.copy()
        if self.with_object:
            self._shape = shape
            geom = idx.object_geom[shape]
            model.geom_size[geom] = size
            model.geom_rgba[geom][:3] = rgb
            self._object_pos = position
            data.mocap_pos[idx.object_mocap[shape]] = position
            data.mocap_quat[idx.object_mocap[shape]] = [np.cos(angle / 2), 0, 0, np.sin(angle / 2)]
        self.place_arm(physics, self._arm_q)
        self.set_head(physics, self.initial_head(position))
        self.update_kinematics(physics)
        super().initialize_episode(physics)

    def observations(self):
        obs = self._common_observations()
        privileged = self._privileged_target("object")
        privileged["object_pos"] = vector(3)
        obs["privileged"] = privileged
        return obs

    def get_observation(self, physics):
        left, right = self.render_pair(physics)
        if self._shape is not None:
            privileged = self._target_privileged(physics, "object", self._object_pos,
                                                 {physics.index.object_geom[self._shape]})
        else:
            privileged = self._target_privileged(physics, "object", self._object_pos, set())
        privileged["object_pos"] = self._object_pos.astype(np.float32)
        return collections.OrderedDict(pixels_left=left, pixels_right=right,
                                       q_camera=self._head_q.astype(np.float32), privileged=privileged)


class HandFixationTask(_FixationTask):
    """No table, no object; a random still arm pose per episode; images around a finger move.

    Each observation carries the images with the fingers open (``pixels_left``/``pixels_right``,
    the policy's input) and the same view after the pre-defined move to closed fingers
    (``pixels_left_after``/``pixels_right_after``), from which the hand is found by differencing.
    """

    # "uniform" gaze range: the hand hovers about the head's height, to its right (our choice).
    GAZE_LOW_DEG = (-30.0, -50.0, -50.0)
    GAZE_HIGH_DEG = (30.0, 0.0, 0.0)

    def __init__(self, image_size=64, episode_length=30, action_bound=CAMERA_ACTION_BOUND,
                 initial_gaze="near_target", random=None):
        super().__init__(image_size=image_size, episode_length=episode_length, action_bound=action_bound,
                         initial_gaze=initial_gaze, random=random)
        self.scene_options = scene.SceneOptions(with_table=False, image_size=image_size)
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
        privileged = self._privileged_target("hand")
        privileged["palm_pos"] = vector(3)
        obs["privileged"] = privileged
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
        privileged = self._target_privileged(physics, "hand", palm, self._hand_geoms)
        privileged["palm_pos"] = palm.astype(np.float32)
        return collections.OrderedDict(
            pixels_left=left, pixels_right=right, q_camera=self._head_q.astype(np.float32),
            pixels_left_after=left_after, pixels_right_after=right_after,
            q_robot=physics.data.qpos[idx.arm_qpos].astype(np.float32), privileged=privileged)
