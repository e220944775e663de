"""Seeds vmapped in one process (ac3_jax.multiseed.train_seeds, the trainer's --seeds,
experiments.run --vmap-seeds): seed i of a vmapped run is the run train() makes with seed i (same
start state, same counters and evals, losses and final parameters to float rounding), the
vmapped iteration compiles once, every seed's folder is a single run's (config, metrics,
summary, a checkpoint that train(resume=True) and the diagnostics read), resume of the
vmapped run and its refusals, and a vmapped smoke grid. Runs that differ in agent.nstep
(train_members, a traced n): the same, through an ablation grid; members that differ in another
field are refused.

All runs use the smoke preset on probe_countdown with shaping none, as tests/test_experiments.py
does, and share one persistent compilation cache (tmp), so every program compiles once."""

import dataclasses
import importlib.util
import json
import shutil
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from ac3_jax.checkpoint import Checkpointer
from ac3_jax.metrics import read_jsonl
from ac3_jax.multiseed import (check_members, seed_configs, stack, train_members, train_seeds,
                               unstack)
from ac3_jax.train import (Trainer, build_config, build_task, main as train_main, main_members,
                           pop_seeds, train)
from experiments import run as xrun

ROOT = Path(__file__).resolve().parent.parent
ARGS = ["--preset", "smoke", "--task", "probe_countdown", "--reward.shaping", "none"]
QUIET = dict(log=lambda s: None)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    path = tmp_path_factory.mktemp("xla_cache")
    with xrun.compile_cache(str(path)):
        yield path


@pytest.fixture(scope="module")
def setup(cache):
    cfg = build_config(ARGS)
    _, mk, demos = build_task(cfg)
    return cfg, mk, demos


@pytest.fixture(scope="module")
def singles(setup, tmp_path_factory):
    cfg, mk, demos = setup
    out = tmp_path_factory.mktemp("singles")
    sums = [train(dataclasses.replace(cfg, seed=s, run_dir=str(out / f"s{s}")), mk, demos, **QUIET)
            for s in (0, 1)]
    return out, sums


@pytest.fixture(scope="module")
def vmapped(setup, tmp_path_factory):
    cfg, mk, demos = setup
    out = tmp_path_factory.mktemp("vmapped")
    sums = train_seeds(dataclasses.replace(cfg, run_dir=str(out / "s{seed}")), [0, 1], mk, demos,
                       **QUIET)
    return out, sums


def _rows(d: Path) -> list[dict]:
    return read_jsonl(Path(d) / "metrics.jsonl")


def _assert_rows_close(a: list[dict], b: list[dict], rel=1e-4):
    assert [(r["kind"], r["step"], sorted(r)) for r in a] == [(r["kind"], r["step"], sorted(r)) for r in b]
    for ra, rb in zip(a, b):
        for k, v in ra.items():
            if k in ("kind", "step") or k.startswith("time/") or k == "goal/pretrain_s":
                continue
            assert (v is None) == (rb[k] is None), (ra["kind"], ra["step"], k)
            if v is not None:
                assert rb[k] == pytest.approx(v, rel=rel, abs=1e-6), (ra["kind"], ra["step"], k)


def _ckpt_leaves(run_dir: Path, target, step=None):
    ck = Checkpointer(Path(run_dir) / "checkpoints")
    try:
        state, _ = ck.restore(target, step)
    finally:
        ck.close()
    return jax.tree.leaves(state)


def _assert_leaves_close(la, lb):
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape and x.dtype == y.dtype
        if np.issubdtype(x.dtype, np.floating):
            # Rounding of a sum scales with its terms, not its result: with the custom GRU
            # backward, one 16-entry leaf whose largest entry is 1.8e3 had an entry of -4.53 that
            # differed by 7e-4 (1.5e-4 relative) between the vmapped and the single program, so
            # the absolute tolerance grows with the leaf's scale (1e-6 of its largest entry,
            # ~10 float32 epsilons).
            scale = float(np.abs(y).max()) if y.size else 0.0
            np.testing.assert_allclose(x, y, rtol=1e-4, atol=max(1e-5, 1e-6 * scale))
        else:
            np.testing.assert_array_equal(x, y)


