"""On-device replay: a time-major ring buffer ``[T, B]`` with chunk / n-step window gathering.

Row convention
--------------
Rollouts come from a ``BatchEnv`` with *delayed* auto-reset. Every collect step appends one row per
env (all ``B`` envs at once); row ``t`` holds

* ``obs_t``        the observation the action was chosen from,
* ``action_t``     the executed action,
* ``reward_t``     the task reward of transition ``t`` (``obs_t -> obs_{t+1}``),
* ``intrinsic_t``  an anchor reward the trainer computed for ``obs_t`` (combined in ``targets``),
* ``terminated_t`` / ``truncated_t``: transition ``t`` ended the episode ("done row"),
* ``last_t``       ``obs_t`` is the terminal observation of an episode; the env is reset on the
  next call, so ``action_t`` is invalid: a ``last`` row is never a sample start nor part of a chunk,
* ``step_t``       the episode step of ``obs_t`` (0 right after a reset),
* ``episode_t``    an int32 episode id.

An episode of ``L`` transitions therefore occupies ``L + 1`` consecutive rows of one env column:
``L`` action rows (the last one is the done row) followed by one ``last`` row.

Episode ids and the success table
---------------------------------
``success_table`` has ``S = T * B`` slots indexed by ``episode % S``. The trainer assigns ids (e.g. a
global counter incremented for every new episode); they may wrap, but must be distinct modulo ``S``
among the episodes that still have rows in the buffer (true for a global counter whenever episodes
are shorter than ``T`` rows). A row with ``step == 0`` clears its slot when added; ``mark_success``
sets it when an episode ends in success, which relabels every stored transition of that episode.

Sampling
--------
A start is drawn from ``valid_starts(storage, max(C, n_max))`` (see its docstring for the exact
rule) times optional non-negative weights, exactly (cumsum + searchsorted over the flattened
``[T*B]`` array). Gathered windows never read past the episode's terminal row, never read an overwritten
row, and frame stacks are gathered by index (frames are stored once).

Everything is pure and jittable. ``batch_size``, ``chunk_len``, ``n_max``, ``frame_stack`` and the
fractions are static: close over them (``functools.partial``) or mark them static. ``frame_stack``
may be a dict (close over it) or a tuple of ``(key, F)`` pairs (hashable, usable as a static arg).

The n-step horizon ``nstep`` (n) is a Python int or a traced int32 scalar. The n-step arrays of a
``Batch`` have the static length ``n_max`` (default: ``nstep`` when it is an int, else
``chunk_len``) and are masked to window steps k < n, so configs that differ only in n
(1 <= n <= n_max) can share one compiled, vmapped program; with an int n and the default n_max
the shapes are n as before.
"""

from __future__ import annotations

from typing import Mapping, Sequence, Union

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

Obs = dict[str, jax.Array]
FrameStack = Union[Mapping[str, int], Sequence[tuple[str, int]], None]
NStep = Union[int, jax.Array]  # n: a Python int or a (traced) int32 scalar


# ------------------------------------------------------------------------------------------------
# Pytrees
# ------------------------------------------------------------------------------------------------
@struct.dataclass
class Row:
    """One collect step for all ``B`` envs (the :class:`Storage` fields without the leading T).

    obs: dict of [B, ...]; action: f32[B, A]; reward, intrinsic: f32[B];
    terminated, truncated, last: bool[B]; step, episode: int32[B].
    """

    obs: Obs
    action: jax.Array
    reward: jax.Array
    intrinsic: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    last: jax.Array
    step: jax.Array
    episode: jax.Array


