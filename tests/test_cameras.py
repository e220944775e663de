"""envs.cameras on a hand-written scene whose images we can work out by hand (16x16 pixels).

Camera "head" at (0, 0, 1) looks along +x (image right = -y, up = +z), fovy 60 degrees:
  * a red box (half-size 0.2) centred 2 m ahead on a slide joint along x -> centre pixels red,
    z-depth 1.8 m (the box's front face);
  * a floor plane at z = 0 (blue-grey) seen by the bottom rows, nothing (sky) in the top rows;
  * a green sphere with a *material* (geom rgba left at the default) to the left of the box;
  * a yellow cylinder (which mjx.ray itself cannot see) to the right, a capsule and an ellipsoid
    low down, and a white box in group 3 between the camera and the red box, hidden by default.
Camera "down" at (0, 0, 3) looks straight down at the floor.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs.cameras import CameraConfig, make_batch_renderer, make_renderer, pixel_directions

SCENE = """
<mujoco>
  <default><geom contype="0" conaffinity="0"/></default>
  <asset><material name="green" rgba="0 0.8 0 1"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 1" rgba="0.2 0.5 0.8 1"/>
    <camera name="head" pos="0 0 1" xyaxes="0 -1 0 0 0 1" fovy="60"/>
    <camera name="down" pos="0 0 3" xyaxes="1 0 0 0 1 0" fovy="60"/>
    <body name="target" pos="2 0 1">
      <joint name="slide" type="slide" axis="1 0 0"/>
      <geom name="red_box" type="box" size="0.2 0.2 0.2" rgba="1 0 0 1"/>
    </body>
    <geom name="ball" type="sphere" size="0.2" pos="2 0.8 1" material="green"/>
    <geom name="hidden" type="box" size="0.05 0.05 0.05" pos="1 0 1" group="3" rgba="1 1 1 1"/>
    <geom name="cyl" type="cylinder" size="0.15 0.2" pos="2 -0.8 1" rgba="1 1 0 1"/>
    <geom name="cap" type="capsule" size="0.1 0.2" pos="1.5 0 0.3" rgba="1 0 1 1"/>
    <geom name="ell" type="ellipsoid" size="0.1 0.2 0.3" pos="2 -0.3 0.3" rgba="0 1 1 1"/>
  </worldbody>
