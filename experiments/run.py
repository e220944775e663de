"""Experiment grids: tasks × methods × seeds, or one of the paper's ablations, with a summary.

  python -m experiments.run --name main --tasks saucepan_to_hob reach_target_dual \\
      --methods ac3 bc --seeds 0 1 2 --preset paper [--set agent.nstep=8 ...]
  python -m experiments.run --ablation nC [--tasks saucepan_to_hob] [--seeds 0 1 2] [--preset paper]
  make experiment NAME=main TASKS="saucepan_to_hob" METHODS="ac3 bc" SEEDS="0 1 2" PRESET=paper
  make ablation NAME=nC [TASK=saucepan_to_hob] [PRESET=paper] [SEEDS="0 1 2"]

Each run is one call of the trainer's CLI, ``ac3_jax.train.main([...])``, made one after the
other in this process, into ``<out-root>/<name>/<task>-<label>-s<seed>/`` (out-root defaults to
``experiments/results``; the label is the method, or the ablation variant's label such as
``ac3-n1C16``). ``--vmap-seeds``: the seeds of one (task, label) — runs identical but for the
seed — train as one vmapped program (``ac3_jax.multiseed.train_seeds``, the trainer's
``--seeds``: one jitted iteration for all seeds, one compile), into the same run folders, with
the same markers, logs and summary as separate runs; under ``--jobs`` such a group is one
worker. Variants whose overrides differ only in ``agent.nstep`` and ``agent.lambda_q`` join one
group too (n and λ_Q are then traced per-run values, ``ac3_jax.multiseed.train_members`` through
the trainer's ``main_members``): the ``nC`` ablation trains as two programs, its four C = 16
variants (all seeds) in one and 4-4 in the other; the ``lambda_q`` sweep as one. Without the
flag, runs go one after the other, each with its own compile (see the compilation cache below).

Re-running the same command skips every run whose ``summary.json`` exists (``--force`` deletes
the run folder and trains it again); a run folder with checkpoints but no summary (interrupted)
is continued with the trainer's ``--resume``; a folder with neither is cleared and started over.
``--extend`` also continues runs that ``max_wall_s`` stopped (their summary says
``stopped_early``) from their last checkpoint, keeping the old summary as
``summary.attempt<k>.json``: a run longer than one device call is two calls of the same command
on a machine that kept the grid folder (``experiments/device/run_grid.sh``, ``AC3_GRID_ROOT``);
the second may give another ``max_wall_s`` (``ATTEMPT_ONLY``), nothing else. Each run folder
gets a marker ``run.json`` (what was asked: preset, method, overrides; attempts, where each
attempt's rows start in metrics.jsonl). A finished run asked again with another preset
or other overrides is an error (use another ``--name`` or ``--force``), never silently reused.

``--set key=value`` is passed to the trainer as ``--key value`` (booleans as ``--key`` /
``--no_key``); keys are TrainConfig fields, nested ones dotted (``agent.nstep``,
``reward.shaping``), checked with their types (and every run's config with
``ac3_jax.config.validate``) before anything runs. ``--set LABEL:key=value`` limits an override
to one method or variant label, e.g. ``--set bc:total_env_steps=50000`` for the paper's 50k-step
BC baseline next to AC3's 100k env steps (for method=bc the trainer counts updates). Ablations live in
``experiments/configs/ablations/<name>.json``: a list of ``{"label": ..., "overrides": {...}}``
(overrides as in ``--set``; an optional ``"method"`` defaults to ``ac3``); every variant runs as
its own method label. ``--variants`` picks some of them.

After the runs, ``<out-root>/<name>/summary.json`` aggregates every finished run in the grid
folder (also those of earlier invocations, e.g. another task) per (task, label): mean ± std over
seeds (population std, ddof = 0) of the score, env steps, updates and wall-clock, the device,
the per-seed numbers, and the exact command line that regenerates that entry. The score of a
seed is the mean eval success rate of its last three evaluations (PAPER.md: 25 episodes per
evaluation in the paper preset), read from metrics.jsonl (each eval step once, the last row
written wins — a resumed run re-logs the steps after its checkpoint); for a run that was never
resumed it equals the trainer's ``success_last3_mean``. Wall-clock is the trainer's ``wall_s``,
plus the earlier attempts' last logged ``time/wall_s`` for a resumed run; it includes the
trainer's start-up (demos, goal-net pre-training, compilation).

XLA's persistent compilation cache is on by default (``--compile-cache DIR``, default
``~/.cache/ac3-jax/jax``; ``--no-compile-cache`` turns it off): the second seed of a config
then loads the compiled functions instead of compiling them again (2-core CPU, smoke preset on
probe_countdown: 8 s instead of 54 s for an ac3 run; metrics identical). This lowers the
wall-clock of every run after the first one of a config; the grid summary records the cache.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime as _dt
import json
import os
import re
import shlex
import shutil
import sys
import typing
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # `python experiments/run.py` as well as `python -m experiments.run`
    sys.path.insert(0, str(ROOT))

DEFAULT_OUT_ROOT = ROOT / "experiments" / "results"
ABLATION_DIR = ROOT / "experiments" / "configs" / "ablations"
DEFAULT_CACHE = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "ac3-jax" / "jax"
ABLATION_DEFAULTS = {"tasks": ["saucepan_to_hob"], "preset": "paper", "seeds": [0, 1, 2]}
MANAGED = ("task", "seed", "run_dir", "resume", "preset")  # set by the grid, not by --set
MARKER = "run.json"


# ---- overrides ---------------------------------------------------------------------------------
def _hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def field_type(key: str):
    """Type of the TrainConfig field ``key`` (dotted for nested: ``agent.nstep``)."""
    from ac3_jax.config import TrainConfig

    cls, parts = TrainConfig, key.split(".")
    for i, part in enumerate(parts):
        hints = _hints(cls)
        if part not in hints:
            where = ".".join(parts[:i]) or "TrainConfig"
            prefix = ".".join(parts[:i]) + "." if i else ""
            raise ValueError(f"unknown config field {key!r}: {where} has no field {part!r}; valid: "
                             f"{sorted(prefix + k for k in hints)}")
        t = hints[part]
        if i < len(parts) - 1:
            if not dataclasses.is_dataclass(t):
                raise ValueError(f"config field {'.'.join(parts[:i + 1])!r} has no sub-fields "
                                 f"(asked {key!r})")
            cls = t
        elif dataclasses.is_dataclass(t):
            raise ValueError(f"config field {key!r} is a group; set one of its fields, e.g. "
                             f"{key}.{next(iter(_hints(t)))}")
    return t


def coerce(key: str, value: Any) -> Any:
    """``value`` (a string from --set or a JSON value) as the type of field ``key``."""
    if key in MANAGED:
        raise ValueError(f"{key!r} is set by the grid (--tasks/--seeds/--preset/--out-root), "
                         "not by an override")
    t = field_type(key)
    origin = typing.get_origin(t)
    if origin is typing.Literal:
        allowed = typing.get_args(t)
        if str(value) not in allowed:
            raise ValueError(f"{key}={value!r}; allowed: {list(allowed)}")
        return str(value)
    if t is bool:
        if isinstance(value, bool):
            return value
        s = str(value).strip().lower()
        if s in ("1", "true", "yes", "on"):
            return True
        if s in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"{key}={value!r} is not a boolean (true/false)")
    if t in (int, float, str):
        if t is int and isinstance(value, float) and value.is_integer():
            value = int(value)
        if t is int and isinstance(value, float):
            raise ValueError(f"{key}={value!r} must be an integer")
        try:
            return t(value)
        except (TypeError, ValueError):
            raise ValueError(f"{key}={value!r} is not a valid {t.__name__}") from None
    raise ValueError(f"config field {key!r} (type {t}) cannot be set from the command line; "
                     "put it in a preset (experiments/configs/*.json)")


def normalize(overrides: dict[str, Any]) -> dict[str, Any]:
    return {k: coerce(k, v) for k, v in overrides.items()}


def parse_set(items: list[str] | None) -> dict[str, dict[str, Any]]:
    """``["agent.nstep=8", "bc:total_env_steps=50000"]`` → {"": {"agent.nstep": 8},
    "bc": {"total_env_steps": 50000}}: a ``LABEL:`` prefix limits an override to that method
    (or ablation variant) label."""
    out: dict[str, dict[str, Any]] = {"": {}}
    for item in items or []:
        if "=" not in item:
            raise ValueError(f"--set {item!r}: expected [LABEL:]key=value, e.g. agent.nstep=8")
        k, v = item.split("=", 1)
        label, _, k = k.strip().rpartition(":")
        k = k.lstrip("-").replace("-", "_")
        scope = out.setdefault(label, {})
        if k in scope:
            raise ValueError(f"--set {label + ':' if label else ''}{k} given twice")
        scope[k] = v
    try:
        return {label: normalize(ov) for label, ov in out.items()}
    except ValueError as e:
        raise ValueError(f"--set: {e}") from None


def override_args(overrides: dict[str, Any]) -> list[str]:
    """Typed overrides → trainer CLI flags (``--agent.nstep 8``, ``--agent.actor_on_all``,
    ``--agent.no_actor_on_all``)."""
    args: list[str] = []
    for k, v in overrides.items():
        if isinstance(v, bool):
            head, _, name = k.rpartition(".")
            args.append(f"--{k}" if v else f"--{head + '.' if head else ''}no_{name}")
        else:
            args += [f"--{k}", str(v)]
    return args


def trainer_argv(preset: str, task: str, method: str, seed: int | None, overrides: dict[str, Any],
                 run_dir: Path | str | None = None, resume: bool = False,
                 seeds: list[int] | None = None) -> list[str]:
    """The trainer's CLI flags for one run; with ``seeds``, for those seeds vmapped (``--seeds``;
    ``run_dir`` then holds ``{seed}``)."""
    argv = ["--preset", preset, "--task", task, "--method", method]
    argv += ["--seeds", *map(str, seeds)] if seeds is not None else ["--seed", str(seed)]
    argv += override_args({k: v for k, v in overrides.items() if k != "method"})
    if run_dir is not None:
        argv += ["--run-dir", str(run_dir)]
    if resume:
        argv.append("--resume")
    return argv


def resolve_config(preset: str, task: str, method: str = "ac3", seed: int = 0,
                   overrides: dict[str, Any] | None = None):
    """The TrainConfig the trainer would build for these flags (through its own CLI parser)."""
    from ac3_jax.train import build_config

    argv = trainer_argv(preset, task, method, seed, normalize(overrides or {}))
    try:
        return build_config(argv)
    except SystemExit as e:  # tyro prints its message and exits
        raise ValueError(f"the trainer's CLI rejected {shlex.join(argv)} (exit {e.code})") from None


# ---- ablations ---------------------------------------------------------------------------------
def available_ablations() -> list[str]:
    return sorted(p.stem for p in ABLATION_DIR.glob("*.json"))


def load_ablation(name: str) -> list[dict[str, Any]]:
    """The variants of ablation ``name``: [{"label", "method", "overrides"}] (typed overrides)."""
    path = ABLATION_DIR / f"{name}.json"
    if not path.exists():
        raise ValueError(f"unknown ablation {name!r}; valid ablations: {available_ablations()} "
                         f"(files in {ABLATION_DIR})")
    raw = json.loads(path.read_text())
    if not isinstance(raw, list) or not raw:
        raise ValueError(f"{path}: expected a non-empty list of {{'label', 'overrides'}}")
    out, seen = [], set()
    for i, v in enumerate(raw):
        if not isinstance(v, dict) or "label" not in v or not isinstance(v.get("overrides", {}), dict):
            raise ValueError(f"{path}[{i}]: expected {{'label': str, 'overrides': {{...}}}}, got {v!r}")
        extra = set(v) - {"label", "overrides", "method"}
        if extra:
            raise ValueError(f"{path}[{i}]: unknown keys {sorted(extra)}")
        label = str(v["label"])
        if label in seen or not label or any(c in label for c in "/: "):
            raise ValueError(f"{path}[{i}]: label {label!r} is empty, duplicated or has '/', ':' or ' '")
        seen.add(label)
        overrides = dict(v.get("overrides", {}))
        method = str(overrides.pop("method", v.get("method", "ac3")))
        try:
            overrides = normalize(overrides)
        except ValueError as e:
            raise ValueError(f"{path} variant {label!r}: {e}") from None
        out.append({"label": label, "method": coerce("method", method), "overrides": overrides})
    return out


# ---- the plan ----------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class RunSpec:
    task: str
    label: str
    method: str
    seed: int
    preset: str
    overrides: dict[str, Any]
    ablation: str | None
    index: int  # position of the label in --methods / the ablation (ordering of the summary)
    common: dict[str, Any] = dataclasses.field(default_factory=dict)
    """The --set part of the overrides, as given: ``key`` or ``LABEL:key`` (for commands)."""

    @property
    def folder(self) -> str:
        return f"{self.task}-{self.label}-s{self.seed}"

    def ident(self) -> dict[str, Any]:
        """What must match for a finished run to be reused."""
        return {"task": self.task, "label": self.label, "method": self.method, "seed": self.seed,
                "preset": self.preset, "overrides": self.overrides, "ablation": self.ablation}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.run",
                                description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--name", help="grid folder name under --out-root (default: the ablation name)")
    p.add_argument("--tasks", nargs="+", help="tasks (ablations: default saucepan_to_hob)")
    p.add_argument("--methods", nargs="+", help="trainer methods: ac3, bc (default both; not with --ablation)")
    p.add_argument("--seeds", nargs="+", type=int, help="seeds (default 0 1 2)")
    p.add_argument("--preset", help="trainer preset, experiments/configs/<name>.json (default paper)")
    p.add_argument("--set", action="append", default=[], metavar="[LABEL:]KEY=VALUE",
                   help="config override for every run (or for one method/variant label), e.g. "
                        "--set agent.nstep=8 --set bc:total_env_steps=50000 (repeatable)")
    p.add_argument("--ablation", help=f"run one of the paper's ablations: {available_ablations()}")
    p.add_argument("--variants", nargs="+", help="only these labels of the ablation")
    p.add_argument("--out-root", default=None, help=f"default {DEFAULT_OUT_ROOT.relative_to(ROOT)}")
    p.add_argument("--force", action="store_true", help="delete and retrain finished runs too")
    p.add_argument("--extend", action="store_true",
                   help="continue runs that max_wall_s stopped (summary says stopped_early) from "
                        "their last checkpoint, e.g. in the next device call; their summary.json "
                        "is kept as summary.attempt<k>.json")
    p.add_argument("--keep-going", action="store_true",
                   help="after a failed run, go on with the others (exit code 1 at the end)")
    p.add_argument("--summary-only", action="store_true", help="train nothing; rewrite summary.json")
    p.add_argument("--check", action="store_true",
                   help="train nothing and write nothing: build and validate every run's config, "
                        "print the runs and the programs they make, exit (a device call's "
                        "arguments checked here before the call)")
    p.add_argument("--compile-cache", default=str(DEFAULT_CACHE),
                   help="XLA persistent compilation cache folder (default %(default)s)")
    p.add_argument("--no-compile-cache", action="store_true")
    p.add_argument("--jobs", type=int, default=1,
                   help="runs trained at the same time, each in its own process sharing the "
                        "accelerator (GPU memory split evenly; output in <grid>/<run>.log). On one "
                        "GPU the processes time-slice it (measured: no more throughput than one "
                        "process); prefer --vmap-seeds for seeds")
    p.add_argument("--vmap-seeds", action="store_true",
                   help="train the seeds of each (task, method/variant) as one vmapped program in "
                        "one process (the trainer's --seeds): one compile, and on one GPU, where "
                        "an update is latency-bound, far less time than the seeds one by one "
                        "(H100: 3 seeds at 1.51x one seed's update rate); ablation variants that "
                        "differ only in agent.nstep / agent.lambda_q join one program (nC: two "
                        "programs, lambda_q: one)")
    p.add_argument("--only", nargs="+", help=argparse.SUPPRESS)  # one worker's runs (--jobs)
    return p


def plan(args: argparse.Namespace) -> tuple[str, list[RunSpec]]:
    sets = parse_set(args.set)
    common = sets.pop("")
    if args.ablation:
        if args.methods:
            raise ValueError("--methods does not go with --ablation (the variants are the methods)")
        variants = load_ablation(args.ablation)
        if args.variants:
            labels = [v["label"] for v in variants]
            bad = [v for v in args.variants if v not in labels]
            if bad:
                raise ValueError(f"--variants {bad} not in ablation {args.ablation!r}: {labels}")
            variants = [v for v in variants if v["label"] in args.variants]
        tasks = args.tasks or ABLATION_DEFAULTS["tasks"]
        seeds = args.seeds if args.seeds is not None else ABLATION_DEFAULTS["seeds"]
        preset = args.preset or ABLATION_DEFAULTS["preset"]
        name = args.name or args.ablation
        methods = [(v["label"], v["method"], v["overrides"]) for v in variants]
    else:
        if args.variants:
            raise ValueError("--variants needs --ablation")
        if not args.name:
            raise ValueError("--name is required (the grid folder under --out-root)")
        if not args.tasks:
            raise ValueError("--tasks is required (e.g. --tasks saucepan_to_hob)")
        tasks, preset, name = args.tasks, args.preset or "paper", args.name
        seeds = args.seeds if args.seeds is not None else [0, 1, 2]
        ms = args.methods or ["ac3", "bc"]
        if "method" in common or any("method" in v for v in sets.values()):
            raise ValueError("use --methods, not --set method=...")
        methods = [(m, coerce("method", m), {}) for m in ms]
    labels = [m[0] for m in methods]
    unknown = sorted(set(sets) - set(labels))
    if unknown:
        raise ValueError(f"--set {unknown[0]}:...: no method/variant {unknown[0]!r} in this grid; "
                         f"labels: {labels}")
    if "/" in name or name in ("", ".", ".."):
        raise ValueError(f"--name {name!r} must be a plain folder name")
    if len(set(seeds)) != len(seeds) or len(set(labels)) != len(labels):
        raise ValueError("--seeds and --methods/--variants must not repeat")
    if len(set(tasks)) != len(tasks):
        raise ValueError("--tasks must not repeat")
    specs = []
    for i, (label, method, own) in enumerate(methods):
        mine = sets.get(label, {})
        for given in (common, mine):
            clash = sorted(set(given) & set(own))
            if clash:
                raise ValueError(f"--set {clash} conflicts with ablation {args.ablation!r} variant "
                                 f"{label!r}, which sets them itself")
        overrides = {**common, **mine, **own}
        set_args = {**common, **{f"{label}:{k}": v for k, v in mine.items()}}
        specs += [RunSpec(t, label, method, s, preset, overrides, args.ablation, i, set_args)
                  for t in tasks for s in seeds]
    specs.sort(key=lambda sp: (tasks.index(sp.task), sp.index, seeds.index(sp.seed)))
    if getattr(args, "only", None):
        folders = {sp.folder for sp in specs}
        bad = sorted(set(args.only) - folders)
        if bad:
            raise ValueError(f"--only {bad}: not runs of this grid; runs: {sorted(folders)}")
        specs = [sp for sp in specs if sp.folder in args.only]
    return name, specs


def check_specs(specs: list[RunSpec]) -> None:
    """Build and validate every run's config before anything trains (fail fast, say which)."""
    from ac3_jax.config import validate
    from envs.registry import TASKS

    for sp in specs:
        try:
            cfg = resolve_config(sp.preset, sp.task, sp.method, sp.seed, sp.overrides)
            validate(cfg, tuple(TASKS))
        except ValueError as e:
            raise ValueError(f"run {sp.folder}: {e}") from None


