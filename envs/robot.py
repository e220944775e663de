"""The bimanual mobile manipulator (a BiGym / Unitree-H1-upper-body analogue) built from primitives.

Everything here is MJX-friendly: capsules, boxes and spheres only, no meshes, no tendons, no
cylinders against boxes, and no collisions at all except the explicit ``<pair>`` contacts a task
asks for (gripper pads against props). Arms, torso and base never collide with anything.

Kinematic tree (qpos order inside the robot)::

    base            slide pelvis_x, slide pelvis_y, hinge pelvis_rz   (world-aligned, on the floor)
      pelvis        slide pelvis_z  (qpos = pelvis height in m, range 0.4 .. 1.0, nominal 1.0)
        torso, head (camera "head")
        left_shoulder_pitch -> left_shoulder_roll -> left_shoulder_yaw (upper arm, 0.32 m)
          -> left_elbow (forearm 0.26 m, camera "left_wrist") -> left_wrist_roll (hand, site
          "left_wrist" at the joint, site "left_tcp" between the pads)
            -> left_finger_top (slide +z), left_finger_bottom (slide -z)
        right_* mirrored

Zero pose: upper arms hang straight down, forearms point forward (+x) horizontally, the jaws
open and close vertically (along the hand's z axis); the TCP is 0.355 m in front of the shoulder
and 0.32 m below it.

Action layout (16, normalised to [-1, 1]; see :class:`ActionLayout`)::

    0 dx  1 dy  2 dz  3 drz   base deltas per control step (world frame) integrated into the base
                              position targets; bounds +-0.01*N m and +-0.05*N rad
    4..8   left  shoulder pitch, roll, yaw, elbow, wrist roll   absolute joint targets
    9..13  right shoulder pitch, roll, yaw, elbow, wrist roll   absolute joint targets
    14 left grip  15 right grip                                 [-1, 1] -> [0, 1], 1 = closed
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs.core import normalize_action, scale_action

SIDES = ("left", "right")
ARM_JOINT_NAMES = ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow", "wrist_roll")
BASE_JOINTS = ("pelvis_x", "pelvis_y", "pelvis_z", "pelvis_rz")  # action order dx, dy, dz, drz

# H1 joint ranges (rad), as listed in BIGYM.md.
ARM_RANGES = {
    "left": (
        (-2.87, 2.87),
        (-0.34, 3.11),
        (-1.3, 4.45),
        (-1.25, 2.61),
        (-1.5708, 1.5708),
    ),
    "right": (
        (-2.87, 2.87),
        (-3.11, 0.34),
        (-4.45, 1.3),
        (-1.25, 2.61),
        (-1.5708, 1.5708),
    ),
}
PELVIS_Z_RANGE = (0.4, 1.0)
PELVIS_Z_NOMINAL = 1.0
BASE_XY_LIMIT = 2.0  # base x/y targets are clipped to +-2 m

# Geometry (m).
SHOULDER_Y = 0.2
SHOULDER_Z = 0.42  # above the pelvis
UPPER_ARM = 0.32
FOREARM = 0.26
FINGER_X = 0.04  # finger bodies, from the wrist joint along the hand's x axis
PAD_HALF = (0.025, 0.012, 0.005)
PAD_X = 0.035  # pad centre in the finger frame
TCP_X = FINGER_X + PAD_X  # 0.075 beyond the wrist joint
FINGER_OPEN = 0.04  # each pad's inner face is at +-q from the jaw plane; q in [0, FINGER_OPEN]
FINGER_OVERCLOSE = 0.01  # grip = 1 commands q = -0.01 so a held object is squeezed

# Servo gains.
ARM_KP = 300.0
ARM_DAMPING = (10.0, 10.0, 6.0, 6.0, 3.0)
ARM_ARMATURE = 0.05
FINGER_KP = 1000.0
FINGER_DAMPING = 8.0
FINGER_FORCE = 40.0
BASE_KP = {"pelvis_x": 20000.0, "pelvis_y": 20000.0, "pelvis_z": 20000.0, "pelvis_rz": 4000.0}
BASE_KV = {"pelvis_x": 2500.0, "pelvis_y": 2500.0, "pelvis_z": 1500.0, "pelvis_rz": 400.0}

ROBOT_RGBA = "0.75 0.77 0.8 1"
DARK_RGBA = "0.2 0.22 0.25 1"
PAD_RGBA = "0.1 0.5 0.9 1"
HEAD_CAM_TILT = 0.6  # rad below horizontal
# Wrist cameras, in the elbow (forearm) frame: 1 cm past the wrist joint and 13 cm above the
# forearm axis, looking forward 43 deg down, so the hand's back is a thin strip at the bottom of
# the image and the top pad, what lies between the jaws and the scene ahead fill the rest (at
# 3 cm behind the wrist, 10 cm up, 32 deg, fovy 60 the hand box covered ~45% of the image).
WRIST_CAM_POS = (FOREARM + 0.01, 0.0, 0.13)
WRIST_CAM_TILT = 0.75  # rad below the forearm axis
WRIST_CAM_FOVY = 70.0
HEAD_CAM_FOVY = 60.0


def _v(x: Sequence[float]) -> str:
    return " ".join(f"{float(a):.6g}" for a in x)


def pad_geom_names(side: str | None = None) -> tuple[str, ...]:
    sides = SIDES if side is None else (side,)
    return tuple(f"{s}_pad_{f}" for s in sides for f in ("top", "bottom"))


def camera_names() -> tuple[str, ...]:
    return ("head", "left_wrist", "right_wrist")


@dataclasses.dataclass(frozen=True)
class RobotMJCF:
    """MJCF fragments a task composes into a scene (see :func:`assemble_scene`)."""

    asset: str
    worldbody: str
    actuator: str
    pad_geoms: tuple[str, ...]


def _arm_xml(side: str) -> str:
    s = 1.0 if side == "left" else -1.0
    rng = ARM_RANGES[side]
    j = {n: f"{side}_{n}" for n in ARM_JOINT_NAMES}
    nd = lambda i: f'damping="{ARM_DAMPING[i]}" armature="{ARM_ARMATURE}"'  # noqa: E731
    cy, sy = np.cos(WRIST_CAM_TILT), np.sin(WRIST_CAM_TILT)
    pad = _v(PAD_HALF)
    return f"""
      <body name="{side}_shoulder_pitch_link" pos="0 {s * SHOULDER_Y:.4g} {SHOULDER_Z}" gravcomp="1">
        <joint name="{j['shoulder_pitch']}" type="hinge" axis="0 1 0" range="{_v(rng[0])}" {nd(0)}/>
        <geom type="sphere" size="0.05" material="robot_dark" mass="0.5"/>
        <body name="{side}_shoulder_roll_link" gravcomp="1">
          <joint name="{j['shoulder_roll']}" type="hinge" axis="1 0 0" range="{_v(rng[1])}" {nd(1)}/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.06" size="0.04" material="robot_mat" mass="0.4"/>
          <body name="{side}_shoulder_yaw_link" gravcomp="1">
            <joint name="{j['shoulder_yaw']}" type="hinge" axis="0 0 1" range="{_v(rng[2])}" {nd(2)}/>
            <geom name="{side}_upper_arm" type="capsule" fromto="0 0 -0.06 0 0 {-UPPER_ARM + 0.03}" size="0.035" material="robot_mat" mass="1.2"/>
            <body name="{side}_elbow_link" pos="0 0 {-UPPER_ARM}" gravcomp="1">
              <joint name="{j['elbow']}" type="hinge" axis="0 -1 0" range="{_v(rng[3])}" {nd(3)}/>
              <geom type="sphere" size="0.038" material="robot_dark" mass="0.2"/>
              <geom name="{side}_forearm" type="capsule" fromto="0.03 0 0 {FOREARM - 0.03} 0 0" size="0.03" material="robot_mat" mass="0.7"/>
              <camera name="{side}_wrist" pos="{_v(WRIST_CAM_POS)}" fovy="{WRIST_CAM_FOVY:g}" xyaxes="0 -1 0 {sy:.5f} 0 {cy:.5f}"/>
              <body name="{side}_wrist_link" pos="{FOREARM} 0 0" gravcomp="1">
                <joint name="{j['wrist_roll']}" type="hinge" axis="1 0 0" range="{_v(rng[4])}" {nd(4)}/>
                <site name="{side}_wrist" pos="0 0 0" size="0.01" rgba="1 0.5 0 0.5"/>
                <site name="{side}_tcp" pos="{TCP_X} 0 0" size="0.008" rgba="0 1 0 0.5"/>
                <geom type="box" pos="0.02 0 0" size="0.02 0.035 0.05" material="robot_dark" mass="0.3"/>
                <body name="{side}_finger_top" pos="{FINGER_X} 0 0" gravcomp="1">
                  <joint name="{side}_finger_top" type="slide" axis="0 0 1" range="0 {FINGER_OPEN}" damping="{FINGER_DAMPING}" armature="0.01"/>
                  <geom type="box" pos="0.0 0 0.012" size="0.006 0.012 0.008" material="robot_dark" mass="0.03"/>
                  <geom name="{side}_pad_top" type="box" pos="{PAD_X} 0 {PAD_HALF[2]}" size="{pad}" material="pad_mat" mass="0.03"/>
                </body>
                <body name="{side}_finger_bottom" pos="{FINGER_X} 0 0" gravcomp="1">
                  <joint name="{side}_finger_bottom" type="slide" axis="0 0 -1" range="0 {FINGER_OPEN}" damping="{FINGER_DAMPING}" armature="0.01"/>
                  <geom type="box" pos="0.0 0 -0.012" size="0.006 0.012 0.008" material="robot_dark" mass="0.03"/>
                  <geom name="{side}_pad_bottom" type="box" pos="{PAD_X} 0 {-PAD_HALF[2]}" size="{pad}" material="pad_mat" mass="0.03"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>"""


def robot_mjcf() -> RobotMJCF:
    """The robot as MJCF fragments. Every robot geom has contype = conaffinity = 0: a task adds
    ``<pair>`` contacts for the pads (``pad_geoms``) against its props."""
    cy, sy = np.cos(HEAD_CAM_TILT), np.sin(HEAD_CAM_TILT)
    asset = f"""
    <material name="robot_mat" rgba="{ROBOT_RGBA}"/>
    <material name="robot_dark" rgba="{DARK_RGBA}"/>
    <material name="pad_mat" rgba="{PAD_RGBA}"/>"""
    worldbody = f"""
    <body name="base" pos="0 0 0">
      <joint name="pelvis_x" type="slide" axis="1 0 0" damping="50"/>
      <joint name="pelvis_y" type="slide" axis="0 1 0" damping="50"/>
      <joint name="pelvis_rz" type="hinge" axis="0 0 1" damping="20"/>
      <geom name="base_box" type="box" pos="0 0 0.1" size="0.25 0.22 0.08" material="robot_dark" mass="30"/>
      <body name="pelvis" pos="0 0 {PELVIS_Z_NOMINAL}" gravcomp="1">
        <joint name="pelvis_z" type="slide" axis="0 0 1" ref="{PELVIS_Z_NOMINAL}" range="{_v(PELVIS_Z_RANGE)}" damping="50"/>
        <geom name="pelvis_geom" type="box" pos="0 0 0" size="0.08 0.13 0.06" material="robot_dark" mass="5"/>
        <geom name="legs" type="capsule" fromto="0 0 -0.06 0 0 -0.3" size="0.06" material="robot_dark" mass="1"/>
        <geom name="torso" type="box" pos="0 0 0.24" size="0.09 0.15 0.18" material="robot_mat" mass="10"/>
        <geom name="head_geom" type="sphere" pos="0 0 0.56" size="0.09" material="robot_mat" mass="2"/>
        <camera name="head" pos="0.09 0 0.56" fovy="{HEAD_CAM_FOVY:g}" xyaxes="0 -1 0 {sy:.5f} 0 {cy:.5f}"/>
        <site name="head_site" pos="0.09 0 0.56" size="0.01"/>
        {_arm_xml("left")}
        {_arm_xml("right")}
      </body>
    </body>"""
    acts = []
    for name in BASE_JOINTS:
        if name == "pelvis_z":
            rng = PELVIS_Z_RANGE
        elif name == "pelvis_rz":
            rng = (-np.pi, np.pi)
        else:
            rng = (-BASE_XY_LIMIT, BASE_XY_LIMIT)
        acts.append(
            f'<position name="{name}" joint="{name}" kp="{BASE_KP[name]}" kv="{BASE_KV[name]}" '
            f'ctrlrange="{_v(rng)}"/>'
        )
    for side in SIDES:
        for k, jn in enumerate(ARM_JOINT_NAMES):
            acts.append(
                f'<position name="{side}_{jn}" joint="{side}_{jn}" kp="{ARM_KP}" '
                f'ctrlrange="{_v(ARM_RANGES[side][k])}"/>'
            )
    for side in SIDES:
        for f in ("top", "bottom"):
            acts.append(
                f'<position name="{side}_finger_{f}" joint="{side}_finger_{f}" kp="{FINGER_KP}" '
                f'ctrlrange="{-FINGER_OVERCLOSE} {FINGER_OPEN}" forcerange="{-FINGER_FORCE} {FINGER_FORCE}"/>'
            )
    actuator = "\n    ".join(acts)
    return RobotMJCF(asset=asset, worldbody=worldbody, actuator=actuator, pad_geoms=pad_geom_names())


def assemble_scene(
    *,
    model_name: str,
    timestep: float,
    worldbody: str = "",
    asset: str = "",
    contact: str = "",
    option_extra: str = "",
    flags: str = "",
    iterations: int = 4,
    ls_iterations: int = 6,
) -> str:
    """A full MJCF document: the robot plus a task's assets, bodies and ``<pair>`` contacts."""
    r = robot_mjcf()
    return f"""<mujoco model="{model_name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep}" integrator="implicitfast" cone="pyramidal" solver="Newton"
          iterations="{iterations}" ls_iterations="{ls_iterations}" {option_extra}>
    <flag {flags}/>
  </option>
  <visual><global offwidth="640" offheight="480"/></visual>
  <default>
    <geom contype="0" conaffinity="0" condim="3" friction="1 0.005 0.0001"/>
  </default>
  <asset>
    <material name="floor_mat" rgba="0.55 0.55 0.5 1"/>{r.asset}{asset}
  </asset>
  <worldbody>
    <light name="top" pos="0.5 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="4 4 0.05" material="floor_mat"/>{r.worldbody}{worldbody}
  </worldbody>
  <actuator>
    {r.actuator}
  </actuator>
  <contact>{contact}
  </contact>
</mujoco>"""


