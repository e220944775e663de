"""Triplet sampling for goal-network pre-training on demonstrations (pure JAX, static shapes).

Paper: positives are states within ±5 steps of the query s_q in the same demo; negatives are
states of the same demo at least 0.1·L steps away, and states of other demos; 5 negatives per
positive, "50 triplets per query".

What "50 triplets per query" becomes here (defaults ``pos_window=5, negs_per_pos=5``):
each query gets ``P = 2 * pos_window = 10`` positive slots and each positive ``negs_per_pos = 5``
negatives, so ``P * negs_per_pos = 50`` triplets per query.

* Positives: the available positives of query q in a demo of length L are the steps p with
  ``1 <= |p - q| <= pos_window`` and ``0 <= p <= L - 1`` (never q itself). Slot j < count takes
  the j-th available positive in increasing order (so away from the demo ends the 10 slots are
  exactly q-5..q-1, q+1..q+5); near an end, the remaining slots are drawn uniformly (with
  replacement) from the available ones. A demo with L = 1 has none: p = q (degenerate).
* Negatives: each is an other-demo negative with probability ``other_demo_frac`` (only when
  D > 1; always when the same-demo set is empty), else a same-demo one. Same-demo: uniform over
  steps n with ``|n - q| >= g``, ``g = max(1, ceil(neg_gap_frac * L))`` (ceil taken with a 1e-4
  tolerance so 0.1·30 = 3), non-empty for L >= 2. Other-demo: a uniformly chosen different demo
  d' != d, then a uniform step in [0, L_{d'} - 1].
* Queries: ``num_queries_per_demo = Q``: Q uniform steps in [0, L_d - 1] per demo. ``None``: all
  states — ``max_length`` query slots per demo, slot s takes step ``s mod L_d`` (every state of
  every demo at least once; shorter demos cycle).

Output rows are ordered [demo, query, positive, negative] (flattened), M = D * Q * P * negs_per_pos.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def _uniform_index(key: jax.Array, count: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """int32 uniform in [0, count - 1] (0 where count <= 0); count broadcast to shape."""
    u = jax.random.uniform(key, shape)
    c = jnp.maximum(count, 1)
    return jnp.clip(jnp.floor(u * c).astype(jnp.int32), 0, c - 1)


def sample_triplets(
    key: jax.Array,
    lengths: jax.Array,
    num_queries_per_demo: int | None = None,
    *,
    max_length: int | None = None,
    pos_window: int = 5,
    neg_gap_frac: float = 0.1,
    negs_per_pos: int = 5,
    other_demo_frac: float = 0.5,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Sample (query, positive, negative) triplets as (demo, step) pairs.

    lengths: int32[D] demo lengths in states (valid steps 0..L_d-1). All other arguments are
    static; ``max_length`` is needed (static) when ``num_queries_per_demo`` is None under jit
    (outside jit it defaults to ``max(lengths)``).
    Returns (q_idx, p_idx, n_idx), each int32[M, 2] with columns (demo, step),
    M = D * Q * (2 * pos_window) * negs_per_pos.
    """
    lengths = jnp.asarray(lengths, jnp.int32)
    D = lengths.shape[0]
    P = 2 * int(pos_window)
    K = int(negs_per_pos)
    if P < 1 or K < 1:
        raise ValueError("pos_window and negs_per_pos must be >= 1")
    k_q, k_p, k_src, k_same, k_od, k_os = jax.random.split(key, 6)

    # ---- queries [D, Q]
    if num_queries_per_demo is None:
        if max_length is None:
            max_length = int(jnp.max(lengths))  # fails under jit: pass max_length there
        Q = int(max_length)
        q = jnp.mod(jnp.arange(Q)[None, :], jnp.maximum(lengths, 1)[:, None])
    else:
        Q = int(num_queries_per_demo)
        q = _uniform_index(k_q, lengths[:, None], (D, Q))
    L = jnp.broadcast_to(lengths[:, None], (D, Q))
    demo = jnp.broadcast_to(jnp.arange(D)[:, None], (D, Q))

    # ---- positives [D, Q, P]
    w = int(pos_window)
    lo = jnp.maximum(q - w, 0)
    hi = jnp.minimum(q + w, L - 1)
    left = q - lo  # available before q
    count = left + jnp.maximum(hi - q, 0)
    j = jnp.arange(P)[None, None, :]
    rnd = _uniform_index(k_p, count[..., None], (D, Q, P))
    u = jnp.where(j < count[..., None], j, rnd)
    pos = jnp.where(u < left[..., None], lo[..., None] + u, q[..., None] + 1 + (u - left[..., None]))
    pos = jnp.where(count[..., None] > 0, pos, q[..., None])

    # ---- negatives [D, Q, P, K]
    shape = (D, Q, P, K)
    qn = jnp.broadcast_to(q[..., None, None], shape)
    Ln = jnp.broadcast_to(L[..., None, None], shape)
    dn = jnp.broadcast_to(demo[..., None, None], shape)
    g = jnp.maximum(jnp.ceil(Ln.astype(jnp.float32) * neg_gap_frac - 1e-4).astype(jnp.int32), 1)
    cl = jnp.maximum(qn - g + 1, 0)  # steps 0..q-g
    cr = jnp.maximum(Ln - qn - g, 0)  # steps q+g..L-1
    us = _uniform_index(k_same, cl + cr, shape)
    same_step = jnp.where(us < cl, us, qn + g + (us - cl))
    same_step = jnp.where(cl + cr > 0, same_step, qn)  # degenerate L = 1 (and D = 1)
    if D > 1:
        other = (jax.random.uniform(k_src, shape) < other_demo_frac) | (cl + cr <= 0)
        od = jnp.mod(dn + 1 + _uniform_index(k_od, jnp.full(shape, D - 1), shape), D)
        os_ = _uniform_index(k_os, lengths[od], shape)
        n_demo = jnp.where(other, od, dn)
        n_step = jnp.where(other, os_, same_step)
    else:
        n_demo, n_step = dn, same_step

    def pairs(d: jax.Array, s: jax.Array) -> jax.Array:
        d = jnp.broadcast_to(d, shape).reshape(-1)
        s = jnp.broadcast_to(s, shape).reshape(-1)
        return jnp.stack([d, s], axis=1).astype(jnp.int32)

    q_idx = pairs(demo[..., None, None], q[..., None, None])
    p_idx = pairs(demo[..., None, None], pos[..., None])
    n_idx = pairs(n_demo, n_step)
    return q_idx, p_idx, n_idx


def triplets_per_query(pos_window: int = 5, negs_per_pos: int = 5) -> int:
    """Number of triplets per query: (2 * pos_window) * negs_per_pos (= 50 by default)."""
    return 2 * int(pos_window) * int(negs_per_pos)


def gap(length: int, neg_gap_frac: float = 0.1) -> int:
    """Minimum same-demo negative distance g = max(1, ceil(neg_gap_frac * L)) (host helper)."""
    return max(1, math.ceil(length * neg_gap_frac - 1e-4))
