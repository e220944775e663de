"""Replay buffer vs a plain-Python reference built from the same scripted row stream."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ac3_jax import replay

T, B, A = 12, 3, 2
C, NSTEP = 4, 3
FS = {"pix": 3}
N = 64


# ------------------------------------------------------------------------------------------------
# Scripted stream (delayed auto-reset row convention) + reference
# ------------------------------------------------------------------------------------------------
def obs_of(t: int, b: int, step: int) -> dict[str, np.ndarray]:
    return {
        "state": np.array([t, b, step], np.float32),
        "pix": np.full((2, 2), (t * B + b) % 251, np.uint8),
    }


def scripted_stream(num_steps: int, seed: int = 0):
    """Yields (row dict of [B] arrays, done-success info) per collect step; also returns history.

    Episodes have 1..6 transitions and end by success-termination, fail-termination or
    truncation. Episode ids come from a global counter (they exceed S = T*B, so slots recycle).
    """
    rng = np.random.default_rng(seed)
    hist = [[] for _ in range(B)]
    counter = 0
    env = []
    for b in range(B):
        env.append(None)
    succeeded: dict[int, bool] = {}
    steps = []
    for t in range(num_steps):
        rows = []
        info = []
        for b in range(B):
            e = env[b]
            if e is None or e["at_last"]:
                if e is not None and e["at_last"]:
                    # terminal observation row
                    row = dict(
                        obs=obs_of(t, b, e["step"]), action=rng.normal(size=A).astype(np.float32),
                        reward=0.0, intrinsic=float(rng.normal()), terminated=False,
                        truncated=False, last=True, step=e["step"], episode=e["id"],
                    )
                    env[b] = None
                    rows.append(row)
                    info.append((e["id"], False, False))
                    continue
                L = int(rng.integers(1, 7))
                kind = ["succ", "fail", "trunc"][int(rng.integers(0, 3))]
                env[b] = e = dict(id=counter, step=0, L=L, kind=kind, at_last=False)
                counter += 1
            s = e["step"]
            done = s == e["L"] - 1
            term = done and e["kind"] in ("succ", "fail")
            trunc = done and e["kind"] == "trunc"
            succ = done and e["kind"] == "succ"
            row = dict(
                obs=obs_of(t, b, s), action=rng.normal(size=A).astype(np.float32),
                reward=1.0 if succ else 0.0, intrinsic=float(rng.normal()), terminated=term,
                truncated=trunc, last=False, step=s, episode=e["id"],
            )
            rows.append(row)
            info.append((e["id"], done, succ))
            e["step"] += 1
            if done:
                e["at_last"] = True
        for b in range(B):
            hist[b].append(rows[b])
        steps.append((rows, info))
    return steps, hist


def to_row(rows) -> replay.Row:
    return replay.Row(
        obs={k: jnp.asarray(np.stack([r["obs"][k] for r in rows])) for k in rows[0]["obs"]},
        action=jnp.asarray(np.stack([r["action"] for r in rows])),
        reward=jnp.asarray([r["reward"] for r in rows], jnp.float32),
        intrinsic=jnp.asarray([r["intrinsic"] for r in rows], jnp.float32),
        terminated=jnp.asarray([r["terminated"] for r in rows]),
        truncated=jnp.asarray([r["truncated"] for r in rows]),
        last=jnp.asarray([r["last"] for r in rows]),
        step=jnp.asarray([r["step"] for r in rows], jnp.int32),
        episode=jnp.asarray([r["episode"] for r in rows], jnp.int32),
    )


def logical(p: int, ptr: int, cap: int) -> int:
    base = ptr - cap
    return base + (p - base) % cap


def ref_valid(hist, ptr: int, cap: int, W: int) -> np.ndarray:
    out = np.zeros((cap, len(hist)), bool)
    lo, hi = max(0, ptr - cap), ptr - 1
    for b, h in enumerate(hist):
        for p in range(cap):
            t = logical(p, ptr, cap)
            if t < lo or h[t]["last"]:
                continue
            ok = t + W <= hi or any(h[t + j]["last"] for j in range(1, W + 1) if t + j <= hi)
            out[p, b] = ok
    return out


def ref_sample(hist, ptr, cap, t, b, success_of, fs=FS, C=C, n=NSTEP):
    """All Batch fields for logical start t of env b, by a plain loop over the history."""
    h = hist[b]
    lo = max(0, ptr - cap)
    assert lo <= t <= ptr - 1 and not h[t]["last"]

    def done(i):
        return h[i]["terminated"] or h[i]["truncated"]

    def frames(tt):
        out = {}
        for k, v in h[tt]["obs"].items():
            F = fs.get(k, 1)
            if F == 1:
                out[k] = v
            else:
                st = h[tt]["step"]
                out[k] = np.stack([h[tt - min(kk, st, tt - lo)]["obs"][k] for kk in range(F - 1, -1, -1)])
        return out

    actions, chunk_valid = [], []
    j_end = None
    for j in range(C):
        chunk_valid.append(j_end is None)  # this step is inside the episode
        if j_end is None:
            actions.append(h[t + j]["action"])
            if done(t + j):
                j_end = j
        else:
            actions.append(h[t + j_end]["action"])
    rewards, intr, term, mask = np.zeros(n), np.zeros(n), np.zeros(n, bool), np.zeros(n)
    k_end = None
    for k in range(n):
        rewards[k] = h[t + k]["reward"]
        intr[k] = h[t + k]["intrinsic"]
        term[k] = h[t + k]["terminated"]
        mask[k] = 1.0
        if done(t + k):
            k_end = k
            break
    n_eff = n if k_end is None else k_end + 1
    assert t + n_eff <= ptr - 1
    return dict(
        obs=frames(t), actions=np.stack(actions), chunk_valid=np.array(chunk_valid),
        rewards=rewards, intrinsic=intr,
        terminated=term, mask=mask, next_obs=frames(t + n_eff), n_eff=n_eff,
        bootstrap=not term.any(), success=success_of(h[t]["episode"]), step=h[t]["step"],
    )


def check_batch(batch: replay.Batch, refs: list[dict], rows: slice | np.ndarray = slice(None)):
    bt = jax.tree.map(np.asarray, batch)
    idx = np.arange(bt.valid.shape[0])[rows]
    for i, r in zip(idx, refs):
        for k in r["obs"]:
            np.testing.assert_array_equal(bt.obs[k][i], r["obs"][k], err_msg=f"obs {k} {i}")
            np.testing.assert_array_equal(bt.next_obs[k][i], r["next_obs"][k], err_msg=f"next {k}")
        np.testing.assert_allclose(bt.actions[i], r["actions"], rtol=0, atol=0)
        np.testing.assert_array_equal(bt.chunk_valid[i], r["chunk_valid"], err_msg=f"chunk_valid {i}")
        np.testing.assert_allclose(bt.rewards[i], r["rewards"], atol=1e-6)
        np.testing.assert_allclose(bt.intrinsic[i], r["intrinsic"], atol=1e-6)
        np.testing.assert_array_equal(bt.terminated[i], r["terminated"])
        np.testing.assert_array_equal(bt.mask[i], r["mask"])
        assert bt.n_eff[i] == r["n_eff"]
        assert bt.bootstrap[i] == r["bootstrap"]
        assert bt.success[i] == r["success"], i
        assert bt.step[i] == r["step"]
        assert bt.valid[i]


# ------------------------------------------------------------------------------------------------
# Fixtures: one stream, snapshots at several ptr values, shared jitted functions
# ------------------------------------------------------------------------------------------------
CHECKPOINTS = (5, 12, 40, 77)
TRACES = {"add": 0, "sample": 0}


def _add(storage, row):
    TRACES["add"] += 1
    return replay.add(storage, row)


def _sample(storage, key, weights):
    TRACES["sample"] += 1
    return replay.sample(storage, key, N, C, NSTEP, weights=weights, frame_stack=FS)


add_j = jax.jit(_add)
mark_j = jax.jit(replay.mark_success)
sample_j = jax.jit(_sample)
valid_j = jax.jit(replay.valid_starts, static_argnums=1)


@pytest.fixture(scope="module")
def stream():
    steps, hist = scripted_stream(max(CHECKPOINTS))
    spec = {
        "state": jax.ShapeDtypeStruct((3,), jnp.float32),
        "pix": jax.ShapeDtypeStruct((2, 2), jnp.uint8),
    }
    storage = replay.init_storage(spec, A, T, B)
    snaps, succ_snaps = {}, {}
    marked: set[int] = set()
    for i, (rows, info) in enumerate(steps):
        storage = add_j(storage, to_row(rows))
        ids = jnp.asarray([x[0] for x in info], jnp.int32)
        storage = mark_j(storage, ids, jnp.asarray([x[1] for x in info]), jnp.asarray([x[2] for x in info]))
        marked |= {x[0] for x in info if x[1] and x[2]}
        if i + 1 in CHECKPOINTS:
            snaps[i + 1] = storage
            succ_snaps[i + 1] = set(marked)
    return dict(hist=hist, snaps=snaps, succ=succ_snaps, spec=spec)


def live_ids_unique(hist, ptr):
    lo = max(0, ptr - T)
    slots: dict[int, set[int]] = {}
    for h in hist:
        for t in range(lo, ptr):
            slots.setdefault(h[t]["episode"] % (T * B), set()).add(h[t]["episode"])
    return all(len(v) == 1 for v in slots.values())


# ------------------------------------------------------------------------------------------------
# Tests
# ------------------------------------------------------------------------------------------------
def test_stream_covers_cases(stream):
    hist = stream["hist"]
    rows = [r for h in hist for r in h]
    assert max(r["episode"] for r in rows) >= T * B  # ids recycle mod S
    assert any(r["terminated"] for r in rows) and any(r["truncated"] for r in rows)
    for ptr in CHECKPOINTS:
        assert live_ids_unique(hist, ptr)


@pytest.mark.parametrize("ptr", CHECKPOINTS)
def test_storage_contents_and_valid_starts(stream, ptr):
    st, hist = stream["snaps"][ptr], stream["hist"]
    assert int(st.ptr) == ptr
    for b in range(B):
        for t in range(max(0, ptr - T), ptr):
            r = hist[b][t]
            np.testing.assert_array_equal(np.asarray(st.obs["state"][t % T, b]), r["obs"]["state"])
            assert bool(st.last[t % T, b]) == r["last"]
            assert int(st.episode[t % T, b]) == r["episode"]
    for W in (1, C, 7):
        np.testing.assert_array_equal(
            np.asarray(valid_j(st, W)), ref_valid(hist, ptr, T, W), err_msg=f"W={W}"
        )


@pytest.mark.parametrize("ptr", CHECKPOINTS)
def test_sample_matches_reference(stream, ptr):
    st, hist, marked = stream["snaps"][ptr], stream["hist"], stream["succ"][ptr]
    batch = sample_j(st, jax.random.key(ptr), None)
    index = np.asarray(batch.index)
    refs = [
        ref_sample(hist, ptr, T, logical(p, ptr, T), b, lambda e: e in marked) for p, b in index
    ]
    check_batch(batch, refs)
    assert np.all(np.asarray(batch.source) == 0)
    # draws only valid starts, and covers several of them
    valid = ref_valid(hist, ptr, T, C)
    assert all(valid[p, b] for p, b in index)
    assert len({tuple(x) for x in index}) > min(10, valid.sum() // 2)


def test_window_ends_and_frame_stack_start(stream):
    ptr = 77
    st, hist = stream["snaps"][ptr], stream["hist"]
    batch = jax.tree.map(np.asarray, sample_j(st, jax.random.key(1), None))
    # both kinds of in-window ends occur
    ended = batch.n_eff < NSTEP
    # and chunks padded past an episode end (chunk_valid False from some step on, never back)
    assert np.any(~batch.chunk_valid) and np.all(batch.chunk_valid[:, 0])
    assert np.all(batch.chunk_valid[:, 1:] <= batch.chunk_valid[:, :-1])
    assert np.any(ended & ~batch.bootstrap) and np.any(ended & batch.bootstrap)
    assert np.all(batch.bootstrap == ~batch.terminated.any(1))
    # at an episode start, every stacked frame is the first frame
    start = batch.step == 0
    assert start.any()
    pix = batch.obs["pix"][start]
    assert np.all(pix == pix[:, :1])
    # frames within an episode are consecutive rows: value (t*B+b) % 251 steps by B
    t = np.array([logical(p, ptr, T) for p in batch.index[:, 0]])
    deep = (batch.step >= 2) & (t - (ptr - T) >= 2)  # not clamped by the episode or buffer start
    assert deep.any()
    d = batch.obs["pix"][deep].astype(int)[:, :, 0, 0]
    assert np.all((d[:, 1:] - d[:, :-1]) % 251 == B)


def test_success_only_weights(stream):
    ptr = 77
    st, hist, marked = stream["snaps"][ptr], stream["hist"], stream["succ"][ptr]
    w = np.asarray(jax.jit(replay.success_weights)(st))
    batch = jax.tree.map(np.asarray, sample_j(st, jax.random.key(3), w))
    assert np.all(batch.valid) and np.all(batch.success)
    refs = [ref_sample(hist, ptr, T, logical(p, ptr, T), b, lambda e: e in marked)
            for p, b in np.asarray(batch.index)]
    check_batch(batch, refs)
    # a one-hot weight picks exactly that start
    valid = np.asarray(valid_j(st, C))
    p, b = np.argwhere(valid)[3]
    one = np.zeros((T, B), np.float32)
    one[p, b] = 2.5
    batch = jax.tree.map(np.asarray, sample_j(st, jax.random.key(4), one))
    assert np.all(batch.index == [p, b]) and np.all(batch.valid)


def test_zero_weight_and_empty_storage(stream):
    st = stream["snaps"][40]
    batch = sample_j(st, jax.random.key(0), np.zeros((T, B), np.float32))
    assert not bool(jnp.any(batch.valid))
    for leaf in jax.tree.leaves(batch):
        assert np.all(np.isfinite(np.asarray(leaf, np.float64)))
    empty = replay.init_storage(stream["spec"], A, T, B)
    batch = sample_j(empty, jax.random.key(0), None)
    assert not bool(jnp.any(batch.valid))
    for leaf in jax.tree.leaves(batch):
        assert np.all(np.isfinite(np.asarray(leaf, np.float64)))


def test_no_retrace(stream):
    # add: the stream fixture called add_j ~77 times with the same shapes; mark_success too.
    assert TRACES["add"] == 1
    n0 = TRACES["sample"]
    sample_j(stream["snaps"][5], jax.random.key(10), None)
    sample_j(stream["snaps"][77], jax.random.key(11), None)
    assert TRACES["sample"] - n0 <= 1  # at most one trace for the weights=None signature
    n1 = TRACES["sample"]
    sample_j(stream["snaps"][12], jax.random.key(12), None)
    assert TRACES["sample"] == n1


def test_recycled_id_clears_success_slot():
    spec = {"x": jax.ShapeDtypeStruct((), jnp.float32)}
    st = replay.init_storage(spec, 1, 2, 1)  # S = 2
    S = 2
    add, mark = jax.jit(replay.add), jax.jit(replay.mark_success)

    def row(step, ep, last=False):
        return replay.Row(
            obs={"x": jnp.zeros((1,))}, action=jnp.zeros((1, 1)), reward=jnp.zeros((1,)),
            intrinsic=jnp.zeros((1,)), terminated=jnp.zeros((1,), bool),
            truncated=jnp.zeros((1,), bool), last=jnp.asarray([last]),
            step=jnp.asarray([step], jnp.int32), episode=jnp.asarray([ep], jnp.int32),
        )

    st = add(st, row(0, 1))
    st = mark(st, jnp.asarray([1]), jnp.asarray([True]), jnp.asarray([True]))
    assert bool(st.success_table[1 % S])
    st = add(st, row(1, 1, last=True))  # terminal row does not clear
    assert bool(st.success_table[1 % S])
    st = add(st, row(0, 1 + S))  # recycled id clears
    assert not bool(st.success_table[1 % S])
    # not done / not success: nothing set
    st = mark(st, jnp.asarray([3]), jnp.asarray([True]), jnp.asarray([False]))
    assert not bool(st.success_table[3 % S])


# ------------------------------------------------------------------------------------------------
# Demos
# ------------------------------------------------------------------------------------------------
DEMO_LENS = (6, 3, 5)
DEMO_TERM = (True, False, True)


def make_demos(seed=0):
    rng = np.random.default_rng(seed)
    D, Lm = len(DEMO_LENS), max(DEMO_LENS)
    obs = {
        "state": np.zeros((D, Lm + 1, 3), np.float32),
        "pix": np.zeros((D, Lm + 1, 2, 2), np.uint8),
    }
    for d in range(D):
        for t in range(Lm + 1):
            o = obs_of(100 + t, d, t)
            obs["state"][d, t] = o["state"]
            obs["pix"][d, t] = 200 + 7 * d + t
    actions = rng.normal(size=(D, Lm, A)).astype(np.float32)
    rewards = np.zeros((D, Lm), np.float32)
    for d, L in enumerate(DEMO_LENS):
        rewards[d, L - 1] = 1.0 if DEMO_TERM[d] else 0.0
    intrinsic = rng.normal(size=(D, Lm + 1)).astype(np.float32)
    hist = []
    for d, L in enumerate(DEMO_LENS):
        h = []
        for t in range(Lm + 1):
            h.append(dict(
                obs={k: v[d, t] for k, v in obs.items()},
                action=actions[d, t] if t < L else np.zeros(A, np.float32),
                reward=float(rewards[d, t]) if t < L else 0.0, intrinsic=float(intrinsic[d, t]),
                terminated=(t == L - 1) and DEMO_TERM[d], truncated=(t == L - 1) and not DEMO_TERM[d],
                last=t >= L, step=t, episode=d,
            ))
        hist.append(h)
    st = jax.jit(replay.from_demos)(
        obs, actions, rewards, np.asarray(DEMO_LENS, np.int32), np.asarray(DEMO_TERM), intrinsic
    )
    return st, hist


def test_from_demos_and_sample():
    st, hist = make_demos()
    Td = max(DEMO_LENS) + 1
    assert int(st.ptr) == Td and st.capacity == Td and st.num_envs == len(DEMO_LENS)
    v = np.asarray(valid_j(st, C))
    expect = np.arange(Td)[:, None] < np.asarray(DEMO_LENS)[None, :]
    np.testing.assert_array_equal(v, expect)  # every action row, incl. near the array end
    np.testing.assert_array_equal(v, ref_valid(hist, Td, Td, C))
    batch = sample_j(st, jax.random.key(7), None)
    refs = [ref_sample(hist, Td, Td, p, b, lambda e: True) for p, b in np.asarray(batch.index)]
    check_batch(batch, refs)


# ------------------------------------------------------------------------------------------------
# Mixed sampling
# ------------------------------------------------------------------------------------------------
def test_sample_mixed(stream):
    ptr = 77
    on, hist, marked = stream["snaps"][ptr], stream["hist"], stream["succ"][ptr]
    dm, dhist = make_demos()
    Td = max(DEMO_LENS) + 1
    Nm = 2000

    def refs_for(batch, rows):
        out = []
        index, source = np.asarray(batch.index), np.asarray(batch.source)
        for i in np.arange(Nm)[rows]:
            p, b = index[i]
            if source[i] == 1:
                out.append(ref_sample(dhist, Td, Td, p, b, lambda e: True))
            else:
                out.append(ref_sample(hist, ptr, T, logical(p, ptr, T), b, lambda e: e in marked))
        return out

    @functools.partial(jax.jit, static_argnames=("succ",))
    def mixed(key, frac=None, succ=None, on=on, dm=dm):
        return replay.sample_mixed(on, dm, key, Nm, C, NSTEP, demo_fraction=frac,
                                   success_only_fraction=succ, frame_stack=tuple(FS.items()))

    n_on = int(ref_valid(hist, ptr, T, C).sum())
    n_dm = int(ref_valid(dhist, Td, Td, C).sum())
    batch = jax.tree.map(np.asarray, mixed(jax.random.key(0)))  # uniform over the union
    p = n_dm / (n_on + n_dm)
    frac = float(np.mean(batch.source == 1))
    assert abs(frac - p) < 4 * np.sqrt(p * (1 - p) / Nm)
    assert bool(np.all(batch.valid))
    check_batch(batch, refs_for(batch, slice(0, 300)), slice(0, 300))

    # merged batch: first half success-only; fixed (traced) demo fraction 0.25
    batch = jax.tree.map(np.asarray, mixed(jax.random.key(2), frac=jnp.float32(0.25), succ=0.5))
    half = Nm // 2
    assert bool(np.all(batch.success[:half])) and bool(np.all(batch.valid))
    assert not bool(np.all(batch.success[half:]))  # rest: all transitions
    for rows in (slice(0, half), slice(half, Nm)):
        f = float(np.mean(batch.source[rows] == 1))
        assert abs(f - 0.25) < 4 * np.sqrt(0.25 * 0.75 / half)
    check_batch(batch, refs_for(batch, slice(half - 150, half + 150)), slice(half - 150, half + 150))

    # empty online buffer: everything comes from the demos, even with a fixed fraction
    empty = replay.init_storage(stream["spec"], A, T, B)
    b2 = jax.tree.map(np.asarray, mixed(jax.random.key(3), frac=jnp.float32(0.25), succ=0.5, on=empty))  # no retrace
    assert np.all(b2.source == 1) and np.all(b2.valid)


def test_draw_exact_weights():
    """Zero-weight starts are never drawn; frequencies follow the weights."""
    rng = np.random.default_rng(5)
    w = rng.random(50).astype(np.float32) * (rng.random(50) < 0.4)
    w[-1] = 0.0  # a zero at the end (u * total rounding up must not land here)
    idx, ok = jax.jit(replay._draw, static_argnums=2)(jax.random.key(0), w, 20000)
    idx, ok = np.asarray(idx), np.asarray(ok)
    assert ok.all() and np.all(w[idx] > 0)
    freq = np.bincount(idx, minlength=50) / idx.size
    p = w / w.sum()
    assert np.all(np.abs(freq - p) < 5 * np.sqrt(p * (1 - p) / idx.size) + 1e-9)


@pytest.mark.parametrize("case", ["random", "all_zero", "one_positive", "last_only", "all_one"])
def test_binary_table_draws_what_the_search_draws(case):
    """0/1 weights: the gather over the ordered positive indices returns, for every draw, the
    index the cumsum search returns (same key, so the same u), and ok where the search has it;
    the index list matches NumPy's nonzero."""
    M = 3000
    rng = np.random.default_rng(11)
    w = {"random": (rng.random(M) < 0.3), "all_zero": np.zeros(M, bool),
         "one_positive": np.eye(1, M, 1234, dtype=bool)[0],
         "last_only": np.eye(1, M, M - 1, dtype=bool)[0], "all_one": np.ones(M, bool)}[case]
    w = jnp.asarray(w.astype(np.float32))

    @jax.jit
    def both(key):
        return (replay._draw_from(key, replay.draw_table(w), 4096),
                replay._draw_from(key, replay.draw_table(w, binary=True), 4096))

    (i_s, ok_s), (i_b, ok_b) = jax.tree.map(np.asarray, both(jax.random.key(2)))
    np.testing.assert_array_equal(i_b, i_s)
    np.testing.assert_array_equal(ok_b, ok_s)
    assert ok_b.all() == (case != "all_zero") and (i_b == 0).all() == (case == "all_zero")
    pos = np.flatnonzero(np.asarray(w))
    order = np.asarray(replay.draw_table(w, binary=True).order)
    np.testing.assert_array_equal(order[:pos.size], pos)


