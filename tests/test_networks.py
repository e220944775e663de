"""Network shapes, the hand-written GRU against flax's GRUCell, twin critics are independent."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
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



def _np_gru_backward(xi, w, b, g_out):
    """Plain-NumPy GRU forward and reverse-mode backward (float64): (d_xi, d_w, d_b)."""
    xi, w, b, g_out = (np.asarray(v, np.float64) for v in (xi, w, b, g_out))
    B, C, H3 = xi.shape
    H = H3 // 3
    sig = lambda v: 1.0 / (1.0 + np.exp(-v))
    h = np.zeros((B, H))
    cache = []
    for t in range(C):
        hh = h @ w
        r = sig(xi[:, t, :H] + hh[:, :H])
        z = sig(xi[:, t, H:2 * H] + hh[:, H:2 * H])
        a = hh[:, 2 * H:] + b
        n_ = np.tanh(xi[:, t, 2 * H:] + r * a)
        cache.append((h, r, z, n_, a))
        h = (1 - z) * n_ + z * h
    d_xi, d_w, d_b = np.zeros_like(xi), np.zeros_like(w), np.zeros_like(b)
    g = np.zeros((B, H))
    for t in reversed(range(C)):
        hp, r, z, n_, a = cache[t]
        g = g + g_out[:, t]
        dn = g * (1 - z) * (1 - n_ ** 2)
        dz = g * (hp - n_) * z * (1 - z)
        dr = dn * a * r * (1 - r)
        da = dn * r
        d_xi[:, t] = np.concatenate([dr, dz, dn], -1)
        dhh = np.concatenate([dr, dz, da], -1)
        d_w += hp.T @ dhh
        d_b += da.sum(0)
        g = g * z + dhh @ w.T
    return d_xi, d_w, d_b


def test_custom_gru_backward_matches_numpy_and_autodiff():
    k = jax.random.split(jax.random.PRNGKey(3), 4)
    B, C, H = 3, 5, 4
    xi = jax.random.normal(k[0], (B, C, 3 * H))
    w = jax.random.normal(k[1], (H, 3 * H)) * 0.5
    b = jax.random.normal(k[2], (H,)) * 0.3
    g_out = jax.random.normal(k[3], (B, C, H))

    def loss(impl):
        if impl == "custom":
            f = lambda xi, w, b: networks.gru_recurrence(xi, w, b, jnp.float32)
        else:
            f = lambda xi, w, b: networks._gru_forward(xi, w, b, jnp.float32, keep=False)[0]
        return lambda xi, w, b: (f(xi, w, b) * g_out).sum()

    got = jax.jit(jax.grad(loss("custom"), argnums=(0, 1, 2)))(xi, w, b)
    auto = jax.grad(loss("autodiff"), argnums=(0, 1, 2))(xi, w, b)
    ref = _np_gru_backward(xi, w, b, g_out)
    for g, a, r in zip(got, auto, ref):
        assert g.shape == r.shape and g.dtype == jnp.float32
        np.testing.assert_allclose(g, r, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(g, a, rtol=1e-4, atol=1e-5)
    # Forward values are the same function.
    np.testing.assert_allclose(networks.gru_recurrence(xi, w, b, jnp.float32),
                               networks._gru_forward(xi, w, b, jnp.float32, False)[0], rtol=1e-6)


def test_custom_gru_under_vmap_and_bf16():
    """The twin critics vmap the GRU over stacked parameters; bf16 takes bf16 matmul inputs."""
    k = jax.random.split(jax.random.PRNGKey(4), 3)
    xi = jax.random.normal(k[0], (2, 3, 4, 3 * 8))
    w = jax.random.normal(k[1], (2, 8, 24)) * 0.3
    b = jnp.zeros((2, 8))
    for dt, tol in ((jnp.float32, 1e-5), (jnp.bfloat16, 3e-2)):
        def total(f):
            return lambda xi, w, b: jax.vmap(lambda x, ww, bb: f(x, ww, bb))(xi, w, b).sum()
        gc = jax.grad(total(lambda x, ww, bb: networks.gru_recurrence(x, ww, bb, dt)), (0, 1, 2))(xi, w, b)
        ga = jax.grad(total(lambda x, ww, bb: networks._gru_forward(x, ww, bb, dt, False)[0]), (0, 1, 2))(xi, w, b)
        for c, a in zip(gc, ga):
            assert c.dtype == jnp.float32
            np.testing.assert_allclose(c, a, atol=tol * float(jnp.abs(a).max() + 1))


@pytest.mark.parametrize("dt", [jnp.float32, jnp.bfloat16])
def test_staged_gru_gives_custom_grus_values(dt):
    """network.gru_impl="staged" is "custom" with an optimisation barrier per backward step: the
    same outputs and gradients under the twins' vmap (op by op: bit for bit; jitted: to the
    rounding that XLA's fusions may move), and one barrier per step in the lowered backward."""
    x = jax.random.normal(jax.random.PRNGKey(7), (2, 5, 4, 12)).astype(dt)
    mk = lambda impl: networks.ChunkGRU(16, dt, impl)
    p = jax.vmap(lambda k: mk("custom").init(k, x[0])["params"])(jax.random.split(jax.random.PRNGKey(8), 2))
    p = jax.tree.map(lambda a: a + 0.1 * jax.random.normal(jax.random.PRNGKey(9), a.shape), p)  # b_hn != 0
    w_out = jax.random.normal(jax.random.PRNGKey(10), (2, 5, 4, 16))

    def loss(impl):
        def f(p, x):
            h = jax.vmap(lambda pp, xx: mk(impl).apply({"params": pp}, xx))(p, x)
            return (h.astype(jnp.float32) * w_out).sum()
        return f

    # Op by op, not jitted: XLA may keep excess precision across a bf16 round trip inside a
    # fusion (xla_allow_excess_precision), which lets two schedules differ by a bf16 ulp.
    g = {impl: jax.grad(loss(impl), (0, 1))(p, x) for impl in ("custom", "staged")}
    gj = jax.jit(jax.grad(loss("staged"), (0, 1)))(p, x)
    for a, b, c in zip(jax.tree.leaves(g["custom"]), jax.tree.leaves(g["staged"]), jax.tree.leaves(gj)):
        assert a.dtype == b.dtype == c.dtype and a.shape == b.shape
        np.testing.assert_array_equal(np.asarray(b, np.float32), np.asarray(a, np.float32))
        tol = 1e-5 if dt == jnp.float32 else 2e-2
        np.testing.assert_allclose(np.asarray(c, np.float32), np.asarray(a, np.float32),
                                   rtol=tol, atol=tol * float(jnp.abs(a.astype(jnp.float32)).max()))
    hlo = {impl: jax.jit(jax.grad(loss(impl))).lower(p, x).as_text() for impl in ("custom", "staged")}
    assert hlo["custom"].count("optimization_barrier") == 0
    assert hlo["staged"].count("optimization_barrier") == x.shape[2]  # one per backward step


