"""Pure array code for critic targets and the self-supervised anchor reward.

Shapes: N = batch, n = n-step window, M = demo latent bank size, D = latent size. Every function
is jittable; ``mode`` / ``block`` / ``interval`` style arguments that change shapes or code paths
are static Python values. Each function has a NumPy loop reference in ``tests/test_targets.py``.

Critic target (paper, "Critic — intra-chunk n-step Q"):

    y_t = sum_{k < n_eff} gamma^k r'_{t+k} + gamma^{n_eff} * bootstrap * min_i Q'_i(s_{t+n_eff}, .)

with ``r'`` from :func:`shaped_rewards`, ``n_eff`` / ``bootstrap`` / ``mask`` from the replay
``Batch`` (the window stops at the episode end; a termination stops bootstrapping, a time-limit
truncation does not).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

ANCHOR_MODES = ("none", "constant", "linear")


def shaped_rewards(
    rewards: jax.Array, intrinsic: jax.Array, terminated: jax.Array
) -> jax.Array:
    """r' = where(terminated, rewards, intrinsic)  (all [..., n] → f32[..., n]).

    Paper: "the intrinsic reward replaces r_t on non-terminal steps; the task reward stays on
    terminal ones." With the sparse task reward (nonzero only on the terminating success step)
    this equals ``rewards + intrinsic * (1 - terminated)``; we implement the literal replacement.
    Truncation steps are non-terminal and get the intrinsic reward. Multiply by the window mask
    (``nstep_return`` does) so steps past the episode end contribute nothing.
    """
    rewards = jnp.asarray(rewards, jnp.float32)
    intrinsic = jnp.asarray(intrinsic, jnp.float32)
    return jnp.where(jnp.asarray(terminated, bool), rewards, intrinsic)


def nstep_return(rewards: jax.Array, mask: jax.Array, gamma: float | jax.Array) -> jax.Array:
    """f32[N] = sum_k gamma^k * rewards[:, k] * mask[:, k]; rewards, mask: [N, n]."""
    rewards = jnp.asarray(rewards, jnp.float32)
    n = rewards.shape[-1]
    disc = jnp.asarray(gamma, jnp.float32) ** jnp.arange(n, dtype=jnp.float32)
    return jnp.sum(rewards * jnp.asarray(mask, jnp.float32) * disc, axis=-1)


def bootstrap_discount(
    n_eff: jax.Array, bootstrap: jax.Array, gamma: float | jax.Array
) -> jax.Array:
    """f32[N] = gamma^{n_eff} * bootstrap; n_eff int32[N], bootstrap bool[N]."""
    g = jnp.asarray(gamma, jnp.float32) ** jnp.asarray(n_eff, jnp.float32)
    return g * jnp.asarray(bootstrap, jnp.float32)


def td_target(ret: jax.Array, discount: jax.Array, next_q: jax.Array) -> jax.Array:
    """f32[N] = stop_gradient(ret + discount * next_q); next_q is min_i Q'_i(s', pi(s') + eps)."""
    return jax.lax.stop_gradient(
        jnp.asarray(ret, jnp.float32) + jnp.asarray(discount, jnp.float32) * next_q
    )


def anchor_reward(
    dist: jax.Array,
    step: jax.Array,
    interval: int | jax.Array,
    margin: float | jax.Array,
    bonus: float | jax.Array,
    mode: str = "constant",
    max_steps: int | jax.Array = 1,
) -> jax.Array:
    """Self-supervised anchor reward for states s_t (paper: r_int = a if t ≡ 0 (mod K) and
    d(s_t) < m, else 0; t = episode step).

    dist: f32[N] d(s_t) = min_d ||G(s_t) - G(s_d)||^2; step: int32[N] episode step of s_t.
    mode (static): 'none' → 0; 'constant' → ``bonus`` at anchors; 'linear' → ``bonus * step /
    max_steps`` at anchors (grows with the episode step). Returns f32[N].
    """
    if mode not in ANCHOR_MODES:
        raise ValueError(f"anchor mode must be one of {ANCHOR_MODES}, got {mode!r}")
    dist = jnp.asarray(dist, jnp.float32)
    if mode == "none":
        return jnp.zeros_like(dist)
    step = jnp.asarray(step, jnp.int32)
    at_anchor = jnp.logical_and(jnp.mod(step, interval) == 0, dist < margin)
    bonus = jnp.asarray(bonus, jnp.float32)
    if mode == "constant":
        value = jnp.broadcast_to(bonus, dist.shape)
    else:
        value = bonus * step.astype(jnp.float32) / jnp.asarray(max_steps, jnp.float32)
    return jnp.where(at_anchor, value, 0.0)


def min_sq_distance(latents: jax.Array, bank: jax.Array, block: int = 2048) -> jax.Array:
    """f32[N] = min_j ||x - b_j||^2 over a bank f32[M, D] for latents f32[N, D].

    Uses ||x||^2 + ||b||^2 - 2 x·b (clamped at 0, matmul at HIGHEST precision) and scans the bank
    in blocks of ``block`` rows (static), so memory is O(N * block) whatever M is.
    """
    x = jnp.asarray(latents, jnp.float32)
    bank = jnp.asarray(bank, jnp.float32)
    M, D = bank.shape
    blk = max(1, min(int(block), M))
    nb = -(-M // blk)
    pad = nb * blk - M
    banks = jnp.pad(bank, ((0, pad), (0, 0))).reshape(nb, blk, D)
    live = (jnp.arange(nb * blk) < M).reshape(nb, blk)
    xx = jnp.sum(x * x, axis=-1)  # [N]

    def body(best, inp):
        b, ok = inp
        bb = jnp.sum(b * b, axis=-1)  # [blk]
        xb = jnp.matmul(x, b.T, precision=jax.lax.Precision.HIGHEST)  # [N, blk]
        d = jnp.maximum(xx[:, None] + bb[None, :] - 2.0 * xb, 0.0)
        d = jnp.where(ok[None, :], d, jnp.inf)
        return jnp.minimum(best, jnp.min(d, axis=-1)), None

    init = jnp.full(x.shape[:1], jnp.inf, jnp.float32)
    best, _ = jax.lax.scan(body, init, (banks, live))
    return best
