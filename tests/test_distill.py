"""Ascent distillation (agent.distill_ascent_steps > 0): the ascent against a NumPy loop on a
quadratic critic, the loss term and its gradient against their definitions, and the term in every
update path (fused, sequential, own actor batch, shared encoder, traced λ_Q)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ac3_jax import losses
from ac3_jax.config import AgentConfig, TrainConfig, validate
from tests.test_agent import A, C, N, _agent, _batch


def _quadratic_critic(centers, weights):
    """Twin Q_i(a) = −Σ_{c,k} w_i[c,k]·(a[c,k] − z_i[n,c,k])² for centres z [2, N, C, A]."""
    def q_fn(a):
        return -(weights[:, None] * (a[None] - centers) ** 2).sum((-2, -1))
    return q_fn


def _numpy_ascent(a, centers, weights, steps, eta):
    a = np.array(a, np.float64)
    for _ in range(steps):
        q = -(weights[:, None] * (a[None] - centers) ** 2).sum((-2, -1))  # [2, N]
        i = q.argmin(0)  # the lower twin of each sample
        g = np.stack([-2 * weights[i[n]] * (a[n] - centers[i[n], n]) for n in range(a.shape[0])])
        rms = np.sqrt((g**2).mean((-2, -1), keepdims=True)) + 1e-12
        a = np.clip(a + eta * g / rms, -1.0, 1.0)
    return a


def test_ascent_matches_a_numpy_loop_on_a_quadratic_critic():
    rng = np.random.default_rng(0)
    centers = rng.uniform(-1.5, 1.5, (2, N, C, A)).astype(np.float32)  # some outside [-1, 1]: clip
    weights = rng.uniform(0.5, 2.0, (2, C, A)).astype(np.float32)
    a0 = rng.uniform(-1, 1, (N, C, A)).astype(np.float32)
    q_fn = _quadratic_critic(jnp.asarray(centers), jnp.asarray(weights))
    for steps, eta in ((1, 0.05), (5, 0.2)):
        got = jax.jit(lambda a: losses.ascend(q_fn, a, steps, eta))(a0)
        ref = _numpy_ascent(a0, centers, weights, steps, eta)
        np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)
        assert not np.allclose(got, a0)
    # every step moves each sample by eta in rms over its entries (no entry clipped at 1 step)
    one = np.asarray(losses.ascend(q_fn, jnp.asarray(a0) * 0.5, 1, 0.05))
    np.testing.assert_allclose(np.sqrt(((one - a0 * 0.5) ** 2).mean((1, 2))), 0.05, rtol=1e-4)


@pytest.mark.parametrize("reduction", ["mean", "sum"])
def test_distill_term_and_gradient_match_their_definition(reduction):
    cfg = AgentConfig(chunk_len=C, nstep=2, lambda_q=0.5, distill_ascent_steps=3, lambda_distill=2.5,
                      bc_reduction=reduction)
    batch = _batch(jax.random.PRNGKey(0))
    rng = np.random.default_rng(1)
    pred = jnp.asarray(rng.uniform(-1, 1, (N, C, A)), jnp.float32)
    target = jnp.asarray(rng.uniform(-1, 1, (N, C, A)), jnp.float32)
    loss_d, m_d = losses.actor_objective(pred, None, batch, cfg, 0.0, target)
    loss_0, m_0 = losses.actor_objective(pred, None, batch, cfg, 0.0)
    m = np.asarray(batch.valid & batch.success, np.float64)
    diff = np.asarray(pred, np.float64) - np.asarray(target, np.float64)
    per = (diff**2).sum((1, 2)) if reduction == "sum" else (diff**2).mean((1, 2))
    ref = (per * m).sum() / m.sum()
    np.testing.assert_allclose(m_d["actor/distill_loss"], ref, rtol=1e-5)
    np.testing.assert_allclose(loss_d - loss_0, 2.5 * ref, rtol=1e-5)
    shift = np.sqrt((diff**2).mean((1, 2)))
    np.testing.assert_allclose(m_d["actor/distill_shift"], (shift * m).sum() / m.sum(), rtol=1e-5)
    assert "actor/distill_loss" not in m_0
    # d/dpred of the term: 2λ_A·m·(pred − target)/B_m (/(C·A) for "mean"); the target is constant
    g = jax.grad(lambda p: losses.actor_objective(p, None, batch, cfg, 0.0, target)[0]
                 - losses.actor_objective(p, None, batch, cfg, 0.0)[0])(pred)
    scale = 1.0 if reduction == "sum" else 1.0 / (C * A)
    np.testing.assert_allclose(g, 2 * 2.5 * scale * m[:, None, None] * diff / m.sum(), rtol=1e-4, atol=1e-7)
    # q_on_all: the term runs over every valid sample, as the Q term does
    cfg_all = AgentConfig(chunk_len=C, nstep=2, distill_ascent_steps=3, q_on_all=True, bc_reduction=reduction)
    v = np.asarray(batch.valid, np.float64)
    np.testing.assert_allclose(losses.actor_objective(pred, None, batch, cfg_all, 0.0, target)[1]["actor/distill_loss"],
                               (per * v).sum() / v.sum(), rtol=1e-5)


def _ascent_target(agent, critic_params, obs, pred):
    cfg = agent.cfg
    return losses.ascend(lambda a: agent.critic_apply(critic_params, obs, a), pred,
                         cfg.distill_ascent_steps, cfg.distill_ascent_eta)


@pytest.mark.parametrize("own_actor_batch", [False, True])
def test_fused_gradients_with_distillation_equal_the_written_out_loss(own_actor_batch):
    """The fused update's actor gradient with the term = jax.grad of BC + λ_Q·Q + λ_A·distill
    written out with the target from ``ascend`` on the online critic; it differs from the
    gradient without the term; and the sequential actor loss equals it."""
    kw = dict(distill_ascent_steps=4, distill_ascent_eta=0.05, lambda_distill=3.0,
              actor_batch="success" if own_actor_batch else "shared")
    agent = _agent(**kw)
    batch = _batch(jax.random.PRNGKey(5))
    ab = _batch(jax.random.PRNGKey(6)).replace(success=jnp.ones((N,), bool)) if own_actor_batch else batch
    state = agent.init(jax.random.PRNGKey(1), batch.obs)
    key = jax.random.PRNGKey(2)
    g_c, g_a, m = jax.jit(agent.fused_grads)(state, batch, key, ab if own_actor_batch else None)
    cfg = agent.cfg

    def actor_loss(actor):
        pred = agent.actor_apply(actor, ab.obs)
        target = _ascent_target(agent, state.critic, ab.obs, jax.lax.stop_gradient(pred))
        q = agent.critic_apply(state.critic, ab.obs, pred).min(0)
        return losses.actor_objective(pred, q, ab, cfg, cfg.lambda_q, target)

    (_, m_ref), ref = jax.value_and_grad(actor_loss, has_aux=True)(state.actor)
    for x, y in zip(jax.tree.leaves(g_a), jax.tree.leaves(ref)):
        np.testing.assert_allclose(x, y, rtol=2e-4, atol=1e-6)
    for k in ("actor/distill_loss", "actor/distill_shift", "actor/loss"):
        np.testing.assert_allclose(m[k], m_ref[k], rtol=1e-5)
    assert float(m["actor/distill_shift"]) > 0
    # the sequential form's actor loss (same critic) gives the same gradient
    (_, _), g_seq = jax.value_and_grad(agent._actor_loss, has_aux=True)(state.actor, state.critic, ab)
    for x, y in zip(jax.tree.leaves(g_seq), jax.tree.leaves(ref)):
        np.testing.assert_allclose(x, y, rtol=2e-4, atol=1e-6)
    # the critic's gradient does not see the term; the actor's does
    base = _agent(actor_batch=kw["actor_batch"])
    g_c0, g_a0, m0 = jax.jit(base.fused_grads)(state, batch, key, ab if own_actor_batch else None)
    for x, y in zip(jax.tree.leaves(g_c), jax.tree.leaves(g_c0)):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-7)
    assert not all(np.allclose(x, y) for x, y in zip(jax.tree.leaves(g_a), jax.tree.leaves(g_a0)))
    assert "actor/distill_loss" not in m0


def test_shared_encoder_distillation_uses_the_stopped_features():
    agent = _agent(encoder_sharing="critic", distill_ascent_steps=3, lambda_distill=2.0)
    batch = _batch(jax.random.PRNGKey(8))
    state = agent.init(jax.random.PRNGKey(1), batch.obs)
    key, sg, cfg = jax.random.PRNGKey(2), jax.lax.stop_gradient, agent.cfg
    trunk = {k: v for k, v in state.actor.items() if k != "encoder"}

    def actor_loss(trunk):
        f = sg(agent.encode(state.actor["encoder"], batch.obs))
        pred = agent.actor_trunk_apply(trunk, f)
        target = losses.ascend(lambda a: agent.critic_feat_apply(state.critic, f, a), sg(pred), 3,
                               cfg.distill_ascent_eta)
        q = agent.critic_feat_apply(state.critic, f, pred).min(0)
        return losses.actor_objective(pred, q, batch, cfg, cfg.lambda_q, target)[0]

    ref = jax.grad(actor_loss)(trunk)
    _, g_a, m = jax.jit(agent.fused_grads)(state, batch, key)
    got = {k: v for k, v in g_a.items() if k != "encoder"}
    for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
        np.testing.assert_allclose(x, y, rtol=2e-4, atol=1e-6)
    assert "actor/distill_loss" in m


@pytest.mark.parametrize("fused", [True, False])
def test_traced_lambda_q_with_distillation_equals_the_static_one(fused):
    batch = _batch(jax.random.PRNGKey(7))
    key = jax.random.PRNGKey(0)
    agent = _agent(fused_update=fused, distill_ascent_steps=2)
    state = agent.init(jax.random.PRNGKey(1), batch.obs)
    ref_agent = _agent(fused_update=fused, lambda_q=2.0, distill_ascent_steps=2)
    ref, m_ref = jax.jit(ref_agent.update)(state, batch, key)
    got, m = jax.jit(lambda st, lam: agent.update(st, batch, key, lambda_q=lam))(state, jnp.float32(2.0))
    for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
        np.testing.assert_allclose(x, y, rtol=2e-5, atol=1e-7)
    np.testing.assert_allclose(m["actor/distill_loss"], m_ref["actor/distill_loss"], rtol=1e-5)


def test_bad_distillation_configs_are_refused():
    with pytest.raises(ValueError, match="agent.distill_ascent_steps.*method='ac3'"):
        validate(TrainConfig(method="bc", agent=AgentConfig(distill_ascent_steps=3)))
    with pytest.raises(ValueError, match="agent.distill_ascent_steps=-1"):
        validate(TrainConfig(agent=AgentConfig(distill_ascent_steps=-1)))
    with pytest.raises(ValueError, match="agent.distill_ascent_eta"):
        validate(TrainConfig(agent=AgentConfig(distill_ascent_steps=3, distill_ascent_eta=0.0)))
    with pytest.raises(ValueError, match="agent.lambda_distill"):
        validate(TrainConfig(agent=AgentConfig(distill_ascent_steps=3, lambda_distill=-1.0)))
    validate(TrainConfig(agent=AgentConfig(distill_ascent_steps=3)))