def pad_pairs(prop_geoms: Sequence[str], *, friction: float = 1.0, torsion: float = 0.2) -> str:
    """``<pair>`` elements between every gripper pad and the given prop geoms (condim 4 with
    torsional friction: see DESIGN.md, a condim-3 pinch lets a pan swing about the jaw axis)."""
    out = []
    for pad in pad_geom_names():
        for g in prop_geoms:
            out.append(
                f'\n    <pair geom1="{pad}" geom2="{g}" condim="4" '
                f'friction="{friction} {friction} {torsion} 0.0001 0.0001"/>'
            )
    return "".join(out)


# ------------------------------------------------------------------------------------------------
# Index tables
# ------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class RobotIndex:
    """qpos / dof / actuator / site / geom indices of the robot inside a compiled scene.

    All arrays are numpy int32 (static), so they can index jax arrays inside jit."""

    base_qpos: np.ndarray  # [4] pelvis_x, pelvis_y, pelvis_z, pelvis_rz
    base_dof: np.ndarray  # [4]
    base_act: np.ndarray  # [4]
    arm_qpos: np.ndarray  # [2, 5] (left, right) x ARM_JOINT_NAMES
    arm_dof: np.ndarray  # [2, 5]
    arm_act: np.ndarray  # [2, 5]
    finger_qpos: np.ndarray  # [2, 2] (left, right) x (top, bottom)
    finger_dof: np.ndarray  # [2, 2]
    finger_act: np.ndarray  # [2, 2]
    wrist_site: np.ndarray  # [2]
    tcp_site: np.ndarray  # [2]
    pad_geom: np.ndarray  # [2, 2]
    robot_qpos: np.ndarray  # [18] every robot qpos address (base, then left, right)
    robot_dof: np.ndarray  # [18]

    @classmethod
    def from_model(cls, m: mujoco.MjModel) -> "RobotIndex":
        def jid(n):
            i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)
            if i < 0:
                raise KeyError(f"joint {n!r} not in model")
            return i

        def aid(n):
            i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n)
            if i < 0:
                raise KeyError(f"actuator {n!r} not in model")
            return i

        def sid(n):
            return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n)

        def gid(n):
            return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)

        qa = lambda names: np.array([m.jnt_qposadr[jid(n)] for n in names], np.int32)  # noqa
        da = lambda names: np.array([m.jnt_dofadr[jid(n)] for n in names], np.int32)  # noqa
        aa = lambda names: np.array([aid(n) for n in names], np.int32)  # noqa
        arm = [[f"{s}_{n}" for n in ARM_JOINT_NAMES] for s in SIDES]
        fing = [[f"{s}_finger_{f}" for f in ("top", "bottom")] for s in SIDES]
        robot_q = np.concatenate([qa(BASE_JOINTS)] + [np.concatenate([qa(arm[i]), qa(fing[i])]) for i in range(2)])
        robot_d = np.concatenate([da(BASE_JOINTS)] + [np.concatenate([da(arm[i]), da(fing[i])]) for i in range(2)])
        return cls(
            base_qpos=qa(BASE_JOINTS),
            base_dof=da(BASE_JOINTS),
            base_act=aa(BASE_JOINTS),
            arm_qpos=np.stack([qa(a) for a in arm]),
            arm_dof=np.stack([da(a) for a in arm]),
            arm_act=np.stack([aa(a) for a in arm]),
            finger_qpos=np.stack([qa(f) for f in fing]),
            finger_dof=np.stack([da(f) for f in fing]),
            finger_act=np.stack([aa(f) for f in fing]),
            wrist_site=np.array([sid(f"{s}_wrist") for s in SIDES], np.int32),
            tcp_site=np.array([sid(f"{s}_tcp") for s in SIDES], np.int32),
            pad_geom=np.array([[gid(f"{s}_pad_{f}") for f in ("top", "bottom")] for s in SIDES], np.int32),
            robot_qpos=robot_q,
            robot_dof=robot_d,
        )


