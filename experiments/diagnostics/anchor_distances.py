"""Can the anchor reward fire? The distance d(s) = min_d ||G(s) - G(s_d)||^2 of good states to the
frozen demo-latent bank, against the margin m (paper: 0.5), after the trainer's own goal-net
pre-training (Trainer.init).

Good states, three kinds:
  * leave-one-out demo states: demo i against the bank of the other demos (a new successful
    trajectory of the same expert);
  * fresh expert episodes (new seeds), against the full bank, optionally human-like;
  * the scale: each demo state against its neighbour one step later in the same demo.
Reports median / percentiles of d and the fraction below m, at every step and at the anchor
steps (t mod K == 0) that the reward uses.

  python experiments/diagnostics/anchor_distances.py --task saucepan_to_hob --preset paper \
      --set network.dtype=float32 --fresh 5 --out experiments/diagnostics/anchor_distances.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from ac3_jax import targets  # noqa: E402
from ac3_jax.train import Trainer, build_config, build_task  # noqa: E402


def stats(d: np.ndarray, m: float) -> dict:
    d = np.asarray(d, np.float64)
    q = np.percentile(d, [10, 50, 90]) if d.size else [np.nan] * 3
    return {"n": int(d.size), "p10": float(q[0]), "median": float(q[1]), "p90": float(q[2]),
            "frac_below_m": float((d < m).mean()) if d.size else float("nan")}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--task", default="saucepan_to_hob")
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="trainer flag, e.g. network.dtype=float32 (repeatable)")
    ap.add_argument("--fresh", type=int, default=5, help="fresh expert episodes (seeds 1000+)")
    ap.add_argument("--human", action="store_true", help="fresh episodes from the human-like expert")
    ap.add_argument("--stall", type=int, default=4,
                    help="failing episodes: the agent's zero action (the demos' mid-range) held "
                         "for the whole episode, new resets; false-positive anchors")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="")
    args = ap.parse_args(argv)

    flags = ["--task", args.task, "--preset", args.preset, "--no-progress"]
    for kv in args.set:
        k, _, v = kv.partition("=")
        flags += [f"--{k}", v]
    cfg = build_config(flags)
    env, make_batch_env, arrays = build_task(cfg)
    trainer = Trainer(cfg, make_batch_env, arrays)
    t0 = time.time()
    _, const, info = trainer.init(jax.random.PRNGKey(args.seed))
    setup_s = time.time() - t0
    m, K = cfg.reward.margin, cfg.reward.anchor_interval
    encode = jax.jit(lambda o: trainer.goal_apply(const.goal_params, const.obs_norm(o)))

    lengths = np.asarray(arrays.lengths)
    bank = np.asarray(const.goal_bank)
    owner = np.concatenate([np.full(l + 1, i) for i, l in enumerate(lengths)])
    step_of = np.concatenate([np.arange(l + 1) for l in lengths])

    loo_all, loo_anchor, nbr = [], [], []
    for i in range(len(lengths)):
        mine = bank[owner == i]
        others = jnp.asarray(bank[owner != i])
        d = np.asarray(targets.min_sq_distance(jnp.asarray(mine), others))
        loo_all.append(d)
        loo_anchor.append(d[step_of[owner == i] % K == 0])
        nbr.append(((mine[1:] - mine[:-1]) ** 2).sum(-1))
    out = {
        "task": args.task, "preset": args.preset, "set": args.set, "margin": m,
        "anchor_interval": K, "device": jax.devices()[0].device_kind, "setup_s": setup_s,
        "goal": {k: v for k, v in info.items()},
        "latent_sq_norm_median": float(np.median((bank ** 2).sum(-1))),
        "neighbour_step": stats(np.concatenate(nbr), m),
        "leave_one_out": stats(np.concatenate(loo_all), m),
        "leave_one_out_anchor_steps": stats(np.concatenate(loo_anchor), m),
    }
    if args.fresh:
        from envs import demos as demo_lib
        opts = {"human": {}} if args.human else None  # {}: the human-like preset
        fresh = demo_lib.generate(args.task, num_demos=args.fresh, seed=1000, env_options=dict(cfg.env_options),
                                  expert_options=opts, allow_fewer=True)
        f_all, f_anchor = [], []
        for dm in fresh:
            obs = {k: jnp.asarray(v) for k, v in dm.obs.items() if k in trainer.obs_spec}
            d = np.asarray(targets.min_sq_distance(encode(obs), jnp.asarray(bank)))
            f_all.append(d)
            f_anchor.append(d[np.arange(len(d)) % K == 0])
        out["fresh_expert"] = {"episodes": len(fresh), "human": args.human,
                               "all": stats(np.concatenate(f_all), m),
                               "anchor_steps": stats(np.concatenate(f_anchor), m)}
    if args.stall:
        from envs.core import BatchEnv

        benv = BatchEnv(env, args.stall)
        a = jnp.broadcast_to(const.act_norm.to_env(jnp.zeros((env.action_size,))),
                             (args.stall, env.action_size))

        def body(es, _):
            obs = {k: es.obs[k] for k in trainer.obs_spec}
            es, _ = benv.step(es, a)
            return es, obs

        es0 = jax.jit(benv.reset)(jax.random.PRNGKey(2000 + args.seed))
        _, obs = jax.jit(lambda es: jax.lax.scan(body, es, None, length=env.max_episode_steps))(es0)
        flat = {k: v.reshape((-1,) + v.shape[2:]) for k, v in obs.items()}  # [L*N, ...], step-major
        d = np.asarray(targets.min_sq_distance(encode(flat), jnp.asarray(bank)))
        steps = np.repeat(np.arange(env.max_episode_steps), args.stall)
        out["stalled"] = {"episodes": args.stall, "all": stats(d, m),
                          "anchor_steps": stats(d[steps % K == 0], m)}
    text = json.dumps(out, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return out


if __name__ == "__main__":
    main()