@pytest.fixture(scope="module")
def target(setup):
    cfg, mk, demos = setup
    return Trainer(cfg, mk, demos).init(jax.random.PRNGKey(0))[:2]


def test_vmapped_seeds_match_single_runs(singles, vmapped, target):
    """The key property: seed i of the vmapped run is train() with seed i."""
    s_dir, s_sums = singles
    v_dir, v_sums = vmapped
    for s, (a, b) in enumerate(zip(s_sums, v_sums)):
        assert set(b) == set(a) | {"vmapped_seeds"} and b["vmapped_seeds"] == 2
        for k in ("task", "method", "seed", "steps", "updates", "env_steps", "final_success_rate",
                  "success_last3_mean", "stopped_early", "retraces", "compiles"):
            assert b[k] == a[k], k
        assert (b["seed"], b["env_steps"], b["updates"], b["retraces"], b["compiles"]) == (s, 32, 16, 1, 1)
        _assert_rows_close(_rows(s_dir / f"s{s}"), _rows(v_dir / f"s{s}"))
        ca = json.loads((s_dir / f"s{s}" / "config.json").read_text())
        cb = json.loads((v_dir / f"s{s}" / "config.json").read_text())
        assert cb["seed"] == s and cb["run_dir"] == str(v_dir / f"s{s}")
        assert {**ca, "run_dir": None} == {**cb, "run_dir": None}
        for f in ("metrics.jsonl", "train.csv", "eval.csv", "summary.json"):
            assert (v_dir / f"s{s}" / f).exists(), f
        assert any((v_dir / f"s{s}" / "tb").iterdir())
        # final parameters, optimiser state, replay, env state, counters: the same run
        _assert_leaves_close(_ckpt_leaves(s_dir / f"s{s}", target), _ckpt_leaves(v_dir / f"s{s}", target))
    # the two seeds are different runs
    la, lb = (_ckpt_leaves(v_dir / f"s{s}", target) for s in (0, 1))
    assert any(not np.allclose(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb)
               if np.issubdtype(np.asarray(x).dtype, np.floating))


def test_stacked_start_and_no_recompilation(setup):
    """Seed i's slice of the stacked state is train()'s start state for seed i, bit for bit;
    the vmapped iteration traces and compiles once over 3 iterations."""
    cfg, mk, demos = setup
    tr = Trainer(cfg, mk, demos)
    inits = [tr.init(jax.random.split(jax.random.PRNGKey(s))[0])[:2] for s in (0, 1)]
    ts, const = stack([tuple(x) for x in inits])
    for i in (0, 1):
        for x, y in zip(jax.tree.leaves(unstack((ts, const), i)), jax.tree.leaves(inits[i])):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    for _ in range(3):
        ts, m = tr.vmapped_iteration(ts, const)
    jax.block_until_ready(m)
    assert tr.vmapped_trace_count == 1 and tr.vmapped_compile_count == 1
    assert tr.compile_count == 0  # the single-seed iteration was never built
    per_iter = cfg.num_envs * cfg.env_steps_per_iter
    assert np.asarray(ts.env_steps).tolist() == [3 * per_iter] * 2
    assert np.asarray(ts.agent.updates).tolist() == [3 * cfg.updates_per_iter] * 2
    assert all(np.asarray(v).shape[0] == 2 and np.isfinite(np.asarray(v)).all() for v in m.values())


def test_seed_configs_and_run_folders(setup, tmp_path):
    cfg, _, _ = setup
    assert [c.resolved_run_dir() for c in seed_configs(dataclasses.replace(cfg, run_dir=""), [3, 4])] == \
        [Path("runs/probe_countdown-ac3-s3"), Path("runs/probe_countdown-ac3-s4")]
    cs = seed_configs(cfg, [0, 2], run_dirs=[tmp_path / "a", tmp_path / "b"])
    assert [(c.seed, c.run_dir) for c in cs] == [(0, str(tmp_path / "a")), (2, str(tmp_path / "b"))]
    with pytest.raises(ValueError, match="seed"):  # one folder for two seeds
        seed_configs(dataclasses.replace(cfg, run_dir=str(tmp_path / "x")), [0, 1])
    with pytest.raises(ValueError, match="repeat"):
        seed_configs(cfg, [1, 1])


