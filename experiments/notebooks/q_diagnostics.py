# %% [markdown]
# # Q-value diagnostics of one AC3 run
#
# Reads a run folder written by `python -m ac3_jax.train` (`config.json`, `metrics.jsonl`,
# `checkpoints/`) and answers: did the critic explode, where does its action sensitivity sit
# within the chunk, and did the agent learn to succeed?
#
# **Why Q can explode (PAPER.md).** The critic is trained on the intra-chunk n-step target
# y = Σ_{k<n} γ^k r_{t+k} + γ^n min_i Q'(s_{t+n}, π(s_{t+n})), but it sees the whole chunk
# a_t..a_{t+C-1}. The tail a_{t+n}..a_{t+C-1} never enters the target: it is an unconstrained
# action subspace, and with n = 1 (the largest tail) the actor can push the tail to where the
# critic extrapolates upward, which the bootstrap then copies into the next target.
#
# **Return bound.** Every per-step reward is ≤ r_max = max(1, reward.bonus) (task reward ∈ {0, 1};
# the anchor reward a, or a·t/L for `linear`, replaces it on non-terminal steps), so no return
# exceeds r_max / (1 − γ) (γ from `config.json`). A TD target above it is impossible for any
# policy: the run is flagged **exploded**. A tighter bound that uses the reward's structure
# (success once, at the end; the anchor reward only every K steps), 1 + a / (1 − γ^K) (1 without
# shaping), is drawn dotted and reported as a warning only.
#
# Note: the logged `critic/target_q_max` is the max over the updates of one iteration,
# averaged over the iterations of a logging window (see `ac3_jax/train.py`).
#
# **Figures** (fixed names, in `out_dir`, default `<run_dir>/diagnostics/`):
#
# | file | content |
# |---|---|
# | `target_q.png` | target-Q mean and max, Q at the executed chunk, the return bound r_max/(1−γ), the tight bound, explosion markers |
# | `td_error.png` | mean absolute TD error and the critic loss |
# | `grad_head_tail.png` | ‖dQ/da‖ over the chunk head (first n actions) vs the tail, and their ratio head/tail |
# | `success.png` | train and eval success rate; intrinsic reward per step and anchor hit rate |
# | `q_perturbation.png` | Q(s, π(s) + ε·u) − Q(s, π(s)) on demo states, u a random unit direction over the head vs the tail |
# | `q_chunk_position.png` | per chunk position k: ‖dQ/da_k‖ at π(s) and \|ΔQ\| when only a_k moves |
# | `q_along_demos.png` | Q(s_t, π(s_t)), Q(s_t, demo chunk) and the demo's discounted return along a few demos |
#
# and `diagnostics.json` with the key numbers (bound, final target-Q max, exploded flag,
# head/tail gradient ratio, perturbation sensitivities).
#
# Run it with `python experiments/notebooks/run_notebook.py q_diagnostics --param run_dir=runs/x`.

# %% tags=["parameters"]
run_dir = "runs/probe_countdown-ac3-s0"  # the run folder
out_dir = None  # None: <run_dir>/diagnostics
max_states = 256  # demo states averaged over in the checkpoint section
num_dirs = 4  # random perturbation directions per state
num_eps = 11  # ε grid on [0, eps_max]
eps_max = 1.0
position_eps = 0.5  # ε of the per-position perturbation
demos_to_plot = 4  # demos drawn in q_along_demos.png
checkpoint_step = None  # None: the latest checkpoint
seed = 0

# %%
import math
import os
import sys
from pathlib import Path

import numpy as np
import matplotlib.pyplot as plt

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
run_dir = qdiag.resolve_run_dir(run_dir)
out_dir = Path(out_dir) if out_dir is not None else run_dir / "diagnostics"
out_dir.mkdir(parents=True, exist_ok=True)

cfg = qdiag.load_config(run_dir)
metrics = qdiag.load_metrics(run_dir)
nulls = metrics["_null"]
bounds = qdiag.return_bounds(cfg)
n, C = cfg.agent.nstep, cfg.agent.chunk_len
xlabel = "env steps" if cfg.method == "ac3" else "updates"
FIGS = {}
summary = {
    "run_dir": str(run_dir), "task": cfg.task, "method": cfg.method, "obs": cfg.obs,
    "nstep": n, "chunk_len": C, "shaping": cfg.reward.shaping, "bonus": cfg.reward.bonus,
    "anchor_interval": cfg.reward.anchor_interval, **bounds,
}


