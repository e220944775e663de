"""saucepan_to_hob: take the saucepan off the cabinet's shelf and put it on the hob.

Scene: a base cabinet whose back is at x = 1.2 (open front at x = 0.59, width 1.24 m) with a
shelf (top z = 0.50) and a counter top (top z = 0.86) carrying a hob (flat box, centre
(0.85, -0.2, 0.87), top z = 0.88). The saucepan (0.3 kg) is an octagonal-looking flat base
(collision: one 0.2 x 0.2 x 0.01 m box), a ring wall of 8 boxes and a box handle
(0.12 x 0.03 x 0.02 m) along the pan's local +y, 0.06 m above its bottom. It starts on the shelf
at (0.85, 0.1, 0.5) +- U(0.05) in x and y, yaw 90 deg +- U(20 deg), i.e. handle toward the robot.

Contacts (explicit pairs only): pan base vs floor / shelf / counter / hob (condim 3); each of
the four gripper pads vs the handle (condim 4, torsional friction 0.2). Pads pass through the
pan's wall and base and through furniture; the robot passes through everything.

Success: the pan touches the hob and no pad touches the pan.
Fail: the pan touches the floor, or its origin drops below z = 0.3 (it fell off the shelf).
440 control steps at 20 Hz; 10 physics steps of 5 ms per control step; base DoF x, y, z, rz.

Privileged observation f32[30] (see PRIVILEGED_FIELDS): pan position (body origin = centre of
its bottom), pan x and y axes (world), pan linear velocity (world) and angular velocity (local),
handle centre, hob top centre, left TCP - handle, right TCP - handle, flags
[pan touches hob, left pads touch pan, right pads touch pan].
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import robot
from envs.tasks.base import MJXTask

PAN_NOMINAL = np.array([0.85, 0.1, 0.5])
PAN_XY_NOISE = 0.05
PAN_START_Z = PAN_NOMINAL[2] + 0.0005  # the pan's origin height at reset
PAN_YAW_NOMINAL = np.pi / 2
PAN_YAW_NOISE = np.deg2rad(20.0)
PAN_MASS = 0.3
PAN_RADIUS = 0.1  # wall apothem
PAN_WALL_HEIGHT = 0.08
PAN_BASE_HALF = (0.1, 0.1, 0.005)
HANDLE_HALF = (0.015, 0.06, 0.01)  # local frame: along +y
HANDLE_CENTER = np.array([0.0, PAN_RADIUS + HANDLE_HALF[1], 0.06])
HANDLE_GRIP = 0.17  # distance along the handle from the pan axis where experts grasp

SHELF_TOP = 0.50
COUNTER_TOP = 0.86
CABINET_FRONT = 0.59
CABINET_BACK = 1.2
HOB_CENTER = np.array([0.85, -0.2, 0.87])
HOB_HALF = (0.14, 0.14, 0.01)
HOB_TOP = HOB_CENTER[2] + HOB_HALF[2]
FALL_Z = 0.3

PRIVILEGED_FIELDS = (
    ("pan_pos", 3),
    ("pan_xaxis", 3),
    ("pan_yaxis", 3),
    ("pan_linvel", 3),
    ("pan_angvel", 3),
    ("handle_pos", 3),
    ("hob_pos", 3),
    ("left_tcp_to_handle", 3),
    ("right_tcp_to_handle", 3),
    ("flags", 3),  # pan touches hob, left holds pan, right holds pan
)


def _scene_xml() -> tuple[str, str, str]:
    """(asset, worldbody, contact) fragments of the cabinet, hob and saucepan."""
    asset = """
    <material name="cabinet_mat" rgba="0.62 0.47 0.33 1"/>
    <material name="counter_mat" rgba="0.85 0.85 0.82 1"/>
    <material name="hob_mat" rgba="0.08 0.08 0.08 1"/>
    <material name="ring_mat" rgba="0.7 0.15 0.1 1"/>
    <material name="pan_mat" rgba="0.55 0.57 0.6 1"/>
    <material name="handle_mat" rgba="0.1 0.1 0.1 1"/>"""
    cx = 0.5 * (CABINET_FRONT + CABINET_BACK)
    hx = 0.5 * (CABINET_BACK - CABINET_FRONT)
    walls = []
    for k in range(8):
        a = k * np.pi / 4
        c, s = np.cos(a), np.sin(a)
        length = 2 * PAN_RADIUS * np.tan(np.pi / 8) + 0.004
        walls.append(
            f'<geom name="pan_wall{k}" type="box" pos="{PAN_RADIUS * c:.5f} {PAN_RADIUS * s:.5f} '
            f'{0.01 + PAN_WALL_HEIGHT / 2:.4f}" size="0.004 {length / 2:.5f} {PAN_WALL_HEIGHT / 2}" '
            f'euler="0 0 {a:.5f}" material="pan_mat" mass="0.015"/>'
        )
    walls = "\n        ".join(walls)
    px, py, pz = PAN_NOMINAL
    worldbody = f"""
    <body name="cabinet" pos="0 0 0">
      <geom name="shelf" type="box" pos="{cx} 0 {SHELF_TOP - 0.01}" size="{hx - 0.02} 0.6 0.01" material="cabinet_mat"/>
      <geom name="counter" type="box" pos="{cx} 0 {COUNTER_TOP - 0.01}" size="{hx} 0.62 0.01" material="counter_mat"/>
      <geom name="cabinet_back" type="box" pos="{CABINET_BACK - 0.01} 0 0.43" size="0.01 0.62 0.42" material="cabinet_mat"/>
      <geom name="cabinet_left" type="box" pos="{cx} 0.61 0.43" size="{hx} 0.01 0.42" material="cabinet_mat"/>
      <geom name="cabinet_right" type="box" pos="{cx} -0.61 0.43" size="{hx} 0.01 0.42" material="cabinet_mat"/>
      <geom name="cabinet_bottom" type="box" pos="{cx} 0 0.1" size="{hx} 0.6 0.01" material="cabinet_mat"/>
      <geom name="plinth" type="box" pos="{CABINET_FRONT + 0.04} 0 0.045" size="0.01 0.6 0.045" material="cabinet_mat"/>
      <geom name="hob" type="box" pos="{HOB_CENTER[0]} {HOB_CENTER[1]} {HOB_CENTER[2]}" size="{HOB_HALF[0]} {HOB_HALF[1]} {HOB_HALF[2]}" material="hob_mat"/>
      <geom name="hob_ring" type="box" pos="{HOB_CENTER[0]} {HOB_CENTER[1]} {HOB_TOP}" size="0.07 0.07 0.0005" material="ring_mat"/>
    </body>
    <body name="saucepan" pos="{px} {py} {pz + 0.001}" euler="0 0 {PAN_YAW_NOMINAL:.6f}">
      <freejoint name="saucepan"/>
      <geom name="pan_base" type="box" pos="0 0 {PAN_BASE_HALF[2]}" size="{PAN_BASE_HALF[0]} {PAN_BASE_HALF[1]} {PAN_BASE_HALF[2]}" material="pan_mat" mass="0.12"/>
      <geom name="pan_base45" type="box" pos="0 0 {PAN_BASE_HALF[2]}" size="{PAN_BASE_HALF[0]} {PAN_BASE_HALF[1]} {PAN_BASE_HALF[2] * 0.99}" euler="0 0 0.785398" material="pan_mat" mass="0.0001"/>
        {walls}
      <geom name="pan_handle" type="box" pos="{HANDLE_CENTER[0]} {HANDLE_CENTER[1]} {HANDLE_CENTER[2]}" size="{HANDLE_HALF[0]} {HANDLE_HALF[1]} {HANDLE_HALF[2]}" material="handle_mat" mass="{PAN_MASS - 0.12 - 8 * 0.015 - 0.0001:.4f}"/>
    </body>"""
    pairs = []
    for g in ("floor", "shelf", "counter", "hob"):
        pairs.append(f'\n    <pair geom1="pan_base" geom2="{g}" condim="3" friction="0.8 0.8 0.005 0.0001 0.0001"/>')
    contact = "".join(pairs) + robot.pad_pairs(["pan_handle"], friction=1.0, torsion=0.2)
    return asset, worldbody, contact


class SaucepanToHob(MJXTask):
    name = "saucepan_to_hob"
    max_episode_steps = 440
    control_hz = 20.0
    default_substeps = 10
    default_timestep = 0.005
    nominal_substeps = 10
    use_z = True

    def build_mjcf(self) -> str:
        asset, worldbody, contact = _scene_xml()
        return robot.assemble_scene(
            model_name=self.name,
            timestep=self.timestep,
            asset=asset,
            worldbody=worldbody,
            contact=contact,
            iterations=4,
            ls_iterations=6,
        )

    def setup(self) -> None:
        m = self.mj_model
        self.pan_body = self.body_id("saucepan")
        jid = m.body_jntadr[self.pan_body]
        self.pan_qadr = int(m.jnt_qposadr[jid])
        self.pan_dadr = int(m.jnt_dofadr[jid])
        self.handle_geom = self.geom_id("pan_handle")
        pan_geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == self.pan_body]
        pads = self.idx.pad_geom
        self.mask_hob = robot.contact_mask(self.mx, pan_geoms, [self.geom_id("hob")])
        self.mask_floor = robot.contact_mask(self.mx, pan_geoms, [self.geom_id("floor")])
        self.mask_left = robot.contact_mask(self.mx, pan_geoms, pads[0])
        self.mask_right = robot.contact_mask(self.mx, pan_geoms, pads[1])

    def init_data(self, key: jax.Array, data):
        kx, ky, kyaw = jax.random.split(key, 3)
        x = PAN_NOMINAL[0] + jax.random.uniform(kx, (), minval=-PAN_XY_NOISE, maxval=PAN_XY_NOISE)
        y = PAN_NOMINAL[1] + jax.random.uniform(ky, (), minval=-PAN_XY_NOISE, maxval=PAN_XY_NOISE)
        yaw = PAN_YAW_NOMINAL + jax.random.uniform(kyaw, (), minval=-PAN_YAW_NOISE, maxval=PAN_YAW_NOISE)
        quat = jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])
        pose = jnp.concatenate([jnp.stack([x, y, jnp.float32(PAN_START_Z)]), quat])
        q = data.qpos.at[self.pan_qadr : self.pan_qadr + 7].set(pose)
        return data.replace(qpos=q)

    # ---- quantities ------------------------------------------------------------------------
    def pan_pos(self, data) -> jax.Array:
        return data.xpos[self.pan_body]

    def held(self, data) -> jax.Array:
        """[2] whether the left / right pads touch the pan."""
        return jnp.stack([robot.touching(data, self.mask_left), robot.touching(data, self.mask_right)])

    def on_hob(self, data) -> jax.Array:
        return robot.touching(data, self.mask_hob)

    def privileged(self, data) -> jax.Array:
        rot = data.xmat[self.pan_body]
        v = data.qvel[self.pan_dadr : self.pan_dadr + 6]
        handle = data.geom_xpos[self.handle_geom]
        tcp = data.site_xpos[self.idx.tcp_site]
        held = self.held(data)
        flags = jnp.stack([self.on_hob(data), held[0], held[1]]).astype(jnp.float32)
        return jnp.concatenate(
            [
                self.pan_pos(data),
                rot[:, 0],
                rot[:, 1],
                v[:3],
                v[3:],
                handle,
                jnp.asarray(HOB_CENTER + np.array([0, 0, HOB_HALF[2]]), jnp.float32),
                tcp[0] - handle,
                tcp[1] - handle,
                flags,
            ]
        )

    def success(self, data) -> jax.Array:
        return jnp.logical_and(self.on_hob(data), ~jnp.any(self.held(data)))

    # The sub-goals of experiments/diagnostics/progress.py (its docstring defines each; tested
    # against it): a TCP within 3 cm of the handle centre, pads on the pan, held and 3 cm above
    # the start height, pulled 10 cm clear of the cabinet front, bottom above the counter top,
    # over the hob (xy within 10 cm, above the counter), touching the hob.
    progress_names = ("reach", "grasp", "lift", "pulled_out", "raised", "over_hob", "on_hob")

    def progress(self, state) -> jax.Array:
        d = state.data
        pan = self.pan_pos(d)
        handle = d.geom_xpos[self.handle_geom]
        tcp = d.site_xpos[self.idx.tcp_site]  # [2, 3]
        held = jnp.any(self.held(d))
        above = pan[2] > COUNTER_TOP
        over = jnp.logical_and(jnp.linalg.norm(pan[:2] - jnp.asarray(HOB_CENTER[:2], jnp.float32)) < 0.10, above)
        return jnp.stack([
            jnp.min(jnp.linalg.norm(tcp - handle, axis=-1)) < 0.03,
            held,
            jnp.logical_and(held, pan[2] > PAN_START_Z + 0.03),
            pan[0] < CABINET_FRONT - 0.10,
            above,
            over,
            self.on_hob(d),
        ])

    def fail(self, data) -> jax.Array:
        return jnp.logical_or(robot.touching(data, self.mask_floor), self.pan_pos(data)[2] < FALL_Z)
