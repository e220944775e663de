"""Scripted experts succeed in MJX (few seeds); demo generation, save / load and refusals.

CPU only. ``envs.demos`` caches its jitted batched rollout per (task, options), so the
generate / CLI calls below compile once per task (same batch size everywhere).
"""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import demos as demos_mod
from envs.experts import make_expert
from envs.experts.common import batched_rollout
from envs.tasks.probe import ProbeCountdown

N_REACH = 4
N_PAN = 3


@pytest.fixture(scope="module")
def reach_demos():
    d = demos_mod.generate("reach_target_dual", num_demos=N_REACH, seed=0, max_attempts=N_REACH, batch_size=N_REACH)
    return d, dict(demos_mod.generate.last_stats)


@pytest.fixture(scope="module")
def pan_demos():
    d = demos_mod.generate("saucepan_to_hob", num_demos=N_PAN, seed=0, max_attempts=N_PAN, batch_size=N_PAN)
    return d, dict(demos_mod.generate.last_stats)


def _check_demos(demos, task, max_steps, obs_sizes):
    for d in demos:
        assert d.task == task and d.success and d.format_version == demos_mod.FORMAT_VERSION
        L = d.length
        assert 1 <= L <= max_steps
        assert d.actions.shape == (L, 16) and d.actions.dtype == np.float32
        assert np.all(np.abs(d.actions) <= 1.0)
        assert d.rewards.shape == (L,)
        assert d.rewards[-1] == 1.0 and np.all(d.rewards[:-1] == 0.0)  # success terminates
        assert set(d.obs) == set(obs_sizes)
        for k, n in obs_sizes.items():
            assert d.obs[k].shape == (L + 1, n)
        cfg = json.loads(d.config)
        assert cfg["task"] == task and "versions" in cfg
    # demos differ from each other
    a0 = demos[0].actions
    for d in demos[1:]:
        n = min(len(a0), d.length)
        assert not np.allclose(a0[:n], d.actions[:n])


class _ActionEnds(ProbeCountdown):
    """Probe whose episode succeeds at the first step with action[0] > 0.5 (or at ``length``)."""

    def step(self, state, action):
        t = state.data + 1
        return self.finish_step(state, t, self._obs(t), (action[0] > 0.5) | (t >= self.length),
                                jnp.zeros((), bool))


class _StopAt:
    """Expert that ends the episode at a per-seed step in [2, 6]; actions carry the step."""

    def init(self, key, state):
        return {"stop": jax.random.randint(key, (), 2, 7)}

    def act(self, c, state):
        t = state.step + 1
        a = jnp.stack([(t >= c["stop"]).astype(jnp.float32), t.astype(jnp.float32) / 16.0])
        return a, c


def test_rollout_stops_at_done_and_keeps_every_entry_before():
    """The default rollout (a while loop that stops at the first done) records what the full
    scan records up to ``length``, zeros after it, also under vmap with members of different
    lengths (the finished ones frozen while the others step)."""
    env = _ActionEnds(length=10, action_size=2)
    keys = jax.vmap(jax.random.key)(jnp.arange(8, dtype=jnp.uint32))
    fast = jax.device_get(batched_rollout(env, _StopAt(), 10)(keys))
    full = jax.device_get(batched_rollout(env, _StopAt(), 10, stop_when_done=False)(keys))
    stops = np.asarray(jax.vmap(lambda k: _StopAt().init(jax.random.split(k)[1], None)["stop"])(keys))
    assert len(set(stops.tolist())) > 1  # the members really differ in length
    np.testing.assert_array_equal(fast["length"], stops)
    np.testing.assert_array_equal(full["length"], stops)
    assert fast["episode_success"].all() and full["episode_success"].all()
    for i, L in enumerate(stops):
        for k in ("action", "reward", "terminated", "truncated", "success"):
            np.testing.assert_array_equal(fast[k][i, :L], full[k][i, :L])
            assert not fast[k][i, L:].any()  # never stepped past the end
        np.testing.assert_array_equal(fast["obs"]["proprio"][i, : L + 1], full["obs"]["proprio"][i, : L + 1])
        assert not fast["obs"]["proprio"][i, L + 1:].any()
        assert full["action"][i, L:, 1].min() > 0  # the scan kept stepping
    np.testing.assert_array_equal(fast["action"][:, :, 1][fast["action"][:, :, 1] > 0] * 16.0,
                                  np.concatenate([np.arange(1, L + 1) for L in stops]))