@struct.dataclass
class Storage:
    """Time-major ring buffer. Physical row of logical row ``t`` is ``t % T``.

    obs: dict of [T, B, ...] (dtypes as in the spec; uint8 pixels stay uint8)
    action: f32[T, B, A]; reward, intrinsic: f32[T, B]
    terminated, truncated, last: bool[T, B]; step, episode: int32[T, B]
    ptr: int32[] logical rows written so far (per env column)
    success_table: bool[S], S = T * B, indexed by ``episode % S``
    """

    obs: Obs
    action: jax.Array
    reward: jax.Array
    intrinsic: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    last: jax.Array
    step: jax.Array
    episode: jax.Array
    ptr: jax.Array
    success_table: jax.Array

    @property
    def capacity(self) -> int:
        """T (static)."""
        return self.reward.shape[0]

    @property
    def num_envs(self) -> int:
        """B (static)."""
        return self.reward.shape[1]


@struct.dataclass
class Batch:
    """A sampled batch of N chunk / n-step windows (C = chunk length, n = n-step, F = frames;
    the window arrays have the static length n_max >= n, n_max = n unless n is traced).

    obs: dict of [N, ...] or [N, F, ...] for frame-stacked keys (frames t-F+1..t, oldest first)
    actions: f32[N, C, A] executed chunk a_t..a_{t+C-1}, padded with the episode's last action
    chunk_valid: bool[N, C] True for the chunk steps inside the episode (j <= the offset of its
      last action row), False for the padding (``agent.bc_past_end = 'mask'`` reads it)
    rewards, intrinsic: f32[N, n_max] rows t..t+n_max-1; 0 where mask is 0
    terminated: bool[N, n_max] False where mask is 0
    mask: f32[N, n_max] 1 for window steps k <= k_end (first k with terminated|truncated, else
      n-1), so 0 for every k >= n
    next_obs: dict like ``obs``, the observation at row t + n_eff (terminal obs if the episode
      ended inside the window)
    n_eff: int32[N] min(n, k_end + 1); bootstrap: bool[N] False iff terminated inside the window
    success: bool[N] success_table lookup of episode_t (at sampling time); step: int32[N] step_t
    valid: bool[N] the sample came from a positive-weight valid start (False: ignore the values)
    index: int32[N, 2] physical (row, env) of the start in its source storage
    source: int32[N] 0 = first/online storage, 1 = demo storage (set by ``sample_mixed``)
    """

    obs: Obs
    actions: jax.Array
    chunk_valid: jax.Array
    rewards: jax.Array
    intrinsic: jax.Array
    terminated: jax.Array
    mask: jax.Array
    next_obs: Obs
    n_eff: jax.Array
    bootstrap: jax.Array
    success: jax.Array
    step: jax.Array
    valid: jax.Array
    index: jax.Array
    source: jax.Array


# ------------------------------------------------------------------------------------------------
# Construction and writing
# ------------------------------------------------------------------------------------------------
def init_storage(
    obs_spec: Mapping[str, jax.ShapeDtypeStruct],
    action_size: int,
    capacity_rows: int,
    num_envs: int,
) -> Storage:
    """Empty storage of ``capacity_rows`` (T) rows for ``num_envs`` (B) env columns.

    ``obs_spec`` gives one env's observation (no batch axis), e.g. ``Env.observation_spec()``.
    """
    T, B = int(capacity_rows), int(num_envs)
    if T < 2 or B < 1:
        raise ValueError(f"need capacity_rows >= 2 and num_envs >= 1, got {T}, {B}")
    obs = {k: jnp.zeros((T, B, *s.shape), s.dtype) for k, s in obs_spec.items()}
    return Storage(
        obs=obs,
        action=jnp.zeros((T, B, int(action_size)), jnp.float32),
        reward=jnp.zeros((T, B), jnp.float32),
        intrinsic=jnp.zeros((T, B), jnp.float32),
        terminated=jnp.zeros((T, B), bool),
        truncated=jnp.zeros((T, B), bool),
        # Unwritten rows count as `last` (never a start); valid_starts also bounds by ptr.
        last=jnp.ones((T, B), bool),
        step=jnp.zeros((T, B), jnp.int32),
        episode=jnp.zeros((T, B), jnp.int32),
        ptr=jnp.zeros((), jnp.int32),
        success_table=jnp.zeros((T * B,), bool),
    )


