"""The robot scene, assembled as MJCF in Python, and the geometry every task shares.

World frame: x forward from the arm base, y to the arm's left, z up; metres and radians.
The arm base sits on a pedestal at the back edge of the table (x = 0); the binocular head stands
behind-left of it. Everything here is physics and rendering only: no reward of the method.
"""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np

from stagewise_trl.tasks import gl

TABLE_HEIGHT = 0.75  # top surface, m (our choice: a standard table)
TABLE_X = (0.15, 0.95)
TABLE_Y = (-0.5, 0.5)
BALL_RADIUS = 0.045  # m; ≈ 6 px across at 64×64 from the head (our choice: large enough to detect)
BALL_RGBA = (0.1, 0.25, 0.95, 1.0)  # the paper's blue ball
# Our choice: inside the region where the palm reaches the ball from above (common.check_ball_xy).
DEFAULT_BALL_XY = (0.6, 0.1)

ARM_JOINTS = tuple(f"arm_j{i}" for i in range(1, 8))
ARM_RANGE_DEG = np.array([170, 120, 170, 120, 170, 120, 175], dtype=np.float64)  # KUKA iiwa's joint limits
# Home pose (our choice): the hand points straight down above the table centre line
# (j2 + j4 + j6 = 180°); j4 = j6 = 70° leaves room for the paper's ±amplitude/2 inside the limits.
HOME_DEG = np.array([0.0, 40.0, 0.0, 70.0, 0.0, 70.0, 0.0])
# P1 (our choice): one well-oriented pose, palm facing down ≈ 0.15 m above the ball's height.
P1_DEG = np.array([0.0, 52.0, 0.0, 72.0, 0.0, 56.0, 0.0])
# Paper §IV-D: amplitudes of the uniform initial-joint distributions, base → wrist (degrees).
# We read "amplitude" as the full width of the interval: q ~ U(home - a/2, home + a/2).
HAND_FIXATION_AMPLITUDE_DEG = np.array([11.0, 46.0, 69.0, 92.0, 92.0, 86.0, 0.0])
P2_AMPLITUDE_DEG = np.array([11.0, 46.0, 69.0, 92.0, 92.0, 86.0, 11.0])

FINGERS = ("finger_a", "finger_b", "finger_c")
FINGER_OPEN = 0.0
FINGER_CLOSED = np.pi / 2  # the pre-defined finger move: open (0°) ↔ closed (90°)

HEAD_POS = np.array([-0.10, 0.30, TABLE_HEIGHT + 0.50])  # behind-left of the arm, seeing its workspace (our choice)
CAMERA_BASELINE = 0.10
CAMERA_FOVY_DEG = 60.0
HEAD_JOINTS = ("head_tilt", "head_pan_left", "head_pan_right")
# tilt > 0 looks down; pan > 0 turns left (towards +y).
HEAD_LOW = np.deg2rad([-60.0, -60.0, -60.0])
HEAD_HIGH = np.deg2rad([80.0, 60.0, 60.0])
CAMERAS = ("left", "right")
# The head's own geoms sit in this group so visibility rays cast from the cameras skip them.
HEAD_GEOM_GROUP = 2
RAY_GEOM_GROUPS = np.array([int(g != HEAD_GEOM_GROUP) for g in range(6)], dtype=np.uint8)

# Object fixation: the shapes a "random object" can take (one mocap body each).
OBJECT_SHAPES = ("sphere", "box", "capsule", "cylinder", "ellipsoid")
PARK_POS = np.array([0.0, 0.0, -5.0])  # unused shapes wait under the floor, out of every view
# ... and in a geom group the head cameras do not draw (MuJoCo draws groups 0-2 by default): the same images,
# four draws fewer per render (llvmpipe pays ≈ 50-80 µs per geom at 64×64). Rays still see every group but 2.
PARKED_GEOM_GROUP = 5

# (body, offset along the parent's z, joint axis, capsule (length, radius) or None for a twist link).
# Twist joints share their location with the preceding bend joint, as on an iiwa; kinematically
# equivalent to mid-link twists, with one long capsule per segment (≈ 1k faces for the whole arm).
ARM_LINKS = (
    ("link1", 0.00, "0 0 1", (0.36, 0.060)),  # base column up to the shoulder
    ("link2", 0.36, "0 1 0", (0.42, 0.055)),  # upper arm
    ("link3", 0.00, "0 0 1", None),
    ("link4", 0.42, "0 1 0", (0.40, 0.050)),  # forearm
    ("link5", 0.00, "0 0 1", None),
    ("link6", 0.40, "0 1 0", (0.08, 0.040)),  # flange
    ("link7", 0.00, "0 0 1", None),
)