def test_seed_folder_continues_as_single_run(setup, vmapped, tmp_path, target):
    """A vmapped seed's folder resumes with train(resume=True) and is read by the diagnostics
    and the grid's readers like a single run's."""
    cfg, mk, demos = setup
    v_dir, v_sums = vmapped
    run = tmp_path / "s1"
    shutil.copytree(v_dir / "s1", run)
    shutil.rmtree(run / "checkpoints" / "32")
    cfg1 = dataclasses.replace(cfg, seed=1, run_dir=str(run), resume=True)
    summary = train(cfg1, mk, demos, **QUIET)
    assert (summary["env_steps"], summary["updates"], summary["steps"]) == (32, 16, 32)
    assert "vmapped_seeds" not in summary
    assert summary["success_last3_mean"] == v_sums[1]["success_last3_mean"]
    keys = [(r["kind"], r["step"]) for r in _rows(run)]
    assert len(keys) == len(set(keys)) and ("eval", 32) in keys
    _assert_rows_close(_rows(v_dir / "s1"), _rows(run))
    _assert_leaves_close(_ckpt_leaves(v_dir / "s1", target), _ckpt_leaves(run, target))

    spec = importlib.util.spec_from_file_location("_qdiag_ms", ROOT / "experiments" / "notebooks" / "qdiag.py")
    qdiag = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = qdiag  # dataclasses look their module up there
    spec.loader.exec_module(qdiag)
    r = qdiag.restore_latest(v_dir / "s0")
    assert r.step == 32 and r.cfg.seed == 0 and int(r.ts.env_steps) == 32
    assert qdiag.load_metrics(v_dir / "s0")["eval"]["step"].tolist() == [0, 16, 32]


def _assert_startup_line(logs, phases):
    """One start-up line, naming ``phases`` in order, each >= 0 s, summing to its total."""
    lines = [l for l in logs if l.startswith("start-up: ")]
    assert len(lines) == 1, logs
    body, total = lines[0][len("start-up: "):].rsplit(" (total ", 1)
    parts = [p.rsplit(" ", 2) for p in body.split(", ")]
    assert tuple(p[0] for p in parts) == phases
    secs = [float(p[1]) for p in parts]
    assert all(s >= 0 for s in secs) and all(p[2] == "s" for p in parts)
    assert abs(sum(secs) - float(total.removesuffix(" s)"))) <= 0.05 * len(secs) + 1e-9


def test_vmapped_resume_continues_and_refuses_mismatch(setup, vmapped, tmp_path, target):
    cfg, mk, demos = setup
    v_dir, v_sums = vmapped
    res = tmp_path / "res"
    shutil.copytree(v_dir, res)
    for s in (0, 1):
        shutil.rmtree(res / f"s{s}" / "checkpoints" / "32")
    base = dataclasses.replace(cfg, run_dir=str(res / "s{seed}"))
    # without --resume a folder with checkpoints is refused, as train() refuses it
    with pytest.raises(ValueError, match="--resume"):
        train_seeds(base, [0, 1], mk, demos, **QUIET)
    logs = []
    sums = train_seeds(dataclasses.replace(base, resume=True), [0, 1], mk, demos, log=logs.append)
    assert sum("resumed from" in l and "at step 16" in l for l in logs) == 2
    _assert_startup_line(logs, ("init", "restore", "stack", "lower", "eval compile wait",
                                "precompile wait", "first iteration"))
    for s, (a, b) in enumerate(zip(v_sums, sums)):
        assert (b["seed"], b["env_steps"], b["updates"], b["vmapped_seeds"]) == (s, 32, 16, 2)
        assert b["retraces"] == 1 and b["compiles"] == 1  # restored inputs: still one executable
        assert b["success_last3_mean"] == a["success_last3_mean"]
        keys = [(r["kind"], r["step"]) for r in _rows(res / f"s{s}")]
        assert len(keys) == len(set(keys))
        _assert_rows_close(_rows(v_dir / f"s{s}"), _rows(res / f"s{s}"))
        _assert_leaves_close(_ckpt_leaves(v_dir / f"s{s}", target), _ckpt_leaves(res / f"s{s}", target))

    # seeds at different checkpoint steps, or one without any: refused, naming folders and steps
    odd = tmp_path / "odd"
    shutil.copytree(v_dir, odd)
    shutil.rmtree(odd / "s1" / "checkpoints" / "32")
    cfg_odd = dataclasses.replace(cfg, run_dir=str(odd / "s{seed}"), resume=True)
    with pytest.raises(ValueError, match=r"same latest checkpoint") as e:
        train_seeds(cfg_odd, [0, 1], mk, demos, **QUIET)
    assert f"{odd / 's0'} (seed 0): step 32" in str(e.value)
    assert f"{odd / 's1'} (seed 1): step 16" in str(e.value)
    shutil.rmtree(odd / "s1" / "checkpoints")
    with pytest.raises(ValueError, match="s1 \\(seed 1\\): no checkpoint"):
        train_seeds(cfg_odd, [0, 1], mk, demos, **QUIET)