# ------------------------------------------------------------------------------------------------
# Actions
# ------------------------------------------------------------------------------------------------
ACTION_SIZE = 16
ACTION_NAMES = (
    "base_dx",
    "base_dy",
    "base_dz",
    "base_drz",
    *[f"left_{n}" for n in ARM_JOINT_NAMES],
    *[f"right_{n}" for n in ARM_JOINT_NAMES],
    "left_grip",
    "right_grip",
)


@dataclasses.dataclass(frozen=True)
class ActionLayout:
    """Maps the normalised 16-dim action to actuator targets.

    ``base_scale`` is N of BiGym's bounds (+-0.01 N m, +-0.05 N rad per control step). It is the
    task's nominal substep count and does not follow a ``substeps=`` override, so actions mean the
    same thing whatever physics resolution a test picks. ``use_z`` False keeps the lift at its
    nominal height (tasks whose base DoF are xy-rz) and ignores ``dz``.
    """

    base_scale: float
    use_z: bool = True

    @property
    def base_bound(self) -> np.ndarray:
        n = self.base_scale
        return np.array([0.01 * n, 0.01 * n, 0.01 * n if self.use_z else 0.0, 0.05 * n], np.float32)

    @property
    def arm_low(self) -> np.ndarray:
        return np.array([r[0] for s in SIDES for r in ARM_RANGES[s]], np.float32)

    @property
    def arm_high(self) -> np.ndarray:
        return np.array([r[1] for s in SIDES for r in ARM_RANGES[s]], np.float32)

    def apply(self, ctrl: jax.Array, action: jax.Array, idx: RobotIndex) -> jax.Array:
        """New ``data.ctrl`` from the previous one (which holds the base position targets)."""
        a = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
        base_t = ctrl[idx.base_act] + a[0:4] * jnp.asarray(self.base_bound)
        base_t = base_t.at[0:2].set(jnp.clip(base_t[0:2], -BASE_XY_LIMIT, BASE_XY_LIMIT))
        z = jnp.clip(base_t[2], *PELVIS_Z_RANGE) if self.use_z else jnp.float32(PELVIS_Z_NOMINAL)
        base_t = base_t.at[2].set(z)
        base_t = base_t.at[3].set(jnp.clip(base_t[3], -np.pi, np.pi))
        arm_t = scale_action(a[4:14], jnp.asarray(self.arm_low), jnp.asarray(self.arm_high))
        grip = 0.5 * (a[14:16] + 1.0)
        ctrl = ctrl.at[idx.base_act].set(base_t)
        ctrl = ctrl.at[idx.arm_act.reshape(-1)].set(arm_t)
        ctrl = ctrl.at[idx.finger_act].set(jnp.repeat(grip_to_finger_target(grip)[:, None], 2, axis=1))
        return ctrl

    # ---- helpers for experts ---------------------------------------------------------------
    def encode(
        self,
        base_delta: jax.Array,
        arm_targets: jax.Array,
        grip: jax.Array,
    ) -> jax.Array:
        """Inverse map: desired base deltas [4] (m, m, m, rad), arm joint targets [2, 5] (rad),
        grip [2] in [0, 1] -> normalised action [16] (clipped to [-1, 1])."""
        bound = jnp.asarray(self.base_bound)
        safe = jnp.where(bound > 0, bound, 1.0)
        base_a = jnp.where(bound > 0, base_delta / safe, 0.0)
        arm_a = normalize_action(
            jnp.reshape(arm_targets, (-1,)), jnp.asarray(self.arm_low), jnp.asarray(self.arm_high)
        )
        grip_a = 2.0 * jnp.asarray(grip) - 1.0
        return jnp.clip(jnp.concatenate([base_a, arm_a, grip_a]), -1.0, 1.0)