@dataclasses.dataclass(frozen=True)
class SceneOptions:
    with_table: bool = True
    with_ball: bool = False  # the free blue ball of the touch task
    with_fixation_objects: bool = False  # mocap objects for object fixation
    image_size: int = 64


def _arm_xml() -> str:
    """Seven hinges, capsule links (~1k faces in all), a palm with a pad and three fingers."""
    parts: list[str] = []
    close: list[str] = []
    for i, (name, offset, axis, capsule) in enumerate(ARM_LINKS):
        parts.append(f'<body name="{name}" pos="0 0 {offset}" gravcomp="1">')
        parts.append(f'<joint name="{ARM_JOINTS[i]}" axis="{axis}" range="{-ARM_RANGE_DEG[i]} {ARM_RANGE_DEG[i]}" '
                     f'damping="2" armature="0.05"/>')
        if capsule is None:
            parts.append('<inertial pos="0 0 0" mass="0.4" diaginertia="0.0005 0.0005 0.0005"/>')
        else:
            length, radius = capsule
            # Leave the joint point free so neighbouring segments only meet through excluded pairs.
            start, end = radius + 0.015, length - radius - 0.015
            if end - start < 0.01:  # the short flange: one capsule ending where the palm begins
                start, end = 0.0, length - radius
            parts.append(f'<geom name="{name}_geom" type="capsule" fromto="0 0 {start:.4f} 0 0 {end:.4f}" '
                         f'size="{radius}" class="arm"/>')
        close.append("</body>")
    # Flange tip at z = 0.08 in link7's frame (link6 carries the 0.08 flange).
    hand = f"""
<body name="palm" pos="0 0 0.10" gravcomp="1">
  <!-- flange capsule ends 0.08 beyond the wrist; the palm box spans 0.08-0.12 -->
  <geom name="palm_geom" type="box" size="0.05 0.05 0.02" class="hand"/>
  <geom name="palm_pad" type="box" pos="0 0 0.023" size="0.045 0.045 0.004" rgba="0.9 0.15 0.1 1"
        class="hand"/>
  <site name="palm_centre" pos="0 0 0.027" size="0.005"/>
  {_finger_xml("finger_a", 0.0)}
  {_finger_xml("finger_b", 120.0)}
  {_finger_xml("finger_c", 240.0)}
</body>"""
    return "\n".join(parts) + hand + "\n".join(close)


def _finger_xml(name: str, angle_deg: float) -> str:
    # A finger lies flat and radial when open (0°) and points along the approach axis when closed
    # (90°), like a Barrett finger, so the open hand leaves the palm pad free to touch.
    a = np.deg2rad(angle_deg)
    x, y = 0.05 * np.cos(a), 0.05 * np.sin(a)
    return f"""
  <body name="{name}" pos="{x:.4f} {y:.4f} 0.02" euler="0 0 {angle_deg}" gravcomp="1">
    <joint name="{name}_joint" axis="0 -1 0" range="0 90" damping="0.05" armature="0.001"/>
    <geom name="{name}_geom" type="capsule" fromto="0 0 0 0.06 0 0" size="0.011" class="finger"/>
  </body>"""


