"""The fused update computes the same gradients as the separate critic and actor losses (with the
critic before its step), and the bf16 compute mode stays close to float32."""

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ac3_jax import losses
from ac3_jax.agent import Agent
from ac3_jax.config import AgentConfig, NetworkConfig
from ac3_jax.replay import Batch

N, C, A, n = 6, 4, 3, 2


def _batch(key) -> Batch:
    ks = jax.random.split(key, 8)
    obs = lambda k: {"proprio": jax.random.normal(k, (N, 5)), "privileged": jax.random.normal(k, (N, 4)) * 2}
    term = jnp.zeros((N, n), bool).at[1, 1].set(True)
    return Batch(
        obs=obs(ks[0]),
        actions=jax.random.uniform(ks[1], (N, C, A), minval=-1, maxval=1),
        # rows 0 and 2 (successful) and 4 end inside their chunk: padded from step 2, 3, 1
        chunk_valid=jnp.ones((N, C), bool).at[0, 2:].set(False).at[2, 3:].set(False).at[4, 1:].set(False),
        rewards=jax.random.uniform(ks[2], (N, n)),
        intrinsic=jnp.zeros((N, n)),
        terminated=term,
        mask=jnp.ones((N, n)),
        next_obs=obs(ks[3]),
        n_eff=jnp.full((N,), n, jnp.int32),
        bootstrap=jnp.ones((N,), bool).at[1].set(False),
        success=jnp.array([True, False, True, True, False, True]),
        step=jnp.arange(N, dtype=jnp.int32),
        valid=jnp.ones((N,), bool).at[5].set(False),
        index=jnp.zeros((N, 2), jnp.int32),
        source=jnp.zeros((N,), jnp.int32),
    )


def _agent(dtype="float32", lambda_q=0.5, encoder_sharing="separate", gru_impl="custom", **agent_kw):
    cfg = AgentConfig(chunk_len=C, nstep=n, batch_size=N, lambda_q=lambda_q, **agent_kw)
    net = NetworkConfig(hidden=16, gru=16, feature_dim=16, goal_dim=8, dtype=dtype,
                        encoder_sharing=encoder_sharing, gru_impl=gru_impl)
    return Agent(A, "state", ("privileged", "proprio"), cfg, net)


def test_fused_gradients_equal_separate_losses():
    agent = _agent()
    batch = _batch(jax.random.PRNGKey(0))
    state = agent.init(jax.random.PRNGKey(1), batch.obs)
    # make the target critic differ from the online one
    state = state.replace(critic_target=jax.tree.map(lambda p: p * 0.9, state.critic))
    key = jax.random.PRNGKey(2)
    g_c, g_a, m = jax.jit(agent.fused_grads)(state, batch, key)
    (_, m_c), ref_c = jax.value_and_grad(agent._critic_loss, has_aux=True)(
        state.critic, state.critic_target, state.actor, batch, key)
    (_, m_a), ref_a = jax.value_and_grad(agent._actor_loss, has_aux=True)(state.actor, state.critic, batch)
    for got, ref in ((g_c, ref_c), (g_a, ref_a)):
        for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
            np.testing.assert_allclose(x, y, rtol=2e-4, atol=1e-6)
    for k in ("critic/loss", "critic/target_q_mean", "actor/bc_loss", "actor/q_pi", "actor/b_succ"):
        np.testing.assert_allclose(m[k], {**m_c, **m_a}[k], rtol=1e-5, atol=1e-6)
    # the Q term reaches the actor: its gradient differs from the BC-only gradient
    bc_only = jax.grad(lambda p: losses.actor_objective(agent.actor_apply(p, batch.obs), None, batch,
                                                        agent.cfg, 0.0)[0])(state.actor)
    assert not all(np.allclose(x, y) for x, y in zip(jax.tree.leaves(g_a), jax.tree.leaves(bc_only)))


def test_fused_gradients_with_own_actor_batch():
    """agent.actor_batch='success': the critic's TD loss on one batch, the actor's BC + Q terms on
    another (the successful-episode batch), in the same fused pass."""
    agent = _agent(actor_batch="success")
    batch = _batch(jax.random.PRNGKey(5))
    ab = _batch(jax.random.PRNGKey(6))
    ab = ab.replace(success=jnp.ones((N,), bool))
    state = agent.init(jax.random.PRNGKey(1), batch.obs)
    key = jax.random.PRNGKey(2)
    g_c, g_a, m = jax.jit(agent.fused_grads)(state, batch, key, ab)
    _, ref_c = jax.value_and_grad(agent._critic_loss, has_aux=True)(
        state.critic, state.critic_target, state.actor, batch, key)
    (_, m_a), ref_a = jax.value_and_grad(agent._actor_loss, has_aux=True)(state.actor, state.critic, ab)
    for got, ref in ((g_c, ref_c), (g_a, ref_a)):
        for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
            np.testing.assert_allclose(x, y, rtol=2e-4, atol=1e-6)
    assert float(m["actor/b_succ"]) == float(ab.valid.sum()) == float(m_a["actor/b_succ"])
    # and it differs from using the critic's batch for the actor
    g_shared = agent.fused_grads(state, batch, key)[1]
    assert not all(np.allclose(x, y) for x, y in zip(jax.tree.leaves(g_a), jax.tree.leaves(g_shared)))