def add(storage: Storage, row: Row) -> Storage:
    """Write ``row`` (leaves [B, ...]) at physical row ``ptr % T``; ``ptr += 1``.

    Envs whose row has ``step == 0`` (a new episode) clear ``success_table[episode % S]``.
    Jit with ``donate_argnums=0`` for an in-place update.
    """
    T = storage.capacity
    S = storage.success_table.shape[0]
    p = storage.ptr % T

    def put(buf: jax.Array, x: jax.Array) -> jax.Array:
        return jax.lax.dynamic_update_index_in_dim(buf, jnp.asarray(x, buf.dtype), p, axis=0)

    new_ep = jnp.asarray(row.step) == 0
    slot = jnp.where(new_ep, jnp.asarray(row.episode, jnp.int32) % S, S)  # S = dropped
    table = storage.success_table.at[slot].set(False, mode="drop")
    return storage.replace(
        obs={k: put(storage.obs[k], row.obs[k]) for k in storage.obs},
        action=put(storage.action, row.action),
        reward=put(storage.reward, row.reward),
        intrinsic=put(storage.intrinsic, row.intrinsic),
        terminated=put(storage.terminated, row.terminated),
        truncated=put(storage.truncated, row.truncated),
        last=put(storage.last, row.last),
        step=put(storage.step, row.step),
        episode=put(storage.episode, row.episode),
        ptr=storage.ptr + 1,
        success_table=table,
    )


def mark_success(
    storage: Storage, episode_ids: jax.Array, done: jax.Array, success: jax.Array
) -> Storage:
    """Set ``success_table[id % S] = True`` where ``done & success`` (all int32/bool [B]).

    Call it with the ``EpisodeInfo`` of the env step that ended the episode (its terminal row is
    added on the next collect step; that does not clear the flag since its step is not 0).
    """
    S = storage.success_table.shape[0]
    hit = jnp.logical_and(done, success)
    slot = jnp.where(hit, jnp.asarray(episode_ids, jnp.int32) % S, S)
    return storage.replace(success_table=storage.success_table.at[slot].set(True, mode="drop"))


def from_demos(
    obs: Mapping[str, jax.Array],
    actions: jax.Array,
    rewards: jax.Array,
    lengths: jax.Array,
    terminated: jax.Array,
    intrinsic: jax.Array | None = None,
) -> Storage:
    """Time-major storage (T = L_max + 1, B = D) of D demos in the replay row convention.

    obs: dict of [D, L_max+1, ...]; actions: f32[D, L_max, A]; rewards: f32[D, L_max];
    lengths: int32[D] (L_d transitions, 1 <= L_d <= L_max); terminated: bool[D] (else the demo
    ended by truncation); intrinsic: optional f32[D, L_max+1] per observation row (default 0).

    Rows 0..L-1 are action rows (the done flag on row L-1), row L holds the terminal observation
    with ``last=True``, rows past L are padding (``last=True``, zero action/reward, never sampled).
    ``step = row index``, ``episode = demo index``, every slot of the success table is True,
    ``ptr = T`` (the buffer is exactly full, nothing overwritten).
    """
    actions = jnp.asarray(actions, jnp.float32)
    D, L_max, A = actions.shape
    T = L_max + 1
    lengths = jnp.asarray(lengths, jnp.int32)
    t = jnp.arange(T, dtype=jnp.int32)[:, None]  # [T, 1]
    L = lengths[None, :]  # [1, D]
    act_row = t < L  # [T, D]
    done_row = t == L - 1
    term = jnp.asarray(terminated, bool)[None, :]
    act = jnp.concatenate([jnp.swapaxes(actions, 0, 1), jnp.zeros((1, D, A), jnp.float32)], 0)
    rew = jnp.concatenate(
        [jnp.swapaxes(jnp.asarray(rewards, jnp.float32), 0, 1), jnp.zeros((1, D), jnp.float32)], 0
    )
    if intrinsic is None:
        intr = jnp.zeros((T, D), jnp.float32)
    else:
        intr = jnp.swapaxes(jnp.asarray(intrinsic, jnp.float32), 0, 1)
    return Storage(
        obs={k: jnp.swapaxes(jnp.asarray(v), 0, 1) for k, v in obs.items()},
        action=jnp.where(act_row[..., None], act, 0.0),
        reward=jnp.where(act_row, rew, 0.0),
        intrinsic=intr,
        terminated=jnp.logical_and(done_row, term),
        truncated=jnp.logical_and(done_row, ~term),
        last=~act_row,
        step=jnp.broadcast_to(t, (T, D)).astype(jnp.int32),
        episode=jnp.broadcast_to(jnp.arange(D, dtype=jnp.int32)[None, :], (T, D)),
        ptr=jnp.asarray(T, jnp.int32),
        success_table=jnp.ones((T * D,), bool),
    )


