"""Learning curves of a grid: eval success rate vs env steps and vs wall-clock.

  python -m experiments.plot --name main            # experiments/results/main/
  python experiments/plot.py experiments/results/main
  make plot NAME=main

Writes ``curves_steps.png`` and ``curves_wallclock.png`` into the grid folder: one panel per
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

from experiments.run import DEFAULT_OUT_ROOT, eval_curve, summarize  # noqa: E402


def load_grid(grid_dir: Path) -> dict:
    grid_dir = Path(grid_dir)
    path = grid_dir / "summary.json"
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
    return {"steps": steps.mean(0), "wall": wall.mean(0), "mean": succ.mean(0),
            "std": succ.std(0), "n_seeds": len(curves)}


def _time_unit(max_s: float) -> tuple[float, str]:
    if max_s > 2 * 3600:
        return 3600.0, "h"
    if max_s > 120:
        return 60.0, "min"
    return 1.0, "s"


def plot_grid(grid_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid_dir = Path(grid_dir)
    summary = load_grid(grid_dir)
    entries = summary["entries"]
    if not entries:
        raise ValueError(f"{grid_dir}: no finished runs to plot")
    tasks = list(dict.fromkeys(e["task"] for e in entries))
    methods = list(dict.fromkeys(e["method"] for e in entries))
    colors = {m: plt.cm.tab10(i % 10) for i, m in enumerate(methods)}
    data = {(e["task"], e["method"]): (e, entry_curves(grid_dir, e)) for e in entries}

    out = []
    for kind in ("steps", "wallclock"):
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
                if kind == "steps":
                    x = c["steps"]
                    bc_vs_updates |= e["trainer_method"] == "bc"
                else:
                    x = c["wall"] / scale
                ax.plot(x, c["mean"], color=col, lw=1.8, marker="o", ms=3, label=label)
                ax.fill_between(x, c["mean"] - c["std"], c["mean"] + c["std"], color=col,
                                alpha=0.18, lw=0)
            if kind == "steps":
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
        fig.suptitle(f"{summary.get('name', grid_dir.name)} — {', '.join(devices)}\n{note}",
                     fontsize=9)
        fig.tight_layout()
        path = grid_dir / f"curves_{kind}.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        out.append(path)
    return out


def main(argv: list[str] | None = None) -> list[Path]:
    p = argparse.ArgumentParser(prog="python -m experiments.plot", description=__doc__.split("\n\n")[0])
    p.add_argument("grid_dir", nargs="?", help="grid folder (or use --name)")
    p.add_argument("--name", help="grid name under --out-root")
    p.add_argument("--out-root", default=str(DEFAULT_OUT_ROOT))
    args = p.parse_args(argv)
    if not args.grid_dir and not args.name:
        p.error("give a grid folder or --name")
    grid_dir = Path(args.grid_dir) if args.grid_dir else Path(args.out_root) / args.name
    if not grid_dir.is_dir():
        p.error(f"{grid_dir} is not a folder")
    paths = plot_grid(grid_dir)
    for path in paths:
        print(f"wrote {path}")
    return paths


if __name__ == "__main__":
    main()