@pytest.mark.parametrize("sharing", ["critic", "joint"])
@pytest.mark.parametrize("own_actor_batch", [False, True])
def test_shared_encoder_gradients_equal_their_definition(own_actor_batch, sharing):
    """network.encoder_sharing='critic': the encoder (the actor's "encoder" parameters) gets the
    TD loss's gradient only; the actor trunk gets the actor loss's gradient on the encoder's
    features with the gradient stopped; the target critics read the online encoder's features
    of s'. 'joint': the encoder gets the actor loss's gradient through the trunk's input too
    (the critics' reading of the features for the Q term stays stopped). Reference: jax.grad of
    the two losses written out from these definitions."""
    joint = sharing == "joint"
    agent = _agent(encoder_sharing=sharing, actor_batch="success" if own_actor_batch else "shared")
    batch = _batch(jax.random.PRNGKey(8))
    ab = _batch(jax.random.PRNGKey(9)).replace(success=jnp.ones((N,), bool)) if own_actor_batch else batch
    state = agent.init(jax.random.PRNGKey(1), batch.obs)
    state = state.replace(critic_target=jax.tree.map(lambda p: p * 0.9, state.critic))
    # one encoder: the critics own none, the actor's tree is the separate agent's
    assert "encoder" in state.actor
    assert not any("encoder" in jax.tree_util.keystr(path)
                   for path, _ in jax.tree_util.tree_leaves_with_path(state.critic))
    sep = _agent().init(jax.random.PRNGKey(1), batch.obs)
    assert jax.tree.structure(sep.actor) == jax.tree.structure(state.actor)
    key, sg, cfg = jax.random.PRNGKey(2), jax.lax.stop_gradient, agent.cfg
    trunk = {k: v for k, v in state.actor.items() if k != "encoder"}

    def critic_loss(critic, enc):
        f_next = sg(agent.encode(enc, batch.next_obs))
        next_a = agent.actor_trunk_apply(trunk, f_next)
        y = losses.critic_target(lambda p, _o, a: agent.critic_feat_apply(p, f_next, a),
                                 state.critic_target, next_a, batch, key, cfg)
        q = agent.critic_feat_apply(critic, agent.encode(enc, batch.obs), batch.actions)
        return losses.td_loss(q, y, batch.valid)[0]

    def actor_loss(trunk, enc):
        f = agent.encode(enc, ab.obs)
        pred = agent.actor_trunk_apply(trunk, f if joint else sg(f))
        q = agent.critic_feat_apply(state.critic, sg(f), pred).min(0)
        return losses.actor_objective(pred, q, ab, cfg, cfg.lambda_q)[0]

    ref_c, ref_enc = jax.grad(critic_loss, argnums=(0, 1))(state.critic, state.actor["encoder"])
    ref_trunk, ref_enc_a = jax.grad(actor_loss, argnums=(0, 1))(trunk, state.actor["encoder"])
    # 'critic': the actor loss leaves the encoder alone; 'joint': it adds a nonzero gradient
    assert any(float(jnp.abs(x).max()) > 0 for x in jax.tree.leaves(ref_enc_a)) == joint
    ref_enc = jax.tree.map(jnp.add, ref_enc, ref_enc_a)
    g_c, g_a, m = jax.jit(agent.fused_grads)(state, batch, key, ab if own_actor_batch else None)
    assert jax.tree.structure(g_a) == jax.tree.structure(state.actor)
    for got, ref in ((g_c, ref_c), (g_a["encoder"], ref_enc),
                     ({k: v for k, v in g_a.items() if k != "encoder"}, ref_trunk)):
        assert jax.tree.structure(got) == jax.tree.structure(ref)
        for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
            np.testing.assert_allclose(x, y, rtol=2e-4, atol=1e-6)
    assert any(float(jnp.abs(x).max()) > 0 for x in jax.tree.leaves(g_a["encoder"]))
    np.testing.assert_allclose(m["critic/loss"], critic_loss(state.critic, state.actor["encoder"]), rtol=1e-5)
    # critic_apply on critic_view(state) is the encoder followed by the critic trunk
    q = agent.critic_apply(agent.critic_view(state), batch.obs, batch.actions)
    q_ref = agent.critic_feat_apply(state.critic, agent.encode(state.actor["encoder"], batch.obs), batch.actions)
    np.testing.assert_allclose(q, q_ref, rtol=1e-6)
    # one update moves actor (encoder included), critic and target, and stays finite
    new, m = jax.jit(agent.update)(state, batch, key, ab if own_actor_batch else None)
    assert all(np.isfinite(float(v)) for v in m.values())
    for before, after in ((state.actor["encoder"], new.actor["encoder"]), (state.actor["head"], new.actor["head"]),
                          (state.critic, new.critic), (state.critic_target, new.critic_target)):
        assert any(not np.allclose(x, y) for x, y in zip(jax.tree.leaves(before), jax.tree.leaves(after)))


def _fused_grads_match(option, encoder_sharing, own_actor_batch, batch_seed, key_seed, metric_keys,
                       base_option=None):
    """Assert that the fused update's gradients and metrics (``metric_keys``; None: all) with the
    agent options ``option`` equal the default joint pass's (or ``base_option``'s), on a target
    critic unlike the online one (so reading the wrong parameters shows). Returns what the
    caller checks further: (common agent kwargs, the optioned agent, state, batch, actor batch,
    key, its fused_grads)."""
    kw = dict(encoder_sharing=encoder_sharing, actor_batch="success" if own_actor_batch else "shared")
    base, other = _agent(**(base_option or {}), **kw), _agent(**option, **kw)
    batch = _batch(jax.random.PRNGKey(batch_seed))
    ab = (_batch(jax.random.PRNGKey(batch_seed + 1)).replace(success=jnp.ones((N,), bool))
          if own_actor_batch else None)
    state = base.init(jax.random.PRNGKey(1), batch.obs)
    state = state.replace(critic_target=jax.tree.map(lambda p: p * 0.8 + 0.01, state.critic))
    key = jax.random.PRNGKey(key_seed)
    ref = jax.jit(base.fused_grads)(state, batch, key, ab)
    got = jax.jit(other.fused_grads)(state, batch, key, ab)
    for x, y in zip(jax.tree.leaves(got[:2]), jax.tree.leaves(ref[:2])):
        np.testing.assert_allclose(x, y, rtol=2e-4, atol=1e-6)
    assert set(got[2]) == set(ref[2])
    for k in ref[2] if metric_keys is None else metric_keys:
        np.testing.assert_allclose(got[2][k], ref[2][k], rtol=1e-5, atol=1e-6)
    return kw, other, state, batch, ab, key, got


@pytest.mark.parametrize("encoder_sharing", ["separate", "critic"])
@pytest.mark.parametrize("own_actor_batch", [False, True])
def test_target_in_joint_pass_gives_the_same_gradients(encoder_sharing, own_actor_batch):
    """agent.target_in_joint_pass: the target twins as copy 2 of the joint critic pass give the
    fused update's gradients and metrics (same y, same smoothing noise), with the target's own
    forward pass gone from the program."""
    kw, merged, state, batch, ab, key, got = _fused_grads_match(
        dict(target_in_joint_pass=True), encoder_sharing, own_actor_batch, 11, 3,
        ("critic/loss", "critic/target_q_mean", "critic/target_q_max", "actor/q_pi", "actor/loss"))
    base = _agent(**kw)
    # another key changes the smoothing noise and so y: the merged path uses the key
    other = jax.jit(merged.fused_grads)(state, batch, jax.random.PRNGKey(4), ab)[2]["critic/target_q_mean"]
    assert float(other) != float(got[2]["critic/target_q_mean"])

    def dots(agent):
        jx = jax.make_jaxpr(agent.fused_grads)(state, batch, key, ab)
        return sum(e.primitive.name == "dot_general" for e in jx.jaxpr.eqns)
    assert dots(merged) < dots(base)