# ------------------------------------------------------------------------------------------------
# Index helpers
# ------------------------------------------------------------------------------------------------
def _base(storage: Storage) -> jax.Array:
    """Logical index of physical row 0's lowest candidate: ``ptr - T`` (may be negative)."""
    return storage.ptr - storage.capacity


def _logical(storage: Storage, phys: jax.Array) -> jax.Array:
    """Logical index in [ptr-T, ptr-1] held by physical row ``phys`` (negative = unwritten)."""
    base = _base(storage)
    return base + jnp.mod(phys - base, storage.capacity)


def _oldest_live(storage: Storage) -> jax.Array:
    """Logical index of the oldest row still stored: max(0, ptr - T)."""
    return jnp.maximum(storage.ptr - storage.capacity, 0)


def valid_starts(storage: Storage, chunk_len: int) -> jax.Array:
    """bool[T, B]: physical rows that are valid sample starts for a window of ``chunk_len`` (W).

    Rule. Let t be the row's logical index, ``lo = max(0, ptr - T)`` and ``hi = ptr - 1`` the
    oldest and newest stored rows. A window needs rows t..min(t + W, e) where e is the episode's
    terminal (``last``) row: chunk actions are padded past e - 1 and the n-step window stops at e.
    The start is valid iff

        t >= lo  and  not last[t]  and  ( t + W <= hi  or  last[t + j] for some 1 <= j <= W
                                          with t + j <= hi ).

    So every row the window reads is written and none is overwritten (rows newer than a live row
    are live). For a demo storage (ptr = T) this makes every action row valid; online, only the
    newest W rows of a still-running episode are excluded. ``sample`` uses W = max(C, n_max).
    """
    T = storage.capacity
    W = int(chunk_len)
    base = _base(storage)
    order = jnp.mod(base + jnp.arange(T), T)  # rolled[i] = physical row of logical base + i
    last = jnp.take(storage.last, order, axis=0)  # [T, B] in logical order
    cs = jnp.concatenate([jnp.zeros((1, last.shape[1]), jnp.int32), jnp.cumsum(last, 0)], 0)
    i = jnp.arange(T)
    end = jnp.minimum(i + W, T - 1)  # newest written row within the window
    n_last = jnp.take(cs, end + 1, axis=0) - jnp.take(cs, jnp.minimum(i + 1, T), axis=0)
    ok = ((i + W <= T - 1)[:, None] | (n_last > 0)) & ~last & ((base + i) >= 0)[:, None]
    unroll = jnp.mod(jnp.arange(T) - base, T)  # physical p -> rolled index
    return jnp.take(ok, unroll, axis=0)


def success_weights(storage: Storage) -> jax.Array:
    """f32[T, B]: 1 where the row's episode is marked successful, else 0."""
    S = storage.success_table.shape[0]
    return storage.success_table[storage.episode % S].astype(jnp.float32)


def _normalise_frame_stack(frame_stack: FrameStack) -> dict[str, int]:
    if frame_stack is None:
        return {}
    items = frame_stack.items() if isinstance(frame_stack, Mapping) else frame_stack
    return {str(k): int(f) for k, f in items if int(f) > 1}