# ---- running -----------------------------------------------------------------------------------
def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _has_checkpoints(run_dir: Path) -> bool:
    return _latest_checkpoint(run_dir) is not None


def _count_lines(path: Path) -> int:
    if not path.exists():
        return 0
    with open(path) as f:
        return sum(1 for line in f if line.strip())


def read_marker(run_dir: Path) -> dict | None:
    p = Path(run_dir) / MARKER
    return json.loads(p.read_text()) if p.exists() else None


def _write_marker(run_dir: Path, marker: dict) -> None:
    tmp = run_dir / (MARKER + ".tmp")
    tmp.write_text(json.dumps(marker, indent=2))
    tmp.replace(run_dir / MARKER)


# Overrides that only say when an attempt stops, not what the run is: a resumed or extended run
# may change them (a second device call sized to the budget that is left).
ATTEMPT_ONLY = ("max_wall_s",)


def _comparable(ident: dict) -> dict:
    over = {k: v for k, v in (ident.get("overrides") or {}).items() if k not in ATTEMPT_ONLY}
    return {**ident, "overrides": over}


def _mismatch(marker: dict | None, sp: RunSpec) -> str | None:
    if marker is None:
        return "it has no run.json marker (not made by experiments/run.py)"
    want = _comparable(sp.ident())
    have = _comparable({k: marker.get(k) for k in sp.ident()})
    diff = [k for k in want if json.dumps(want[k], sort_keys=True) != json.dumps(have[k], sort_keys=True)]
    if diff:
        return "it was made with " + ", ".join(f"{k}={have[k]!r}" for k in diff) + \
               "; now asked " + ", ".join(f"{k}={want[k]!r}" for k in diff)
    return None