def save(fig, name):
    path = out_dir / name
    fig.savefig(path, dpi=110, bbox_inches="tight")
    FIGS[name] = str(path)
    plt.show()
    plt.close(fig)


print(f"run {run_dir}\n  task={cfg.task} method={cfg.method} obs={cfg.obs} n={n} C={C} "
      f"gamma={bounds['gamma']} shaping={cfg.reward.shaping} bonus={cfg.reward.bonus}")
print(f"  r_max = max(1, bonus) = {bounds['r_max']:g}; bound r_max/(1-gamma) = {bounds['bound']:.4g}; "
      f"tight bound = {bounds['tight_bound']:.4g}")
print(f"  train rows: {len(metrics.get('train', {}).get('step', []))}, "
      f"eval rows: {len(metrics.get('eval', {}).get('step', []))}; out_dir = {out_dir}")

# %% [markdown]
# ## Target Q vs the return bound

# %%
steps, tq_max = qdiag.series(metrics, "train", "critic/target_q_max")
if tq_max.size:
    _, tq_mean = qdiag.series(metrics, "train", "critic/target_q_mean")
    _, q_mean = qdiag.series(metrics, "train", "critic/q_mean")
    null = nulls["train"].get("critic/target_q_max")
    exp = qdiag.explosion(steps, tq_max, bounds["bound"], null)
    tight = qdiag.explosion(steps, tq_max, bounds["tight_bound"], null)

    fig, ax = plt.subplots(figsize=(8, 4.5))
    ax.plot(steps, tq_mean, label="target Q mean")
    ax.plot(steps, tq_max, label="target Q max")
    ax.plot(steps, q_mean, label="Q(s, A_exec) mean", alpha=0.7)
    if math.isfinite(bounds["bound"]):
        ax.axhline(bounds["bound"], color="red", ls="--",
                   label=f"bound r_max/(1-γ) = {bounds['bound']:.3g}")
    if math.isfinite(bounds["tight_bound"]):
        ax.axhline(bounds["tight_bound"], color="orange", ls=":",
                   label=f"tight bound = {bounds['tight_bound']:.3g}")
    if exp["exploded"]:
        m = exp["mask"]
        y = np.where(np.isfinite(tq_max[m]), tq_max[m], bounds["bound"])
        ax.scatter(steps[m], y, color="red", marker="x", s=60, zorder=5, label="above bound")
        ax.axvline(exp["first_step"], color="red", alpha=0.3)
    ax.set_yscale("symlog", linthresh=1.0)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("Q (symlog)")
    title = f"{cfg.task}  n={n} C={C}"
    ax.set_title(title + ("  —  EXPLODED" if exp["exploded"] else ""),
                 color="red" if exp["exploded"] else "black")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    save(fig, "target_q.png")

    if exp["exploded"]:
        print(f"EXPLODED: target-Q max exceeds the bound {bounds['bound']:.4g} in {exp['num_rows_over']} "
              f"of {len(steps)} rows, first at step {exp['first_step']}")
    else:
        print(f"no explosion: target-Q max stays below the bound {bounds['bound']:.4g} "
              f"(max {np.nanmax(tq_max):.4g})")
    if tight["exploded"]:
        print(f"warning: target-Q max exceeds the tight bound {bounds['tight_bound']:.4g} "
              f"first at step {tight['first_step']}")
    summary.update(
        final_step=int(steps[-1]),
        final_target_q_max=qdiag.last_finite(tq_max),
        max_target_q_max=float(np.nanmax(tq_max)) if np.isfinite(tq_max).any() else float("nan"),
        final_target_q_mean=qdiag.last_finite(tq_mean),
        final_q_mean=qdiag.last_finite(q_mean),
        exploded=exp["exploded"], first_explosion_step=exp["first_step"],
        exceeds_tight_bound=tight["exploded"], first_tight_exceed_step=tight["first_step"],
    )
else:
    print("this run logged no critic metrics (method=bc?): no target-Q figure")
    summary.update(exploded=False, final_target_q_max=None)