@pytest.mark.parametrize("encoder_sharing", ["separate", "critic", "joint"])
@pytest.mark.parametrize("own_actor_batch", [False, True])
def test_separate_next_action_pass_gives_the_same_gradients(encoder_sharing, own_actor_batch):
    """agent.next_action_pass='separate': π(s) with its backward and π(s') in a forward of its
    own give the joint [s; s'] pass's gradients and metrics, and no actor matmul runs on the
    2N rows any more (the joint pass's backward carried zeros for the s' half)."""
    kw, sep, state, batch, ab, key, _ = _fused_grads_match(
        dict(next_action_pass="separate"), encoder_sharing, own_actor_batch, 13, 5, None,
        base_option=dict(next_action_pass="joint"))

    def actor_dot_rows(agent):  # lhs rows of the un-batched GRU step matmuls (h·W_h forward,
        # [d_r, d_z, d_a]·W_hᵀ backward; gru = 16): the actor's (the critics' are vmapped)
        jx = jax.make_jaxpr(agent.fused_grads)(state, batch, key, ab)
        rows = []

        def walk(jaxpr):
            for e in jaxpr.eqns:
                if e.primitive.name == "dot_general" and len(e.invars[0].aval.shape) == 2 \
                        and e.invars[1].aval.shape in ((16, 48), (48, 16)):
                    rows.append(e.invars[0].aval.shape[0])
                for sub in jax.extend.core.jaxprs_in_params(e.params):
                    walk(sub)
        walk(jx.jaxpr)
        return rows
    joint_rows, sep_rows = actor_dot_rows(_agent(next_action_pass="joint", **kw)), actor_dot_rows(sep)
    assert 2 * N in joint_rows and 2 * N not in sep_rows and N in sep_rows


@pytest.mark.parametrize("encoder_sharing", ["separate", "critic", "joint"])
@pytest.mark.parametrize("own_actor_batch", [False, True])
def test_rows_joint_pass_gives_the_same_gradients(encoder_sharing, own_actor_batch):
    """agent.joint_pass='rows': the TD batch and the actor batch as the rows of ONE twin-critic
    pass with the online parameters, the parameter gradients counting the TD rows only, give
    the two-copy pass's gradients and metrics; the critic's parameters are no longer stacked
    into copies (no [2, 2, ...] parameter tensors in the program)."""
    kw, rows, state, batch, ab, key, _ = _fused_grads_match(
        dict(joint_pass="rows"), encoder_sharing, own_actor_batch, 17, 7, None,
        base_option=dict(joint_pass="copies"))

    def max_param_rank(agent):  # the largest rank of the GRU's recurrent weight in the program
        jx = jax.make_jaxpr(agent.fused_grads)(state, batch, key, ab)
        ranks = []

        def walk(jaxpr):
            for e in jaxpr.eqns:
                for v in e.outvars:
                    if v.aval.shape[-2:] == (16, 48):
                        ranks.append(len(v.aval.shape))
                for sub in jax.extend.core.jaxprs_in_params(e.params):
                    walk(sub)
        walk(jx.jaxpr)
        return max(ranks)
    assert max_param_rank(_agent(joint_pass="copies", **kw)) == 4 and max_param_rank(rows) == 3  # [copies, twins, ...]


def test_rows_limited_param_grads_match_numpy():
    """networks.rows_limited: the input's cotangent over every row, the parameters' gradient
    over the first n rows only (a NumPy Dense), and the GRU's param_rows likewise (against
    jax.grad of the unrolled loop on the first rows)."""
    from ac3_jax import networks
    x = jax.random.normal(jax.random.PRNGKey(0), (5, 3, 4))
    w = jax.random.normal(jax.random.PRNGKey(1), (4, 2))
    dy = jax.random.normal(jax.random.PRNGKey(2), (5, 3, 2))
    f = networks.rows_limited(lambda x, w: x @ w, 2)
    y, vjp = jax.vjp(f, x, w)
    dx, dw = vjp(dy)
    xn, wn, dyn = (np.asarray(a, np.float64) for a in (x, w, dy))
    np.testing.assert_allclose(y, xn @ wn, rtol=1e-5)
    np.testing.assert_allclose(dx, dyn @ wn.T, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(dw, np.einsum("bci,bco->io", xn[:2], dyn[:2]), rtol=1e-5, atol=1e-6)
    xi = jax.random.normal(jax.random.PRNGKey(3), (5, 3, 12))
    wh = jax.random.normal(jax.random.PRNGKey(4), (4, 12)) * 0.5
    bh = jax.random.normal(jax.random.PRNGKey(5), (4,))
    g = jax.random.normal(jax.random.PRNGKey(6), (5, 3, 4))
    loss = lambda fn: (lambda *a: (fn(*a) * g[: a[0].shape[0]]).sum())
    plain = lambda xi, wh, bh: networks._gru_forward(xi, wh, bh, jnp.float32, False)[0]
    rows_fn = lambda xi, wh, bh: networks.gru_recurrence(xi, wh, bh, jnp.float32, 2)
    d_rows = jax.grad(loss(rows_fn), (0, 1, 2))(xi, wh, bh)
    d_all = jax.grad(loss(plain), (0, 1, 2))(xi, wh, bh)
    d_first = jax.grad(loss(plain), (1, 2))(xi[:2], wh, bh)
    np.testing.assert_allclose(d_rows[0], d_all[0], rtol=1e-5, atol=1e-6)
    for got, ref in zip(d_rows[1:], d_first):
        np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-6)
    assert not np.allclose(d_rows[1], d_all[1])


def test_bad_joint_pass_is_refused_and_rows_applies_where_it_can():
    from ac3_jax.config import TrainConfig, validate
    with pytest.raises(ValueError, match="agent.joint_pass='stacked'; allowed: 'copies', 'rows'"):
        validate(TrainConfig(agent=AgentConfig(joint_pass="stacked")))
    validate(TrainConfig(agent=AgentConfig(joint_pass="rows", target_in_joint_pass=True)))
    assert _agent()._rows_pass() and not _agent(joint_pass="copies")._rows_pass()
    assert not _agent(target_in_joint_pass=True)._rows_pass()
    assert not _agent(split_critic_pass=True)._rows_pass()
    pallas = Agent(A, "state", ("privileged", "proprio"), AgentConfig(chunk_len=C, nstep=n, batch_size=N),
                   NetworkConfig(hidden=16, gru=16, feature_dim=16, goal_dim=8, gru_impl="pallas"))
    assert not pallas._rows_pass()
    pix = lambda sharing: Agent(A, "pixels", (), AgentConfig(), NetworkConfig(encoder_sharing=sharing))
    assert not pix("separate")._rows_pass() and pix("joint")._rows_pass()