def check_existing(specs: list[RunSpec], grid_dir: Path) -> None:
    """Refuse, before anything trains, to reuse a finished or checkpointed run folder that was
    made with another preset, method or overrides (without --force)."""
    for sp in specs:
        d = Path(grid_dir) / sp.folder
        if (d / "summary.json").exists() or _has_checkpoints(d):
            why = _mismatch(read_marker(d), sp)
            if why:
                state = "is finished" if (d / "summary.json").exists() else "holds checkpoints"
                raise ValueError(f"{d} {state} but {why}. Use another --name, or --force to "
                                 "train it again")


def reopen_stopped(specs: list[RunSpec], grid_dir: Path, log=print) -> list[str]:
    """``--extend``: make each run that ``max_wall_s`` stopped early and that left a checkpoint
    an interrupted run again (its ``summary.json`` renamed to ``summary.attempt<k>.json``, k =
    attempts so far), so the grid resumes it. Runs that finished their steps are left finished;
    a stopped run without a checkpoint cannot be continued and is left as it is (logged).
    Returns the reopened run folders."""
    out = []
    for sp in specs:
        d = Path(grid_dir) / sp.folder
        path = d / "summary.json"
        if not path.exists():
            continue
        try:
            stopped = bool(json.loads(path.read_text()).get("stopped_early"))
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"{path} is unreadable ({e}); --extend cannot tell whether the run "
                             "stopped early") from None
        if not stopped:
            continue
        if not _has_checkpoints(d):
            log(f"[extend] {sp.folder}: stopped early but has no checkpoint; left finished")
            continue
        marker = read_marker(d) or {}
        why = _mismatch(marker, sp)
        if why:
            raise ValueError(f"{d} stopped early but {why}; --extend continues a run only with "
                             "its own settings")
        k = len(marker.get("attempts", []))
        path.rename(d / f"summary.attempt{k}.json")
        log(f"[extend] {sp.folder}: stopped early at step {_latest_checkpoint(d)}; resuming it")
        out.append(sp.folder)
    return out


