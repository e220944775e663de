# %% [markdown]
# # Compare AC3 runs (e.g. an n × C sweep)
#
# Overlays, over env steps, for several run folders written by `python -m ac3_jax.train`:
# target-Q mean and max against each run's return bound r_max/(1−γ) (r_max = max(1,
# reward.bonus); see `q_diagnostics.ipynb`), the eval success rate, the critic's action-gradient
# ratio head/tail (‖dQ/da‖ over the first n chunk actions vs the rest) and the TD error.
#
# **Figures** (fixed names, in `out_dir`):
#
# | file | content |
# |---|---|
# | `compare_target_q.png` | target-Q mean (left) and max (right), symlog, each run's bound dashed in its colour, × where a run exceeds it |
# | `compare_eval_success.png` | eval success rate |
# | `compare_grad_ratio.png` | q/grad_head ÷ q/grad_tail (runs with n = C have no tail and are left out) |
# | `compare_td_abs.png` | mean \|TD error\| |
#
# and `compare_summary.json` (one entry per run: label, n, C, bound, final and max target-Q max,
# exploded, first explosion step, final eval success, mean head/tail ratio over the last 25 % of rows).
#
# `python experiments/notebooks/run_notebook.py compare_runs --param 'run_dirs=["runs/a", "runs/b"]'
# --param 'labels=["n=1", "n=4"]' --param out_dir=runs/compare`

# %% tags=["parameters"]
run_dirs = []  # run folders
labels = None  # one per run; None: "<folder> (n=.., C=..)"
out_dir = "runs/compare"
smooth = 1  # moving-average window (rows) applied to every curve

# %%
import math
import os
import sys
from pathlib import Path

import numpy as np
import matplotlib.pyplot as plt
from IPython.display import Markdown, display


# The helpers (qdiag.py) live next to this notebook; the kernel may start anywhere.
def _helpers_dir():
    roots = [Path(os.environ["AC3_JAX_ROOT"])] if os.environ.get("AC3_JAX_ROOT") else []
    for r in [*roots, Path.cwd(), *Path.cwd().parents]:
        for d in (r / "experiments" / "notebooks", r):
            if (d / "qdiag.py").exists():
                return d
    raise RuntimeError("cannot find experiments/notebooks/qdiag.py; set AC3_JAX_ROOT")


sys.path.insert(0, str(_helpers_dir()))
import qdiag

qdiag.setup_path()
if isinstance(run_dirs, (str, Path)):
    run_dirs = [run_dirs]
if not run_dirs:
    raise ValueError("set run_dirs to a list of run folders")
run_dirs = [qdiag.resolve_run_dir(r) for r in run_dirs]
out_dir = Path(out_dir)
out_dir.mkdir(parents=True, exist_ok=True)

if labels and len(labels) != len(run_dirs):
    raise ValueError(f"{len(labels)} labels for {len(run_dirs)} runs")
runs = []
for i, rd in enumerate(run_dirs):
    cfg = qdiag.load_config(rd)
    runs.append({
        "dir": rd, "cfg": cfg, "metrics": qdiag.load_metrics(rd), "bounds": qdiag.return_bounds(cfg),
        "label": labels[i] if labels else qdiag.default_label(cfg, rd), "color": f"C{i % 10}",
    })
xlabels = {"env steps" if r["cfg"].method == "ac3" else "updates (method=bc)" for r in runs}
xlabel = " / ".join(sorted(xlabels))
FIGS = {}


def smoothed(x):
    x = np.asarray(x, np.float64)
    if smooth <= 1 or x.size < smooth:
        return x
    # NaN-aware moving average (gaps stay gaps where the whole window is NaN)
    v = np.where(np.isfinite(x), x, 0.0)
    w = np.isfinite(x).astype(np.float64)
    k = np.ones(int(smooth))
    num, den = np.convolve(v, k, "same"), np.convolve(w, k, "same")
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / den, np.nan)


def finish(fig, ax, title, name):
    """Label one overlay axis (x: the chosen abscissa), legend, grid, then save the figure."""
    ax.set_xlabel(xlabel)
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    save(fig, name)


def save(fig, name):
    path = out_dir / name
    fig.savefig(path, dpi=110, bbox_inches="tight")
    FIGS[name] = str(path)
    plt.show()
    plt.close(fig)


for r in runs:
    c = r["cfg"]
    print(f"{r['label']}: {r['dir']}  task={c.task} method={c.method} n={c.agent.nstep} "
          f"C={c.agent.chunk_len} gamma={c.agent.gamma} bound={r['bounds']['bound']:.4g}")

# %% [markdown]
# ## Target Q vs the return bound

