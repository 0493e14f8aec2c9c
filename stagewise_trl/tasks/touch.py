"""Stage 3 scene: palm-touch a blue ball on the table (paper §III-E, §IV-C).

State q = (q_camera, q_robot); action Δq_robot (7, bounded). The arm is driven by position
servos whose target is the *measured* joint angle plus the action, so a blocked arm cannot wind
up its target (DESIGN §4). The ball is a free body resting on the table: a push can roll it.
The episode ends on a palm-pad ↔ ball contact (terminated) or after ``episode_length`` steps.
"""

from __future__ import annotations

import collections

import mujoco
import numpy as np
from dm_env import specs

from stagewise_trl.tasks import scene
from stagewise_trl.tasks.common import SceneTask, flag, image, vector

PROTOCOLS = ("P1", "P2")
ACTION_BOUND_DEG = 5.0  # our choice (DESIGN §4: Δ up to ~5° a step)
CONTROL_SUBSTEPS = 10  # our choice: 0.05 s control period (10 × 5 ms)
DEFAULT_BALL_XY = (0.6, 0.1)
# Our choice: the gaze that cameras hold during touch learning when no q_fix is given; the
# pipeline replaces it with the stage-1 fixation (q_fix) on this scene.
DEFAULT_CAMERA_POSE = tuple(np.deg2rad([35.0, -10.0, -10.0]))
MAX_INITIAL_TRIES = 50


class TouchTask(SceneTask):
    n_sub_steps = CONTROL_SUBSTEPS

    def __init__(self, protocol: str = "P1", ball_xy=DEFAULT_BALL_XY, camera_pose=DEFAULT_CAMERA_POSE,
                 episode_length: int = 100, action_bound_deg: float = ACTION_BOUND_DEG,
                 p1_perturbation_deg: float = 0.0, render: bool = False, image_size: int = 64, random=None):
        super().__init__(image_size=image_size, random=random)
        if protocol not in PROTOCOLS:
            raise ValueError(f"unknown protocol {protocol!r}; valid: {PROTOCOLS}")
        self.protocol = protocol
        self.ball_xy = np.asarray(ball_xy, dtype=np.float64)
        self.camera_pose = np.asarray(camera_pose, dtype=np.float64)
        self.episode_length = episode_length
        self.action_bound = np.deg2rad(action_bound_deg)
        self.p1_perturbation = np.deg2rad(p1_perturbation_deg)
        self.render = render
        self.scene_options = scene.SceneOptions(with_table=True, with_ball=True, image_size=image_size)
        self._touch = False
        self._blocked = False
        self._other_ball_contact = False

    # -- episode --------------------------------------------------------------------------------
    def sample_initial_arm(self) -> np.ndarray:
        if self.protocol == "P1":
            q = scene.P1_DEG.copy()
            if self.p1_perturbation > 0:  # test-time perturbation, see README (P1 is deterministic)
                q = q + np.rad2deg(self.random.uniform(-self.p1_perturbation, self.p1_perturbation, size=7))
            return np.deg2rad(q)
        half = scene.P2_AMPLITUDE_DEG / 2
        return np.deg2rad(scene.HOME_DEG + self.random.uniform(-half, half))

    def initialize_episode(self, physics):
        idx = physics.index
        data = physics.data.ptr
        model = physics.model.ptr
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
        self._camera_poses = [(data.cam_xpos[c].copy(), data.cam_xmat[c].copy()) for c in idx.cameras]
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
        idx = physics.index
        data = physics.data.ptr
        touch = blocked = other_ball = False
        if data.ncon:
            g1 = data.contact.geom1[: data.ncon]
            g2 = data.contact.geom2[: data.ncon]
            robot1, robot2 = idx.is_robot_geom[g1], idx.is_robot_geom[g2]
            for a, b, ra, rb in zip(g1, g2, robot1, robot2):
                if ra == rb:
                    continue  # robot self-contact or environment-only contact
                robot_geom, other = (a, b) if ra else (b, a)
                if other == idx.ball_geom:
                    if robot_geom == idx.palm_pad:
                        touch = True
                    else:
                        other_ball = True
                        blocked = True
                elif other in idx.table_geoms:
                    blocked = True
        self._touch, self._blocked, self._other_ball_contact = touch, blocked, other_ball

    def get_termination(self, physics):
        return 0.0 if self._touch else None

    @property
    def touched(self) -> bool:
        return self._touch

    # -- observations ---------------------------------------------------------------------------
    def observations(self):
        low = np.deg2rad(-scene.ARM_RANGE_DEG)
        obs = collections.OrderedDict(
            q_camera=vector(3, scene.HEAD_LOW, scene.HEAD_HIGH),
            q_robot=vector(7, low, -low),
            palm_touch=flag(),
            blocked=flag(),
        )
        if self.render:
            obs["pixels_left"] = image(self.image_size)
            obs["pixels_right"] = image(self.image_size)
        obs["privileged"] = collections.OrderedDict(
            palm_pos=vector(3), palm_normal=vector(3), object_pos=vector(3),
            palm_facing_object=flag(), other_contact_object=flag(),
            object_fixation_q_camera=vector(3), hand_fixation_q_camera=vector(3),
            object_px_left=vector(2), object_px_right=vector(2), hand_px_left=vector(2), hand_px_right=vector(2),
        )
        return obs

    def get_observation(self, physics):
        idx = physics.index
        data = physics.data.ptr
        palm = data.site_xpos[idx.palm_site].copy()
        normal = data.site_xmat[idx.palm_site].reshape(3, 3)[:, 2].copy()
        ball = data.qpos[idx.ball_qpos:idx.ball_qpos + 3].copy()
        to_ball = ball - palm
        facing = float(normal @ to_ball) >= np.cos(np.deg2rad(45.0)) * np.linalg.norm(to_ball)
        obs = collections.OrderedDict(
            q_camera=self._head_q.astype(np.float32),
            q_robot=data.qpos[idx.arm_qpos].astype(np.float32),
            palm_touch=np.array([self._touch]),
            blocked=np.array([self._blocked]),
        )
        if self.render:
            obs["pixels_left"], obs["pixels_right"] = self.render_pair(physics)
        obs["privileged"] = collections.OrderedDict(
            palm_pos=palm.astype(np.float32), palm_normal=normal.astype(np.float32),
            object_pos=ball.astype(np.float32),
            palm_facing_object=np.array([facing]), other_contact_object=np.array([self._other_ball_contact]),
            object_fixation_q_camera=scene.fixation_angles(ball).astype(np.float32),
            hand_fixation_q_camera=scene.fixation_angles(palm).astype(np.float32),
        )
        # The head is still during touch episodes: the camera poses cached at reset stay valid.
        for name, (pos, mat) in zip(scene.CAMERAS, self._camera_poses):
            size = self.image_size
            obs["privileged"][f"object_px_{name}"] = scene.projection(pos, mat, ball, size, size)[0].astype(np.float32)
            obs["privileged"][f"hand_px_{name}"] = scene.projection(pos, mat, palm, size, size)[0].astype(np.float32)
        return obs