def _latest_checkpoint(run_dir: Path) -> int | None:
    ck = Path(run_dir) / "checkpoints"
    steps = [int(p.name) for p in ck.iterdir() if p.is_dir() and p.name.isdigit()] if ck.is_dir() else []
    return max(steps) if steps else None


def _prepare(sp: RunSpec, run_dir: Path, force: bool, log) -> tuple[bool, dict] | None:
    """Ready ``run_dir`` for an attempt: None if the run is finished (skip it), else (resume,
    marker): resume when it holds checkpoints; a folder started but never checkpointed is
    cleared. A finished or checkpointed folder made with other settings is an error."""
    run_dir = Path(run_dir)
    marker = read_marker(run_dir) if run_dir.exists() else None
    if force and run_dir.exists():
        shutil.rmtree(run_dir)
        marker = None
    if (run_dir / "summary.json").exists():
        why = _mismatch(marker, sp)
        if why:
            raise ValueError(f"{run_dir} is finished but {why}. Use another --name, or --force "
                             "to retrain it")
        log(f"[skip] {sp.folder}: summary.json exists (--force retrains)")
        return None
    resume = _has_checkpoints(run_dir)
    if resume:
        why = _mismatch(marker, sp)
        if why:
            raise ValueError(f"{run_dir} holds checkpoints but {why}. Use another --name, or "
                             "--force to start it over")
    elif run_dir.exists():  # started but never checkpointed: start over (no duplicated rows)
        shutil.rmtree(run_dir)
        marker = None
    run_dir.mkdir(parents=True, exist_ok=True)
    marker = marker or {**sp.ident(), "attempts": []}
    marker["index"], marker["set"] = sp.index, sp.common
    return resume, marker


def _attempt(items: list[tuple[RunSpec, Path, dict]], argv: list[str] | list[list[str]],
             resume: bool, log) -> None:
    """One call of the trainer for these runs, recorded as an attempt in each run's marker (with
    its error, if it fails). ``argv``: the trainer's CLI flags (``main``: one run, or vmapped
    seeds through --seeds), or one single-run argv per item (``main_members``: runs that differ
    in agent.nstep or agent.lambda_q, vmapped; each marker records its run's own argv)."""
    from ac3_jax import train as train_mod

    per_run = bool(argv) and not isinstance(argv[0], str)
    argvs = list(argv) if per_run else [argv] * len(items)
    for (sp, run_dir, marker), own in zip(items, argvs):
        attempt = {"started": _now(), "resume": resume, "argv": own,
                   "metrics_start_line": _count_lines(run_dir / "metrics.jsonl")}
        if len(items) > 1:
            attempt["vmapped_with"] = [other.folder for other, _, _ in items]
        marker["attempts"].append(attempt)
        _write_marker(run_dir, marker)
    what = ", ".join(sp.folder for sp, _, _ in items) + (" (vmapped)" if len(items) > 1 else "")
    how = ("ac3_jax.train.main_members of the runs " + " | ".join(shlex.join(a) for a in argvs)
           if per_run else f"python -m ac3_jax.train {shlex.join(argv)}")
    log(f"[{'resume' if resume else 'train'}] {what}: {how}")
    try:
        if per_run:
            train_mod.main_members(argvs)
        else:
            train_mod.main(argv)
    except BaseException as e:
        for _, run_dir, marker in items:
            marker["attempts"][-1]["error"] = f"{type(e).__name__}: {e}"[:2000]
            _write_marker(run_dir, marker)
        raise
    for _, run_dir, marker in items:
        marker["attempts"][-1]["finished"] = _now()
        _write_marker(run_dir, marker)