# %% [markdown]
# ## TD error

# %%
steps, td = qdiag.series(metrics, "train", "critic/td_abs")
if td.size:
    _, loss = qdiag.series(metrics, "train", "critic/loss")
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    axes[0].plot(steps, td)
    axes[0].set_title("mean |TD error| (per critic)")
    axes[1].plot(steps, loss, color="C1")
    axes[1].set_title("critic loss (sum over the twins)")
    for ax in axes:
        ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    save(fig, "td_error.png")
    summary.update(final_td_abs=qdiag.last_finite(td), final_critic_loss=qdiag.last_finite(loss))
else:
    print("no critic/td_abs in this run")

# %% [markdown]
# ## Critic action gradient: chunk head vs tail
#
# `q/grad_head` / `q/grad_tail`: mean over the batch of the per-position norm ‖dQ/da_k‖ at the
# executed chunk, averaged over the head positions k < n (the actions the n-step target
# constrains) and over the tail k ≥ n. A critic whose gradient sits in the tail is steering the
# actor through actions the target never checks.

# %%
steps, gh = qdiag.series(metrics, "train", "q/grad_head")
if gh.size:
    _, gt = qdiag.series(metrics, "train", "q/grad_tail")
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(gt > 0, gh / gt, np.nan)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    axes[0].plot(steps, gh, label=f"head (k < n={n})")
    axes[0].plot(steps, gt, label=f"tail (k ≥ n, {C - n} actions)")
    axes[0].set_yscale("log")
    axes[0].set_title("‖dQ/da_k‖ at the executed chunk")
    axes[0].legend(fontsize=8)
    axes[1].plot(steps, ratio, color="C2")
    axes[1].axhline(1.0, color="gray", ls=":")
    axes[1].set_title("head / tail")
    if np.isfinite(ratio).any() and np.nanmin(ratio) > 0:
        axes[1].set_yscale("log")
    for ax in axes:
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    save(fig, "grad_head_tail.png")
    summary.update(
        grad_head=qdiag.last_finite(gh), grad_tail=qdiag.last_finite(gt),
        grad_head_tail_ratio=qdiag.safe_ratio(qdiag.last_finite(gh), qdiag.last_finite(gt)),
        grad_head_tail_ratio_last25=qdiag.tail_mean(ratio),
    )
    if n == C:
        print("n = C: the chunk has no tail; the ratio is undefined")
    else:
        print(f"final ‖dQ/da‖ head {summary['grad_head']:.4g}, tail {summary['grad_tail']:.4g}, "
              f"head/tail {summary['grad_head_tail_ratio']:.3g} "
              f"(mean over the last 25% of rows {summary['grad_head_tail_ratio_last25']:.3g})")
else:
    print("no q/grad_head in this run")

# %% [markdown]
# ## Success and the intrinsic reward
#
# Train success: episodes that ended in a logging window (empty windows are gaps). Eval success:
# `eval_episodes` greedy episodes (no exploration noise; never includes the intrinsic reward).

# %%
fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
s_tr, v_tr = qdiag.series(metrics, "train", "train/success_rate")
s_ev, v_ev = qdiag.series(metrics, "eval", "eval/success_rate")
if v_tr.size:
    axes[0].plot(s_tr, v_tr, "o-", ms=3, label="train (exploring)")
if v_ev.size:
    axes[0].plot(s_ev, v_ev, "s-", ms=4, label="eval")
axes[0].set_ylim(-0.05, 1.05)
axes[0].set_title("success rate")
axes[0].legend(fontsize=8)
s_i, v_i = qdiag.series(metrics, "train", "train/intrinsic_per_step")
s_h, v_h = qdiag.series(metrics, "train", "train/anchor_hit_rate")
if v_i.size:
    axes[1].plot(s_i, v_i, label="intrinsic reward per step")
axes[1].set_title(f"anchor reward (shaping={cfg.reward.shaping}, a={cfg.reward.bonus})")
handles = axes[1].get_legend_handles_labels()
if v_h.size:
    ax2 = axes[1].twinx()
    ax2.plot(s_h, v_h, color="C3", alpha=0.7, label="anchor hit rate (right)")
    ax2.set_ylim(-0.05, 1.05)
    ax2.set_ylabel("anchor hit rate", color="C3")
    h2 = ax2.get_legend_handles_labels()
    handles = (handles[0] + h2[0], handles[1] + h2[1])