def _start_weights(storage: Storage, window: int, weights: jax.Array | None) -> jax.Array:
    """f32[T, B] = valid_starts * max(weights, 0)."""
    w = valid_starts(storage, window).astype(jnp.float32)
    if weights is not None:
        w = w * jnp.maximum(jnp.asarray(weights, jnp.float32), 0.0)
    return w


@struct.dataclass
class DrawTable:
    """Precomputed sampling table for flat weights w[M]: its cumsum and, per index, the next
    positive-weight index. Build once per storage state (e.g. once per training iteration: the
    storage does not change during the update scan) and draw from it many times.

    ``binary`` (weights known to be 0/1, as valid starts times success flags are): the table
    also lists the positive indices in order (``order``), and a draw is one gather,
    ``order[floor(u)]`` for u uniform in [0, #positives), instead of a binary search over the
    cumsum. That is the index the search returns for the same u (for 0/1 weights the first i
    with cs[i] > u is the (floor(u)+1)-th positive index), so samples are unchanged; the search
    is a loop of log2(M) dependent steps in every update, the gather is not."""

    w: jax.Array  # f32[M]
    cs: jax.Array  # f32[M]
    nxt: jax.Array  # int32[M]
    order: jax.Array | None = None  # int32[M]: positive indices first, in order (binary only)
    binary: bool = struct.field(pytree_node=False, default=False)


def draw_table(w: jax.Array, binary: bool = False) -> DrawTable:
    """``binary=True`` promises that every weight is 0 or 1 (not checked: a traced value)."""
    M = w.shape[0]
    ar = jnp.arange(M)
    pos = w > 0
    nxt = jax.lax.cummin(jnp.where(pos, ar, M), reverse=True)  # next positive index >= i
    last_pos = jnp.max(jnp.where(pos, ar, -1))
    nxt = jnp.where(nxt >= M, last_pos, nxt)
    order = jnp.nonzero(pos, size=M, fill_value=0)[0].astype(jnp.int32) if binary else None
    return DrawTable(w=w, cs=jnp.cumsum(w), nxt=nxt.astype(jnp.int32), order=order,
                     binary=binary)


def _draw_from(key: jax.Array, table: DrawTable, n: int) -> tuple[jax.Array, jax.Array]:
    M = table.w.shape[0]
    total = table.cs[-1]
    u = jax.random.uniform(key, (n,), jnp.float32) * total
    if table.binary:
        count = total.astype(jnp.int32)  # exact: 0/1 weights, M < 2^24
        k = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, jnp.maximum(count - 1, 0))
        idx = jnp.where(total > 0, table.order[k], 0)
    else:
        idx = jnp.clip(jnp.searchsorted(table.cs, u, side="right"), 0, M - 1)
        idx = jnp.where(total > 0, jnp.clip(table.nxt[idx], 0, M - 1), 0)
    ok = (total > 0) & (table.w[idx] > 0)
    return idx.astype(jnp.int32), ok


def _draw(key: jax.Array, w: jax.Array, n: int, binary: bool = False
          ) -> tuple[jax.Array, jax.Array]:
    """Draw n flat indices from unnormalised weights w[M] (with replacement). Returns (idx, ok).

    cumsum + searchsorted (``binary``: 0/1 weights, one gather, see :class:`DrawTable`); a
    zero-weight index is never returned (a landing on one, possible only through float
    rounding, moves to the next positive index). All-zero weights: idx 0, ok False.
    The f32 cumsum is exact for 0/1 weights while M < 2^24 (16.7M rows).
    """
    return _draw_from(key, draw_table(w, binary), n)