def run_one(sp: RunSpec, run_dir: Path, force: bool = False, log=print) -> str:
    """Train (or skip, or resume) one run. Returns 'skipped', 'trained' or 'resumed'."""
    run_dir = Path(run_dir)
    prep = _prepare(sp, run_dir, force, log)
    if prep is None:
        return "skipped"
    resume, marker = prep
    argv = trainer_argv(sp.preset, sp.task, sp.method, sp.seed, sp.overrides, run_dir, resume)
    _attempt([(sp, run_dir, marker)], argv, resume, log)
    return "resumed" if resume else "trained"


VMAPPED_OVERRIDES = ("agent.nstep", "agent.lambda_q")
"""Overrides that runs of one vmapped program may differ in (traced: ac3_jax.train.Hyper)."""


def group_specs(specs: list[RunSpec]) -> list[list[RunSpec]]:
    """Runs identical but for the seed and the ``VMAPPED_OVERRIDES`` (task, method, preset,
    ablation, the other overrides; the label may differ with them), in the order of their first
    run: the groups ``--vmap-seeds`` trains as one program each."""
    groups: dict[str, list[RunSpec]] = {}
    for sp in specs:
        ident = {k: v for k, v in sp.ident().items() if k not in ("seed", "label")}
        ident["overrides"] = {k: v for k, v in sp.overrides.items() if k not in VMAPPED_OVERRIDES}
        groups.setdefault(json.dumps(ident, sort_keys=True), []).append(sp)
    return list(groups.values())


def run_group(specs: list[RunSpec], grid_dir: Path, force: bool = False, log=print,
              status: dict[str, str] | None = None) -> dict[str, str]:
    """Train the runs ``specs`` (one group of ``group_specs``) as one vmapped program: finished
    runs are skipped; the others train together when they start from the same checkpoint step
    (or none; a group split by interrupted checkpoints trains as one program per step), through
    the trainer's ``--seeds`` when they share a label, else its ``main_members`` (variants that
    differ in agent.nstep or agent.lambda_q). Fills and returns ``status`` {run folder:
    'skipped' | 'trained' | 'resumed'}."""
    status = {} if status is None else status
    grid_dir = Path(grid_dir)
    if len(specs) == 1:
        status[specs[0].folder] = run_one(specs[0], grid_dir / specs[0].folder, force, log)
        return status
    by_step: dict[int | None, list[tuple[RunSpec, Path, dict]]] = {}
    for sp in specs:
        run_dir = grid_dir / sp.folder
        prep = _prepare(sp, run_dir, force, log)
        if prep is None:
            status[sp.folder] = "skipped"
            continue
        resume, marker = prep
        by_step.setdefault(_latest_checkpoint(run_dir) if resume else None, []).append(
            (sp, run_dir, marker))
    for step, items in by_step.items():
        resume = step is not None
        sp0, run_dir0, _ = items[0]
        if len(items) == 1:
            argv = trainer_argv(sp0.preset, sp0.task, sp0.method, sp0.seed, sp0.overrides,
                                run_dir0, resume)
        elif len({sp.label for sp, _, _ in items}) > 1:  # one argv per run
            argv = [trainer_argv(sp.preset, sp.task, sp.method, sp.seed, sp.overrides, d, resume)
                    for sp, d, _ in items]
        else:
            template = str(grid_dir / f"{sp0.task}-{sp0.label}-s") + "{seed}"
            assert all(template.replace("{seed}", str(sp.seed)) == str(d) for sp, d, _ in items)
            argv = trainer_argv(sp0.preset, sp0.task, sp0.method, None, sp0.overrides, template,
                                resume, seeds=[sp.seed for sp, _, _ in items])
        _attempt(items, argv, resume, log)
        for sp, _, _ in items:
            status[sp.folder] = "resumed" if resume else "trained"
    return status


@contextlib.contextmanager
def compile_cache(path: str | None):
    """XLA's persistent compilation cache in ``path`` for the duration (None: unchanged)."""
    if not path:
        yield
        return
    import jax
    from jax._src import compilation_cache as cc

    old = (jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs)
    Path(path).mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    cc.reset_cache()
    try:
        yield
    finally:
        jax.config.update("jax_compilation_cache_dir", old[0])
        jax.config.update("jax_persistent_cache_min_compile_time_secs", old[1])
        cc.reset_cache()


# ---- reading runs ------------------------------------------------------------------------------
def read_rows(run_dir: Path) -> list[dict]:
    p = Path(run_dir) / "metrics.jsonl"
    if not p.exists():
        return []
    return [json.loads(line) for line in p.read_text().splitlines() if line.strip()]


def attempt_offsets(run_dir: Path, rows: list[dict] | None = None) -> list[tuple[int, float]]:
    """[(first metrics line of attempt k, wall-clock seconds spent before attempt k)]: each
    attempt's ``time/wall_s`` restarts at 0; an earlier attempt counts up to its last logged row."""
    rows = read_rows(run_dir) if rows is None else rows
    marker = read_marker(run_dir) or {}
    starts = sorted({int(a.get("metrics_start_line", 0)) for a in marker.get("attempts", [])} | {0})
    out, before = [], 0.0
    for i, s in enumerate(starts):
        out.append((s, before))
        end = starts[i + 1] if i + 1 < len(starts) else len(rows)
        walls = [r["time/wall_s"] for r in rows[s:end] if r.get("time/wall_s") is not None]
        before += max(walls) if walls else 0.0
    return out


def eval_curve(run_dir: Path) -> list[dict]:
    """Eval rows of a run, one per step (the last written wins), sorted by step, each with
    ``wall_total_s``: the wall-clock counted over all attempts of the run."""
    rows = read_rows(run_dir)
    offs = attempt_offsets(run_dir, rows)
    by_step: dict[int, dict] = {}
    for i, r in enumerate(rows):
        if r.get("kind") != "eval":
            continue
        before = max((b for s, b in offs if s <= i), default=0.0)
        by_step[int(r["step"])] = {**r, "wall_total_s": before + float(r.get("time/wall_s") or 0.0)}
    return [by_step[s] for s in sorted(by_step)]


