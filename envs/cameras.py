"""Batched ray-cast RGB + depth cameras for MJX scenes, in pure JAX (CPU and GPU).

One primary ray per pixel, intersected against every visible geom of the scene, the nearest hit
coloured by its geom's colour under simple Lambert shading from one fixed directional light:

    rgb = colour(geom) * (ambient + diffuse * max(0, n . l) + headlight * max(0, -n . d))

(n: unit surface normal at the hit, l: unit direction towards the light, d: the ray direction;
the headlight term, like MuJoCo's default headlight, keeps faces turned to the camera but away
from the light readable); the background colour on a miss.

There are no shadows, reflections, textures or anti-aliasing: this is a cheap "geom colour" image,
enough for a policy to see where the parts of the scene are.

Usage::

    render = make_renderer(mj_model, mjx_model, CameraConfig(names=("head",), height=84, width=84))
    rgb, depth = render(data)                  # one env: uint8 [cams, H, W, 3], f32 [cams, H, W]
    rgb, depth = jax.vmap(render)(data_batch)  # [B, cams, H, W, 3], [B, cams, H, W]
    batch_render = make_batch_renderer(mj_model, mjx_model, config)  # vmap + optional env chunks

What ``data`` must hold: ``geom_xpos``, ``geom_xmat``, ``cam_xpos``, ``cam_xmat``. ``mjx.step``
and ``mjx.forward`` fill them all (after ``mjx.step`` they are the poses at the start of the last
substep: one substep old, fine for observations); ``mjx.kinematics`` alone leaves the camera
poses at zero — follow it with ``mjx.camlight(m, mjx.com_pos(m, d))``.

Conventions (MuJoCo's): a camera looks along -z of its frame, +y is image up, +x image right;
``cam_fovy`` is the vertical field of view in degrees; the horizontal one follows from W / H.
Row 0 of the image is the top. Depth is the z-depth along the optical axis (what MuJoCo's depth
renderer returns, in metres), ``config.far`` on a miss and clipped to ``far``.

Colour of a geom follows MuJoCo's rule: the material's rgba when the geom has a material and its
own rgba is MuJoCo's default (0.5, 0.5, 0.5, 1); otherwise the geom's rgba. Geoms whose alpha is 0
are invisible (decided once, from ``mj_model``); colours and sizes are read from the MJX model
at call time, so per-env colour randomisation works by passing a (vmapped) ``model``.

Backends (``CameraConfig.backend``)
-----------------------------------
``"fused"`` (default): our own intersection code, written as elementwise array expressions so that
XLA fuses the per-(ray, geom) work into a few kernels that read a ray, loop over geoms in registers
and write one (distance, geom id) per ray. Only *entering* hits at distance >= ``near`` count, so
a camera placed inside a geom (e.g. inside its own wrist link) sees through that geom, as with
back-face culling in a rasteriser. Mesh / hfield / sdf geoms are drawn as their local bounding box.

``"mjx"``: per-pixel ``jax.vmap(mujoco.mjx.ray)`` (MuJoCo's reference ray caster) for the hit
distance and geom, plus our own cylinder test (``mjx.ray`` has none: cylinders would be
invisible), then the same shading. It accepts exiting hits (a camera inside a geom sees its inside)
and ignores ``near``; it needs at least one material in the model (mjx.ray raises IndexError
otherwise). Kept as the reference the tests compare against.

Where the cost goes (measured: experiments/results/render_throughput.json)
-------------------------------------------------------------------------
Work is ``rays x visible geoms``: B envs x cams x H x W rays, each tested against every visible
geom (no acceleration structure: with ~20-100 primitive geoms a flat loop is what a GPU does best).
Per (ray, geom): 9 FMAs to rotate the ray into the geom frame plus the shape test (~15 flops for a
plane or sphere, ~60 for a box or capsule). At batch 4096 x 3 cams x 84 x 84 that is 87M rays; with
50 geoms ~4e9 ray-geom tests, i.e. a few hundred GFLOP — compute-bound on an H100 if fused, and
memory-bound (an [rays, geoms] array per intermediate) if not, which is what the ``"mjx"`` backend
does. The shading pass afterwards is per ray (a gather of the hit geom's pose + ~50 flops) and is
small. Ways to make it cheaper: fewer visible geoms (put small or hidden geoms in a group that
``geomgroup`` turns off), fewer cameras, smaller images. Memory: the outputs are 7 bytes per pixel
(rgb + f32 depth; depth is dropped by XLA if unused) plus a few f32 per ray of intermediates
(~40 bytes/ray: ~3.5 GB at 87M rays). ``env_chunk`` renders the batch in chunks of that many envs
(``lax.map``) to cap it; it costs speed (4096 envs in chunks of 1024: 44 ms instead of 34 ms on an
H100), so leave it off unless memory runs short.

On an H100 (jax 0.11.2), 3 cameras x 84x84 RGB+depth, saucepan_to_hob scene (46 visible geoms:
33 boxes, 7 capsules, 5 spheres, 1 plane): 250k camera frames/s at 64 envs, 296k at 1024, 366k at
4096 (34 ms per call, = 122k env steps/s with 3 cameras); the "mjx" backend 50-63k frames/s (and
44 GB scratch allocations at 4096 envs). A 30-geom scene: 730k frames/s at 1024 envs. The cost
grows with the visible geom count (boxes are the dearest test); on the 2-core CPU: ~240 frames/s.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

__all__ = ["CameraConfig", "make_renderer", "make_batch_renderer", "pixel_directions"]

# MuJoCo geom type codes (mjtGeom).
_PLANE, _HFIELD, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX, _MESH, _SDF = range(9)
_AABB = -1  # our pseudo-type: a geom drawn as its local bounding box (mesh, hfield, sdf)
_BIG = 1e30
_EPS = 1e-9
_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Static camera settings (hashable: changing any field means a new compiled function)."""

    names: tuple[str, ...] = ("head", "left_wrist", "right_wrist")
    """MJCF camera names, in output order."""
    height: int = 84
    """Image height in pixels."""
    width: int = 84
    """Image width in pixels."""
    light_dir: tuple[float, float, float] = (0.3, -0.2, 1.0)
    """World-frame direction *towards* the (directional) light; normalised internally."""
    ambient: float = 0.3
    """Ambient shading term (fraction of the geom colour seen everywhere)."""
    diffuse: float = 0.55
    """Lambert term weight: colour * (ambient + diffuse * max(0, n . l) + headlight * ...)."""
    headlight: float = 0.25
    """Weight of a light at the camera: + headlight * max(0, -n . ray_dir). 0 turns it off."""
    background: tuple[float, float, float] = (0.62, 0.75, 0.9)
    """RGB in [0, 1] of pixels whose ray hits nothing."""
    geomgroup: tuple[int, ...] = (1, 1, 1, 0, 0, 0)
    """Visibility per geom group 0..5 (1 = drawn), like ``mjx.ray``'s ``geomgroup`` and MuJoCo's
    default viewer (groups 0-2 shown). Groups past the tuple's end are hidden."""
    near: float = 0.01
    """Hits closer than this are ignored ("fused" backend)."""
    far: float = 10.0
    """Depth on a miss; depth is clipped to it."""
    backend: str = "fused"
    """"fused" (our fused intersection code) or "mjx" (vmapped ``mujoco.mjx.ray``)."""
    env_chunk: int | None = None
    """``make_batch_renderer`` only: render this many envs at a time (``lax.map``) to bound
    memory; None renders the whole batch in one vmap."""

    def __post_init__(self):
        if self.backend not in ("fused", "mjx"):
            raise ValueError(f"backend must be 'fused' or 'mjx', got {self.backend!r}")
        if self.height < 1 or self.width < 1:
            raise ValueError(f"image size must be positive, got {self.height}x{self.width}")


