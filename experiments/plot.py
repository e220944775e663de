"""Learning curves of a grid: eval success rate vs env steps and vs wall-clock.

  python -m experiments.plot --name main            # experiments/results/main/
  python experiments/plot.py experiments/results/main
  make plot NAME=main

Writes ``curves_steps.png`` and ``curves_wallclock.png`` into the grid folder (and, for runs
that logged the evaluator's sub-goal read-outs, ``progress.png``: see ``plot_progress``; for
env-step methods, ``online.png``: the collection episodes finished and successful so far, see
``plot_online``): one panel per
task, one line per method (ablation variants are methods), mean ± std over seeds (population
std, shaded) of ``eval/success_rate`` at each evaluation. Evaluations are matched by their
index: every seed of a config evaluates at the same steps; a seed with fewer evaluations (an
unfinished run is not in the summary, so only a changed schedule does this) cuts the others
to its length. On the wall-clock figure x is the seeds' mean ``time/wall_s`` at that
evaluation, counted over all attempts of a resumed run.

Chunk-wise BC (method=bc) collects no env steps (its ``step`` counts updates), so on the
env-steps figure it is drawn as a dashed horizontal line at its score (mean over seeds of the
last-3-evaluation mean, the number of the results table) with its ± std band, across the
panel; only in a panel with no env-step method at all it is drawn against its updates (the x
label then says so). On the wall-clock figure BC is an ordinary curve against its own time.

Grids run apart (e.g. AC3 in one device call, BC in another) are overlaid with ``--with``:

  python -m experiments.plot experiments/results/pan_ac3 --with experiments/results/pan_bc --x updates

draws every entry of all the grids, each labelled ``method [grid]``, into ``compare_<x>.png`` and
``compare_wallclock.png`` in the first grid's folder. ``--x updates`` puts every method on its
gradient updates (an env-step method's evaluation step × its updates per env step), so BC is a
curve beside AC3 instead of a line; the title lists every card the runs used. ``--partial``
also draws runs that were cut off before writing their summary (a device call's deadline),
from the evaluations they logged, labelled ``, cut``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from experiments.run import DEFAULT_OUT_ROOT, eval_curve, read_rows, summarize  # noqa: E402


def load_grid(grid_dir: Path, partial: bool = False) -> dict:
    """The grid's summary; with ``partial`` recomputed with the runs cut off before their
    summary (a device deadline) included, each such entry listing them in ``unfinished_runs``."""
    grid_dir = Path(grid_dir)
    path = grid_dir / "summary.json"
    if partial:
        return summarize(grid_dir, write=False, partial=True)
    if not path.exists():  # e.g. a grid still running: aggregate what is finished
        return summarize(grid_dir, write=False)
    return json.loads(path.read_text())


def entry_curves(grid_dir: Path, entry: dict) -> dict | None:
    """→ {steps, wall, mean, std, n_seeds} arrays over the evaluations, or None."""
    curves = [eval_curve(Path(grid_dir) / run) for run in entry["runs"]]
    curves = [[e for e in c if e.get("eval/success_rate") is not None] for c in curves]
    curves = [c for c in curves if c]
    if not curves:
        return None
    n = min(len(c) for c in curves)
    succ = np.array([[e["eval/success_rate"] for e in c[:n]] for c in curves], np.float64)
    steps = np.array([[e["step"] for e in c[:n]] for c in curves], np.float64)
    wall = np.array([[e["wall_total_s"] for e in c[:n]] for c in curves], np.float64)
    out = {"steps": steps.mean(0), "wall": wall.mean(0), "mean": succ.mean(0),
           "std": succ.std(0), "n_seeds": len(curves)}
    key = "eval_ascent/success_rate"  # runs with eval_ascent_steps > 0 (a diagnostic)
    if all(key in e for c in curves for e in c[:n]):
        asc = np.array([[e[key] for e in c[:n]] for c in curves], np.float64)
        out |= {"ascent_mean": asc.mean(0), "ascent_std": asc.std(0)}
    return out


def _time_unit(max_s: float) -> tuple[float, str]:
    if max_s > 2 * 3600:
        return 3600.0, "h"
    if max_s > 120:
        return 60.0, "min"
    return 1.0, "s"


X_AXES = ("steps", "updates")


def _updates_per_step(e: dict) -> float:
    """Gradient updates per evaluation step of an entry: 1 for BC (its steps are updates)."""
    if e["trainer_method"] == "bc" or not e.get("env_steps_mean"):
        return 1.0
    return float(e.get("updates_mean") or 0.0) / float(e["env_steps_mean"])


def collect(grid_dirs: list, x_axis: str = "steps", partial: bool = False) -> tuple[dict, list[str]]:
    """Entries and curves of one or more grids: ({(task, label): (entry, curves)}, grid names).
    With several grids each label is ``method [grid folder]``; ``x_axis = "updates"`` scales
    each curve's steps by its entry's updates per env step (BC: 1). ``partial`` includes runs
    cut off before their summary; their labels end in ``, cut``."""
    if x_axis not in X_AXES:
        raise ValueError(f"x_axis={x_axis!r}: allowed values are {X_AXES}")
    grids = [Path(g) for g in grid_dirs]
    data, names = {}, []
    for g in grids:
        s = load_grid(g, partial)
        names.append(s.get("name", g.name))
        for e in s["entries"]:
            label = e["method"] if len(grids) == 1 else f"{e['method']} [{g.name}]"
            if e.get("unfinished_runs"):
                label += ", cut"
            if (e["task"], label) in data:
                raise ValueError(f"{g}: {e['task']}/{label} given twice")
            c = entry_curves(g, e)
            if c is not None and x_axis == "updates":
                c = {**c, "steps": c["steps"] * _updates_per_step(e)}
            data[(e["task"], label)] = ({**e, "method": label}, c)
    return data, names


def plot_grid(grid_dir: Path, extra: tuple = (), x_axis: str = "steps",
              partial: bool = False) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid_dir = Path(grid_dir)
    grids = [grid_dir, *[Path(g) for g in extra]]
    data, names = collect(grids, x_axis, partial)
    entries = [e for e, _ in data.values()]
    if not entries:
        raise ValueError(f"{', '.join(map(str, grids))}: no finished runs to plot")
    tasks = list(dict.fromkeys(e["task"] for e in entries))
    methods = list(dict.fromkeys(e["method"] for e in entries))
    colors = {m: plt.cm.tab10(i % 10) for i, m in enumerate(methods)}
    title = " + ".join(names)

    out = []
    for kind in (x_axis, "wallclock"):
        fig, axes = plt.subplots(1, len(tasks), figsize=(5.2 * len(tasks), 3.8), squeeze=False)
        all_wall = [c["wall"].max() for _, c in data.values() if c is not None]
        scale, unit = _time_unit(max(all_wall) if all_wall else 1.0)
        for ax, task in zip(axes[0], tasks):
            items = [(e, c) for (t, _), (e, c) in data.items() if t == task and c is not None]
            env_items = [(e, c) for e, c in items if e["trainer_method"] != "bc"]
            xmax = max((c["steps"].max() for _, c in env_items), default=0.0)
            bc_vs_updates = False
            for e, c in items:
                label = f"{e['method']} (n={c['n_seeds']})"
                col = colors[e["method"]]
                if kind == "steps" and e["trainer_method"] == "bc" and env_items:
                    m, s = e["success_mean"], e["success_std"] or 0.0
                    if m is None:
                        continue
                    ax.axhline(m, color=col, ls="--", lw=1.5, label=f"{label}: final score")
                    ax.axhspan(m - s, m + s, color=col, alpha=0.12, lw=0)
                    continue
                if kind in X_AXES:
                    x = c["steps"]
                    bc_vs_updates |= e["trainer_method"] == "bc"
                else:
                    x = c["wall"] / scale
                ax.plot(x, c["mean"], color=col, lw=1.8, marker="o", ms=3, label=label)
                ax.fill_between(x, c["mean"] - c["std"], c["mean"] + c["std"], color=col,
                                alpha=0.18, lw=0)
                if "ascent_mean" in c:  # the same checkpoints evaluated with critic ascent
                    ax.plot(x, c["ascent_mean"], color=col, lw=1.2, ls=":", marker="^", ms=3,
                            label=f"{e['method']} + test-time Q ascent")
            if kind == "updates":
                ax.set_xlabel("gradient updates")
                if items:
                    ax.set_xlim(0, max(c["steps"].max() for _, c in items) * 1.02)
            elif kind == "steps":
                ax.set_xlabel("updates (bc: no env steps)" if bc_vs_updates else "env steps")
                if xmax > 0:
                    ax.set_xlim(0, xmax * 1.02)
            else:
                ax.set_xlabel(f"wall-clock ({unit}), incl. start-up and compilation")
            ax.set_ylabel("eval success rate")
            ax.set_ylim(-0.03, 1.03)
            ax.set_title(task)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8, loc="best")
        devices = sorted({e["device"] for e in entries if e.get("device")})
        mixed = any(e["trainer_method"] == "bc" for e in entries) and any(
            e["trainer_method"] != "bc" for e in entries)
        note = ("mean ± std over seeds; bc (demos only) drawn at its final score"
                if kind == "steps" and mixed else "mean ± std over seeds")
        # two lines: a one-panel figure is too narrow for name, card and note on one
        head = f"{title} — {', '.join(devices)}" if len(grids) == 1 else f"{title}\n{', '.join(devices)}"
        fig.suptitle(f"{head}\n{note}", fontsize=9)
        fig.tight_layout()
        path = grid_dir / (f"curves_{kind}.png" if len(grids) == 1 else f"compare_{kind}.png")
        fig.savefig(path, dpi=120)
        plt.close(fig)
        out.append(path)
    return out


def plot_progress(grid_dir: Path, summary: dict | None = None, partial: bool = False) -> list[Path]:
    """``progress.png``: per task, where the evaluation episodes got to: for each method the
    share of episodes that reached each of the task's sub-goals (``eval/progress/<name>``, in
    the task's order), then success, then the fail rate; mean over seeds of each seed's
    last-3-evaluation mean, ± std. Only entries whose runs logged these read-outs; no figure
    (an empty list) when none did."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid_dir = Path(grid_dir)
    s = summary if summary is not None else load_grid(grid_dir, partial)
    entries = [e for e in s["entries"] if e.get("progress_mean")]
    if not entries:
        return []
    tasks = list(dict.fromkeys(e["task"] for e in entries))
    fig, axes = plt.subplots(1, len(tasks), figsize=(6.0 * len(tasks), 3.8), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        items = [e for e in entries if e["task"] == task]
        goals = [k for k in items[0]["progress_mean"] if k != "fail_rate"]
        cols = goals + ["success", "fail_rate"]
        width = 0.8 / len(items)
        for j, e in enumerate(items):
            m, sd = e["progress_mean"], e.get("progress_std") or {}
            ys = [m.get(k) for k in goals] + [e["success_mean"], m.get("fail_rate")]
            es = [sd.get(k) for k in goals] + [e.get("success_std"), sd.get("fail_rate")]
            x = np.arange(len(cols)) + (j - (len(items) - 1) / 2) * width
            ax.bar(x, [np.nan if y is None else y for y in ys], width,
                   yerr=[0.0 if v is None else v for v in es], capsize=2,
                   color=plt.cm.tab10(j % 10), label=f"{e['method']} (n={len(e['seeds'])})")
        ax.set_xticks(np.arange(len(cols)), cols, rotation=30, ha="right", fontsize=8)
        ax.set_ylim(0, 1.05)
        ax.set_ylabel("share of eval episodes")
        ax.set_title(task)
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize=8, loc="best")
    return _finish(fig, grid_dir, "progress.png", s, entries,
                   "sub-goals reached (last-3-evaluation mean per seed; mean ± std over seeds)")


