"""ac3_jax.member_conv (network.vmapped_convs = "loop"): under vmap with batched kernels one
ordinary convolution per member, with lax.conv_general_dilated's values and gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from ac3_jax import config, member_conv, networks

DN = ("NHWC", "HWIO", "NHWC")


def _convs(compiled_text: str):
    """(ordinary, grouped) convolution counts of a compiled module's text."""
    lines = [l for l in compiled_text.splitlines() if " convolution(" in l]
    grouped = [l for l in lines if "feature_group_count=" in l or "batch_group_count=" in l]
    return len(lines) - len(grouped), len(grouped)


def _numpy_conv(x, w, stride, pads):
    """A plain NumPy loop: x [N, H, W, I], w [kh, kw, I, O], explicit pads ((t, b), (l, r))."""
    xp = np.pad(x, ((0, 0), pads[0], pads[1], (0, 0)))
    kh, kw = w.shape[:2]
    oh, ow = (xp.shape[1] - kh) // stride + 1, (xp.shape[2] - kw) // stride + 1
    out = np.zeros((x.shape[0], oh, ow, w.shape[3]))
    for i in range(oh):
        for j in range(ow):
            out[:, i, j] = np.einsum("bhwc,hwco->bo", xp[:, i * stride:i * stride + kh,
                                                        j * stride:j * stride + kw], w)
    return out


@pytest.mark.parametrize("padding", ["SAME", ((1, 1), (1, 1))])
def test_vmapped_member_conv_equals_lax_and_numpy_and_runs_no_grouped_conv(padding):
    k = jax.random.split(jax.random.PRNGKey(0), 3)
    w = jax.random.normal(k[0], (3, 3, 3, 6, 5))  # 3 members
    x = jax.random.normal(k[1], (3, 2, 10, 10, 6))
    ref_conv = lambda x, w: lax.conv_general_dilated(x, w, (2, 2), padding, dimension_numbers=DN)
    our_conv = lambda x, w: member_conv.conv_general_dilated(x, w, (2, 2), padding, dimension_numbers=DN)
    got = jax.jit(jax.vmap(our_conv))(x, w)
    np.testing.assert_allclose(got, jax.vmap(ref_conv)(x, w), rtol=1e-5, atol=1e-5)
    pads = ((0, 1), (0, 1)) if padding == "SAME" else padding  # "SAME" on an even input: end only
    for m in range(3):
        np.testing.assert_allclose(got[m], _numpy_conv(np.asarray(x[m], np.float64),
                                                       np.asarray(w[m], np.float64), 2, pads),
                                   rtol=1e-4, atol=1e-4)
    # gradients w.r.t. input and kernel, with the vmap outside the grad (as in a seed grid)
    loss = lambda c: lambda x, w: jnp.sum(jnp.sin(c(x, w)))
    g_ref = jax.vmap(jax.grad(loss(ref_conv), argnums=(0, 1)))(x, w)
    g_our = jax.jit(jax.vmap(jax.grad(loss(our_conv), argnums=(0, 1))))(x, w)
    for a, b in zip(g_ref, g_our):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4)
    # The lowering: lax's batching is one grouped conv per pass; ours ordinary convs per member
    # (forward, input gradient, filter gradient: 3 × 3).
    f = lambda c: jax.jit(jax.vmap(jax.grad(loss(c), argnums=(0, 1))))
    assert _convs(f(ref_conv).lower(x, w).compile().as_text()) == (0, 3)
    assert _convs(f(our_conv).lower(x, w).compile().as_text()) == (9, 0)


