"""Re-evaluate trained runs from their checkpoints on fresh resets, with every read-out of the
evaluator: success rate, fail rate (episodes a fail rule ended), episode length, and the task's
sub-goal shares (``eval/progress/<name>``, ``Env.progress``: e.g. saucepan_to_hob's reach /
grasp / lift / pulled_out / raised / over_hob / on_hob), so a score says where the failed
episodes stopped. Any method (AC3 or BC), state or pixels; deterministic actor, the run's own
chunk execution unless ``--execution`` says otherwise. Prints one line per run, writes JSON.

  python -m experiments.diagnostics.reeval RUN_DIR [RUN_DIR ...] --episodes 64 --out FILE.json

On the 2-core CPU, saucepan_to_hob at 64 episodes hung inside XLA's CPU runtime (2026-12-18;
with the code before these read-outs it did not finish in 400 s either); 48 ran
(experiments/results/pan_cpu_bc_2026-12-18/).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax

from ac3_jax.ensemble import MODES as EXECUTIONS
from ac3_jax.evaluate import in_order, make_evaluator
from experiments.notebooks import qdiag


def reeval(run_dir: Path, episodes: int, seed: int, execution: str | None = None,
           step: int | None = None) -> dict:
    if episodes < 1:
        raise ValueError(f"episodes={episodes} must be >= 1")
    if execution is not None and execution not in EXECUTIONS:
        raise ValueError(f"execution={execution!r}; allowed: {', '.join(EXECUTIONS)}")
    r = qdiag.restore_latest(run_dir, step)
    cfg = r.cfg
    exe = cfg.execution if execution is None else execution
    from envs.core import BatchEnv

    benv = BatchEnv(r.trainer.benv.env, episodes)
    ev = make_evaluator(benv, r.trainer.agent, exe, cfg.ensemble_weight, cfg.agent.chunk_len,
                        cfg.frame_stack if cfg.obs == "pixels" else 0,
                        open_loop_steps=cfg.open_loop_steps if exe == "open_loop" else 0)
    m = jax.device_get(ev(r.ts.agent.actor, r.const.obs_norm, jax.random.PRNGKey(seed), r.const.act_norm))
    metrics = {k.removeprefix("eval/"): float(v) for k, v in in_order(m, benv.env.progress_names).items()}
    return {"run": str(run_dir), "task": cfg.task, "method": cfg.method, "step": r.step,
            "episodes": episodes, "seed": seed, "execution": exe, **metrics}


def line(x: dict) -> str:
    prog = ", ".join(f"{k.removeprefix('progress/')} {v:.2f}" for k, v in x.items() if k.startswith("progress/"))
    return (f"{Path(x['run']).name} @ {x['step']} ({x['execution']}, {x['episodes']} episodes): success "
            f"{x['success_rate']:.3f}, fail {x['fail_rate']:.3f}, length {x['episode_length']:.1f}"
            + (f"; reached: {prog}" if prog else ""))


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m experiments.diagnostics.reeval",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--seed", type=int, default=12345, help="PRNG seed of the resets")
    ap.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest)")
    ap.add_argument("--execution", default=None, choices=EXECUTIONS,
                    help="execute the chunks this way instead of the run's own")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    if a.episodes < 1:
        ap.error(f"--episodes must be >= 1, got {a.episodes}")
    res = []
    for d in a.runs:
        res.append(reeval(Path(d), a.episodes, a.seed, a.execution, a.step))
        print(line(res[-1]), flush=True)
    if a.out:
        qdiag.write_json(Path(a.out), res)
    return res


if __name__ == "__main__":
    main()