def test_grid_vmap_seeds(cache, singles, tmp_path):
    """experiments.run --vmap-seeds: one train_seeds call for both seeds (the trainer's
    --seeds), run folders, markers and summary as the sequential grid makes them."""
    s_dir, s_sums = singles
    argv = ["--name", "g", "--tasks", "probe_countdown", "--methods", "ac3", "--seeds", "0", "1",
            "--preset", "smoke", "--set", "reward.shaping=none", "--out-root", str(tmp_path),
            "--compile-cache", str(cache), "--vmap-seeds"]
    assert [[sp.folder for sp in g] for g in xrun.group_specs(xrun.plan(xrun.build_parser().parse_args(argv))[1])] \
        == [["probe_countdown-ac3-s0", "probe_countdown-ac3-s1"]]
    res = xrun.main(argv)
    grid_dir = tmp_path / "g"
    folders = ["probe_countdown-ac3-s0", "probe_countdown-ac3-s1"]
    assert res["status"] == {f: "trained" for f in folders} and not res["failures"]
    for s, f in enumerate(folders):
        run = json.loads((grid_dir / f / "summary.json").read_text())
        assert (run["seed"], run["env_steps"], run["vmapped_seeds"]) == (s, 32, 2)
        assert run["success_last3_mean"] == s_sums[s]["success_last3_mean"]
        cfg = json.loads((grid_dir / f / "config.json").read_text())
        assert cfg["seed"] == s and cfg["reward"]["shaping"] == "none" and cfg["run_dir"] == str(grid_dir / f)
        marker = xrun.read_marker(grid_dir / f)
        assert marker["seed"] == s and marker["overrides"] == {"reward.shaping": "none"}
        (att,) = marker["attempts"]
        assert "finished" in att and att["vmapped_with"] == folders
        assert att["argv"][att["argv"].index("--seeds") + 1:][:2] == ["0", "1"]
        _assert_rows_close(_rows(s_dir / f"s{s}"), _rows(grid_dir / f))
    (e,) = res["summary"]["entries"]
    assert e["seeds"] == [0, 1] and e["runs"] == folders
    assert e["success_per_seed"] == pytest.approx([x["success_last3_mean"] for x in s_sums])
    assert e["env_steps_per_seed"] == [32, 32] and e["attempts_per_seed"] == [1, 1]
    assert res["summary"]["commands"] == [
        f"python -m experiments.run --name g --tasks probe_countdown --methods ac3 --seeds 0 1 "
        f"--preset smoke --set reward.shaping=none --out-root {tmp_path}"]
    assert "--vmap-seeds" in res["summary"]["last_invocation"]
    # re-running skips both finished runs
    again = xrun.main(argv)
    assert again["status"] == {f: "skipped" for f in folders}


def test_trainer_cli_seeds(tmp_path):
    """The trainer's --seeds (its vmapped run is what test_grid_vmap_seeds's grid calls): parsed
    out of the tyro arguments; a --run-dir without {seed}, or --seed with --seeds, is refused."""
    assert pop_seeds(["--task", "x", "--seeds", "0", "1", "--preset", "smoke"]) == \
        (["--task", "x", "--preset", "smoke"], [0, 1])
    assert pop_seeds(["--seeds=2,3", "--resume"]) == (["--resume"], [2, 3])
    assert pop_seeds(["--seed", "1"]) == (["--seed", "1"], None)
    for bad in (["--seeds", "--task", "x"], ["--seeds", "0", "0"], ["--seeds", "0", "--seeds", "1"]):
        with pytest.raises(ValueError, match="--seeds"):
            pop_seeds(bad)
    with pytest.raises(ValueError, match=r"\{seed\}"):
        train_main(ARGS + ["--seeds", "0", "1", "--run-dir", str(tmp_path / "one")])
    with pytest.raises(ValueError, match="--seeds"):
        train_main(ARGS + ["--seeds", "0", "1", "--seed", "2"])
    assert not (tmp_path / "one").exists()


