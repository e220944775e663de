"""Diagnostics notebooks: a smoke run on probe_countdown, then q_diagnostics and compare_runs
executed top to bottom with nbclient (through experiments/notebooks/run_notebook.py); the figures
and the JSON summaries exist and hold finite numbers. Also: the .ipynb files match their
percent-format twins, parameter injection, the return bound and the explosion flag."""

import importlib.util
import json
import math
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
NB_DIR = ROOT / "experiments" / "notebooks"

Q_FIGS = ["target_q.png", "td_error.png", "grad_head_tail.png", "success.png",
          "q_perturbation.png", "q_chunk_position.png", "q_along_demos.png"]
CMP_FIGS = ["compare_target_q.png", "compare_eval_success.png", "compare_grad_ratio.png",
            "compare_td_abs.png"]


def _load(name):
    spec = importlib.util.spec_from_file_location(f"_nb_{name}", NB_DIR / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


runner = _load("run_notebook")
qdiag = _load("qdiag")


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    from ac3_jax.train import main

    run_dir = tmp_path_factory.mktemp("nb") / "run"
    main(["--task", "probe_countdown", "--preset", "smoke", "--run-dir", str(run_dir)])
    assert (run_dir / "checkpoints").is_dir()
    return run_dir


@pytest.fixture
def kernel_env(monkeypatch):
    """The kernel inherits the environment: CPU JAX, and the repo root for the helpers."""
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    monkeypatch.setenv("AC3_JAX_ROOT", str(ROOT))


def _is_png(path: Path) -> bool:
    return path.stat().st_size > 1000 and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


# ---- fast checks -------------------------------------------------------------------------------
@pytest.mark.parametrize("name", runner.NOTEBOOKS)
def test_ipynb_matches_py_twin(name):
    import nbformat

    stored = nbformat.read(NB_DIR / f"{name}.ipynb", as_version=4)
    built = runner.py_to_notebook(NB_DIR / f"{name}.py")
    assert [(c.cell_type, c.source) for c in stored.cells] == \
        [(c.cell_type, c.source) for c in built.cells], \
        f"{name}.ipynb is out of date: run `python experiments/notebooks/run_notebook.py --build`"
    params = [c for c in stored.cells if "parameters" in c.metadata.get("tags", [])]
    assert len(params) == 1
    assert all(not c.get("outputs") for c in stored.cells if c.cell_type == "code")


def test_parameter_injection():
    import nbformat

    nb = nbformat.read(NB_DIR / "q_diagnostics.ipynb", as_version=4)
    assert runner.parse_param("run_dir=runs/x") == ("run_dir", "runs/x")
    assert runner.parse_param("max_states=16") == ("max_states", 16)
    assert runner.parse_param("out_dir=None") == ("out_dir", None)
    assert runner.parse_param('run_dirs=["a", "b"]') == ("run_dirs", ["a", "b"])
    new = runner.inject_parameters(nb, {"run_dir": "runs/x", "max_states": 16})
    cell = next(c for c in new.cells if "parameters" in c.metadata.get("tags", []))
    ns = {}
    exec(cell.source, ns)
    assert ns["run_dir"] == "runs/x" and ns["max_states"] == 16 and ns["out_dir"] is None
    with pytest.raises(ValueError, match="unknown parameter"):
        runner.inject_parameters(nb, {"run_dri": "x"})


def test_return_bound_and_explosion_flag():
    import dataclasses

    from ac3_jax.config import TrainConfig

    cfg = TrainConfig()
    b = qdiag.return_bounds(cfg)  # constant shaping, a = 0.1, γ = 0.99, K = 16
    assert b["r_max"] == 1.0 and b["bound"] == pytest.approx(100.0)
    assert b["tight_bound"] == pytest.approx(1 + 0.1 / (1 - 0.99**16))
    big = dataclasses.replace(cfg, reward=dataclasses.replace(cfg.reward, bonus=2.0))
    assert qdiag.return_bounds(big)["bound"] == pytest.approx(200.0)
    pure = dataclasses.replace(cfg, reward=dataclasses.replace(cfg.reward, shaping="none", bonus=5.0))
    assert qdiag.return_bounds(pure)["r_max"] == 1.0 and qdiag.return_bounds(pure)["tight_bound"] == 1.0

    steps = np.array([8, 16, 24, 32])
    e = qdiag.explosion(steps, np.array([0.5, 1.0, np.nan, 0.9]), 100.0)
    assert not e["exploded"] and e["first_step"] is None  # NaN alone: not logged
    e = qdiag.explosion(steps, np.array([0.5, 150.0, np.nan, 0.9]), 100.0)
    assert e["exploded"] and e["first_step"] == 16
    e = qdiag.explosion(steps, np.array([0.5, 1.0, np.nan, 0.9]), 100.0,
                        null=np.array([False, False, True, False]))
    assert e["exploded"] and e["first_step"] == 24  # logged as null: non-finite


# ---- notebooks end to end ----------------------------------------------------------------------
def test_q_diagnostics_notebook(smoke_run, tmp_path, kernel_env):
    out = tmp_path / "diag"
    dest, out_dir = runner.execute_notebook(
        "q_diagnostics", {"run_dir": str(smoke_run), "out_dir": str(out), "max_states": 16},
        cwd=tmp_path, timeout=600)
    assert out_dir == out.resolve() and dest == out_dir / "q_diagnostics.executed.ipynb"
    assert dest.exists()
    for f in Q_FIGS:
        assert _is_png(out / f), f
    d = json.loads((out / "diagnostics.json").read_text())
    assert d["figures"] == sorted(Q_FIGS)
    for k in ("bound", "tight_bound", "r_max", "gamma", "final_target_q_max", "final_target_q_mean",
              "grad_head", "grad_tail", "grad_head_tail_ratio", "final_td_abs",
              "final_eval_success_rate"):
        assert _finite(d[k]), (k, d[k])
    assert d["bound"] == pytest.approx(1 / (1 - 0.99))
    assert d["exploded"] is False  # probe returns are ≤ 1
    ck = d["checkpoint"]
    assert ck["step"] == 32 and ck["num_states"] == 16
    for k in ("q_pi_mean", "tail_head_dq_ratio_at_eps_max", "demo_q_pi_minus_return",
              "demo_q_exec_minus_return"):
        assert _finite(ck[k]), (k, ck[k])
    for k in ("eps", "head_dq_abs", "tail_dq_abs", "grad_norm_per_position", "dq_abs_per_position"):
        assert ck[k] and all(_finite(v) for v in ck[k]), k
    assert ck["head_dq_abs"][0] == pytest.approx(0.0, abs=1e-6)
    assert len(ck["grad_norm_per_position"]) == 4  # C = 4 in the smoke preset


def test_q_diagnostics_script_mode(smoke_run, tmp_path, monkeypatch):
    """``--script`` (no Jupyter, for the GPU image) runs the same cells with the same parameters:
    the same figures and the same diagnostics numbers as the notebook test above computes."""
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "diag_script"
    with pytest.raises(ValueError, match="unknown parameter"):
        runner.execute_script("q_diagnostics", {"run_dirr": str(smoke_run)})
    out_dir = runner.execute_script(
        "q_diagnostics", {"run_dir": str(smoke_run), "out_dir": str(out), "max_states": 16})
    assert out_dir == out.resolve()
    for f in Q_FIGS:
        assert _is_png(out / f), f
    d = json.loads((out / "diagnostics.json").read_text())
    assert d["figures"] == sorted(Q_FIGS)
    assert d["checkpoint"]["num_states"] == 16  # the injected value, not the default 256
    assert _finite(d["final_target_q_max"]) and _finite(d["checkpoint"]["q_pi_mean"])


def test_compare_runs_notebook(smoke_run, tmp_path, kernel_env):
    runs = []
    for name, blow_up in (("a", False), ("b", True)):
        d = tmp_path / name
        d.mkdir()
        shutil.copy(smoke_run / "config.json", d)
        rows = [json.loads(l) for l in (smoke_run / "metrics.jsonl").read_text().splitlines()]
        if blow_up:  # a diverging critic: past the bound, then non-finite (logged as null)
            train = [r for r in rows if r["kind"] == "train"]
            train[-2]["critic/target_q_max"] = 1e3
            train[-1]["critic/target_q_max"] = None
        (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        runs.append(str(d))
    out = tmp_path / "cmp"
    assert runner.main(["compare_runs", "--param", f"run_dirs={runs!r}",
                        "--param", "labels=['a', 'b']", "--param", f"out_dir={str(out)!r}"]) == 0
    assert (out / "compare_runs.executed.ipynb").exists()
    for f in CMP_FIGS:
        assert _is_png(out / f), f
    s = json.loads((out / "compare_summary.json").read_text())
    a, b = s["runs"]
    assert (a["label"], b["label"]) == ("a", "b")
    for r in (a, b):
        for k in ("bound", "max_target_q_max", "final_eval_success_rate",
                  "grad_head_tail_ratio_last25"):
            assert _finite(r[k]), (r["label"], k, r[k])
    assert a["exploded"] is False and b["exploded"] is True
    assert b["first_explosion_step"] == sorted(
        json.loads(l)["step"] for l in (smoke_run / "metrics.jsonl").read_text().splitlines()
        if json.loads(l)["kind"] == "train")[-2]


# ---- test-time diagnostics (experiments/diagnostics) -------------------------------------------
def test_reach_miss_stats_match_a_loop():
    from experiments.diagnostics.reach_misses import miss_stats

    rng = np.random.default_rng(0)
    T, N, max_steps = 12, 5, 12
    dist = rng.uniform(0.0, 0.5, (T, N, 2))
    lengths = np.array([12, 3, 7, 1, 12])  # 12 = ran to the limit
    fin = np.arange(T)[:, None] >= lengths[None, :]
    closest, best, final, success = miss_stats(dist, fin, max_steps)
    for i in range(N):
        steps = range(lengths[i])
        assert closest[i] == min(max(dist[t, i]) for t in steps)
        assert best[i, 0] == min(dist[t, i, 0] for t in steps)
        assert best[i, 1] == min(dist[t, i, 1] for t in steps)
        assert final[i] == max(dist[lengths[i] - 1, i])
        assert success[i] == (lengths[i] < max_steps)
    with pytest.raises(ValueError, match="finished_by"):
        miss_stats(dist, np.ones((T, N), bool), max_steps)


def test_reach_miss_execution_override_defaults_to_the_runs_own_and_refuses_bad_values():
    import dataclasses

    from ac3_jax.config import TrainConfig
    from experiments.diagnostics.reach_misses import execution_of, execution_record

    own = dataclasses.replace(TrainConfig(), execution="ensemble", ensemble_weight=0.03)
    assert execution_of(own) == ("ensemble", 0.03)
    assert execution_of(own, "open_loop") == ("open_loop", 0.03)
    assert execution_of(own, None, 0.2) == ("ensemble", 0.2)
    assert execution_of(dataclasses.replace(own, execution="open_loop")) == ("open_loop", 0.03)
    with pytest.raises(ValueError, match="--execution='chunked'; allowed: ensemble, open_loop"):
        execution_of(own, "chunked")
    with pytest.raises(ValueError, match="--ensemble-weight=-0.1 must be >= 0"):
        execution_of(own, None, -0.1)
    with pytest.raises(ValueError, match="--ensemble-weight is only used with --execution ensemble"):
        execution_of(own, "open_loop", 0.1)
    # the weight open loop does not use is not recorded as if it had been
    assert execution_record(*execution_of(own, "open_loop")) == {
        "execution": "open_loop", "ensemble_weight": None, "open_loop_steps": 0}
    assert execution_record(*execution_of(own)) == {
        "execution": "ensemble", "ensemble_weight": 0.03, "open_loop_steps": None}
    # --open-loop-steps: the run's own unless given, only with open loop, within 0..C
    from experiments.diagnostics.reach_misses import open_loop_steps_of
    ol = dataclasses.replace(own, execution="open_loop", open_loop_steps=4)
    assert open_loop_steps_of(ol, "open_loop") == 4 and open_loop_steps_of(ol, "open_loop", 8) == 8
    assert open_loop_steps_of(ol, "ensemble") == 0
    with pytest.raises(ValueError, match="--open-loop-steps is only used with --execution open_loop"):
        open_loop_steps_of(own, "ensemble", 4)
    with pytest.raises(ValueError, match=r"--open-loop-steps=17; allowed: 0..16"):
        open_loop_steps_of(ol, "open_loop", 17)


def test_reach_action_saturation_and_offset_bins_match_a_loop():
    from experiments.diagnostics.reach_actions import AXES, saturation, success_by_offset

    rng = np.random.default_rng(0)
    T, N, A, last, thr = 12, 7, 3, 4, 0.9
    first = rng.uniform(-1, 1, (T, N, A))
    length = np.array([12, 3, 9, 1, 12, 6, 10])
    mask = np.array([1, 1, 0, 1, 0, 1, 0], bool)
    hits, count = np.zeros(A), 0
    for n in range(N):
        if not mask[n]:
            continue
        for t in range(max(0, length[n] - last), length[n]):
            hits += np.abs(first[t, n]) > thr
            count += 1
    np.testing.assert_allclose(saturation(first, length, mask, last, thr), hits / count)
    assert saturation(first, length, np.zeros(N, bool), last, thr) is None
    with pytest.raises(ValueError, match="last=0 must be >= 1"):
        saturation(first, length, mask, 0, thr)

    offsets = rng.uniform(-0.1, 0.1, (40, 6))
    success = rng.uniform(size=40) < 0.6
    got = success_by_offset(offsets, success, 0.033)
    for k, ax in enumerate(AXES):
        for b, lo, hi in (("low", -1, -0.033), ("mid", -0.033, 0.033), ("high", 0.033, 1)):
            sel = [i for i in range(40) if (offsets[i, k] < hi if b == "low" else offsets[i, k] > lo if b == "high"
                                            else -0.033 <= offsets[i, k] <= 0.033)]
            assert got[ax][b]["n"] == len(sel)
            want = None if not sel else float(np.mean([success[i] for i in sel]))
            assert got[ax][b]["success"] == (None if want is None else pytest.approx(want))
    with pytest.raises(ValueError, match="edge=0 must be > 0"):
        success_by_offset(offsets, success, 0)


def test_q_ascent_moves_the_chunk_uphill_within_bounds(smoke_run):
    import jax
    import jax.numpy as jnp

    r = qdiag.restore_latest(smoke_run)
    agent = r.trainer.agent
    obs, _ = qdiag.demo_states(r.const, 16)
    obs = r.const.obs_norm({k: jnp.asarray(v) for k, v in obs.items()})
    critic = agent.critic_view(r.ts.agent)
    pi = agent.actor_apply(r.ts.agent.actor, obs)
    # the ascent q_ascent's evaluator runs (Agent.ascend_chunk, 3 steps, η traced)
    act = jax.jit(lambda eta: agent.ascend_chunk(critic, obs, agent.actor_apply(r.ts.agent.actor, obs), 3, eta))
    np.testing.assert_allclose(act(jnp.float32(0.0)), pi,
                               rtol=0, atol=1e-6)  # jit vs eager rounding only

    def min_q(a):
        return np.asarray(agent.critic_apply(critic, obs, a).min(0))

    eta, steps = 1e-3, 3
    a = act(jnp.float32(eta))
    assert act._cache_size() == 1  # η is traced: one program for every η
    assert a.shape == pi.shape and a.dtype == pi.dtype
    assert np.all(np.abs(np.asarray(a)) <= 1.0)
    move = np.sqrt(np.mean((np.asarray(a) - np.asarray(pi)) ** 2, axis=(-2, -1)))
    assert np.all(move <= eta * steps * (1 + 1e-4)) and np.all(move > 0)
    # a small normalised step along the gradient raises min-Q for (almost) every sample
    gain = min_q(a) - min_q(pi)
    assert np.mean(gain > 0) >= 0.9, gain


def test_reeval_restores_and_reports_every_read_out(smoke_run, tmp_path):
    """experiments.diagnostics.reeval on the smoke run's checkpoint: the probe's episodes always
    succeed after exactly ``length`` steps, whatever the actor does, so the read-outs are known."""
    import json

    from experiments.diagnostics import reeval

    out = tmp_path / "re.json"
    (x,) = reeval.main([str(smoke_run), "--episodes", "5", "--out", str(out)])
    r = qdiag.restore_latest(smoke_run)
    assert x["step"] == r.step and x["method"] == r.cfg.method and x["episodes"] == 5
    assert x["success_rate"] == 1.0 and x["fail_rate"] == 0.0
    assert x["episode_length"] == r.trainer.benv.env.length
    assert list(x)[list(x).index("success_rate"):][:4] == ["success_rate", "fail_rate", "episode_length", "finished_frac"]
    assert json.loads(out.read_text())[0] == x
    with pytest.raises(ValueError, match="execution='bogus'; allowed"):
        reeval.reeval(smoke_run, 5, 0, execution="bogus")
