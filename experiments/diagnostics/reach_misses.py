"""How far do reach_target_dual's failed episodes miss? (issue 5: AC3 must reach >= 95 %.)

Restores a trained run's checkpoint (``qdiag.restore_latest``), runs N evaluation episodes with
the run's own execution (deterministic actor, temporal ensemble or open loop) on fresh resets,
and measures per episode, from the recorded env data, the two wrist-to-target distances at
every step before the episode ended:

  * ``closest``: min over steps of max(left, right), the best simultaneous approach
    (success needs it below ``SUCCESS_DIST`` = 0.1 m),
  * ``best_left`` / ``best_right``: each wrist's own min over steps,
  * ``final``: max(left, right) at the last step of the episode.

A policy whose failures come within a few cm of the 0.1 m line is a precision problem the
critic's action gradient can fix; one whose failures stay far is a generalisation problem of
the imitation (which target it heads for). Prints a table and writes JSON.

  python -m experiments.diagnostics.reach_misses RUN_DIR [RUN_DIR ...] --episodes 64 --out FILE.json

``--execution`` / ``--ensemble-weight`` / ``--open-loop-steps`` replace the run's own way of
executing its chunks (``TrainConfig.execution``, ``ensemble_weight``, ``open_loop_steps``) at
test time, to ask whether the near-miss stall
comes from how the chunks are executed rather than from what the actor learned.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import numpy as np

from ac3_jax.ensemble import MODES as EXECUTIONS
from ac3_jax.evaluate import make_evaluator
from experiments.notebooks import qdiag


def miss_stats(dist: np.ndarray, finished_by: np.ndarray, max_steps: int):
    """Per episode, from ``dist`` [T, N, 2] (left, right wrist-to-target distance of the state
    each step acts from) and ``finished_by`` [T, N] (the first episode had ended before that
    step): ``closest`` [N] = min over its steps of max(left, right), ``best`` [N, 2] = each
    wrist's min, ``final`` [N] = max(left, right) at its last step, ``success`` [N] = it ended
    before ``max_steps`` (reach has no fail rule, so an early end is a success; one that succeeds
    on the very last step counts as a miss here, which is why the evaluator's own rate is printed
    beside it)."""
    alive = ~np.asarray(finished_by, bool)
    if not alive[0].all():
        raise ValueError("finished_by[0] must be all False: every episode acts from its reset state")
    closest = np.where(alive, dist.max(-1), np.inf).min(0)
    best = np.where(alive[..., None], dist, np.inf).min(0)
    length = alive.sum(0)
    final = dist.max(-1)[length - 1, np.arange(dist.shape[1])]
    return closest, best, final, length < max_steps


def execution_of(cfg, execution: str | None = None, ensemble_weight: float | None = None):
    """The (execution, ensemble_weight) to evaluate with: the run's own unless overridden."""
    exe = cfg.execution if execution is None else execution
    w = cfg.ensemble_weight if ensemble_weight is None else float(ensemble_weight)
    if exe not in EXECUTIONS:
        raise ValueError(f"--execution={exe!r}; allowed: {', '.join(EXECUTIONS)}")
    if not (w >= 0):
        raise ValueError(f"--ensemble-weight={w} must be >= 0")
    if ensemble_weight is not None and exe != "ensemble":
        raise ValueError(f"--ensemble-weight is only used with --execution ensemble (got {exe!r})")
    return exe, w


def execution_record(exe: str, w: float, open_loop_steps: int = 0) -> dict:
    """What the JSON records of the execution: the weight only where the ensemble used it, the
    actions per chunk only in open loop."""
    return {"execution": exe, "ensemble_weight": w if exe == "ensemble" else None,
            "open_loop_steps": open_loop_steps if exe == "open_loop" else None}


def open_loop_steps_of(cfg, exe: str, open_loop_steps: int | None = None) -> int:
    """The run's own ``open_loop_steps`` unless overridden; only open loop uses it."""
    k = cfg.open_loop_steps if open_loop_steps is None else int(open_loop_steps)
    if open_loop_steps is not None and exe != "open_loop":
        raise ValueError(f"--open-loop-steps is only used with --execution open_loop (got {exe!r})")
    if not 0 <= k <= cfg.agent.chunk_len:
        raise ValueError(f"--open-loop-steps={k}; allowed: 0..{cfg.agent.chunk_len} (0: the whole chunk)")
    return k if exe == "open_loop" else 0


