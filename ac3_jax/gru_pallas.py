"""The GRU recurrence with one Pallas kernel per step, forward and backward
(``network.gru_impl = "pallas"``, off by default; issue 3, experiments/NOTES.md "Trainer").

Why: an AC3 update is bound by the latency of the GRU's dependent chain, not by FLOPs. XLA emits
2 kernels per forward step (the h·W_h GEMM, then an elementwise fusion for the gates: the gates of
one hidden unit need three different column blocks of the GEMM's output, so they cannot ride in
its epilogue) and 3 per backward step of ``networks.gru_recurrence`` (gate gradients, a split-K
GEMM, its reduction fused with the carry update). Here each program of a step's grid owns a
[bB, bH] tile of hidden units and accumulates the r, z and n columns of that tile side by side,
so the gates are applied in the GEMM's own epilogue: ONE kernel per forward step. Backward, each
program recomputes the gate gradients of its row block in the GEMM's prologue (cheap elementwise
work, repeated across the H / bH column programs) and adds the carry term in the epilogue: ONE
kernel per backward step. The math is ``networks.gru_recurrence``'s exactly (same bf16 casts of
the matmul operands, float32 gates and carry); the weight gradient stays one large XLA matmul
after the loop.

The kernels run through Pallas' Triton lowering on a GPU and through Pallas' interpreter
elsewhere (the CPU tests compare them with ``networks.gru_recurrence``). Shapes: B rows are
padded up to a multiple of the row block; H must be a multiple of 16 (Triton's smallest dot).
Untimed on a GPU so far: that is why it is not the default.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pltriton

# The tile, read when a step is traced (experiments/bench/train_throughput.py's
# ``pallas.rows`` / ``pallas.cols`` / ``pallas.warps`` variant options set them per variant).
ROW_BLOCK = 32  # bB: rows of the batch per program
COL_BLOCK = 64  # bH (and the K step): hidden units per program
NUM_WARPS = 4  # Triton warps per program


def _blocks(h_dim: int) -> int:
    """The column / K block for hidden width ``h_dim``: the largest power of two ≤ COL_BLOCK
    dividing it, at least 16."""
    b = COL_BLOCK
    while b >= 16 and h_dim % b:
        b //= 2
    if b < 16:
        raise ValueError(f"network.gru_impl='pallas' needs network.gru to be a multiple of 16, "
                         f"got {h_dim}")
    return b


def _interpret() -> bool:
    return jax.default_backend() != "gpu"


# Triton, named: since jax 0.10 a pallas_call without compiler params lowers through Mosaic GPU
# on NVIDIA cards (``jax_pallas_use_mosaic_gpu``), which stages every block in shared memory:
# at B 256, H 512 a step asks for 295,944 (fwd) / 328,712 (bwd) bytes of the 232,448 there are.
# Triton streams the blocks from L2 instead. Checked off the GPU by lowering for CUDA
# (tests/test_networks.py, experiments/results/pallas_lowering_2026-12-17/).
def _compiler_params():
    return pltriton.CompilerParams(num_warps=NUM_WARPS, num_stages=1)


def _sigmoid(x):  # written out: only exp is needed from the Triton lowering
    return 1.0 / (1.0 + jnp.exp(-x))


# ---- forward step ------------------------------------------------------------------------------
def _fwd_kernel(h_ref, wr_ref, wz_ref, wn_ref, xr_ref, xz_ref, xn_ref, b_ref, *out_refs,
                bk: int, dtype, keep: bool):
    """Program (i, j): rows i·bB.., hidden units j·bH... h_ref: [bB, H] f32 (the whole row),
    w*_ref: [H, bH] (this tile's columns of each gate), x*_ref: [bB, bH] input projections of
    this step, b_ref: [bH]. Writes h' (and, with ``keep``, r, z, n, a) for the tile."""
    h_dim = h_ref.shape[1]
    bh = wr_ref.shape[1]
    j = pl.program_id(1)
    acc_r = jnp.zeros((h_ref.shape[0], bh), jnp.float32)
    acc_z = jnp.zeros_like(acc_r)
    acc_n = jnp.zeros_like(acc_r)
    for k in range(h_dim // bk):
        hk = h_ref[:, pl.ds(k * bk, bk)].astype(dtype)
        acc_r += jnp.dot(hk, wr_ref[pl.ds(k * bk, bk), :], preferred_element_type=jnp.float32)
        acc_z += jnp.dot(hk, wz_ref[pl.ds(k * bk, bk), :], preferred_element_type=jnp.float32)
        acc_n += jnp.dot(hk, wn_ref[pl.ds(k * bk, bk), :], preferred_element_type=jnp.float32)
    r = _sigmoid(xr_ref[...] + acc_r)
    z = _sigmoid(xz_ref[...] + acc_z)
    a = acc_n + b_ref[...][None, :]
    n = jnp.tanh(xn_ref[...] + r * a)
    h_tile = h_ref[:, pl.ds(j * bh, bh)]
    out_refs[0][...] = (1.0 - z) * n + z * h_tile
    if keep:
        out_refs[1][...] = r
        out_refs[2][...] = z
        out_refs[3][...] = n
        out_refs[4][...] = a


def _fwd_step(h, w, xi2, b_hn, t: int, dtype, keep: bool):
    """One step. h: f32 [Bp, H]; w: [H, 3H] in ``dtype``; xi2: f32 [Bp, C·3H] (the input
    projections, step-major then gate); b_hn: [H]. Returns h' (and r, z, n, a with keep)."""
    bp, h_dim = h.shape
    bh = _blocks(h_dim)
    nh = h_dim // bh
    grid = (bp // ROW_BLOCK, nh)
    row = pl.BlockSpec((ROW_BLOCK, h_dim), lambda i, j: (i, 0))
    w_spec = [pl.BlockSpec((h_dim, bh), (lambda g: lambda i, j: (0, g * nh + j))(g)) for g in range(3)]
    x_spec = [pl.BlockSpec((ROW_BLOCK, bh), (lambda g: lambda i, j: (i, (3 * t + g) * nh + j))(g))
              for g in range(3)]
    b_spec = pl.BlockSpec((bh,), lambda i, j: (j,))
    tile = pl.BlockSpec((ROW_BLOCK, bh), lambda i, j: (i, j))
    n_out = 5 if keep else 1
    out = pl.pallas_call(
        partial(_fwd_kernel, bk=bh, dtype=dtype, keep=keep),
        out_shape=[jax.ShapeDtypeStruct((bp, h_dim), jnp.float32)] * n_out,
        grid=grid,
        in_specs=[row, *w_spec, *x_spec, b_spec],
        out_specs=[tile] * n_out,
        interpret=_interpret(),
        compiler_params=_compiler_params(),
        name="gru_fwd_step",
    )(h, w, w, w, xi2, xi2, xi2, b_hn)
    return out


# ---- backward step -----------------------------------------------------------------------------
def _bwd_kernel(g_ref, go_ref, hp_ref, r_ref, z_ref, n_ref, a_ref, wr_ref, wz_ref, wn_ref,
                gnew_ref, dr_ref, dz_ref, da_ref, dn_ref, *, bk: int, dtype):
    """Program (i, j). g_ref, hp_ref, r/z/n/a_ref: [bB, H] (the whole row block); go_ref:
    [bB, H] this step's output gradient; w*_ref: [H, bH], the rows of W_hᵀ of each gate for this
    column tile. g' = g·z + [d_r, d_z, d_a]·W_hᵀ for the tile; the programs of column 0 also
    write the row block's d_r, d_z, d_a, d_n."""
    h_dim = g_ref.shape[1]
    bh = wr_ref.shape[1]
    j = pl.program_id(1)
    acc = jnp.zeros((g_ref.shape[0], bh), jnp.float32)
    for k in range(h_dim // bk):
        s = pl.ds(k * bk, bk)
        g = g_ref[:, s] + go_ref[:, s]
        z = z_ref[:, s]
        n = n_ref[:, s]
        r = r_ref[:, s]
        d_n = g * (1.0 - z) * (1.0 - n * n)
        d_z = g * (hp_ref[:, s] - n) * z * (1.0 - z)
        d_r = d_n * a_ref[:, s] * r * (1.0 - r)
        d_a = d_n * r
        acc += jnp.dot(d_r.astype(dtype), wr_ref[s, :], preferred_element_type=jnp.float32)
        acc += jnp.dot(d_z.astype(dtype), wz_ref[s, :], preferred_element_type=jnp.float32)
        acc += jnp.dot(d_a.astype(dtype), wn_ref[s, :], preferred_element_type=jnp.float32)

        @pl.when(j == 0)
        def _():
            dr_ref[:, s] = d_r
            dz_ref[:, s] = d_z
            da_ref[:, s] = d_a
            dn_ref[:, s] = d_n

    c = pl.ds(j * bh, bh)
    gnew_ref[...] = (g_ref[:, c] + go_ref[:, c]) * z_ref[:, c] + acc


def _bwd_step(g, go2, t: int, saved, w_t):
    """One backward step. g: f32 [Bp, H] carry gradient; go2: f32 [Bp, C·H] the output
    gradients (step-major); saved: (h_prev, r, z, n, a) of step t; w_t: [3H, H] = W_hᵀ in the
    matmul dtype. Returns g', d_r, d_z, d_a, d_n."""
    bp, h_dim = g.shape
    bh = _blocks(h_dim)
    nh = h_dim // bh
    row = pl.BlockSpec((ROW_BLOCK, h_dim), lambda i, j: (i, 0))
    go_spec = pl.BlockSpec((ROW_BLOCK, h_dim), lambda i, j: (i, t))
    w_spec = [pl.BlockSpec((h_dim, bh), (lambda gi: lambda i, j: (gi, j))(gi)) for gi in range(3)]
    tile = pl.BlockSpec((ROW_BLOCK, bh), lambda i, j: (i, j))
    f32 = jax.ShapeDtypeStruct((bp, h_dim), jnp.float32)
    return pl.pallas_call(
        partial(_bwd_kernel, bk=bh, dtype=w_t.dtype),
        out_shape=[f32] * 5,
        grid=(bp // ROW_BLOCK, nh),
        in_specs=[row, go_spec, row, row, row, row, row, *w_spec],
        out_specs=[tile, row, row, row, row],
        interpret=_interpret(),
        compiler_params=_compiler_params(),
        name="gru_bwd_step",
    )(g, go2, *saved, w_t, w_t, w_t)


# ---- the recurrence ----------------------------------------------------------------------------
def _pad_rows(x, bp):
    return x if x.shape[0] == bp else jnp.pad(x, [(0, bp - x.shape[0])] + [(0, 0)] * (x.ndim - 1))


def _forward(xi, w_h, b_hn, dtype, keep: bool):
    b, c, three_h = xi.shape
    h_dim = three_h // 3
    bp = -(-b // ROW_BLOCK) * ROW_BLOCK
    xi2 = _pad_rows(xi.astype(jnp.float32), bp).reshape(bp, c * three_h)
    w, b32 = w_h.astype(dtype), b_hn.astype(jnp.float32)
    h = jnp.zeros((bp, h_dim), jnp.float32)
    outs, saved = [], []
    for t in range(c):
        res = _fwd_step(h, w, xi2, b32, t, dtype, keep)
        if keep:
            saved.append((h, *res[1:]))
        h = res[0]
        outs.append(h)
    return jnp.stack(outs, axis=1)[:b], saved


@partial(jax.custom_vjp, nondiff_argnums=(3,))
def gru_recurrence_pallas(xi: jax.Array, w_h: jax.Array, b_hn: jax.Array, dtype) -> jax.Array:
    """As ``networks.gru_recurrence`` (xi: f32 [B, C, 3H], w_h: f32 [H, 3H], b_hn: f32 [H] →
    f32 [B, C, H]), one Pallas kernel per step each way."""
    return _forward(xi, w_h, b_hn, dtype, keep=False)[0]


def _vjp_fwd(xi, w_h, b_hn, dtype):
    out, saved = _forward(xi, w_h, b_hn, dtype, keep=True)
    return out, (saved, w_h, xi.shape[0])


def _vjp_bwd(dtype, res, g_out):
    saved, w_h, b = res
    bp, h_dim = saved[0][0].shape
    c = len(saved)
    w_t = w_h.astype(dtype).T  # [3H, H]
    go2 = _pad_rows(g_out.astype(jnp.float32), bp).reshape(bp, c * h_dim)
    g = jnp.zeros((bp, h_dim), jnp.float32)
    d_hh, d_ns = [], []
    for t in reversed(range(c)):
        g, d_r, d_z, d_a, d_n = _bwd_step(g, go2, t, saved[t], w_t)
        d_hh.append(jnp.concatenate([d_r, d_z, d_a], -1))
        d_ns.append(d_n)
    from ac3_jax.networks import gru_param_grads  # networks imports this module lazily

    return gru_param_grads(jnp.stack([s[0] for s in saved], axis=1)[:b],
                           jnp.stack(d_hh[::-1], axis=1)[:b], jnp.stack(d_ns[::-1], axis=1)[:b], dtype)


gru_recurrence_pallas.defvjp(_vjp_fwd, _vjp_bwd)