def test_run_group_splits_by_checkpoint_step(tmp_path, monkeypatch):
    """--vmap-seeds bookkeeping without training: finished seeds are skipped; the others train
    together only when they resume from the same step (or start fresh together)."""
    argv = ["--name", "g", "--tasks", "probe_countdown", "--methods", "ac3", "--seeds", "0", "1",
            "2", "3", "4", "--preset", "smoke", "--out-root", str(tmp_path), "--vmap-seeds"]
    _, specs = xrun.plan(xrun.build_parser().parse_args(argv))
    (group,) = xrun.group_specs(specs)
    grid = tmp_path / "g"
    for sp, state in zip(group, ["ck16", "ck16", "ck32", "started", "finished"]):
        d = grid / sp.folder
        d.mkdir(parents=True)
        (d / "run.json").write_text(json.dumps({**sp.ident(), "attempts": [{"metrics_start_line": 0}]}))
        if state.startswith("ck"):
            (d / "checkpoints" / state[2:]).mkdir(parents=True)
        if state == "finished":
            (d / "summary.json").write_text("{}")
    calls = []
    monkeypatch.setattr(xrun, "_attempt", lambda items, argv, resume, log:
                        calls.append(([sp.seed for sp, _, _ in items], argv, resume)))
    status = xrun.run_group(group, grid, log=lambda s: None)
    assert status == {"probe_countdown-ac3-s0": "resumed", "probe_countdown-ac3-s1": "resumed",
                      "probe_countdown-ac3-s2": "resumed", "probe_countdown-ac3-s3": "trained",
                      "probe_countdown-ac3-s4": "skipped"}
    assert [(seeds, resume) for seeds, _, resume in calls] == [([0, 1], True), ([2], True), ([3], False)]
    a01, a2, a3 = (c[1] for c in calls)
    assert a01[a01.index("--seeds"):a01.index("--seeds") + 3] == ["--seeds", "0", "1"]
    assert a01[a01.index("--run-dir") + 1] == str(grid / "probe_countdown-ac3-s{seed}")
    assert "--seed" in a2 and "--seeds" not in a2 and a2[-1] == "--resume"
    assert a3[a3.index("--run-dir") + 1] == str(grid / "probe_countdown-ac3-s3") and "--resume" not in a3
    assert not (grid / "probe_countdown-ac3-s3" / "run.json").exists()  # started over, as run_one does


# ---- runs that differ in agent.nstep (a traced n) -------------------------------------------
NSTEP_ABLATION = [{"label": "ac3-n2", "overrides": {"agent.nstep": 2}},
                  {"label": "ac3-n4", "overrides": {"agent.nstep": 4}}]  # smoke: C = 4


@pytest.fixture(scope="module")
def nstep_grid(cache, tmp_path_factory):
    """An ablation of two variants that differ only in agent.nstep, with --vmap-seeds: one
    program (main_members → train_members with a traced n)."""
    out = tmp_path_factory.mktemp("nstep")
    (out / "ablations").mkdir()
    (out / "ablations" / "n.json").write_text(json.dumps(NSTEP_ABLATION))
    argv = ["--ablation", "n", "--name", "g", "--tasks", "probe_countdown", "--seeds", "0",
            "--preset", "smoke", "--set", "reward.shaping=none", "--out-root", str(out),
            "--compile-cache", str(cache), "--vmap-seeds"]
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(xrun, "ABLATION_DIR", out / "ablations")
        groups = xrun.group_specs(xrun.plan(xrun.build_parser().parse_args(argv))[1])
        res = xrun.main(argv)
        again = xrun.main(argv)
    return out / "g", groups, res, again


