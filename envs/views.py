"""Pictures of an MJX task's cameras at any resolution, for videos and figures.

``render_views(env, state, size=256)`` renders the env's cameras (``env.camera_names``: the
pixel observation's cameras, by default "head", "left_wrist", "right_wrist") with the same
ray-cast renderer and shading as the pixel observation (:mod:`envs.cameras`), only larger; at
the observation's size it returns exactly ``state.obs["pixels"]``. It takes a state of either obs
mode, batched (BatchEnv) or not, and like the observation it shows the scene at ``data.qpos``
(poses recomputed with ``mjx.kinematics`` + ``mjx.camlight``). The renderer is built and jitted
once per (env, size, cameras) and cached on the env.
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import numpy as np
from mujoco import mjx

from envs.cameras import CameraConfig, make_renderer

__all__ = ["render_views"]


def current_poses(mx: Any, data: Any) -> Any:
    """``data`` with geom and camera poses recomputed from its qpos / mocap (what the renderer
    reads). After ``mjx.step`` the stored poses are those at the start of the last substep."""
    return mjx.camlight(mx, mjx.kinematics(mx, data))


def _renderer(env: Any, size: int, names: tuple[str, ...]):
    cache = env.__dict__.setdefault("_view_renderers", {})
    key = (size, names)
    if key not in cache:
        cfg = CameraConfig(names=names, height=size, width=size)
        one = make_renderer(env.mj_model, env.mx, cfg)
        def f(d):
            return one(current_poses(env.mx, d))[0]

        single = jax.jit(f)
        batched = jax.jit(jax.vmap(f))
        cache[key] = (single, batched)
    return cache[key]


def render_views(
    env: Any, state: Any, size: int = 256, camera_names: Sequence[str] | None = None
) -> np.ndarray:
    """RGB views of ``state`` (an ``envs.core.State`` or an ``mjx.Data``) from the env's cameras:
    uint8 [cams, size, size, 3], or [B, cams, size, size, 3] for a batched state (BatchEnv).

    ``camera_names`` overrides ``env.camera_names``. Raises ValueError for a size < 1 or an
    unknown camera."""
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 1:
        raise ValueError(f"size must be a positive integer, got {size!r}")
    names = tuple(env.camera_names if camera_names is None else camera_names)
    data = getattr(state, "data", state)
    single, batched = _renderer(env, int(size), names)
    fn = batched if np.ndim(data.qpos) == 2 else single
    return np.asarray(fn(data))
