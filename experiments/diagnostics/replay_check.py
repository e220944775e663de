"""Replay check: reset saucepan_to_hob with the key each stored demo was recorded from and
replay the demo's actions open loop through an unbatched ``jit(env.step)``.

The demo store keeps the integer seed; ``envs.experts.common.rollout`` splits
``jax.random.key(seed)`` into (k_env, k_expert) and resets with k_env, so the reset state is
recoverable. For each demo: does success fire, at which step (vs the stored length), how far the
replayed observations drift from the stored ones, and the task-progress measures of
``progress.py`` (on the stored observations). Also checks that the demo's reset observation
equals a fresh ``env.reset(k_env)``, and that the reset distribution of the evaluator
(``BatchEnv.reset(key)`` -> ``env.reset(split(key, n)[i])``) is the same function of a key.

Optional ``--expert-seeds N``: the scripted expert on N fresh seeds (1000..), batched,
success rate and lengths.

python -m experiments.diagnostics.replay_check [--out FILE.json] [--expert-seeds 0]
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs import demos as demo_lib
from experiments.diagnostics.progress import episode_progress, summarise


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--demos", default="demos/saucepan_to_hob.npz")
    ap.add_argument("--out", default="")
    ap.add_argument("--expert-seeds", type=int, default=0)
    args = ap.parse_args(argv)
    demos = demo_lib.load(args.demos, task="saucepan_to_hob")
    env = envs.make("saucepan_to_hob")
    reset = jax.jit(env.reset)
    step = jax.jit(env.step)
    t0 = time.time()
    rows = []
    for d in demos:
        k_env, _ = jax.random.split(jax.random.key(d.seed))
        s = reset(k_env)
        r0 = {k: float(np.abs(np.asarray(s.obs[k]) - d.obs[k][0]).max()) for k in s.obs}
        first_success, first_fail, first_done = -1, -1, -1
        max_dev = {k: 0.0 for k in s.obs}
        for t in range(d.length):
            s = step(s, jnp.asarray(d.actions[t]))
            for k in s.obs:
                max_dev[k] = max(max_dev[k], float(np.abs(np.asarray(s.obs[k]) - d.obs[k][t + 1]).max()))
            if bool(s.success) and first_success < 0:
                first_success = t + 1
            if bool(s.info["fail"]) and first_fail < 0:
                first_fail = t + 1
            if bool(s.done):
                first_done = t + 1
                break
        prog = episode_progress(d.obs["privileged"], d.length, d.success)
        hand = "left" if d.actions[:, 14].max() > 0 else "right"
        row = {
            "seed": d.seed, "stored_length": d.length, "hand": hand,
            "replay_success_step": first_success, "replay_fail_step": first_fail,
            "replay_done_step": first_done, "reset_obs_max_abs_diff": r0,
            "replay_obs_max_abs_dev": max_dev, "progress": prog,
        }
        rows.append(row)
        print(f"seed {d.seed} ({hand}): stored length {d.length}, replay success at {first_success}, "
              f"fail {first_fail}, reset diff {max(r0.values()):.2e}, obs drift {max(max_dev.values()):.3e}; "
              f"t_reach {prog['t_reach']} t_grasp {prog['t_grasp']} t_lift {prog['t_lift']} "
              f"t_pulled {prog['t_pulled_out']} t_raised {prog['t_raised']} t_over {prog['t_over_hob']} "
              f"t_on {prog['t_on_hob']}", flush=True)
    print(f"replay: {sum(r['replay_success_step'] > 0 for r in rows)}/{len(rows)} succeed "
          f"({time.time() - t0:.0f} s)")
    out = {"replay": rows, "demo_progress_summary": summarise([r["progress"] for r in rows])}

    # evaluator reset == env.reset of split keys (same function of a key as the demos')
    from envs.core import BatchEnv
    be = BatchEnv(env, 4)
    key = jax.random.key(123)
    sb = jax.jit(be.reset)(key)
    ks = jax.random.split(key, 4)
    diff = max(float(np.abs(np.asarray(sb.obs["privileged"][i]) - np.asarray(reset(ks[i]).obs["privileged"])).max()) for i in range(4))
    out["batch_reset_vs_env_reset_max_diff"] = diff
    print("BatchEnv.reset vs env.reset(split key) max |diff|:", diff)

    if args.expert_seeds:
        from envs.experts import make_expert
        from envs.experts.common import batched_rollout
        expert = make_expert(env)
        fn = batched_rollout(env, expert)
        seeds = np.arange(1000, 1000 + args.expert_seeds)
        keys = jax.vmap(jax.random.key)(jnp.asarray(seeds, jnp.uint32))
        traj = jax.device_get(fn(keys))
        succ = np.asarray(traj["episode_success"])
        lens = np.asarray(traj["length"])
        out["expert_fresh"] = {"seeds": seeds.tolist(), "success": succ.tolist(), "lengths": lens.tolist()}
        print(f"expert on fresh seeds {seeds[0]}..{seeds[-1]}: {succ.sum()}/{len(seeds)}, lengths {lens.tolist()}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    main()