def test_bad_next_action_pass_is_refused():
    from ac3_jax.config import TrainConfig, validate
    with pytest.raises(ValueError, match="agent.next_action_pass='both'; allowed: 'joint', 'separate'"):
        validate(TrainConfig(agent=AgentConfig(next_action_pass="both")))


def test_target_in_joint_pass_needs_the_fused_update():
    from ac3_jax.config import TrainConfig, validate
    with pytest.raises(ValueError, match="agent.target_in_joint_pass.*fused_update"):
        validate(TrainConfig(agent=AgentConfig(fused_update=False, target_in_joint_pass=True)))
    validate(TrainConfig(agent=AgentConfig(target_in_joint_pass=True)))


def test_shared_encoder_needs_the_fused_update():
    from ac3_jax.config import TrainConfig, validate
    net = dataclasses.replace(NetworkConfig(), encoder_sharing="critic")
    with pytest.raises(ValueError, match="fused_update"):
        validate(TrainConfig(network=net, agent=AgentConfig(fused_update=False)))
    validate(TrainConfig(network=net, method="bc", agent=AgentConfig(fused_update=False)))  # BC: no critic
    joint = dataclasses.replace(NetworkConfig(), encoder_sharing="joint")
    with pytest.raises(ValueError, match="encoder_sharing='joint' needs agent.fused_update"):
        validate(TrainConfig(network=joint, agent=AgentConfig(fused_update=False)))
    with pytest.raises(ValueError, match="network.encoder_sharing"):
        validate(TrainConfig(network=dataclasses.replace(NetworkConfig(), encoder_sharing="actor")))


def test_fused_and_sequential_updates_are_both_finite_and_change_params():
    batch = _batch(jax.random.PRNGKey(3))
    for fused in (True, False):
        agent = _agent(fused_update=fused)
        state = agent.init(jax.random.PRNGKey(1), batch.obs)
        new, m = jax.jit(agent.update)(state, batch, jax.random.PRNGKey(0))
        assert int(new.updates) == 1
        assert all(np.isfinite(float(v)) for v in m.values())
        for part in ("actor", "critic", "critic_target"):
            before, after = jax.tree.leaves(getattr(state, part)), jax.tree.leaves(getattr(new, part))
            assert any(not np.allclose(x, y) for x, y in zip(before, after)), part


@pytest.mark.parametrize("fused", [True, False])
def test_traced_lambda_q_equals_the_static_one(fused):
    """update(..., lambda_q=λ) with λ a traced scalar (one program for runs that differ in
    agent.lambda_q) makes the update the config with λ_Q = λ makes, for λ = 0.5 (the config's)
    and 2.0; and λ_Q changes the actor's step (else the test could not fail)."""
    batch = _batch(jax.random.PRNGKey(7))
    key = jax.random.PRNGKey(0)
    agent = _agent(fused_update=fused)  # lambda_q = 0.5
    state = agent.init(jax.random.PRNGKey(1), batch.obs)
    traced = jax.jit(lambda st, lam: agent.update(st, batch, key, lambda_q=lam))
    outs = {}
    for lam in (0.5, 2.0):
        ref_agent = _agent(fused_update=fused, lambda_q=lam)
        ref, m_ref = jax.jit(ref_agent.update)(state, batch, key)
        got, m = traced(state, jnp.float32(lam))
        for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
            np.testing.assert_allclose(x, y, rtol=2e-5, atol=1e-7)
        np.testing.assert_allclose(m["actor/loss"], m_ref["actor/loss"], rtol=1e-5)
        outs[lam] = got
    assert not all(np.allclose(x, y) for x, y in zip(jax.tree.leaves(outs[0.5].actor),
                                                     jax.tree.leaves(outs[2.0].actor)))


@pytest.mark.parametrize("gru_impl", ["custom", "lowres"])
def test_bfloat16_compute_close_to_float32(gru_impl):
    """The bf16 update (with the default GRU backward, and with "lowres", whose GRU residuals are
    then bf16 too) stays close to the float32 one: actions, Q and the gradients' direction."""
    batch = _batch(jax.random.PRNGKey(4))
    a32, a16 = _agent("float32"), _agent("bfloat16", gru_impl=gru_impl)
    p = a32.init(jax.random.PRNGKey(1), batch.obs)
    # parameters stay float32 in bf16 mode and have the same structure
    p16 = a16.init(jax.random.PRNGKey(1), batch.obs)
    assert jax.tree.structure(p16.actor) == jax.tree.structure(p.actor)
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves((p16.actor, p16.critic)))
    act32, act16 = a32.actor_apply(p.actor, batch.obs), a16.actor_apply(p.actor, batch.obs)
    assert act16.dtype == jnp.float32
    np.testing.assert_allclose(act16, act32, atol=3e-2)
    q32 = a32.critic_apply(p.critic, batch.obs, batch.actions)
    q16 = a16.critic_apply(p.critic, batch.obs, batch.actions)
    assert q16.dtype == jnp.float32
    np.testing.assert_allclose(q16, q32, atol=5e-2 * float(jnp.abs(q32).max() + 1))
    g32 = a32.fused_grads(p, batch, jax.random.PRNGKey(0))[0]
    g16 = a16.fused_grads(p, batch, jax.random.PRNGKey(0))[0]
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(g16))
    # gradients point the same way (cosine similarity per leaf group)
    v32 = jnp.concatenate([x.ravel() for x in jax.tree.leaves(g32)])
    v16 = jnp.concatenate([x.ravel() for x in jax.tree.leaves(g16)])
    cos = float(v32 @ v16 / (jnp.linalg.norm(v32) * jnp.linalg.norm(v16)))
    assert cos > 0.98, cos


def test_bad_network_dtype_is_refused():
    from ac3_jax.config import TrainConfig, validate
    cfg = TrainConfig(network=dataclasses.replace(NetworkConfig(), dtype="float16"))
    with pytest.raises(ValueError, match="network.dtype"):
        validate(cfg)
    cfg = TrainConfig(agent=AgentConfig(actor_batch="succ"))
    with pytest.raises(ValueError, match="agent.actor_batch"):
        validate(cfg)
    cfg = TrainConfig(agent=AgentConfig(actor_batch="success", actor_on_all=True))
    with pytest.raises(ValueError, match="actor_on_all"):
        validate(cfg)