def test_reach_expert_succeeds(reach_demos):
    demos, stats = reach_demos
    assert stats == {"attempts": N_REACH, "successes": N_REACH}  # every seed succeeded
    _check_demos(demos, "reach_target_dual", 100, {"proprio": 31, "privileged": 12})
    assert [d.seed for d in demos] == list(range(N_REACH))


def test_saucepan_expert_succeeds(pan_demos):
    demos, stats = pan_demos
    assert stats == {"attempts": N_PAN, "successes": N_PAN}
    _check_demos(demos, "saucepan_to_hob", 440, {"proprio": 31, "privileged": 30})
    for d in demos:
        priv = d.obs["privileged"]
        assert priv[-1, 27] == 1.0 and priv[-1, 28] == 0.0 and priv[-1, 29] == 0.0  # on hob, released
        assert np.any(priv[:, 28] + priv[:, 29] > 0)  # was held at some point
        # the default expert grasps with the right hand, and the config says so
        assert d.actions[:, 14].max() < 0 < d.actions[:, 15].max()  # left grip never closes
        assert np.all(priv[:, 28] == 0.0)  # the left hand never holds
        assert json.loads(d.config)["expert_resolved_options"]["hand"] == "right"


def test_saucepan_expert_varies_per_seed():
    """Default: always the right hand (the hand is unobservable, so a coin flip makes the demos
    bimodal: experiments/diagnostics/saucepan_bc.md); hand="random" keeps the coin flip. The
    rest of the plan varies per seed either way."""
    env = envs.make("saucepan_to_hob")
    keys = jax.random.split(jax.random.key(0), 16)
    s0 = jax.jit(env.reset)(jax.random.key(0))

    def plans_of(ex):
        return jax.jit(jax.vmap(lambda k: ex.init(k, s0)))(keys)

    default = make_expert(env)
    assert default.hand == "right" and default.options["hand"] == "right"
    p_def = plans_of(default)
    np.testing.assert_array_equal(np.asarray(p_def["side"]), 1)  # right hand on every key
    assert np.unique(np.round(np.asarray(p_def["times"][:, -1]), 3)).size == 16
    bases = np.asarray(p_def["bases"][:, 1])  # grasp pose varies per seed
    assert np.unique(np.round(bases, 4), axis=0).shape[0] == 16

    p_rand = plans_of(make_expert(env, hand="random"))
    sides = np.asarray(p_rand["side"])
    assert 0 < sides.sum() < 16  # both hands get used
    assert np.unique(np.round(np.asarray(p_rand["times"][:, -1]), 3)).size == 16
    # the hand draw does not change the timing draws
    np.testing.assert_allclose(np.asarray(p_rand["times"]), np.asarray(p_def["times"]))

    np.testing.assert_array_equal(np.asarray(plans_of(make_expert(env, hand="left"))["side"]), 0)
    for bad in ("middle", None):
        with pytest.raises(ValueError, match=r"hand must be one of \['left', 'right', 'random'\]"):
            make_expert(env, hand=bad)


def test_reach_demo_replays(reach_demos):
    """The recorded actions, replayed open loop through env.step, reproduce the success."""
    demos, _ = reach_demos
    env = envs.make("reach_target_dual")
    step = jax.jit(env.step)
    reset = jax.jit(env.reset)
    d = demos[0]
    s = reset(jax.random.split(jax.random.key(d.seed))[0])  # the env half of the rollout key
    np.testing.assert_allclose(s.obs["privileged"], d.obs["privileged"][0], atol=1e-6)
    for t in range(d.length):
        s = step(s, jnp.asarray(d.actions[t]))
    assert bool(s.success)


