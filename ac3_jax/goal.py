"""Goal-network pre-training on the demos (triplet loss) and the frozen demo-latent bank.

Paper: positives within ±5 steps of the query in the same demo; negatives ≥ 0.1·L steps away in
the same demo or from other demos; 5 negatives per positive; the sampling is redrawn 5 times and
each draw trained for 5 epochs (25 epochs), AdamW lr 1e-5, margin m = 0.5. Afterwards G is frozen
and G(s_d) of every demo state is stored (the bank); online, d(s) = min_d ‖G(s) − G(s_d)‖².
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ac3_jax import losses, triplets
from ac3_jax.config import RewardConfig

Obs = dict[str, jax.Array]


def gather_states(demo_obs: Obs, idx: jax.Array) -> Obs:
    """demo_obs: dict [D, T, ...]; idx int32 [M, 2] of (demo, step) → dict [M, ...]."""
    return {k: v[idx[:, 0], idx[:, 1]] for k, v in demo_obs.items()}


# One program per shape: op by op, the 5 resamples of the smoke trainer's set-up took ~5 s of
# dispatch on the 2-core CPU.
_sample_triplets = jax.jit(
    triplets.sample_triplets,
    static_argnames=("num_queries_per_demo", "max_length", "pos_window", "neg_gap_frac",
                     "negs_per_pos", "other_demo_frac"))


@dataclasses.dataclass(frozen=True)
class ModuleApply:
    """``goal_apply`` for a flax module, hashed by the module's value (flax modules are
    dataclasses): trainers with equal goal nets share one program, and the jit cache keeps no
    trainer alive (a bound method as the static argument would hold its trainer)."""

    module: Any

    def __call__(self, params: Any, obs: Obs) -> jax.Array:
        return self.module.apply({"params": params}, obs)


def _identity(o: Obs) -> Obs:
    return o


# Module level, so that every call with the same shapes and settings (each seed of a vmapped
# grid, each run of a process) reuses one trace and one executable: built inside ``pretrain``,
# it was a new function per call and every seed traced, lowered and (on the CPU) compiled it
# again (2026-12-22: 50.7 / 30.2 / 30.3 s per seed on the H100). ``demo_obs`` and the
# normaliser are arguments, not closures: captured arrays would be baked into the program as
# constants (hundreds of MB for pixel demos), and a closure would make the function per call.
@functools.partial(jax.jit, static_argnames=("goal_apply", "lr", "margin", "goal_batch"))
def _epoch(p, opt_state, trip, key, demo_obs, normalize, *, goal_apply, lr, margin, goal_batch):
    """One epoch over the triplets ``trip`` in shuffled minibatches; ``normalize`` is a pytree
    callable (``agent.ObsNorm``) or None (identity)."""
    norm = _identity if normalize is None else normalize
    tx = optax.adamw(lr)
    q_idx, p_idx, n_idx = trip
    m = q_idx.shape[0]
    nb = max(m // goal_batch, 1)
    bs = min(goal_batch, m)
    perm = jax.random.permutation(key, m)[: nb * bs].reshape(nb, bs)

    def loss_fn(p, q, pos, neg):
        z = goal_apply(p, norm(q)), goal_apply(p, norm(pos)), goal_apply(p, norm(neg))
        return losses.triplet_loss(*z, margin)

    def body(carry, ix):
        p, o = carry
        l, g = jax.value_and_grad(loss_fn)(
            p, gather_states(demo_obs, q_idx[ix]), gather_states(demo_obs, p_idx[ix]),
            gather_states(demo_obs, n_idx[ix]),
        )
        u, o = tx.update(g, o, p)
        return (optax.apply_updates(p, u), o), l

    (p, opt_state), ls = jax.lax.scan(body, (p, opt_state), perm)
    return p, opt_state, ls.mean()


@functools.partial(jax.jit, static_argnames=("goal_apply",))
def _bank(params, obs, normalize, *, goal_apply):
    return goal_apply(params, (_identity if normalize is None else normalize)(obs))


def pretrain(
    goal_apply: Callable[[Any, Obs], jax.Array],
    params: Any,
    demo_obs: Obs,
    lengths: np.ndarray,
    cfg: RewardConfig,
    key: jax.Array,
    normalize: Callable[[Obs], Obs] | None = None,
) -> tuple[Any, list[float]]:
    """Trains G on triplets of demo states. ``demo_obs`` holds each demo's states 0..L (the
    terminal one included); ``lengths`` [D] the number of actions L per demo. ``goal_apply``
    must be hashable and equal across calls (``ModuleApply``, a module-level function) for the
    epoch's program to be reused; ``normalize`` a pytree callable or None.
    Returns the trained params and the mean loss of each epoch."""
    opt_state = optax.adamw(cfg.goal_lr).init(params)
    state_lengths = jnp.asarray(lengths, jnp.int32) + 1  # states per demo
    max_length = int(np.max(lengths)) + 1
    static = dict(goal_apply=goal_apply, lr=cfg.goal_lr, margin=cfg.margin, goal_batch=cfg.goal_batch)
    history = []
    for _ in range(cfg.goal_resamples):
        key, k_trip = jax.random.split(key)
        trip = _sample_triplets(
            k_trip, state_lengths, max_length=max_length, pos_window=cfg.pos_window,
            neg_gap_frac=cfg.neg_gap_frac, negs_per_pos=cfg.negs_per_pos,
        )
        for _ in range(cfg.goal_epochs):
            key, k_ep = jax.random.split(key)
            params, opt_state, l = _epoch(params, opt_state, trip, k_ep, demo_obs, normalize, **static)
            history.append(float(l))
    return params, history


def latent_bank(
    goal_apply: Callable[[Any, Obs], jax.Array],
    params: Any,
    demo_obs: Obs,
    lengths: np.ndarray,
    normalize: Callable[[Obs], Obs] | None = None,
) -> jax.Array:
    """G(s_d) for every demo state 0..L of every demo: f32 [Σ(L+1), goal_dim]."""
    idx = np.concatenate(
        [np.stack([np.full(l + 1, d), np.arange(l + 1)], 1) for d, l in enumerate(lengths)]
    ).astype(np.int32)
    return _bank(params, gather_states(demo_obs, idx), normalize, goal_apply=goal_apply)
