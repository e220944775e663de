"""Flax (Linen) modules: observation encoders, ChunkActor, twin ChunkCritic, GoalNet.

Shapes: B = batch, C = chunk length, A = action size, H = hidden width.

The GRU is written by hand (`ChunkGRU`) for speed: its input projections for all C steps are one
matmul, and the recurrence over the (static, small) C steps is unrolled, so XLA fuses each step's
gate arithmetic with its hidden-state matmul. Its backward is written by hand too
(``gru_recurrence``, a ``jax.custom_vjp``): the recurrent weight's gradient is one matmul after
the loop. Its math is the standard GRU of Cho et al. (as ``flax.linen.GRUCell``):
r = σ(W_ir x + W_hr h), z = σ(W_iz x + W_hz h), n = tanh(W_in x + r ⊙ (W_hn h + b_hn)),
h' = (1 − z) ⊙ n + z ⊙ h.
"""

from __future__ import annotations

from functools import partial
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import flax.linen as nn
from jax import lax

from ac3_jax import member_conv

Obs = dict[str, jax.Array]


Dtype = Any  # jnp.float32 or jnp.bfloat16: the compute dtype; parameters always stay float32.


LN_EPS = 1e-6  # flax.linen.LayerNorm's default
LN_IMPLS = ("flax", "custom", "gemm")


def _ln_stats(x32: jax.Array) -> tuple[jax.Array, jax.Array]:
    mean = x32.mean(-1, keepdims=True)
    var = jnp.maximum((x32 * x32).mean(-1, keepdims=True) - mean * mean, 0.0)  # flax's fast variance
    return mean, jax.lax.rsqrt(var + LN_EPS)


def _ln_param_grads_reduce(p: jax.Array, dy: jax.Array) -> tuple[jax.Array, jax.Array]:
    axes = tuple(range(p.ndim - 1))
    return p.sum(axes), dy.sum(axes)


