"""What the actor commands where reach_target_dual's episodes fail, and which targets fail.

Two questions about the near-miss stall (issue 5; ``reach_misses`` measures how close the
failures come):

  * **Saturation.** Is the actor pinned at the edge of its action space when it stalls? The
    agent's actions live in [-1, 1] after ``action_norm = demo_minmax`` (the demos' range
    widened by ``action_norm_margin``), so a target whose joint angles lie outside the demos'
    range would need |a| -> 1. For every step of an episode the first action of the chunk the
    actor predicts from that state is taken; over each episode's last ``--last`` steps, the
    share of entries with |a| > ``--threshold`` is reported per action dimension, for the
    failed and the successful episodes apart.
  * **Where the failures are.** Success rate by the target's offset from its nominal position,
    per axis of each target (left x, y, z, right x, y, z), in three bins: below ``-edge``,
    between, above ``+edge`` (the offsets are U(-0.1, 0.1), so ``edge`` = 0.033 gives thirds).

Restores the run's checkpoint and evaluates (``reach_misses.evaluate_recorded``) on ``--episodes`` fresh
resets with the run's own execution (PRNG seed ``--seed``, the same resets as ``reach_misses``).

  python -m experiments.diagnostics.reach_actions RUN_DIR [RUN_DIR ...] --out FILE.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import numpy as np

from experiments.diagnostics.reach_misses import evaluate_recorded

AXES = ("left_x", "left_y", "left_z", "right_x", "right_y", "right_z")


def saturation(first: np.ndarray, length: np.ndarray, mask: np.ndarray, last: int,
               threshold: float) -> np.ndarray | None:
    """``first`` [T, N, A]: the first action of the chunk predicted at each step; ``length``
    [N]: steps each episode ran; ``mask`` [N]: the episodes to pool. Returns, per action
    dimension, the share of |a| > threshold over the pooled episodes' last ``last`` steps
    (None if no episode is pooled)."""
    if last < 1:
        raise ValueError(f"last={last} must be >= 1")
    rows = [first[max(0, int(length[n]) - last):int(length[n]), n] for n in np.flatnonzero(mask)]
    if not rows:
        return None
    pooled = np.concatenate(rows)
    return (np.abs(pooled) > threshold).mean(0)


def success_by_offset(offsets: np.ndarray, success: np.ndarray, edge: float) -> dict:
    """``offsets`` [N, 6]: each target's offset from nominal (left xyz, right xyz); ``success``
    [N]. Per axis: {"low", "mid", "high"} -> {"n", "success"} with low = offset < -edge,
    high = offset > edge (a bin with no episode has success None)."""
    if edge <= 0:
        raise ValueError(f"edge={edge} must be > 0")
    out = {}
    for k, name in enumerate(AXES):
        v = offsets[:, k]
        bins = {"low": v < -edge, "high": v > edge}
        bins["mid"] = ~(bins["low"] | bins["high"])
        out[name] = {b: {"n": int(m.sum()), "success": float(success[m].mean()) if m.any() else None}
                     for b, m in bins.items()}
    return out


def analyse(run_dir: Path, episodes: int, seed: int, last: int, threshold: float,
            edge: float) -> dict:
    from envs.tasks.reach_target_dual import TARGET_NOMINAL

    r, exe, _, out = evaluate_recorded(run_dir, episodes, seed)
    env, agent = r.trainer.benv.env, r.trainer.agent
    data, fin = out["trajectory"], np.asarray(out["finished_by"])  # [T, N, ...], [T, N]
    T, N = fin.shape
    flat = jax.tree.map(lambda x: x.reshape((T * N,) + x.shape[2:]), data)
    obs = r.const.obs_norm(jax.vmap(env.observe)(flat))
    act = jax.jit(lambda o: agent.act(r.ts.agent.actor, o, jax.random.PRNGKey(0), explore=False))
    first = np.asarray(act(obs))[:, 0].reshape(T, N, -1)
    length = (~fin).sum(0)
    success = length < env.max_episode_steps
    targets = np.asarray(jax.vmap(env.targets)(jax.tree.map(lambda x: x[0], data)))  # [N, 2, 3]
    offsets = (targets - np.asarray(TARGET_NOMINAL)).reshape(N, 6)
    sat = {name: saturation(first, length, m, last, threshold) for name, m in
           (("failed", ~success), ("successful", success))}
    return {
        "run": str(run_dir), "step": r.step, "episodes": episodes, "seed": seed,
        "execution": exe, "success_rate": float(success.mean()),
        "eval_success_rate": float(out["eval/success_rate"]),
        "last": last, "threshold": threshold, "edge": edge,
        "saturated_share": {k: None if v is None else v.tolist() for k, v in sat.items()},
        "success_by_offset": success_by_offset(offsets, success, edge),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--seed", type=int, default=12345)
    ap.add_argument("--last", type=int, default=10, help="steps at each episode's end to pool")
    ap.add_argument("--threshold", type=float, default=0.95, help="|a| above this counts as saturated")
    ap.add_argument("--edge", type=float, default=0.033, help="offset bin edge (m)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    if a.episodes < 1:
        ap.error(f"--episodes must be >= 1, got {a.episodes}")
    if not 0 < a.threshold < 1:
        ap.error(f"--threshold must be in (0, 1), got {a.threshold}")
    res = [analyse(Path(d), a.episodes, a.seed, a.last, a.threshold, a.edge) for d in a.runs]
    for x in res:
        print(f"{Path(x['run']).name} @ {x['step']}: success {x['success_rate']:.3f}")
        for k, v in x["saturated_share"].items():
            print(f"  {k}: max share of |a| > {a.threshold} over dims: "
                  + ("-" if v is None else f"{max(v):.2f}"))
        print("  success by target offset (low / mid / high): " + ", ".join(
            f"{ax} " + "/".join("-" if b["success"] is None else f"{b['success']:.2f}"
                                for b in (d["low"], d["mid"], d["high"]))
            for ax, d in x["success_by_offset"].items()))
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=1))
        print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