def _logged_device(run_dir: Path) -> str | None:
    """The card a run printed at start (``device=... demos=`` in ``<grid>/<run>.log``), or None.

    Without a run log (one vmapped program whose output ``run_grid.sh`` kept as ``<grid>/grid.log``)
    the grid log's card, but only if every program start there names the same card: a grid whose
    attempts ran on different cards cannot say which card this run's evaluations came from."""
    pat = r"device=(.+?) demos="
    log = run_dir.parent / f"{run_dir.name}.log"
    try:
        m = re.search(pat, log.read_text(errors="replace"))
        return m.group(1) if m else None
    except OSError:
        pass
    try:
        cards = set(re.findall(pat, (run_dir.parent / "grid.log").read_text(errors="replace")))
    except OSError:
        return None
    return cards.pop() if len(cards) == 1 else None


def ascent_last3(curve: list[dict]) -> float | None:
    """Mean ``eval_ascent/success_rate`` of the last three evaluations (runs with
    ``eval_ascent_steps`` > 0), or None."""
    xs = [e["eval_ascent/success_rate"] for e in curve[-3:] if e.get("eval_ascent/success_rate") is not None]
    return sum(xs) / len(xs) if xs else None


def progress_last3(curve: list[dict]) -> dict[str, float] | None:
    """Mean over the last three evaluations of ``eval/fail_rate`` and each ``eval/progress/<name>``
    (the share of episodes that reached a task's sub-goal), keyed ``fail_rate`` and ``<name>``
    in the evaluator's order; None for runs logged before these read-outs existed."""
    keys = [k for k in (curve[-1] if curve else {}) if k == "eval/fail_rate" or k.startswith("eval/progress/")]
    out = {}
    for k in keys:
        xs = [e[k] for e in curve[-3:] if e.get(k) is not None]
        if xs:
            out[k.removeprefix("eval/").removeprefix("progress/")] = sum(xs) / len(xs)
    return out or None


def partial_record(run_dir: Path) -> dict | None:
    """Per-run numbers of a run that was cut off before its ``summary.json`` (e.g. killed by a
    device call's deadline while saving), from its evaluations so far; None without a marker or
    an evaluation. Marked ``unfinished``; the score is the mean of its last 3 evaluations, as for
    a finished run. Env steps and updates are those of its last evaluation (BC: updates only)."""
    run_dir = Path(run_dir)
    marker = read_marker(run_dir)
    curve = [e for e in eval_curve(run_dir) if e.get("eval/success_rate") is not None]
    if not marker or not curve:
        return None
    cfg = json.loads((run_dir / "config.json").read_text()) if (run_dir / "config.json").exists() else {}
    step = int(curve[-1]["step"])
    if marker["method"] == "bc":
        env_steps, updates = 0, step
    else:
        per_iter = int(cfg.get("env_steps_per_iter", 0)) * int(cfg.get("num_envs", 0))
        env_steps = step
        updates = step * int(cfg["updates_per_iter"]) // per_iter if per_iter else None
    last3 = [e["eval/success_rate"] for e in curve[-3:]]
    return {
        "folder": run_dir.name, "seed": marker.get("seed", cfg.get("seed")),
        "success_last3_mean": sum(last3) / len(last3), "trainer_success_last3_mean": None,
        "final_success_rate": curve[-1]["eval/success_rate"], "env_steps": env_steps,
        "updates": updates, "steps": step, "wall_s": float(curve[-1]["wall_total_s"]),
        "device": _logged_device(run_dir), "attempts": len(marker.get("attempts", [])) or 1,
        "eval_episodes": cfg.get("eval_episodes"), "marker": marker, "unfinished": True,
        "ascent_success_last3_mean": ascent_last3(curve),
        "progress_last3": progress_last3(curve),
    }


def run_record(run_dir: Path, partial: bool = False) -> dict | None:
    """Per-run numbers for the grid summary, or None if the run is not finished (with
    ``partial``: an unfinished run's numbers so far, see ``partial_record``)."""
    run_dir = Path(run_dir)
    if not (run_dir / "summary.json").exists():
        return partial_record(run_dir) if partial else None
    s = json.loads((run_dir / "summary.json").read_text())
    marker = read_marker(run_dir) or {}
    curve = eval_curve(run_dir)
    last3 = [e["eval/success_rate"] for e in curve[-3:] if e.get("eval/success_rate") is not None]
    score = sum(last3) / len(last3) if last3 else s.get("success_last3_mean")
    offs = attempt_offsets(run_dir)
    wall = float(s["wall_s"]) + (offs[-1][1] if offs else 0.0)
    cfg = json.loads((run_dir / "config.json").read_text()) if (run_dir / "config.json").exists() else {}
    return {
        "folder": run_dir.name, "seed": s["seed"], "success_last3_mean": score,
        "trainer_success_last3_mean": s.get("success_last3_mean"),
        "final_success_rate": s.get("final_success_rate"), "env_steps": s["env_steps"],
        "updates": s["updates"], "steps": s["steps"], "wall_s": wall, "device": s.get("device"),
        "attempts": len(marker.get("attempts", [])) or 1,
        "eval_episodes": cfg.get("eval_episodes"), "marker": marker,
        "ascent_success_last3_mean": ascent_last3(curve),
        "progress_last3": progress_last3(curve),
    }


# ---- the grid summary --------------------------------------------------------------------------
def _stats(xs: list[float]) -> tuple[float | None, float | None]:
    import numpy as np

    xs = [x for x in xs if x is not None]
    if not xs:
        return None, None
    a = np.asarray(xs, np.float64)
    return float(a.mean()), float(a.std())  # population std (ddof = 0)


def _fmt_cmd(argv: list[str]) -> str:
    return shlex.join(["python", "-m", "experiments.run", *argv])


def _common_overrides(marker: dict) -> dict[str, Any]:
    """The --set part of a run's overrides (an ablation variant's own overrides removed)."""
    if "set" in marker:
        return marker["set"]
    if not marker.get("ablation"):
        return marker["overrides"]
    try:
        own = next(v["overrides"] for v in load_ablation(marker["ablation"]) if v["label"] == marker["label"])
    except (ValueError, StopIteration):
        own = {}
    return {k: v for k, v in marker["overrides"].items() if k not in own}


