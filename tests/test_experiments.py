"""Experiment tooling (experiments/run.py, plot.py, results_table.py, the ablation configs): a
2-seed smoke grid of probe_countdown for ac3 and bc, its summary against NumPy, skipping of
finished runs, plots, the Markdown table and the README block, resume bookkeeping on a
hand-made run folder, and every ablation variant through the trainer's CLI parser + validate."""

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ac3_jax.config import validate
from envs.registry import TASKS
from experiments import plot as xplot
from experiments import results_table as xtable
from experiments import run as xrun

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    out = tmp_path_factory.mktemp("grids")
    # shaping none skips the goal-net pre-training (not what is tested here); the persistent
    # compilation cache (default on) makes the second seed of each method load its executables.
    argv = ["--name", "g", "--tasks", "probe_countdown", "--methods", "ac3", "bc",
            "--seeds", "0", "1", "--preset", "smoke", "--set", "reward.shaping=none",
            "--out-root", str(out)]
    res = xrun.main(argv)
    return out / "g", argv, res


def test_grid_runs_and_summary(grid):
    grid_dir, argv, res = grid
    folders = [f"probe_countdown-{m}-s{s}" for m in ("ac3", "bc") for s in (0, 1)]
    assert res["status"] == {f: "trained" for f in folders}
    for f in folders:
        run = json.loads((grid_dir / f / "summary.json").read_text())
        method, seed = f.split("-")[1], int(f[-1])
        assert (run["task"], run["method"], run["seed"]) == ("probe_countdown", method, seed)
        assert run["env_steps"] == (32 if method == "ac3" else 0)
        cfg = json.loads((grid_dir / f / "config.json").read_text())
        assert cfg["reward"]["shaping"] == "none" and cfg["preset"] == "smoke"  # --set reached it
        marker = xrun.read_marker(grid_dir / f)
        assert marker["overrides"] == {"reward.shaping": "none"} and len(marker["attempts"]) == 1

    summary = json.loads((grid_dir / "summary.json").read_text())
    assert summary == res["summary"]
    assert [e["method"] for e in summary["entries"]] == ["ac3", "bc"]
    for e in summary["entries"]:
        runs = [json.loads((grid_dir / r / "summary.json").read_text()) for r in e["runs"]]
        assert e["seeds"] == [0, 1] and [r["seed"] for r in runs] == [0, 1]
        succ = [r["success_last3_mean"] for r in runs]  # never resumed: the trainer's number
        wall = [r["wall_s"] for r in runs]
        assert e["success_per_seed"] == pytest.approx(succ)
        assert e["success_mean"] == pytest.approx(np.mean(succ))
        assert e["success_std"] == pytest.approx(np.std(succ))
        assert e["wall_s_per_seed"] == pytest.approx(wall)
        assert e["wall_s_mean"] == pytest.approx(np.mean(wall))
        assert e["wall_s_std"] == pytest.approx(np.std(wall))
        assert e["env_steps_per_seed"] == [r["env_steps"] for r in runs]
        assert e["device"] == runs[0]["device"] == "cpu"
        cmd = e["command"]
        assert cmd.startswith("python -m experiments.run --name g --tasks probe_countdown")
        assert f"--methods {e['method']} --seeds 0 1 --preset smoke" in cmd
        assert "--set reward.shaping=none" in cmd and f"--out-root {grid_dir.parent}" in cmd
    assert summary["commands"] == [
        f"python -m experiments.run --name g --tasks probe_countdown --methods ac3 bc --seeds 0 1 "
        f"--preset smoke --set reward.shaping=none --out-root {grid_dir.parent}"]


