"""Temporal ensembling vs a NumPy ACT reference over a random chunk stream with resets."""

from __future__ import annotations

import functools

import jax
import numpy as np
import pytest

from ac3_jax import ensemble

B, C, A, STEPS = 3, 4, 2, 23


def stream(seed=0):
    rng = np.random.default_rng(seed)
    chunks = rng.normal(size=(STEPS, B, C, A)).astype(np.float32)
    resets = rng.random((STEPS, B)) < 0.12
    resets[0] = True
    return chunks, resets


def act_reference(chunks, resets, k):
    """ACT: all_time_actions per episode; weights exp(-k * i), i = 0 for the oldest prediction."""
    out = np.zeros((STEPS, B, A))
    for b in range(B):
        history = []  # (t pushed, chunk) within the current episode
        for t in range(STEPS):
            if resets[t, b]:
                history = []
            history.append((t, chunks[t, b]))
            preds = [c[t - t0] for t0, c in history if t - t0 < C]  # oldest first
            w = np.exp(-k * np.arange(len(preds)))
            out[t, b] = np.sum(w[:, None] * np.stack(preds), 0) / w.sum()
    return out


def open_loop_reference(chunks, resets, steps=C):
    """Adopt the given chunk at a reset or after ``steps`` of the current one's actions."""
    out = np.zeros((STEPS, B, A))
    for b in range(B):
        cur, i = None, 0
        for t in range(STEPS):
            if resets[t, b]:
                cur = None
            if cur is None or i >= steps:
                cur, i = chunks[t, b], 0
            out[t, b] = cur[i]
            i += 1
    return out


@functools.partial(jax.jit, static_argnames=("mode", "steps"))
def run(chunks, resets, weight, mode, steps=0):
    def body(st, x):
        chunk, reset = x
        st = ensemble.reset(st, reset)
        st, a = ensemble.act(st, chunk, mode, weight, steps)
        return st, a

    _, actions = jax.lax.scan(body, ensemble.init(B, C, A), (chunks, resets))
    return actions


@pytest.mark.parametrize("k", [0.01, 1.0, -0.5])
def test_ensemble_matches_act(k):
    chunks, resets = stream()
    out = np.asarray(run(chunks, resets, k, "ensemble"))
    np.testing.assert_allclose(out, act_reference(chunks, resets, k), rtol=1e-5, atol=1e-6)


def test_ensemble_weights_favour_oldest():
    # constant chunks per push time: action is a weighted mean of push ids, oldest weighted most
    chunks = np.broadcast_to(np.arange(STEPS, dtype=np.float32)[:, None, None, None], (STEPS, B, C, A))
    resets = np.zeros((STEPS, B), bool)
    resets[0] = True
    out = np.asarray(run(chunks, resets, 1.0, "ensemble"))
    t = 10  # preds from pushes 7, 8, 9, 10 with weights e^0, e^-1, e^-2, e^-3
    w = np.exp(-np.arange(4.0))
    np.testing.assert_allclose(out[t, 0, 0], np.dot(w, [7, 8, 9, 10]) / w.sum(), rtol=1e-6)


def test_open_loop():
    chunks, resets = stream(1)
    out = np.asarray(run(chunks, resets, 0.01, "open_loop"))
    np.testing.assert_allclose(out, open_loop_reference(chunks, resets))


@pytest.mark.parametrize("steps", [1, 2, 3])
def test_open_loop_steps_adopt_after_k_actions(steps):
    """open_loop_steps = k: each chunk's first k actions, then the chunk given at that step."""
    chunks, resets = stream(2)
    out = np.asarray(run(chunks, resets, 0.01, "open_loop", steps))
    np.testing.assert_allclose(out, open_loop_reference(chunks, resets, steps))
    assert not np.allclose(out, open_loop_reference(chunks, resets, C))  # it changes something
    # 0 is the whole chunk, the paper's Algorithm 1
    np.testing.assert_allclose(np.asarray(run(chunks, resets, 0.01, "open_loop", 0)),
                               np.asarray(run(chunks, resets, 0.01, "open_loop", C)))


def test_open_loop_steps_out_of_range_are_refused():
    st = ensemble.init(B, C, A)
    for bad in (-1, C + 1, 2.0):
        with pytest.raises(ValueError, match=rf"open_loop_steps={bad!r}; allowed: an integer in 0..{C}"):
            ensemble.act(st, np.zeros((B, C, A), np.float32), "open_loop", 0.01, bad)


def test_bad_mode_and_needs_new_chunk():
    st = ensemble.init(B, C, A)
    with pytest.raises(ValueError, match="open_loop"):
        ensemble.act(st, np.zeros((B, C, A), np.float32), "ensembl")
    assert np.all(np.asarray(ensemble.needs_new_chunk(st)))
    st, _ = ensemble.act(st, np.zeros((B, C, A), np.float32), "open_loop")
    assert not np.any(np.asarray(ensemble.needs_new_chunk(st)))