# ---------------------------------------------------------------------------------------------
# Static precomputation (NumPy, once per renderer)
# ---------------------------------------------------------------------------------------------


def pixel_directions(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """Unit ray directions in the camera frame for each pixel centre: f32 [H*W, 3], row-major
    from the top-left pixel. Camera looks along -z, +y up, +x right; ``fovy_deg`` is vertical."""
    half_h = np.tan(np.deg2rad(fovy_deg) / 2.0)
    half_w = half_h * width / height
    u = ((np.arange(width) + 0.5) / width * 2.0 - 1.0) * half_w  # left -> right
    v = (1.0 - (np.arange(height) + 0.5) / height * 2.0) * half_h  # top -> bottom
    x, y = np.meshgrid(u, v)  # [H, W]
    d = np.stack([x, y, -np.ones_like(x)], axis=-1).reshape(-1, 3)
    return (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)


def _visible_geoms(m: mujoco.MjModel, geomgroup: tuple[int, ...]) -> np.ndarray:
    mask = np.zeros(max(6, len(geomgroup)), bool)
    mask[: len(geomgroup)] = np.asarray(geomgroup, bool)
    group = np.clip(m.geom_group, 0, len(mask) - 1)
    vis = mask[group] & (m.geom_group >= 0) & (m.geom_group < len(geomgroup))
    alpha = m.geom_rgba[:, 3].copy()
    if m.nmat:
        has_mat = m.geom_matid >= 0
        default = np.all(m.geom_rgba == _DEFAULT_RGBA, axis=1)
        use_mat = has_mat & default
        alpha = np.where(use_mat, m.mat_rgba[np.maximum(m.geom_matid, 0), 3], alpha)
    vis &= alpha > 0
    return np.nonzero(vis)[0]


def _type_groups(m: mujoco.MjModel, ids: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """Visible geoms split by intersection routine: [(type, geom ids)]."""
    t = m.geom_type[ids]
    groups = []
    for code in (_PLANE, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX):
        sel = ids[t == code]
        if sel.size:
            groups.append((code, sel))
    sel = ids[np.isin(t, (_HFIELD, _MESH, _SDF))]
    if sel.size:
        groups.append((_AABB, sel))
    return groups


# ---------------------------------------------------------------------------------------------
# Shape tests. Shape-polymorphic: o*, d* (ray origin / direction in the geom frame, components)
# and the size parameters broadcast together; the result is the entering hit distance, _BIG on a
# miss. Directions are unit length in the geom frame (geom rotations are orthonormal).
# ---------------------------------------------------------------------------------------------


def _sel(valid, t):
    return jnp.where(valid, t, _BIG)


def _hit_plane(o, d, size, near):
    ox, oy, oz = o
    dx, dy, dz = d
    sx, sy = size[0], size[1]
    t = -oz / jnp.where(dz < -_EPS, dz, -1.0)
    valid = (dz < -_EPS) & (t >= near)  # front face only
    valid &= (sx <= 0) | (jnp.abs(ox + t * dx) <= sx)
    valid &= (sy <= 0) | (jnp.abs(oy + t * dy) <= sy)
    return _sel(valid, t)


def _hit_sphere_at(ox, oy, oz, dx, dy, dz, r, near):
    b = ox * dx + oy * dy + oz * dz
    c = ox * ox + oy * oy + oz * oz - r * r
    disc = b * b - c
    t = -b - jnp.sqrt(jnp.maximum(disc, 0.0))
    return t, (disc >= 0) & (t >= near)


def _hit_sphere(o, d, size, near):
    t, valid = _hit_sphere_at(*o, *d, size[0], near)
    return _sel(valid, t)


def _hit_ellipsoid(o, d, size, near):
    ox, oy, oz = (o[i] / size[i] for i in range(3))
    dx, dy, dz = (d[i] / size[i] for i in range(3))
    a = dx * dx + dy * dy + dz * dz
    b = ox * dx + oy * dy + oz * dz
    c = ox * ox + oy * oy + oz * oz - 1.0
    disc = b * b - a * c
    t = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / a
    return _sel((disc >= 0) & (t >= near), t)


def _hit_side(o, d, r, h, near):
    """Round side of a z-aligned cylinder of radius r and half-height h."""
    ox, oy, oz = o
    dx, dy, dz = d
    a = dx * dx + dy * dy
    b = ox * dx + oy * dy
    c = ox * ox + oy * oy - r * r
    disc = b * b - a * c
    a_safe = jnp.maximum(a, _EPS)
    t = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / a_safe
    valid = (a > _EPS) & (disc >= 0) & (t >= near) & (jnp.abs(oz + t * dz) <= h)
    return _sel(valid, t)


def _hit_capsule(o, d, size, near):
    r, h = size[0], size[1]
    ox, oy, oz = o
    dx, dy, dz = d
    t = _hit_side(o, d, r, h, near)
    t_top, v_top = _hit_sphere_at(ox, oy, oz - h, dx, dy, dz, r, near)
    v_top &= oz + t_top * dz >= h
    t_bot, v_bot = _hit_sphere_at(ox, oy, oz + h, dx, dy, dz, r, near)
    v_bot &= oz + t_bot * dz <= -h
    return jnp.minimum(t, jnp.minimum(_sel(v_top, t_top), _sel(v_bot, t_bot)))


def _hit_cylinder(o, d, size, near):
    r, h = size[0], size[1]
    ox, oy, oz = o
    dx, dy, dz = d
    t = _hit_side(o, d, r, h, near)
    dz_safe = jnp.where(jnp.abs(dz) > _EPS, dz, _EPS)
    out = t
    for sign in (1.0, -1.0):  # top cap (entered going down), bottom cap (entered going up)
        tc = (sign * h - oz) / dz_safe
        px, py = ox + tc * dx, oy + tc * dy
        valid = (sign * dz < -_EPS) & (tc >= near) & (px * px + py * py <= r * r)
        out = jnp.minimum(out, _sel(valid, tc))
    return out


def _hit_box(o, d, size, near):
    t_in = jnp.full(jnp.broadcast_shapes(*(jnp.shape(x) for x in (*o, *d, size[0]))), -_BIG)
    t_out = jnp.full_like(t_in, _BIG)
    for k in range(3):
        inv = 1.0 / jnp.where(d[k] >= 0, jnp.maximum(d[k], _EPS), jnp.minimum(d[k], -_EPS))
        t1 = (-size[k] - o[k]) * inv
        t2 = (size[k] - o[k]) * inv
        t_in = jnp.maximum(t_in, jnp.minimum(t1, t2))
        t_out = jnp.minimum(t_out, jnp.maximum(t1, t2))
    return _sel((t_in <= t_out) & (t_in >= near), t_in)


_HIT = {
    _PLANE: _hit_plane,
    _SPHERE: _hit_sphere,
    _CAPSULE: _hit_capsule,
    _ELLIPSOID: _hit_ellipsoid,
    _CYLINDER: _hit_cylinder,
    _BOX: _hit_box,
    _AABB: _hit_box,  # origin shifted by the aabb centre beforehand
}


def _normal_local(code, p, size):
    """Outward normal (unnormalised) at local surface point p for geoms of type ``code`` (array);
    zero vector for types we don't model (the caller falls back to -ray direction)."""
    px, py, pz = p
    sx, sy, sz = size
    zero = jnp.zeros_like(px)
    one = jnp.ones_like(px)
    # capsule: from the segment axis; cylinder: cap or side, whichever surface is closer
    cz = pz - jnp.clip(pz, -sy, sy)
    rr = jnp.sqrt(px * px + py * py)
    on_cap = (sy - jnp.abs(pz)) < (sx - rr)
    # box: the face the point is closest to
    ex, ey, ez = sx - jnp.abs(px), sy - jnp.abs(py), sz - jnp.abs(pz)
    bx = (ex <= ey) & (ex <= ez)
    by = ~bx & (ey <= ez)
    bz = ~bx & ~by
    box = (jnp.where(bx, jnp.sign(px), 0.0), jnp.where(by, jnp.sign(py), 0.0),
           jnp.where(bz, jnp.sign(pz), 0.0))
    safe = [jnp.where(s > 0, s, 1.0) for s in size]
    cases = {
        _PLANE: (zero, zero, one),
        _SPHERE: (px, py, pz),
        _CAPSULE: (px, py, cz),
        _ELLIPSOID: (px / safe[0] ** 2, py / safe[1] ** 2, pz / safe[2] ** 2),
        _CYLINDER: (jnp.where(on_cap, 0.0, px), jnp.where(on_cap, 0.0, py),
                    jnp.where(on_cap, jnp.sign(pz), 0.0)),
        _BOX: box,
    }
    out = [zero, zero, zero]
    for c, n in cases.items():
        is_c = code == c
        out = [jnp.where(is_c, n_i, o_i) for n_i, o_i in zip(n, out)]
    return out


# ---------------------------------------------------------------------------------------------
# Renderer
# ---------------------------------------------------------------------------------------------


def _matvec_t(mat, v):
    """mat^T @ v for mat [..., 3, 3], v tuple of 3 arrays -> tuple of 3 (elementwise, fusable)."""
    return tuple(mat[..., 0, k] * v[0] + mat[..., 1, k] * v[1] + mat[..., 2, k] * v[2]
                 for k in range(3))


def _matvec(mat, v):
    """mat @ v, same conventions as :func:`_matvec_t`."""
    return tuple(mat[..., k, 0] * v[0] + mat[..., k, 1] * v[1] + mat[..., k, 2] * v[2]
                 for k in range(3))


def _min_with_id(t: jax.Array, ids: jax.Array, axis: int) -> tuple[jax.Array, jax.Array]:
    """(min over the last axis, ids at the argmin) in one variadic reduction, so that ``t`` (the
    whole intersection computation) is evaluated once inside the reduce kernel rather than once
    for a min and again for an argmin."""

    def pick(a, b):
        closer = b[0] < a[0]
        return jnp.where(closer, b[0], a[0]), jnp.where(closer, b[1], a[1])

    idb = jnp.broadcast_to(ids, t.shape)
    init = (jnp.array(_BIG, t.dtype), jnp.array(-1, jnp.int32))
    return jax.lax.reduce((t, idb), init, pick, (axis % t.ndim,))


def _geom_colors(m: mujoco.MjModel, model: Any) -> jax.Array:
    """f32 [ngeom, 3] colour per geom under MuJoCo's material/rgba precedence rule."""
    rgba = jnp.asarray(model.geom_rgba)[:, :3]
    if not m.nmat:
        return rgba
    matid = jnp.asarray(model.geom_matid)
    default = jnp.all(jnp.asarray(model.geom_rgba) == _DEFAULT_RGBA, axis=1)
    mat_rgb = jnp.asarray(model.mat_rgba)[jnp.maximum(matid, 0), :3]
    return jnp.where(((matid >= 0) & default)[:, None], mat_rgb, rgba)


def make_renderer(
    mj_model: mujoco.MjModel, mjx_model: Any, config: CameraConfig = CameraConfig()
) -> Callable[..., tuple[jax.Array, jax.Array]]:
    """Build ``render(data, model=None) -> (rgb uint8 [cams, H, W, 3], depth f32 [cams, H, W])``
    for one env. Pure and jittable; vmap it over envs (or use :func:`make_batch_renderer`).

    ``mj_model`` supplies the static structure (camera ids and fovy, which geoms are visible and
    their types); ``mjx_model`` (or the ``model`` passed at call time) the traced colours and
    sizes. Raises ValueError for an unknown camera name."""
    cfg = config
    names = [mj_model.camera(i).name for i in range(mj_model.ncam)]
    cam_ids = []
    for n in cfg.names:
        if n not in names:
            raise ValueError(f"camera {n!r} not in model; cameras: {names}")
        cam_ids.append(names.index(n))
    cam_ids = np.asarray(cam_ids, np.int32)
    H, W, C = cfg.height, cfg.width, len(cam_ids)
    # [C, P, 3] unit pixel directions in each camera's frame
    d_cam = np.stack([pixel_directions(float(mj_model.cam_fovy[i]), H, W) for i in cam_ids])
    zscale = -d_cam[..., 2]  # z-depth = distance * zscale
    light = np.asarray(cfg.light_dir, np.float32)
    light = light / max(np.linalg.norm(light), 1e-12)
    background = np.asarray(cfg.background, np.float32)

    visible = _visible_geoms(mj_model, cfg.geomgroup)
    groups = _type_groups(mj_model, visible)
    geom_code = np.asarray(mj_model.geom_type, np.int32)
    aabb_center = np.asarray(mj_model.geom_aabb[:, :3], np.float32)
    aabb_half = np.asarray(mj_model.geom_aabb[:, 3:], np.float32)
    cyl_ids = visible[mj_model.geom_type[visible] == _CYLINDER]
    if cfg.backend == "mjx":
        if mj_model.nmat == 0:
            raise ValueError("backend='mjx' needs at least one material in the model (mjx.ray "
                             "indexes mat_rgba); add one, or use backend='fused'")
        from mujoco import mjx  # noqa: PLC0415  (heavy import only where needed)

    def trace_group(code, ids, data, model, cam_pos, dirs):
        """Nearest entering hit over the geoms ``ids`` of type ``code``: (t [C, P], gid [C, P])."""
        xpos = data.geom_xpos[ids]  # [n, 3]
        xmat = data.geom_xmat[ids]  # [n, 3, 3]
        if code == _AABB:
            size = tuple(jnp.asarray(aabb_half[ids, k]) for k in range(3))
            center = jnp.asarray(aabb_center[ids])
            xpos = xpos + jnp.einsum("nij,nj->ni", xmat, center)
        else:
            gsize = jnp.asarray(model.geom_size)[ids]
            size = tuple(gsize[:, k] for k in range(3))
        # Geoms on the leading axis, [n, C, P]: the min-reduction runs down columns, one thread
        # per ray looping over the geoms (3.8x faster on an H100 than geoms last, [C, P, n]).
        rel = cam_pos[None, :, :] - xpos[:, None, :]  # [n, C, 3]
        dw = tuple(dirs[None, ..., k] for k in range(3))  # [1, C, P]
        if code == _SPHERE:  # rotation-invariant: test in the world frame
            o, dl = tuple(rel[..., k][:, :, None] for k in range(3)), dw
        else:
            o = _matvec_t(xmat[:, None], tuple(rel[..., k] for k in range(3)))  # [n, C]
            o = tuple(x[:, :, None] for x in o)  # one origin per (geom, camera), shared by rays
            dl = _matvec_t(xmat[:, None, None], dw)  # [n, C, P]
        size = tuple(jnp.asarray(x)[:, None, None] for x in size)
        t = _HIT[code](o, dl, size, cfg.near)  # [n, C, P]
        return _min_with_id(t, jnp.asarray(ids, jnp.int32)[:, None, None], axis=0)

    def trace_fused(data, model, cam_pos, dirs):
        best_t = jnp.full(dirs.shape[:-1], _BIG)
        best_g = jnp.full(dirs.shape[:-1], -1, jnp.int32)
        for code, ids in groups:  # one vectorised pass per geom type, then the nearest
            t, g = trace_group(code, ids, data, model, cam_pos, dirs)
            closer = t < best_t
            best_t = jnp.where(closer, t, best_t)
            best_g = jnp.where(closer, g, best_g)
        return best_t, best_g

    def trace_mjx(data, model, cam_pos, dirs):
        def one(pnt, vec):
            return mjx.ray(model, data, pnt, vec, geomgroup=cfg.geomgroup)

        dist, gid = jax.vmap(jax.vmap(one, in_axes=(None, 0)), in_axes=(0, 0))(cam_pos, dirs)
        miss = gid < 0
        t = jnp.where(miss, _BIG, dist)
        gid = gid.astype(jnp.int32)
        if cyl_ids.size:  # mjx.ray has no cylinder test
            tc, gc = trace_group(_CYLINDER, cyl_ids, data, model, cam_pos, dirs)
            closer = tc < t
            t = jnp.where(closer, tc, t)
            gid = jnp.where(closer, gc, gid)
        return t, gid

    trace = trace_mjx if cfg.backend == "mjx" else trace_fused

    def render(data: Any, model: Any = None) -> tuple[jax.Array, jax.Array]:
        model = mjx_model if model is None else model
        cam_pos = data.cam_xpos[cam_ids]  # [C, 3]
        cam_mat = data.cam_xmat[cam_ids]  # [C, 3, 3]
        dc = tuple(jnp.asarray(d_cam[..., k]) for k in range(3))  # [C, P]
        dirs = jnp.stack(_matvec(cam_mat[:, None], dc), axis=-1)  # [C, P, 3] world
        t, gid = trace(data, model, cam_pos, dirs)
        hit = gid >= 0
        g = jnp.maximum(gid, 0)
        t = jnp.where(hit, t, 0.0)

        # shading: normal at the hit point, from the hit geom's frame
        xpos = data.geom_xpos[g]  # [C, P, 3]
        xmat = data.geom_xmat[g]  # [C, P, 3, 3]
        hitp = cam_pos[:, None, :] + t[..., None] * dirs
        p = _matvec_t(xmat, tuple(hitp[..., k] - xpos[..., k] for k in range(3)))
        size = jnp.asarray(model.geom_size)[g]
        n_l = _normal_local(jnp.asarray(geom_code)[g], p, tuple(size[..., k] for k in range(3)))
        n = _matvec(xmat, n_l)
        norm = jnp.sqrt(n[0] ** 2 + n[1] ** 2 + n[2] ** 2)
        dvec = tuple(dirs[..., k] for k in range(3))
        use = norm > 1e-12
        inv = 1.0 / jnp.where(use, norm, 1.0)
        n = tuple(jnp.where(use, n_i * inv, -d_i) for n_i, d_i in zip(n, dvec))
        facing = n[0] * dvec[0] + n[1] * dvec[1] + n[2] * dvec[2]
        n = tuple(jnp.where(facing > 0, -n_i, n_i) for n_i in n)
        facing = -jnp.abs(facing)  # n . d after the flip (<= 0)
        lambert = jnp.maximum(n[0] * light[0] + n[1] * light[1] + n[2] * light[2], 0.0)
        shade = cfg.ambient + cfg.diffuse * lambert + cfg.headlight * jnp.maximum(-facing, 0.0)
        color = _geom_colors(mj_model, model)[g] * shade[..., None]
        color = jnp.where(hit[..., None], color, jnp.asarray(background))
        rgb = jnp.round(jnp.clip(color, 0.0, 1.0) * 255.0).astype(jnp.uint8)
        depth = jnp.where(hit, jnp.minimum(t * jnp.asarray(zscale), cfg.far), cfg.far)
        return rgb.reshape(C, H, W, 3), depth.reshape(C, H, W).astype(jnp.float32)

    return render


def make_batch_renderer(
    mj_model: mujoco.MjModel, mjx_model: Any, config: CameraConfig = CameraConfig()
) -> Callable[[Any], tuple[jax.Array, jax.Array]]:
    """``render(data[B]) -> (rgb uint8 [B, cams, H, W, 3], depth f32 [B, cams, H, W])`` over a
    batch of ``mjx.Data`` (shared model), in chunks of ``config.env_chunk`` envs if set."""
    one = make_renderer(mj_model, mjx_model, config)

    def render(data: Any) -> tuple[jax.Array, jax.Array]:
        if config.env_chunk is None:
            return jax.vmap(one)(data)
        return jax.lax.map(one, data, batch_size=config.env_chunk)

    return render
