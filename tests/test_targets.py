"""targets.py vs plain NumPy loops."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ac3_jax import targets

RNG = np.random.default_rng(0)


def test_shaped_rewards():
    r = (RNG.random((5, 4)) < 0.3).astype(np.float32)
    intr = RNG.random((5, 4)).astype(np.float32)
    term = RNG.random((5, 4)) < 0.4
    out = np.asarray(jax.jit(targets.shaped_rewards)(r, intr, term))
    ref = np.zeros_like(r)
    for i in range(5):
        for k in range(4):
            ref[i, k] = r[i, k] if term[i, k] else intr[i, k]
    np.testing.assert_allclose(out, ref)


def test_nstep_return_discount_target():
    N, n, gamma = 7, 4, 0.97
    r = RNG.normal(size=(N, n)).astype(np.float32)
    k_end = RNG.integers(0, n, size=N)
    mask = (np.arange(n)[None] <= k_end[:, None]).astype(np.float32)
    n_eff = (k_end + 1).astype(np.int32)
    boot = RNG.random(N) < 0.5
    next_q = RNG.normal(size=N).astype(np.float32)

    @jax.jit
    def f(r, mask, n_eff, boot, next_q):
        ret = targets.nstep_return(r, mask, gamma)
        disc = targets.bootstrap_discount(n_eff, boot, gamma)
        return ret, disc, targets.td_target(ret, disc, next_q)

    ret, disc, y = map(np.asarray, f(r, mask, n_eff, boot, next_q))
    for i in range(N):
        s = 0.0
        for k in range(n):
            s += gamma**k * r[i, k] * mask[i, k]
        d = gamma ** n_eff[i] * float(boot[i])
        np.testing.assert_allclose(ret[i], s, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(disc[i], d, rtol=1e-5)
        np.testing.assert_allclose(y[i], s + d * next_q[i], rtol=1e-5, atol=1e-6)
    # the target carries no gradient into next_q
    g = jax.grad(lambda q: jnp.sum(targets.td_target(ret, disc, q)))(jnp.asarray(next_q))
    assert np.all(np.asarray(g) == 0)


@pytest.mark.parametrize("mode", ["none", "constant", "linear"])
def test_anchor_reward(mode):
    N, K, m, a, max_steps = 64, 4, 0.5, 0.3, 40
    dist = RNG.random(N).astype(np.float32)
    step = RNG.integers(0, max_steps, size=N).astype(np.int32)
    f = jax.jit(functools.partial(targets.anchor_reward, mode=mode, max_steps=max_steps))
    out = np.asarray(f(dist, step, K, m, a))
    for i in range(N):
        hit = step[i] % K == 0 and dist[i] < m
        if mode == "none":
            ref = 0.0
        elif mode == "constant":
            ref = a if hit else 0.0
        else:
            ref = a * step[i] / max_steps if hit else 0.0
        np.testing.assert_allclose(out[i], ref, rtol=1e-6, atol=1e-7)
    if mode != "none":
        assert np.any(out > 0)


def test_anchor_reward_bad_mode():
    with pytest.raises(ValueError, match="constant"):
        targets.anchor_reward(jnp.zeros(3), jnp.zeros(3, jnp.int32), 16, 0.5, 0.1, mode="const")


@pytest.mark.parametrize("M,block", [(37, 8), (5, 64), (16, 16)])
def test_min_sq_distance(M, block):
    N, D = 9, 6
    x = RNG.normal(size=(N, D)).astype(np.float32)
    bank = RNG.normal(size=(M, D)).astype(np.float32)
    bank[M // 2] = x[0]  # an exact match gives 0, never negative
    out = np.asarray(jax.jit(targets.min_sq_distance, static_argnames="block")(x, bank, block=block))
    for i in range(N):
        ref = min(float(np.sum((x[i].astype(np.float64) - bank[j]) ** 2)) for j in range(M))
        np.testing.assert_allclose(out[i], ref, rtol=1e-4, atol=1e-5)
    assert out[0] >= 0 and out[0] < 1e-5