def grip_to_finger_target(grip: jax.Array) -> jax.Array:
    """grip in [0, 1] (1 = closed) -> finger slide target (m)."""
    return FINGER_OPEN - grip * (FINGER_OPEN + FINGER_OVERCLOSE)


def initial_ctrl(m: mujoco.MjModel, idx: RobotIndex, base_pose=(0.0, 0.0, PELVIS_Z_NOMINAL, 0.0)) -> np.ndarray:
    """Actuator targets that hold the reset pose: base where it stands, arms at zero, grips open."""
    ctrl = np.zeros(m.nu, np.float32)
    ctrl[idx.base_act] = np.asarray(base_pose, np.float32)
    ctrl[idx.finger_act] = FINGER_OPEN
    return ctrl


def initial_qpos(m: mujoco.MjModel, idx: RobotIndex, base_pose=(0.0, 0.0, PELVIS_Z_NOMINAL, 0.0)) -> np.ndarray:
    q = m.qpos0.astype(np.float32).copy()
    q[idx.base_qpos] = np.asarray(base_pose, np.float32)
    q[idx.arm_qpos.reshape(-1)] = 0.0
    q[idx.finger_qpos.reshape(-1)] = FINGER_OPEN
    return q


# ------------------------------------------------------------------------------------------------
# Proprioception
# ------------------------------------------------------------------------------------------------
PROPRIO_FIELDS = (
    ("arm_qpos", 10),  # left 5, right 5 (rad)
    ("arm_qvel", 10),  # rad/s
    ("gripper_opening", 2),  # left, right: jaw gap / max gap, 1 = fully open, 0 = closed
    ("base_pose", 5),  # x, y, z (pelvis height), cos rz, sin rz
    ("base_vel", 4),  # vx, vy, vz, wz
)
PROPRIO_SIZE = sum(n for _, n in PROPRIO_FIELDS)