def test_checkpoint_round_trip_with_zero_size_leaves(tmp_path):
    """MJX states hold zero-size arrays (e.g. no equality constraints); Orbax cannot save them, so
    the checkpointer rebuilds them from the target."""
    from ac3_jax.checkpoint import Checkpointer
    tree = {"a": jnp.arange(6.0).reshape(2, 3), "empty": jnp.zeros((0, 4), jnp.int32),
            "b": jnp.ones((3,), jnp.bfloat16)}
    ck = Checkpointer(tmp_path / "ck")
    ck.save(5, tree, {"x": 1})
    target = jax.tree.map(jnp.zeros_like, tree)
    got, meta = ck.restore(target)
    ck.close()
    assert meta["config"] == {"x": 1}
    for k in tree:
        assert got[k].shape == tree[k].shape and got[k].dtype == tree[k].dtype
        np.testing.assert_array_equal(np.asarray(got[k], np.float32), np.asarray(tree[k], np.float32))


def test_checkpoint_signature_is_stable_across_processes_for_mjx_states():
    """The signature must not depend on object addresses: MJX's Contact holds static NumPy
    fields whose repr does (a saucepan run once could not resume in a new process)."""
    import subprocess
    import sys
    code = (
        "import jax; from envs.registry import make; from envs.core import BatchEnv; "
        "from ac3_jax.checkpoint import _signature; "
        "s = jax.eval_shape(BatchEnv(make('reach_target_dual'), 2).reset, jax.random.PRNGKey(0)); "
        "print('SIG', _signature(s))"
    )
    sigs = []
    for _ in range(2):
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                             env={**__import__('os').environ, "JAX_PLATFORMS": "cpu"})
        sigs.append([l for l in out.stdout.splitlines() if l.startswith("SIG")][0])
    assert sigs[0] == sigs[1]


def _pad_window(batch: Batch, L: int) -> Batch:
    """The batch a traced n gives over an L-step window: window arrays padded with zeros."""
    pad = lambda x: jnp.pad(x, ((0, 0), (0, L - x.shape[1])))
    return batch.replace(rewards=pad(batch.rewards), intrinsic=pad(batch.intrinsic),
                         terminated=pad(batch.terminated), mask=pad(batch.mask))


def test_padded_window_gives_the_same_target_and_diagnostics():
    """A traced n's batch (window padded to C steps, n_eff as for n) gives the static n's critic
    target, the one term of the losses that reads the window (so the same losses and gradients);
    q_diagnostics with a traced n splits the chunk at n."""
    agent = _agent()
    batch = _batch(jax.random.PRNGKey(0))
    batch = batch.replace(intrinsic=jax.random.uniform(jax.random.PRNGKey(5), (N, n)),
                          n_eff=batch.n_eff.at[2].set(1), mask=batch.mask.at[2, 1].set(0.0),
                          rewards=batch.rewards.at[2, 1].set(0.0))  # an in-window episode end
    padded = _pad_window(batch, C)
    state = jax.jit(agent.init)(jax.random.PRNGKey(1), batch.obs)  # jitted: faster on CPU
    state = state.replace(critic_target=jax.tree.map(lambda p: p * 0.9, state.critic))
    key = jax.random.PRNGKey(2)

    @jax.jit
    def run(state, batch, padded, nstep):
        next_a = agent.actor_apply(state.actor, batch.next_obs)
        y = [losses.critic_target(agent.critic_apply, state.critic_target, next_a, b, key,
                                  agent.cfg) for b in (batch, padded)]
        q_sum = lambda a: agent.critic_apply(state.critic, batch.obs, a).min(0).sum()
        g = jax.grad(q_sum)(batch.actions)
        return y, [agent.q_diagnostics(state, batch, k) for k in (nstep, nstep + C - n)], g

    (y, y_pad), (diag, diag_c), g = run(state, batch, padded, jnp.int32(n))
    np.testing.assert_allclose(y_pad, y, rtol=1e-6, atol=1e-7)
    # head/tail: the valid samples' mean per-action gradient norm over k < n and k >= n
    per = np.sqrt((np.asarray(g) ** 2).sum(-1))[np.asarray(batch.valid)]
    np.testing.assert_allclose(diag["q/grad_head"], per[:, :n].mean(1).mean(), rtol=1e-5)
    np.testing.assert_allclose(diag["q/grad_tail"], per[:, n:].mean(1).mean(), rtol=1e-5)
    np.testing.assert_allclose(diag_c["q/grad_head"], per.mean(1).mean(), rtol=1e-5)
    assert float(diag_c["q/grad_tail"]) == 0.0  # n = C: no tail


@pytest.mark.parametrize("option", ["gru_impl", "gru_impl_pallas", "gru_impl_staged", "gru_impl_onestack",
                                    "gru_impl_dus", "flat_optimizer"])
def test_speed_options_give_the_same_update(option):
    """network.gru_impl="custom" (hand-written GRU backward) against "autodiff", "pallas" (one
    Pallas kernel per GRU step; Pallas' interpreter here), "staged", "onestack" and "dus" against "custom" (with
    the default joint_pass = rows, so their param_rows path too), and
    agent.flat_optimizer (optax.flatten) change how the update is computed, not what: one update
    from the same state and batch gives the same parameters."""
    batch = _batch(jax.random.PRNGKey(5))
    key = jax.random.PRNGKey(6)
    if option.startswith("gru_impl"):
        cfg = AgentConfig(chunk_len=C, nstep=n, batch_size=N, lambda_q=0.5)
        impls = {"gru_impl_pallas": ("custom", "pallas"), "gru_impl_staged": ("custom", "staged"),
                 "gru_impl_onestack": ("custom", "onestack"), "gru_impl_dus": ("custom", "dus")}.get(
            option, ("autodiff", "custom"))
        base, other = (Agent(A, "state", ("privileged", "proprio"), cfg,
                             NetworkConfig(hidden=16, gru=16, feature_dim=16, goal_dim=8, gru_impl=impl))
                       for impl in impls)
    else:
        base, other = _agent(flat_optimizer=False), _agent(flat_optimizer=True)
    assert (base.net_cfg.gru_impl, base.cfg.flat_optimizer) != (other.net_cfg.gru_impl, other.cfg.flat_optimizer)
    s0 = base.init(jax.random.PRNGKey(1), batch.obs)
    s1 = other.init(jax.random.PRNGKey(1), batch.obs)
    for _ in range(3):  # a few steps, so Adam's moments matter
        s0, m0 = jax.jit(base.update)(s0, batch, key)
        s1, m1 = jax.jit(other.update)(s1, batch, key)
    for a, b in zip(jax.tree.leaves((s0.actor, s0.critic, s0.critic_target)),
                    jax.tree.leaves((s1.actor, s1.critic, s1.critic_target))):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(m0["critic/loss"], m1["critic/loss"], rtol=1e-5)


