"""Does the trained critic know the way? Test-time gradient ascent on min-Q over the chunk.

Restores a run's checkpoint and evaluates, on the same fresh resets, the deterministic actor
and "Q-ascent" policies: the actor's chunk π(s) moved by ``steps`` steps of normalised gradient
ascent on min_i Q_i(s, ·),

    A_{k+1} = clip(A_k + η · g_k / rms(g_k), −1, 1),   g_k = ∂ min_i Q_i(s, A_k) / ∂A_k,

with rms over the chunk's C·A entries (so η is the step per action entry, in the agent's
[−1, 1] units), executed as in training (temporal ensemble or open loop). If success rises with
η, the critic's action gradient points to success where the policy acts; if it falls at every
η, the gradient is no guide at the actor's chunks and a larger λ_Q cannot help. The first is
necessary for a stronger Q term to pay off in training, not sufficient: on CPU reach it rose
at every λ_Q while training with larger λ_Q or with the Q term on all states gained nothing
(experiments/results/reach_cpu_diag_2026-12-17/). The actor itself is unchanged (no training).

  python -m experiments.diagnostics.q_ascent RUN_DIR [RUN_DIR ...] --etas 0 0.01 0.03 0.1 \\
      --steps 5 --episodes 64 --out FILE.json
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp

from ac3_jax.evaluate import make_evaluator
from experiments.notebooks import qdiag


def ascent(run_dir: Path, etas: list[float], steps: int, episodes: int, seed: int) -> dict:
    r = qdiag.restore_latest(run_dir)
    cfg = r.cfg
    if cfg.method != "ac3":
        raise ValueError(f"run {run_dir}: method is {cfg.method!r}; Q-ascent needs a critic (method 'ac3')")
    if cfg.obs != "state":
        raise ValueError(f"run {run_dir}: obs is {cfg.obs!r}; this diagnostic handles obs 'state' only")
    from envs.core import BatchEnv

    if steps < 1:
        raise ValueError(f"steps={steps} must be >= 1 (eta = 0 gives the actor alone)")
    benv = BatchEnv(r.trainer.benv.env, episodes)
    actor, critic = r.ts.agent.actor, r.trainer.agent.critic_view(r.ts.agent)
    key = jax.random.PRNGKey(seed)  # the same resets for every η
    # η is traced, so one compiled evaluator serves every η; η = 0 returns π(s) exactly (the
    # chunk is tanh-bounded, so the clip leaves it as it is)
    ev = make_evaluator(benv, r.trainer.agent, cfg.execution, cfg.ensemble_weight,
                        cfg.agent.chunk_len, ascent_steps=steps, open_loop_steps=cfg.open_loop_steps)
    rows = []
    for eta in etas:
        m = jax.device_get(ev(actor, r.const.obs_norm, key, r.const.act_norm, critic, jnp.float32(eta)))
        rows.append({"eta": eta, "success_rate": float(m["eval_ascent/success_rate"]),
                     "episode_length": float(m["eval_ascent/episode_length"]),
                     # fail rate and the task's sub-goal shares (ac3_jax/evaluate.py)
                     **{k.removeprefix("eval_ascent/"): float(v) for k, v in m.items()
                        if k == "eval_ascent/fail_rate" or k.startswith("eval_ascent/progress/")}})
        print(f"{Path(run_dir).name} @ {r.step}: eta={eta:g} steps={steps}: success "
              f"{rows[-1]['success_rate']:.3f}, length {rows[-1]['episode_length']:.1f}", flush=True)
    return {"run": str(run_dir), "step": r.step, "task": cfg.task, "lambda_q": cfg.agent.lambda_q,
            "steps": steps, "episodes": episodes, "seed": seed, "rows": rows}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--etas", type=float, nargs="+", default=[0.0, 0.01, 0.03, 0.1])
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--seed", type=int, default=12345)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    if any(e < 0 for e in a.etas):
        ap.error(f"--etas must be >= 0, got {a.etas}")
    if a.steps < 0 or a.episodes < 1:
        ap.error("--steps must be >= 0 and --episodes >= 1")
    res = [ascent(Path(d), a.etas, a.steps, a.episodes, a.seed) for d in a.runs]
    if a.out:
        qdiag.write_json(Path(a.out), res)
    return res


if __name__ == "__main__":
    main()
