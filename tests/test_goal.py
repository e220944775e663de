"""ac3_jax/goal.py: the pre-training equals a plain closure-built reference bit for bit, with and
without the normaliser, and its programs are built once per shape (every seed of a grid used to
trace and compile its own)."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from ac3_jax import goal, losses, networks
from ac3_jax.agent import ObsNorm
from ac3_jax.config import RewardConfig

D, T, F = 4, 21, 5
LENGTHS = np.array([20, 15, 18, 12])
CFG = RewardConfig(goal_resamples=2, goal_epochs=2, goal_batch=16)


def _apply(p, o):
    return jnp.tanh(o["x"] @ p["w"])


def _reference(params, demo_obs, lengths, cfg, key, normalize):
    """The pre-training as written before 2026-12-24: the epoch jitted per call, closing over
    the loss, the optimiser and the normaliser."""
    tx = optax.adamw(cfg.goal_lr)
    opt_state = tx.init(params)
    state_lengths = jnp.asarray(lengths, jnp.int32) + 1
    max_length = int(np.max(lengths)) + 1

    def loss_fn(p, q, pos, neg):
        z = _apply(p, normalize(q)), _apply(p, normalize(pos)), _apply(p, normalize(neg))
        return losses.triplet_loss(*z, cfg.margin)

    @jax.jit
    def epoch(p, opt_state, trip, key, demo_obs):
        q_idx, p_idx, n_idx = trip
        m = q_idx.shape[0]
        nb, bs = max(m // cfg.goal_batch, 1), min(cfg.goal_batch, m)
        perm = jax.random.permutation(key, m)[: nb * bs].reshape(nb, bs)

        def body(carry, ix):
            p, o = carry
            l, g = jax.value_and_grad(loss_fn)(p, goal.gather_states(demo_obs, q_idx[ix]),
                                               goal.gather_states(demo_obs, p_idx[ix]),
                                               goal.gather_states(demo_obs, n_idx[ix]))
            u, o = tx.update(g, o, p)
            return (optax.apply_updates(p, u), o), l

        (p, opt_state), ls = jax.lax.scan(body, (p, opt_state), perm)
        return p, opt_state, ls.mean()

    hist = []
    for _ in range(cfg.goal_resamples):
        key, k_trip = jax.random.split(key)
        trip = goal._sample_triplets(k_trip, state_lengths, max_length=max_length,
                                     pos_window=cfg.pos_window, neg_gap_frac=cfg.neg_gap_frac,
                                     negs_per_pos=cfg.negs_per_pos)
        for _ in range(cfg.goal_epochs):
            key, k_ep = jax.random.split(key)
            params, opt_state, l = epoch(params, opt_state, trip, k_ep, demo_obs)
            hist.append(float(l))
    return params, hist


@pytest.fixture(scope="module")
def data():
    obs = {"x": jax.random.normal(jax.random.PRNGKey(2), (D, T, F))}
    params = {"w": jax.random.normal(jax.random.PRNGKey(1), (F, 8))}
    norm = ObsNorm(mean={"x": jnp.full(F, 0.3, jnp.float32)}, std={"x": jnp.linspace(0.5, 2.0, F)})
    return obs, params, norm


@pytest.mark.parametrize("with_norm", [True, False])
def test_pretrain_and_bank_equal_the_closure_reference(data, with_norm):
    obs, params, norm = data
    n = norm if with_norm else None
    p, hist = goal.pretrain(_apply, params, obs, LENGTHS, CFG, jax.random.PRNGKey(3), normalize=n)
    p_ref, hist_ref = _reference(params, obs, LENGTHS, CFG, jax.random.PRNGKey(3),
                                 norm if with_norm else (lambda o: o))
    assert hist == hist_ref and len(hist) == CFG.goal_resamples * CFG.goal_epochs
    np.testing.assert_array_equal(p["w"], p_ref["w"])
    assert not np.array_equal(p["w"], params["w"])  # it trained
    bank = goal.latent_bank(_apply, p, obs, LENGTHS, n)
    states = np.concatenate([np.asarray(obs["x"][d, : l + 1]) for d, l in enumerate(LENGTHS)])
    x = (states - np.asarray(norm.mean["x"])) / np.asarray(norm.std["x"]) if with_norm else states
    np.testing.assert_allclose(bank, np.tanh(x @ np.asarray(p["w"])), rtol=1e-5, atol=1e-6)
    assert bank.shape == (int(np.sum(LENGTHS + 1)), 8)


def test_programs_are_built_once_per_shape(data):
    """A second and third pre-training (other key, other start, other normaliser values, as the
    seeds of a grid have) neither trace nor compile again; equal goal nets applied through
    ModuleApply share the program."""
    obs, params, norm = data
    net = networks.GoalNet(networks.StateEncoder(32, 32, ("x",)), 8, True)
    inp = {"x": obs["x"]}
    p0 = net.init(jax.random.PRNGKey(0), {"x": inp["x"][0]})["params"]
    goal.pretrain(goal.ModuleApply(net), p0, inp, LENGTHS, CFG, jax.random.PRNGKey(0), normalize=norm)
    goal.latent_bank(goal.ModuleApply(net), p0, inp, LENGTHS, norm)
    n_epoch, n_bank = goal._epoch._cache_size(), goal._bank._cache_size()
    other = ObsNorm(mean={"x": jnp.zeros(F)}, std={"x": jnp.ones(F)})
    for seed in (1, 2):
        net2 = networks.GoalNet(networks.StateEncoder(32, 32, ("x",)), 8, True)  # equal, not the same object
        p1 = net2.init(jax.random.PRNGKey(seed), {"x": inp["x"][0]})["params"]
        goal.pretrain(goal.ModuleApply(net2), p1, inp, LENGTHS, CFG, jax.random.PRNGKey(seed),
                      normalize=other)
        goal.latent_bank(goal.ModuleApply(net2), p1, inp, LENGTHS, other)
    assert goal._epoch._cache_size() == n_epoch and goal._bank._cache_size() == n_bank