def test_bad_gru_impl_is_refused():
    from ac3_jax.config import TrainConfig, validate
    with pytest.raises(ValueError, match="network.gru_impl.*'autodiff', 'custom', 'staged', 'onestack'"):
        validate(TrainConfig(network=NetworkConfig(gru_impl="cudnn")))


@pytest.mark.parametrize("q_on_all", [False, True])
def test_actor_objective_masks_match_numpy(q_on_all):
    """λ_BC·mean over valid∧success of ‖π − A‖² − λ_Q·mean of min-Q over valid∧success (the
    paper) or, with agent.q_on_all, over every valid sample; the fused gradients follow it."""
    agent = _agent(q_on_all=q_on_all)
    cfg = agent.cfg
    batch = _batch(jax.random.PRNGKey(3))
    pred = jax.random.uniform(jax.random.PRNGKey(4), (N, C, A), minval=-1, maxval=1)
    q_pi = jax.random.normal(jax.random.PRNGKey(5), (N,))
    loss, m = losses.actor_objective(pred, q_pi, batch, cfg, cfg.lambda_q)
    valid, succ = np.asarray(batch.valid), np.asarray(batch.success)
    sq = ((np.asarray(pred) - np.asarray(batch.actions)) ** 2).sum((1, 2))
    bc_rows = [i for i in range(N) if valid[i] and succ[i]]
    q_rows = [i for i in range(N) if valid[i] and (q_on_all or succ[i])]
    bc = sum(sq[i] for i in bc_rows) / len(bc_rows)
    q = sum(float(q_pi[i]) for i in q_rows) / len(q_rows)
    np.testing.assert_allclose(float(loss), cfg.lambda_bc * bc - cfg.lambda_q * q, rtol=1e-5)
    np.testing.assert_allclose(float(m["actor/bc_loss"]), bc, rtol=1e-5)
    assert float(m["actor/b_succ"]) == len(bc_rows) == 3
    assert ("actor/q_count" in m) == q_on_all and (not q_on_all or float(m["actor/q_count"]) == 5)
    if q_on_all:  # the fused update's actor gradient is this objective's (the paper's mask:
        # test_fused_gradients_equal_separate_losses)
        state = agent.init(jax.random.PRNGKey(1), batch.obs)
        _, g_a, _ = jax.jit(agent.fused_grads)(state, batch, jax.random.PRNGKey(2))
        ref = jax.jit(jax.grad(lambda p: agent._actor_loss(p, state.critic, batch)[0]))(state.actor)
        for x, y in zip(jax.tree.leaves(g_a), jax.tree.leaves(ref)):
            np.testing.assert_allclose(x, y, rtol=2e-4, atol=1e-6)


@pytest.mark.parametrize("past_end,reduction", [("pad", "sum"), ("mask", "sum"), ("mask", "mean")])
def test_bc_past_end_masks_the_padded_chunk_steps(past_end, reduction):
    """agent.bc_past_end='mask': the BC term counts only the chunk steps inside the episode
    (Batch.chunk_valid), each entry weighted as in a full chunk ('mean' divides by C·A); 'pad'
    (the paper) counts every step. Against a NumPy loop; BC (no critic) and the fused AC3
    gradient follow the same objective."""
    agent = _agent(bc_past_end=past_end, bc_reduction=reduction)
    cfg = agent.cfg
    batch = _batch(jax.random.PRNGKey(3))
    pred = jax.random.uniform(jax.random.PRNGKey(4), (N, C, A), minval=-1, maxval=1)
    loss, m = losses.actor_objective(pred, None, batch, cfg, cfg.lambda_q)
    valid, succ = np.asarray(batch.valid), np.asarray(batch.success)
    steps = np.asarray(batch.chunk_valid)
    d = np.asarray(pred, np.float64) - np.asarray(batch.actions, np.float64)
    per = []
    for i in range(N):
        if not (valid[i] and succ[i]):
            continue
        s = 0.0
        for j in range(C):
            if past_end == "pad" or steps[i, j]:
                s += sum(d[i, j, a] ** 2 for a in range(A))
        per.append(s / (C * A) if reduction == "mean" else s)
    bc = sum(per) / len(per)
    np.testing.assert_allclose(float(m["actor/bc_loss"]), bc, rtol=1e-5)
    np.testing.assert_allclose(float(loss), cfg.lambda_bc * bc, rtol=1e-5)
    assert not steps[[0, 2]].all()  # the successful rows do have padding to drop
    if past_end == "mask" and reduction == "sum":
        full = losses.actor_objective(pred, None, batch.replace(chunk_valid=jnp.ones((N, C), bool)),
                                      cfg, cfg.lambda_q)[0]
        assert float(full) > float(loss)  # the padded steps were dropped, not reweighted
        state = agent.init(jax.random.PRNGKey(1), batch.obs)
        _, g_a, _ = jax.jit(agent.fused_grads)(state, batch, jax.random.PRNGKey(2))
        ref = jax.jit(jax.grad(lambda p: agent._actor_loss(p, state.critic, batch)[0]))(state.actor)
        for x, y in zip(jax.tree.leaves(g_a), jax.tree.leaves(ref)):
            np.testing.assert_allclose(x, y, rtol=2e-4, atol=1e-6)


def test_bc_past_end_is_validated():
    from ac3_jax.config import TrainConfig, validate
    with pytest.raises(ValueError, match="agent.bc_past_end='drop'; allowed: 'pad', 'mask'"):
        validate(TrainConfig(agent=AgentConfig(bc_past_end="drop")))


def test_q_on_all_needs_the_shared_actor_batch():
    from ac3_jax.config import TrainConfig, validate
    with pytest.raises(ValueError, match="agent.q_on_all.*actor_batch"):
        validate(TrainConfig(agent=AgentConfig(q_on_all=True, actor_batch="success")))
    validate(TrainConfig(agent=AgentConfig(q_on_all=True, actor_batch="shared")))