def regen_command(name: str, out_root: Path | None, ablation: str | None, tasks: list[str],
                  labels: list[str], seeds: list[int], preset: str, common: dict[str, Any]) -> str:
    """The experiments.run command line that (re)makes these runs and rewrites the summary."""
    if ablation:
        argv = ["--ablation", ablation, "--name", name, "--tasks", *tasks]
        try:
            all_labels = [v["label"] for v in load_ablation(ablation)]
        except ValueError:
            all_labels = None
        if labels != all_labels:
            argv += ["--variants", *labels]
    else:
        argv = ["--name", name, "--tasks", *tasks, "--methods", *labels]
    argv += ["--seeds", *map(str, seeds), "--preset", preset]
    for k, v in common.items():
        argv += ["--set", f"{k}={json.dumps(v) if isinstance(v, bool) else v}"]
    if out_root is not None:
        argv += ["--out-root", str(out_root)]
    return _fmt_cmd(argv)


def grid_commands(name: str, out_root: Path | None, entries: list[dict]) -> list[str]:
    """As few commands as regenerate every entry: entries that share ablation, preset, seeds and
    the --set overrides for all labels go into one command (tasks with the same labels merged);
    label-limited overrides (``bc:key``) come along with their label."""
    groups: dict[tuple, dict[str, list[dict]]] = {}
    for e in entries:
        shared = {k: v for k, v in e["set"].items() if ":" not in k}
        key = (e["ablation"], e["preset"], json.dumps(shared, sort_keys=True), tuple(e["seeds"]))
        groups.setdefault(key, {}).setdefault(e["task"], []).append(e)
    cmds = []
    for (abl, preset, shared, seeds), by_task in groups.items():
        by_labels: dict[tuple[str, ...], list[str]] = {}
        own: dict[str, Any] = {}
        for task, es in by_task.items():
            by_labels.setdefault(tuple(e["method"] for e in es), []).append(task)
            for e in es:
                own.update({k: v for k, v in e["set"].items() if ":" in k})
        for labels, tasks in by_labels.items():
            mine = {k: v for k, v in own.items() if k.split(":")[0] in labels}
            cmds.append(regen_command(name, out_root, abl, tasks, list(labels), list(seeds), preset,
                                      {**json.loads(shared), **mine}))
    return cmds


def summarize(grid_dir: Path, command: str | None = None, out_root: Path | None = None,
              extra: dict | None = None, write: bool = True, partial: bool = False) -> dict:
    """Aggregate every finished run in ``grid_dir`` (into ``grid_dir/summary.json`` if write).
    ``partial`` also takes runs cut off before their summary (each entry then lists them as
    ``unfinished_runs``); it is for figures and cannot be combined with ``write``."""
    if partial and write:
        raise ValueError("summarize: partial=True is for reading only (write=False)")
    grid_dir = Path(grid_dir)
    groups: dict[tuple[str, str], list[dict]] = {}
    for d in sorted(p for p in grid_dir.iterdir() if p.is_dir()):
        rec = run_record(d, partial=partial)
        if rec is None or not rec["marker"]:
            continue
        m = rec["marker"]
        groups.setdefault((m["task"], m["label"]), []).append(rec)
    order = {}
    for (task, label), recs in groups.items():
        order[(task, label)] = (task, recs[0]["marker"].get("index", 0), label)
    entries = []
    for key in sorted(groups, key=lambda k: order[k]):
        task, label = key
        recs = sorted(groups[key], key=lambda r: r["seed"])
        m = recs[0]["marker"]
        seeds = [r["seed"] for r in recs]
        devices = [r["device"] for r in recs]
        uniq = sorted(set(d for d in devices if d))
        e = {"task": task, "method": label, "trainer_method": m["method"], "ablation": m.get("ablation"),
             "preset": m["preset"], "overrides": m["overrides"], "seeds": seeds,
             "runs": [r["folder"] for r in recs]}
        for field, src in (("success", "success_last3_mean"), ("env_steps", "env_steps"),
                           ("updates", "updates"), ("wall_s", "wall_s")):
            vals = [r[src] for r in recs]
            e[f"{field}_mean"], e[f"{field}_std"] = _stats(vals)
            e[f"{field}_per_seed"] = vals
        e["final_success_per_seed"] = [r["final_success_rate"] for r in recs]
        asc = [r["ascent_success_last3_mean"] for r in recs]
        if any(a is not None for a in asc):  # eval_ascent_steps > 0: the diagnostic's score
            e["ascent_success_mean"], e["ascent_success_std"] = _stats(asc)
            e["ascent_success_per_seed"] = asc
        prog = [r.get("progress_last3") for r in recs]
        if all(prog):  # every seed has the read-outs: mean over seeds of each last-3 mean
            st = {k: _stats([p.get(k) for p in prog]) for k in prog[0]}
            e["progress_mean"] = {k: v[0] for k, v in st.items()}
            e["progress_std"] = {k: v[1] for k, v in st.items()}
        e["device"] = uniq[0] if len(uniq) == 1 else ("mixed: " + ", ".join(uniq) if uniq else None)
        e["devices_per_seed"] = devices
        e["eval_episodes"] = recs[0]["eval_episodes"]
        e["attempts_per_seed"] = [r["attempts"] for r in recs]
        e["set"] = _common_overrides(m)
        if partial:
            e["unfinished_runs"] = [r["folder"] for r in recs if r.get("unfinished")]
        e["command"] = regen_command(grid_dir.name, out_root, m.get("ablation"), [task], [label],
                                     seeds, m["preset"], e["set"])
        entries.append(e)
    commands = grid_commands(grid_dir.name, out_root, entries)
    summary = {
        "name": grid_dir.name,
        "command": " && ".join(commands) if commands else None,
        "commands": commands,
        "last_invocation": command,
        "updated": _now(),
        "score": "per seed: mean eval success rate of the last 3 evaluations (eval_episodes "
                 "episodes each); then mean and population std (ddof=0) over seeds",
        "wall_s": "trainer wall-clock per run incl. start-up and compilation, summed over attempts",
        **(extra or {}),
        "entries": entries,
    }
    if write:
        tmp = grid_dir / f"summary.json.{os.getpid()}.tmp"  # workers of --jobs write too
        tmp.write_text(json.dumps(summary, indent=2))
        tmp.replace(grid_dir / "summary.json")
    return summary


def _strip_jobs(argv: list[str]) -> list[str]:
    out, skip = [], False
    for i, a in enumerate(argv):
        if skip:
            skip = False
            continue
        if a == "--jobs":
            skip = True
            continue
        if a.startswith("--jobs="):
            continue
        out.append(a)
    return out