def evaluate_recorded(run_dir: Path, episodes: int, seed: int, execution: str | None = None,
                      ensemble_weight: float | None = None, open_loop_steps: int | None = None):
    """A reach run's latest checkpoint evaluated on ``episodes`` fresh resets (PRNG ``seed``)
    with its env data recorded: (restored run, execution, weight, evaluator output). Shared by
    this diagnostic and ``reach_actions``."""
    r = qdiag.restore_latest(run_dir)
    cfg = r.cfg
    if cfg.task != "reach_target_dual":
        raise ValueError(f"run {run_dir}: task is {cfg.task!r}; this diagnostic needs reach_target_dual")
    exe, w = execution_of(cfg, execution, ensemble_weight)
    k = open_loop_steps_of(cfg, exe, open_loop_steps)
    from envs.core import BatchEnv

    benv = BatchEnv(r.trainer.benv.env, episodes)
    ev = make_evaluator(benv, r.trainer.agent, exe, w, cfg.agent.chunk_len, record=True, open_loop_steps=k)
    out = jax.device_get(ev(r.ts.agent.actor, r.const.obs_norm, jax.random.PRNGKey(seed), r.const.act_norm))
    return r, exe, w, out


def misses(run_dir: Path, episodes: int, seed: int, execution: str | None = None,
           ensemble_weight: float | None = None, open_loop_steps: int | None = None) -> dict:
    r, exe, w, out = evaluate_recorded(run_dir, episodes, seed, execution, ensemble_weight,
                                       open_loop_steps)
    k = open_loop_steps_of(r.cfg, exe, open_loop_steps)  # what the evaluator used
    env = r.trainer.benv.env
    data, fin = out["trajectory"], np.asarray(out["finished_by"])  # [T, N, ...], [T, N]
    errs = jax.vmap(jax.vmap(env.wrist_errors))(data)  # [T, N, 2, 3]
    dist = np.linalg.norm(np.asarray(errs), axis=-1)  # [T, N, 2]
    closest, best, final, success = miss_stats(dist, fin, env.max_episode_steps)
    fails = ~success

    def q(x):
        x = x[np.isfinite(x)]
        return {"n": int(x.size)} | ({} if x.size == 0 else
                                     {"p10": float(np.percentile(x, 10)), "median": float(np.median(x)),
                                      "p90": float(np.percentile(x, 90))})

    return {
        "run": str(run_dir), "step": r.step, "episodes": episodes, "seed": seed,
        **execution_record(exe, w, k),
        "success_rate": float(success.mean()), "eval_success_rate": float(out["eval/success_rate"]),
        "closest_fail": q(closest[fails]), "final_fail": q(final[fails]),
        "best_left_fail": q(best[fails, 0]), "best_right_fail": q(best[fails, 1]),
        "fail_within_5cm_of_line": float(np.mean(closest[fails] < 0.15)) if fails.any() else None,
        "closest_all": closest.tolist(),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--seed", type=int, default=12345)
    ap.add_argument("--out", default=None)
    ap.add_argument("--execution", default=None, choices=EXECUTIONS,
                    help="execute the chunks this way instead of the run's own")
    ap.add_argument("--ensemble-weight", type=float, default=None,
                    help="temporal-ensemble weight instead of the run's own (with ensemble execution)")
    ap.add_argument("--open-loop-steps", type=int, default=None,
                    help="actions executed per chunk instead of the run's own (with open-loop execution; 0: all C)")
    a = ap.parse_args(argv)
    if a.episodes < 1:
        ap.error(f"--episodes must be >= 1, got {a.episodes}")
    res = [misses(Path(d), a.episodes, a.seed, a.execution, a.ensemble_weight, a.open_loop_steps)
           for d in a.runs]
    for x in res:
        c = x["closest_fail"]
        how = (x["execution"] + ("" if x["ensemble_weight"] is None else f", w={x['ensemble_weight']:g}")
               + (f", {x['open_loop_steps']} per chunk" if x["open_loop_steps"] else ""))
        print(f"{Path(x['run']).name} @ {x['step']} ({how}): success {x['success_rate']:.3f} "
              f"(evaluator {x['eval_success_rate']:.3f}); failures n={c['n']}"
              + (f" closest median {c['median']:.3f} m (p10 {c['p10']:.3f}, p90 {c['p90']:.3f}),"
                 f" within 0.15 m: {x['fail_within_5cm_of_line']:.2f}, final median {x['final_fail']['median']:.3f}"
                 f", best L/R median {x['best_left_fail']['median']:.3f}/{x['best_right_fail']['median']:.3f}"
                 if c["n"] else ""))
    if a.out:
        qdiag.write_json(Path(a.out), res)
    return res


if __name__ == "__main__":
    main()