def test_act_ascent_matches_a_per_sample_loop_and_raises_min_q():
    """agent.act_ascent_steps: the collected chunk is the actor's moved up min-Q, each sample on
    its own (a loop over samples with its own gradient, normalisation and clip as reference);
    0 steps or no critic is the actor alone."""
    steps, eta = 3, 0.05
    agent = _agent(act_ascent_steps=steps, act_ascent_eta=eta)
    batch = _batch(jax.random.PRNGKey(0))
    state = agent.init(jax.random.PRNGKey(1), batch.obs)
    critic = agent.critic_view(state)
    key = jax.random.PRNGKey(2)
    pi = np.asarray(agent.actor_apply(state.actor, batch.obs))
    got = np.asarray(jax.jit(lambda o: agent.act(state.actor, o, key, explore=False, critic=critic))(batch.obs))
    assert got.shape == (N, C, A) and got.dtype == np.float32
    np.testing.assert_array_equal(np.asarray(agent.act(state.actor, batch.obs, key, explore=False)), pi)
    off = _agent(act_ascent_steps=0)
    np.testing.assert_array_equal(np.asarray(off.act(state.actor, batch.obs, key, False, critic=critic)), pi)

    def q1(i, a):  # min-Q of sample i alone
        o = jax.tree.map(lambda x: x[i:i + 1], batch.obs)
        return agent.critic_apply(critic, o, a[None]).min(0)[0]

    ref = pi.copy()
    for i in range(N):
        a = ref[i]
        for _ in range(steps):
            g = np.asarray(jax.grad(lambda x: q1(i, x))(jnp.asarray(a)), np.float64)
            a = np.clip(a + eta * g / (np.sqrt(np.mean(g**2)) + 1e-12), -1.0, 1.0).astype(np.float32)
        ref[i] = a
    np.testing.assert_allclose(got, ref, atol=2e-5)
    assert np.abs(got - pi).max() > 0.5 * eta  # it moved
    q_pi = np.array([float(q1(i, jnp.asarray(pi[i]))) for i in range(N)])
    q_up = np.array([float(q1(i, jnp.asarray(got[i]))) for i in range(N)])
    assert (q_up > q_pi).all(), (q_pi, q_up)


def test_act_ascent_after_gates_on_the_update_count():
    """agent.act_ascent_after: below it the collected chunk is the actor's alone, from it on the
    ascended one (the same as with no warm-up); one jitted function serves both sides of the
    gate (the count is traced), and without the count act refuses."""
    agent = _agent(act_ascent_steps=2, act_ascent_eta=0.05, act_ascent_after=10)
    now = _agent(act_ascent_steps=2, act_ascent_eta=0.05)
    batch = _batch(jax.random.PRNGKey(0))
    state = agent.init(jax.random.PRNGKey(1), batch.obs)
    critic, key = agent.critic_view(state), jax.random.PRNGKey(2)
    pi = np.asarray(agent.actor_apply(state.actor, batch.obs))
    up = np.asarray(now.act(state.actor, batch.obs, key, False, critic=critic))
    assert np.abs(up - pi).max() > 0.01
    f = jax.jit(lambda u: agent.act(state.actor, batch.obs, key, False, critic=critic, updates=u))
    np.testing.assert_allclose(np.asarray(f(jnp.int32(9))), pi, atol=1e-6)  # jit vs eager rounding
    np.testing.assert_allclose(np.asarray(f(jnp.int32(10))), up, atol=1e-6)
    np.testing.assert_allclose(np.asarray(f(jnp.int32(500))), up, atol=1e-6)
    assert f._cache_size() == 1
    with pytest.raises(ValueError, match="act_ascent_after"):
        agent.act(state.actor, batch.obs, key, False, critic=critic)


@pytest.mark.parametrize("encoder_sharing", ["separate", "critic"])
def test_side_streams_give_the_same_update(encoder_sharing, monkeypatch):
    """agent.side_streams: the target twins' forward and the critic's optimiser step + soft
    update marked for side GPU streams give the single-stream update (the same arithmetic, so
    equal up to float reassociation), also vmapped over seeds, and the CUDA lowering carries
    the two stream annotations (the default's has none). The agent marks nothing on the CPU
    (streams.active), so the marking is forced on here."""
    from ac3_jax import streams
    assert not streams.active()  # the suite runs on the CPU
    monkeypatch.setattr(streams, "active", lambda: True)
    base = _agent(encoder_sharing=encoder_sharing)
    side = _agent(encoder_sharing=encoder_sharing, side_streams=True)
    batch = _batch(jax.random.PRNGKey(21))
    state = base.init(jax.random.PRNGKey(1), batch.obs)
    state = state.replace(critic_target=jax.tree.map(lambda p: p * 0.8 + 0.01, state.critic))
    key = jax.random.PRNGKey(5)
    ref, m_ref = jax.jit(base.update)(state, batch, key)
    got, m_got = jax.jit(side.update)(state, batch, key)
    for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-7)
    assert set(m_got) == set(m_ref)
    for k in m_ref:
        np.testing.assert_allclose(m_got[k], m_ref[k], rtol=1e-5, atol=1e-7)
    # the side stream's outputs are used: the critic and its target moved
    for before, after in ((state.critic, got.critic), (state.critic_target, got.critic_target)):
        assert any(not np.allclose(x, y) for x, y in zip(jax.tree.leaves(before), jax.tree.leaves(after)))
    # vmapped over two seeds' states (ac3_jax.multiseed stacks them so)
    states = jax.tree.map(lambda a: jnp.stack([a, a]), state)
    keys = jnp.stack([key, jax.random.PRNGKey(6)])
    vg, _ = jax.jit(jax.vmap(side.update, in_axes=(0, None, 0)))(states, batch, keys)
    vr, _ = jax.jit(jax.vmap(base.update, in_axes=(0, None, 0)))(states, batch, keys)
    for x, y in zip(jax.tree.leaves(vg), jax.tree.leaves(vr)):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-7)

    def annotations(agent):
        text = jax.jit(agent.update).trace(state, batch, key).lower(lowering_platforms=("cuda",)).as_text()
        return {s for s in ("1", "2") if f'_xla_stream_annotation = "{s}"' in text}
    assert annotations(side) == {"1", "2"} and annotations(base) == set()


