"""Policy check: train a small chunk-wise BC on the saucepan demos (CPU, minutes) with the
project's own Trainer (method=bc: same sampler, obs normalisation, actor, loss), then roll it
out with the project's execution (temporal ensemble or open loop, deterministic actor) on

  * the demos' own reset states (``split(key(seed))[0]``: the training episodes), and
  * fresh reset states (the evaluator's distribution),

and measure task progress per episode (``progress.py``: reach / grasp / lift / pulled out /
raised / over hob / on hob / success, min TCP-handle distance, end pan-hob distance), which hand
the policy uses, and, on the training resets, how fast the closed-loop state leaves the demo's
(base pose and arm joint deviation at given steps). Also the fit on the demo states: RMS error of
the predicted first-chunk vs the demo's actions, per action group.

python -m experiments.diagnostics.policy_check --updates 3072 --out FILE.json
   [--demos demos/saucepan_to_hob.npz] [--hidden 128] [--batch 64] [--chunk 16]
   [--modes ensemble,open_loop] [--fresh 10] [--seed 0]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

import envs
from ac3_jax import ensemble
from ac3_jax.config import load_preset
from ac3_jax.train import DemoArrays, Trainer
from envs import demo_store
from envs import demos as demo_lib
from envs.core import BatchEnv
from experiments.diagnostics.progress import episode_progress, summarise


def make_rollout(env, agent, chunk_len, mode, weight, a_mid=None, a_half=None):
    """``a_mid``, ``a_half``: the policy acts in (a - a_mid) / a_half (None: env actions)."""
    T = env.max_episode_steps
    a_mid = jnp.zeros(env.action_size) if a_mid is None else jnp.asarray(a_mid)
    a_half = jnp.ones(env.action_size) if a_half is None else jnp.asarray(a_half)

    def run(actor, obs_norm, keys):
        n = keys.shape[0]
        benv = BatchEnv(env, n)
        state = jax.vmap(env.reset)(keys)
        ens = ensemble.init(n, chunk_len, env.action_size)

        def body(carry, _):
            state, ens = carry
            chunk = agent.act(actor, obs_norm(state.obs), jax.random.key(0), explore=False)
            ens = ensemble.reset(ens, state.step == 0)
            ens, action = ensemble.act(ens, chunk, mode, weight)
            action = jnp.clip(action * a_half + a_mid, -1.0, 1.0)
            new, ep = benv.step(state, action)
            rec = {"priv": new.obs["privileged"], "proprio": new.obs["proprio"], "action": action,
                   "done": new.done, "success": new.success, "fail": new.info["fail"]}
            return (new, ens), rec

        (_, _), traj = jax.lax.scan(body, (state, ens), None, length=T)
        traj["priv0"] = state.obs["privileged"]
        traj["proprio0"] = state.obs["proprio"]
        return traj

    return jax.jit(run)


def analyse(traj, i):
    """Episode i of a rollout (arrays [T, N, ...]) -> progress dict (first episode only)."""
    done = np.asarray(traj["done"][:, i])
    T = done.shape[0]
    length = int(np.argmax(done)) + 1 if done.any() else T
    priv = np.concatenate([np.asarray(traj["priv0"][i])[None], np.asarray(traj["priv"][: length, i])])
    succ = bool(np.asarray(traj["success"][:length, i]).any())
    fail = bool(np.asarray(traj["fail"][:length, i]).any())
    p = episode_progress(priv, length, succ, fail)
    acts = np.asarray(traj["action"][:length, i])
    p["grip_max_left"] = float(acts[:, 14].max())
    p["grip_max_right"] = float(acts[:, 15].max())
    p["hand"] = ("left" if p["grip_max_left"] > 0 else "") + ("right" if p["grip_max_right"] > 0 else "") or "none"
    return p


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--demos", default="demos/saucepan_to_hob.npz")
    ap.add_argument("--num-demos", type=int, default=0, help="0: all in the file")
    ap.add_argument("--updates", type=int, default=3072)
    ap.add_argument("--hidden", type=int, default=128)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--chunk", type=int, default=16)
    ap.add_argument("--modes", default="ensemble,open_loop")
    ap.add_argument("--fresh", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--std-floor", type=float, default=0.0,
                    help="> 0: override the obs-normalisation std floor (the trainer's is 1e-2), i.e. "
                         "std = max(demo std, floor), before training (diagnostic only)")
    ap.add_argument("--action-norm", choices=("env", "demo_minmax", "trainer"), default="env",
                    help="demo_minmax: train on actions mapped affinely from each dim's demo [min, max] "
                         "(widened by 10%%) to [-1, 1], and map the executed action back for the env "
                         "(diagnostic only; 'env': the env's own normalisation; 'trainer': the "
                         "trainer's action_norm='demo_minmax', i.e. the project's default since 2026-12-15)")
    ap.add_argument("--out", default="")
    ap.add_argument("--save-npz", default="", help="also save the rollouts (train resets) and demo fit to this .npz")
    args = ap.parse_args(argv)

    demos = demo_lib.load(args.demos, task="saucepan_to_hob")
    if args.num_demos:
        demos = demos[: args.num_demos]
    env = envs.make("saucepan_to_hob")
    padded = demo_store.to_padded_arrays(demos)
    A_all = np.concatenate([d.actions for d in demos])
    if args.action_norm == "demo_minmax":
        lo, hi = A_all.min(0), A_all.max(0)
        mid, half = 0.5 * (hi + lo), np.maximum(0.55 * (hi - lo), 1e-3)
    else:
        mid, half = np.zeros(A_all.shape[1], np.float32), np.ones(A_all.shape[1], np.float32)
    mid, half = mid.astype(np.float32), half.astype(np.float32)
    padded["actions"] = ((padded["actions"] - mid) / half).astype(np.float32)
    for d in demos:  # the fit check below compares in the training space
        d.actions = ((d.actions - mid) / half).astype(np.float32)
    arrays = DemoArrays(**padded)
    base = load_preset("cpu")
    H = args.hidden
    cfg = dataclasses.replace(
        base, method="bc", num_envs=1,
        action_norm="demo_minmax" if args.action_norm == "trainer" else "env",  # else: own map below updates_per_iter=256, total_env_steps=args.updates, seed=args.seed,
        progress=False, eval_episodes=1,
        network=dataclasses.replace(base.network, hidden=H, gru=H, feature_dim=H),
        agent=dataclasses.replace(base.agent, batch_size=args.batch, chunk_len=args.chunk, nstep=min(4, args.chunk)),
    )
    trainer = Trainer(cfg, lambda n: BatchEnv(env, n), arrays)
    ts, const, _ = trainer.init(jax.random.PRNGKey(args.seed))
    if args.std_floor > 0:
        on = const.obs_norm
        const = const.replace(obs_norm=on.replace(std={k: jnp.maximum(v, args.std_floor) for k, v in on.std.items()}))
    if args.action_norm == "trainer":  # the trainer's map replaces this script's identity
        mid, half = np.asarray(const.act_norm.mid), np.asarray(const.act_norm.half)
        for d in demos:  # the fit check below compares in the training space
            d.actions = ((d.actions - mid) / half).astype(np.float32)
    t0 = time.time()
    losses = []
    for it in range(max(1, args.updates // cfg.updates_per_iter)):
        ts, m = trainer.iteration(ts, const)
        losses.append(float(m["actor/bc_loss"]))
        if it % 2 == 0:
            print(f"update {(it + 1) * cfg.updates_per_iter}: bc_loss {losses[-1]:.4f} ({time.time() - t0:.0f} s)", flush=True)
    train_s = time.time() - t0
    out = {"args": vars(args), "bc_loss": losses, "train_s": train_s,
           "hands_in_demos": ["left" if d.actions[:, 14].max() > 0 else "right" for d in demos]}

    # ---- fit on the demo states (first chunk vs the demo's next C actions, padded like replay)
    C = args.chunk
    obs_all = {k: np.concatenate([d.obs[k][:-1] for d in demos]) for k in demos[0].obs}
    tgt = np.concatenate([np.stack([np.stack([d.actions[min(t + j, d.length - 1)] for j in range(C)])
                                    for t in range(d.length)]) for d in demos])
    pred = np.asarray(trainer.agent.actor_apply(ts.agent.actor, const.obs_norm({k: jnp.asarray(v) for k, v in obs_all.items()})))
    err = (pred - tgt) * half  # in env action units whatever the training space
    groups = {"base": slice(0, 4), "left_arm": slice(4, 9), "right_arm": slice(9, 14), "grip": slice(14, 16)}
    out["fit_rms"] = {g: float(np.sqrt((err[..., s] ** 2).mean())) for g, s in groups.items()}
    out["fit_rms_first_action"] = {g: float(np.sqrt((err[:, 0, s] ** 2).mean())) for g, s in groups.items()}
    out["fit_sum_sq_per_sample"] = float((err ** 2).sum((1, 2)).mean())
    print("fit RMS (normalised action units):", {k: round(v, 4) for k, v in out["fit_rms"].items()})

    # ---- rollouts
    train_keys = jnp.stack([jax.random.split(jax.random.key(d.seed))[0] for d in demos])
    fresh_keys = jax.random.split(jax.random.key(10_000 + args.seed), args.fresh)
    keys = jnp.concatenate([train_keys, fresh_keys])
    nd = len(demos)
    saved = {"fit_pred": pred, "fit_target": tgt}
    for mode in args.modes.split(","):
        t1 = time.time()
        roll = make_rollout(env, trainer.agent, C, mode, cfg.ensemble_weight, mid, half)
        traj = jax.device_get(roll(ts.agent.actor, const.obs_norm, keys))
        rows = [analyse(traj, i) for i in range(keys.shape[0])]
        # closed-loop deviation from the demo on the training resets
        dev = []
        for i, d in enumerate(demos):
            pr = np.concatenate([np.asarray(traj["proprio0"][i])[None], np.asarray(traj["proprio"][:, i])])
            r = {}
            for t in (8, 16, 32, 48, 64, 96, 128):
                if t <= d.length:
                    r[f"base_xyz_dev_t{t}"] = float(np.linalg.norm(pr[t, 22:25] - d.obs["proprio"][t, 22:25]))
                    r[f"arm_q_dev_t{t}"] = float(np.abs(pr[t, 0:10] - d.obs["proprio"][t, 0:10]).max())
            dev.append(r)
        res = {
            "train_resets": rows[:nd], "fresh_resets": rows[nd:],
            "train_summary": summarise(rows[:nd]), "fresh_summary": summarise(rows[nd:]),
            "train_deviation": dev, "rollout_s": time.time() - t1,
        }
        out[mode] = res
        if args.save_npz:
            saved[f"{mode}/proprio"] = np.concatenate([np.asarray(traj["proprio0"])[None], np.asarray(traj["proprio"])])[:, :nd]
            saved[f"{mode}/priv"] = np.concatenate([np.asarray(traj["priv0"])[None], np.asarray(traj["priv"])])[:, :nd]
            saved[f"{mode}/action"] = np.asarray(traj["action"])[:, :nd]
        for name, sl in (("train", rows[:nd]), ("fresh", rows[nd:])):
            s = summarise(sl)
            print(f"[{mode}] {name} resets: " + ", ".join(f"{k[5:]} {s[k]:.2f}" for k in s if k.startswith("frac_"))
                  + f"; min TCP-handle median {s['median_min_tcp_handle']:.3f} m; end pan-hob xy mean "
                  f"{s['mean_end_pan_hob_xy_dist']:.3f} m; hands {[r['hand'] for r in sl]}", flush=True)
        for i, (d, r) in enumerate(zip(demos, rows[:nd])):
            print(f"  [{mode}] demo seed {d.seed} ({out['hands_in_demos'][i]}): bc hand {r['hand']}, "
                  f"min dTCP L {r['min_tcp_handle_left']:.3f} R {r['min_tcp_handle_right']:.3f}, held {r['held_steps']}, "
                  f"rise {r['max_pan_rise']:.3f}, end pan {r['end_pan']}, succ {r['success']} fail {r['fail']}, "
                  f"dev {{{', '.join(f'{k}: {v:.3f}' for k, v in dev[i].items() if 'base' in k)}}}", flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)
    if args.save_npz:
        np.savez_compressed(args.save_npz, **saved)
    return out


if __name__ == "__main__":
    main()
