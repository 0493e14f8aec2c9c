"""The touch task for a batch of robots at the physics limit: one MuJoCo call steps them all.

``VectorTouchEnv`` is ``make_env("touch", num_envs=N, vectorized=True)``. It gives the
observations and episodes of ``DMControlBatchEnv`` over N ``TouchTask`` environments (the task's
definition) for the same seed and actions, bit for bit (tests/test_vector_touch.py), but steps the
robots as the N simulations of one ``mujoco.batch.Batch`` (MuJoCo ≥ 4.0) instead of N dm_control
environments:

- **Stepping.** One ``MjModel``, one persistent ``MjData`` per robot inside the batch (C, GIL
  released, ``num_threads`` threads, 1 by default). A step writes every robot's servo target
  (measured q + clipped Δq, clipped to the joint range) into the batch's state rows, then
  ``Batch.step(nstep=10, stage=mjSTAGE_VEL)``: the same ``mj_step`` calls as dm_control's
  ``physics.step`` (bit-identical, whatever the thread count), plus positions at the new state
  for the observations, which the batch's next step reuses (no extra cost). ``mujoco.rollout``
  was the other candidate: it takes per-substep controls, N states and ``nstep``, but it returns
  only states (no contacts, no kinematics) and restarts the solver's warm start at every call, so
  its trajectories drift from ``mj_step``'s.
- **Contacts.** ``data.contact`` lives in MuJoCo's arena, which a batch cannot copy out. The model
  gets three contact sensors instead (``SENSORS_XML``, appended to the scene's MJCF here; sensors
  do not change the dynamics): palm_pad ↔ ball (count and normal), arm subtree ↔ ball (count),
  arm subtree ↔ table (count). Asking for the contact force makes them acceleration-stage sensors,
  so after a step they report the contacts of the last substep, which is what the task reads from
  ``data.contact``; the flags follow in numpy over the batch.
- **Everything else** (observations, privileged values, the projections of ``derive_batch``,
  time limits, partial resets, MuJoCo instabilities as truncations with a ``SimulationWarning``)
  is numpy over the batch, with the task's own formulas (``TouchTask.facing``, ``strict_normal``,
  ``scene.projection``...). Initial poses are drawn by each robot's ``TouchTask``
  (``sample_initial_arm``, its own ``random``), redrawn while in contact, as the task does.

Not vectorised: ``render=True`` (touch learning needs no images; use ``vectorized=False``).
"""

from __future__ import annotations

import importlib

import mujoco
import numpy as np
import torch
from tensordict import TensorDictBase

from stagewise_trl.checks import check_int
from stagewise_trl.tasks import scene
from stagewise_trl.tasks.env import BatchEnvBase
from stagewise_trl.tasks.touch import COS_STRICT, EVENT_FLAGS, MAX_INITIAL_TRIES, TouchTask, derive_geometry

# Our choice: at most this many palm_pad ↔ ball contacts are read per step. MuJoCo's sphere–box
# collider makes one, so the flags equal the task's, which reads them all.
PAD_CONTACTS = 4
SENSORS_XML = f"""
  <sensor>
    <contact name="vt_pad_ball" geom1="palm_pad" geom2="ball_geom" data="found force normal" num="{PAD_CONTACTS}"/>
    <contact name="vt_arm_ball" subtree1="link1" geom2="ball_geom" data="found force"/>
    <contact name="vt_arm_table" subtree1="link1" body2="table" data="found force"/>
  </sensor>
"""
ENERGY_LIMIT = 1e8  # as SceneTask.after_step: qvel·qvel above this (or not finite) is a divergence
_WARNING_NAMES = list(mujoco.mjtWarning.__members__)  # as dm_control names them in PhysicsError
_STAGE_NONE = int(mujoco.mjtStage.mjSTAGE_NONE)
_STAGE_VEL = int(mujoco.mjtStage.mjSTAGE_VEL)
_STAGE_ACC = int(mujoco.mjtStage.mjSTAGE_ACC)