def _head_xml() -> str:
    half = CAMERA_BASELINE / 2
    lo, hi = np.rad2deg(HEAD_LOW), np.rad2deg(HEAD_HIGH)
    cams = []
    for side, dy, joint, k in (("left", half, "head_pan_left", 1), ("right", -half, "head_pan_right", 2)):
        # MuJoCo cameras look along their -z with +y up; xyaxes points the camera along +x.
        cams.append(f"""
    <body name="cam_{side}_body" pos="0 {dy} 0" gravcomp="1">
      <joint name="{joint}" axis="0 0 1" range="{lo[k]} {hi[k]}"/>
      <geom name="cam_{side}_geom" type="box" size="0.02 0.02 0.02" rgba="0.2 0.2 0.2 1" contype="0"
            conaffinity="0" mass="0.05" group="{HEAD_GEOM_GROUP}"/>
      <camera name="{side}" pos="0.021 0 0" xyaxes="0 -1 0 0 0 1" fovy="{CAMERA_FOVY_DEG}"/>
    </body>""")
    return f"""
  <body name="head" pos="{HEAD_POS[0]} {HEAD_POS[1]} {HEAD_POS[2]}" gravcomp="1">
    <joint name="head_tilt" axis="0 1 0" range="{lo[0]} {hi[0]}"/>
    <geom name="head_geom" type="box" size="0.02 0.07 0.015" rgba="0.3 0.3 0.3 1" contype="0" conaffinity="0"
          mass="0.1" group="{HEAD_GEOM_GROUP}"/>
    {"".join(cams)}
  </body>"""


def _fixation_objects_xml() -> str:
    out = []
    for shape in OBJECT_SHAPES:
        size = {"sphere": "0.04", "box": "0.04 0.04 0.04", "capsule": "0.03 0.03",
                "cylinder": "0.04 0.03", "ellipsoid": "0.05 0.04 0.03"}[shape]
        out.append(f"""
  <body name="object_{shape}" mocap="true" pos="{PARK_POS[0]} {PARK_POS[1]} {PARK_POS[2]}">
    <geom name="object_{shape}_geom" type="{shape}" size="{size}" rgba="1 0 0 1" contype="0" conaffinity="0"
          group="{PARKED_GEOM_GROUP}"/>
  </body>""")
    return "".join(out)


def build_scene_xml(options: SceneOptions) -> str:
    """MJCF of the scene; the offscreen buffer is sized to fit two images side by side."""
    size = options.image_size
    table = ""
    if options.with_table:
        cx, cy = np.mean(TABLE_X), np.mean(TABLE_Y)
        hx, hy = (TABLE_X[1] - TABLE_X[0]) / 2, (TABLE_Y[1] - TABLE_Y[0]) / 2
        table = f"""
  <body name="table" pos="{cx} {cy} {TABLE_HEIGHT - 0.02}">
    <geom name="table_top" type="box" size="{hx} {hy} 0.02" rgba="0.62 0.45 0.3 1" friction="0.8 0.005 0.0001"/>
    <geom name="table_leg" type="box" pos="0 0 {-(TABLE_HEIGHT - 0.02) / 2}"
          size="{hx * 0.8} {hy * 0.8} {(TABLE_HEIGHT - 0.04) / 2}" rgba="0.45 0.32 0.22 1"/>
  </body>"""
    ball = ""
    if options.with_ball:
        ball = f"""
  <body name="ball" pos="{DEFAULT_BALL_XY[0]} {DEFAULT_BALL_XY[1]} {TABLE_HEIGHT + BALL_RADIUS}">
    <freejoint name="ball_free"/>
    <geom name="ball_geom" type="sphere" size="{BALL_RADIUS}" rgba="{' '.join(map(str, BALL_RGBA))}"
          mass="0.1" friction="0.8 0.01 0.001" condim="4"/>
  </body>"""
    objects = _fixation_objects_xml() if options.with_fixation_objects else ""
    actuators = "\n".join(
        f'<position name="act_{j}" joint="{j}" kp="400" kv="40" forcerange="-150 150" '
        f'ctrlrange="{-np.deg2rad(r):.5f} {np.deg2rad(r):.5f}"/>'
        for j, r in zip(ARM_JOINTS, ARM_RANGE_DEG)
    )
    finger_acts = "\n".join(
        f'<position name="act_{f}" joint="{f}_joint" kp="10" kv="0.2" ctrlrange="0 {np.pi / 2:.5f}"/>'
        for f in FINGERS
    )
    return f"""
<mujoco model="stagewise_touch_scene">
  <compiler angle="degree" autolimits="true"/>
  <option timestep="0.005" integrator="implicitfast"/>
  <visual>
    <global offwidth="{max(2 * size, 320)}" offheight="{max(size, 240)}"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0.05 0.05 0.05"/>
  </visual>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.75 0.82 0.9" rgb2="0.35 0.38 0.42"
             width="32" height="32"/>
  </asset>
  <default>
    <default class="arm"><geom rgba="0.85 0.55 0.2 1" contype="1" conaffinity="1" density="600"/></default>
    <default class="hand"><geom rgba="0.25 0.25 0.28 1" density="600"/></default>
    <default class="finger"><geom rgba="0.95 0.95 0.9 1" density="400"/></default>
  </default>
  <worldbody>
    <light name="sun" pos="0.4 0.0 3.0" dir="0 0 -1" castshadow="false" diffuse="0.5 0.5 0.5"/>
    <geom name="floor" type="plane" size="3 3 0.1" rgba="0.55 0.57 0.55 1"/>
    <geom name="wall" type="box" pos="2.0 0 1.0" size="0.02 3 1.0" rgba="0.82 0.8 0.74 1"
          contype="0" conaffinity="0"/>
    <body name="pedestal" pos="0 0 {TABLE_HEIGHT / 2}">
      <geom name="pedestal_geom" type="cylinder" size="0.1 {TABLE_HEIGHT / 2}" rgba="0.3 0.3 0.32 1"/>
    </body>
    <body name="arm_base" pos="0 0 {TABLE_HEIGHT}">
      {_arm_xml()}
    </body>
    {_head_xml()}
    {table}
    {ball}
    {objects}
  </worldbody>
  <contact>
    <!-- Contacts the geometry makes unavoidable: consecutive segments around a bend joint. -->
    <exclude body1="pedestal" body2="link1"/>
    <exclude body1="link2" body2="link4"/>
    <exclude body1="link4" body2="link6"/>
    <exclude body1="link6" body2="palm"/>
  </contact>
  <actuator>
    {actuators}
    {finger_acts}
  </actuator>
</mujoco>"""