@functools.lru_cache(maxsize=1)
def default_index() -> RobotIndex:
    """Index tables of the robot alone. Scenes built with :func:`assemble_scene` put the robot
    first, so its qpos / dof / actuator / site / pad-geom indices are the same in every task
    (``env.idx`` is checked against this in the tests)."""
    m = mujoco.MjModel.from_xml_string(assemble_scene(model_name="robot", timestep=0.004))
    return RobotIndex.from_model(m)


def proprio(data, idx: RobotIndex | None = None) -> jax.Array:
    """Robot proprioception f32[31] (layout: :data:`PROPRIO_FIELDS`)."""
    idx = default_index() if idx is None else idx
    q, v = data.qpos, data.qvel
    arm_q = q[idx.arm_qpos.reshape(-1)]
    arm_v = v[idx.arm_dof.reshape(-1)]
    gap = jnp.clip(q[idx.finger_qpos].sum(-1), 0.0, 2 * FINGER_OPEN) / (2 * FINGER_OPEN)
    b = q[idx.base_qpos]
    base = jnp.stack([b[0], b[1], b[2], jnp.cos(b[3]), jnp.sin(b[3])])
    bv = v[idx.base_dof]
    return jnp.concatenate([arm_q, arm_v, gap, base, bv]).astype(jnp.float32)