def _ln_param_grads_gemm(p: jax.Array, dy: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Σ over rows of [p, dy] as a matmul with a block of ones (8 rows: a GEMM tile, not a GEMV
    that XLA could turn back into a reduction)."""
    f = p.shape[-1]
    rows = jnp.concatenate([p.reshape(-1, f), dy.reshape(-1, f)], -1)  # [R, 2F]
    out = jnp.dot(jnp.ones((8, rows.shape[0]), jnp.float32), rows, preferred_element_type=jnp.float32)[0]
    return out[:f], out[f:]


def _rows(param_rows: int) -> slice:
    """The leading-axis rows that parameter gradients count: all (0) or the first ``param_rows``."""
    return slice(None) if param_rows == 0 else slice(0, param_rows)


def rows_limited(f: Callable, param_rows: int) -> Callable:
    """``f(x, *params)`` (row-independent along x's leading axis) with a backward whose input
    cotangent covers every row of x and whose parameter gradients count only its first
    ``param_rows`` rows (0: all rows, i.e. ``f`` itself). Why (``agent.joint_pass = "rows"``):
    the joint critic pass scores the TD batch and the actor's π(s) as the rows of one batch;
    the second half's cotangent must reach the actions (the actor's Q term) but not the
    critic's parameters, which the stop-gradient copy of the "copies" layout achieved by
    running the critic on a stacked second parameter set (and computing, then discarding,
    that set's gradients)."""
    if param_rows == 0:
        return f

    @jax.custom_vjp
    def g(x, *params):
        return f(x, *params)

    def fwd(x, *params):
        return f(x, *params), (x, params)

    def bwd(res, dy):
        x, params = res
        (dx,) = jax.vjp(lambda x_: f(x_, *params), x)[1](dy)
        d_params = jax.vjp(lambda *p: f(x[:param_rows], *p), *params)[1](dy[:param_rows])
        return (dx, *d_params)

    g.defvjp(fwd, bwd)
    return g


class RowDense(nn.Module):
    """``nn.Dense`` (same parameter names, shapes, initialisers and arithmetic) whose parameter
    gradients count only the input's first ``param_rows`` rows (``rows_limited``)."""

    features: int
    use_bias: bool = True
    dtype: Dtype = jnp.float32
    param_rows: int = 0

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        params = [self.param("kernel", nn.initializers.lecun_normal(), (x.shape[-1], self.features))]
        if self.use_bias:
            params.append(self.param("bias", nn.initializers.zeros, (self.features,)))
        dt = self.dtype

        def dense(x, kernel, *bias):
            y = jax.lax.dot_general(x.astype(dt), kernel.astype(dt), (((x.ndim - 1,), (0,)), ((), ())))
            return y + jnp.reshape(bias[0].astype(dt), (1,) * (y.ndim - 1) + (-1,)) if bias else y

        return rows_limited(dense, self.param_rows)(x, *params)


def dense(features: int, name: str, dtype: Dtype = jnp.float32, use_bias: bool = True,
          param_rows: int = 0) -> nn.Module:
    """``nn.Dense``, or ``RowDense`` when parameter gradients count only the first
    ``param_rows`` rows."""
    if param_rows:
        return RowDense(features, use_bias, dtype, param_rows, name=name)
    return nn.Dense(features, use_bias=use_bias, dtype=dtype, name=name)


def _make_layer_norm(param_grads: Callable) -> Callable:
    """A LayerNorm over the last axis with a hand-written backward, everything in float32:
    y = (x − mean)·rsqrt(var + eps)·scale + bias, dx by the textbook formula, the parameter
    gradients by ``param_grads(dy ⊙ x̂, dy)`` over every row, or over the first ``param_rows``
    rows of the leading axis (``rows_limited``'s purpose)."""

    @partial(jax.custom_vjp, nondiff_argnums=(3,))
    def ln(x, scale, bias, param_rows=0):
        return fwd(x, scale, bias, param_rows)[0]

    def fwd(x, scale, bias, param_rows):
        mean, rstd = _ln_stats(x.astype(jnp.float32))
        xhat = (x.astype(jnp.float32) - mean) * rstd
        return xhat * scale + bias, (xhat, rstd, scale, jnp.zeros((), x.dtype))

    def bwd(param_rows, res, dy):
        xhat, rstd, scale, like = res  # like: a scalar of x's dtype
        g = dy * scale
        dx = rstd * (g - g.mean(-1, keepdims=True) - xhat * (g * xhat).mean(-1, keepdims=True))
        rows = _rows(param_rows)  # the rows whose values the parameters' gradients count
        d_scale, d_bias = param_grads(dy[rows] * xhat[rows], dy[rows])
        return dx.astype(like.dtype), d_scale, d_bias

    ln.defvjp(fwd, bwd)
    return ln


layer_norm_custom = _make_layer_norm(_ln_param_grads_reduce)
layer_norm_gemm = _make_layer_norm(_ln_param_grads_gemm)


class FastLayerNorm(nn.Module):
    """``nn.LayerNorm``'s parameters (``scale``, ``bias``; same names and shapes, so checkpoints
    and parameter trees are interchangeable) with a hand-written backward (``network.ln_impl``):
    "custom" reduces the parameter gradients plainly, "gemm" (the config's default) as a matmul
    with ones. Why: the backward of the critic's two LayerNorms, run under the twins' and the
    joint pass's vmaps, were the update's two slowest kernels (226 + 202 µs of 3.1 ms on an
    H200, experiments/results/profile_2026-12-24; 211 + 195 of 3.3 ms on the H100); with
    "gemm" they become two small GEMMs and the paper update runs 8.5 % faster on the H100
    (experiments/results/ln_gemm_2026-12-24). The modules here default to flax's LayerNorm;
    the Agent passes ``network.ln_impl``. Statistics and normalisation in float32, as flax's
    (its float32 statistics promote x; in bf16 the outputs agree to one rounding step, tested),
    output in ``dtype``."""

    dtype: Dtype = jnp.float32
    impl: str = "custom"
    param_rows: int = 0  # > 0: the parameter gradients count only the first param_rows rows

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        f = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (f,))
        bias = self.param("bias", nn.initializers.zeros, (f,))
        fn = layer_norm_gemm if self.impl == "gemm" else layer_norm_custom
        return fn(x, scale, bias, self.param_rows).astype(self.dtype)


def layer_norm(dtype: Dtype, name: str, impl: str = "flax", param_rows: int = 0) -> nn.Module:
    """A LayerNorm of ``impl``. With ``param_rows`` (``rows_limited``) flax's LayerNorm, which has
    no such backward, is replaced by the "custom" one (same parameters, same values to rounding)."""
    if impl not in LN_IMPLS:
        raise ValueError(f"network.ln_impl must be one of {LN_IMPLS}, got {impl!r}")
    if impl == "flax" and not param_rows:
        return nn.LayerNorm(dtype=dtype, name=name)
    return FastLayerNorm(dtype, "custom" if impl == "flax" else impl, param_rows, name=name)


def mlp_block(x: jax.Array, width: int, name: str, dtype: Dtype = jnp.float32,
              ln_impl: str = "flax", param_rows: int = 0) -> jax.Array:
    """Dense → LayerNorm → SiLU (LayerNorm statistics are always reduced in float32)."""
    x = dense(width, f"{name}_dense", dtype, param_rows=param_rows)(x)
    x = layer_norm(dtype, f"{name}_ln", ln_impl, param_rows)(x)
    return nn.silu(x)


class StateEncoder(nn.Module):
    """State observations: concatenates the float vector entries of the obs dict (sorted by key,
    normalised by the fixed demo statistics the caller passes in), then a 2-layer MLP.

    obs: dict of f32 [B, d_k] → feature f32 [B, feature_dim]
    """

    hidden: int = 512
    feature_dim: int = 512
    keys: Sequence[str] = ("privileged", "proprio")
    dtype: Dtype = jnp.float32
    param_rows: int = 0  # > 0: parameter gradients from the first param_rows rows only

    @nn.compact
    def __call__(self, obs: Obs) -> jax.Array:
        x = jnp.concatenate([obs[k].astype(jnp.float32) for k in self.keys], axis=-1)
        x = mlp_block(x, self.hidden, "enc0", self.dtype, param_rows=self.param_rows)
        x = mlp_block(x, self.feature_dim, "enc1", self.dtype, param_rows=self.param_rows)
        return x


class PixelEncoder(nn.Module):
    """Multi-view CNN: per camera conv stack (32→64→128→256, 3×3, stride 2, LayerNorm, SiLU),
    flattened and projected, fused with proprioception by an MLP.

    obs["pixels"]: uint8 [B, cams, H, W, 3·F] (F stacked frames on the channel axis)
    obs["proprio"]: f32 [B, P]  → feature f32 [B, feature_dim]
    """

    hidden: int = 512
    feature_dim: int = 512
    channels: Sequence[int] = (32, 64, 128, 256)
    view_dim: int = 256
    dtype: Dtype = jnp.float32
    view_towers: str = "loop"
    conv_padding: str = "same"
    pad_input_channels: int = 0
    vmapped_convs: str = "grouped"

    @nn.compact
    def __call__(self, obs: Obs) -> jax.Array:
        pix = obs["pixels"]
        b, cams = pix.shape[0], pix.shape[1]
        x = (pix.astype(jnp.float32) / 255.0 - 0.5).astype(self.dtype)

        # Per-camera weights, stacked on a leading camera axis. "vmap": the tower vmapped over
        # the camera axis (JAX turns each conv into a grouped conv); "loop": one ordinary conv
        # per camera on its slice of the same parameters.
        x = x.reshape((b, cams) + pix.shape[2:])
        padding = conv_padding(self.conv_padding)
        if self.pad_input_channels < 0 or (self.pad_input_channels and self.view_towers != "loop"):
            raise ValueError(f"network.pad_input_channels={self.pad_input_channels} must be >= 0, and > 0 "
                             f"needs network.view_towers='loop' (got {self.view_towers!r})")
        conv_fn = vmapped_conv_fn(self.vmapped_convs)
        if self.view_towers == "vmap":
            towers = _ViewTowers(self.channels, self.view_dim, self.dtype, padding, conv_fn, name="views")
        elif self.view_towers == "loop":
            towers = _ViewTowersLoop(self.channels, self.view_dim, self.dtype, padding,
                                     self.pad_input_channels, conv_fn, name="views")
        else:
            raise ValueError(f"network.view_towers must be one of ('vmap', 'loop'), got {self.view_towers!r}")
        views = towers(x)  # [B, cams, view_dim]
        fused = jnp.concatenate(
            [views.reshape((b, -1)).astype(jnp.float32), obs["proprio"].astype(jnp.float32)], -1
        )
        fused = mlp_block(fused, self.hidden, "fuse0", self.dtype)
        return mlp_block(fused, self.feature_dim, "fuse1", self.dtype)


CONV_PADDINGS = ("same", "symmetric")


def vmapped_conv_fn(kind: str):
    """The convolution the towers' ``nn.Conv`` layers call (``network.vmapped_convs``)."""
    if kind == "grouped":
        return lax.conv_general_dilated
    if kind == "loop":
        return member_conv.conv_general_dilated
    raise ValueError(f"network.vmapped_convs must be one of {member_conv.VMAPPED_CONVS}, got {kind!r}")


def conv_padding(kind: str):
    """The towers' 3×3 stride-2 conv padding (``network.conv_padding``). "same": Flax/TF "SAME",
    which on an even input (84, 42) pads one row and column at the end only. "symmetric": one on
    each side, PyTorch's ``padding=1``. Both give the same output sizes (84 → 42 → 21 → 11 → 6)
    and so the same parameters; the sampling grid is shifted by a pixel, so the function
    differs. A cuDNN conv pads both sides alike, so on the GPU XLA runs "same" on an even
    input as an explicit pad of that input (a copy) before the conv."""
    if kind == "same":
        return "SAME"
    if kind == "symmetric":
        return ((1, 1), (1, 1))
    raise ValueError(f"network.conv_padding must be one of {CONV_PADDINGS}, got {kind!r}")


class _ViewTower(nn.Module):
    channels: Sequence[int]
    view_dim: int
    dtype: Dtype = jnp.float32
    padding: Any = "SAME"
    conv_fn: Any = lax.conv_general_dilated

    @nn.compact
    def __call__(self, v: jax.Array) -> jax.Array:  # [B, H, W, ch]
        for i, ch in enumerate(self.channels):
            v = nn.Conv(ch, (3, 3), strides=(2, 2), padding=self.padding, dtype=self.dtype,
                        conv_general_dilated=self.conv_fn, name=f"conv{i}")(v)
            v = nn.LayerNorm(dtype=self.dtype, name=f"conv{i}_ln")(v)
            v = nn.silu(v)
        v = v.reshape((v.shape[0], -1))
        return mlp_block(v, self.view_dim, "view", self.dtype)


_ViewTowers = nn.vmap(
    _ViewTower,
    variable_axes={"params": 0},
    split_rngs={"params": True},
    in_axes=1,
    out_axes=1,
)


class _Stacked(nn.Module):
    """Holds one layer's parameters for all cameras (leading axis), laid out as ``nn.vmap`` of
    that layer lays them out, so both tower forms share checkpoints."""

    shapes: dict  # name -> (initializer, per-camera shape)
    cams: int

    @nn.compact
    def __call__(self) -> dict:
        return {k: self.param(k, init, (self.cams,) + tuple(shape))
                for k, (init, shape) in self.shapes.items()}


class _ViewTowersLoop(nn.Module):
    """``_ViewTowers``'s computation with a Python loop over cameras: each camera's conv, LayerNorm
    and dense layer are the same Flax layers applied to that camera's parameter slice."""

    channels: Sequence[int]
    view_dim: int
    dtype: Dtype = jnp.float32
    padding: Any = "SAME"
    # > 0: the first conv sees its input channels zero-padded to a multiple of this, its kernel
    # likewise (network.pad_input_channels); the parameters keep the unpadded shape.
    pad_input_channels: int = 0
    conv_fn: Any = lax.conv_general_dilated

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:  # [B, cams, H, W, ch]
        cams = x.shape[1]
        # Flax's default kernel init, with the camera axis as a batch axis (per-camera fan-in).
        kernel_init = nn.initializers.lecun_normal(batch_axis=(0,))
        zeros, ones = nn.initializers.zeros, nn.initializers.ones
        stacked = {}

        def apply(layer, name: str, kernel_shape, c: int, v: jax.Array, pad_in: int = 0) -> jax.Array:
            """``layer`` on camera c's slice of the stacked parameters ``name``, declared at
            camera 0 from the input's own shape (kernel_shape None: a LayerNorm). pad_in > 0 (a
            conv): ``pad_in`` zero channels appended to the input and to the kernel's input axis,
            which changes no output value."""
            if name not in stacked:
                width = v.shape[-1] if kernel_shape is None else kernel_shape[-1]
                shapes = ({"scale": (ones, (width,))} if kernel_shape is None
                          else {"kernel": (kernel_init, kernel_shape)})
                stacked[name] = _Stacked({**shapes, "bias": (zeros, (width,))}, cams, name=name)()
            params = {k: p[c] for k, p in stacked[name].items()}
            if pad_in:
                params["kernel"] = jnp.pad(params["kernel"], ((0, 0), (0, 0), (0, pad_in), (0, 0)))
                v = jnp.pad(v, ((0, 0), (0, 0), (0, 0), (0, pad_in)))
            return layer.apply({"params": params}, v)

        # zero channels that bring the first conv's input to a multiple of pad_input_channels
        pad0 = (-x.shape[-1]) % self.pad_input_channels if self.pad_input_channels else 0
        outs = []
        for c in range(cams):
            v = x[:, c]
            for i, ch in enumerate(self.channels):
                conv = nn.Conv(ch, (3, 3), strides=(2, 2), padding=self.padding, dtype=self.dtype,
                               conv_general_dilated=self.conv_fn)
                v = apply(conv, f"conv{i}", (3, 3, v.shape[-1], ch), c, v, pad0 if i == 0 else 0)
                v = nn.silu(apply(nn.LayerNorm(dtype=self.dtype), f"conv{i}_ln", None, c, v))
            v = v.reshape((v.shape[0], -1))
            dense = nn.Dense(self.view_dim, dtype=self.dtype)
            v = apply(dense, "view_dense", (v.shape[-1], self.view_dim), c, v)
            outs.append(nn.silu(apply(nn.LayerNorm(dtype=self.dtype), "view_ln", None, c, v)))
        return jnp.stack(outs, axis=1)


class PassFeatures(nn.Module):
    """The "encoder" of a network that is handed features, not observations: returns
    ``obs["feature"]`` and owns no parameters (``network.encoder_sharing = "critic"``: the actor
    trunk and the critics then read one shared encoder's output, see ``ac3_jax.agent``)."""

    @nn.compact
    def __call__(self, obs: Obs) -> jax.Array:
        return obs["feature"]


ENCODER_SHARING = ("separate", "critic", "joint")


def make_encoder(kind: str, hidden: int, feature_dim: int, state_keys: Sequence[str],
                 dtype: Dtype = jnp.float32, view_towers: str = "loop", param_rows: int = 0,
                 conv_padding: str = "same", pad_input_channels: int = 0,
                 vmapped_convs: str = "grouped") -> nn.Module:
    """``param_rows`` > 0 (``rows_limited``): state encoders only."""
    if kind == "state":
        return StateEncoder(hidden=hidden, feature_dim=feature_dim, keys=tuple(state_keys), dtype=dtype,
                            param_rows=param_rows)
    if param_rows:
        raise ValueError("agent.joint_pass='rows' needs state observations or a shared encoder "
                         "(network.encoder_sharing 'critic' or 'joint')")
    if kind == "pixels":
        return PixelEncoder(hidden=hidden, feature_dim=feature_dim, dtype=dtype, view_towers=view_towers,
                            conv_padding=conv_padding, pad_input_channels=pad_input_channels,
                            vmapped_convs=vmapped_convs)
    raise ValueError(f"encoder kind must be one of ('state', 'pixels'), got {kind!r}")


def _gru_forward(xi: jax.Array, w_h: jax.Array, b_hn: jax.Array, dtype: Dtype, keep: bool):
    """The unrolled recurrence. xi: f32 [B, C, 3H] (input projections, gates r, z, n), w_h: f32
    [H, 3H], b_hn: f32 [H] → f32 [B, C, H]; with ``keep`` also the per-step values the backward
    pass needs (previous h, r, z, n, W_hn h + b_hn)."""
    h = jnp.zeros((xi.shape[0], w_h.shape[0]), jnp.float32)
    w = w_h.astype(dtype)
    outs, saved = [], []
    for t in range(xi.shape[1]):  # C is static and small: unrolled on purpose.
        hh = jnp.dot(h.astype(dtype), w, preferred_element_type=jnp.float32)
        xr, xz, xn = jnp.split(xi[:, t], 3, axis=-1)
        hr, hz, hn = jnp.split(hh, 3, axis=-1)
        r = jax.nn.sigmoid(xr + hr)
        z = jax.nn.sigmoid(xz + hz)
        a = hn + b_hn
        n = jnp.tanh(xn + r * a)
        if keep:
            saved.append((h, r, z, n, a))
        h = (1.0 - z) * n + z * h
        outs.append(h)
    return jnp.stack(outs, axis=1), saved


@partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def gru_recurrence(xi: jax.Array, w_h: jax.Array, b_hn: jax.Array, dtype: Dtype,
                   param_rows: int = 0) -> jax.Array:
    """GRU recurrence with a hand-written backward pass (``network.gru_impl = "custom"``).

    Same forward as autodiff's; the backward differs only in how it is scheduled: per step one
    elementwise fusion and one [B, 3H]·[3H, H] matmul on the dependent chain, and the recurrent
    weight's gradient as ONE [H, B·C]·[B·C, 3H] matmul after the loop, where reverse-mode
    autodiff of the unrolled loop emits C small weight-gradient matmuls and their sum. The
    C-step chain of small kernels is what bounds the update's latency (experiments/NOTES.md).
    ``param_rows`` > 0: the parameters' gradients count only the first ``param_rows`` rows of
    the batch (``rows_limited``); xi's cotangent covers every row."""
    return _gru_forward(xi, w_h, b_hn, dtype, keep=False)[0]


def _gru_fwd(xi, w_h, b_hn, dtype, param_rows=0):
    out, saved = _gru_forward(xi, w_h, b_hn, dtype, keep=True)
    return out, (saved, w_h)


def _gate_cotangents(g, h_prev, r, z, n, a):
    """One backward step of the GRU's gates: from the cotangent g of the step's output h and
    the forward's residuals (h_prev, r, z, n, a = W_hn·h_prev + b_hn), the cotangents
    (d_r, d_z, d_n, d_a) of the r and z pre-activations, of the n pre-activation and of a."""
    d_n = g * (1.0 - z) * (1.0 - n * n)  # through tanh
    d_z = g * (h_prev - n) * z * (1.0 - z)  # through sigmoid
    d_r = d_n * a * r * (1.0 - r)
    d_a = d_n * r  # = d(W_hn h + b_hn)
    return d_r, d_z, d_n, d_a


def _gru_bwd(dtype, param_rows, res, g_out, staged: bool = False):
    saved, w_h = res
    w_t = w_h.astype(dtype).T  # [3H, H]
    g = jnp.zeros_like(g_out[:, 0], dtype=jnp.float32)
    d_ns, d_hh = [], []
    for t in reversed(range(len(saved))):
        h_prev, r, z, n, a = saved[t]
        g = g + g_out[:, t].astype(jnp.float32)
        d_r, d_z, d_n, d_a = _gate_cotangents(g, h_prev, r, z, n, a)
        hh_t = jnp.concatenate([d_r, d_z, d_a], -1)
        if staged:  # materialise the step's cotangents once (see gru_recurrence_staged)
            hh_t, d_n = jax.lax.optimization_barrier((hh_t, d_n))
        d_ns.append(d_n)
        d_hh.append(hh_t)
        g = g * z + jnp.dot(hh_t.astype(dtype), w_t, preferred_element_type=jnp.float32)
    rows = _rows(param_rows)
    return gru_param_grads(jnp.stack([s[0][rows] for s in saved], axis=1), jnp.stack(d_hh[::-1], axis=1),
                           jnp.stack(d_ns[::-1], axis=1), dtype, param_rows)


def gru_param_grads(h_prev: jax.Array, d_hh: jax.Array, d_n: jax.Array, dtype: Dtype,
                    param_rows: int = 0):
    """The GRU's gradients from the reverse loop's per-step values (h_prev [B, C, H], d_hh =
    [d_r, d_z, d_a] [B, C, 3H], d_n [B, C, H]): (d_xi, d_w_h, d_b_hn). The input projections'
    gradient differs from d_hh only in the n gate (d_n, not d_n ⊙ r), assembled once after the
    loop; the recurrent weight's gradient is ONE [H, B·C]·[B·C, 3H] matmul. ``param_rows`` > 0:
    h_prev holds only the first param_rows rows, and the parameter gradients count only those."""
    b, c, hd = h_prev.shape
    d_xi = jnp.concatenate([d_hh[..., :2 * hd], d_n], -1)
    d_hh = d_hh[_rows(param_rows)]
    d_w = jnp.dot(h_prev.reshape(b * c, hd).astype(dtype).T, d_hh.reshape(b * c, -1).astype(dtype),
                  preferred_element_type=jnp.float32)
    d_b = d_hh[..., 2 * hd:].sum((0, 1))
    return d_xi, d_w, d_b


gru_recurrence.defvjp(_gru_fwd, _gru_bwd)


@partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def gru_recurrence_staged(xi: jax.Array, w_h: jax.Array, b_hn: jax.Array, dtype: Dtype,
                          param_rows: int = 0) -> jax.Array:
    """``gru_recurrence`` with each backward step's cotangents behind an optimisation barrier
    (``network.gru_impl = "staged"``): the same values, computed once per step and stored, so
    that the stacks after the loop copy them instead of recomputing them from the forward's
    residuals. Why (a hypothesis to time): on the H100 the critic's backward ``stack`` fusion
    took ≈ 125 µs whether its stacks were float32 or bf16 (results/ln_gemm_2026-12-24), which
    fits a fusion that reads the ≈ 6 residual arrays of every step, not one that copies 16
    cotangents. The price: the step's elementwise work can no longer be fused into its matmul.
    XLA's GPU pipeline removes the barriers only after fusion and scheduling; the CPU's removes
    them before fusion, so on the CPU "staged" compiles to "custom"'s program."""
    return _gru_forward(xi, w_h, b_hn, dtype, keep=False)[0]


gru_recurrence_staged.defvjp(_gru_fwd, partial(_gru_bwd, staged=True))


@partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def gru_recurrence_onestack(xi: jax.Array, w_h: jax.Array, b_hn: jax.Array, dtype: Dtype,
                            param_rows: int = 0) -> jax.Array:
    """``gru_recurrence`` whose backward stacks one full-size array instead of three
    (``network.gru_impl = "onestack"``; issue 3, 2026-12-24). "custom" stacks the step
    cotangents d_hh = [d_r, d_z, d_a] and d_n over all rows ([B, C, 3H] and [B, C, H]) and then
    builds d_xi = [d_r, d_z, d_n] from them, a second [B, C, 3H] array: in the critic's joint
    pass (1024 rows with the twins) that is ≈ 230 MB written and as much read, and the two
    fusions took 122 + 81.5 µs of the 2394-µs update on an H200 (results/rows_2026-12-24).
    Here the loop stacks d_xi directly and, for the parameter rows only, d_a; the recurrent
    weight's gradient is two matmuls, h_prevᵀ·d_xi[..., :2H] and h_prevᵀ·d_a. Same values."""
    return _gru_forward(xi, w_h, b_hn, dtype, keep=False)[0]


def _gru_bwd_onestack(dtype, param_rows, res, g_out):
    saved, w_h = res
    w_t = w_h.astype(dtype).T  # [3H, H]
    rows = _rows(param_rows)
    g = jnp.zeros_like(g_out[:, 0], dtype=jnp.float32)
    d_xs, d_as = [], []
    for t in reversed(range(len(saved))):
        h_prev, r, z, n, a = saved[t]
        g = g + g_out[:, t].astype(jnp.float32)
        d_r, d_z, d_n, d_a = _gate_cotangents(g, h_prev, r, z, n, a)
        d_xs.append(jnp.concatenate([d_r, d_z, d_n], -1))
        d_as.append(d_a[rows])
        hh_t = jnp.concatenate([d_r, d_z, d_a], -1)
        g = g * z + jnp.dot(hh_t.astype(dtype), w_t, preferred_element_type=jnp.float32)
    d_xi = jnp.stack(d_xs[::-1], axis=1)  # [B, C, 3H]
    d_a = jnp.stack(d_as[::-1], axis=1)  # [P, C, H]
    h_prev = jnp.stack([s[0][rows] for s in saved], axis=1)  # [P, C, H]
    return _onestack_grads(h_prev, d_xi, d_a, dtype, rows)


def _onestack_grads(h_prev, d_xi, d_a, dtype, rows):
    """(d_xi, d_w_h, d_b_hn) from onestack's arrays: h_prev and d_a [P, C, H] on the parameter
    rows, d_xi = [d_r, d_z, d_n] [B, C, 3H] on all; the recurrent weight's gradient as
    h_prevᵀ·d_xi[rows][..., :2H] and h_prevᵀ·d_a (shared by onestack and dus)."""
    p, c, hd = h_prev.shape
    hp = h_prev.reshape(p * c, hd).astype(dtype).T
    d_rz = d_xi[rows][..., :2 * hd].reshape(p * c, 2 * hd).astype(dtype)
    d_w = jnp.concatenate([
        jnp.dot(hp, d_rz, preferred_element_type=jnp.float32),
        jnp.dot(hp, d_a.reshape(p * c, hd).astype(dtype), preferred_element_type=jnp.float32)], -1)
    return d_xi, d_w, d_a.sum((0, 1))


gru_recurrence_onestack.defvjp(_gru_fwd, _gru_bwd_onestack)


@partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def gru_recurrence_lowres(xi: jax.Array, w_h: jax.Array, b_hn: jax.Array, dtype: Dtype,
                          param_rows: int = 0) -> jax.Array:
    """``gru_recurrence`` whose forward saves its residuals (h, r, z, n, W_hn·h + b_hn of every
    step) in the compute ``dtype`` instead of float32 (``network.gru_impl = "lowres"``; issue 3,
    2026-12-25). Why: on the H100 the critic's backward spends 122 µs of its 2607-µs update in
    one fusion that recomputes all 16 steps' gate cotangents from those residuals, five
    f32[2, 512, 512] arrays a step in the joint pass (results/h100_rows_2026-12-25); the
    hypothesis was that their bytes bound it. Measured: no. With the residuals really 16-bit
    the fusion stayed at 121.6 µs and the update ran 413.9 against custom's 418.1 on an H200
    (the forward's extra converts ate the backward's 34-µs gain;
    results/h200_lowres_bits_2026-12-25). The backward's arithmetic stays float32 on the rounded values, so its
    gradients differ from custom's by about one bf16 rounding of each residual (the usual
    mixed-precision trade: autodiff of a bf16 network saves bf16 activations). With
    ``dtype = float32`` it is custom exactly."""
    return _gru_forward(xi, w_h, b_hn, dtype, keep=False)[0]


def _lowres_store(v: jax.Array, dtype: Dtype) -> jax.Array:
    """A residual as lowres stores it: rounded to ``dtype`` and, for a 16-bit float, held as
    uint16 bits. Why the bits: XLA's GPU pipeline allows excess precision by default and folds
    convert(convert(x)) from f32 to bf16 and back into x, so with plain bf16 residuals the H100
    ran the very program "custom" runs (same 455 kernels, the 122-µs fusion still reading
    f32[2, 512, 512] residuals; results/h100_lowres_2026-12-25). No pass folds a rounding
    through a bitcast, and the barrier keeps the bits as the forward's stored output."""
    v = v.astype(dtype)
    if jnp.dtype(dtype).itemsize == 2 and jnp.issubdtype(dtype, jnp.floating):
        v = jax.lax.optimization_barrier(jax.lax.bitcast_convert_type(v, jnp.uint16))
    return v


def _lowres_load(v: jax.Array, dtype: Dtype) -> jax.Array:
    """The float32 value of a residual stored by ``_lowres_store``."""
    if v.dtype == jnp.uint16:
        v = jax.lax.bitcast_convert_type(v, dtype)
    return v.astype(jnp.float32)


def _gru_fwd_lowres(xi, w_h, b_hn, dtype, param_rows=0):
    out, saved = _gru_forward(xi, w_h, b_hn, dtype, keep=True)
    return out, ([tuple(_lowres_store(v, dtype) for v in step) for step in saved], w_h)


def _gru_bwd_lowres(dtype, param_rows, res, g_out):
    saved, w_h = res
    saved = [tuple(_lowres_load(v, dtype) for v in step) for step in saved]
    return _gru_bwd(dtype, param_rows, (saved, w_h), g_out)


gru_recurrence_lowres.defvjp(_gru_fwd_lowres, _gru_bwd_lowres)


@partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def gru_recurrence_dus(xi: jax.Array, w_h: jax.Array, b_hn: jax.Array, dtype: Dtype,
                       param_rows: int = 0) -> jax.Array:
    """``gru_recurrence`` whose backward writes each step's cotangents into preallocated
    [B, C, ·] buffers by ``dynamic_update_slice`` instead of stacking them after the loop
    (``network.gru_impl = "dus"``; issue 3, 2026-12-25). Why: the critic backward's ≈ 120-µs
    pass survived five layouts of the same values (NOTES, "Trainer", session 48). The H200's
    optimised HLO puts it at 357 MB of reads and writes for custom and at 219 MB for lowres,
    in the same 122 µs, so bytes do not bound it. What the layouts shared is one loop fusion
    that assembles the whole 25M-element [2, 512, 16, 1536] array, with 4-D index arithmetic
    and a choice among 16 × 3 operands for every element. XLA runs a chain of static-index
    updates in place, so each step writes only its own [B, 3H] block, in a fusion that has
    the block's values at hand. Laid out as onestack's: d_xi = [d_r, d_z, d_n] for all rows,
    and d_a for the parameter rows only; the recurrent weight's gradient is h_prevᵀ·d_xi[:P, :, :2H]
    and h_prevᵀ·d_a. Same values."""
    return _gru_forward(xi, w_h, b_hn, dtype, keep=False)[0]


def _gru_bwd_dus(dtype, param_rows, res, g_out):
    saved, w_h = res
    w_t = w_h.astype(dtype).T  # [3H, H]
    rows = _rows(param_rows)
    b, c, hd = g_out.shape
    p = saved[0][0][rows].shape[0]
    d_xi = jnp.zeros((b, c, 3 * hd), jnp.float32)
    d_as = jnp.zeros((p, c, hd), jnp.float32)
    h_ps = jnp.zeros((p, c, hd), saved[0][0].dtype)
    g = jnp.zeros_like(g_out[:, 0], dtype=jnp.float32)
    for t in reversed(range(len(saved))):
        h_prev, r, z, n, a = saved[t]
        g = g + g_out[:, t].astype(jnp.float32)
        d_r, d_z, d_n, d_a = _gate_cotangents(g, h_prev, r, z, n, a)
        d_xi = jax.lax.dynamic_update_slice(d_xi, jnp.concatenate([d_r, d_z, d_n], -1)[:, None], (0, t, 0))
        d_as = jax.lax.dynamic_update_slice(d_as, d_a[rows][:, None], (0, t, 0))
        h_ps = jax.lax.dynamic_update_slice(h_ps, h_prev[rows][:, None], (0, t, 0))
        hh_t = jnp.concatenate([d_r, d_z, d_a], -1)
        g = g * z + jnp.dot(hh_t.astype(dtype), w_t, preferred_element_type=jnp.float32)
    return _onestack_grads(h_ps, d_xi, d_as, dtype, rows)


gru_recurrence_dus.defvjp(_gru_fwd, _gru_bwd_dus)

# The recurrences with a hand-written backward that honours ``param_rows``, by
# ``network.gru_impl``; all take (xi, w_h, b_hn, dtype, param_rows).
ROWS_GRU = {"custom": gru_recurrence, "staged": gru_recurrence_staged,
            "onestack": gru_recurrence_onestack, "lowres": gru_recurrence_lowres,
            "dus": gru_recurrence_dus}
ROWS_GRU_IMPLS = tuple(ROWS_GRU)
GRU_IMPLS = ("autodiff", *ROWS_GRU_IMPLS, "pallas")


class ChunkGRU(nn.Module):
    """GRU over a short static sequence. x: [B, C, D] → hidden states [B, C, H] (in ``dtype``).

    With ``dtype=bfloat16`` the matmuls take bf16 inputs and accumulate in float32; the gate
    arithmetic and the carried hidden state stay float32 over the C steps. ``impl``: "custom"
    (``gru_recurrence``'s own backward), "autodiff" (JAX differentiates the unrolled loop) or
    "pallas" (``gru_pallas.gru_recurrence_pallas``: the custom math, one kernel per step)."""

    features: int
    dtype: Dtype = jnp.float32
    impl: str = "custom"
    param_rows: int = 0  # > 0: parameter gradients from the first param_rows rows only

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        if self.impl not in GRU_IMPLS:
            raise ValueError(f"network.gru_impl must be one of {GRU_IMPLS}, got {self.impl!r}")
        if self.param_rows and self.impl not in ROWS_GRU_IMPLS:
            raise ValueError(f"agent.joint_pass='rows' needs network.gru_impl in {ROWS_GRU_IMPLS}, "
                             f"got {self.impl!r}")
        h_dim = self.features
        # All input projections in one matmul: [B, C, 3H] (gates r, z, n).
        xi = dense(3 * h_dim, "input", self.dtype, param_rows=self.param_rows)(x).astype(jnp.float32)
        w_h = self.param("hidden_kernel", nn.initializers.orthogonal(), (h_dim, 3 * h_dim))
        b_hn = self.param("hidden_bias_n", nn.initializers.zeros, (h_dim,))
        if self.impl in ROWS_GRU:
            out = ROWS_GRU[self.impl](xi, w_h, b_hn, self.dtype, self.param_rows)
        elif self.impl == "pallas":  # one Pallas kernel per step (ac3_jax/gru_pallas.py)
            from ac3_jax.gru_pallas import gru_recurrence_pallas

            out = gru_recurrence_pallas(xi, w_h, b_hn, self.dtype)
        else:
            out = _gru_forward(xi, w_h, b_hn, self.dtype, keep=False)[0]
        return out.astype(self.dtype)


class ChunkActor(nn.Module):
    """π(s) = A ∈ [-1, 1]^{C×A}: feature → (repeat C times ⊕ step one-hot) → MLP → GRU → head → tanh.

    The "repeat and concatenate the one-hot" input is computed as Dense(feature) + Dense(one-hot),
    which equals Dense on the concatenation without materialising C copies.
    """

    encoder: nn.Module
    action_size: int
    chunk_len: int
    hidden: int = 512
    gru: int = 512
    dtype: Dtype = jnp.float32
    gru_impl: str = "custom"
    ln_impl: str = "flax"

    @nn.compact
    def __call__(self, obs: Obs) -> jax.Array:
        dt = self.dtype
        feat = self.encoder(obs)  # [B, F]
        step_emb = self.param(
            "step_embed", nn.initializers.normal(0.02), (self.chunk_len, self.hidden)
        )  # == Dense(one_hot(step)) without bias
        x = nn.Dense(self.hidden, dtype=dt, name="in")(feat)[:, None, :] + step_emb[None].astype(dt)
        x = nn.silu(layer_norm(dt, "in_ln", self.ln_impl)(x))
        x = mlp_block(x, self.hidden, "mlp1", dt, self.ln_impl)
        h = ChunkGRU(self.gru, dt, self.gru_impl, name="gru")(x)
        out = nn.Dense(self.action_size, dtype=dt, name="head")(h).astype(jnp.float32)
        return jnp.tanh(out)  # f32 [B, C, A]


class ChunkCritic(nn.Module):
    """Q(s, A): per GRU step k the input is (feature, a_k, one-hot k); Q read from the last step."""

    encoder: nn.Module
    chunk_len: int
    hidden: int = 512
    gru: int = 512
    dtype: Dtype = jnp.float32
    gru_impl: str = "custom"
    ln_impl: str = "flax"
    param_rows: int = 0
    """> 0: the parameters' gradients count only the batch's first param_rows rows, the input
    cotangents every row (``rows_limited``; the encoder must be built with the same value):
    ``agent.joint_pass = "rows"``."""

    @nn.compact
    def __call__(self, obs: Obs, actions: jax.Array) -> jax.Array:  # actions [B, C, A]
        dt, pr = self.dtype, self.param_rows
        feat = self.encoder(obs)
        step_emb = self.param(
            "step_embed", nn.initializers.normal(0.02), (self.chunk_len, self.hidden)
        )
        x = (
            dense(self.hidden, "in_feat", dt, param_rows=pr)(feat)[:, None, :]
            + dense(self.hidden, "in_act", dt, use_bias=False, param_rows=pr)(actions)
        )
        x = rows_limited(lambda x, e: x + e[None].astype(dt), pr)(x, step_emb)
        x = nn.silu(layer_norm(dt, "in_ln", self.ln_impl, pr)(x))
        x = mlp_block(x, self.hidden, "mlp1", dt, self.ln_impl, pr)
        h = ChunkGRU(self.gru, dt, self.gru_impl, pr, name="gru")(x)
        # The Q head reads the last hidden state in float32.
        return dense(1, "q", param_rows=pr)(h[:, -1].astype(jnp.float32))[:, 0]  # f32 [B]


class TwinCritic(nn.Module):
    """Two independent ChunkCritics run as one vmapped network. Returns q: [2, B]."""

    make_critic: Callable[[], nn.Module]

    @nn.compact
    def __call__(self, obs: Obs, actions: jax.Array) -> jax.Array:
        VCritic = nn.vmap(
            _CriticWrapper,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=2,
        )
        return VCritic(self.make_critic, name="twin")(obs, actions)


class _CriticWrapper(nn.Module):
    make_critic: Callable[[], nn.Module]

    @nn.compact
    def __call__(self, obs, actions):
        return self.make_critic()(obs, actions)


class GoalNet(nn.Module):
    """G(s): the state encoder's architecture with a 1024-d output (paper: 'same as the state
    encoder'). obs → f32 [B, goal_dim]."""

    encoder: nn.Module
    goal_dim: int = 1024
    unit: bool = False  # scale each latent to unit L2 norm (config network.goal_latent="unit")

    @nn.compact
    def __call__(self, obs: Obs) -> jax.Array:
        z = nn.Dense(self.goal_dim, name="out")(self.encoder(obs).astype(jnp.float32))
        if self.unit:
            z = z * jax.lax.rsqrt(jnp.maximum(jnp.sum(z * z, axis=-1, keepdims=True), 1e-12))
        return z