def _gather_obs(
    storage: Storage, t: jax.Array, b: jax.Array, step: jax.Array, fs: dict[str, int]
) -> Obs:
    """Observations at logical rows t (int32[N]) of env columns b, frame-stacked for keys in fs.

    Frame k back (k = 0..F-1) is row t - min(k, step, t - lo): clamped to the episode start and to
    the oldest live row. Output axis F is ordered oldest first.
    """
    T = storage.capacity
    lo = _oldest_live(storage)
    out = {}
    for name, buf in storage.obs.items():
        F = fs.get(name, 1)
        if F <= 1:
            out[name] = buf[jnp.mod(t, T), b]
        else:
            back = jnp.arange(F - 1, -1, -1)[None, :]  # [1, F]: F-1 .. 0
            lim = jnp.maximum(jnp.minimum(step, t - lo), 0)[:, None]
            rows = t[:, None] - jnp.minimum(back, lim)
            out[name] = buf[jnp.mod(rows, T), b[:, None]]
    return out


def window_len(chunk_len: int, nstep: NStep, n_max: int | None = None) -> int:
    """The static length of the n-step arrays: ``n_max``, by default ``nstep`` when it is a Python
    int, else ``chunk_len`` (n <= C always holds for a valid config). An int ``nstep`` must
    satisfy 1 <= nstep <= n_max; a traced one is trusted to."""
    if n_max is None:
        n_max = nstep if isinstance(nstep, (int, np.integer)) else chunk_len
    n_max = int(n_max)
    if n_max < 1:
        raise ValueError(f"n_max={n_max} must be >= 1")
    if isinstance(nstep, (int, np.integer)) and not 1 <= nstep <= n_max:
        raise ValueError(f"nstep={nstep} must satisfy 1 <= nstep <= n_max={n_max}")
    return n_max


def _gather(
    storage: Storage,
    flat: jax.Array,
    ok: jax.Array,
    chunk_len: int,
    nstep: NStep,
    fs: dict[str, int],
    source: int,
    n_max: int | None = None,
) -> Batch:
    """Build the Batch for flat physical indices ``flat`` (int32[N], = row * B + env)."""
    T, B = storage.capacity, storage.num_envs
    S = storage.success_table.shape[0]
    C, L = int(chunk_len), window_len(chunk_len, nstep, n_max)
    n = jnp.asarray(nstep, jnp.int32)
    p, b = flat // B, flat % B
    t = _logical(storage, p)
    W = max(C, L)
    offs = jnp.arange(W)[None, :]
    rows = jnp.mod(t[:, None] + offs, T)  # [N, W] physical
    bcol = b[:, None]
    done = storage.terminated[rows, bcol] | storage.truncated[rows, bcol]  # [N, W]
    any_done = jnp.any(done, axis=1)
    first = jnp.where(any_done, jnp.argmax(done, axis=1), W)  # first done offset (W: none)

    # chunk: a_{t+min(j, j_end)}; j_end = first done offset (the episode's last action row)
    j = jnp.minimum(jnp.arange(C)[None, :], first[:, None])
    actions = storage.action[jnp.mod(t[:, None] + j, T), bcol]
    chunk_valid = jnp.arange(C)[None, :] <= first[:, None]

    # n-step window over L static steps, masked to k < n and to the episode end
    k = jnp.arange(L)[None, :]
    k_end = jnp.minimum(first, n - 1)  # last in-episode window step
    mask_b = k <= k_end[:, None]
    mask = mask_b.astype(jnp.float32)
    wrows = jnp.mod(t[:, None] + jnp.minimum(k, k_end[:, None]), T)
    rewards = jnp.where(mask_b, storage.reward[wrows, bcol], 0.0)
    intrinsic = jnp.where(mask_b, storage.intrinsic[wrows, bcol], 0.0)
    terminated = mask_b & storage.terminated[wrows, bcol]
    n_eff = jnp.minimum(n, first + 1).astype(jnp.int32)
    bootstrap = ~jnp.any(terminated, axis=1)

    step = storage.step[p, b]
    episode = storage.episode[p, b]
    t_next = t + n_eff
    step_next = storage.step[jnp.mod(t_next, T), b]
    return Batch(
        obs=_gather_obs(storage, t, b, step, fs),
        actions=actions,
        chunk_valid=chunk_valid,
        rewards=rewards,
        intrinsic=intrinsic,
        terminated=terminated,
        mask=mask,
        next_obs=_gather_obs(storage, t_next, b, step_next, fs),
        n_eff=n_eff,
        bootstrap=bootstrap,
        success=storage.success_table[episode % S],
        step=step,
        valid=ok,
        index=jnp.stack([p, b], axis=1).astype(jnp.int32),
        source=jnp.full(flat.shape, source, jnp.int32),
    )


