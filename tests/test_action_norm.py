"""The agent's action space (agent.ActionNorm): the demo-range map against a NumPy reference,
and that the trainer trains on mapped demo actions, stores agent-space actions in replay and
steps the env (in training and in evaluation) with the env-space ones."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ac3_jax.agent import ActionNorm, ObsNorm, action_norm_from_demos
from ac3_jax.config import validate
from ac3_jax.evaluate import make_evaluator
from ac3_jax.train import Trainer
from envs.core import BatchEnv
from envs.tasks.probe import ProbeCountdown

from tests.probe_utils import probe_demos, tiny_config


def _reference(actions, valid, margin, min_half):
    a = actions[valid]
    lo, hi = a.min(0), a.max(0)
    lo, hi = lo - 0.5 * margin * (hi - lo), hi + 0.5 * margin * (hi - lo)
    lo, hi = np.maximum(lo, -1.0), np.minimum(hi, 1.0)
    return 0.5 * (lo + hi), np.maximum(0.5 * (hi - lo), min_half)


def test_action_norm_from_demos_matches_numpy():
    rng = np.random.default_rng(0)
    M = 200
    acts = np.stack([
        rng.uniform(0.10, 0.20, M),      # a narrow arm-like range
        rng.uniform(-1.0, 1.0, M),       # the full range: widening is cut at +-1
        np.sign(rng.normal(size=M)),     # a gripper at +-1
        np.full(M, 0.3),                 # never moved: the floor keeps the map invertible
    ], 1).astype(np.float32)
    valid = rng.uniform(size=M) < 0.7
    acts[~valid] = 5.0  # padding rows must not count
    an = action_norm_from_demos(jnp.asarray(acts), jnp.asarray(valid), 0.1, min_half=1e-2)
    mid, half = _reference(acts.astype(np.float64), valid, 0.1, 1e-2)
    np.testing.assert_allclose(np.asarray(an.mid), mid, atol=1e-6)
    np.testing.assert_allclose(np.asarray(an.half), half, atol=1e-6)
    assert an.mid.dtype == jnp.float32 and an.half.shape == (4,)
    # valid demo actions land inside the agent's [-1, 1] and come back exactly
    x = np.asarray(an.to_agent(jnp.asarray(acts[valid])))
    assert np.all(np.abs(x) <= 1.0 + 1e-6)
    assert np.abs(x[:, 0]).max() > 0.85  # the narrow dim now spans most of [-1, 1]
    np.testing.assert_allclose(np.asarray(an.to_env(jnp.asarray(x))), acts[valid], atol=1e-6)
    # the env never sees more than [-1, 1]
    assert float(jnp.abs(an.to_env(jnp.full((4,), 3.0))).max()) <= 1.0
    ident = ActionNorm.identity(4)
    np.testing.assert_array_equal(np.asarray(ident.to_env(jnp.asarray(acts[valid]))), acts[valid])


class RewardIsAction(ProbeCountdown):
    """probe_countdown whose reward is the first entry of the action it received."""

    def step(self, state, action):
        return super().step(state, action).replace(reward=action[0].astype(jnp.float32))


@pytest.mark.parametrize("mode", ["demo_minmax", "env"])
def test_trainer_steps_env_in_env_space(tmp_path, mode):
    env = RewardIsAction(length=6)
    demos = probe_demos(env, 2)
    demos = dataclasses.replace(demos, actions=0.5 + 0.3 * demos.actions)  # a narrow, offset range
    cfg = tiny_config(tmp_path, action_norm=mode)
    tr = Trainer(cfg, lambda n: BatchEnv(env, n), demos)
    ts, const, _ = tr.init(jax.random.PRNGKey(0))
    an = const.act_norm
    flat = demos.actions.reshape(-1, demos.actions.shape[-1])
    if mode == "env":
        np.testing.assert_array_equal(np.asarray(an.mid), 0.0)
        np.testing.assert_array_equal(np.asarray(an.half), 1.0)
    else:
        mid, half = _reference(flat.astype(np.float64), np.ones(len(flat), bool), 0.1, 1e-2)
        np.testing.assert_allclose(np.asarray(an.mid), mid, atol=1e-6)
        np.testing.assert_allclose(np.asarray(an.half), half, atol=1e-6)
    # the demo store holds agent-space actions (rows 0..L-1 of each demo)
    L = env.length
    stored = np.asarray(const.demos.action)[:L]  # [L, D, A]
    want = (np.swapaxes(demos.actions, 0, 1) - np.asarray(an.mid)) / np.asarray(an.half)
    np.testing.assert_allclose(stored, want, atol=1e-5)

    for _ in range(2):
        ts, _ = tr.iteration(ts, const)
    on = ts.online
    written = np.arange(on.capacity)[:, None] < int(on.ptr)
    rows = written & ~np.asarray(on.last)  # action rows: reward = env-space action[0]
    assert rows.sum() >= 4
    a_agent = np.asarray(on.action)[rows]
    a_env = np.clip(np.asarray(an.mid) + np.asarray(an.half) * a_agent, -1.0, 1.0)
    np.testing.assert_allclose(np.asarray(on.reward)[rows], a_env[:, 0], atol=1e-5)
    if mode == "demo_minmax":  # the two spaces differ here, so the check above can fail
        assert np.abs(a_env[:, 0] - a_agent[:, 0]).mean() > 0.05


class GateOnAction(ProbeCountdown):
    """One-step episodes: success iff the first action entry the env receives exceeds 0.25."""

    def step(self, state, action):
        t = state.data + 1
        ok = action[0] > 0.25
        return self.finish_step(state, t, self._obs(t), ok, ~ok)


class ZeroActor:
    def __init__(self, chunk_len, action_size):
        self.C, self.A = chunk_len, action_size

    def act(self, params, obs, key, explore=False):
        n = obs["proprio"].shape[0]
        return jnp.zeros((n, self.C, self.A), jnp.float32)


def test_evaluator_maps_actions_before_env_step():
    env = GateOnAction(length=1)
    ev = make_evaluator(BatchEnv(env, 4), ZeroActor(4, 2), "ensemble", 0.01, 4)
    key = jax.random.PRNGKey(0)
    an = ActionNorm(mid=jnp.array([0.5, 0.0]), half=jnp.array([0.1, 1.0]))
    on = ObsNorm(mean={}, std={})  # no normalisation
    assert float(ev(None, on, key, ActionNorm.identity(2))["eval/success_rate"]) == 0.0  # agent 0 = env 0
    assert float(ev(None, on, key, an)["eval/success_rate"]) == 1.0  # agent 0 = env 0.5


@pytest.mark.parametrize("change,field", [
    ({"action_norm": "minmax"}, "action_norm"),
    ({"action_norm_margin": -0.1}, "action_norm_margin"),
])
def test_bad_action_norm_names_field(tmp_path, change, field):
    with pytest.raises(ValueError, match=field):
        validate(tiny_config(tmp_path, **change))


class ZeroActorWithAscent(ZeroActor):
    """ZeroActor whose ``ascend_chunk`` moves every entry by steps · eta · critic (a scalar), so
    the evaluator's ascent plumbing (steps, eta and the critic it was handed) shows in the score."""

    def ascend_chunk(self, critic, obs, chunk, steps, eta):
        return chunk + steps * eta * critic