def _gru_case(seed: int, b: int = 5, c: int = 4, hd: int = 16):
    """A GRU recurrence's inputs (xi [b, c, 3hd], recurrent weight, b_hn) and an output weight for
    a scalar loss, drawn from ``seed``."""
    k = jax.random.split(jax.random.PRNGKey(seed), 4)
    return (jax.random.normal(k[0], (b, c, 3 * hd)), 0.3 * jax.random.normal(k[1], (hd, 3 * hd)),
            0.1 * jax.random.normal(k[2], (hd,)), jax.random.normal(k[3], (b, c, hd)))


@pytest.mark.parametrize("param_rows", [0, 3])
@pytest.mark.parametrize("dt", [jnp.float32, jnp.bfloat16])
@pytest.mark.parametrize("impl", ["onestack", "dus"])
def test_restacked_grus_give_custom_grus_values(dt, param_rows, impl):
    """network.gru_impl="onestack" stacks d_xi (and d_a on the parameter rows) in its backward
    instead of custom's d_hh, d_n and the d_xi built from them; "dus" writes the same arrays
    step by step into preallocated buffers: the same gradients of xi, the recurrent weight and
    b_hn, with all rows and with the parameters' gradients limited to the first rows
    (agent.joint_pass = rows), and at param_rows = 0 those of JAX's autodiff."""
    xi, w, bn, w_out = _gru_case(11)
    f = {"custom": networks.gru_recurrence, "other": networks.ROWS_GRU[impl]}

    def loss(key):
        return lambda x, ww, bb: (f[key](x, ww, bb, dt, param_rows).astype(jnp.float32) * w_out).sum()

    g = {key: jax.jit(jax.grad(loss(key), (0, 1, 2)))(xi, w, bn) for key in f}
    if param_rows == 0:
        ga = jax.grad(lambda x, ww, bb: (networks._gru_forward(x, ww, bb, dt, False)[0] * w_out).sum(),
                      (0, 1, 2))(xi, w, bn)
    for i, (a, o) in enumerate(zip(g["custom"], g["other"])):
        assert a.dtype == o.dtype == jnp.float32 and a.shape == o.shape
        tol = 1e-5 if dt == jnp.float32 else 2e-2
        scale = float(jnp.abs(a).max() + 1)
        np.testing.assert_allclose(o, a, atol=tol * scale)
        if param_rows == 0:
            np.testing.assert_allclose(o, ga[i], atol=(1e-5 if dt == jnp.float32 else 5e-2) * scale)
    if param_rows:  # the parameters' gradients really are limited: not those of all rows
        full = jax.grad((lambda x, ww, bb: (networks.gru_recurrence(
            x, ww, bb, dt).astype(jnp.float32) * w_out).sum()), (1,))(xi, w, bn)[0]
        assert float(jnp.abs(full - g["other"][1]).max()) > 1e-3