def projection(cam_pos: np.ndarray, cam_mat: np.ndarray, point: np.ndarray, width: int, height: int,
               fovy_deg: float = CAMERA_FOVY_DEG) -> tuple[np.ndarray, np.ndarray]:
    """Pixel positions (x = column, y = row; pixel (i, j) is centred at (j, i)) of world points.

    All arguments broadcast over leading dims (e.g. one camera per robot): ``cam_pos`` (..., 3),
    ``cam_mat`` (..., 9) row-major, ``point`` (..., 3). Returns the positions (..., 2) and whether
    each point lies in front of the camera and inside the image. A point behind the camera has no
    projection: it gets the sentinel (-1, -1).
    """
    rotation = np.asarray(cam_mat).reshape(*np.shape(cam_mat)[:-1], 3, 3)
    # world → camera frame: local_j = Σ_i R_ij (p - c)_i (matmul: einsum's parsing costs more at this size)
    local = (np.asarray(point) - cam_pos)[..., None, :] @ rotation
    local = local[..., 0, :]
    depth = -local[..., 2]  # MuJoCo cameras look along their -z
    focal = (height / 2) / math.tan(math.radians(fovy_deg) / 2)
    front = depth > 1e-6
    safe = np.where(front, depth, 1.0)
    x = width / 2 - 0.5 + focal * local[..., 0] / safe
    y = height / 2 - 0.5 - focal * local[..., 1] / safe
    px = np.where(front[..., None], np.stack([x, y], axis=-1), -1.0)
    inside = front & (x >= -0.5) & (x <= width - 0.5) & (y >= -0.5) & (y <= height - 0.5)
    return px, inside


def fixation_angles(point: np.ndarray) -> np.ndarray:
    """Head angles (tilt, pan_left, pan_right) whose optical axes both pass through ``point``.

    ``point`` is (3,) or (k, 3). The tilt axis is the head's y axis, which holds both camera
    centres, so a shared tilt can put the point in the plane of both optical axes; each pan then
    aims its camera within that plane.
    """
    rel = np.asarray(point) - HEAD_POS
    rx, ry, rz = rel[..., 0], rel[..., 1], rel[..., 2]
    tilt = np.arctan2(-rz, rx)  # > 0 looks down
    # Forward coordinate of the point in the tilted head frame (rotation by `tilt` about +y).
    forward = np.cos(tilt) * rx - np.sin(tilt) * rz
    half = CAMERA_BASELINE / 2
    return np.stack([tilt, np.arctan2(ry - half, forward), np.arctan2(ry + half, forward)], axis=-1)


