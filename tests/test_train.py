"""Trainer: no recompilation, a critic that learns a known Q, checkpoint round-trip, bit-for-bit
resume, corrupt checkpoints refused, bad configs refused, chunk-wise BC, the CLI smoke run."""

import dataclasses
import json
import os
import shutil
import subprocess
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ac3_jax import config as cfg_lib
from ac3_jax.checkpoint import Checkpointer, CheckpointError
from ac3_jax.config import AgentConfig, NetworkConfig, RewardConfig, TrainConfig, validate
from ac3_jax.checkpoint import FORMAT_VERSION
from ac3_jax.train import Trainer, train

from tests.probe_utils import make_benv, probe_demos, tiny_config

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def probe():
    env, mk = make_benv(6)
    return env, mk, probe_demos(env, 2)


def test_iteration_does_not_retrace(probe, tmp_path):
    env, mk, demos = probe
    tr = Trainer(tiny_config(tmp_path), mk, demos)
    ts, const, _ = tr.init(jax.random.PRNGKey(0))
    for _ in range(3):
        ts, m = tr.iteration(ts, const)
    jax.block_until_ready(m)
    assert tr.trace_count == 1
    assert tr.compile_count == 1  # no silent recompilation either (e.g. from eager-made inputs)
    assert int(ts.env_steps) == 3 * 4 * 2 and int(ts.agent.updates) == 3 * 4
    assert all(np.isfinite(np.asarray(v)).all() for v in m.values())


def test_critic_learns_known_q(probe, tmp_path):
    """probe_countdown: Q(s_t, A) = γ^(L-1-t) for every chunk (L = 6). λ_Q = 0 isolates the
    critic: with the Q term on, this tiny high-lr actor finds chunks where Q extrapolates upward
    and the bootstrapped targets inherit it (about +0.1 here; see experiments/NOTES.md)."""
    env, mk, demos = probe
    gamma = 0.9
    cfg = tiny_config(
        tmp_path, updates_per_iter=100, env_steps_per_iter=8, num_envs=4,
        network=NetworkConfig(hidden=32, gru=32, feature_dim=32, goal_dim=8),
        agent=AgentConfig(batch_size=64, chunk_len=4, nstep=2, gamma=gamma, critic_lr=3e-3,
                          actor_lr=1e-3, tau=0.05, lambda_q=0.0),
        reward=RewardConfig(shaping="none"),
    )
    tr = Trainer(cfg, mk, demos)
    ts, const, _ = tr.init(jax.random.PRNGKey(1))
    for _ in range(16):
        ts, m = tr.iteration(ts, const)
    # Q at the executed chunks of sampled transitions (demo and online) vs the known value.
    batch = tr._sample(ts.online, const, jax.random.PRNGKey(7))
    q = np.asarray(tr.agent.critic_apply(ts.agent.critic, batch.obs, batch.actions).min(0))
    want = gamma ** (env.length - 1 - np.asarray(batch.step))
    valid = np.asarray(batch.valid)
    assert valid.sum() > 32 and np.asarray(batch.source).min() == 0  # online samples included
    np.testing.assert_allclose(q[valid], want[valid], atol=0.08)


def _leaves(run_dir: Path, step: int, target):
    ck = Checkpointer(run_dir / "checkpoints")
    restored, meta = ck.restore(target, step)
    ck.close()
    return jax.tree.leaves(restored), meta


