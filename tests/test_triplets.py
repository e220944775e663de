"""Triplet sampling: windows, gaps, other-demo negatives, shapes, vs plain Python checks."""

from __future__ import annotations

import functools

import jax
import numpy as np
import pytest

from ac3_jax import triplets

LENGTHS = np.array([30, 7, 64, 2], np.int32)


@functools.partial(jax.jit, static_argnames=("q", "max_length", "other"))
def sample(key, lengths, q=None, max_length=None, other=0.5):
    return triplets.sample_triplets(
        key, lengths, q, max_length=max_length, other_demo_frac=other
    )


def available_positives(q, L, w=5):
    return sorted(p for p in range(max(0, q - w), min(L - 1, q + w) + 1) if p != q)


@pytest.mark.parametrize("q", [None, 6])
def test_triplet_rules(q):
    D, P, K = len(LENGTHS), 10, 5
    Lmax = int(LENGTHS.max())
    qi, pi, ni = map(np.asarray, sample(jax.random.key(0), LENGTHS, q=q, max_length=Lmax))
    Q = Lmax if q is None else q
    M = D * Q * P * K
    assert qi.shape == pi.shape == ni.shape == (M, 2) and qi.dtype == np.int32
    assert triplets.triplets_per_query() == P * K == 50
    qq = qi.reshape(D, Q, P, K, 2)
    pp = pi.reshape(D, Q, P, K, 2)
    nn = ni.reshape(D, Q, P, K, 2)
    n_other = n_same = 0
    for d in range(D):
        L = int(LENGTHS[d])
        steps = set()
        for s in range(Q):
            qd, qs = qq[d, s, 0, 0]
            assert qd == d and 0 <= qs < L
            assert np.all(qq[d, s, :, :, 1] == qs)
            steps.add(int(qs))
            if q is None:
                assert qs == s % L
            pos = pp[d, s, :, 0]
            assert np.all(pp[d, s, :, :, 0] == d)
            assert np.all(pp[d, s, :, :, 1] == pos[:, None, 1])  # one positive per K negatives
            avail = available_positives(int(qs), L)
            # the first len(avail) slots enumerate every available positive; the rest repeat them
            assert [int(x) for x in pos[: len(avail), 1]] == avail[:P]
            assert set(int(x) for x in pos[:, 1]) <= set(avail)
            g = triplets.gap(L)
            for nd, ns in nn[d, s].reshape(-1, 2):
                assert 0 <= ns < LENGTHS[nd]
                if nd == d:
                    n_same += 1
                    assert abs(int(ns) - int(qs)) >= g, (L, qs, ns, g)
                else:
                    n_other += 1
        if q is None:
            assert steps == set(range(L))  # every state is a query
    frac = n_other / (n_other + n_same)
    assert 0.4 < frac < 0.6


def test_gap_rounding():
    assert triplets.gap(30) == 3 and triplets.gap(31) == 4 and triplets.gap(5) == 1
    assert triplets.gap(600) == 60


def test_single_demo_and_all_other():
    qi, pi, ni = map(np.asarray, sample(jax.random.key(1), LENGTHS[:1], q=8))
    assert np.all(ni[:, 0] == 0)  # D = 1: only same-demo negatives
    assert np.all(np.abs(ni[:, 1] - qi[:, 1]) >= 3)
    qi, pi, ni = map(np.asarray, sample(jax.random.key(2), LENGTHS, q=4, other=1.0))
    assert np.all(ni[:, 0] != qi[:, 0])  # other-demo negatives come from a different demo
    counts = np.bincount(ni[qi[:, 0] == 0, 0], minlength=len(LENGTHS))
    assert counts[0] == 0 and np.all(counts[1:] > 0)
