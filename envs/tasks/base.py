"""Shared machinery of the MJX tasks: option checking, model compilation, reset, stepping.

A task subclasses :class:`MJXTask` and supplies ``build_mjcf()``, ``init_data(key, data)``,
``privileged(data)``, ``success(data)`` and ``fail(data)``; everything else (action mapping,
substeps in ``lax.scan``, NaN guard, bookkeeping) lives here.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs import robot
from envs.cameras import CameraConfig, make_renderer
from envs.core import Env, Obs, State, substep_scan
from envs.views import current_poses

OBS_MODES = ("state", "pixels")
DEFAULT_CAMERAS = robot.camera_names()  # ("head", "left_wrist", "right_wrist")
DEFAULT_IMAGE_SIZE = 84


def _check_int(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"option {name!r} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _check_float(name: str, value: Any, low: float, high: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ValueError(f"option {name!r} must be a number in ({low}, {high}], got {value!r}")
    v = float(value)
    if not (low < v <= high):
        raise ValueError(f"option {name!r} must be a number in ({low}, {high}], got {value!r}")
    return v


def _check_cameras(value: Any, available: list[str]) -> tuple[str, ...]:
    names = (value,) if isinstance(value, str) else value
    ok = isinstance(names, (tuple, list)) and len(names) > 0 and all(isinstance(n, str) for n in names)
    if not ok:
        raise ValueError(
            f"option 'camera_names' must be a non-empty sequence of camera names from {available}, got {value!r}"
        )
    bad = [n for n in names if n not in available]
    if bad:
        raise ValueError(f"option 'camera_names': unknown camera(s) {bad}; cameras: {available}")
    return tuple(names)


class MJXTask(Env):
    """Base class of the MJX tasks (single env, pure ``reset`` / ``step``).

    Options (keyword-only):
      obs: "state" (default): ``{"proprio": f32[31], "privileged": f32[O]}``; or "pixels":
        ``{"proprio": f32[31], "pixels": uint8[cams, S, S, 3]}`` (no "privileged"), RGB from the
        ray-cast renderer of :mod:`envs.cameras`, built once here.
      camera_names: cameras of the pixel observation, in order (default ``DEFAULT_CAMERAS``:
        "head", "left_wrist", "right_wrist"). Checked in both modes; in state mode they are only
        the default of :func:`envs.views.render_views`.
      image_size: S, the square image side in pixels (int >= 8, default 84; pixel mode only).
      substeps: physics steps per control step (default: the task's; the timestep stays).
      timestep: physics timestep in seconds (default: the task's).
    ``control_dt`` = substeps * timestep. The action's base-delta bounds use the task's nominal
    substep count, whatever ``substeps`` is, so an action means the same under overrides.
    """

    name = "mjx_task"
    default_substeps = 5
    default_timestep = 0.004
    nominal_substeps = 5  # N in BiGym's base bounds
    use_z = True
    option_names = ("obs", "substeps", "timestep", "camera_names", "image_size")

    def __init__(self, **options: Any):
        unknown = sorted(set(options) - set(self.option_names))
        if unknown:
            raise ValueError(
                f"unknown option(s) {unknown} for task {self.name!r}; valid options: {list(self.option_names)}"
            )
        obs = options.get("obs", "state")
        if obs not in OBS_MODES:
            raise ValueError(f"option 'obs' must be one of {list(OBS_MODES)}, got {obs!r}")
        self.obs_mode = obs
        self.image_size = _check_int("image_size", options.get("image_size", DEFAULT_IMAGE_SIZE), 8)
        self.substeps = _check_int("substeps", options.get("substeps", self.default_substeps), 1)
        self.timestep = _check_float("timestep", options.get("timestep", self.default_timestep), 0.0, 0.05)
        self.control_dt = self.substeps * self.timestep
        self.config = {"task": self.name, "obs": obs, "substeps": self.substeps, "timestep": self.timestep}

        self.xml = self.build_mjcf()
        self.mj_model = mujoco.MjModel.from_xml_string(self.xml)
        self.mj_model.opt.timestep = self.timestep
        self.mx = mjx.put_model(self.mj_model)
        self.idx = robot.RobotIndex.from_model(self.mj_model)
        self.layout = robot.ActionLayout(base_scale=float(self.nominal_substeps), use_z=self.use_z)
        self._data0 = mjx.make_data(self.mx)
        available = [self.mj_model.camera(i).name for i in range(self.mj_model.ncam)]
        self.camera_names = _check_cameras(options.get("camera_names", DEFAULT_CAMERAS), available)
        self.renderer = None
        if obs == "pixels":
            self.config.update(camera_names=list(self.camera_names), image_size=self.image_size)
            size = self.image_size
            self.camera_config = CameraConfig(names=self.camera_names, height=size, width=size)
            # render(data) -> (rgb uint8 [cams, S, S, 3], depth); depth is unused (XLA drops it)
            self.renderer = make_renderer(self.mj_model, self.mx, self.camera_config)
        self.setup()

    # ---- to implement ---------------------------------------------------------------------
    def build_mjcf(self) -> str:
        raise NotImplementedError

    def setup(self) -> None:
        """Called after the model is compiled (look up ids, contact masks...)."""

    def init_data(self, key: jax.Array, data: Any) -> Any:
        """Randomised initial qpos / mocap / ctrl (before ``mjx.forward``)."""
        raise NotImplementedError

    def privileged(self, data: Any) -> jax.Array:
        raise NotImplementedError

    def success(self, data: Any) -> jax.Array:
        raise NotImplementedError

    def fail(self, data: Any) -> jax.Array:
        return jnp.zeros((), bool)

    # ---- protocol -------------------------------------------------------------------------
    @property
    def action_size(self) -> int:
        return robot.ACTION_SIZE

    def body_id(self, name: str) -> int:
        i = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, name)
        if i < 0:
            raise KeyError(name)
        return i

    def geom_id(self, name: str) -> int:
        i = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_GEOM, name)
        if i < 0:
            raise KeyError(name)
        return i

    def robot_reset_data(self, data: Any) -> Any:
        """The fixed robot start pose (base at the origin, arms at zero, grippers open)."""
        q = jnp.asarray(robot.initial_qpos(self.mj_model, self.idx))
        ctrl = jnp.asarray(robot.initial_ctrl(self.mj_model, self.idx))
        return data.replace(qpos=q, qvel=jnp.zeros_like(data.qvel), ctrl=ctrl)

    def observe(self, data: Any) -> Obs:
        """The observation, less the pixels in pixel mode (:meth:`render_obs` adds them)."""
        if self.obs_mode == "pixels":
            return {"proprio": jnp.nan_to_num(robot.proprio(data, self.idx))}
        return {
            "proprio": jnp.nan_to_num(robot.proprio(data, self.idx)),
            "privileged": jnp.nan_to_num(self.privileged(data).astype(jnp.float32)),
        }

    def render_obs(self, state: State) -> State:
        """Pixel mode: add ``obs["pixels"]``, the scene at ``state.data.qpos`` (poses recomputed:
        after ``mjx.step`` ``data``'s poses are one substep old). State mode: identity."""
        if self.renderer is None:
            return state
        rgb, _ = self.renderer(current_poses(self.mx, state.data))
        return state.replace(obs={**state.obs, "pixels": rgb})

    def _info(self, fail: jax.Array, nan: jax.Array) -> dict[str, jax.Array]:
        return {"fail": jnp.asarray(fail, bool), "physics_nan": jnp.asarray(nan, bool)}

    def reset(self, key: jax.Array) -> State:
        return self.render_obs(self.reset_unrendered(key))

    def step(self, state: State, action: jax.Array) -> State:
        return self.render_obs(self.step_unrendered(state, action))

    def reset_unrendered(self, key: jax.Array) -> State:
        key, k_init = jax.random.split(key)
        d = self.robot_reset_data(self._data0)
        d = self.init_data(k_init, d)
        # positions, cameras and contacts only: enough for observations (camlight sets the
        # camera poses: all cameras are fixed to bodies, so it needs no com_pos) and success / fail
        # checks; mjx.step recomputes everything else from qpos / qvel / ctrl (half the compile
        # time of a full mjx.forward, and BatchEnv evaluates reset on every step under vmap).
        d = mjx.kinematics(self.mx, d)
        d = mjx.camlight(self.mx, d)
        d = mjx.collision(self.mx, d)
        f = jnp.zeros((), bool)
        return self.initial_state(d, self.observe(d), key, info=self._info(f, f))

    def physics(self, data: Any) -> Any:
        return substep_scan(lambda d: mjx.step(self.mx, d), data, self.substeps)

    def step_unrendered(self, state: State, action: jax.Array) -> State:
        d = state.data
        d = d.replace(ctrl=self.layout.apply(d.ctrl, action, self.idx))
        d = self.physics(d)
        nan = ~(jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel)))
        success = jnp.logical_and(self.success(d), ~nan)
        fail = jnp.logical_or(self.fail(d), nan)
        return self.finish_step(
            state, d, self.observe(d), success, fail, info=self._info(fail & ~success, nan)
        )