def test_rerun_skips_finished_runs(grid):
    grid_dir, argv, _ = grid
    stamps = {p: p.stat().st_mtime_ns for p in grid_dir.glob("*/summary.json")}
    t0 = time.time()
    res = xrun.main(argv)
    assert set(res["status"].values()) == {"skipped"}
    assert time.time() - t0 < 20  # no training, no compiling
    assert {p: p.stat().st_mtime_ns for p in grid_dir.glob("*/summary.json")} == stamps
    assert all(len(xrun.read_marker(p.parent)["attempts"]) == 1 for p in stamps)
    # the same folder asked with other overrides: refused, not silently reused
    other = [a for a in argv if a not in ("--set", "reward.shaping=none")]
    with pytest.raises(ValueError, match="--force"):
        xrun.main(other)


def test_plots_written(grid):
    grid_dir, _, _ = grid
    paths = xplot.main([str(grid_dir)])
    # progress.png: the probe has no sub-goals, so its bars are success and the fail rate
    assert [p.name for p in paths] == ["curves_steps.png", "curves_wallclock.png", "progress.png",
                                       "online.png"]
    entries = json.loads((grid_dir / "summary.json").read_text())["entries"]
    assert all(list(e["progress_mean"]) == ["fail_rate"] for e in entries)
    for p in paths:
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def test_results_table_and_readme(grid, tmp_path):
    grid_dir, _, res = grid
    out = xtable.render([grid_dir / "summary.json"])
    for e in res["summary"]["entries"]:
        assert f"| probe_countdown | {e['method']} | {e['success_mean']:.3f} ± {e['success_std']:.3f}" in out
    assert "0 (32 updates)" in out and "| cpu |" in out  # bc: no env steps
    assert res["summary"]["commands"][0] in out
    assert "attempts (trainer calls" not in out  # one attempt per run: the command is enough

    readme = tmp_path / "README.md"
    readme.write_text("# title\n\ntext\n")
    for _ in range(2):  # inserted once, then replaced in place
        xtable.main(["--readme", "--readme-path", str(readme), str(grid_dir)])
    text = readme.read_text()
    assert text.startswith("# title\n\ntext\n\n## Results\n")
    assert text.count(xtable.BEGIN) == 1 and text.count(xtable.END) == 1
    assert "| probe_countdown | bc |" in text and "results_table.py --readme" in text


