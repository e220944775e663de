"""Scripted expert for reach_target_dual: base steps forward, each wrist follows a smooth path
through a random via point to its target; damped least-squares IK (position only) per arm.

Per-seed variation: how far the base advances and turns, how much it shifts sideways, each
arm's start delay and duration, the via point, a small aim offset inside the success radius.

``overshoot`` (m, default 0: the original demos): the path's end point moves that far past the
aim point along the via → aim direction, same timing, so a wrist still moves at speed where it
crosses the 0.1-m success radius instead of easing in to a stop there (the smoothstep has zero
velocity at its end). The episode ends at success, so the demos never show the overshoot
itself; they show a decisive approach through the line.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import robot
from envs.experts.common import privileged_obs, smooth_waypoints
from envs.tasks.reach_target_dual import ReachTargetDual


class ReachTargetDualExpert:
    def __init__(self, env: ReachTargetDual, ik_iters: int = 6, overshoot: float = 0.0):
        if not (isinstance(overshoot, (int, float)) and 0.0 <= overshoot <= 0.3):
            raise ValueError(f"overshoot={overshoot!r}; allowed: a number of metres in [0, 0.3]")
        self.env = env
        self.overshoot = float(overshoot)
        self.ik = [robot.ArmIK.from_model(env.mj_model, s, site="wrist") for s in robot.SIDES]
        self.ik_iters = ik_iters

    def init(self, key: jax.Array, state):
        ks = jax.random.split(key, 10)
        u = lambda k, lo, hi, shape=(): jax.random.uniform(k, shape, minval=lo, maxval=hi)  # noqa: E731
        priv = privileged_obs(self.env, state)
        targets = priv[0:6].reshape(2, 3)
        mean = targets.mean(0)
        reach = u(ks[0], 0.26, 0.36)
        base_target = jnp.stack(
            [
                jnp.clip(mean[0] - reach, -0.1, 0.45),
                mean[1] * u(ks[1], 0.0, 0.8),
                jnp.float32(robot.PELVIS_Z_NOMINAL),
                u(ks[2], -0.12, 0.12),
            ]
        )
        t_base = u(ks[3], 12.0, 30.0)
        t_start = u(ks[4], 0.0, 8.0, (2,))
        t_end = t_start + u(ks[5], 18.0, 40.0, (2,))
        wrist0 = state.data.site_xpos[self.env.idx.wrist_site]  # [2, 3]
        via = 0.5 * (wrist0 + targets) + u(ks[6], -0.06, 0.06, (2, 3))
        aim = targets + u(ks[7], -0.025, 0.025, (2, 3))
        if self.overshoot > 0:  # python-level: overshoot=0 traces the original program
            d = aim - via
            aim = aim + self.overshoot * d / jnp.maximum(jnp.linalg.norm(d, axis=-1, keepdims=True), 1e-6)
        return {
            "base0": state.data.ctrl[self.env.idx.base_act],
            "base_target": base_target,
            "t_base": t_base,
            "t_start": t_start,
            "t_end": t_end,
            "wrist0": wrist0,
            "via": via,
            "aim": aim,
            "q": state.data.qpos[self.env.idx.arm_qpos],  # [2, 5] warm start
        }

    def act(self, c, state):
        idx = self.env.idx
        t = state.step.astype(jnp.float32) + 1.0
        base_des = smooth_waypoints(t, jnp.stack([0.0, c["t_base"]]), jnp.stack([c["base0"], c["base_target"]]))
        base_now = state.data.ctrl[idx.base_act]
        qpos = state.data.qpos.at[idx.base_qpos].set(base_des)
        qs = []
        for k in range(2):
            times = jnp.stack([c["t_start"][k], 0.5 * (c["t_start"][k] + c["t_end"][k]), c["t_end"][k]])
            pts = jnp.stack([c["wrist0"][k], c["via"][k], c["aim"][k]])
            target = smooth_waypoints(t, times, pts)
            qs.append(self.ik[k].solve(qpos, target, arm_init=c["q"][k], iters=self.ik_iters, damping=0.05))
        q = jnp.stack(qs)
        action = self.env.layout.encode(base_des - base_now, q, jnp.zeros(2))
        return action, {**c, "q": q}