if handles[0]:
    axes[1].legend(*handles, fontsize=8, loc="upper left")
for ax in axes:
    ax.set_xlabel(xlabel)
    ax.grid(alpha=0.3)
save(fig, "success.png")
summary.update(
    final_eval_success_rate=qdiag.last_finite(v_ev),
    final_train_success_rate=qdiag.last_finite(v_tr),
    final_intrinsic_per_step=qdiag.last_finite(v_i),
    final_anchor_hit_rate=qdiag.last_finite(v_h),
)
print(f"final eval success {summary['final_eval_success_rate']:.3g}, "
      f"train success {summary['final_train_success_rate']:.3g}")

# %% [markdown]
# ## Checkpoint: Q around the actor's chunk on demo states
#
# Restores the latest checkpoint (TrainState, Constants), takes up to `max_states` states of the
# demo store (rows with `last == False`) and evaluates the twin-min critic at
# clip(π(s) + ε·u, −1, 1), with u a random direction of unit norm (over all the entries it
# touches) confined to the chunk head (the first n actions) or to the tail (the rest),
# `num_dirs` directions per state. The same ε moves the head and the tail by the same total
# amount. A critic that is much more sensitive to the tail than to the head has learnt structure
# the n-step target never checks.

# %%
ckpt_dir = run_dir / "checkpoints"
restored = None
if cfg.method != "ac3":
    print("method=bc: no critic in the checkpoint; skipping the checkpoint section")
elif not ckpt_dir.exists() or not any(ckpt_dir.iterdir()):
    print(f"no checkpoints in {ckpt_dir}; skipping the checkpoint section")
else:
    restored = qdiag.restore_latest(run_dir, checkpoint_step)
    obs, idx = qdiag.demo_states(restored.const, max_states, seed)
    probe = qdiag.CriticProbe(restored, obs)
    eps = np.linspace(0.0, eps_max, num_eps)
    curves = probe.perturbation_curves(eps, num_dirs, seed)
    print(f"checkpoint step {restored.step}: {probe.N} demo states, "
          f"mean Q(s, π(s)) = {curves['q_pi_mean']:.4g}")

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for name, color in (("head", "C0"), ("tail", "C1")):
        if name not in curves:
            continue
        c = curves[name]
        lab = f"head (first {n})" if name == "head" else f"tail (last {C - n})"
        axes[0].plot(eps, c["dq_mean"], color=color, label=lab)
        axes[0].fill_between(eps, c["dq_mean"] - c["dq_std"], c["dq_mean"] + c["dq_std"],
                             color=color, alpha=0.2)
        axes[1].plot(eps, c["dq_abs"], color=color, label=lab)
    axes[0].axhline(0.0, color="gray", ls=":")
    axes[0].set_title("mean Q(s, π(s)+εu) − Q(s, π(s))  (± std over states)")
    axes[1].set_title("mean |ΔQ|")
    for ax in axes:
        ax.set_xlabel("ε (norm of the perturbation)")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.suptitle(f"checkpoint {restored.step}, {probe.N} demo states, {num_dirs} directions each")
    save(fig, "q_perturbation.png")
    ck = {"step": restored.step, "num_states": probe.N, "q_pi_mean": curves["q_pi_mean"],
          "eps": eps, "head_dq_abs": curves["head"]["dq_abs"],
          "head_dq_mean": curves["head"]["dq_mean"]}
    if "tail" in curves:
        ck.update(tail_dq_abs=curves["tail"]["dq_abs"], tail_dq_mean=curves["tail"]["dq_mean"],
                  tail_head_dq_ratio_at_eps_max=qdiag.safe_ratio(curves["tail"]["dq_abs"][-1],
                                                                 curves["head"]["dq_abs"][-1]))
        print(f"|ΔQ| at ε={eps[-1]:g}: head {curves['head']['dq_abs'][-1]:.4g}, "
              f"tail {curves['tail']['dq_abs'][-1]:.4g}")
    summary["checkpoint"] = ck

