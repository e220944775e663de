"""Shared pieces of the scripted experts: smooth waypoint interpolation and batched rollouts.

An expert has two pure functions (jit/vmap friendly):
  ``init(key, state) -> carry``            per-seed plan (random variation drawn from ``key``)
  ``act(carry, state) -> (action, carry)`` normalised 16-dim action for ``state``
Time comes from ``state.step`` (control steps since reset).
"""

from __future__ import annotations

from typing import Any, Protocol

import jax
import jax.numpy as jnp

from envs.core import Env, State


class Expert(Protocol):
    def init(self, key: jax.Array, state: State) -> Any: ...

    def act(self, carry: Any, state: State) -> tuple[jax.Array, Any]: ...


def smooth_waypoints(t: jax.Array, times: jax.Array, values: jax.Array) -> jax.Array:
    """Value at time ``t`` of a path through ``values[K, D]`` at increasing ``times[K]``, with a
    smoothstep (zero-velocity) blend on each segment; constant before the first and after the
    last waypoint."""
    t = jnp.asarray(t, jnp.float32)
    times = jnp.asarray(times, jnp.float32)
    k = jnp.clip(jnp.searchsorted(times, t, side="right") - 1, 0, times.shape[0] - 2)
    t0, t1 = times[k], times[k + 1]
    u = jnp.clip((t - t0) / jnp.maximum(t1 - t0, 1e-6), 0.0, 1.0)
    u = u * u * (3.0 - 2.0 * u)
    out = values[k] + u * (values[k + 1] - values[k])
    return jnp.where(t <= times[0], values[0], jnp.where(t >= times[-1], values[-1], out))


def privileged_obs(env: Env, state: State) -> jax.Array:
    """The task's privileged observation of ``state``: ``state.obs["privileged"]`` in state mode;
    in pixel mode (no such key) the same values recomputed from ``state.data``, so an expert plans
    the same episode in either mode."""
    if "privileged" in state.obs:
        return state.obs["privileged"]
    return jnp.nan_to_num(env.privileged(state.data).astype(jnp.float32))


def rot_z(yaw: jax.Array) -> jax.Array:
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rollout(env: Env, expert: Expert, key: jax.Array, num_steps: int | None = None,
            stop_when_done: bool = True) -> dict[str, Any]:
    """One expert episode of ``num_steps`` (default: the task's limit) control steps, no
    auto-reset. Returns obs (dict of [T+1, ...]), action [T, A], reward [T], terminated [T],
    truncated [T], success [T], and ``length``: control steps up to and including the first
    done (T if none). Entries past ``length`` are meaningless: zeros with ``stop_when_done``
    (the default: a while loop that stops stepping at the first done; under ``vmap`` it runs
    until every member is done, the finished ones frozen), the env's further steps without
    (a scan over all T steps). Entries up to ``length`` are the same either way."""
    num_steps = env.max_episode_steps if num_steps is None else num_steps
    k_env, k_exp = jax.random.split(key)
    state = env.reset(k_env)
    carry = expert.init(k_exp, state)

    def step(s, ec):
        a, ec = expert.act(ec, s)
        s2 = env.step(s, a)
        out = {
            "obs": s2.obs,
            "action": a,
            "reward": s2.reward,
            "terminated": s2.terminated,
            "truncated": s2.truncated,
            "success": s2.success,
        }
        return s2, ec, out

    if stop_when_done:
        shapes = jax.eval_shape(lambda s, ec: step(s, ec)[2], state, carry)
        bufs = jax.tree_util.tree_map(lambda x: jnp.zeros((num_steps, *x.shape), x.dtype), shapes)

        def cond(c):
            t, _, _, _, done = c
            return jnp.logical_and(t < num_steps, jnp.logical_not(done))

        def body(c):
            t, s, ec, buf, _ = c
            s2, ec, out = step(s, ec)
            buf = jax.tree_util.tree_map(lambda b, o: b.at[t].set(o), buf, out)
            done = jnp.logical_or(out["terminated"], out["truncated"])
            return t + 1, s2, ec, buf, done

        start = (jnp.int32(0), state, carry, bufs, jnp.bool_(False))
        traj = jax.lax.while_loop(cond, body, start)[3]
    else:
        def scan_body(c, _):
            s2, ec, out = step(*c)
            return (s2, ec), out

        _, traj = jax.lax.scan(scan_body, (state, carry), None, length=num_steps)
    traj["obs"] = jax.tree_util.tree_map(lambda o0, o: jnp.concatenate([o0[None], o], 0), state.obs, traj["obs"])
    done = jnp.logical_or(traj["terminated"], traj["truncated"])
    first = jnp.argmax(done)
    traj["length"] = jnp.where(jnp.any(done), first + 1, num_steps).astype(jnp.int32)
    traj["episode_success"] = jnp.any(traj["success"] & (jnp.arange(num_steps) < traj["length"]))
    return traj


def batched_rollout(env: Env, expert: Expert, num_steps: int | None = None, stop_when_done: bool = True):
    """``jit(vmap(rollout))`` over a batch of keys: f(keys[B]) -> trajectories with a leading B."""
    return jax.jit(jax.vmap(lambda k: rollout(env, expert, k, num_steps, stop_when_done)))
