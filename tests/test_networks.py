"""Network shapes, the hand-written GRU against flax's GRUCell, twin critics are independent."""

import jax
import jax.numpy as jnp
import numpy as np
import flax.linen as nn

from ac3_jax import networks


def _obs(b=3):
    return {"proprio": jnp.ones((b, 5)), "privileged": jnp.linspace(0, 1, b * 4).reshape(b, 4)}


def test_chunk_gru_matches_flax_grucell():
    x = jax.random.normal(jax.random.PRNGKey(0), (2, 6, 7))
    gru = networks.ChunkGRU(5)
    p = gru.init(jax.random.PRNGKey(1), x)["params"]
    out = gru.apply({"params": p}, x)
    # Map our fused parameters onto flax.linen.GRUCell's (ir, iz, in with bias; hr, hz no bias; hn bias).
    wi, bi, wh = p["input"]["kernel"], p["input"]["bias"], p["hidden_kernel"]
    H = 5
    cp = {
        "ir": {"kernel": wi[:, :H], "bias": bi[:H]}, "iz": {"kernel": wi[:, H:2*H], "bias": bi[H:2*H]},
        "in": {"kernel": wi[:, 2*H:], "bias": bi[2*H:]},
        "hr": {"kernel": wh[:, :H]}, "hz": {"kernel": wh[:, H:2*H]},
        "hn": {"kernel": wh[:, 2*H:], "bias": p["hidden_bias_n"]},
    }
    cell = nn.GRUCell(H)
    h = jnp.zeros((2, H))
    ref = []
    for t in range(6):
        h, y = cell.apply({"params": cp}, h, x[:, t])
        ref.append(y)
    np.testing.assert_allclose(out, jnp.stack(ref, 1), rtol=1e-5, atol=1e-5)


def test_actor_critic_shapes_and_range():
    enc = lambda: networks.StateEncoder(16, 16, ("privileged", "proprio"))
    actor = networks.ChunkActor(enc(), action_size=3, chunk_len=4, hidden=16, gru=8)
    pa = actor.init(jax.random.PRNGKey(0), _obs())["params"]
    a = actor.apply({"params": pa}, _obs())
    assert a.shape == (3, 4, 3) and a.dtype == jnp.float32
    assert jnp.all(jnp.abs(a) <= 1.0)
    twin = networks.TwinCritic(lambda: networks.ChunkCritic(enc(), 4, 16, 8))
    pc = twin.init(jax.random.PRNGKey(1), _obs(), a)["params"]
    q = twin.apply({"params": pc}, _obs(), a)
    assert q.shape == (2, 3)
    # independent initialisations -> different Q heads
    assert not np.allclose(q[0], q[1])
    # every parameter leaf has the leading twin axis
    assert all(l.shape[0] == 2 for l in jax.tree.leaves(pc))


def test_pixel_encoder_shape():
    enc = networks.PixelEncoder(hidden=16, feature_dim=8, channels=(4, 8), view_dim=8)
    obs = {"pixels": jnp.zeros((2, 3, 16, 16, 6), jnp.uint8), "proprio": jnp.ones((2, 5))}
    p = enc.init(jax.random.PRNGKey(0), obs)["params"]
    f = enc.apply({"params": p}, obs)
    assert f.shape == (2, 8)
    # per-camera towers: leading axis 3 on the conv weights
    assert p["views"]["conv0"]["kernel"].shape[0] == 3


def test_goal_net_unit_latent_is_raw_latent_normalised():
    enc = lambda: networks.StateEncoder(16, 16, ("privileged", "proprio"))
    raw_net = networks.GoalNet(enc(), goal_dim=8)
    unit_net = networks.GoalNet(enc(), goal_dim=8, unit=True)
    obs = _obs(4)
    p = raw_net.init(jax.random.PRNGKey(0), obs)["params"]
    raw = np.asarray(raw_net.apply({"params": p}, obs), np.float64)
    unit = np.asarray(unit_net.apply({"params": p}, obs))  # same parameters: the flag adds none
    assert unit.shape == (4, 8) and unit.dtype == np.float32
    np.testing.assert_allclose(unit, raw / np.linalg.norm(raw, axis=-1, keepdims=True), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(unit, axis=-1), 1.0, rtol=1e-5)
    assert not np.allclose(np.linalg.norm(raw, axis=-1), 1.0)  # so the check above is not vacuous