def proprio_slices() -> dict[str, slice]:
    out, i = {}, 0
    for name, n in PROPRIO_FIELDS:
        out[name] = slice(i, i + n)
        i += n
    return out


def site_pose(data, site_id) -> tuple[jax.Array, jax.Array]:
    """World position [3] and rotation [3, 3] of a site from (forwarded) MJX data."""
    return data.site_xpos[site_id], data.site_xmat[site_id].reshape(3, 3)


# ------------------------------------------------------------------------------------------------
# Forward kinematics (hand-written from the compiled model) and damped least-squares IK
# ------------------------------------------------------------------------------------------------
def _quat_to_mat_np(q) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(q, np.float64))
    return mat.reshape(3, 3)


def _axis_angle_mat(axis: jax.Array, angle: jax.Array) -> jax.Array:
    """Rodrigues' rotation matrix for a unit axis (static) and an angle (traced)."""
    ax = jnp.asarray(axis, jnp.float32)
    k = jnp.array([[0.0, -ax[2], ax[1]], [ax[2], 0.0, -ax[0]], [-ax[1], ax[0], 0.0]])
    return jnp.eye(3) + jnp.sin(angle) * k + (1.0 - jnp.cos(angle)) * (k @ k)


@dataclasses.dataclass(frozen=True)
class SiteChain:
    """FK of one site as a fixed chain of body offsets and joints, read from a compiled model.

    ``pose(qpos)`` -> (pos [3], rot [3, 3]) of the site in the world, for a full-model ``qpos``;
    matches ``mj_kinematics`` (tested). Pure jnp: jit/vmap/grad friendly."""

    links: tuple  # per body, root first: (pos, rotmat, ((jtype, axis, jpos, qadr, q0), ...))
    site_pos: np.ndarray
    site_rot: np.ndarray

    @classmethod
    def from_model(cls, m: mujoco.MjModel, site: str | int) -> "SiteChain":
        sid = site if isinstance(site, (int, np.integer)) else mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, site)
        if sid < 0:
            raise KeyError(f"site {site!r} not in model")
        body = int(m.site_bodyid[sid])
        chain = []
        while body != 0:
            chain.append(body)
            body = int(m.body_parentid[body])
        links = []
        for b in reversed(chain):
            joints = []
            for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b]):
                jt = int(m.jnt_type[j])
                if jt not in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
                    raise ValueError("SiteChain supports hinge and slide joints only")
                qa = int(m.jnt_qposadr[j])
                joints.append((jt, np.array(m.jnt_axis[j]), np.array(m.jnt_pos[j]), qa, float(m.qpos0[qa])))
            links.append((np.array(m.body_pos[b]), _quat_to_mat_np(m.body_quat[b]), tuple(joints)))
        return cls(tuple(links), np.array(m.site_pos[sid]), _quat_to_mat_np(m.site_quat[sid]))

    @property
    def qpos_adrs(self) -> tuple[int, ...]:
        return tuple(j[3] for link in self.links for j in link[2])

    def pose(self, qpos: jax.Array) -> tuple[jax.Array, jax.Array]:
        p = jnp.zeros(3)
        r = jnp.eye(3)
        for bpos, brot, joints in self.links:
            p = p + r @ jnp.asarray(bpos, jnp.float32)
            r = r @ jnp.asarray(brot, jnp.float32)
            for jt, axis, jpos, qa, q0 in joints:
                ang = qpos[qa] - q0
                if jt == mujoco.mjtJoint.mjJNT_HINGE:
                    rj = _axis_angle_mat(axis, ang)
                    jp_ = jnp.asarray(jpos, jnp.float32)
                    p = p + r @ (jp_ - rj @ jp_)
                    r = r @ rj
                else:
                    p = p + r @ (jnp.asarray(axis, jnp.float32) * ang)
        p = p + r @ jnp.asarray(self.site_pos, jnp.float32)
        r = r @ jnp.asarray(self.site_rot, jnp.float32)
        return p, r