def test_ascent_evaluator_moves_each_chunk_with_the_critic_it_is_given():
    env = GateOnAction(length=1)  # success iff the first env action > 0.25
    agent = ZeroActorWithAscent(4, 2)
    plain = make_evaluator(BatchEnv(env, 4), agent, "open_loop", 0.01, 4)
    asc = make_evaluator(BatchEnv(env, 4), agent, "open_loop", 0.01, 4, ascent_steps=2)
    key, on, ident = jax.random.PRNGKey(0), ObsNorm(mean={}, std={}), ActionNorm.identity(2)
    m0 = plain(None, on, key, ident)
    assert float(m0["eval/success_rate"]) == 0.0 and not any(k.startswith("eval_ascent/") for k in m0)
    up = asc(None, on, key, ident, jnp.float32(1.5), jnp.float32(0.1))  # 0 + 2 · 0.1 · 1.5 = 0.3 > 0.25
    assert sorted(up) == ["eval_ascent/episode_length", "eval_ascent/fail_rate", "eval_ascent/finished_frac",
                          "eval_ascent/success_rate"]
    assert float(up["eval_ascent/success_rate"]) == 1.0 and float(up["eval_ascent/fail_rate"]) == 0.0
    down = asc(None, on, key, ident, jnp.float32(1.0), jnp.float32(0.1))  # 0.2: the env's fail rule ends it
    assert float(down["eval_ascent/success_rate"]) == 0.0 and float(down["eval_ascent/fail_rate"]) == 1.0
    with pytest.raises(ValueError, match="critic"):
        asc(None, on, key, ident)
    with pytest.raises(ValueError, match="critic"):
        plain(None, on, key, ident, jnp.float32(1.0), jnp.float32(0.1))
