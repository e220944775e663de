"""experiments/device/run_grid.sh, the one-call-per-grid wrapper of the GPU machine: it packs
the grid (without checkpoints) and XLA's compile cache into $OUT, and a later call seeded with
that cache compiles nothing new; with AC3_GRID_ROOT outside the code and --extend, a second
call continues a run that max_wall_s stopped. Run on a copy of the code (the script writes under
experiments/results/ of its working directory), smoke preset, CPU."""

import json
import os
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _copy_code(dst: Path) -> Path:
    ignore = shutil.ignore_patterns("results", "__pycache__", "*.pyc", ".ipynb_checkpoints")
    for d in ("ac3_jax", "envs", "experiments"):
        shutil.copytree(ROOT / d, dst / d, ignore=ignore)
    return dst


def _run_grid(code: Path, name: str, out: Path, cache: Path, seed: Path | None = None,
              extra: tuple = (), grid_root: Path | None = None, qascent_s: int = 0):
    env = dict(os.environ, OUT=str(out), AC3_CACHE_DIR=str(cache), JAX_PLATFORMS="cpu",
               PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
               AC3_QASCENT_S=str(qascent_s), AC3_QASCENT_EPISODES="4")
    env.pop("AC3_CACHE_SEED", None)
    env.pop("AC3_GRID_ROOT", None)
    if seed is not None:
        env["AC3_CACHE_SEED"] = str(seed)
    if grid_root is not None:
        env["AC3_GRID_ROOT"] = str(grid_root)
    cmd = ["bash", "experiments/device/run_grid.sh", name, "300", "60", "--",
           "--tasks", "probe_countdown", "--methods", "ac3", "--preset", "smoke", "--seeds", "0",
           *extra]
    return subprocess.run(cmd, cwd=code, env=env, capture_output=True, text=True, timeout=600)


@pytest.mark.skipif(shutil.which("bash") is None or shutil.which("timeout") is None,
                    reason="needs bash and coreutils timeout")
def test_run_grid_packs_continues_and_reuses_compile_cache(tmp_path):
    """Two calls on one grid, as on the device. The first packs the grid (without checkpoints)
    and the compile cache; its run is stopped by max_wall_s. The second comes on a "fresh
    machine" (empty cache dir at the same path, seeded from the returned tarball) with --extend:
    it resumes the run from the grid kept outside the code (AC3_GRID_ROOT), compiles nothing
    new, and its tarball holds both attempts' summaries. (One test instead of two: each
    grid call costs ~40 s of CPU here.)"""
    code = _copy_code(tmp_path / "code")
    root, cache = tmp_path / "grids", tmp_path / "cache"  # same cache path both times: JAX's keys include it
    stop = ("--set", "reward.shaping=none", "--set", "max_wall_s=0.001")

    out1 = tmp_path / "o1"
    r = _run_grid(code, "long", out1, cache, extra=stop, grid_root=root, qascent_s=120)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert sorted(p.name for p in out1.iterdir()) == ["jaxcache.tgz", "long.tgz"]
    with tarfile.open(out1 / "long.tgz") as t:
        names = t.getnames()
        qa = json.loads(t.extractfile("long/probe_countdown-ac3-s0/q_ascent.json").read())
    assert "long/summary.json" in names and "long/probe_countdown-ac3-s0/eval.csv" in names
    # AC3_QASCENT_S: the Q-ascent check ran on the run's checkpoint, one row per η
    assert [row["eta"] for row in qa[0]["rows"]] == [0.0, 0.03, 0.1] and qa[0]["episodes"] == 4
    assert not any("/checkpoints" in n for n in names)  # the training state stays behind
    run = root / "long" / "probe_countdown-ac3-s0"
    assert (run / "checkpoints").is_dir() and not (code / "experiments/results/long").exists()
    steps1 = json.loads((run / "summary.json").read_text())["env_steps"]
    entries = {p.name for p in cache.iterdir()}
    assert any(n.startswith("jit__iteration_impl") for n in entries)

    shutil.rmtree(cache)
    out2 = tmp_path / "o2"
    r = _run_grid(code, "long", out2, cache, seed=out1 / "jaxcache.tgz",
                  extra=(*stop, "--extend"), grid_root=root)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "compile cache seeded" in r.stdout
    assert {p.name for p in cache.iterdir()} == entries  # every compile hit the cache
    with tarfile.open(out2 / "long.tgz") as t:
        names = set(t.getnames())
        summary = json.loads(t.extractfile("long/probe_countdown-ac3-s0/summary.json").read())
    assert "long/probe_countdown-ac3-s0/summary.attempt1.json" in names
    assert summary["env_steps"] > steps1
    # grid.log keeps both calls' logs, each after its header line
    log = (root / "long" / "grid.log").read_text()
    assert log.count("== ") == 2 and log.index("-- --tasks") < log.rindex("--extend")
    # each call lists the large programs it added to the cache: the iteration only the first
    first, second = log.split("\n== ")
    added = [part.split("added by this call")[1].split("diagnostics done")[0] for part in (first, second)]
    assert "jit__iteration_impl" in added[0] and "jit__iteration_impl" not in added[1], added