# ------------------------------------------------------------------------------------------------
# Sampling
# ------------------------------------------------------------------------------------------------
def sample(
    storage: Storage,
    key: jax.Array,
    batch_size: int,
    chunk_len: int,
    nstep: NStep,
    weights: jax.Array | None = None,
    frame_stack: FrameStack = None,
    source: int = 0,
    n_max: int | None = None,
) -> Batch:
    """Sample ``batch_size`` (N) windows with replacement, proportional to
    ``valid_starts(storage, max(C, n_max)) * weights`` (weights: optional f32[T, B], e.g.
    :func:`success_weights`). All weights zero: ``valid`` is False everywhere, values finite.

    See :class:`Batch` for the fields and :func:`window_len` for ``n_max``. ``source`` only
    fills ``Batch.source``.
    """
    fs = _normalise_frame_stack(frame_stack)
    L = window_len(chunk_len, nstep, n_max)
    w = _start_weights(storage, max(int(chunk_len), L), weights).reshape(-1)
    flat, ok = _draw(key, w, int(batch_size), binary=weights is None)
    return _gather(storage, flat, ok, chunk_len, nstep, fs, source, L)


def _select(pick_second: jax.Array, first: Batch, second: Batch) -> Batch:
    def sel(a, b):
        m = pick_second.reshape(pick_second.shape + (1,) * (a.ndim - 1))
        return jnp.where(m, b, a)

    return jax.tree.map(sel, first, second)


def _mixed_part(
    online: Storage,
    demos: Storage,
    key: jax.Array,
    n: int,
    chunk_len: int,
    nstep: NStep,
    demo_fraction: float | jax.Array | None,
    w_on: jax.Array | None,
    w_dm: jax.Array | None,
    fs: dict[str, int],
    tables: tuple[DrawTable, DrawTable] | None = None,
    n_max: int | None = None,
) -> Batch:
    k_src, k_on, k_dm = jax.random.split(key, 3)
    if tables is None:
        tables = _tables(online, demos, chunk_len, nstep, w_on, w_dm, n_max)
    t_on, t_dm = tables
    tot_on, tot_dm = t_on.cs[-1], t_dm.cs[-1]
    if demo_fraction is None:
        p_demo = tot_dm / jnp.maximum(tot_on + tot_dm, 1e-30)
    else:
        frac = jnp.asarray(demo_fraction, jnp.float32)
        p_demo = jnp.where(tot_on <= 0, 1.0, jnp.where(tot_dm <= 0, 0.0, frac))
    is_demo = jax.random.uniform(k_src, (n,)) < p_demo
    f_on, ok_on = _draw_from(k_on, t_on, n)
    f_dm, ok_dm = _draw_from(k_dm, t_dm, n)
    b_on = _gather(online, f_on, ok_on, chunk_len, nstep, fs, 0, n_max)
    b_dm = _gather(demos, f_dm, ok_dm, chunk_len, nstep, fs, 1, n_max)
    return _select(is_demo, b_on, b_dm)


def _tables(online, demos, chunk_len, nstep, w_on=None, w_dm=None, n_max=None,
            binary: tuple[bool, bool] = (False, False)) -> tuple[DrawTable, DrawTable]:
    """``binary``: per storage, whether its weights are 0/1 (None, or success_weights)."""
    W = max(int(chunk_len), window_len(chunk_len, nstep, n_max))
    return (draw_table(_start_weights(online, W, w_on).reshape(-1), binary[0] or w_on is None),
            draw_table(_start_weights(demos, W, w_dm).reshape(-1), binary[1] or w_dm is None))