def _finish(fig, grid_dir: Path, filename: str, summary: dict, entries: list, what: str) -> list[Path]:
    """Title (grid name, the entries' cards, ``what``), save into the grid folder, close."""
    import matplotlib.pyplot as plt

    devices = sorted({e["device"] for e in entries if e.get("device")})
    fig.suptitle(f"{summary.get('name', grid_dir.name)} — {', '.join(devices)}\n{what}", fontsize=9)
    fig.tight_layout()
    path = grid_dir / filename
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return [path]


def online_curve(run_dir: Path) -> dict | None:
    """Cumulative collection episodes and successful ones of an env-step run against env
    steps, from its train rows (``train/episodes``: episodes finished in the row's logging
    window; ``train/success_rate``: their success share, NaN for an empty window). One row per
    step, the last written winning (a resumed run re-logs the steps after its checkpoint).
    → {steps, episodes, successes} float arrays, or None when no train row has episodes."""
    by_step = {}
    for r in read_rows(run_dir):
        if r.get("kind") == "train" and r.get("train/episodes") is not None:
            by_step[int(r["step"])] = r
    if not by_step:
        return None
    steps = sorted(by_step)
    eps = np.array([float(by_step[t]["train/episodes"]) for t in steps])
    # an empty window's rate is NaN (or absent): it adds no successes
    rate = np.nan_to_num(np.array([by_step[t].get("train/success_rate", np.nan) for t in steps], np.float64))
    succ = np.round(eps * rate)
    return {"steps": np.array(steps, np.float64), "episodes": np.cumsum(eps),
            "successes": np.cumsum(succ)}