def test_pixel_view_towers_loop_equals_vmap():
    """network.view_towers="loop" (a conv per camera) has vmap's parameter tree and, given the
    same parameters, its outputs and gradients."""
    obs = {"proprio": jnp.ones((2, 5)),
           "pixels": jax.random.randint(jax.random.PRNGKey(0), (2, 3, 16, 16, 6), 0, 256).astype(jnp.uint8)}
    mk = lambda towers: networks.PixelEncoder(hidden=16, feature_dim=8, channels=(4, 8), view_dim=8,
                                             view_towers=towers)
    p_v = mk("vmap").init(jax.random.PRNGKey(1), obs)["params"]
    p_l = mk("loop").init(jax.random.PRNGKey(1), obs)["params"]
    assert jax.tree.map(jnp.shape, p_v) == jax.tree.map(jnp.shape, p_l)
    out_v = mk("vmap").apply({"params": p_v}, obs)
    out_l = mk("loop").apply({"params": p_v}, obs)
    np.testing.assert_allclose(out_l, out_v, rtol=1e-5, atol=1e-5)
    f = lambda towers: lambda p: (mk(towers).apply({"params": p}, obs) ** 2).sum()
    g_v, g_l = jax.grad(f("vmap"))(p_v), jax.grad(f("loop"))(p_v)
    for a, b in zip(jax.tree.leaves(g_v), jax.tree.leaves(g_l)):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5)
    # The loop's own initialisation has vmap's per-camera scale (fan-in of one camera's kernel).
    k_v, k_l = p_v["views"]["conv1"]["kernel"], p_l["views"]["conv1"]["kernel"]
    assert 0.5 < float(k_l.std() / k_v.std()) < 2.0


