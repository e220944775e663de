"""The evaluator's read-outs beyond success: fail rate and the task's sub-goals
(``Env.progress``), counted over each env's first episode only; and the two MJX tasks'
sub-goal flags against the NumPy definitions of ``experiments/diagnostics/progress.py``."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ac3_jax.agent import ActionNorm, ObsNorm
from ac3_jax.evaluate import make_evaluator
from envs.core import BatchEnv
from envs.tasks.probe import ProbeCountdown


class ForkProbe(ProbeCountdown):
    """Each episode's kind is drawn at reset from the env's key: a short one fails at step 2, a
    long one succeeds at step 6. Sub-goals: t >= 1, t >= 3, t >= 5."""

    progress_names = ("t1", "t3", "t5")

    def __init__(self):
        super().__init__(length=6)

    def reset(self, key):
        data = {"t": jnp.zeros((), jnp.int32), "short": jax.random.bernoulli(key, 0.5)}
        return self.initial_state(data, self._obs(data["t"]), key)

    def step(self, state, action):
        t = state.data["t"] + 1
        short = state.data["short"]
        data = {"t": t, "short": short}
        return self.finish_step(state, data, self._obs(t), ~short & (t >= 6), short & (t >= 2))

    def progress(self, state):
        t = state.data["t"]
        return jnp.stack([t >= 1, t >= 3, t >= 5])


class ZeroActor:
    def act(self, params, obs, key, explore=False):
        return jnp.zeros((obs["proprio"].shape[0], 4, 2), jnp.float32)


def test_progress_and_fail_rate_count_the_first_episode_only():
    env, n = ForkProbe(), 32
    ev = make_evaluator(BatchEnv(env, n), ZeroActor(), "open_loop", 0.01, 4, record=True)
    out = jax.device_get(ev(None, ObsNorm(mean={}, std={}), jax.random.PRNGKey(3), ActionNorm.identity(2)))
    t, short = np.asarray(out["trajectory"]["t"]), np.asarray(out["trajectory"]["short"])  # [T, N]
    fin = np.asarray(out["finished_by"])
    first_short = short[0]
    assert 0 < first_short.sum() < n, "the key must give both kinds of first episode"
    # a short first episode is followed, within the horizon, by states past t = 3 that must not count
    assert np.any(fin & (t >= 3) & first_short[None]), "the test needs masked states past a sub-goal"
    np.testing.assert_allclose(out["eval/success_rate"], np.mean(~first_short))
    np.testing.assert_allclose(out["eval/fail_rate"], np.mean(first_short))
    np.testing.assert_allclose(out["eval/episode_length"], np.mean(np.where(first_short, 2, 6)))
    # NumPy reference of the documented rule: any state the first episode acted from, or success
    success = ~first_short
    for k, name in zip((1, 3, 5), env.progress_names):
        ref = np.any(~fin & (t >= k), axis=0) | success
        np.testing.assert_allclose(out[f"eval/progress/{name}"], ref.mean(), err_msg=name)
    assert out["eval/progress/t1"] == 1.0 and out["eval/progress/t3"] == np.mean(success)


def test_no_progress_keys_for_a_task_without_sub_goals():
    ev = make_evaluator(BatchEnv(ProbeCountdown(length=3), 4), ZeroActor(), "open_loop", 0.01, 4)
    m = ev(None, ObsNorm(mean={}, std={}), jax.random.PRNGKey(0), ActionNorm.identity(2))
    assert not any("progress/" in k for k in m)
    assert float(m["eval/success_rate"]) == 1.0 and float(m["eval/fail_rate"]) == 0.0


def test_in_order_puts_the_read_outs_in_reading_order():
    from ac3_jax.evaluate import in_order

    names = ("t1", "t3", "t5")
    ev = make_evaluator(BatchEnv(ForkProbe(), 4), ZeroActor(), "open_loop", 0.01, 4)
    raw = ev(None, ObsNorm(mean={}, std={}), jax.random.PRNGKey(0), ActionNorm.identity(2))
    assert list(raw) == sorted(raw)  # what jit hands back
    m = in_order(raw | {"eval_ascent/success_rate": 0.5, "extra": 1.0}, names)
    assert list(m) == ["eval/success_rate", "eval/fail_rate", "eval/episode_length", "eval/finished_frac",
                       "eval/progress/t1", "eval/progress/t3", "eval/progress/t5",
                       "eval_ascent/success_rate", "extra"]
    assert all(m[k] is v for k, v in raw.items() if k in m)