def test_checkpoint_resume_bit_for_bit(probe, tmp_path, monkeypatch):
    env, mk, demos = probe
    from ac3_jax import goal as goal_mod
    pretrains = []
    real_pretrain = goal_mod.pretrain
    monkeypatch.setattr(goal_mod, "pretrain", lambda *a, **k: pretrains.append(1) or real_pretrain(*a, **k))
    cfg_a = tiny_config(tmp_path / "a", total_env_steps=48, checkpoint_every=16)
    logs_a = []
    train(cfg_a, mk, demos, log=logs_a.append)
    startup = [l for l in logs_a if l.startswith("start-up: ")]
    assert len(startup) == 1 and [p.split(" ")[0] for p in startup[0][10:].split(", ")] == [
        "init", "lower", "goal", "eval", "step-0", "precompile", "first"], startup
    run_a = Path(cfg_a.run_dir)
    steps = sorted(int(p.name) for p in (run_a / "checkpoints").iterdir() if p.name.isdigit())
    assert steps[-1] == 48 and 32 in steps
    # Second run: copy A's folder, drop the final checkpoint, resume from the middle one.
    run_b = tmp_path / "b" / "run"
    shutil.copytree(run_a, run_b)
    shutil.rmtree(run_b / "checkpoints" / "48")
    cfg_b = dataclasses.replace(cfg_a, run_dir=str(run_b), resume=True)
    logs_b = []
    assert len(pretrains) == 1  # run A pre-trained its goal net
    summary_b = train(cfg_b, mk, demos, log=logs_b.append)
    assert len(pretrains) == 1  # the resume did not: the checkpoint brings the goal net and bank
    # one start-up line: a resumed run restores and runs no step-0 evaluation
    startup = [l for l in logs_b if l.startswith("start-up: ")]
    assert len(startup) == 1 and [p.split(" ")[0] for p in startup[0][10:].split(", ")] == [
        "init", "restore", "lower", "eval", "precompile", "first"], startup
    # The log is continued, not duplicated, and the summary still sees the earlier evaluations.
    rows = [json.loads(l) for l in (run_b / "metrics.jsonl").read_text().splitlines()]
    keys = [(r["kind"], r["step"]) for r in rows]
    assert len(keys) == len(set(keys))
    summary_a = json.loads((run_a / "summary.json").read_text())
    assert summary_b["success_last3_mean"] == summary_a["success_last3_mean"]
    tr = Trainer(cfg_a, mk, demos)
    target = tr.init(jax.random.PRNGKey(0))[:2]
    la, meta = _leaves(run_a, 48, target)
    lb, _ = _leaves(run_b, 48, target)
    assert meta["config"]["task"] == "probe_countdown" and meta["format_version"] == FORMAT_VERSION
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # A fresh (non-resume) run into a folder with checkpoints is refused, nothing overwritten.
    with pytest.raises(ValueError, match="--resume"):
        train(dataclasses.replace(cfg_a, resume=False), mk, demos)
    # A checkpoint whose goal bank was encoded with another latent form is refused by name.
    raw = dataclasses.replace(cfg_b, network=dataclasses.replace(cfg_b.network, goal_latent="raw"))
    with pytest.raises(ValueError, match=r"network\.goal_latent='unit'"):
        train(raw, mk, demos)


def test_restored_state_runs_the_same_compiled_iteration(probe, tmp_path):
    """A restored state is a like-for-like argument of the jitted iteration: same avals and
    shardings as a fresh init, so a resumed run compiles nothing new. (Orbax's own device
    restore returns committed arrays; jit lowers those with explicit shardings, a different
    program, and every resumed run compiled its iteration again.)"""
    env, mk, demos = probe
    tr = Trainer(tiny_config(tmp_path), mk, demos)
    ts, const, _ = tr.init(jax.random.PRNGKey(0))
    ck = Checkpointer(tmp_path / "ck")
    ck.save(1, (ts, const), {})
    (ts2, const2), _ = ck.restore((ts, const))
    assert tr._iteration.lower(ts2, const2).as_text() == tr._iteration.lower(ts, const).as_text()
    ts, m = tr.iteration(ts, const)
    ts2, m2 = tr.iteration(ts2, const2)
    jax.block_until_ready((m, m2))
    assert tr.compile_count == 1
    for a, b in zip(jax.tree.leaves(m), jax.tree.leaves(m2)):  # and it computes the same thing
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    ck.close()


