"""Temporal ensembling of action chunks (ACT) as a C-slot ring buffer per env, vectorised over B.

Acting loop (per control step, all B envs at once)::

    ens = ensemble.reset(ens, obs_step == 0)       # clear envs that start a new episode
    chunk = actor(obs) + noise                      # f32[B, C, A]
    ens, action = ensemble.act(ens, chunk, "ensemble")

``ensemble``: every step the new chunk is pushed; the executed action is the weighted mean of the
predictions for the current step from every stored chunk (a chunk pushed j steps ago contributes
its element j, j < C), weights ``w_i = exp(-weight * i)`` with ``i = 0`` for the OLDEST prediction
(as ACT's ``exp_weights``; oldest weighted most for weight > 0).

``open_loop``: a chunk is adopted when none is in progress or its C actions were executed, and is
then executed action by action (Algorithm 1); chunks given in between are ignored. ``steps`` =
k in 1..C (0: C) adopts a new chunk after k actions instead, executing only each chunk's head
(``TrainConfig.open_loop_steps``, beyond the paper).
:func:`needs_new_chunk` says which envs will adopt on the next call.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

MODES = ("ensemble", "open_loop")


@struct.dataclass
class EnsembleState:
    """chunks: f32[B, C(slot), C(step), A] the last C pushed chunks; age: int32[B, C] steps since
    each slot was pushed (0 = this step); valid: bool[B, C]; slot: int32[B] next slot to write.
    Open loop: ol_chunk f32[B, C, A] adopted chunk; ol_step int32[B] actions executed from it;
    ol_active bool[B] a chunk is adopted."""

    chunks: jax.Array
    age: jax.Array
    valid: jax.Array
    slot: jax.Array
    ol_chunk: jax.Array
    ol_step: jax.Array
    ol_active: jax.Array

    @property
    def chunk_len(self) -> int:
        return self.chunks.shape[1]


def init(num_envs: int, chunk_len: int, action_size: int) -> EnsembleState:
    """Empty state for B envs, chunk length C, action size A."""
    B, C, A = int(num_envs), int(chunk_len), int(action_size)
    return EnsembleState(
        chunks=jnp.zeros((B, C, C, A), jnp.float32),
        age=jnp.zeros((B, C), jnp.int32),
        valid=jnp.zeros((B, C), bool),
        slot=jnp.zeros((B,), jnp.int32),
        ol_chunk=jnp.zeros((B, C, A), jnp.float32),
        ol_step=jnp.zeros((B,), jnp.int32),
        ol_active=jnp.zeros((B,), bool),
    )


def reset(state: EnsembleState, mask: jax.Array) -> EnsembleState:
    """Clear envs where ``mask`` (bool[B], e.g. episode step == 0)."""
    m = jnp.asarray(mask, bool)
    return state.replace(
        age=jnp.where(m[:, None], 0, state.age),
        valid=jnp.where(m[:, None], False, state.valid),
        slot=jnp.where(m, 0, state.slot),
        ol_step=jnp.where(m, 0, state.ol_step),
        ol_active=jnp.where(m, False, state.ol_active),
    )


def _steps(state: EnsembleState, steps: int) -> int:
    C = state.chunk_len
    if not (isinstance(steps, int) and 0 <= steps <= C):
        raise ValueError(f"open_loop_steps={steps!r}; allowed: an integer in 0..{C} (0: the chunk length)")
    return steps or C


def needs_new_chunk(state: EnsembleState, steps: int = 0) -> jax.Array:
    """bool[B]: open-loop envs that adopt the chunk given to the next ``act`` call (after
    ``steps`` actions of the current one; 0: all C)."""
    return jnp.logical_or(~state.ol_active, state.ol_step >= _steps(state, steps))


def act(
    state: EnsembleState,
    chunk: jax.Array,
    mode: str = "ensemble",
    weight: float | jax.Array = 0.01,
    steps: int = 0,
) -> tuple[EnsembleState, jax.Array]:
    """Push ``chunk`` (f32[B, C, A]) and return (state, action f32[B, A]). ``mode`` and
    ``steps`` (open loop: actions executed per chunk, 0 = C) are static."""
    if mode not in MODES:
        raise ValueError(f"ensemble mode must be one of {MODES}, got {mode!r}")
    chunk = jnp.asarray(chunk, jnp.float32)
    B, C, _ = chunk.shape
    if mode == "open_loop":
        adopt = needs_new_chunk(state, steps)
        ol_chunk = jnp.where(adopt[:, None, None], chunk, state.ol_chunk)
        ol_step = jnp.where(adopt, 0, state.ol_step)
        action = jnp.take_along_axis(ol_chunk, ol_step[:, None, None], axis=1)[:, 0]
        new = state.replace(
            ol_chunk=ol_chunk, ol_step=ol_step + 1, ol_active=jnp.ones_like(state.ol_active)
        )
        return new, action

    # ensemble: age the stored chunks, expire those with no prediction left, push the new one
    age = jnp.where(state.valid, state.age + 1, state.age)
    valid = state.valid & (age < C)
    envs = jnp.arange(B)
    chunks = state.chunks.at[envs, state.slot].set(chunk)
    age = age.at[envs, state.slot].set(0)
    valid = valid.at[envs, state.slot].set(True)
    slot = jnp.mod(state.slot + 1, C)

    idx = jnp.clip(age, 0, C - 1)[:, :, None, None]  # [B, C, 1, 1]
    pred = jnp.take_along_axis(chunks, idx, axis=2)[:, :, 0]  # [B, C(slot), A]
    # rank from the oldest valid prediction: i = #valid chunks strictly older
    older = valid[:, None, :] & (age[:, None, :] > age[:, :, None])  # [B, s, s']
    rank = jnp.sum(older, axis=-1).astype(jnp.float32)
    w = jnp.where(valid, jnp.exp(-jnp.asarray(weight, jnp.float32) * rank), 0.0)
    action = jnp.sum(w[..., None] * pred, axis=1) / jnp.sum(w, axis=1, keepdims=True)
    new = state.replace(chunks=chunks, age=age, valid=valid, slot=slot)
    return new, action