# %%
fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
for r in runs:
    m, b = r["metrics"], r["bounds"]
    for ax, key in zip(axes, ("critic/target_q_mean", "critic/target_q_max")):
        s, v = qdiag.series(m, "train", key)
        if not v.size:
            continue
        ax.plot(s, smoothed(v), color=r["color"], label=r["label"])
        if math.isfinite(b["bound"]):
            ax.axhline(b["bound"], color=r["color"], ls="--", lw=0.8, alpha=0.7)
    s, v = qdiag.series(m, "train", "critic/target_q_max")
    if v.size:
        exp = qdiag.explosion(s, v, b["bound"], m["_null"]["train"].get("critic/target_q_max"))
        r["exp"] = exp
        if exp["exploded"]:
            y = np.where(np.isfinite(v[exp["mask"]]), v[exp["mask"]], b["bound"])
            axes[1].scatter(s[exp["mask"]], y, color=r["color"], marker="x", s=40, zorder=5)
axes[0].set_title("target Q mean")
axes[1].set_title("target Q max (dashed: each run's r_max/(1−γ))")
for ax in axes:
    ax.set_yscale("symlog", linthresh=1.0)
    ax.set_xlabel(xlabel)
    ax.grid(alpha=0.3)
axes[0].legend(fontsize=8)
save(fig, "compare_target_q.png")

# %% [markdown]
# ## Eval success rate

# %%
fig, ax = plt.subplots(figsize=(8, 4))
for r in runs:
    s, v = qdiag.series(r["metrics"], "eval", "eval/success_rate")
    if v.size:
        ax.plot(s, smoothed(v), "o-", ms=3, color=r["color"], label=r["label"])
ax.set_ylim(-0.05, 1.05)
finish(fig, ax, "eval success rate", "compare_eval_success.png")

# %% [markdown]
# ## Critic action gradient: head / tail

# %%
fig, ax = plt.subplots(figsize=(8, 4))
any_positive = True
for r in runs:
    s, gh = qdiag.series(r["metrics"], "train", "q/grad_head")
    _, gt = qdiag.series(r["metrics"], "train", "q/grad_tail")
    if not gh.size or r["cfg"].agent.nstep == r["cfg"].agent.chunk_len:
        r["ratio"] = np.zeros(0)
        continue
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(gt > 0, gh / gt, np.nan)
    r["ratio"] = ratio
    ax.plot(s, smoothed(ratio), color=r["color"], label=r["label"])
    any_positive &= bool(np.isfinite(ratio).any() and np.nanmin(ratio) > 0)
ax.axhline(1.0, color="gray", ls=":")
if any_positive:
    ax.set_yscale("log")
finish(fig, ax, "‖dQ/da‖ head (k < n) / tail (k ≥ n)", "compare_grad_ratio.png")

# %% [markdown]
# ## TD error

# %%
fig, ax = plt.subplots(figsize=(8, 4))
for r in runs:
    s, v = qdiag.series(r["metrics"], "train", "critic/td_abs")
    if v.size:
        ax.plot(s, smoothed(v), color=r["color"], label=r["label"])
ax.set_yscale("log")
finish(fig, ax, "mean |TD error|", "compare_td_abs.png")

# %% [markdown]
# ## Summary → `compare_summary.json`

# %%
rows = []
for r in runs:
    c, m, b = r["cfg"], r["metrics"], r["bounds"]
    _, tq = qdiag.series(m, "train", "critic/target_q_max")
    _, ev = qdiag.series(m, "eval", "eval/success_rate")
    exp = r.get("exp", {"exploded": False, "first_step": None})
    rows.append({
        "label": r["label"], "run_dir": str(r["dir"]), "task": c.task, "method": c.method,
        "nstep": c.agent.nstep, "chunk_len": c.agent.chunk_len, "gamma": c.agent.gamma,
        "bound": b["bound"], "final_target_q_max": qdiag.last_finite(tq),
        "max_target_q_max": float(np.nanmax(tq)) if np.isfinite(tq).any() else float("nan"),
        "exploded": exp["exploded"], "first_explosion_step": exp["first_step"],
        "final_eval_success_rate": qdiag.last_finite(ev),
        "grad_head_tail_ratio_last25": qdiag.tail_mean(r.get("ratio", np.zeros(0))),
    })
qdiag.write_json(out_dir / "compare_summary.json", {"runs": rows, "figures": sorted(FIGS)})


def fmt(x):
    return "—" if x is None or (isinstance(x, float) and not math.isfinite(x)) else (
        f"{x:.4g}" if isinstance(x, float) else str(x))


cols = ["label", "nstep", "chunk_len", "bound", "final_target_q_max", "max_target_q_max", "exploded",
        "final_eval_success_rate", "grad_head_tail_ratio_last25"]
table = "| " + " | ".join(cols) + " |\n|" + "---|" * len(cols) + "\n"
table += "\n".join("| " + " | ".join(fmt(row[k]) for k in cols) + " |" for row in rows)
display(Markdown(table))
print(f"wrote {out_dir / 'compare_summary.json'} and {len(FIGS)} figures")