</mujoco>
"""
H = W = 16
CFG = CameraConfig(names=("head", "down"), height=H, width=W)


@pytest.fixture(scope="module")
def scene():
    m = mujoco.MjModel.from_xml_string(SCENE)
    mx = mjx.put_model(m)

    @jax.jit
    def forward(qpos):  # the kinematics the renderer reads (cheaper to compile than mjx.forward)
        d = mjx.kinematics(mx, mjx.make_data(mx).replace(qpos=qpos))
        return mjx.camlight(mx, mjx.com_pos(mx, d))

    return m, mx, forward


@pytest.fixture(scope="module")
def rendered(scene):
    m, mx, forward = scene
    render = jax.jit(make_renderer(m, mx, CFG))
    rgb, depth = render(forward(jnp.zeros(1)))
    return np.asarray(rgb), np.asarray(depth)


def _project(point, cam_pos=(0.0, 0.0, 1.0)):
    """(row, col) of a world point for the 'head' camera (looks along +x, right = -y, up = +z)."""
    rel = np.asarray(point) - np.asarray(cam_pos)
    f = (H / 2) / np.tan(np.deg2rad(30.0))
    col = W / 2 + f * (-rel[1]) / rel[0]
    row = H / 2 - f * rel[2] / rel[0]
    return int(row), int(col)


def _shaded(rgb, normal, ray_dir, cfg=CFG):
    l = np.asarray(cfg.light_dir) / np.linalg.norm(cfg.light_dir)
    n = np.asarray(normal, float)
    s = cfg.ambient + cfg.diffuse * max(0.0, n @ l) + cfg.headlight * max(0.0, -(n @ ray_dir))
    return np.round(np.clip(np.asarray(rgb) * s, 0, 1) * 255)


def test_shapes_and_dtypes(rendered):
    rgb, depth = rendered
    assert rgb.shape == (2, H, W, 3) and rgb.dtype == np.uint8
    assert depth.shape == (2, H, W) and depth.dtype == np.float32


def test_pixel_directions_unit_and_centred():
    d = pixel_directions(60.0, 4, 6)
    assert d.shape == (24, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=1e-6)
    assert np.all(d[:, 2] < 0)  # all look along -z
    grid = d.reshape(4, 6, 3)
    assert grid[0, 0, 1] > 0 and grid[-1, 0, 1] < 0  # top row looks up
    assert grid[0, 0, 0] < 0 and grid[0, -1, 0] > 0  # left column looks left
    # vertical half-angle of the outermost pixel centres: atan(tan(30) * 3/4)
    np.testing.assert_allclose(grid[0, 0, 1] / -grid[0, 0, 2], np.tan(np.pi / 6) * 0.75, rtol=1e-5)


def test_centre_sees_red_box_at_analytic_depth(rendered):
    rgb, depth = rendered
    for r in (H // 2 - 1, H // 2):
        for c in (W // 2 - 1, W // 2):
            px = rgb[0, r, c].astype(int)
            assert px[0] > 100 and px[1] < 10 and px[2] < 10, px
            # front face x = 1.8, perpendicular to the optical axis: z-depth is 1.8 everywhere
            np.testing.assert_allclose(depth[0, r, c], 1.8, rtol=1e-5)
    # the shading of that face (normal -x) follows the formula
    d = pixel_directions(60.0, H, W)[(H // 2) * W + W // 2]
    ray = np.array([-d[2], -d[0], d[1]])  # camera (x, y, z) -> world (-z_c, -x_c, y_c)
    np.testing.assert_allclose(rgb[0, H // 2, W // 2], _shaded([1, 0, 0], [-1, 0, 0], ray), atol=1)


def test_floor_below_and_sky_above(rendered):
    rgb, depth = rendered
    bg = np.round(np.asarray(CFG.background) * 255)
    np.testing.assert_array_equal(rgb[0, 0, W // 2], bg)  # top row: sky
    np.testing.assert_allclose(depth[0, 0, W // 2], CFG.far)
    # bottom-left pixel: floor. Analytic distance along the ray from height 1 to z = 0.
    d = pixel_directions(60.0, H, W)[(H - 1) * W + 0]
    ray = np.array([-d[2], -d[0], d[1]])
    t = 1.0 / -ray[2]
    np.testing.assert_allclose(depth[0, H - 1, 0], t * -d[2], rtol=1e-5)
    np.testing.assert_allclose(rgb[0, H - 1, 0], _shaded([0.2, 0.5, 0.8], [0, 0, 1], ray), atol=1)
    # straight down from 3 m: the middle of the "down" image is floor at z-depth 3
    np.testing.assert_allclose(depth[1, 4:12, 4:12], 3.0, rtol=1e-5)
    expected = _shaded([0.2, 0.5, 0.8], [0, 0, 1], [0, 0, -1])
    np.testing.assert_allclose(rgb[1, H // 2, W // 2], expected, atol=1)


def test_material_colour_and_cylinder(rendered):
    rgb, _ = rendered
    r, c = _project((1.8, 0.8, 1.0))  # front of the green-material sphere
    px = rgb[0, r, c].astype(int)
    assert px[1] > 60 and px[0] < 10 and px[2] < 10, px  # material green, not geom grey
    r, c = _project((1.85, -0.8, 1.0))  # yellow cylinder's side
    px = rgb[0, r, c].astype(int)
    assert px[0] > 60 and px[1] > 60 and px[2] < 10, px


def test_geomgroup_filter(scene, rendered):
    m, mx, forward = scene
    cfg = CameraConfig(names=("head",), height=H, width=W, geomgroup=(1, 1, 1, 1))
    rgb, depth = jax.jit(make_renderer(m, mx, cfg))(forward(jnp.zeros(1)))
    # with group 3 shown, the white box 1 m ahead (front face at x = 0.95) covers the centre
    np.testing.assert_allclose(np.asarray(depth)[0, H // 2, W // 2], 0.95, rtol=1e-5)
    px = np.asarray(rgb)[0, H // 2, W // 2]
    assert px[0] == px[1] == px[2] > 100, px  # white, shaded
    np.testing.assert_allclose(rendered[1][0, H // 2, W // 2], 1.8, rtol=1e-5)  # default: hidden


def test_batch_under_jit(scene):
    m, mx, forward = scene
    qpos = jnp.array([[0.0], [0.5]])  # second env: box slid 0.5 m further away
    data = jax.tree.map(lambda *x: jnp.stack(x), forward(qpos[0]), forward(qpos[1]))
    render = jax.jit(make_batch_renderer(m, mx, CameraConfig(names=("head",), height=H, width=W)))
    rgb, depth = render(data)
    assert rgb.shape == (2, 1, H, W, 3) and depth.shape == (2, 1, H, W)
    np.testing.assert_allclose(np.asarray(depth)[:, 0, H // 2, W // 2], [1.8, 2.3], rtol=1e-5)
    # chunked over envs gives the same images
    chunked = jax.jit(make_batch_renderer(
        m, mx, CameraConfig(names=("head",), height=H, width=W, env_chunk=1)))
    rgb2, depth2 = chunked(data)
    np.testing.assert_array_equal(np.asarray(rgb), np.asarray(rgb2))
    np.testing.assert_allclose(np.asarray(depth), np.asarray(depth2), rtol=1e-6)


def test_fused_matches_mjx_ray_backend(scene, rendered):
    """Our intersection code agrees with mujoco.mjx.ray (camera outside every geom here)."""
    m, mx, forward = scene
    cfg = CameraConfig(names=("head", "down"), height=H, width=W, backend="mjx")
    rgb, depth = jax.jit(make_renderer(m, mx, cfg))(forward(jnp.zeros(1)))
    np.testing.assert_allclose(np.asarray(depth), rendered[1], rtol=1e-4, atol=1e-4)
    assert np.abs(np.asarray(rgb).astype(int) - rendered[0].astype(int)).max() <= 1


def test_unknown_camera_raises(scene):
    m, mx, _ = scene
    with pytest.raises(ValueError, match="not in model"):
        make_renderer(m, mx, CameraConfig(names=("nope",)))
