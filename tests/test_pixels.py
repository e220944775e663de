"""Pixel observations of the MJX tasks (``obs="pixels"``): keys, shapes, camera poses, determinism,
BatchEnv under jit (one render per env and call, after the auto-reset select), option errors,
``envs.views.render_views`` and the experts in pixel mode.

CPU only, small: 16x16 images, one physics substep, compiled functions shared per module.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import robot
from envs.core import BatchEnv
from envs.experts import make_expert
from envs.views import render_views

S = 16
CAMS = ("head", "left_wrist", "right_wrist")


@pytest.fixture(scope="module")
def reach():
    env = envs.make("reach_target_dual", obs="pixels", image_size=S, substeps=1)
    return env, jax.jit(env.reset), jax.jit(env.step)


@pytest.fixture(scope="module")
def reach_state():
    env = envs.make("reach_target_dual", substeps=1)
    return env, jax.jit(env.reset)


def neutral(env):
    return env.layout.encode(jnp.zeros(4), jnp.zeros((2, 5)), jnp.zeros(2))


def check_pixels(px, shape):
    px = np.asarray(px)
    assert px.shape == shape and px.dtype == np.uint8
    for img in px.reshape(-1, S, S, 3):  # every camera sees more than one colour
        assert len(np.unique(img.reshape(-1, 3), axis=0)) > 3


def test_reset_step_obs(reach, reach_state):
    env, reset, step = reach
    s = reset(jax.random.key(0))
    assert set(s.obs) == {"proprio", "pixels"}  # no "privileged" in pixel mode
    check_pixels(s.obs["pixels"], (3, S, S, 3))
    assert s.obs["proprio"].shape == (robot.PROPRIO_SIZE,) and s.obs["proprio"].dtype == jnp.float32
    spec = env.observation_spec()
    assert spec["pixels"].shape == (3, S, S, 3) and spec["pixels"].dtype == jnp.uint8
    assert env.config["image_size"] == S and env.config["camera_names"] == list(CAMS)
    s1 = step(s, neutral(env) + 0.3)
    assert set(s1.obs) == {"proprio", "pixels"} and int(s1.step) == 1
    check_pixels(s1.obs["pixels"], (3, S, S, 3))
    assert not np.array_equal(s1.obs["pixels"], s.obs["pixels"])  # the arms moved
    # same physics and proprioception as state mode
    s_state = reach_state[1](jax.random.key(0))
    np.testing.assert_array_equal(s_state.obs["proprio"], s.obs["proprio"])
    np.testing.assert_array_equal(s_state.data.qpos, s.data.qpos)


def test_reset_camera_poses_match_mujoco(reach):
    """reset computes kinematics + camlight only: the camera poses must equal mj_forward's."""
    env, reset, _ = reach
    s = reset(jax.random.key(1))
    d = mujoco.MjData(env.mj_model)
    d.qpos[:] = np.asarray(s.data.qpos)
    d.mocap_pos[:] = np.asarray(s.data.mocap_pos)
    mujoco.mj_forward(env.mj_model, d)
    np.testing.assert_allclose(s.data.cam_xpos, d.cam_xpos, atol=1e-5)
    np.testing.assert_allclose(s.data.cam_xmat.reshape(-1, 9), d.cam_xmat, atol=1e-5)
    assert np.all(np.linalg.norm(d.cam_xpos, axis=1) > 0.5)  # cameras really are on the robot
    # the observation is the renderer's image of that state (render_views at the same size)
    np.testing.assert_array_equal(render_views(env, s, S), s.obs["pixels"])


def test_determinism(reach):
    env, reset, step = reach
    s1, s2, s3 = reset(jax.random.key(3)), reset(jax.random.key(3)), reset(jax.random.key(4))
    np.testing.assert_array_equal(s1.obs["pixels"], s2.obs["pixels"])
    assert not np.array_equal(s1.obs["pixels"], s3.obs["pixels"])  # targets elsewhere
    a = neutral(env) + 0.1
    t1, t2 = step(s1, a), step(s2, a)
    for k in t1.obs:
        np.testing.assert_array_equal(t1.obs[k], t2.obs[k])


def test_batch_env_jit_autoreset(reach):
    env = reach[0]
    benv = BatchEnv(env, 2)
    bstep = jax.jit(benv.step)
    s = jax.jit(benv.reset)(jax.random.key(0))
    check_pixels(s.obs["pixels"], (2, 3, S, S, 3))
    a = jnp.tile(neutral(env)[None], (2, 1))
    s = s.replace(step=s.step.at[0].set(env.max_episode_steps - 1))  # env 0 truncates now
    s1, info = bstep(s, a)
    assert list(np.asarray(info.done)) == [True, False]
    check_pixels(s1.obs["pixels"], (2, 3, S, S, 3))
    one = reach[2](jax.tree_util.tree_map(lambda x: x[1], s), a[1])  # env 1 stepped alone
    np.testing.assert_array_equal(s1.obs["pixels"][1], one.obs["pixels"])
    s2, _ = bstep(s1, a + 0.5)  # env 0 is reset: its pixels are those of the fresh state
    assert int(s2.step[0]) == 0 and int(s2.step[1]) == 2
    fresh = reach[1](jax.random.split(s1.key[0])[1])
    np.testing.assert_array_equal(s2.obs["pixels"][0], fresh.obs["pixels"])
    assert not np.array_equal(s2.obs["pixels"][0], s1.obs["pixels"][0])
    # render_views on a batched state
    v = render_views(env, s2, 8)
    assert v.shape == (2, 3, 8, 8, 3) and v.dtype == np.uint8


def test_experts_and_views_in_both_modes(reach, reach_state):
    env, reset, _ = reach
    env_state, reset_state = reach_state
    s, s_state = reset(jax.random.key(5)), reset_state(jax.random.key(5))
    # the expert plans from the state in pixel mode too, exactly as in state mode
    k = jax.random.key(7)
    c_pix = make_expert(env).init(k, s)
    c_state = make_expert(env_state).init(k, s_state)
    for x, y in zip(jax.tree_util.tree_leaves(c_pix), jax.tree_util.tree_leaves(c_state)):
        np.testing.assert_array_equal(x, y)
    # render_views of a state-mode state: the env's cameras; at S the pixel observation
    np.testing.assert_array_equal(render_views(env_state, s_state, S), s.obs["pixels"])


def test_saucepan_pixels_one_camera():
    env = envs.make("saucepan_to_hob", obs="pixels", image_size=S, camera_names=("head",), substeps=1)
    s = jax.jit(env.reset)(jax.random.key(0))
    assert set(s.obs) == {"proprio", "pixels"}
    check_pixels(s.obs["pixels"], (1, S, S, 3))
    assert env.config["camera_names"] == ["head"]


@pytest.mark.parametrize("bad", [4, 7, 0, -84, 8.5, "84", True, None])
def test_bad_image_size(bad):
    with pytest.raises(ValueError, match="image_size"):
        envs.make("reach_target_dual", obs="pixels", image_size=bad)


@pytest.mark.parametrize("bad", [(), ("nope",), ("head", 3), 5])
def test_bad_camera_names(bad):
    with pytest.raises(ValueError, match="camera_names"):
        envs.make("reach_target_dual", obs="pixels", camera_names=bad)


def test_unknown_option_lists_pixel_options():
    with pytest.raises(ValueError, match="image_size"):
        envs.make("reach_target_dual", obs="pixels", image_sise=84)