def test_corrupt_checkpoint_refused(probe, tmp_path):
    env, mk, demos = probe
    cfg = tiny_config(tmp_path, total_env_steps=16, checkpoint_every=16)
    train(cfg, mk, demos, log=lambda s: None)
    # A checkpoint of a different structure (another chunk length) is refused.
    bad = dataclasses.replace(cfg, resume=True, agent=AgentConfig(batch_size=8, chunk_len=3, nstep=2))
    with pytest.raises(CheckpointError, match="does not match"):
        train(bad, mk, demos)
    # Damage every data file of the saved state: refused too.
    ck_dir = Path(cfg.run_dir) / "checkpoints" / "16"
    n = 0
    for p in (ck_dir / "state").rglob("*"):
        if p.is_file():
            p.write_bytes(b"\x00garbage")
            n += 1
    assert n > 0
    with pytest.raises(CheckpointError, match="corrupt or incomplete"):
        train(dataclasses.replace(cfg, resume=True), mk, demos)


@pytest.mark.parametrize(
    "change, field",
    [
        (dict(agent=AgentConfig(chunk_len=4, nstep=5)), "agent.nstep"),
        (dict(agent=AgentConfig(critic_lr=-1.0)), "agent.critic_lr"),
        (dict(num_envs=0), "num_envs"),
        (dict(buffer_size=64, agent=AgentConfig(batch_size=128, chunk_len=4, nstep=2)), "batch_size"),
        (dict(reward=RewardConfig(shaping="quadratic")), "reward.shaping"),
        (dict(execution="closed"), "execution"),
        (dict(augment_impl="roll"), "augment_impl"),
        (dict(network=NetworkConfig(ln_impl="apex")), "network.ln_impl"),
        (dict(network=NetworkConfig(goal_latent="cosine")), "network.goal_latent"),
        (dict(network=NetworkConfig(conv_padding="valid")), "network.conv_padding"),
        (dict(network=NetworkConfig(pad_input_channels=-8)), "network.pad_input_channels"),
        (dict(network=NetworkConfig(view_towers="vmap", pad_input_channels=8)), "network.pad_input_channels"),
        (dict(actor_demo_fraction=0.5), "actor_demo_fraction"),  # needs actor_batch='success'
        (dict(actor_demo_fraction=1.5, agent=AgentConfig(actor_batch="success")), "actor_demo_fraction"),
        (dict(method="bc", agent=AgentConfig(act_ascent_steps=2)), "agent.act_ascent_steps"),
        (dict(agent=AgentConfig(act_ascent_eta=-0.1)), "agent.act_ascent_eta"),
        (dict(agent=AgentConfig(act_ascent_after=-1)), "agent.act_ascent_after"),
        (dict(presample_block=3), "presample_block"),  # 3 does not divide the 256 updates
        (dict(presample_block=-1), "presample_block"),
        (dict(execution="open_loop", open_loop_steps=17), "open_loop_steps"),  # C = 16
        (dict(execution="open_loop", open_loop_steps=-2), "open_loop_steps"),
        (dict(open_loop_steps=4), "open_loop_steps"),  # needs execution='open_loop'
    ],
)
def test_bad_config_names_field(change, field):
    cfg = dataclasses.replace(TrainConfig(num_envs=2, buffer_size=1000), **change)
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        validate(cfg)


def test_unknown_task_and_preset():
    with pytest.raises(ValueError, match="valid tasks"):
        validate(TrainConfig(task="nope"), ("a", "b"))
    with pytest.raises(ValueError, match="available presets"):
        cfg_lib.load_preset("does_not_exist")


def test_bc_method_trains_actor_only(probe, tmp_path):
    env, mk, demos = probe
    cfg = tiny_config(tmp_path, method="bc", total_env_steps=40, updates_per_iter=20)
    summary = train(cfg, mk, demos, log=lambda s: None)
    assert summary["env_steps"] == 0 and summary["updates"] == 40
    rows = [json.loads(l) for l in (Path(cfg.run_dir) / "metrics.jsonl").read_text().splitlines()]
    train_rows = [r for r in rows if r["kind"] == "train"]
    assert train_rows and "critic/loss" not in train_rows[-1]
    assert train_rows[-1]["actor/bc_loss"] < train_rows[0]["actor/bc_loss"]