# %% [markdown]
# ### Sensitivity per chunk position
# ‖dQ/da_k‖ at π(s) (the gradient the actor's Q term follows) and |ΔQ| when only a_k moves by
# `position_eps`. Positions left of the dashed line enter the n-step target.

# %%
if restored is not None:
    pos = probe.position_sensitivity(position_eps, num_dirs, seed + 1)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    k = np.arange(C)
    colors = ["C0" if i < n else "C1" for i in k]
    axes[0].bar(k, pos["grad_norm"], color=colors)
    axes[0].set_title("mean ‖dQ/da_k‖ at π(s)")
    axes[1].bar(k, pos["dq_abs"], color=colors)
    axes[1].set_title(f"mean |ΔQ|, only a_k moved by ε={position_eps:g}")
    for ax in axes:
        ax.axvline(n - 0.5, color="gray", ls="--")
        ax.set_xlabel("chunk position k (blue: head, orange: tail)")
        ax.grid(alpha=0.3, axis="y")
    save(fig, "q_chunk_position.png")
    summary["checkpoint"].update(grad_norm_per_position=pos["grad_norm"],
                                 dq_abs_per_position=pos["dq_abs"], position_eps=position_eps)

# %% [markdown]
# ### Q along the demos
# For the first `demos_to_plot` demos: Q(s_t, π(s_t)), Q(s_t, A_t^demo) (the demo's executed
# chunk, padded with its last action as replay does) and the demo's discounted return with the
# trainer's reward (task reward on the terminal step, the stored intrinsic reward elsewhere, which
# is 0 in the demo store). Q far above the return on the demo's own actions is overestimation.

# %%
if restored is not None:
    const = restored.const
    last = np.asarray(const.demos.last)
    G = qdiag.demo_returns(const, bounds["gamma"])
    D = last.shape[1]
    # All rows of the first demos in one batch (one compilation), split per demo afterwards.
    idx_all = np.concatenate([np.stack([np.flatnonzero(~last[:, d]),
                                        np.full((~last[:, d]).sum(), d)], 1)
                              for d in range(min(D, demos_to_plot))])
    obs_all = {kk: np.asarray(v)[idx_all[:, 0], idx_all[:, 1]] for kk, v in const.demos.obs.items()}
    pr = qdiag.CriticProbe(restored, obs_all)
    q_pi_all = pr.q(pr.pi)
    q_ex_all = pr.q(qdiag.demo_chunks(const, idx_all, C))
    G_all = G[idx_all[:, 0], idx_all[:, 1]]
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for j, d in enumerate(range(min(D, demos_to_plot))):
        sel = idx_all[:, 1] == d
        t = idx_all[sel, 0]
        col = f"C{j}"
        ax.plot(t, q_pi_all[sel], color=col, label=f"demo {d}: Q(s, π(s))")
        ax.plot(t, q_ex_all[sel], color=col, ls="--", label=f"demo {d}: Q(s, A_demo)")
        ax.plot(t, G_all[sel], color=col, ls=":", label=f"demo {d}: return")
    ax.set_xlabel("demo step t")
    ax.set_ylabel("Q")
    ax.set_title(f"checkpoint {restored.step}: Q along the demos (dotted: discounted return)")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    save(fig, "q_along_demos.png")
    summary["checkpoint"].update(
        demo_q_pi_minus_return=float((q_pi_all - G_all).mean()),
        demo_q_exec_minus_return=float((q_ex_all - G_all).mean()),
    )
    print(f"mean Q − return on the demos: at π(s) {summary['checkpoint']['demo_q_pi_minus_return']:.4g}, "
          f"at the demo chunk {summary['checkpoint']['demo_q_exec_minus_return']:.4g}")

# %% [markdown]
# ## Summary → `diagnostics.json`

# %%
summary["figures"] = sorted(FIGS)
qdiag.write_json(out_dir / "diagnostics.json", summary)
for key in ("bound", "tight_bound", "final_target_q_max", "exploded", "first_explosion_step",
            "grad_head_tail_ratio", "final_eval_success_rate"):
    print(f"{key:>24}: {summary.get(key)}")
print(f"wrote {out_dir / 'diagnostics.json'} and {len(FIGS)} figures")