def run_parallel(specs: list[RunSpec], argv: list[str], grid_dir: Path, jobs: int,
                 log=print, vmap_seeds: bool = False) -> dict[str, str]:
    """Train ``specs`` in up to ``jobs`` worker processes at once (``python -m experiments.run
    <same args> --only <run>``); each worker gets 1/jobs of the GPU memory (XLA's preallocation
    fraction; an XLA_PYTHON_CLIENT_MEM_FRACTION already set in the environment is kept, e.g. when
    several grids share one GPU). ``vmap_seeds``: one worker per group of ``group_specs`` (its
    output copied into each of its runs' logs). Returns {run folder: 'done' | 'failed'}."""
    import subprocess
    import threading
    import time as _time

    def tee(src, files):
        for line in iter(src.readline, b""):
            for f in files:
                f.write(line)
                f.flush()
        src.close()

    base = [sys.executable, "-m", "experiments.run", *_strip_jobs(argv)]
    env = dict(os.environ)
    env.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", f"{min(0.9 / jobs, 0.75):.3f}")
    pending = group_specs(specs) if vmap_seeds else [[sp] for sp in specs]
    running, status = {}, {}
    while pending or running:
        while pending and len(running) < jobs:
            group = pending.pop(0)
            folders = [sp.folder for sp in group]
            logs = [open(grid_dir / f"{f}.log", "ab") for f in folders]
            proc = subprocess.Popen(base + ["--only", *folders], cwd=ROOT, env=env,
                                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
            thread = threading.Thread(target=tee, args=(proc.stdout, logs), daemon=True)
            thread.start()
            name = " + ".join(folders)
            running[name] = (proc, logs, thread, folders)
            log(f"[start] {name} (pid {proc.pid}, log{'s' if len(folders) > 1 else ''} "
                f"{', '.join(str(grid_dir / (f + '.log')) for f in folders)})")
        for name, (proc, logs, thread, folders) in list(running.items()):
            rc = proc.poll()
            if rc is not None:
                thread.join()
                for f in logs:
                    f.close()
                del running[name]
                for f in folders:
                    status[f] = "done" if rc == 0 else "failed"
                log(f"[{'done' if rc == 0 else 'failed'}] {name} (exit {rc})")
        _time.sleep(1.0)
    return status


def main(argv: list[str] | None = None) -> dict:
    """Returns {"summary": grid summary, "status": {run folder: skipped|trained|resumed|failed},
    "grid_dir": path}."""
    argv = list(sys.argv[1:] if argv is None else argv)
    from ac3_jax import streams

    streams.ensure_xla_flag_if_asked(argv)  # --set agent.side_streams=true; before jax starts
    args = build_parser().parse_args(argv)
    name, specs = plan(args)
    out_root = Path(args.out_root) if args.out_root else DEFAULT_OUT_ROOT
    grid_dir = out_root / name
    check_specs(specs)
    if args.check:
        groups = group_specs(specs) if args.vmap_seeds else [[sp] for sp in specs]
        print(f"check: grid {grid_dir}: {len(specs)} runs as {len(groups)} program"
              f"{'s' if len(groups) != 1 else ''}, configs valid")
        for g in groups:
            print("  " + " + ".join(sp.folder for sp in g))
        return {"summary": None, "status": {sp.folder: "checked" for sp in specs},
                "grid_dir": str(grid_dir), "failures": []}
    if not args.force:
        check_existing(specs, grid_dir)
    if args.extend and not args.summary_only:
        if args.force:
            raise ValueError("--extend continues stopped runs and --force deletes them: give one")
        reopen_stopped(specs, grid_dir)
    grid_dir.mkdir(parents=True, exist_ok=True)
    cache = None if args.no_compile_cache else args.compile_cache
    rel_root = Path(args.out_root) if args.out_root else None  # named in entry commands if given
    status: dict[str, str] = {}
    failures = []
    if args.jobs < 1:
        raise ValueError(f"--jobs={args.jobs} must be >= 1")
    groups = group_specs(specs) if args.vmap_seeds else [[sp] for sp in specs]
    vmapped = (f" as {len(groups)} vmapped program{'s' if len(groups) != 1 else ''}"
               if args.vmap_seeds else "")
    if args.jobs > 1 and not args.summary_only:
        print(f"grid {grid_dir}: {len(specs)} runs{vmapped}, {args.jobs} at a time")
        status = run_parallel(specs, argv, grid_dir, args.jobs, vmap_seeds=args.vmap_seeds)
        failures = [(f, RuntimeError("worker failed")) for f, st in status.items() if st == "failed"]
    elif not args.summary_only:
        import jax

        if jax.default_backend() == "cpu" and any(s.preset == "paper" for s in specs):
            print("note: the 'paper' preset on CPU takes hours per run; --preset cpu is sized "
                  "for a 2-core CPU")
        print(f"grid {grid_dir}: {len(specs)} runs{vmapped}")
        with compile_cache(cache):
            done = 0
            for group in groups:
                if len(group) == 1:
                    print(f"--- run {done + 1}/{len(specs)}")
                elif len({sp.label for sp in group}) == 1:
                    print(f"--- runs {done + 1}-{done + len(group)}/{len(specs)}: seeds "
                          f"{[sp.seed for sp in group]} vmapped")
                else:
                    print(f"--- runs {done + 1}-{done + len(group)}/{len(specs)}: "
                          f"{[sp.folder for sp in group]} vmapped")
                done += len(group)
                try:
                    run_group(group, grid_dir, args.force, status=status)
                except Exception as e:  # noqa: BLE001
                    failed = [sp.folder for sp in group if sp.folder not in status]
                    for f in failed:
                        status[f] = "failed"
                        failures.append((f, e))
                    if not args.keep_going:
                        summarize(grid_dir, _fmt_cmd(argv), rel_root, {"compile_cache": cache})
                        raise
                    print(f"[failed] {', '.join(failed)}: {type(e).__name__}: {e}")
    summary = summarize(grid_dir, _fmt_cmd(argv), rel_root, {"compile_cache": cache})
    for e in summary["entries"]:
        s, sd = e["success_mean"], e["success_std"]
        score = "n/a" if s is None else f"{s:.3f} ± {sd:.3f}"
        print(f"{e['task']:>20} {e['method']:>14}: success {score} over seeds {e['seeds']}, "
              f"wall {e['wall_s_mean']:.0f} s, {e['device']}")
    print(f"wrote {grid_dir / 'summary.json'}")
    if failures:
        print("failed runs: " + ", ".join(f for f, _ in failures))
    return {"summary": summary, "status": status, "grid_dir": str(grid_dir), "failures": failures}


if __name__ == "__main__":
    try:
        res = main()
    except ValueError as e:
        sys.exit(f"error: {e}")
    sys.exit(1 if res["failures"] else 0)