@pytest.mark.parametrize("encoder_sharing", ["separate", "critic"])
@pytest.mark.parametrize("own_actor_batch", [False, True])
def test_split_critic_pass_gives_the_joint_pass_gradients(encoder_sharing, own_actor_batch, monkeypatch):
    """agent.split_critic_pass: the TD pass and the actor's Q pass as two critic passes give the
    joint pass's gradients and metrics, with y computed once (no second target forward), also
    on side streams (marking forced on: the CUDA lowering carries both annotations); with
    λ_Q = 0 the Q pass is gone."""
    from ac3_jax import streams
    kw, split, state, batch, ab, key, _ = _fused_grads_match(
        dict(split_critic_pass=True), encoder_sharing, own_actor_batch, 31, 7, None)
    base = _agent(**kw)

    # y is computed once per update: one target-critic application in the traced program
    calls = []
    real = losses.critic_target
    monkeypatch.setattr(losses, "critic_target", lambda *a, **k: calls.append(1) or real(*a, **k))
    jax.make_jaxpr(split.fused_grads)(state, batch, key, ab)
    assert len(calls) == 1

    def dots(agent):
        jx = jax.make_jaxpr(agent.fused_grads)(state, batch, key, ab)
        return sum(e.primitive.name == "dot_general" for e in jx.jaxpr.eqns)
    assert dots(_agent(split_critic_pass=True, lambda_q=0.0, **kw)) < dots(split)  # λ_Q = 0: no Q pass
    # on side streams: the same update, the TD side on stream 1, the critic's step on stream 2
    monkeypatch.setattr(streams, "active", lambda: True)
    side = _agent(split_critic_pass=True, side_streams=True, **kw)
    u_ref, m_ref = jax.jit(base.update)(state, batch, key, ab)
    u_got, m_got = jax.jit(side.update)(state, batch, key, ab)
    for x, y in zip(jax.tree.leaves(u_got), jax.tree.leaves(u_ref)):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-6)
    for k in m_ref:
        np.testing.assert_allclose(m_got[k], m_ref[k], rtol=1e-4, atol=1e-6)
    text = jax.jit(side.update).trace(state, batch, key, ab).lower(lowering_platforms=("cuda",)).as_text()
    assert all(f'_xla_stream_annotation = "{s}"' in text for s in ("1", "2"))
    # vmapped over two seeds' states, as ac3_jax.multiseed runs it
    states = jax.tree.map(lambda a: jnp.stack([a, a]), state)
    keys = jnp.stack([key, jax.random.PRNGKey(8)])
    vg, _ = jax.jit(jax.vmap(side.update, in_axes=(0, None, 0, None)))(states, batch, keys, ab)
    vr, _ = jax.jit(jax.vmap(base.update, in_axes=(0, None, 0, None)))(states, batch, keys, ab)
    for x, y in zip(jax.tree.leaves(vg), jax.tree.leaves(vr)):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-6)


def test_split_critic_pass_needs_the_fused_update_and_no_merged_target():
    from ac3_jax.config import TrainConfig, validate
    with pytest.raises(ValueError, match="agent.split_critic_pass.*fused_update"):
        validate(TrainConfig(agent=AgentConfig(fused_update=False, split_critic_pass=True)))
    with pytest.raises(ValueError, match="agent.split_critic_pass.*target_in_joint_pass"):
        validate(TrainConfig(agent=AgentConfig(split_critic_pass=True, target_in_joint_pass=True)))
    validate(TrainConfig(agent=AgentConfig(split_critic_pass=True, side_streams=True)))


def test_side_streams_need_the_fused_update_and_no_merged_target():
    from ac3_jax.config import TrainConfig, validate
    with pytest.raises(ValueError, match="agent.side_streams.*fused_update"):
        validate(TrainConfig(agent=AgentConfig(fused_update=False, side_streams=True)))
    with pytest.raises(ValueError, match="agent.side_streams.*target_in_joint_pass"):
        validate(TrainConfig(agent=AgentConfig(side_streams=True, target_in_joint_pass=True)))
    validate(TrainConfig(agent=AgentConfig(side_streams=True)))


def test_ensure_xla_flag_adds_the_stream_flag_once(monkeypatch):
    from ac3_jax import streams
    from jax._src import xla_bridge
    monkeypatch.setenv("XLA_FLAGS", "--xla_foo=1")
    monkeypatch.setattr(xla_bridge, "backends_are_initialized", lambda: False)
    assert streams.ensure_xla_flag()
    assert os.environ["XLA_FLAGS"] == f"--xla_foo=1 {streams.XLA_FLAG}"
    assert streams.ensure_xla_flag() and os.environ["XLA_FLAGS"].count("stream_annotation") == 1
    monkeypatch.setenv("XLA_FLAGS", "")
    monkeypatch.setattr(xla_bridge, "backends_are_initialized", lambda: True)
    assert not streams.ensure_xla_flag() and os.environ["XLA_FLAGS"] == ""
    with pytest.raises(ValueError, match="stream=0"):
        streams.on_stream(lambda x: x, 0)
    # the entry points' check: only a command line that names the option adds the flag
    monkeypatch.setattr(xla_bridge, "backends_are_initialized", lambda: False)
    assert not streams.ensure_xla_flag_if_asked(["--preset", "paper"]) and os.environ["XLA_FLAGS"] == ""
    assert streams.ensure_xla_flag_if_asked(["--set", "agent.side_streams=true"])
    assert os.environ["XLA_FLAGS"] == streams.XLA_FLAG


def test_inline_jits_traces_nested_jits_inline_with_the_same_values_and_grads():
    from ac3_jax import streams

    @jax.jit
    def helper(x):
        return jnp.sin(x) * 2.0

    def fn(p, x):
        h = jnp.where(x > 0, helper(x @ p["w"]), -x)  # jnp.where is itself a jit
        return {"y": jnp.tanh(h).sum(axis=-1), "n": jnp.int32(3) + jnp.int32(x.shape[0])}

    def nested(jaxpr):
        return [e for e in jaxpr.eqns if e.primitive.name in ("pjit", "jit")]

    p = {"w": jax.random.normal(jax.random.PRNGKey(0), (5, 5))}
    x = jax.random.normal(jax.random.PRNGKey(1), (4, 5))
    assert nested(jax.make_jaxpr(fn)(p, x).jaxpr)  # the reference does nest jits
    assert not nested(jax.make_jaxpr(streams.inline_jits(fn))(p, x).jaxpr)
    got, ref = streams.inline_jits(fn)(p, x), fn(p, x)
    assert jax.tree.structure(got) == jax.tree.structure(ref)
    np.testing.assert_allclose(got["y"], ref["y"], rtol=1e-6)
    assert got["n"].dtype == jnp.int32 and int(got["n"]) == 7
    g_got = jax.grad(lambda q: streams.inline_jits(fn)(q, x)["y"].sum())(p)
    g_ref = jax.grad(lambda q: fn(q, x)["y"].sum())(p)
    np.testing.assert_allclose(g_got["w"], g_ref["w"], rtol=1e-5, atol=1e-7)