@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_run_grid_extend_refuses_a_grid_without_checkpoints(tmp_path):
    """The second call of a two-call run on a machine that was released in between: --extend
    finds no checkpoint under AC3_GRID_ROOT and stops at once (exit 3) instead of starting
    the grid over."""
    code = _copy_code(tmp_path / "code")
    out = tmp_path / "out"
    r = _run_grid(code, "long", out, tmp_path / "cache", extra=("--extend",),
                  grid_root=tmp_path / "grids")
    assert r.returncode == 3 and "no run of" in r.stderr and "has a checkpoint" in r.stderr
    assert not out.exists() and not (tmp_path / "grids" / "long").exists()


@pytest.mark.skipif(shutil.which("bash") is None or shutil.which("awk") is None,
                    reason="needs bash and awk")
@pytest.mark.parametrize("setting,ok", [("max_wall_s=240", True), ("max_wall_s=241", False),
                                        ("bc:max_wall_s=290", False), ("max_wall_s=soon", False)])
def test_run_grid_refuses_a_max_wall_too_close_to_the_deadline(tmp_path, setting, ok):
    """max_wall_s must leave 60 s before the 300-s deadline for the final eval, checkpoint and
    summary; a closer one (or a non-number) is refused before anything starts."""
    out = tmp_path / "out"
    env = dict(os.environ, OUT=str(out))
    if ok:  # accepted: stop right after the check by giving experiments.run a bad task
        env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"
    code = _copy_code(tmp_path / "code")
    cmd = ["bash", "experiments/device/run_grid.sh", "g", "300", "1", "--", "--tasks", "nope",
           "--set", setting]
    r = subprocess.run(cmd, cwd=code, env=env, capture_output=True, text=True, timeout=300)
    if ok:
        assert "training deadline" not in r.stderr and (out / "g.tgz").exists()
    else:
        assert r.returncode == 2 and f"{setting} leaves less than 60 s" in r.stderr
        assert "max_wall_s <= 240" in r.stderr and not out.exists()


@pytest.mark.skipif(shutil.which("bash") is None or shutil.which("awk") is None,
                    reason="needs bash and awk")
@pytest.mark.parametrize("setting,error", [("agent.nstep=4", None),
                                           ("agent.bc_past_end=maybe", "agent.bc_past_end"),
                                           ("max_wall_s=250", "leaves less than 60 s")])
def test_run_grid_check_only_validates_without_training(tmp_path, setting, error):
    """AC3_CHECK_ONLY=1 (run here before a device call): the deadline check and every run's
    config validated (experiments.run --check), no $OUT needed, nothing trained or written."""
    code = _copy_code(tmp_path / "code")
    env = dict(os.environ, AC3_CHECK_ONLY="1", JAX_PLATFORMS="cpu",
               PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}")
    env.pop("OUT", None)
    env.pop("AC3_GRID_ROOT", None)
    cmd = ["bash", "experiments/device/run_grid.sh", "g", "300", "1", "--", "--tasks",
           "probe_countdown", "--methods", "ac3", "bc", "--preset", "smoke", "--seeds", "0", "1",
           "--vmap-seeds", "--set", setting]
    r = subprocess.run(cmd, cwd=code, env=env, capture_output=True, text=True, timeout=300)
    if error is None:
        assert r.returncode == 0, r.stderr[-2000:]
        assert "4 runs as 2 programs, configs valid" in r.stdout
        assert "probe_countdown-ac3-s0 + probe_countdown-ac3-s1" in r.stdout
    else:
        assert r.returncode != 0 and error in r.stderr
    assert not (code / "experiments" / "results" / "g").exists()