@struct.dataclass
class MixedTables:
    """Sampling tables for :func:`sample_mixed`, computed once per storage state."""

    rest: tuple  # (online, demo) DrawTables of the uniform part
    succ: tuple | None  # (online, demo) DrawTables of the success-only part (merged batch)


def prepare_mixed(online: Storage, demos: Storage, chunk_len: int, nstep: NStep,
                  merged: bool = False, n_max: int | None = None) -> MixedTables:
    """Precompute the draw tables of ``sample_mixed`` (valid starts, cumsums). The update scan
    reuses them for every update of an iteration instead of rescanning the buffers each time.
    Pass the ``nstep`` / ``n_max`` that ``sample_mixed`` gets (only the window length counts)."""
    succ = None
    if merged:
        succ = _tables(online, demos, chunk_len, nstep, success_weights(online),
                       success_weights(demos), n_max, binary=(True, True))
    return MixedTables(rest=_tables(online, demos, chunk_len, nstep, n_max=n_max), succ=succ)


def sample_mixed(
    online: Storage,
    demos: Storage,
    key: jax.Array,
    batch_size: int,
    chunk_len: int,
    nstep: NStep,
    demo_fraction: float | jax.Array | None = None,
    success_only_fraction: float | None = None,
    frame_stack: FrameStack = None,
    online_weights: jax.Array | None = None,
    demo_weights: jax.Array | None = None,
    tables: MixedTables | None = None,
    n_max: int | None = None,
) -> Batch:
    """Sample N windows from an online storage and a demo storage (same obs keys and shapes).

    Source choice is per sample: demo with probability ``demo_fraction``, or, when it is None,
    ``W_demo / (W_online + W_demo)`` where W is each storage's total start weight (valid starts x
    weights), i.e. uniform over the union of both storages' valid starts. With a fixed fraction,
    a source with no valid start hands all its draws to the other one. ``None`` vs a number is a
    static choice; the number itself may be traced. ``success_only_fraction`` is static.

    Merged batch: with ``success_only_fraction = f``, the first ``round(f * N)`` samples are drawn
    with weights :func:`success_weights` on both storages (successful episodes only, demos and
    online alike, chosen with the same ``demo_fraction`` rule); the rest as above. The optional
    per-storage ``*_weights`` (f32[T, B]) apply to the rest only.

    ``Batch.source`` is 0 for online samples, 1 for demo samples; ``Batch.index`` refers to it.
    ``tables`` (from :func:`prepare_mixed` with no extra weights) skips recomputing the draw
    tables; the per-storage weights are then ignored. ``nstep`` / ``n_max``: see
    :func:`window_len`.
    """
    fs = _normalise_frame_stack(frame_stack)
    N = int(batch_size)
    n_succ = 0 if success_only_fraction is None else int(round(float(success_only_fraction) * N))
    n_succ = min(max(n_succ, 0), N)
    k_succ, k_rest = jax.random.split(key)
    parts = []
    if n_succ > 0:
        parts.append(
            _mixed_part(
                online, demos, k_succ, n_succ, chunk_len, nstep, demo_fraction,
                success_weights(online), success_weights(demos), fs,
                None if tables is None else tables.succ, n_max,
            )
        )
    if N - n_succ > 0:
        parts.append(
            _mixed_part(
                online, demos, k_rest, N - n_succ, chunk_len, nstep, demo_fraction,
                online_weights, demo_weights, fs,
                None if tables is None else tables.rest, n_max,
            )
        )
    if len(parts) == 1:
        return parts[0]
    return jax.tree.map(lambda a, b: jnp.concatenate([a, b], axis=0), *parts)


def num_valid_starts(storage: Storage, window: int) -> jax.Array:
    """int32[]: number of valid starts for a window of ``window`` rows (for logging / mixing)."""
    return jnp.sum(valid_starts(storage, window)).astype(jnp.int32)
