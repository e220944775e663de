"""Human-like expert wrapper (envs/experts/human.py): clock, pauses, jitter, options.

CPU only. Most tests drive a fake expert through the pure-JAX probe env (compiles in seconds);
one checks the wrapper around the real reach_target_dual expert, one the demo pipeline.
"""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import demos as demos_mod
from envs.experts import make_expert
from envs.experts.common import rollout
from envs.experts.human import HUMAN_PRESET, HumanLike, resolve_human_options
from envs.tasks.probe import ProbeCountdown

T = 400
STEP_SCALE = 8192.0  # power of two: step / 8192 is exact in float32 and inside [-1, 1] for steps < 8192
BASE_ACTION = np.concatenate([np.linspace(-0.5, 0.5, 12), [0.999, -0.999], [0.3, 0.0]]).astype(np.float32)
OFF = {"speed": (1.0, 1.0), "pause_prob": 0.0, "jitter": 0.0}


class StepEcho:
    """Fake expert: a constant action whose last entry (right grip, never jittered) reports the
    step it was shown; its carry counts calls, and it checks it is given an int32 step."""

    def init(self, key, state):
        return {"calls": jnp.zeros((), jnp.int32)}

    def act(self, c, state):
        assert state.step.dtype == jnp.int32
        a = jnp.asarray(BASE_ACTION).at[15].set(state.step.astype(jnp.float32) / STEP_SCALE)
        return a, {"calls": c["calls"] + 1}


PROBE = ProbeCountdown(length=T, action_size=16)


def _actions(expert, seeds, num_steps=T):
    keys = jax.vmap(jax.random.key)(jnp.asarray(seeds, jnp.uint32))
    # the probe's episode ends at step T; the jitter tests read the action stream past it, so
    # the rollout keeps stepping instead of stopping at the first done
    out = jax.jit(jax.vmap(lambda k: rollout(PROBE, expert, k, num_steps, stop_when_done=False)["action"]))(keys)
    return np.asarray(out)


def _seen(actions):
    s = actions[..., 15] * STEP_SCALE
    assert np.array_equal(s, np.round(s))
    return s.astype(np.int64)


# (1) all effects off -> the inner expert's actions exactly ------------------------------------
def test_off_settings_reproduce_inner_expert_fake():
    plain = _actions(StepEcho(), [0, 1])
    wrapped = _actions(HumanLike(StepEcho(), PROBE, **OFF), [0, 1])
    np.testing.assert_array_equal(wrapped, plain)
    np.testing.assert_array_equal(_seen(wrapped), np.broadcast_to(np.arange(T), (2, T)))


def test_off_settings_reproduce_reach_expert():
    env = envs.make("reach_target_dual")
    plain, off = make_expert(env), make_expert(env, human=OFF)
    assert isinstance(off, HumanLike) and not isinstance(plain, HumanLike)

    def run(keys):
        f = lambda e: jax.vmap(lambda k: rollout(env, e, k, 40)["action"])(keys)  # noqa: E731
        return f(plain), f(off)

    keys = jax.vmap(jax.random.key)(jnp.asarray([5, 6], jnp.uint32))
    a_plain, a_off = (np.asarray(x) for x in jax.jit(run)(keys))
    np.testing.assert_array_equal(a_off, a_plain)  # bit for bit
    assert not np.allclose(a_plain[0], a_plain[1])


def test_preset_is_deterministic_given_key():
    a = _actions(HumanLike(StepEcho(), PROBE), [7, 7, 8])  # the preset: speed, pauses and jitter on
    np.testing.assert_array_equal(a[0], a[1])
    assert not np.allclose(a[0], a[2])
    assert not np.allclose(a[0], _actions(StepEcho(), [7])[0])


# (2) speed: the inner expert sees floor(speed * t) ----------------------------------------------
@pytest.mark.parametrize("speed", [0.5, 0.73, 1.37])
def test_fixed_speed_clock(speed):
    seen = _seen(_actions(HumanLike(StepEcho(), PROBE, speed=(speed, speed), pause_prob=0.0, jitter=0.0), [0, 1]))
    ref = np.floor(np.float32(speed) * np.arange(T, dtype=np.float32)).astype(np.int64)  # float32 like the wrapper
    assert [math.floor(speed * t) for t in range(T)] == ref.tolist()  # and like exact arithmetic here
    np.testing.assert_array_equal(seen, np.broadcast_to(ref, seen.shape))


def test_speed_is_per_seed_within_range():
    seen = _seen(_actions(HumanLike(StepEcho(), PROBE, speed=(0.6, 0.9), pause_prob=0.0, jitter=0.0), range(8)))
    rate = seen[:, -1] / (T - 1)
    assert np.all((rate > 0.6 - 0.01) & (rate <= 0.9))
    assert np.ptp(rate) > 0.05  # differs between seeds
    assert np.all(np.diff(seen, axis=1) >= 0) and np.all(np.diff(seen, axis=1) <= 1)