def test_members_with_different_nstep_match_single_runs(setup, singles, nstep_grid, tmp_path,
                                                        target):
    """Run i of a program whose runs differ in n is train() with its own (static) n: same rows,
    counters and final state to float rounding; one trace, one compile; each folder's config
    has its own n and its marker the run's own single-run argv."""
    cfg, mk, demos = setup
    s_dir, _ = singles
    grid_dir, groups, res, again = nstep_grid
    folders = ["probe_countdown-ac3-n2-s0", "probe_countdown-ac3-n4-s0"]
    assert [[sp.folder for sp in g] for g in groups] == [folders]
    assert res["status"] == {f: "trained" for f in folders} and not res["failures"]
    assert again["status"] == {f: "skipped" for f in folders}
    n4 = dataclasses.replace(cfg, seed=0, run_dir=str(tmp_path / "n4"),
                             agent=dataclasses.replace(cfg.agent, nstep=4))
    single = {2: (s_dir / "s0", None), 4: (tmp_path / "n4", train(n4, mk, demos, **QUIET))}
    for f, n in zip(folders, (2, 4)):
        run = json.loads((grid_dir / f / "summary.json").read_text())
        assert (run["env_steps"], run["updates"], run["vmapped_seeds"]) == (32, 16, 2)
        assert (run["retraces"], run["compiles"]) == (1, 1)
        assert json.loads((grid_dir / f / "config.json").read_text())["agent"]["nstep"] == n
        (att,) = xrun.read_marker(grid_dir / f)["attempts"]
        assert att["vmapped_with"] == folders and "finished" in att
        argv = att["argv"]
        assert argv[argv.index("--seed") + 1] == "0"
        assert argv[argv.index("--agent.nstep") + 1] == str(n)
        assert argv[argv.index("--run-dir") + 1] == str(grid_dir / f) and "--seeds" not in argv
        ref_dir, ref_sum = single[n]
        if ref_sum is not None:
            assert run["success_last3_mean"] == ref_sum["success_last3_mean"]
        _assert_rows_close(_rows(ref_dir), _rows(grid_dir / f))
        _assert_leaves_close(_ckpt_leaves(ref_dir, target), _ckpt_leaves(grid_dir / f, target))


def test_members_with_different_lambda_q_match_single_runs(setup, singles, tmp_path, target):
    """Runs that differ in agent.lambda_q (and seed) train as one program with λ_Q traced; each
    is train() with its own λ_Q: same rows and final state to float rounding, one compile."""
    cfg, mk, demos = setup
    s_dir, _ = singles
    lam = cfg.agent.lambda_q * 10.0
    a = dataclasses.replace(cfg, seed=0, run_dir=str(tmp_path / "lq_a"))
    b = dataclasses.replace(cfg, seed=1, run_dir=str(tmp_path / "lq_b"),
                            agent=dataclasses.replace(cfg.agent, lambda_q=lam))
    sums = train_members([a, b], mk, demos, **QUIET)
    assert [(r["retraces"], r["compiles"], r["vmapped_seeds"]) for r in sums] == [(1, 1, 2)] * 2
    assert json.loads((tmp_path / "lq_b" / "config.json").read_text())["agent"]["lambda_q"] == lam
    ref_b = dataclasses.replace(b, run_dir=str(tmp_path / "ref_b"))
    train(ref_b, mk, demos, **QUIET)
    for ref_dir, d in ((s_dir / "s0", tmp_path / "lq_a"), (tmp_path / "ref_b", tmp_path / "lq_b")):
        _assert_rows_close(_rows(ref_dir), _rows(d))
        _assert_leaves_close(_ckpt_leaves(ref_dir, target), _ckpt_leaves(d, target))
    # λ_Q matters here: seed 1 with the default λ_Q (singles) ends elsewhere
    la, lb = _ckpt_leaves(s_dir / "s1", target), _ckpt_leaves(tmp_path / "lq_b", target)
    assert not all(np.allclose(x, y, rtol=1e-4, atol=1e-5) for x, y in zip(la, lb)
                   if np.issubdtype(np.asarray(x).dtype, np.floating))