def test_save_load_roundtrip_and_refusals(tmp_path, reach_demos, pan_demos):
    demos, _ = reach_demos
    path = str(tmp_path / "reach.npz")
    demos_mod.save(path, demos)
    back = demos_mod.load(path, task="reach_target_dual")
    assert len(back) == len(demos)
    for a, b in zip(demos, back):
        assert a.seed == b.seed and a.length == b.length and a.config == b.config
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.rewards, b.rewards)
        for k in a.obs:
            np.testing.assert_array_equal(a.obs[k], b.obs[k])
    assert len(demos_mod.load(path)) == len(demos)  # task=None: no task check

    with pytest.raises(ValueError, match="task 'reach_target_dual', expected task 'saucepan_to_hob'"):
        demos_mod.load(path, task="saucepan_to_hob")

    # another format version
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["format_version"] = np.array(demos_mod.FORMAT_VERSION + 1)
    other = str(tmp_path / "v2.npz")
    np.savez(other, **arrays)
    with pytest.raises(ValueError, match="format version"):
        demos_mod.load(other, task="reach_target_dual")

    # truncated file
    raw = open(path, "rb").read()
    trunc = str(tmp_path / "trunc.npz")
    with open(trunc, "wb") as f:
        f.write(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="corrupt or truncated"):
        demos_mod.load(trunc)

    # garbage and foreign npz
    junk = str(tmp_path / "junk.npz")
    with open(junk, "wb") as f:
        f.write(b"not a zip file at all")
    with pytest.raises(ValueError, match="corrupt or truncated"):
        demos_mod.load(junk)
    foreign = str(tmp_path / "foreign.npz")
    np.savez(foreign, x=np.zeros(3))
    with pytest.raises(ValueError, match="not a demo file"):
        demos_mod.load(foreign)

    # demos of two tasks cannot share a file
    with pytest.raises(ValueError, match="several tasks"):
        demos_mod.save(str(tmp_path / "mixed.npz"), demos[:1] + pan_demos[0][:1])


def test_generate_argument_errors():
    with pytest.raises(ValueError, match="num_demos"):
        demos_mod.generate("reach_target_dual", num_demos=0)
    with pytest.raises(ValueError, match="max_attempts"):
        demos_mod.generate("reach_target_dual", num_demos=4, max_attempts=2)
    with pytest.raises(ValueError, match="valid tasks"):
        demos_mod.generate("nope", num_demos=1)


def test_cli(tmp_path, reach_demos):
    out = str(tmp_path / "cli" / "reach.npz")
    rc = demos_mod.main(
        ["--task", "reach_target_dual", "--num-demos", str(N_REACH), "--batch-size", str(N_REACH), "--out", out]
    )
    assert rc == 0 and os.path.exists(out)
    back = demos_mod.load(out, task="reach_target_dual")
    np.testing.assert_array_equal(back[0].actions, reach_demos[0][0].actions)  # deterministic


def test_cli_expert_options(tmp_path):
    """--expert-options reaches the expert and the file's config; bad JSON is refused."""
    out = str(tmp_path / "reach_h.npz")
    human = {"speed": [0.5, 0.5], "pause_prob": 0.0, "jitter": 0.0}
    rc = demos_mod.main(["--task", "reach_target_dual", "--num-demos", "1", "--max-attempts", "4",
                         "--out", out, "--expert-options", json.dumps({"human": human})])
    assert rc == 0
    d = demos_mod.load(out, task="reach_target_dual")[0]
    cfg = json.loads(d.config)
    assert cfg["expert_options"] == {"human": human}
    assert cfg["expert_resolved_options"]["human"]["speed"] in ([0.5, 0.5], (0.5, 0.5))
    for bad in ("{not json", "[1, 2]"):
        with pytest.raises(SystemExit):
            demos_mod.main(["--task", "reach_target_dual", "--out", out, "--expert-options", bad])


def test_reach_overshoot_moves_only_the_path_end_past_the_aim():
    """overshoot=d: the plan's end point moves d metres past the aim along via -> aim, nothing
    else in the plan changes; 0 is the original plan; out-of-range values are refused."""
    env = envs.make("reach_target_dual")
    keys = jax.random.split(jax.random.key(3), 8)
    s0 = jax.jit(env.reset)(jax.random.key(0))

    def plans_of(ex):
        return jax.tree.map(np.asarray, jax.jit(jax.vmap(lambda k: ex.init(k, s0)))(keys))

    base, over = plans_of(make_expert(env)), plans_of(make_expert(env, overshoot=0.05))
    for k in base:
        if k != "aim":
            np.testing.assert_array_equal(over[k], base[k])
    d = base["aim"] - base["via"]
    want = base["aim"] + 0.05 * d / np.linalg.norm(d, axis=-1, keepdims=True)
    np.testing.assert_allclose(over["aim"], want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(over["aim"] - base["aim"], axis=-1), 0.05, rtol=1e-4)
    for bad in (-0.01, 0.5, "far"):
        with pytest.raises(ValueError, match=r"overshoot=.*allowed: a number of metres in \[0, 0.3\]"):
            make_expert(env, overshoot=bad)