# (3) pauses hold the clock ----------------------------------------------------------------------
def test_pause_every_step_exact_pattern():
    # each advance is followed by a pause of exactly 3 steps: seen = 0, 1,1,1,1, 2,2,2,2, ...
    seen = _seen(_actions(HumanLike(StepEcho(), PROBE, speed=(1, 1), pause_prob=1.0, pause_len=(3, 3), jitter=0.0), [0]))
    ref = np.array([-(-t // 4) for t in range(T)])
    np.testing.assert_array_equal(seen[0], ref)


def test_random_pauses_hold_clock_for_drawn_lengths():
    lo, hi, p = 2, 5, 0.1
    seen = _seen(_actions(HumanLike(StepEcho(), PROBE, speed=(1, 1), pause_prob=p, pause_len=(lo, hi), jitter=0.0), range(6)))
    runs = []
    for s in seen:
        d = np.diff(s)
        assert set(np.unique(d)) <= {0, 1}
        # split into runs of held steps (d == 0); each run is preceded by an advance
        run = 0
        for x in d:
            if x == 0:
                run += 1
            elif run:
                runs.append(run)
                run = 0
        # (a trailing run may be cut by the episode end: ignored)
    runs = np.array(runs)
    assert len(runs) > 20
    assert set(runs.tolist()) == set(range(lo, hi + 1))  # lengths drawn from lo..hi, both included
    held = np.mean(np.diff(seen, axis=1) == 0)
    expected = p * (lo + hi) / 2 / (1 + p * (lo + hi) / 2)  # fraction of steps inside a pause
    assert abs(held - expected) < 0.08, (held, expected)


def test_no_pauses_when_prob_zero():
    seen = _seen(_actions(HumanLike(StepEcho(), PROBE, speed=(1, 1), pause_prob=0.0, pause_len=(50, 60), jitter=0.0), [3]))
    np.testing.assert_array_equal(seen[0], np.arange(T))


# (4) jitter -------------------------------------------------------------------------------------
@pytest.mark.parametrize("corr", [0.9, 0.0])
def test_jitter_ar1_on_continuous_dims_only(corr):
    sigma, n = 0.05, 4000
    a = _actions(HumanLike(StepEcho(), PROBE, speed=(1, 1), pause_prob=0.0, jitter=sigma, jitter_corr=corr), [0, 1], n)
    np.testing.assert_array_equal(a[..., 14], BASE_ACTION[14])  # grips untouched
    np.testing.assert_array_equal(_seen(a), np.broadcast_to(np.arange(n), (2, n)))
    assert np.all(np.abs(a) <= 1.0)
    assert a[..., 12].max() == 1.0 and a[..., 13].min() == -1.0  # clipped, not wrapped or rescaled
    noise = a[..., :12] - BASE_ACTION[:12]  # [seeds, n, 12], never clipped (|base| <= 0.5)
    assert abs(noise.std() / sigma - 1.0) < 0.1
    x = noise - noise.mean(axis=1, keepdims=True)
    lag1 = (x[:, 1:] * x[:, :-1]).sum() / (x * x).sum()
    assert abs(lag1 - corr) < 0.03, lag1
    # dims and seeds draw independent noise
    c = np.corrcoef(noise[0].T)
    assert np.abs(c[np.triu_indices(12, 1)]).max() < 0.25
    assert np.abs(np.corrcoef(noise[0, :, 0], noise[1, :, 0])[0, 1]) < 0.25


# (5) options ------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "bad, field",
    [
        ({"sped": (1, 1)}, "sped"),
        ({"speed": (1.2, 0.7)}, "speed"),
        ({"speed": (0.0, 1.0)}, "speed"),
        ({"speed": (-1.0, 1.0)}, "speed"),
        ({"speed": 1.0}, "speed"),
        ({"pause_prob": 1.5}, "pause_prob"),
        ({"pause_prob": -0.1}, "pause_prob"),
        ({"pause_len": (5, 3)}, "pause_len"),
        ({"pause_len": (0, 3)}, "pause_len"),
        ({"pause_len": (2.5, 3)}, "pause_len"),
        ({"jitter": -0.01}, "jitter"),
        ({"jitter": float("nan")}, "jitter"),
        ({"jitter_corr": 1.1}, "jitter_corr"),
        ({"jitter_corr": -0.5}, "jitter_corr"),
    ],
)
def test_bad_options_raise_naming_field(bad, field):
    with pytest.raises(ValueError, match=f"'{field}'"):
        resolve_human_options(bad)
    with pytest.raises(ValueError, match=f"'{field}'"):
        HumanLike(StepEcho(), PROBE, **bad)
    env = envs.make("reach_target_dual")
    with pytest.raises(ValueError, match=f"'{field}'"):
        make_expert(env, human=bad)


def test_make_expert_human_switch_and_options():
    env = envs.make("saucepan_to_hob")
    assert not isinstance(make_expert(env), HumanLike)  # off by default
    assert not isinstance(make_expert(env, human=None), HumanLike)
    with pytest.raises(ValueError, match="human"):
        make_expert(env, human="yes")
    e = make_expert(env, human={"jitter": 0.01}, hand="left")
    assert isinstance(e, HumanLike) and e.expert.hand == "left"
    assert e.options == {
        "hand": "left",
        "ik_iters": 6,
        "human": {**json.loads(json.dumps(HUMAN_PRESET)), "jitter": 0.01},
    }
    assert make_expert(env, human=True).options["human"] == json.loads(json.dumps(HUMAN_PRESET))


def test_generate_records_human_options():
    human = {"speed": [0.8, 0.8], "pause_prob": 0.05, "jitter": 0.01}
    d = demos_mod.generate(
        "reach_target_dual", num_demos=1, seed=0, max_attempts=2, batch_size=2,
        expert_options={"human": human}, allow_fewer=True,
    )
    assert len(d) == 1
    cfg = json.loads(d[0].config)
    assert cfg["expert_options"] == {"human": human}
    assert cfg["expert_resolved_options"] == {"human": {**json.loads(json.dumps(HUMAN_PRESET)), **human}}