def test_lambda_q_ablation_is_one_vmapped_program():
    args = xrun.build_parser().parse_args(["--ablation", "lambda_q", "--seeds", "0", "1",
                                           "--vmap-seeds"])
    (group,) = xrun.group_specs(xrun.plan(args)[1])
    assert [sp.folder for sp in group] == [f"saucepan_to_hob-ac3-lq{v}-s{s}"
                                           for v in ("0", "0.1", "1", "4", "16") for s in (0, 1)]
    assert [sp.overrides["agent.lambda_q"] for sp in group[::2]] == [0.0, 0.1, 1.0, 4.0, 16.0]


def test_members_that_differ_in_another_field_are_refused(setup, tmp_path):
    cfg, mk, demos = setup
    a = dataclasses.replace(cfg, run_dir=str(tmp_path / "a"))
    b = dataclasses.replace(cfg, run_dir=str(tmp_path / "b"), seed=3, num_envs=4,
                            agent=dataclasses.replace(cfg.agent, nstep=4, chunk_len=8))
    msg = r"differ in num_envs \(\[2, 4\]\); agent.chunk_len \(\[4, 8\]\)$"
    with pytest.raises(ValueError, match=msg):
        train_members([a, b], mk, demos, **QUIET)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    ok = dataclasses.replace(b, num_envs=2, agent=dataclasses.replace(b.agent, chunk_len=4))
    check_members([a, ok])  # seed, run_dir and agent.nstep may differ
    with pytest.raises(ValueError, match="share run folders"):
        check_members([a, dataclasses.replace(a, agent=dataclasses.replace(a.agent, nstep=4))])
    with pytest.raises(ValueError, match="agent.nstep=8"):  # each run's n is validated
        train_members([a, dataclasses.replace(ok, agent=dataclasses.replace(cfg.agent, nstep=8))],
                      mk, demos, **QUIET)
    with pytest.raises(ValueError, match="reward.shaping"):  # main_members: before the task
        main_members([ARGS + ["--seed", "0", "--run-dir", str(tmp_path / "c")],
                      ARGS + ["--seed", "0", "--reward.shaping", "constant", "--agent.nstep", "4",
                              "--run-dir", str(tmp_path / "d")]])
    with pytest.raises(ValueError, match="--seed, not --seeds"):
        main_members([ARGS + ["--seeds", "0", "1", "--run-dir", str(tmp_path / "s{seed}")]])


def test_nC_ablation_is_two_vmapped_programs():
    """--vmap-seeds groups the nC ablation's C = 16 variants (and their seeds) into one program;
    4-4 changes shapes and is the other. Methods and other overrides still split groups."""
    args = xrun.build_parser().parse_args(["--ablation", "nC", "--seeds", "0", "1", "--vmap-seeds"])
    groups = xrun.group_specs(xrun.plan(args)[1])
    assert [[sp.folder for sp in g] for g in groups] == [
        [f"saucepan_to_hob-ac3-n{n}C16-s{s}" for n in (1, 4, 8, 16) for s in (0, 1)],
        ["saucepan_to_hob-ac3-n4C4-s0", "saucepan_to_hob-ac3-n4C4-s1"]]
    args = xrun.build_parser().parse_args(["--ablation", "nC", "--seeds", "0", "--vmap-seeds",
                                           "--set", "ac3-n8C16:agent.gamma=0.9"])
    assert [len(g) for g in xrun.group_specs(xrun.plan(args)[1])] == [3, 1, 1]


def test_vmapped_iteration_with_presampled_batches_matches(setup):
    """presample_block under the seeds' vmap: the same states and metrics as one draw per
    update (the CLI's --vmap-seeds path with the option on)."""
    cfg, mk, demos = setup
    k = cfg.updates_per_iter // 2  # two presampled blocks per iteration
    assert k >= 2 and cfg.updates_per_iter % k == 0
    outs = []
    for c in (cfg, dataclasses.replace(cfg, presample_block=k)):
        tr = Trainer(c, mk, demos)
        ts, const = stack([tuple(tr.init(jax.random.PRNGKey(s))[:2]) for s in (0, 1)])
        for _ in range(2):
            ts, m = tr.vmapped_iteration(ts, const)
        outs.append((ts, m))
    (ts0, m0), (ts1, m1) = outs
    for a, b in zip(jax.tree.leaves(ts1), jax.tree.leaves(ts0)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert set(m1) == set(m0)
    for key in m0:
        np.testing.assert_array_equal(np.asarray(m1[key]), np.asarray(m0[key]))