def test_member_conv_unvmapped_and_with_a_shared_kernel_is_the_plain_conv():
    k = jax.random.split(jax.random.PRNGKey(1), 2)
    w = jax.random.normal(k[0], (3, 3, 4, 2))
    x = jax.random.normal(k[1], (3, 2, 8, 8, 4))
    ref = lambda x, w: lax.conv_general_dilated(x, w, (1, 1), "SAME", dimension_numbers=DN)
    our = lambda x, w: member_conv.conv_general_dilated(x, w, (1, 1), "SAME", dimension_numbers=DN)
    np.testing.assert_allclose(our(x[0], w), ref(x[0], w), rtol=1e-6, atol=1e-6)
    shared = jax.jit(jax.vmap(our, in_axes=(0, None)))
    np.testing.assert_allclose(shared(x, w), jax.vmap(ref, in_axes=(0, None))(x, w), rtol=1e-5, atol=1e-5)
    # a shared kernel folds the members into the batch: one conv, as JAX's own batching
    assert _convs(shared.lower(x, w).compile().as_text()) == (1, 0)
    g = jax.grad(lambda w: jnp.sum(our(x[0], w) ** 2))(w)
    np.testing.assert_allclose(g, jax.grad(lambda w: jnp.sum(ref(x[0], w) ** 2))(w), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("towers", ["loop", "vmap"])
def test_pixel_encoder_vmapped_over_seeds_loop_equals_grouped(towers):
    """The pixel encoder vmapped over 2 seeds' parameters: vmapped_convs="loop" gives
    "grouped"'s outputs and parameter gradients, with no grouped convolution left in the
    compiled program (the camera-vmapped towers included: each vmap level is unrolled)."""
    obs = {"proprio": jnp.ones((2, 5)),
           "pixels": jax.random.randint(jax.random.PRNGKey(0), (2, 3, 16, 16, 6), 0, 256).astype(jnp.uint8)}
    mk = lambda kind: networks.PixelEncoder(hidden=16, feature_dim=8, channels=(4, 8), view_dim=8,
                                            view_towers=towers, vmapped_convs=kind)
    params = jax.vmap(lambda k: mk("grouped").init(k, obs)["params"])(jax.random.split(jax.random.PRNGKey(1), 2))
    fwd = lambda kind: jax.jit(jax.vmap(lambda p: mk(kind).apply({"params": p}, obs)))
    np.testing.assert_allclose(fwd("loop")(params), fwd("grouped")(params), rtol=1e-5, atol=1e-5)
    grad = lambda kind: jax.jit(jax.vmap(jax.grad(lambda p: (mk(kind).apply({"params": p}, obs) ** 2).sum())))
    for a, b in zip(jax.tree.leaves(grad("grouped")(params)), jax.tree.leaves(grad("loop")(params))):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5)
    ordinary, grouped = _convs(grad("loop").lower(params).compile().as_text())
    assert grouped == 0 and ordinary > 0
    assert _convs(grad("grouped").lower(params).compile().as_text())[1] > 0
    with pytest.raises(ValueError, match="network.vmapped_convs must be one of"):
        mk("perseed").init(jax.random.PRNGKey(1), obs)


def test_vmapped_convs_config_field_is_validated():
    import dataclasses

    cfg = config.TrainConfig()
    config.validate(dataclasses.replace(cfg, network=dataclasses.replace(cfg.network, vmapped_convs="loop")))
    bad = dataclasses.replace(cfg, network=dataclasses.replace(cfg.network, vmapped_convs="perseed"))
    with pytest.raises(ValueError, match=r"network.vmapped_convs='perseed'; allowed: 'grouped', 'loop'"):
        config.validate(bad)


def _lowered_convs(text: str):
    """(ordinary, grouped) convolutions of a lowered (StableHLO) module's text."""
    lines = [l for l in text.splitlines() if "stablehlo.convolution" in l]
    grouped = [l for l in lines if "feature_group_count = 1 " not in l or "batch_group_count = 1 " not in l]
    return len(lines) - len(grouped), len(grouped)


def test_vmapped_pixel_iteration_lowers_loop_convs_without_groups(tmp_path):
    """The option reaches the trainer: two seeds' pixel iterations vmapped in one program (the
    --vmap-seeds path) lower with grouped convolutions under "grouped" and with ordinary ones
    only under "loop" (lowered, not compiled: the values are the encoder tests' above, and the
    CPU compile of two pixel iterations would add ~1.5 min to the suite)."""
    import dataclasses

    from envs.core import BatchEnv
    from envs.demo_store import _probe_demos, to_padded_arrays
    from envs.tasks.probe import ProbeCountdown
    from ac3_jax.multiseed import stack
    from ac3_jax.train import DemoArrays, Trainer
    from tests.probe_utils import tiny_config

    env = ProbeCountdown(length=6, obs="pixels")
    demos = DemoArrays(**to_padded_arrays(_probe_demos(2, 0, {"length": 6, "obs": "pixels"})))
    cfg = tiny_config(tmp_path, obs="pixels", frame_stack=2, augment_pad=1)
    counts, ts = {}, None
    for kind in ("grouped", "loop"):
        c = dataclasses.replace(cfg, network=dataclasses.replace(
            cfg.network, encoder_sharing="joint", vmapped_convs=kind))
        tr = Trainer(c, lambda n: BatchEnv(env, n), demos)
        if ts is None:  # the option changes no parameter or state: one start state for both
            ts, const = stack([tuple(tr.init(jax.random.PRNGKey(s), pretrain_goal=False)[:2])
                               for s in (0, 1)])
        counts[kind] = _lowered_convs(tr.vmapped_jit().lower(ts, const, None).as_text())
    assert counts["grouped"][1] > 0
    assert counts["loop"][1] == 0 and counts["loop"][0] > 0