def _mujoco_batch():
    """``mujoco.batch`` (MuJoCo ≥ 4.0), imported on first use so that older MuJoCo still imports the package."""
    try:
        return importlib.import_module("mujoco.batch")
    except ImportError as err:
        raise ImportError(f"vectorized=True needs MuJoCo ≥ 4.0 (mujoco.batch); installed: {mujoco.__version__}. "
                          "Use vectorized=False, or install the versions in constraints.txt") from err


def vector_model_xml(task: TouchTask) -> str:
    """The task's scene MJCF with the contact sensors of the vectorised path."""
    xml = scene.build_scene_xml(task.scene_options)
    end = xml.rindex("</mujoco>")
    return xml[:end] + SENSORS_XML + xml[end:]


def _slice_or_index(index: np.ndarray) -> slice | np.ndarray:
    """A basic slice for consecutive indices (a view, cheaper than fancy indexing), else the indices."""
    index = np.asarray(index)
    if index.size and np.array_equal(index, np.arange(index[0], index[0] + index.size)):
        return slice(int(index[0]), int(index[0]) + index.size)
    return index


class VectorTouchEnv(BatchEnvBase):
    """``num_envs`` robots of the touch task in one ``mujoco.batch.Batch`` (see the module docstring).

    ``options`` are the touch task's (``TouchOptions``). Robot ``i``'s ``TouchTask`` (``tasks[i]``)
    holds its options and its random stream (seeded ``seed + i``). ``batch`` is the MuJoCo batch
    (``batch.bind("qpos")`` etc. are live ``(num_envs, ...)`` views of the robots' states).
    """

    _trusted_output = True  # outputs are built here from fixed-shape arrays: skip TensorDict's checks

    def __init__(self, num_envs: int = 1, seed: int | None = None, device: str | torch.device = "cpu",
                 num_threads: int = 1, **options):
        options = TouchTask.validate_options(options).as_dict()
        if options["render"]:
            raise ValueError("render=True is not vectorised (touch learning needs no images); "
                             "use vectorized=False for images")
        num_threads = check_int("num_threads", num_threads, 1)
        super().__init__(num_envs=num_envs, device=device)
        n = self.num_envs
        self._tasks = [TouchTask(random=np.random.RandomState(None if seed is None else seed + i), **options)
                       for i in range(n)]
        task = self._tasks[0]
        self.model = mujoco.MjModel.from_xml_string(vector_model_xml(task))
        self._mj_batch = _mujoco_batch()
        self.batch = self._mj_batch.Batch(self.model, n, nthread=min(num_threads, n), persistent=True)
        idx = self.index = scene.SceneIndex(self.model)
        self._arm_q = _slice_or_index(idx.arm_qpos)
        self._arm_act = _slice_or_index(idx.arm_act)
        self._ball = slice(int(idx.ball_qpos), int(idx.ball_qpos) + 3)
        adr = {mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_SENSOR, s): int(self.model.sensor_adr[s])
               for s in range(self.model.nsensor)}
        self._pad = adr["vt_pad_ball"]  # PAD_CONTACTS slots of (found, force 3, normal 3)
        self._arm_ball, self._arm_table = adr["vt_arm_ball"], adr["vt_arm_table"]  # found, force 3
        self._bound = task.action_bound
        self._episode_length = task.episode_length
        self._substeps = task.n_sub_steps

        b = self.batch
        self._qpos, self._qvel, self._ctrl = b.bind("qpos"), b.bind("qvel"), b.bind("ctrl")
        self._site_xpos, self._site_xmat = b.bind("site_xpos"), b.bind("site_xmat")
        self._sensordata = b.bind("sensordata")
        self._cam_xpos, self._cam_xmat = b.bind("cam_xpos"), b.bind("cam_xmat")
        self._warnings = b.warning[..., 1]  # (num_envs, mjNWARNING) counters (mjWarningStat.number)
        # Live views of what the observations read (the batch writes its outputs in place).
        self._palm_xpos = self._site_xpos[:, idx.palm_site]
        self._palm_xmat = self._site_xmat[:, idx.palm_site]
        self._palm_z = self._palm_xmat[:, 2::3]  # the palm frame's z axis: the pad's outward normal
        self._arm_qpos = self._qpos[:, self._arm_q]
        self._ball_qpos = self._qpos[:, self._ball]

        self._init_specs({**task.observations(), **task.derived_observations()}, task.action_spec(None))
        # Per robot: the head pose and camera poses of its episode (the head holds still in touch episodes).
        self._head_q32 = np.zeros((n, 3), dtype=np.float32)
        self._cam_pos = np.zeros((len(scene.CAMERAS), n, 3))
        self._cam_mat = np.zeros((len(scene.CAMERAS), n, 9))
        self._steps = np.zeros(n, dtype=np.int64)
        self._event_key = EVENT_FLAGS[task.touch_event]
        # touch_event="push": each robot's ball start and whether the palm pad touched the ball last (as TouchTask)
        self._push_distance, self._push_direction = task.push_distance, task.push_direction
        self._ball_start = np.zeros((n, 2))
        self._last_palm = np.zeros(n, dtype=bool)
        self._obs: dict[str, np.ndarray] | None = None  # last observation of every robot (flat names)
        # As DMControlBatchEnv's robots without a last observation: reset by the next reset call
        # whatever its "_reset" mask (at construction, and after set_seed until stepped).
        self._stale = np.ones(n, dtype=bool)
        # Started anew instead of stepped by the next step: never reset yet, the episode ended, or
        # the physics failed (as a dm_control environment on the step after LAST).
        self._needs_reset = np.ones(n, dtype=bool)

    @property
    def tasks(self) -> list[TouchTask]:
        return list(self._tasks)

    # -- physics ----------------------------------------------------------------------------------
    def _contacts(self) -> tuple[np.ndarray, ...]:
        """(palm_touch, palm_touch_strict, blocked, other_contact_object) of every robot, from the sensors."""
        data = self._sensordata
        pad = data[:, self._pad]  # number of palm_pad ↔ ball contacts
        touch = pad > 0
        other = data[:, self._arm_ball] > pad
        blocked = other | (data[:, self._arm_table] > 0)
        strict = np.zeros_like(touch)
        if touch.any():  # elementwise on the touching rows: the same bits as over the whole batch
            rows = np.flatnonzero(touch)
            slots = data[rows, self._pad:self._pad + 7 * PAD_CONTACTS].reshape(-1, PAD_CONTACTS, 7)
            normal = slots[:, :, 4:7]  # pad → ball (the sensor's direction: geom1 → geom2)
            z = self._palm_xmat[rows]
            dot = normal[..., 0] * z[:, None, 2] + normal[..., 1] * z[:, None, 5] + normal[..., 2] * z[:, None, 8]
            filled = np.arange(PAD_CONTACTS) < pad[rows, None]
            strict[rows] = (filled & (dot >= COS_STRICT)).any(axis=1)
        return touch, strict, blocked, other

    def _reset_robots(self, ids: np.ndarray) -> None:
        """New episodes for robots ``ids`` (sorted), as ``TouchTask.initialize_episode`` after dm_control's reset."""
        b, idx = self.batch, self.index
        qpos, qvel, ctrl = self._qpos, self._qvel, self._ctrl
        b.reset(ids, stage=_STAGE_NONE)  # mj_resetData; the state rows are then written below
        # As TouchTask._reset_state, for all robots at once (the draws stay per robot, from its own stream).
        tasks = [self._tasks[i] for i in ids.tolist()]
        for task in tasks:  # TouchTask.initialize_episode draws its ball before its arm
            task.draw_ball()
        heads = np.stack([np.clip(t.camera_pose, scene.HEAD_LOW, scene.HEAD_HIGH) for t in tasks])  # SceneTask.set_head
        balls = np.stack([[t.ball_xy[0], t.ball_xy[1], scene.TABLE_HEIGHT + scene.BALL_RADIUS] for t in tasks])
        rows = ids[:, None]
        qvel[ids] = 0.0
        qpos[rows, idx.finger_qpos] = scene.FINGER_OPEN
        ctrl[rows, idx.finger_act] = scene.FINGER_OPEN
        qpos[ids, self._ball] = balls
        qpos[ids, idx.ball_qpos + 3:idx.ball_qpos + 7] = [1.0, 0.0, 0.0, 0.0]
        qpos[rows, idx.head_qpos] = heads
        pending = ids
        for _ in range(MAX_INITIAL_TRIES):
            q = np.stack([self._tasks[i].sample_initial_arm() for i in pending.tolist()])
            qpos[pending[:, None], idx.arm_qpos] = q
            ctrl[pending[:, None], idx.arm_act] = q
            b.forward(pending, stage=_STAGE_ACC)  # mj_forward: contacts (acceleration-stage sensors) of the pose
            touch, _, blocked, _ = self._contacts()
            # Redraw poses that start in contact with the table or ball (P2 can draw such poses).
            pending = pending[touch[pending] | blocked[pending]]
            if not pending.size:
                break
        else:
            raise RuntimeError(f"no contact-free initial pose in {MAX_INITIAL_TRIES} draws ({self._tasks[0].protocol})")
        self._head_q32[ids] = heads.astype(np.float32)
        for c, cam in enumerate(idx.cameras):
            self._cam_pos[c, ids] = self._cam_xpos[ids, cam]
            self._cam_mat[c, ids] = self._cam_xmat[ids, cam]
        for k, (i, task) in enumerate(zip(ids.tolist(), tasks)):  # the task's own view, as after initialize_episode
            task._head_q = heads[k]
            task._head_q32 = self._head_q32[i].copy()
            task._camera_poses = [(self._cam_pos[c, i].copy(), self._cam_mat[c, i].copy())
                                  for c in range(len(idx.cameras))]
        self._steps[ids] = 0
        self._ball_start[ids] = balls[:, :2]
        self._last_palm[ids] = False
        self._needs_reset[ids] = False
        self._stale[ids] = False

    def _step_robots(self, ids: np.ndarray | None, actions: np.ndarray) -> dict[int, str]:
        """One control step of robots ``ids`` (None: all); returns the robots whose physics failed, with why."""
        sel = slice(None) if ids is None else ids
        qpos, ctrl, warnings = self._qpos, self._ctrl, self._warnings
        idx = self.index
        # As TouchTask.before_step: servo target = measured q + Δq (clipped again), within the joint range.
        target = qpos[sel, self._arm_q] + np.clip(actions[sel], -self._bound, self._bound)
        ctrl[sel, self._arm_act] = np.minimum(np.maximum(target, idx.arm_low), idx.arm_high)
        before = warnings[sel].copy()
        failed: dict[int, str] = {}
        try:
            self.batch.step(ids, nstep=self._substeps, stage=_STAGE_VEL)
        except self._mj_batch.SimulationError as err:  # MuJoCo raised an error: those robots kept their state
            failed.update({int(i): f"MuJoCo error: {self.batch.error(int(i))}" for i in err.ids})
        # dm_control's physics.step raises PhysicsError when a warning counter rose (MuJoCo's own
        # instability handling); SceneTask.after_step when qvel·qvel is not finite or ≥ 1e8.
        risen = warnings[sel] > before
        qvel = self._qvel[sel]
        energy = np.einsum("ij,ij->i", qvel, qvel)
        bad = risen.any(axis=1) | ~(energy < ENERGY_LIMIT)  # NaN compares False: diverged too
        if bad.any():
            robots = np.arange(self.num_envs)[sel]
            for k in np.flatnonzero(bad).tolist():
                i = int(robots[k])
                if i in failed:
                    continue
                if risen[k].any():
                    names = ", ".join(np.compress(risen[k], _WARNING_NAMES))
                    failed[i] = f"Physics state is invalid. Warning(s) raised: {names}"
                else:
                    failed[i] = "simulation diverged: non-finite or exploding joint velocities"
        return failed

    # -- observations -----------------------------------------------------------------------------
    def _observe(self) -> dict[str, np.ndarray]:
        """Fresh observation arrays of every robot at its current state (flat names), derived values included."""
        palm = self._palm_xpos.astype(np.float32)
        normal = self._palm_z.astype(np.float32)
        ball = self._ball_qpos.astype(np.float32)
        touch, strict, blocked, other = self._contacts()
        contact = touch | other  # a ball contact decides who touched it last (TouchTask._update_contacts)
        self._last_palm = np.where(contact, touch & ~other, self._last_palm)
        u, start = self._push_direction, self._ball_start
        displacement = (self._ball_qpos[:, 0] - start[:, 0]) * u[0] + (self._ball_qpos[:, 1] - start[:, 1]) * u[1]
        obs = {
            "q_camera": self._head_q32.copy(),
            "q_robot": self._arm_qpos.astype(np.float32),
            "palm_touch": touch[:, None],
            "palm_touch_strict": strict[:, None],
            "ball_pushed": (self._last_palm & (displacement >= self._push_distance))[:, None],
            "blocked": blocked[:, None],
            "privileged/palm_pos": palm,
            "privileged/palm_normal": normal,
            "privileged/object_pos": ball,
            "privileged/palm_facing_object": TouchTask.facing(normal, ball - palm)[:, None],
            "privileged/other_contact_object": other[:, None],
            "privileged/ball_displacement": displacement.astype(np.float32)[:, None],
        }
        derive_geometry(obs, self._cam_pos, self._cam_mat, self._tasks[0].image_size)  # as TouchTask.derive_batch
        return obs

    def _keep(self, obs: dict[str, np.ndarray], keep: np.ndarray | None) -> dict[str, np.ndarray]:
        """``obs`` with the rows of robots ``keep`` (a mask, or None) replaced by their last observation.

        Returns copies for the caller; the arrays kept here are never handed out (no aliasing).
        """
        if keep is not None and self._obs is not None and keep.any():
            for key, value in obs.items():
                value[keep] = self._obs[key][keep]
        self._obs = obs
        return {k: v.copy() for k, v in obs.items()}

    # -- TorchRL hooks ----------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = self._reset_mask(tensordict)
        todo = np.ones(self.num_envs, dtype=bool) if mask is None else (mask.astype(bool) | self._stale)
        ids = np.flatnonzero(todo).astype(np.int32)
        if ids.size:
            self._reset_robots(ids)
        return self._output(self._keep(self._observe(), ~todo))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = self._validate_action(tensordict)
        # A robot whose episode ended (or whose physics failed) starts a new one instead of stepping,
        # as a dm_control environment does on the step after LAST.
        resetting = self._needs_reset.copy()
        stepping = ~resetting
        ids = None
        if resetting.any():
            self._reset_robots(np.flatnonzero(resetting).astype(np.int32))
            ids = np.flatnonzero(stepping).astype(np.int32)
        failures = self._step_robots(ids, actions) if ids is None or ids.size else {}
        failed = None
        if failures:
            failed = np.zeros(self.num_envs, dtype=bool)
            for i, why in sorted(failures.items()):
                self._warn_instability(i, why)
                failed[i] = True
            stepping &= ~failed
        obs = self._keep(self._observe(), failed)
        self._stale &= ~stepping  # a stepped robot has a last observation again (failed ones keep theirs)
        self._steps += stepping
        touched = obs[self._event_key][:, 0]
        # A touch on the time-limit step is terminated, as SceneEnvironment has it.
        terminated = stepping & touched
        truncated = stepping & ~touched & (self._steps >= self._episode_length)
        if failed is not None:
            truncated |= failed
        self._needs_reset = terminated | truncated  # the others were reset or stepped on
        rewards = np.zeros((self.num_envs, 1), dtype=np.float32)
        return self._output(obs, rewards, terminated[:, None], truncated[:, None])

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            return
        for i, task in enumerate(self._tasks):
            task.random.seed(seed + i)  # in place: the same stream as a new RandomState(seed + i)
        self._stale[:] = True  # the running episodes go on until the next reset, as DMControlBatchEnv's

    def close(self, *, raise_if_closed: bool = True) -> None:
        self.batch = None
        super().close(raise_if_closed=raise_if_closed)


__all__ = ["VectorTouchEnv", "SENSORS_XML", "vector_model_xml"]