class SceneIndex:
    """Integer ids and address slices of the scene, resolved once per model (named access is slow)."""

    def __init__(self, model: mujoco.MjModel):
        def jid(name):
            return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)

        self.arm_qpos = np.array([model.jnt_qposadr[jid(j)] for j in ARM_JOINTS])
        self.arm_dof = np.array([model.jnt_dofadr[jid(j)] for j in ARM_JOINTS])
        self.arm_low = np.array([model.jnt_range[jid(j)][0] for j in ARM_JOINTS])
        self.arm_high = np.array([model.jnt_range[jid(j)][1] for j in ARM_JOINTS])
        self.head_qpos = np.array([model.jnt_qposadr[jid(j)] for j in HEAD_JOINTS])
        self.head_dof = np.array([model.jnt_dofadr[jid(j)] for j in HEAD_JOINTS])
        self.finger_qpos = np.array([model.jnt_qposadr[jid(f + "_joint")] for f in FINGERS])
        self.finger_dof = np.array([model.jnt_dofadr[jid(f + "_joint")] for f in FINGERS])
        self.arm_act = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, "act_" + j)
                                 for j in ARM_JOINTS])
        self.finger_act = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, "act_" + f)
                                    for f in FINGERS])
        self.palm_site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "palm_centre")
        self.palm_pad = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "palm_pad")
        self.cameras = tuple(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in CAMERAS)
        self.ball_geom = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "ball_geom")
        ball_joint = jid("ball_free")
        self.ball_qpos = model.jnt_qposadr[ball_joint] if ball_joint >= 0 else -1
        self.ball_dof = model.jnt_dofadr[ball_joint] if ball_joint >= 0 else -1
        self.table_geoms = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, g)
                            for g in ("table_top", "table_leg")} - {-1}
        robot_bodies = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, b)
                        for b in [link[0] for link in ARM_LINKS] + ["palm", *FINGERS]}
        # Plain lists: the contact loop indexes them per contact, faster than numpy scalars.
        self.is_robot_list = [bool(model.geom_bodyid[g] in robot_bodies) for g in range(model.ngeom)]
        self.is_table_list = [g in self.table_geoms for g in range(model.ngeom)]
        self.object_mocap = {}
        self.object_geom = {}
        for shape in OBJECT_SHAPES:
            body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "object_" + shape)
            if body >= 0:
                self.object_mocap[shape] = model.body_mocapid[body]
                self.object_geom[shape] = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM,
                                                            f"object_{shape}_geom")


class StereoRenderer:
    """Renders both head cameras with one reused ``mujoco.Renderer`` (a new one per call is ~5× slower).

    Renderers are made through :mod:`stagewise_trl.tasks.gl`, which keeps rendering fork-safe where
    the driver allows and otherwise raises a ``RuntimeError`` naming the fix in a forked child, at
    its first render, instead of hanging there.
    """

    def __init__(self, model: mujoco.MjModel, image_size: int):
        self.renderer = gl.new_renderer(model, height=image_size, width=image_size)
        self.image_size = image_size
        self._extra: dict[tuple[int, int], mujoco.Renderer] = {}  # render_camera's, one per (width, height)

    def render(self, data: mujoco.MjData, camera_ids: tuple[int, ...]) -> list[np.ndarray]:
        gl.check_can_render()  # an inherited renderer in a forked child: fail fast rather than hang
        images = []
        for cam in camera_ids:
            self.renderer.update_scene(data, camera=cam)
            images.append(self.renderer.render())  # fresh array each call
        return images

    def render_camera(self, data: mujoco.MjData, camera, width: int, height: int) -> np.ndarray:
        """An image from any camera at any size (overviews for people, e.g. every frame of a video).

        One renderer per size is made on first use and reused: a new one per call costs a GL context
        and MuJoCo's textures and shaders, 150-600 ms per 320x240 frame here, against a few ms.
        """
        gl.check_can_render()
        extra = self._extra.get((width, height))
        if extra is None:
            extra = self._extra[width, height] = gl.new_renderer(self.renderer.model, height=height, width=width)
        extra.update_scene(data, camera=camera)
        return extra.render()

    def close(self) -> None:
        # in a child forked unsafely gl has disarmed them: no GL call, no hang
        for extra in self._extra.values():
            extra.close()
        self._extra.clear()
        self.renderer.close()
