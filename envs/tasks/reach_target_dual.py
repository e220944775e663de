"""reach_target_dual: bring both wrists to their target spheres at the same time.

Scene: the robot and two target spheres (mocap bodies, visual only, radius 0.03) at
(0.5, +0.2, 1.0) (left) and (0.5, -0.2, 1.0) (right), each +- U(0.1) per axis at reset.
No contacts at all (the contact pass is disabled).

Success: both wrist sites (``left_wrist``, ``right_wrist``, at the wrist-roll joints) within
0.1 m of their targets at once. No fail rule. 100 control steps at 50 Hz; 5 physics steps of
4 ms per control step; base DoF x, y, rz (the lift stays at z = 1.0 and ``dz`` is ignored).

Privileged observation f32[12] (see PRIVILEGED_FIELDS): left target, right target,
left wrist - left target, right wrist - right target (world frame, m).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import robot
from envs.tasks.base import MJXTask

TARGET_NOMINAL = np.array([[0.5, 0.2, 1.0], [0.5, -0.2, 1.0]])
TARGET_NOISE = 0.1
SUCCESS_DIST = 0.1
NEAR_DIST = 0.15  # eval/progress/near: both wrists this close (a near miss or better)

PRIVILEGED_FIELDS = (
    ("left_target", 3),
    ("right_target", 3),
    ("left_wrist_to_target", 3),
    ("right_wrist_to_target", 3),
)


class ReachTargetDual(MJXTask):
    name = "reach_target_dual"
    max_episode_steps = 100
    control_hz = 50.0
    default_substeps = 5
    default_timestep = 0.004
    nominal_substeps = 5
    use_z = False

    def build_mjcf(self) -> str:
        asset = """
    <material name="target_left_mat" rgba="0.1 0.8 0.2 0.8"/>
    <material name="target_right_mat" rgba="0.9 0.2 0.1 0.8"/>"""
        bodies = []
        for k, side in enumerate(robot.SIDES):
            p = TARGET_NOMINAL[k]
            bodies.append(
                f'\n    <body name="target_{side}" mocap="true" pos="{p[0]} {p[1]} {p[2]}">'
                f'\n      <geom name="target_{side}" type="sphere" size="0.03" material="target_{side}_mat"/>'
                f"\n    </body>"
            )
        return robot.assemble_scene(
            model_name=self.name,
            timestep=self.timestep,
            asset=asset,
            worldbody="".join(bodies),
            flags='contact="disable"',
        )

    def setup(self) -> None:
        m = self.mj_model
        self.mocap_ids = np.array([m.body_mocapid[self.body_id(f"target_{s}")] for s in robot.SIDES], np.int32)

    def init_data(self, key: jax.Array, data):
        noise = jax.random.uniform(key, (2, 3), minval=-TARGET_NOISE, maxval=TARGET_NOISE)
        targets = jnp.asarray(TARGET_NOMINAL, jnp.float32) + noise
        mocap = data.mocap_pos.at[self.mocap_ids].set(targets)
        return data.replace(mocap_pos=mocap)

    def targets(self, data) -> jax.Array:
        return data.mocap_pos[self.mocap_ids]

    def wrist_errors(self, data) -> jax.Array:
        """[2, 3] wrist - target for left, right."""
        return data.site_xpos[self.idx.wrist_site] - self.targets(data)

    def privileged(self, data) -> jax.Array:
        return jnp.concatenate([self.targets(data).reshape(-1), self.wrist_errors(data).reshape(-1)])

    def success(self, data) -> jax.Array:
        return jnp.all(jnp.linalg.norm(self.wrist_errors(data), axis=-1) < SUCCESS_DIST)

    # near: both wrists within NEAR_DIST (the near-miss band of experiments/diagnostics/
    # reach_misses.py); left_in / right_in: that wrist inside the success radius on its own.
    progress_names = ("near", "left_in", "right_in")

    def progress(self, state) -> jax.Array:
        dist = jnp.linalg.norm(self.wrist_errors(state.data), axis=-1)  # [2] left, right
        return jnp.stack([jnp.all(dist < NEAR_DIST), dist[0] < SUCCESS_DIST, dist[1] < SUCCESS_DIST])