def plot_online(grid_dir: Path, summary: dict | None = None, partial: bool = False) -> list[Path]:
    """``online.png``: per task, how much online data each env-step method had collected by
    each step: cumulative finished collection episodes (dashed) and successful ones (solid),
    mean over seeds (seeds cut to the shortest log). With many parallel envs of long episodes
    the first ones finish late (saucepan, 32 envs × 440 steps: 14k env steps; NOTES). BC
    collects nothing and is left out; no figure (an empty list) when no run logged episodes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid_dir = Path(grid_dir)
    s = summary if summary is not None else load_grid(grid_dir, partial)
    items = []
    for e in s["entries"]:
        if e.get("trainer_method", e["method"]) == "bc":
            continue
        cs = [c for c in (online_curve(grid_dir / run) for run in e["runs"]) if c is not None]
        if cs:
            n = min(len(c["steps"]) for c in cs)
            items.append((e, {k: np.mean([c[k][:n] for c in cs], 0) for k in cs[0]}, len(cs)))
    if not items:
        return []
    tasks = list(dict.fromkeys(e["task"] for e, _, _ in items))
    fig, axes = plt.subplots(1, len(tasks), figsize=(6.0 * len(tasks), 3.8), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for j, (e, c, n) in enumerate(x for x in items if x[0]["task"] == task):
            col = plt.cm.tab10(j % 10)
            ax.plot(c["steps"], c["successes"], "-", color=col, label=f"{e['method']} (n={n}): successful")
            ax.plot(c["steps"], c["episodes"], "--", color=col, label=f"{e['method']}: all finished")
        ax.set_xlabel("env steps")
        ax.set_ylabel("collection episodes (cumulative)")
        ax.set_title(task)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper left")
    return _finish(fig, grid_dir, "online.png", s, [e for e, _, _ in items],
                   "online data: collection episodes finished and successful, mean over seeds")


def main(argv: list[str] | None = None) -> list[Path]:
    p = argparse.ArgumentParser(prog="python -m experiments.plot", description=__doc__.split("\n\n")[0])
    p.add_argument("grid_dir", nargs="?", help="grid folder (or use --name)")
    p.add_argument("--name", help="grid name under --out-root")
    p.add_argument("--out-root", default=str(DEFAULT_OUT_ROOT))
    p.add_argument("--with", dest="extra", nargs="+", default=[], metavar="GRID_DIR",
                   help="more grid folders to overlay (writes compare_*.png into the first)")
    p.add_argument("--x", dest="x_axis", choices=X_AXES, default="steps",
                   help="x of the first figure: env steps (BC as its final score) or gradient updates")
    p.add_argument("--partial", action="store_true",
                   help="also draw runs cut off before their summary.json (e.g. by a device "
                        "deadline), from their evaluations so far; labelled ', cut'")
    args = p.parse_args(argv)
    if not args.grid_dir and not args.name:
        p.error("give a grid folder or --name")
    grid_dir = Path(args.grid_dir) if args.grid_dir else Path(args.out_root) / args.name
    if not grid_dir.is_dir():
        p.error(f"{grid_dir} is not a folder")
    for g in args.extra:
        if not Path(g).is_dir():
            p.error(f"--with: {g} is not a folder")
    paths = plot_grid(grid_dir, tuple(args.extra), args.x_axis, args.partial)
    if not args.extra:
        summary = load_grid(grid_dir, args.partial)
        paths += plot_progress(grid_dir, summary)
        paths += plot_online(grid_dir, summary)
    for path in paths:
        print(f"wrote {path}")
    return paths


if __name__ == "__main__":
    main()