def test_make_train_smoke(tmp_path):
    """The README's command with the smoke preset, through make (installs nothing: .venv exists)."""
    run_dir = tmp_path / "smoke"
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    out = subprocess.run(
        ["make", "-s", "train", "TASK=probe_countdown", "PRESET=smoke",
         f"ARGS=--run-dir {run_dir}"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=900,
    )
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-4000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["task"] == "probe_countdown" and summary["retraces"] == 1
    assert summary["compiles"] == 1
    for f in ("metrics.jsonl", "train.csv", "eval.csv", "config.json"):
        assert (run_dir / f).exists(), f
    assert any((run_dir / "tb").iterdir())


@pytest.mark.parametrize("sharing, net_options", [
    ("separate", {}), ("critic", {}), ("joint", {}),
    ("joint", {"conv_padding": "symmetric", "pad_input_channels": 16})])
def test_pixel_training_smoke(tmp_path, sharing, net_options):
    """Pixel mode end to end on the probe's 8×8 camera: frame stacking at acting and sampling
    time, RandomShift, the multi-view CNN in actor, critics and goal net (or one CNN for actor
    and critics, network.encoder_sharing='critic' or 'joint'); finite metrics. The last case
    also runs the pixel-speed options network.conv_padding and network.pad_input_channels
    through the trainer."""
    from envs.core import BatchEnv
    from envs.demo_store import _probe_demos, to_padded_arrays
    from envs.tasks.probe import ProbeCountdown
    from ac3_jax.train import DemoArrays

    env = ProbeCountdown(length=6, obs="pixels")
    demos = DemoArrays(**to_padded_arrays(_probe_demos(2, 0, {"length": 6, "obs": "pixels"})))
    assert demos.obs["pixels"].dtype == np.uint8 and demos.obs["pixels"].shape[2:] == (1, 8, 8, 3)
    cfg = tiny_config(tmp_path, obs="pixels", frame_stack=3, augment_pad=1, total_env_steps=16)
    cfg = dataclasses.replace(cfg, network=dataclasses.replace(cfg.network, encoder_sharing=sharing, **net_options))
    tr = Trainer(cfg, lambda n: BatchEnv(env, n), demos)
    ts, const, _ = tr.init(jax.random.PRNGKey(0))
    # The actor's first conv sees 3 frames x 3 colours.
    assert ts.agent.actor["encoder"]["views"]["conv0"]["kernel"].shape[-2] == 9
    critic_has_cnn = any("views" in jax.tree_util.keystr(p) for p, _ in
                         jax.tree_util.tree_leaves_with_path(ts.agent.critic))
    assert critic_has_cnn == (sharing == "separate")
    enc0 = jax.device_get(ts.agent.actor["encoder"])  # the iteration donates ts
    for _ in range(2):
        ts, m = tr.iteration(ts, const)
    assert tr.compile_count == 1
    assert all(np.isfinite(np.asarray(v)).all() for v in m.values())
    # the encoder trains in both layouts (shared: from the TD loss)
    assert any(not np.allclose(x, y) for x, y in zip(jax.tree.leaves(enc0),
                                                     jax.tree.leaves(ts.agent.actor["encoder"])))
    ev = tr.evaluate(ts, const, jax.random.PRNGKey(1))
    assert float(ev["eval/success_rate"]) == 1.0  # every probe episode succeeds


def test_max_wall_s_stops_early_with_eval_and_checkpoint(probe, tmp_path):
    env, mk, demos = probe
    cfg = tiny_config(tmp_path, total_env_steps=4000, max_wall_s=1e-6)
    summary = train(cfg, mk, demos, log=lambda s: None)
    assert summary["stopped_early"] is True
    per_iter = cfg.num_envs * cfg.env_steps_per_iter
    assert summary["env_steps"] == per_iter  # one iteration, then the clock stops it
    rows = [json.loads(l) for l in (Path(cfg.run_dir) / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if r["kind"] == "eval"] == [0, per_iter]
    ck = Path(cfg.run_dir) / "checkpoints"
    assert sorted(int(p.name) for p in ck.iterdir() if p.name.isdigit()) == [per_iter]


def test_iteration_precompiled_in_background_compiles_once(probe, tmp_path, caplog):
    """precompile (default on): the iteration and the evaluator are compiled once each, by
    background threads started before the goal-net pre-training (whose parameters and bank
    then replace the placeholders of the same shapes), and the loop's calls reuse them (no
    second trace or compile); the results equal a run without it (the bit-for-bit resume test
    runs with it too)."""
    env, mk, demos = probe
    # shapes no other test compiles, so no in-memory cache entry can stand in for the compile
    kw = dict(total_env_steps=30, updates_per_iter=3, env_steps_per_iter=5, num_envs=3,
              eval_episodes=3)
    logs = []
    from ac3_jax import goal as goal_mod

    goal_mod._epoch.clear_cache()  # module-level: an earlier test's goal pre-training filled it
    jax.config.update("jax_log_compiles", True)
    try:
        with caplog.at_level("WARNING"):
            on = train(tiny_config(tmp_path / "on", **kw), mk, demos, log=logs.append)
    finally:
        jax.config.update("jax_log_compiles", False)
    msgs = [(r.threadName, r.getMessage()) for r in caplog.records]
    # lowered ("Compiling ...") once each in the main thread, the evaluator first and both
    # before the goal net's epoch; compiled by XLA once each, in their background threads
    lowered = [m.split(" ")[1] for t, m in msgs if m.startswith("Compiling jit(")
               and t == "MainThread" and m.split(" ")[1] in ("jit(run)", "jit(_iteration_impl)", "jit(_epoch)")]
    assert lowered == ["jit(run)", "jit(_iteration_impl)", "jit(_epoch)"], lowered
    assert [t for t, m in msgs if m.startswith("Compiling jit(") and t != "MainThread"] == []
    assert [t for t, m in msgs if "XLA compilation of jit(_iteration_impl)" in m] == ["precompile"]
    assert [t for t, m in msgs if "XLA compilation of jit(run)" in m] == ["precompile-eval"]
    # the goal net was pre-trained (its epoch program compiled) in the main thread, once
    assert [t for t, m in msgs if "XLA compilation of jit(_epoch)" in m] == ["MainThread"]
    startup = [l for l in logs if l.startswith("start-up: ")]
    assert [p.split(" ")[0] for p in startup[0][10:].split(", ")] == [
        "init", "lower", "goal", "eval", "step-0", "precompile", "first"], startup
    assert (on["retraces"], on["compiles"]) == (1, 1)
    off = train(tiny_config(tmp_path / "off", precompile=False, **kw), mk, demos, log=lambda s: None)
    for k in ("env_steps", "updates", "final_success_rate", "success_last3_mean"):
        assert on[k] == off[k]
    rows = [(tmp_path / d / "run" / "metrics.jsonl").read_text().splitlines() for d in ("on", "off")]
    def strip(lines):  # wall-clock fields differ
        return [{k: v for k, v in json.loads(l).items()
                 if not (k.startswith("time/") or k.endswith("_s"))} for l in lines]

    assert strip(rows[0]) == strip(rows[1])


def test_goal_pretraining_after_init_equals_init_with_it(probe, tmp_path):
    """``init(key, pretrain_goal=False)`` then ``pretrain_goal(key, ...)`` (train's order, so
    that the compiles start before the pre-training) gives the goal parameters and bank of
    ``init(key)``, with the placeholders' shapes and dtypes; the rest of the state is equal."""
    env, mk, demos = probe
    tr = Trainer(tiny_config(tmp_path), mk, demos)
    key = jax.random.PRNGKey(3)
    # traced first (as a notebook's eval_shape would): the demo frames cached by it stay
    # concrete, so the calls below do not meet a leaked tracer
    jax.eval_shape(lambda k: tr.init(k, pretrain_goal=False), key)
    assert all(isinstance(v, jax.Array) and not isinstance(v, jax.core.Tracer)
               for v in tr.demo_obs().values())
    ts_a, const_a, info_a = tr.init(key)
    ts_b, const_b, info_b = tr.init(key, pretrain_goal=False)
    assert info_b == {} and set(info_a) == {"goal/pretrain_s", "goal/loss_first", "goal/loss_last"}
    assert not np.any(np.asarray(const_b.goal_bank))  # the placeholder bank
    for x, y in zip(jax.tree.leaves(const_a.goal_params) + [const_a.goal_bank],
                    jax.tree.leaves(const_b.goal_params) + [const_b.goal_bank]):
        assert (x.shape, x.dtype) == (y.shape, y.dtype)
    params, bank, info = tr.pretrain_goal(key, const_b.goal_params, const_b.obs_norm)
    assert info["goal/loss_first"] == info_a["goal/loss_first"]
    assert info["goal/loss_last"] == info_a["goal/loss_last"]
    np.testing.assert_array_equal(np.asarray(bank), np.asarray(const_a.goal_bank))
    assert np.any(np.asarray(bank))
    for x, y in zip(jax.tree.leaves(params), jax.tree.leaves(const_a.goal_params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    rest = lambda ts, c: jax.tree.leaves((ts, c.replace(goal_params=None, goal_bank=None)))
    for x, y in zip(rest(ts_a, const_a), rest(ts_b, const_b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_vmapped_seeds_pretrain_goal_nets_as_single_runs(probe, tmp_path):
    """With anchor rewards on, the vmapped program pre-trains each seed's goal net after its
    background compiles have started, as train() does: each seed's goal parameters, bank and
    logged rows equal its single run's; the start-up line names the phase."""
    from ac3_jax.multiseed import train_seeds

    env, mk, demos = probe
    cfg = tiny_config(tmp_path, total_env_steps=16, checkpoint_every=16)
    singles = [train(dataclasses.replace(cfg, seed=s, run_dir=str(tmp_path / "one" / f"s{s}")),
                     mk, demos, log=lambda m: None) for s in (0, 1)]
    logs = []
    sums = train_seeds(dataclasses.replace(cfg, run_dir=str(tmp_path / "vm" / "s{seed}")), [0, 1],
                       mk, demos, log=logs.append)
    startup = [l for l in logs if l.startswith("start-up: ")]
    assert [p.rsplit(" ", 2)[0] for p in startup[0][10:].rsplit(" (total ", 1)[0].split(", ")] == [
        "init", "stack", "lower", "goal pre-training", "eval compile wait", "step-0 eval",
        "precompile wait", "first iteration"], startup
    target = Trainer(cfg, mk, demos).init(jax.random.PRNGKey(0), pretrain_goal=False)[:2]
    for s in (0, 1):
        assert sums[s]["compiles"] == 1 and sums[s]["success_last3_mean"] == singles[s]["success_last3_mean"]
        (_, c1), _ = Checkpointer(tmp_path / "one" / f"s{s}" / "checkpoints").restore(target, 16)
        (_, c2), _ = Checkpointer(tmp_path / "vm" / f"s{s}" / "checkpoints").restore(target, 16)
        assert np.any(np.asarray(c1.goal_bank))
        for x, y in zip(jax.tree.leaves((c1.goal_params, c1.goal_bank)),
                        jax.tree.leaves((c2.goal_params, c2.goal_bank))):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))  # per seed, unvmapped
        setup = [(tmp_path / d / f"s{s}" / "setup.csv").read_text() for d in ("one", "vm")]
        assert "goal/loss_last" in setup[0] and "goal/loss_last" in setup[1]


def _success_batch_trainer(probe, tmp_path, iterations):
    """A tiny trainer with the actor on its own success batch, after some iterations."""
    env, mk, demos = probe
    base = tiny_config(tmp_path, total_env_steps=64)
    cfg = dataclasses.replace(base, agent=dataclasses.replace(base.agent, actor_batch="success",
                                                              batch_size=64))
    tr = Trainer(cfg, mk, demos)
    ts, const, _ = tr.init(jax.random.PRNGKey(0))
    for _ in range(iterations):
        ts, _ = tr.iteration(ts, const)
    return cfg, tr, ts, const


def test_actor_batch_success_draws_only_successful_samples(probe, tmp_path):
    """With every online episode marked failed, the actor's own batch comes from the demos only
    (all successful), while the critic's batch still holds online samples."""
    env, mk, demos = probe
    cfg, tr, ts, const = _success_batch_trainer(probe, tmp_path, 4)
    online = ts.online.replace(success_table=jnp.zeros_like(ts.online.success_table))
    tables = tr._tables(online, const)
    key = jax.random.PRNGKey(3)
    actor_b = tr._sample(online, const, key, tables, success_only=True)
    critic_b = tr._sample(online, const, key, tables)
    assert bool(jnp.all(actor_b.valid & actor_b.success)) and bool(jnp.all(actor_b.source == 1))
    assert bool(jnp.any(critic_b.source == 0)) and not bool(jnp.all(critic_b.success))
    # and the whole loop runs with it: every actor sample counts in B_succ
    train(cfg, mk, demos, log=lambda s: None)
    rows = [json.loads(l) for l in (Path(cfg.run_dir) / "metrics.jsonl").read_text().splitlines()]
    assert all(r["actor/b_succ"] == 64 for r in rows if r["kind"] == "train")


def test_actor_demo_fraction_sets_the_demo_share_of_the_actor_batch_only(probe, tmp_path):
    """train.actor_demo_fraction: with every online episode marked successful, the actor's own
    batch takes that fraction from the demos (0 and 1 exactly, 0.25 within sampling noise),
    while the critic's batch is the same as without it."""
    env, mk, demos = probe
    cfg, tr, ts, const = _success_batch_trainer(probe, tmp_path, 2)
    online = ts.online.replace(success_table=jnp.ones_like(ts.online.success_table))
    tables = tr._tables(online, const)
    keys = jax.random.split(jax.random.PRNGKey(4), 8)
    critic_ref = tr._sample(online, const, keys[0], tables)
    for frac in (0.0, 0.25, 1.0):
        trf = Trainer(dataclasses.replace(cfg, actor_demo_fraction=frac), mk, demos)
        src = np.concatenate([np.asarray(trf._sample(online, const, k, tables, success_only=True).source)
                              for k in keys])
        share = float((src == 1).mean())
        if frac in (0.0, 1.0):
            assert share == frac
        else:
            assert abs(share - frac) < 0.08, share  # 512 draws: binomial std 0.019
        critic_b = trf._sample(online, const, keys[0], tables)
        for a, b in zip(jax.tree.leaves(critic_b), jax.tree.leaves(critic_ref)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_act_ascent_changes_the_collected_actions_only(probe, tmp_path):
    """agent.act_ascent_steps > 0: one compiled iteration, finite metrics, and the first
    collected actions differ from the same run's without ascent (same key, same initial state),
    taken at the same observations."""
    env, mk, demos = probe
    online = {}
    for s in (0, 2):
        cfg = tiny_config(tmp_path / str(s), agent=AgentConfig(batch_size=8, chunk_len=4, nstep=2,
                                                              act_ascent_steps=s, act_ascent_eta=0.05))
        tr = Trainer(cfg, mk, demos)
        ts, const, _ = tr.init(jax.random.PRNGKey(0))
        for _ in range(2):
            ts, m = tr.iteration(ts, const)
        assert tr.trace_count == 1 and tr.compile_count == 1
        assert all(np.isfinite(np.asarray(v)).all() for v in m.values())
        online[s] = ts.online
    for x, y in zip(jax.tree.leaves(online[0].obs), jax.tree.leaves(online[2].obs)):
        np.testing.assert_array_equal(np.asarray(x[0]), np.asarray(y[0]))  # row 0: the first step
    assert np.abs(np.asarray(online[0].action[0]) - np.asarray(online[2].action[0])).max() > 1e-3


def test_eval_ascent_adds_its_own_metrics_and_summary(probe, tmp_path):
    """eval_ascent_steps > 0: every eval row (single and seeds-vmapped) carries eval_ascent/*
    beside the paper's eval/* (unchanged: the same episodes as without it), the summary its
    last-3 mean, and the iteration still compiles once; the grid summary reads it."""
    from ac3_jax.multiseed import stack
    from experiments import run as xrun

    env, mk, demos = probe
    cfg = tiny_config(tmp_path, eval_ascent_steps=2, eval_ascent_eta=0.05)
    summary = train(cfg, mk, demos, log=lambda s: None)
    rows = [json.loads(l) for l in (Path(cfg.run_dir) / "metrics.jsonl").read_text().splitlines()]
    evals = [r for r in rows if r["kind"] == "eval"]
    assert len(evals) >= 3 and all("eval_ascent/success_rate" in r and "eval/success_rate" in r for r in evals)
    want = np.mean([r["eval_ascent/success_rate"] for r in evals[-3:]])
    assert summary["ascent_success_last3_mean"] == pytest.approx(want)
    assert summary["compiles"] == 1
    assert xrun.ascent_last3(xrun.eval_curve(Path(cfg.run_dir))) == pytest.approx(want)

    tr = Trainer(cfg, mk, demos)
    ts, const, _ = tr.init(jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(3)
    m = jax.device_get(tr.evaluate(ts, const, key))
    off = Trainer(dataclasses.replace(cfg, eval_ascent_steps=0), mk, demos)
    m_off = jax.device_get(off.evaluate(ts, const, key))
    assert sorted(m_off) == sorted(k for k in m if k.startswith("eval/"))
    for k, v in m_off.items():
        np.testing.assert_array_equal(np.asarray(m[k]), np.asarray(v))
    ts2 = [tr.init(jax.random.PRNGKey(i))[:2] for i in (0, 1)]
    sts, sconst = stack([t for t, _ in ts2]), stack([c for _, c in ts2])
    mv = jax.device_get(tr.vmapped_evaluate(sts, sconst, jax.random.split(key, 2)))
    assert sorted(mv) == sorted(m) and all(np.asarray(v).shape == (2,) for v in mv.values())


def test_eval_ascent_bad_config_names_field():
    for change, field in ((dict(method="bc", eval_ascent_steps=2), "eval_ascent_steps"),
                          (dict(eval_ascent_steps=-1), "eval_ascent_steps"),
                          (dict(eval_ascent_eta=0.0), "eval_ascent_eta")):
        with pytest.raises(ValueError, match=field):
            validate(dataclasses.replace(TrainConfig(num_envs=2, buffer_size=1000), **change))


@pytest.mark.parametrize("method,actor_batch", [("ac3", "shared"), ("ac3", "success"), ("bc", "shared")])
def test_presampled_batches_give_the_same_iterations(probe, tmp_path, method, actor_batch):
    """presample_block: the batches of k updates drawn at once (vmapped) give the same keys,
    batches, updates and metrics as one draw per update, bit for bit, and compile once."""
    env, mk, demos = probe
    kw = dict(method=method, updates_per_iter=4, agent=AgentConfig(batch_size=8, chunk_len=4, nstep=2,
                                                                  actor_batch=actor_batch))
    runs = []
    for k in (0, 2, 4):
        tr = Trainer(tiny_config(tmp_path / str(k), presample_block=k, **kw), mk, demos)
        ts, const, _ = tr.init(jax.random.PRNGKey(3))
        ms = []
        for _ in range(3):
            ts, m = tr.iteration(ts, const)
            ms.append(m)
        assert tr.compile_count == 1
        runs.append((ts, ms))
    (ts0, ms0), *rest = runs
    for ts, ms in rest:
        for a, b in zip(jax.tree.leaves(ts), jax.tree.leaves(ts0)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        for m, m0 in zip(ms, ms0):
            assert set(m) == set(m0)
            for key in m0:
                np.testing.assert_array_equal(np.asarray(m[key]), np.asarray(m0[key]))
    assert int(ts0.agent.updates) == 12