@pytest.mark.parametrize("succ", [None, 0.5])
def test_prepared_tables_match_direct_sampling(stream, succ):
    """prepare_mixed (draw tables built once per iteration) gives the very same batch."""
    on = stream["snaps"][77]
    dm, _ = make_demos()
    key = jax.random.key(3)
    fs = tuple(FS.items())
    direct = replay.sample_mixed(on, dm, key, 64, C, NSTEP, success_only_fraction=succ, frame_stack=fs)
    tables = replay.prepare_mixed(on, dm, C, NSTEP, merged=succ is not None)
    cached = replay.sample_mixed(on, dm, key, 64, C, NSTEP, success_only_fraction=succ,
                                 frame_stack=fs, tables=tables)
    for a, b in zip(jax.tree.leaves(direct), jax.tree.leaves(cached)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


# ------------------------------------------------------------------------------------------------
# Traced n (configs that differ only in n share one program)
# ------------------------------------------------------------------------------------------------
TRACES["traced"] = 0


def _traced(storage, demos, key, n):
    """sample and sample_mixed (with prepared tables) for a traced n over a window of C steps."""
    TRACES["traced"] += 1
    fs = tuple(FS.items())
    one = replay.sample(storage, key, N, C, n, frame_stack=fs, n_max=C)
    tables = replay.prepare_mixed(storage, demos, C, n, merged=True, n_max=C)
    mixed = replay.sample_mixed(storage, demos, key, N, C, n, success_only_fraction=0.5,
                                frame_stack=fs, tables=tables, n_max=C)
    return one, mixed


@functools.partial(jax.jit, static_argnums=3)
def _static(storage, demos, key, n):
    fs = tuple(FS.items())
    one = replay.sample(storage, key, N, C, n, frame_stack=fs)
    tables = replay.prepare_mixed(storage, demos, C, n, merged=True)
    mixed = replay.sample_mixed(storage, demos, key, N, C, n, success_only_fraction=0.5,
                                frame_stack=fs, tables=tables)
    return one, mixed


traced_j = jax.jit(_traced)


@pytest.mark.parametrize("n", [1, 2, C])
def test_traced_nstep_equals_static(stream, n):
    """n as a traced int32 over a C-step window gives the static-n batch, its window arrays
    padded with zeros (mask 0) to C steps: same draws, n_eff, bootstrap, next_obs. One trace
    serves every n."""
    st = stream["snaps"][77]
    dm, _ = make_demos()
    key = jax.random.key(20 + n)
    static = _static(st, dm, key, n)
    traced = traced_j(st, dm, key, jnp.int32(n))
    for s_b, t_b in zip(static, traced):
        s_b, t_b = jax.tree.map(np.asarray, s_b), jax.tree.map(np.asarray, t_b)
        assert s_b.rewards.shape == (N, n) and t_b.rewards.shape == (N, C)
        for f in ("rewards", "intrinsic", "terminated", "mask"):
            np.testing.assert_array_equal(getattr(t_b, f)[:, :n], getattr(s_b, f), err_msg=f)
            assert not getattr(t_b, f)[:, n:].any(), f
        for f in ("actions", "n_eff", "bootstrap", "success", "step", "valid", "index", "source"):
            np.testing.assert_array_equal(getattr(t_b, f), getattr(s_b, f), err_msg=f)
        for k in s_b.obs:
            np.testing.assert_array_equal(t_b.obs[k], s_b.obs[k])
            np.testing.assert_array_equal(t_b.next_obs[k], s_b.next_obs[k])
    if n == C:  # episode ends inside the window, both with and without bootstrap
        one = jax.tree.map(np.asarray, traced[0])
        assert np.any((one.n_eff < n) & one.bootstrap) and np.any((one.n_eff < n) & ~one.bootstrap)
    assert TRACES["traced"] == 1


def test_window_len():
    assert replay.window_len(C, 2) == 2 and replay.window_len(C, jnp.int32(2)) == C
    assert replay.window_len(C, 2, n_max=C) == C
    with pytest.raises(ValueError, match="nstep=5"):
        replay.window_len(C, 5, n_max=C)