@dataclasses.dataclass(frozen=True)
class ArmIK:
    """Damped least-squares IK of one arm's TCP (or wrist) site over its 5 joints.

    The base pose and every other joint are taken from the ``qpos`` given (e.g. the base pose the
    expert plans to be at). Jittable and vmappable; iterations unrolled in a ``fori_loop``."""

    chain: SiteChain
    arm_qadr: np.ndarray  # [5]
    low: np.ndarray
    high: np.ndarray

    @classmethod
    def from_model(cls, m: mujoco.MjModel, side: str, site: str = "tcp") -> "ArmIK":
        if side not in SIDES:
            raise ValueError(f"side must be one of {SIDES}, got {side!r}")
        idx = RobotIndex.from_model(m)
        k = SIDES.index(side)
        rng = np.array(ARM_RANGES[side], np.float32)
        return cls(SiteChain.from_model(m, f"{side}_{site}"), idx.arm_qpos[k], rng[:, 0], rng[:, 1])

    def fk(self, qpos: jax.Array, arm_q: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
        if arm_q is not None:
            qpos = qpos.at[self.arm_qadr].set(arm_q)
        return self.chain.pose(qpos)

    def solve(
        self,
        qpos: jax.Array,
        target_pos: jax.Array,
        target_x: jax.Array | None = None,
        target_z: jax.Array | None = None,
        *,
        arm_init: jax.Array | None = None,
        iters: int = 8,
        damping: float = 0.05,
        rot_weight: float = 0.3,
        max_step: float = 0.3,
        rest: jax.Array | None = None,
        rest_weight: float = 0.02,
    ) -> jax.Array:
        """Joint targets [5] that put the site at ``target_pos`` and (optionally) align the site's
        x axis with ``target_x`` and its z axis with ``target_z`` (world unit vectors).
        ``rest`` pulls the solution toward a posture in the null space (weight ``rest_weight``)."""
        q_init = qpos[self.arm_qadr] if arm_init is None else arm_init
        rest_q = jnp.zeros(5) if rest is None else rest
        low, high = jnp.asarray(self.low), jnp.asarray(self.high)

        def residual(q):
            p, r = self.fk(qpos, q)
            res = [target_pos - p]
            if target_x is not None:
                res.append(rot_weight * (target_x - r[:, 0]))
            if target_z is not None:
                res.append(rot_weight * (target_z - r[:, 2]))
            res.append(rest_weight * (rest_q - q))
            return jnp.concatenate(res)

        def body(_, q):
            e = residual(q)
            jac = jax.jacfwd(residual)(q)  # de/dq = -J
            jt = -jac.T
            h = jt @ (-jac) + damping**2 * jnp.eye(5)
            dq = jnp.linalg.solve(h, jt @ e)
            dq = jnp.clip(dq, -max_step, max_step)
            return jnp.clip(q + dq, low, high)

        return jax.lax.fori_loop(0, iters, body, q_init)


# ------------------------------------------------------------------------------------------------
# Contacts
# ------------------------------------------------------------------------------------------------
TOUCH_DIST = 1e-3  # a candidate contact with dist < 1 mm counts as touching


@dataclasses.dataclass(frozen=True)
class ContactSelector:
    """Selects contacts between geom set A and geom set B by per-geom lookup tables, applied to
    the contact array's geom ids at run time (robust to MJX's internal contact ordering)."""

    in_a: np.ndarray  # bool [ngeom]
    in_b: np.ndarray  # bool [ngeom]

    def mask(self, data) -> jax.Array:
        c = data._impl.contact
        g1, g2 = c.geom1, c.geom2
        a, b = jnp.asarray(self.in_a), jnp.asarray(self.in_b)
        return (a[g1] & b[g2]) | (b[g1] & a[g2])


def contact_mask(m, geoms_a: Sequence[int], geoms_b: Sequence[int]) -> ContactSelector:
    """Selector of the contacts between a geom of A and a geom of B (``m``: MjModel or mjx.Model)."""
    ngeom = int(m.ngeom)
    in_a = np.zeros(ngeom, bool)
    in_b = np.zeros(ngeom, bool)
    in_a[np.asarray(list(geoms_a), int)] = True
    in_b[np.asarray(list(geoms_b), int)] = True
    return ContactSelector(in_a, in_b)


def touching(data, sel: ContactSelector, dist: float = TOUCH_DIST) -> jax.Array:
    """Whether any contact selected by ``sel`` is active (penetration or within ``dist``)."""
    c = data._impl.contact
    if c.dist.shape[0] == 0:
        return jnp.zeros((), bool)
    return jnp.any(jnp.logical_and(sel.mask(data), c.dist < dist))