@pytest.mark.parametrize("towers", ["loop", "vmap"])
def test_pixel_conv_padding_symmetric_matches_a_numpy_conv(towers):
    """network.conv_padding="symmetric": each tower conv is a 3×3 stride-2 conv with one pixel
    of zeros on every side (checked against a NumPy loop on one camera's first conv), the
    output sizes and parameter tree are "same"'s (84 → 42 → 21 → 11 → 6), the two forms of
    the towers agree, and the function differs from "same"'s (the grid is shifted)."""
    obs = {"proprio": jnp.ones((2, 5)),
           "pixels": jax.random.randint(jax.random.PRNGKey(3), (2, 2, 84, 84, 3), 0, 256).astype(jnp.uint8)}
    mk = lambda pad, t=towers: networks.PixelEncoder(hidden=16, feature_dim=8, channels=(4, 4, 4, 4),
                                                     view_dim=8, view_towers=t, conv_padding=pad)
    p_same = mk("same").init(jax.random.PRNGKey(1), obs)["params"]
    p_sym = mk("symmetric").init(jax.random.PRNGKey(1), obs)["params"]
    assert jax.tree.map(jnp.shape, p_same) == jax.tree.map(jnp.shape, p_sym)
    out_sym, out_same = mk("symmetric").apply({"params": p_same}, obs), mk("same").apply({"params": p_same}, obs)
    other = "vmap" if towers == "loop" else "loop"
    np.testing.assert_allclose(mk("symmetric", other).apply({"params": p_same}, obs), out_sym,
                               rtol=1e-5, atol=1e-5)
    assert float(jnp.abs(out_sym - out_same).max()) > 1e-4
    # Camera 1's tower (vmap's per-camera module on its parameter slice; both forms agree, see
    # above): its first conv against a NumPy loop with one pixel of zeros on each side.
    tower = networks._ViewTower((4, 4, 4, 4), 8, padding=networks.conv_padding("symmetric"))
    p1 = jax.tree.map(lambda a: a[1], p_same["views"])
    x = obs["pixels"][:, 1].astype(jnp.float32) / 255.0 - 0.5
    _, inter = tower.apply({"params": p1}, x, capture_intermediates=True)
    got = np.asarray(inter["intermediates"]["conv0"]["__call__"][0], np.float64)
    kern = np.asarray(p1["conv0"]["kernel"], np.float64)  # [3, 3, 3, 4]
    xp = np.pad(np.asarray(x, np.float64), ((0, 0), (1, 1), (1, 1), (0, 0)))
    ref = np.zeros((2, 42, 42, 4))
    for i in range(42):
        for j in range(42):
            ref[:, i, j] = np.einsum("bhwc,hwco->bo", xp[:, 2 * i:2 * i + 3, 2 * j:2 * j + 3], kern)
    ref += np.asarray(p1["conv0"]["bias"], np.float64)
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-4)
    sizes = [np.asarray(inter["intermediates"][f"conv{k}"]["__call__"][0]).shape[1] for k in range(4)]
    assert sizes == [42, 21, 11, 6]
    with pytest.raises(ValueError, match="network.conv_padding"):
        mk("valid").init(jax.random.PRNGKey(1), obs)


