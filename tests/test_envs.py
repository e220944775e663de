"""MJX tasks: shapes, determinism, auto-reset, success / fail rules, option errors, a grasp.

CPU only. Compiled functions are shared through module-scoped fixtures (a saucepan_to_hob
step compiles in ~40 s on a 2-core CPU).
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
from envs.tasks import reach_target_dual as reach_mod
from envs.tasks import saucepan_to_hob as pan_mod


@pytest.fixture(scope="module")
def reach():
    env = envs.make("reach_target_dual", substeps=2)
    return env, jax.jit(env.reset), jax.jit(env.step)


@pytest.fixture(scope="module")
def pan():
    # default physics (10 x 5 ms): the grasp test needs the real resolution
    env = envs.make("saucepan_to_hob")
    return env, jax.jit(env.reset), jax.jit(env.step)


def neutral(env):
    return env.layout.encode(jnp.zeros(4), jnp.zeros((2, 5)), jnp.zeros(2))


# ------------------------------------------------------------------------------------------------
# shapes, dtypes, determinism
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("fixture,priv", [("reach", 12), ("pan", 30)])
def test_reset_step_shapes(request, fixture, priv):
    env, reset, step = request.getfixturevalue(fixture)
    assert env.action_size == 16
    s = reset(jax.random.key(0))
    assert set(s.obs) == {"proprio", "privileged"}
    assert s.obs["proprio"].shape == (robot.PROPRIO_SIZE,) and s.obs["proprio"].dtype == jnp.float32
    assert s.obs["privileged"].shape == (priv,) and s.obs["privileged"].dtype == jnp.float32
    assert s.reward.shape == () and s.reward.dtype == jnp.float32
    assert s.terminated.dtype == jnp.bool_ and s.truncated.dtype == jnp.bool_
    assert s.step.dtype == jnp.int32 and int(s.step) == 0
    s2 = step(s, neutral(env))
    assert int(s2.step) == 1
    for k in s.obs:
        assert s2.obs[k].shape == s.obs[k].shape and s2.obs[k].dtype == s.obs[k].dtype
        assert np.all(np.isfinite(np.asarray(s2.obs[k])))
    assert jax.tree_util.tree_structure(s2) == jax.tree_util.tree_structure(s)
    # the robot's indices are the same in every scene (robot first in the MJCF)
    for f in ("base_qpos", "arm_qpos", "finger_qpos", "base_act", "arm_act", "finger_act", "tcp_site", "pad_geom"):
        np.testing.assert_array_equal(getattr(env.idx, f), getattr(robot.default_index(), f))
    np.testing.assert_array_equal(robot.proprio(s.data), s.obs["proprio"])
    spec = env.observation_spec()
    assert spec["privileged"].shape == (priv,)
    # reset pose: arms at zero, grippers open, base at the origin
    p = np.asarray(s.obs["proprio"])
    sl = robot.proprio_slices()
    np.testing.assert_allclose(p[sl["arm_qpos"]], 0.0, atol=1e-6)
    np.testing.assert_allclose(p[sl["gripper_opening"]], 1.0, atol=1e-5)
    np.testing.assert_allclose(p[sl["base_pose"]], [0, 0, 1.0, 1.0, 0.0], atol=1e-5)


@pytest.mark.parametrize("fixture", ["reach", "pan"])
def test_determinism(request, fixture):
    env, reset, step = request.getfixturevalue(fixture)
    a = neutral(env) + 0.05
    s1, s2 = reset(jax.random.key(3)), reset(jax.random.key(3))
    s3 = reset(jax.random.key(4))
    np.testing.assert_array_equal(s1.obs["privileged"], s2.obs["privileged"])
    assert not np.allclose(s1.obs["privileged"], s3.obs["privileged"])
    t1, t2 = step(s1, a), step(s2, a)
    for k in t1.obs:
        np.testing.assert_array_equal(t1.obs[k], t2.obs[k])


def test_reset_randomisation_ranges(reach, pan):
    keys = jax.random.split(jax.random.key(0), 8)
    reset = reach[1]  # jitted single-env resets, called in a loop (no new compile)
    tg = np.stack([np.asarray(reset(k).obs["privileged"][:6]) for k in keys]).reshape(8, 2, 3)
    assert np.all(np.abs(tg - reach_mod.TARGET_NOMINAL[None]) <= reach_mod.TARGET_NOISE + 1e-6)
    reset = pan[1]
    pv = np.stack([np.asarray(reset(k).obs["privileged"]) for k in keys])
    assert np.all(np.abs(pv[:, :2] - pan_mod.PAN_NOMINAL[None, :2]) <= pan_mod.PAN_XY_NOISE + 1e-6)
    yaw = np.arctan2(pv[:, 4], pv[:, 3])
    assert np.all(np.abs(yaw - np.pi / 2) <= pan_mod.PAN_YAW_NOISE + 1e-5)


# ------------------------------------------------------------------------------------------------
# BatchEnv delayed auto-reset
# ------------------------------------------------------------------------------------------------
def test_batch_env_delayed_autoreset(reach):
    env, reset, _ = reach
    benv = BatchEnv(env, 2)
    bstep = jax.jit(benv.step)
    s = jax.jit(benv.reset)(jax.random.key(0))
    a = jnp.tile(neutral(env)[None], (2, 1))
    # env 0 is one step from its limit
    s = s.replace(step=s.step.at[0].set(env.max_episode_steps - 1))
    s1, info = bstep(s, a)
    assert bool(s1.truncated[0]) and not bool(s1.terminated[0])
    assert list(np.asarray(info.done)) == [True, False]
    assert int(info.length[0]) == env.max_episode_steps
    assert int(s1.step[1]) == 1
    # next call: env 0 is reset (its action ignored), env 1 steps on
    s2, info2 = bstep(s1, a + 0.5)
    assert int(s2.step[0]) == 0 and not bool(s2.done[0])
    assert int(s2.step[1]) == 2
    assert not np.any(np.asarray(info2.done))
    fresh_key = jax.random.split(s1.key[0])[1]
    fresh = reset(fresh_key)  # the fixture's jitted reset: an eager MJX reset runs op by op (~30 s)
    np.testing.assert_allclose(s2.obs["privileged"][0], fresh.obs["privileged"], atol=1e-6)


# ------------------------------------------------------------------------------------------------
# success / fail rules
# ------------------------------------------------------------------------------------------------
def test_reach_success_rule(reach):
    env, reset, step = reach
    s = reset(jax.random.key(1))
    assert not bool(s.success)
    s1 = step(s, neutral(env))
    assert not bool(s1.success) and not bool(s1.terminated) and float(s1.reward) == 0.0
    # targets moved onto the wrists -> success
    d = s.data
    wrists = d.site_xpos[env.idx.wrist_site]
    d = d.replace(mocap_pos=d.mocap_pos.at[env.mocap_ids].set(wrists + 0.02))
    s2 = step(s.replace(data=d), neutral(env))
    assert bool(s2.success) and bool(s2.terminated) and float(s2.reward) == 1.0
    # only one wrist close -> no success
    d = s.data
    far = wrists.at[1].add(jnp.array([0.0, 0.0, 0.3]))
    d = d.replace(mocap_pos=d.mocap_pos.at[env.mocap_ids].set(far))
    assert not bool(step(s.replace(data=d), neutral(env)).success)


def _pan_at(env, s, pos, yaw=np.pi / 2):
    q = s.data.qpos
    quat = jnp.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    q = q.at[env.pan_qadr : env.pan_qadr + 7].set(jnp.concatenate([jnp.asarray(pos, jnp.float32), quat]))
    return s.replace(data=s.data.replace(qpos=q))


def test_saucepan_success_rule(pan):
    env, reset, step = pan
    s = reset(jax.random.key(0))
    assert not bool(s.success) and not bool(s.info["fail"])
    s1 = step(s, neutral(env))
    assert not bool(s1.success) and not bool(s1.terminated)
    # hand-built: pan resting on the hob, robot far away with open grippers
    hob = pan_mod.HOB_CENTER
    s2 = step(_pan_at(env, s, [hob[0], hob[1], pan_mod.HOB_TOP + 0.0005]), neutral(env))
    assert bool(s2.success) and bool(s2.terminated) and float(s2.reward) == 1.0
    flags = np.asarray(s2.obs["privileged"][27:30])
    np.testing.assert_array_equal(flags, [1.0, 0.0, 0.0])
    # on the counter but off the hob -> no success
    s3 = step(_pan_at(env, s, [0.85, 0.35, pan_mod.COUNTER_TOP + 0.0005]), neutral(env))
    assert not bool(s3.success)


def test_saucepan_fail_rule(pan):
    env, reset, step = pan
    s = reset(jax.random.key(0))
    s1 = step(_pan_at(env, s, [0.3, 0.6, 0.0005]), neutral(env))
    assert bool(s1.info["fail"]) and bool(s1.terminated) and not bool(s1.success)
    assert float(s1.reward) == 0.0 and not bool(s1.truncated)


# ------------------------------------------------------------------------------------------------
# errors
# ------------------------------------------------------------------------------------------------
def test_unknown_task_and_bad_options():
    with pytest.raises(ValueError, match="valid tasks.*reach_target_dual.*saucepan_to_hob"):
        envs.make("no_such_task")
    assert set(envs.MJX_TASKS) == {"reach_target_dual", "saucepan_to_hob"}
    assert set(envs.MJX_TASKS) <= set(envs.TASKS)
    for name in envs.MJX_TASKS:
        with pytest.raises(ValueError, match="'obs'.*'state'.*'pixels'"):
            envs.make(name, obs="rgb")
        assert envs.make(name, obs="pixels", image_size=8).obs_mode == "pixels"  # tests/test_pixels.py
        with pytest.raises(ValueError, match="'substeps'"):
            envs.make(name, substeps=0)
        with pytest.raises(ValueError, match="'substeps'"):
            envs.make(name, substeps=2.5)
        with pytest.raises(ValueError, match="'timestep'"):
            envs.make(name, timestep=-0.001)
        with pytest.raises(ValueError, match="unknown option.*colour.*valid options"):
            envs.make(name, colour="red")


# ------------------------------------------------------------------------------------------------
# robot helpers: actions, FK, IK
# ------------------------------------------------------------------------------------------------
def test_action_layout_roundtrip(reach, pan):
    for env in (reach[0], pan[0]):
        lay, idx = env.layout, env.idx
        ctrl = jnp.asarray(robot.initial_ctrl(env.mj_model, idx))
        delta = jnp.array([0.01, -0.02, -0.015, 0.05])
        arm = jnp.array([[0.3, 0.2, -0.5, 1.0, 0.1], [-0.3, -0.2, 0.5, 0.5, -0.1]])
        grip = jnp.array([1.0, 0.25])
        a = lay.encode(delta, arm, grip)
        assert a.shape == (16,) and float(jnp.abs(a).max()) <= 1.0
        c = lay.apply(ctrl, a, idx)
        np.testing.assert_allclose(c[idx.arm_act.reshape(-1)], arm.reshape(-1), atol=1e-5)
        expect_dz = -0.015 if env.use_z else 0.0
        np.testing.assert_allclose(
            c[idx.base_act], ctrl[idx.base_act] + jnp.array([0.01, -0.02, expect_dz, 0.05]), atol=1e-5
        )
        np.testing.assert_allclose(c[idx.finger_act[0]], robot.grip_to_finger_target(1.0), atol=1e-6)
        np.testing.assert_allclose(c[idx.finger_act[1]], robot.grip_to_finger_target(0.25), atol=1e-6)
        # out-of-range actions are clipped; base bounds are +-0.01 N m / +-0.05 N rad
        big = lay.apply(ctrl, jnp.full(16, 5.0), idx)
        n = env.nominal_substeps
        np.testing.assert_allclose(big[idx.base_act[0]] - ctrl[idx.base_act[0]], 0.01 * n, atol=1e-6)
        np.testing.assert_allclose(big[idx.base_act[3]] - ctrl[idx.base_act[3]], 0.05 * n, atol=1e-6)
        np.testing.assert_allclose(big[idx.arm_act.reshape(-1)], lay.arm_high, atol=1e-6)


def test_fk_matches_mujoco_and_ik_converges(pan):
    env = pan[0]
    m = env.mj_model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    q = m.qpos0.copy()
    q[env.idx.robot_qpos] += rng.uniform(-0.7, 0.7, env.idx.robot_qpos.shape[0])
    q[env.idx.base_qpos[2]] = 0.7
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    for side in robot.SIDES:
        for site in ("tcp", "wrist"):
            p, r = robot.SiteChain.from_model(m, f"{side}_{site}").pose(jnp.asarray(q, jnp.float32))
            np.testing.assert_allclose(p, d.site(f"{side}_{site}").xpos, atol=1e-5)
            np.testing.assert_allclose(np.asarray(r).ravel(), d.site(f"{side}_{site}").xmat, atol=1e-5)
    # IK: jit + vmap over targets in front of the left shoulder
    ik = robot.ArmIK.from_model(m, "left")
    q0 = jnp.asarray(robot.initial_qpos(m, env.idx))
    targets = jnp.array([[0.4, 0.25, 1.0], [0.35, 0.1, 1.2], [0.4, 0.3, 1.0]])
    solve = jax.jit(jax.vmap(lambda t: ik.solve(q0, t, iters=30)))
    sol = solve(targets)
    for k in range(3):
        p, _ = ik.fk(q0, sol[k])
        assert float(jnp.linalg.norm(p - targets[k])) < 0.01
        assert np.all(np.asarray(sol[k]) >= ik.low - 1e-6) and np.all(np.asarray(sol[k]) <= ik.high + 1e-6)


# ------------------------------------------------------------------------------------------------
# grasp: lift and carry the saucepan by its handle, in MJX
# ------------------------------------------------------------------------------------------------
def _scripted_carry(env, reset, step):
    """Base-only scripted grasp (arms at zero pose): approach the handle with the left hand,
    close on a ramp, lift 6 cm, pull 0.4 m out of the cabinet, raise 0.25 m. Yields
    (control step, state) from the reset state on."""
    s = reset(jax.random.key(0))
    yield -1, s
    pv = np.asarray(s.obs["privileged"])
    handle = pv[15:18]
    tcp0 = robot.FOREARM + robot.TCP_X
    g = np.array([handle[0] - tcp0, handle[1] - robot.SHOULDER_Y, handle[2] - (robot.SHOULDER_Z - robot.UPPER_ARM)])
    way = [  # (step, base x, y, z, grip)
        (0, 0.0, 0.0, 1.0, 0.0),
        (35, g[0] - 0.08, g[1], g[2], 0.0),
        (48, g[0] - 0.01, g[1], g[2], 0.0),
        (56, g[0] - 0.01, g[1], g[2], 1.0),
        (60, g[0] - 0.01, g[1], g[2], 1.0),
        (72, g[0] - 0.01, g[1], g[2] + 0.06, 1.0),
        (100, g[0] - 0.41, g[1], g[2] + 0.06, 1.0),
        (125, g[0] - 0.41, g[1], g[2] + 0.31, 1.0),
        (135, g[0] - 0.41, g[1], g[2] + 0.31, 1.0),
    ]
    ts = np.array([w[0] for w in way], float)
    vals = np.array([w[1:] for w in way])
    for t in range(int(ts[-1])):
        p = np.array([np.interp(t + 1, ts, vals[:, k]) for k in range(4)])
        base_now = np.asarray(s.data.ctrl[env.idx.base_act])
        delta = jnp.asarray([p[0] - base_now[0], p[1] - base_now[1], p[2] - base_now[2], 0.0])
        s = step(s, env.layout.encode(delta, jnp.zeros((2, 5)), jnp.array([p[3], 0.0])))
        yield t, s


def test_saucepan_lift_and_carry(pan):
    """The scripted carry (``_scripted_carry``) must keep the pan held, level within 15 deg, and
    make it follow the hand."""
    env, reset, step = pan
    held_after_close = []
    for t, s in _scripted_carry(env, reset, step):
        if t < 0:
            pan0 = np.asarray(s.obs["privileged"])[0:3]
            continue
        assert not bool(s.info["fail"]) and not bool(s.info["physics_nan"])
        if t >= 60:
            held_after_close.append(bool(s.obs["privileged"][28]))
    pv = np.asarray(s.obs["privileged"])
    assert all(held_after_close), "left pads lost the handle during the carry"
    assert pv[2] > pan0[2] + 0.3, f"pan not lifted: z {pv[2]:.3f}"
    assert pv[0] < pan0[0] - 0.35, f"pan not carried out: x {pv[0]:.3f}"
    up = np.cross(pv[3:6], pv[6:9])
    tilt = np.degrees(np.arccos(np.clip(up[2], -1.0, 1.0)))
    assert tilt < 15.0, f"pan tilted {tilt:.1f} deg"


# ------------------------------------------------------------------------------------------------
# sub-goal flags (Env.progress, read out by the evaluator as eval/progress/<name>)
# ------------------------------------------------------------------------------------------------
def test_saucepan_progress_matches_the_numpy_definitions(pan):
    """SaucepanToHob.progress on the env state against experiments/diagnostics/progress.py's
    phase_masks on the privileged observation: every state of the scripted carry, the pan on
    the hob, and the pan held above the hob and above the counter off the hob. Each flag must be
    seen both set and unset, so a wrong threshold or index shows."""
    from experiments.diagnostics.progress import phase_masks

    env, reset, step = pan
    flags = jax.jit(env.progress)
    states = [s for _, s in _scripted_carry(env, reset, step)]
    s0 = states[0]
    hob = pan_mod.HOB_CENTER
    states.append(step(_pan_at(env, s0, [hob[0], hob[1], pan_mod.HOB_TOP + 0.0005]), neutral(env)))
    states.append(step(_pan_at(env, s0, [hob[0], hob[1], 0.95]), neutral(env)))
    states.append(step(_pan_at(env, s0, [0.85, 0.35, 0.95]), neutral(env)))
    got = np.stack([np.asarray(flags(s)) for s in states])  # [T, P]
    assert got.dtype == np.bool_ and got.shape == (len(states), len(env.progress_names))
    ref = phase_masks(np.stack([np.asarray(s.obs["privileged"]) for s in states]), z0=pan_mod.PAN_START_Z)
    assert tuple(ref) == env.progress_names
    for i, name in enumerate(env.progress_names):
        np.testing.assert_array_equal(got[:, i], ref[name], err_msg=name)
        assert got[:, i].any() and not got[:, i].all(), f"{name}: the states must show it both ways"


def test_reach_progress_flags(reach):
    env, reset, step = reach
    s = reset(jax.random.key(0))
    d0 = np.linalg.norm(np.asarray(env.wrist_errors(s.data)), axis=-1)
    assert np.all(d0 > reach_mod.NEAR_DIST)
    np.testing.assert_array_equal(np.asarray(env.progress(s)), [False, False, False])
    wrist = np.asarray(s.data.site_xpos[env.idx.wrist_site])
    for offset, want in [
        ([[0.05, 0, 0], [0.12, 0, 0]], [True, True, False]),   # left in, right near
        ([[0.12, 0, 0], [0.0, 0.05, 0]], [True, False, True]),  # right in, left near
        ([[0.2, 0, 0], [0.0, 0.0, 0.02]], [False, False, True]),  # right in, left far
        ([[0.0, 0, 0.09], [0.0, 0.0, 0.0]], [True, True, True]),
    ]:
        # targets put at wrist + offset, so each wrist's distance is |offset| (no physics needed)
        tgt = jnp.asarray(wrist + np.asarray(offset, np.float32))
        st = s.replace(data=s.data.replace(mocap_pos=s.data.mocap_pos.at[env.mocap_ids].set(tgt)))
        np.testing.assert_array_equal(np.asarray(env.progress(st)), want, err_msg=str(offset))