def _fake_run(d: Path, seed: int, attempts: list[list[tuple[int, float, float]]], wall_s: float):
    """A run folder as run.py leaves it: attempts = [[(step, success, wall), ...], ...]."""
    d.mkdir(parents=True)
    rows, starts = [], []
    for att in attempts:
        starts.append(len(rows))
        rows += [{"kind": "eval", "step": st, "eval/success_rate": sr, "time/wall_s": w}
                 for st, sr, w in att]
    (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (d / "summary.json").write_text(json.dumps({
        "task": "t", "method": "ac3", "seed": seed, "steps": 40, "updates": 20, "env_steps": 40,
        "wall_s": wall_s, "final_success_rate": rows[-1]["eval/success_rate"],
        "success_last3_mean": None, "device": "cpu"}))
    (d / "run.json").write_text(json.dumps({
        "task": "t", "label": "ac3", "method": "ac3", "seed": seed, "preset": "paper",
        "overrides": {}, "ablation": None, "index": 0, "set": {},
        "attempts": [{"metrics_start_line": s} for s in starts]}))


def test_summary_of_varied_and_resumed_runs(tmp_path):
    """Scores that differ between seeds; a resumed seed whose rows after its checkpoint were
    logged twice (the last written wins) and whose wall-clock is summed over its attempts."""
    g = tmp_path / "fake"
    _fake_run(g / "t-ac3-s0", 0, [[(0, 0.0, 1.0), (10, 0.2, 2.0), (20, 0.4, 3.0), (30, 0.5, 4.0)]], 5.0)
    _fake_run(g / "t-ac3-s1", 1, [[(0, 0.1, 1.0), (10, 0.3, 2.0), (20, 0.9, 3.0)],
                                  [(20, 0.6, 1.5), (30, 0.7, 2.5), (40, 0.8, 3.5)]], 4.0)
    s = xrun.summarize(g, write=False)
    (e,) = s["entries"]
    per_seed = [np.mean([0.2, 0.4, 0.5]), np.mean([0.6, 0.7, 0.8])]
    assert e["success_per_seed"] == pytest.approx(per_seed)
    assert e["success_mean"] == pytest.approx(np.mean(per_seed))
    assert e["success_std"] == pytest.approx(np.std(per_seed))
    assert e["wall_s_per_seed"] == pytest.approx([5.0, 3.0 + 4.0])
    assert e["attempts_per_seed"] == [1, 2]
    curve = xrun.eval_curve(g / "t-ac3-s1")
    assert [c["step"] for c in curve] == [0, 10, 20, 30, 40]
    assert [c["wall_total_s"] for c in curve] == pytest.approx([1.0, 2.0, 4.5, 5.5, 6.5])
    (g / "summary.json").write_text(json.dumps(s))
    assert all(p.stat().st_size > 5000 for p in xplot.plot_grid(g))


def test_extend_continues_runs_stopped_by_max_wall(tmp_path, grid):
    """``--extend``: runs that max_wall_s stopped resume from their checkpoint (the vmapped
    pair as one program again), the old summary kept as summary.attempt1.json, also with another
    max_wall_s (but not with another setting); without the flag they stay finished; runs that
    completed their steps are never reopened."""
    argv = ["--name", "ext", "--tasks", "probe_countdown", "--methods", "ac3", "--seeds", "0", "1",
            "--preset", "smoke", "--set", "reward.shaping=none", "--set", "max_wall_s=0.001",
            "--vmap-seeds", "--out-root", str(tmp_path)]
    first = xrun.main(argv)
    g = tmp_path / "ext"
    runs = [g / f"probe_countdown-ac3-s{s}" for s in (0, 1)]
    before = [json.loads((r / "summary.json").read_text()) for r in runs]
    assert all(b["stopped_early"] and b["env_steps"] < 32 for b in before)
    assert set(xrun.main(argv)["status"].values()) == {"skipped"}
    # another setting is another run; max_wall_s only sizes an attempt, so an extension may change it
    other = [a.replace("reward.shaping=none", "reward.shaping=constant") for a in argv]
    with pytest.raises(ValueError, match="reward.shaping"):
        xrun.main(other + ["--extend"])
    argv = [a.replace("max_wall_s=0.001", "max_wall_s=0.002") for a in argv]
    res = xrun.main(argv + ["--extend"])
    assert res["status"] == {r.name: "resumed" for r in runs}
    for r, b in zip(runs, before):
        assert json.loads((r / "summary.attempt1.json").read_text()) == b
        after = json.loads((r / "summary.json").read_text())
        assert after["env_steps"] > b["env_steps"] and after["vmapped_seeds"] == 2
        assert len(xrun.read_marker(r)["attempts"]) == 2
    (e,) = res["summary"]["entries"]
    assert e["attempts_per_seed"] == [2, 2]
    assert e["env_steps_per_seed"] == [json.loads((r / "summary.json").read_text())["env_steps"]
                                       for r in runs]
    assert first["summary"]["entries"][0]["attempts_per_seed"] == [1, 1]
    # the README table says how the runs were made: the command, then one --extend per attempt
    table = xtable.render([g / "summary.json"])
    assert ("took 2 attempts" in table and "the command with `--set max_wall_s=0.001`, then "
            "`--extend` with `max_wall_s=0.002`." in table), table
    with pytest.raises(ValueError, match="--extend"):
        xrun.main(argv + ["--extend", "--force"])
    # the module grid's runs ran all their steps: --extend leaves them finished
    grid_dir, grid_argv, _ = grid
    assert set(xrun.main(grid_argv + ["--extend"])["status"].values()) == {"skipped"}


def test_overlay_of_two_grids_on_updates(tmp_path, grid):
    """``plot --with``: entries of both grids labelled by folder; on ``--x updates`` an env-step
    method's evaluation steps are scaled by its updates per env step (fake run: 20 of 40),
    BC's are its updates; a grid given twice and an unknown axis are refused."""
    g = tmp_path / "fake"
    _fake_run(g / "t-ac3-s0", 0, [[(0, 0.0, 1.0), (20, 0.2, 2.0), (40, 0.4, 3.0)]], 5.0)
    (g / "summary.json").write_text(json.dumps(xrun.summarize(g, write=False)))
    grid_dir = grid[0]
    data, names = xplot.collect([g, grid_dir], "updates")
    assert names == ["fake", "g"]
    assert set(data) == {("t", "ac3 [fake]"), ("probe_countdown", "ac3 [g]"),
                         ("probe_countdown", "bc [g]")}
    np.testing.assert_allclose(data[("t", "ac3 [fake]")][1]["steps"], [0, 10, 20])
    steps, _ = xplot.collect([g, grid_dir], "steps")
    np.testing.assert_allclose(steps[("t", "ac3 [fake]")][1]["steps"], [0, 20, 40])
    for label in ("ac3 [g]", "bc [g]"):
        e, c = data[("probe_countdown", label)]
        per_step = 1.0 if e["trainer_method"] == "bc" else e["updates_mean"] / e["env_steps_mean"]
        np.testing.assert_allclose(c["steps"], steps[("probe_countdown", label)][1]["steps"] * per_step)
    paths = xplot.main([str(g), "--with", str(grid_dir), "--x", "updates"])
    assert [p.name for p in paths] == ["compare_updates.png", "compare_wallclock.png"]
    assert all(p.parent == g and p.stat().st_size > 5000 for p in paths)
    with pytest.raises(ValueError, match="given twice"):
        xplot.collect([g, g])
    with pytest.raises(ValueError, match="allowed values"):
        xplot.collect([g], "time")


def test_partial_plots_runs_cut_before_their_summary(tmp_path):
    """A run killed after its evaluations but before summary.json (a device deadline) is left
    out of the summary, and ``--partial`` draws it: score = mean of its last 3 evaluations,
    env steps and updates from its last evaluation and config (BC: updates only), the card
    from its log, labelled ', cut'; partial summaries are never written."""
    g = tmp_path / "cut"
    _fake_run(g / "t-ac3-s0", 0, [[(0, 0.0, 1.0), (64, 0.2, 2.0), (128, 0.5, 3.0), (192, 0.8, 4.0)]], 5.0)
    (g / "t-ac3-s0" / "summary.json").unlink()
    (g / "t-ac3-s0" / "config.json").write_text(json.dumps(
        {"num_envs": 4, "env_steps_per_iter": 8, "updates_per_iter": 16, "eval_episodes": 25}))
    (g / "t-ac3-s0.log").write_text("task=t method=ac3 device=NVIDIA H100 80GB HBM3 demos=10 seeds=[0]\n")
    _fake_run(g / "t-bc-s0", 0, [[(0, 0.0, 1.0), (100, 0.3, 2.0)]], 3.0)
    (g / "t-bc-s0" / "summary.json").unlink()
    marker = json.loads((g / "t-bc-s0" / "run.json").read_text())
    (g / "t-bc-s0" / "run.json").write_text(json.dumps({**marker, "label": "bc", "method": "bc"}))
    assert xrun.summarize(g, write=False)["entries"] == []
    with pytest.raises(ValueError, match="partial"):
        xrun.summarize(g, partial=True)
    s = xrun.summarize(g, write=False, partial=True)
    ac3, bc = s["entries"]
    assert ac3["unfinished_runs"] == ["t-ac3-s0"] and ac3["device"] == "NVIDIA H100 80GB HBM3"
    assert ac3["success_mean"] == pytest.approx(np.mean([0.2, 0.5, 0.8]))
    assert ac3["env_steps_per_seed"] == [192] and ac3["updates_per_seed"] == [192 * 16 // 32]
    assert ac3["wall_s_per_seed"] == pytest.approx([4.0]) and ac3["final_success_per_seed"] == [0.8]
    assert bc["env_steps_per_seed"] == [0] and bc["updates_per_seed"] == [100] and bc["device"] is None
    data, _ = xplot.collect([g], "updates", partial=True)
    assert set(data) == {("t", "ac3, cut"), ("t", "bc, cut")}
    np.testing.assert_allclose(data[("t", "ac3, cut")][1]["steps"], [0, 32, 64, 96])
    with pytest.raises(ValueError, match="no finished runs"):
        xplot.main([str(g)])
    assert [p.name for p in xplot.main([str(g), "--partial"])] == ["curves_steps.png", "curves_wallclock.png"]
    table = xtable.render([g], partial=True)
    assert "| t | ac3, cut | 0.500 ± 0.000 (1 seed) | 192 |" in table and "cut: the run was killed" in table
    with pytest.raises(FileNotFoundError):
        xtable.render([g])
    assert not (g / "summary.json").exists()


def test_partial_card_from_grid_log(tmp_path):
    """A cut run without its own log (a vmapped program under ``run_grid.sh``) takes the card
    from ``grid.log`` when every program start there names one card, and none when they differ."""
    g = tmp_path / "cut"
    _fake_run(g / "t-ac3-s0", 0, [[(0, 0.0, 1.0), (64, 0.2, 2.0)]], 5.0)
    (g / "t-ac3-s0" / "summary.json").unlink()
    start = "task=t method=ac3 obs=state preset=paper device={} demos=10 seeds=[0, 1] (vmapped)\n"
    (g / "grid.log").write_text(start.format("NVIDIA H100 80GB HBM3") + "resumed\n"
                                + start.format("NVIDIA H100 80GB HBM3"))
    assert xrun.summarize(g, write=False, partial=True)["entries"][0]["device"] == "NVIDIA H100 80GB HBM3"
    (g / "grid.log").write_text(start.format("NVIDIA H100 80GB HBM3") + start.format("NVIDIA H200"))
    assert xrun.summarize(g, write=False, partial=True)["entries"][0]["device"] is None
    (g / "t-ac3-s0.log").write_text(start.format("NVIDIA H200"))
    assert xrun.summarize(g, write=False, partial=True)["entries"][0]["device"] == "NVIDIA H200"


@pytest.mark.parametrize("name", ["nC", "shaping", "actor_all", "chunk_len", "lambda_q", "env_layout",
                                  "actor_demo"])
def test_ablation_variants_validate(name):
    raw = json.loads((ROOT / "experiments" / "configs" / "ablations" / f"{name}.json").read_text())
    assert isinstance(raw, list) and all(set(v) == {"label", "overrides"} for v in raw)
    seen = set()
    for v in xrun.load_ablation(name):
        cfg = xrun.resolve_config("paper", "saucepan_to_hob", v["method"], 0, v["overrides"])
        validate(cfg, tuple(TASKS))
        for k, want in v["overrides"].items():
            got = cfg
            for part in k.split("."):
                got = getattr(got, part)
            assert got == want, (v["label"], k)
        a, r = cfg.agent, cfg.reward
        seen.add({"nC": (a.nstep, a.chunk_len), "chunk_len": (a.nstep, a.chunk_len),
                  "shaping": (r.shaping, r.bonus), "actor_all": a.actor_on_all,
                  "lambda_q": a.lambda_q, "actor_demo": cfg.actor_demo_fraction,
                  "env_layout": (cfg.num_envs, cfg.env_steps_per_iter, cfg.transitions_per_iter,
                                 cfg.updates_per_iter)}[name])
    assert seen == {
        "nC": {(1, 16), (4, 16), (8, 16), (16, 16), (4, 4)},
        "chunk_len": {(4, 4), (4, 8), (4, 16)},
        "shaping": {("none", 0.1), ("constant", 0.1), ("constant", 1.0), ("linear", 0.1)},
        "actor_all": {False, True},
        "lambda_q": {0.0, 0.1, 1.0, 4.0, 16.0},
        "actor_demo": {-1.0, 0.25, 0.5},
        # every layout keeps the paper's update-to-data ratio: 256 transitions, 256 updates
        "env_layout": {(32, 8, 256, 256), (8, 32, 256, 256), (4, 64, 256, 256)},
    }[name]


def test_ablation_plan_defaults():
    name, specs = xrun.plan(xrun.build_parser().parse_args(["--ablation", "nC"]))
    assert name == "nC" and len(specs) == 5 * 3
    assert {s.preset for s in specs} == {"paper"} and {s.task for s in specs} == {"saucepan_to_hob"}
    assert specs[0].folder == "saucepan_to_hob-ac3-n1C16-s0"
    assert specs[0].overrides == {"agent.nstep": 1, "agent.chunk_len": 16}


def test_unknown_ablation_lists_valid_names():
    with pytest.raises(ValueError, match="unknown ablation 'nope'") as e:
        xrun.main(["--ablation", "nope"])
    for n in ("nC", "shaping", "actor_all", "chunk_len"):
        assert n in str(e.value)
    out = subprocess.run([sys.executable, str(ROOT / "experiments" / "run.py"), "--ablation", "nope"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode != 0 and "valid ablations" in out.stderr and "nC" in out.stderr


def test_bad_override_fails_before_training(tmp_path):
    argv = ["--name", "bad", "--tasks", "probe_countdown", "--methods", "ac3", "--seeds", "0",
            "--preset", "smoke", "--out-root", str(tmp_path)]
    with pytest.raises(ValueError, match="agent.nstep"):
        xrun.main(argv + ["--set", "agent.nstep=99"])  # > agent.chunk_len = 4 in smoke
    with pytest.raises(ValueError, match="agent.nsteps"):
        xrun.main(argv + ["--set", "agent.nsteps=2"])
    assert not (tmp_path / "bad").exists()


def test_parallel_jobs_match_sequential_runs(grid, tmp_path):
    """--jobs 2 trains the same runs in two worker processes: same per-run metrics as the
    sequential grid (CPU is deterministic), one log per run, one summary over all of them."""
    grid_dir, argv, _ = grid
    out = tmp_path / "par"
    par_argv = [a if a != str(grid_dir.parent) else str(out) for a in argv] + ["--jobs", "2"]
    res = xrun.main(par_argv)
    assert not res["failures"] and set(res["status"].values()) == {"done"}
    par_dir = out / "g"
    for e_seq, e_par in zip(json.loads((grid_dir / "summary.json").read_text())["entries"],
                            res["summary"]["entries"]):
        assert e_par["runs"] == e_seq["runs"]
        assert e_par["success_per_seed"] == pytest.approx(e_seq["success_per_seed"])
        for r in e_par["runs"]:
            assert (par_dir / f"{r}.log").exists()
            a = [json.loads(l) for l in (grid_dir / r / "metrics.jsonl").read_text().splitlines()]
            b = [json.loads(l) for l in (par_dir / r / "metrics.jsonl").read_text().splitlines()]
            key = "critic/loss" if "ac3" in r else "actor/bc_loss"
            la = [x[key] for x in a if x["kind"] == "train"]
            lb = [x[key] for x in b if x["kind"] == "train"]
            assert la and la == pytest.approx(lb, rel=1e-5)
    assert "--jobs 2" in res["summary"]["last_invocation"]
    with pytest.raises(ValueError, match="--jobs"):
        xrun.main(par_argv[:-1] + ["0"])


def test_ascent_scores_reach_summary_curves_and_table(tmp_path):
    """Runs with eval_ascent_steps > 0: the grid entry gets the last-3 mean of
    eval_ascent/success_rate per seed (NumPy reference), the curves its mean and std, the table
    a note beside (not in) the score column; runs without it get none of these."""
    g = tmp_path / "asc"
    asc = {0: [0.1, 0.5, 0.6, 0.9], 1: [0.0, 0.2, 0.4, 0.5]}
    for seed in (0, 1):
        _fake_run(g / f"t-ac3-s{seed}", seed, [[(0, 0.0, 1.0), (10, 0.2, 2.0), (20, 0.3, 3.0), (30, 0.4, 4.0)]], 5.0)
        p = g / f"t-ac3-s{seed}" / "metrics.jsonl"
        rows = [json.loads(l) for l in p.read_text().splitlines()]
        for r, a in zip(rows, asc[seed]):
            r["eval_ascent/success_rate"] = a
        p.write_text("".join(json.dumps(r) + "\n" for r in rows))
    s = xrun.summarize(g, write=False)
    (e,) = s["entries"]
    per_seed = [np.mean(asc[0][-3:]), np.mean(asc[1][-3:])]
    assert e["ascent_success_per_seed"] == pytest.approx(per_seed)
    assert e["ascent_success_mean"] == pytest.approx(np.mean(per_seed))
    assert e["ascent_success_std"] == pytest.approx(np.std(per_seed))
    assert e["success_mean"] == pytest.approx(0.3)  # the paper's score is untouched
    c = xplot.entry_curves(g, e)
    np.testing.assert_allclose(c["ascent_mean"], np.mean([asc[0], asc[1]], 0))
    np.testing.assert_allclose(c["ascent_std"], np.std([asc[0], asc[1]], 0))
    (g / "summary.json").write_text(json.dumps(s))
    out = xtable.render([g / "summary.json"])
    assert f"| t | ac3 | {e['success_mean']:.3f} ± {e['success_std']:.3f}" in out
    assert f"test-time Q ascent" in out and f"t ac3 {np.mean(per_seed):.3f} ± {np.std(per_seed):.3f}" in out
    plain = tmp_path / "plain"
    _fake_run(plain / "t-ac3-s0", 0, [[(0, 0.0, 1.0), (10, 0.2, 2.0)]], 5.0)
    (e0,) = xrun.summarize(plain, write=False)["entries"]
    assert "ascent_success_mean" not in e0 and "ascent_mean" not in xplot.entry_curves(plain, e0)


def test_progress_read_outs_reach_the_summary(tmp_path):
    """Runs whose evaluations log eval/fail_rate and eval/progress/<name>: each seed gets the
    last-3 mean of each (NumPy reference), the entry their mean over seeds, keyed by name in
    the logged order; runs logged without them (older code) get no progress entry."""
    g = tmp_path / "prog"
    vals = {0: {"eval/fail_rate": [0.5, 0.4, 0.2, 0.1], "eval/progress/grasp": [0.2, 0.6, 0.8, 1.0],
                "eval/progress/lift": [0.0, 0.2, 0.4, 0.9]},
            1: {"eval/fail_rate": [0.0, 0.0, 0.1, 0.3], "eval/progress/grasp": [0.1, 0.1, 0.5, 0.7],
                "eval/progress/lift": [0.0, 0.0, 0.1, 0.2]}}
    for seed in (0, 1):
        _fake_run(g / f"t-ac3-s{seed}", seed, [[(0, 0.0, 1.0), (10, 0.2, 2.0), (20, 0.3, 3.0), (30, 0.4, 4.0)]], 5.0)
        p = g / f"t-ac3-s{seed}" / "metrics.jsonl"
        rows = [json.loads(l) for l in p.read_text().splitlines()]
        ev = [r for r in rows if r["kind"] == "eval"]
        assert len(ev) == 4
        for i, r in enumerate(ev):
            r.update({k: v[i] for k, v in vals[seed].items()})
        p.write_text("".join(json.dumps(r) + "\n" for r in rows))
    (e,) = xrun.summarize(g, write=False)["entries"]
    want = {k.split("/")[-1]: np.mean([np.mean(vals[s][k][-3:]) for s in (0, 1)]) for k in vals[0]}
    assert list(e["progress_mean"]) == ["fail_rate", "grasp", "lift"]
    assert e["progress_mean"] == pytest.approx(want)
    want_std = {k.split("/")[-1]: np.std([np.mean(vals[s][k][-3:]) for s in (0, 1)]) for k in vals[0]}
    assert e["progress_std"] == pytest.approx(want_std)
    figs = xplot.plot_progress(g, summary=xrun.summarize(g, write=False))
    assert [f.name for f in figs] == ["progress.png"] and figs[0].stat().st_size > 0
    plain = tmp_path / "plain"
    _fake_run(plain / "t-ac3-s0", 0, [[(0, 0.0, 1.0), (10, 0.2, 2.0)]], 5.0)
    s0 = xrun.summarize(plain, write=False)
    assert "progress_mean" not in s0["entries"][0]
    assert xplot.plot_progress(plain, summary=s0) == []  # nothing to draw, no figure


def test_online_curve_counts_collection_episodes(tmp_path):
    """online_curve: cumulative finished and successful collection episodes against a plain
    loop over the train rows; an empty window's NaN rate adds none; steps re-logged after a
    resume count once (the last written); plot_online leaves BC out and draws AC3."""
    g = tmp_path / "onl"
    windows = {0: [(64, 0, float("nan")), (128, 4, 0.25), (192, 0, float("nan")), (256, 3, 2 / 3)],
               1: [(64, 1, 0.0), (128, 2, 0.5), (192, 5, 0.4), (256, 2, 1.0)]}
    for seed, win in windows.items():
        d = g / f"t-ac3-s{seed}"
        _fake_run(d, seed, [[(0, 0.0, 1.0), (128, 0.2, 2.0), (256, 0.3, 3.0)]], 5.0)
        rows = [{"kind": "train", "step": t, "train/episodes": float(e), "train/success_rate": r}
                for t, e, r in win]
        if seed == 1:  # a resume from step 128 re-logs 192 and 256; the second writing wins
            rows = rows[:2] + [{**rows[2], "train/episodes": 9.0}] + rows[2:]
        with (d / "metrics.jsonl").open("a") as f:
            f.write("".join(json.dumps(r) + "\n" for r in rows))
    bc = g / "t-bc-s0"
    _fake_run(bc, 0, [[(0, 0.0, 1.0), (128, 0.2, 2.0)]], 5.0)
    marker = json.loads((bc / "run.json").read_text())
    (bc / "run.json").write_text(json.dumps({**marker, "label": "bc", "method": "bc", "index": 1}))
    summ = json.loads((bc / "summary.json").read_text())
    (bc / "summary.json").write_text(json.dumps({**summ, "method": "bc", "env_steps": 0}))
    for seed, win in windows.items():
        c = xplot.online_curve(g / f"t-ac3-s{seed}")
        eps = succ = 0.0
        want_e, want_s = [], []
        for _, e, r in win:
            eps += e
            succ += round(e * r) if e and r == r else 0
            want_e.append(eps)
            want_s.append(succ)
        assert c["steps"].tolist() == [64, 128, 192, 256]
        assert c["episodes"].tolist() == want_e and c["successes"].tolist() == want_s
    assert xplot.online_curve(bc) is None
    s = xrun.summarize(g, write=False)
    assert sorted(e["method"] for e in s["entries"]) == ["ac3", "bc"]
    (fig,) = xplot.plot_online(g, summary=s)
    assert fig.name == "online.png" and fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    only_bc = {**s, "entries": [e for e in s["entries"] if e["method"] == "bc"]}
    assert xplot.plot_online(g, summary=only_bc) == []