def test_pixel_pad_input_channels_changes_no_value_and_pads_the_first_conv():
    """network.pad_input_channels (loop towers): the first conv runs on the input's channels
    zero-padded to a multiple of the setting (6 → 8 here, seen in the jaxpr), with the same
    parameter tree, outputs and gradients as without; refused with the vmapped towers."""
    obs = {"proprio": jnp.ones((2, 5)),
           "pixels": jax.random.randint(jax.random.PRNGKey(4), (2, 2, 16, 16, 6), 0, 256).astype(jnp.uint8)}
    mk = lambda pad, t="loop": networks.PixelEncoder(hidden=16, feature_dim=8, channels=(4, 8), view_dim=8,
                                                     view_towers=t, pad_input_channels=pad)
    p0 = mk(0).init(jax.random.PRNGKey(1), obs)["params"]
    p8 = mk(8).init(jax.random.PRNGKey(1), obs)["params"]
    assert jax.tree.map(jnp.shape, p0) == jax.tree.map(jnp.shape, p8)
    np.testing.assert_allclose(mk(8).apply({"params": p0}, obs), mk(0).apply({"params": p0}, obs),
                               rtol=1e-5, atol=1e-6)
    f = lambda pad: lambda p: (mk(pad).apply({"params": p}, obs) ** 2).sum()
    for a, b in zip(jax.tree.leaves(jax.grad(f(0))(p0)), jax.tree.leaves(jax.grad(f(8))(p0))):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-6)

    def conv_in_channels(pad):
        jaxpr = jax.make_jaxpr(lambda p: mk(pad).apply({"params": p}, obs))(p0)
        return sorted({e.invars[0].aval.shape[-1] for e in jaxpr.jaxpr.eqns
                       if e.primitive.name == "conv_general_dilated"})
    assert conv_in_channels(0) == [4, 6] and conv_in_channels(8) == [4, 8]
    with pytest.raises(ValueError, match="network.pad_input_channels"):
        mk(8, "vmap").init(jax.random.PRNGKey(1), obs)


def test_pallas_gru_matches_numpy_and_the_custom_gru(monkeypatch):
    """network.gru_impl="pallas" (one Pallas kernel per step, run by Pallas' interpreter on the
    CPU): forward and all three gradients equal the NumPy reference, with rows that need padding
    to the row block (B = 40 → 2 blocks of 32), several column programs and K steps (H = 32 in
    blocks of 16), and under vmap (the twin critics) with bf16 matmul inputs against the custom
    GRU."""
    from ac3_jax import gru_pallas

    monkeypatch.setattr(gru_pallas, "COL_BLOCK", 16)
    k = jax.random.split(jax.random.PRNGKey(5), 4)
    B, C, H = 40, 3, 32
    xi = jax.random.normal(k[0], (B, C, 3 * H))
    w = jax.random.normal(k[1], (H, 3 * H)) / np.sqrt(H)
    b = jax.random.normal(k[2], (H,)) * 0.3
    g_out = jax.random.normal(k[3], (B, C, H))
    f = lambda xi, w, b: (gru_pallas.gru_recurrence_pallas(xi, w, b, jnp.float32) * g_out).sum()
    got = jax.jit(jax.grad(f, argnums=(0, 1, 2)))(xi, w, b)
    for g, r in zip(got, _np_gru_backward(xi, w, b, g_out)):
        assert g.shape == r.shape and g.dtype == jnp.float32
        np.testing.assert_allclose(g, r, rtol=1e-4, atol=1e-5)
    out = gru_pallas.gru_recurrence_pallas(xi, w, b, jnp.float32)
    np.testing.assert_allclose(out, networks._gru_forward(xi, w, b, jnp.float32, False)[0], rtol=1e-5, atol=1e-6)

    xi2, w2, b2, g2 = (jnp.stack([x, x[::-1] * 0.5]) for x in (xi[:7], w, b, g_out[:7]))
    def total(fn):
        return lambda xi, w, b: (jax.vmap(lambda x, ww, bb: fn(x, ww, bb, jnp.bfloat16))(xi, w, b) * g2).sum()
    gp = jax.jit(jax.grad(total(gru_pallas.gru_recurrence_pallas), (0, 1, 2)))(xi2, w2, b2)
    gc = jax.grad(total(networks.gru_recurrence), (0, 1, 2))(xi2, w2, b2)
    for p, c in zip(gp, gc):
        assert p.shape == c.shape and p.dtype == jnp.float32
        np.testing.assert_allclose(p, c, rtol=1e-3, atol=1e-3 * float(jnp.abs(c).max()))


