"""Scripted expert for saucepan_to_hob.

Plan (from the reset state's privileged observation: pan pose):
  1. drive the base (x, y, z, yaw) to a grasp pose while the arm brings the TCP to a pre-grasp
     point 9 cm behind the handle's grip point, jaws open, fingers along the handle;
  2. the arm moves the TCP onto the grip point (IK); the jaws close on a ramp and settle;
  3. the base lifts the pan 5-7 cm, pulls it out of the cabinet until its far edge clears the
     front, rises above the counter while shifting sideways to the hob, moves forward over the
     hob and lowers the pan to about 1 cm above it;
  4. the jaws open on a ramp (success fires once the pan rests on the hob, released), the
     arm pulls the hand back.
The arm's TCP targets are held in the base frame; each step they are mapped to the world with
the planned base pose and solved with damped least-squares IK (position + jaw orientation).

Hand: the right one by default (``hand="right"``). ``hand="random"`` keeps the old per-seed coin
flip, but that choice is invisible in the observation (every reset starts from the same robot
pose) and moves the base's grasp pose by ~0.4 m in y, so 10 mixed-hand demos are bimodal in a way
a unimodal policy (BC / AC3's actor) cannot resolve: it halved BC's grasp rate
(experiments/diagnostics/saucepan_bc.md, section 2 and cause 3).

Per-seed variation: which hand grasps (only with ``hand="random"``), where along the handle,
the base yaw's share of the handle's yaw offset (the arm's shoulder yaw takes the rest), the TCP
offset in the base frame, the lift height, how far the pan is pulled out, the spot on the hob,
the overall speed and the idle arm's posture.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import robot
from envs.experts.common import privileged_obs, rot_z, smooth_waypoints
from envs.tasks import saucepan_to_hob as task

# phase durations at speed 1 (control steps at 20 Hz)
PHASES = (
    ("move", 36),
    ("approach", 14),
    ("close", 8),
    ("settle", 4),
    ("lift", 12),
    ("pull", 30),
    ("raise", 34),
    ("forward", 30),
    ("lower", 14),
    ("release", 8),
    ("retract", 14),
)
HANDS = ("left", "right", "random")
ZERO_TCP = np.array([robot.FOREARM + robot.TCP_X, robot.SHOULDER_Y, robot.SHOULDER_Z - robot.UPPER_ARM])


class SaucepanToHobExpert:
    def __init__(self, env: task.SaucepanToHob, ik_iters: int = 6, hand: str = "right"):
        """``hand``: "right" (default) or "left" to always grasp with that hand, "random" for a
        per-seed coin flip. Not "random" by default: the hand is unobservable from the reset
        observation, so mixed-hand demos poison a unimodal policy trained on 10 of them
        (experiments/diagnostics/saucepan_bc.md)."""
        if not isinstance(hand, str) or hand not in HANDS:
            raise ValueError(f"hand must be one of {list(HANDS)}, got {hand!r}")
        self.env = env
        self.ik = [robot.ArmIK.from_model(env.mj_model, s, site="tcp") for s in robot.SIDES]
        self.ik_iters = ik_iters
        self.hand = hand

    @property
    def options(self) -> dict:
        """The resolved constructor options (defaults filled in), recorded in demo configs."""
        return {"hand": self.hand, "ik_iters": self.ik_iters}

    def init(self, key: jax.Array, state):
        ks = list(jax.random.split(key, 16))
        u = lambda k, lo, hi, shape=(): jax.random.uniform(k, shape, minval=lo, maxval=hi)  # noqa: E731
        priv = privileged_obs(self.env, state)
        pan = priv[0:3]
        xaxis = priv[3:6]
        yaw = jnp.arctan2(xaxis[1], xaxis[0])
        hdir = jnp.stack([-jnp.sin(yaw), jnp.cos(yaw), 0.0])  # handle direction (pan local +y)
        a = -hdir  # approach direction of the fingers (toward the pan's axis)
        psi = jnp.arctan2(a[1], a[0])

        if self.hand == "random":
            side = jax.random.bernoulli(ks[0]).astype(jnp.int32)  # 0 left, 1 right
        else:
            side = jnp.int32(robot.SIDES.index(self.hand))
        sgn = jnp.where(side == 0, 1.0, -1.0)

        grip_r = task.HANDLE_GRIP + u(ks[1], -0.012, 0.012)
        grip = pan + grip_r * hdir + jnp.array([0.0, 0.0, task.HANDLE_CENTER[2]])
        rz = u(ks[2], 0.3, 1.0) * psi
        o = jnp.stack(
            [ZERO_TCP[0] + u(ks[3], -0.04, 0.03), sgn * (ZERO_TCP[1] + u(ks[4], -0.03, 0.03)), ZERO_TCP[2] + u(ks[5], -0.03, 0.03)]
        )
        rb = rot_z(rz)
        base_xy = grip[:2] - (rb @ o)[:2]
        base_z = jnp.clip(grip[2] - o[2], robot.PELVIS_Z_RANGE[0] + 0.01, robot.PELVIS_Z_RANGE[1])
        o = o.at[2].set(grip[2] - base_z)
        a_b = rot_z(-rz) @ a  # approach direction in the base frame
        pre = o - 0.09 * a_b
        zero = jnp.asarray(ZERO_TCP) * jnp.stack([1.0, sgn, 1.0])

        lift = u(ks[6], 0.05, 0.07)
        x_clear = 0.42 - u(ks[7], 0.0, 0.04)
        pull = jnp.maximum(pan[0] - x_clear, 0.0)
        hob = jnp.asarray(task.HOB_CENTER[:2]) + u(ks[8], -0.03, 0.03, (2,))
        place_dz = (task.HOB_TOP + 0.012) - pan[2]  # base rise that puts the pan 1.2 cm above the hob
        over = u(ks[9], 0.04, 0.07)

        b_grasp = jnp.stack([base_xy[0], base_xy[1], base_z, rz])
        b_lift = b_grasp + jnp.array([0.0, 0.0, 1.0, 0.0]) * lift
        b_pull = b_lift - jnp.array([1.0, 0.0, 0.0, 0.0]) * pull
        b_raise = jnp.stack([b_pull[0], b_grasp[1] + hob[1] - pan[1], b_grasp[2] + place_dz + over, rz])
        b_fwd = jnp.stack([b_grasp[0] + hob[0] - pan[0], b_raise[1], b_raise[2], rz])
        b_low = b_fwd.at[2].set(b_grasp[2] + place_dz)
        b0 = state.data.ctrl[self.env.idx.base_act]
        bases = jnp.stack([b0, b_grasp, b_grasp, b_grasp, b_grasp, b_lift, b_pull, b_raise, b_fwd, b_low, b_low, b_low])
        hands = jnp.stack([zero, pre, o, o, o, o, o, o, o, o, o, o - 0.1 * a_b])
        ex = jnp.array([1.0, 0.0, 0.0])
        dirs = jnp.stack([ex] + [a_b] * 11)
        grips = jnp.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0])

        speed = u(ks[10], 0.85, 1.25)
        durs = jnp.array([d for _, d in PHASES], jnp.float32) * speed * u(ks[11], 0.9, 1.1, (len(PHASES),))
        times = jnp.concatenate([jnp.zeros(1), jnp.cumsum(durs)])
        idle = jnp.array([u(ks[12], -0.25, 0.05), 0.0, 0.0, u(ks[13], 0.0, 0.3), 0.0]) * jnp.array([1.0, 0, 0, 1.0, 0])
        q0 = state.data.qpos[self.env.idx.arm_qpos]
        return {
            "side": side,
            "times": times,
            "bases": bases,
            "hands": hands,
            "dirs": dirs,
            "grips": grips,
            "idle": idle,
            "q": q0,
        }

    def act(self, c, state):
        idx = self.env.idx
        t = state.step.astype(jnp.float32) + 1.0
        base_des = smooth_waypoints(t, c["times"], c["bases"])
        hand_b = smooth_waypoints(t, c["times"], c["hands"])
        dir_b = smooth_waypoints(t, c["times"], c["dirs"])
        dir_b = dir_b / jnp.linalg.norm(dir_b)
        g = jnp.clip(jnp.interp(t, c["times"], c["grips"]), 0.0, 1.0)
        rb = rot_z(base_des[3])
        target = jnp.concatenate([base_des[:2], base_des[2:3]]) + rb @ hand_b
        tx = rb @ dir_b
        qpos = state.data.qpos.at[idx.base_qpos].set(base_des)
        q_active = [
            self.ik[k].solve(
                qpos,
                target,
                target_x=tx,
                target_z=jnp.array([0.0, 0.0, 1.0]),
                arm_init=c["q"][k],
                iters=self.ik_iters,
                damping=0.05,
                rot_weight=0.5,
            )
            for k in range(2)
        ]
        is_left = c["side"] == 0
        q_left = jnp.where(is_left, q_active[0], c["idle"])
        q_right = jnp.where(is_left, c["idle"] * jnp.array([1.0, -1.0, -1.0, 1.0, -1.0]), q_active[1])
        q = jnp.stack([q_left, q_right])
        grip = jnp.where(is_left, jnp.stack([g, 0.0]), jnp.stack([0.0, g]))
        action = self.env.layout.encode(base_des - state.data.ctrl[idx.base_act], q, grip)
        return action, {**c, "q": q}