@pytest.mark.parametrize("rows,cols,warps", [(32, 64, 4), (16, 32, 2)])
def test_pallas_gru_lowers_to_triton_for_cuda(monkeypatch, rows, cols, warps):
    """Lowered for CUDA (no GPU needed), each step each way is one Triton kernel: C forward and
    C backward calls, none through Mosaic GPU (jax's default for a pallas_call without compiler
    params, which needs more shared memory per step than an H100 has at width 512); the grid
    and warps follow the module's tile (the bench's pallas.* variant options set it)."""
    import re

    from ac3_jax import gru_pallas

    monkeypatch.setattr(gru_pallas, "_interpret", lambda: False)
    monkeypatch.setattr(gru_pallas, "ROW_BLOCK", rows)
    monkeypatch.setattr(gru_pallas, "COL_BLOCK", cols)
    monkeypatch.setattr(gru_pallas, "NUM_WARPS", warps)
    B, C, H = 40, 4, 64
    xi, w, b = jnp.zeros((B, C, 3 * H)), jnp.zeros((H, 3 * H)), jnp.zeros((H,))
    loss = lambda xi, w, b: gru_pallas.gru_recurrence_pallas(xi, w, b, jnp.bfloat16).sum()
    txt = jax.jit(jax.grad(loss, (0, 1, 2))).trace(xi, w, b).lower(
        lowering_platforms=("cuda",)).as_text()
    assert txt.count("__gpu$xla.gpu.triton") == 2 * C
    assert txt.count('name = "gru_fwd_step"') == C and txt.count('name = "gru_bwd_step"') == C
    assert "mosaic" not in txt.lower()
    grids = set(re.findall(r"grid_x = (\d+) : i32, grid_y = (\d+) : i32", txt))
    assert grids == {(str(-(-B // rows)), str(H // cols))}
    assert set(re.findall(r"num_warps = (\d+) : i32", txt)) == {str(warps)}


def test_pallas_gru_needs_a_width_of_16s():
    from ac3_jax.config import NetworkConfig, TrainConfig, validate
    with pytest.raises(ValueError, match=r"network\.gru=24 with network\.gru_impl='pallas'; allowed: a multiple of 16"):
        validate(TrainConfig(network=NetworkConfig(gru=24, gru_impl="pallas")))
    validate(TrainConfig(network=NetworkConfig(gru=32, gru_impl="pallas")))


@pytest.mark.parametrize("impl", ["custom", "gemm"])
def test_fast_layer_norm_matches_flax_in_the_trunks(impl):
    """network.ln_impl: the actor and critic with FastLayerNorm have flax's parameter tree, and
    (float32) the same outputs and parameter gradients to float rounding."""
    from ac3_jax import networks as N

    B, C, A = 3, 4, 2
    obs = {"privileged": jax.random.normal(jax.random.PRNGKey(0), (B, 5)),
           "proprio": jax.random.normal(jax.random.PRNGKey(1), (B, 3))}
    acts = jax.random.uniform(jax.random.PRNGKey(2), (B, C, A), minval=-1, maxval=1)
    enc = lambda: N.StateEncoder(16, 16)
    for make, args in ((lambda li: N.ChunkActor(enc(), A, C, 16, 16, ln_impl=li), (obs,)),
                       (lambda li: N.ChunkCritic(enc(), C, 16, 16, ln_impl=li), (obs, acts))):
        ref_net, net = make("flax"), make(impl)
        params = ref_net.init(jax.random.PRNGKey(3), *args)["params"]
        p2 = net.init(jax.random.PRNGKey(3), *args)["params"]
        assert jax.tree.structure(params) == jax.tree.structure(p2)
        # nonzero LayerNorm parameters, so their gradients are not trivially the same
        params = jax.tree.map(lambda x: x + 0.1 * jnp.sin(jnp.arange(x.size).reshape(x.shape)), params)
        f = lambda n: (lambda p: jnp.sum(jnp.sin(n.apply({"params": p}, *args))))
        np.testing.assert_allclose(ref_net.apply({"params": params}, *args),
                                   net.apply({"params": params}, *args), rtol=1e-5, atol=1e-5)
        g_ref, g = jax.grad(f(ref_net))(params), jax.grad(f(net))(params)
        for a, b in zip(jax.tree.leaves(g_ref), jax.tree.leaves(g)):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    # bfloat16: flax also normalises in float32 (its statistics are float32 and promote x), so
    # the bf16 outputs agree to one bf16 rounding step (the variance is formed the same way).
    x = (jax.random.normal(jax.random.PRNGKey(4), (64, 512)) * 3 + 1).astype(jnp.bfloat16)
    lp = {"scale": 1 + 0.1 * jax.random.normal(jax.random.PRNGKey(5), (512,)),
          "bias": 0.1 * jax.random.normal(jax.random.PRNGKey(6), (512,))}
    y_ref = np.asarray(nn.LayerNorm(dtype=jnp.bfloat16).apply({"params": lp}, x), np.float32)
    y = N.FastLayerNorm(jnp.bfloat16, impl).apply({"params": lp}, x)
    assert y.dtype == jnp.bfloat16
    y = np.asarray(y, np.float32)
    assert np.mean(y == y_ref) > 0.999
    np.testing.assert_allclose(y, y_ref, rtol=2 ** -7, atol=2 ** -7)
    with pytest.raises(ValueError, match="network.ln_impl"):
        N.layer_norm(jnp.float32, "x", "apex")


@pytest.mark.parametrize("dt", [jnp.float32, jnp.bfloat16])
def test_lowres_gru_saves_residuals_in_the_compute_dtype(dt):
    """network.gru_impl="lowres" is custom with the forward's residuals (h, r, z, n, a of each
    step) saved in the compute dtype: bf16 residuals with a bf16 network, float32 ones (and then
    custom's gradients bit for bit) with a float32 network; with bf16 the gradients stay within
    a bf16 rounding of custom's and are not custom's (the rounding is really there), with all
    rows and with the parameters' gradients limited to the first rows."""
    xi, w, bn, w_out = _gru_case(12)
    c = xi.shape[1]
    out, (saved, _) = networks._gru_fwd_lowres(xi, w, bn, dt)
    assert len(saved) == c and all(len(step) == 5 for step in saved)
    # Stored as 16-bit words with bf16 (uint16 bits, so that XLA cannot fold the rounding
    # away), and they load back as exactly the bf16-rounded forward values.
    store = jnp.uint16 if dt == jnp.bfloat16 else jnp.float32
    assert {v.dtype for step in saved for v in step} == {jnp.dtype(store)}
    _, saved_f32 = networks._gru_forward(xi, w, bn, dt, keep=True)
    for step, ref in zip(saved, saved_f32):
        for v, r in zip(step, ref):
            loaded = networks._lowres_load(v, dt)
            assert loaded.dtype == jnp.float32
            np.testing.assert_array_equal(loaded, r.astype(dt).astype(jnp.float32))
    np.testing.assert_array_equal(out, networks.gru_recurrence(xi, w, bn, dt))  # same forward
    for param_rows in (0, 3):
        def loss(f):
            return lambda x, ww, bb: (f(x, ww, bb, dt, param_rows).astype(jnp.float32) * w_out).sum()

        g_c = jax.jit(jax.grad(loss(networks.gru_recurrence), (0, 1, 2)))(xi, w, bn)
        g_l = jax.jit(jax.grad(loss(networks.gru_recurrence_lowres), (0, 1, 2)))(xi, w, bn)
        for a, o in zip(g_c, g_l):
            assert a.dtype == o.dtype == jnp.float32 and a.shape == o.shape
            if dt == jnp.float32:
                np.testing.assert_array_equal(o, a)
            else:
                np.testing.assert_allclose(o, a, atol=3e-2 * float(jnp.abs(a).max() + 1))
        if dt == jnp.bfloat16:
            assert max(float(jnp.abs(a - o).max()) for a, o in zip(g_c, g_l)) > 0
