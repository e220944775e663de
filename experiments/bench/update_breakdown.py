"""Where an AC3 update's time goes: each piece of the fused update timed on its own, with the
`paper` networks (width 512, GRU 512, C = 16) on a synthetic batch of the saucepan_to_hob
shapes (state obs 30 + 31, 16 actions).

  python experiments/bench/update_breakdown.py --out experiments/results/update_breakdown.json

Pieces (each a jitted scan of ``--reps`` dependent repetitions, so XLA cannot hoist the work
out of the loop; the time is per repetition):
  actor_fwd        π on [s; s'] (2B rows), the fused update's first pass
  target_fwd       the twin target critics on (s', π(s') + ε) (B rows)
  critic_fwd       the 2 copies × 2 twins critic forward of the fused update (4 × B rows)
  critic_fwd_bwd   the same with its backward (parameter gradients and dQ/dA)
  actor_fwd_bwd    π on 2B rows with its backward (the actor's vjp)
  optimizers       AdamW steps of both networks and the soft target update
  agent_update     the whole ``Agent.update`` on the fixed batch (no replay sampling)
The trainer's update (with replay sampling and the n-step arrays) is what
``train_throughput.py`` times; the difference to ``agent_update`` is the sampling.
Each row also has the piece's kernel launches per repetition (``hlo_stats``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import jax
import jax.numpy as jnp

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from ac3_jax import augment  # noqa: E402
from ac3_jax.agent import Agent  # noqa: E402
from ac3_jax.config import AgentConfig, NetworkConfig, load_preset  # noqa: E402
from ac3_jax.replay import Batch  # noqa: E402
from experiments.bench.hlo_stats import kernel_stats  # noqa: E402
from experiments.bench.train_throughput import parse_variant  # noqa: E402

OBS_DIMS = {"privileged": 30, "proprio": 31}  # saucepan_to_hob's state observation
PIXEL_SHAPE = (3, 84, 84, 12)  # paper_pixels: 3 cameras, 84×84, 4 stacked RGB frames on channels
ACTION_SIZE = 16


def synthetic_obs(key, n: int, obs_dims: dict, pixels: tuple | None = None) -> dict:
    """Float vector entries of ``obs_dims``; with ``pixels`` also uint8 ``pixels`` [n, *pixels]."""
    obs = {name: jax.random.normal(jax.random.fold_in(key, i), (n, d))
           for i, (name, d) in enumerate(sorted(obs_dims.items()))}
    if pixels is not None:
        obs["pixels"] = jax.random.randint(jax.random.fold_in(key, 99), (n, *pixels), 0, 256,
                                           jnp.int32).astype(jnp.uint8)
    return obs


def synthetic_batch(key, n: int, chunk: int, nstep: int, action_size: int, obs_dims: dict,
                    pixels: tuple | None = None) -> Batch:
    ks = jax.random.split(key, 4)
    obs = lambda k: synthetic_obs(k, n, obs_dims, pixels)
    return Batch(
        obs=obs(ks[0]), actions=jax.random.uniform(ks[1], (n, chunk, action_size), minval=-1, maxval=1),
        chunk_valid=jnp.ones((n, chunk), bool),
        rewards=jax.random.uniform(ks[2], (n, nstep)), intrinsic=jnp.zeros((n, nstep)),
        terminated=jnp.zeros((n, nstep), bool), mask=jnp.ones((n, nstep)), next_obs=obs(ks[3]),
        n_eff=jnp.full((n,), nstep, jnp.int32), bootstrap=jnp.ones((n,), bool),
        success=jnp.ones((n,), bool), step=jnp.zeros((n,), jnp.int32), valid=jnp.ones((n,), bool),
        index=jnp.zeros((n, 2), jnp.int32), source=jnp.zeros((n,), jnp.int32),
    )


def _nudge(obs: dict, c: jax.Array) -> dict:
    """Make the next repetition depend on the last one's output (no loop-invariant hoisting):
    floats get + c (c ≈ 0), uint8 images + (c > 1e30), which is 0 but not known to XLA."""
    return {k: v + (c > 1e30).astype(v.dtype) if v.dtype == jnp.uint8 else v + c
            for k, v in obs.items()}


def pieces(agent: Agent, state, batch: Batch, key):
    """name → (fn(carry_scalar) -> scalar) for one repetition of each piece."""
    B = batch.actions.shape[0]
    obs2 = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), batch.obs, batch.next_obs)
    pair = jax.tree.map(lambda p: jnp.stack([p, jax.lax.stop_gradient(p)]), state.critic)
    acts = jnp.stack([batch.actions, batch.actions])

    def actor_fwd(c):
        return agent.actor_apply(state.actor, _nudge(obs2, c)).mean()

    def target_fwd(c):
        return agent.critic_apply(state.critic_target, _nudge(batch.next_obs, c), batch.actions).mean()

    def critic_fwd(c):
        o = _nudge(batch.obs, c)
        return jax.vmap(agent.critic_apply, in_axes=(0, None, 0))(pair, o, acts).mean()

    def critic_fwd_bwd(c):
        o = _nudge(batch.obs, c)

        def f(params, a):
            pr = jax.tree.map(lambda p: jnp.stack([p, jax.lax.stop_gradient(p)]), params)
            return jax.vmap(agent.critic_apply, in_axes=(0, None, 0))(pr, o, a).mean()

        g_p, g_a = jax.grad(f, argnums=(0, 1))(state.critic, acts)
        return sum(x.mean() for x in jax.tree.leaves(g_p)) + g_a.mean()

    def actor_fwd_bwd(c):
        o = _nudge(obs2, c)
        out, vjp = jax.vjp(lambda p: agent.actor_apply(p, o), state.actor)
        (g,) = vjp(jnp.ones_like(out) * (1.0 + c))
        return sum(x.mean() for x in jax.tree.leaves(g))

    def optimizers(c):
        g_c = jax.tree.map(lambda p: p * 1e-3 + c, state.critic)
        g_a = jax.tree.map(lambda p: p * 1e-3 + c, state.actor)
        critic, copt = agent._step(agent.critic_tx, g_c, state.critic_opt, state.critic)
        actor, aopt = agent._step(agent.actor_tx, g_a, state.actor_opt, state.actor)
        s = agent._finish(state, actor, aopt, critic, copt)
        return sum(x.mean() for x in jax.tree.leaves((s.actor, s.critic, s.critic_target)))

    def agent_update(c):
        b = batch.replace(obs=_nudge(batch.obs, c))
        s, m = agent.update(state, b, key, actor_batch=b)
        # Every output of the update must feed the result, or XLA drops its computation (the
        # first GPU run, 2026-12-16, summed only the critic's and lost the actor's backward).
        return m["critic/loss"] + sum(x.mean() for x in jax.tree.leaves((s.actor, s.critic, s.critic_target)))

    out = {"actor_fwd": actor_fwd, "target_fwd": target_fwd, "critic_fwd": critic_fwd,
           "critic_fwd_bwd": critic_fwd_bwd, "actor_fwd_bwd": actor_fwd_bwd,
           "optimizers": optimizers, "agent_update": agent_update}
    if agent.shared_encoder:  # the critic pieces above are the separate-encoder layout's
        out = {"optimizers": optimizers, "agent_update": agent_update}
    if "pixels" in batch.obs:
        enc = agent.actor_net.encoder
        enc_params = state.actor["encoder"]

        def encoder_fwd(c):  # one encoder on the 2B images of [s; s']
            return enc.apply({"params": enc_params}, _nudge(obs2, c)).mean()

        def encoder_fwd_bwd(c):
            o = _nudge(obs2, c)
            g = jax.grad(lambda p: enc.apply({"params": p}, o).mean())(enc_params)
            return sum(x.mean() for x in jax.tree.leaves(g))

        def random_shift(c):  # the trainer's augmentation of s and s' (uint8, pad 4)
            o = _nudge(obs2, c)["pixels"]
            return augment.random_shift(key, o, 4).astype(jnp.float32).mean()

        out.update(encoder_fwd=encoder_fwd, encoder_fwd_bwd=encoder_fwd_bwd, random_shift=random_shift)
    return out


def time_piece(fn, reps: int, repeats: int) -> dict:
    def run(c0):
        def body(c, _):
            return c + 1e-30 * fn(c), None
        return jax.lax.scan(body, c0, None, length=reps)[0]

    t0 = time.perf_counter()
    f = jax.jit(run).lower(jnp.zeros((), jnp.float32)).compile()
    kernels = kernel_stats(f.as_text())
    jax.block_until_ready(f(jnp.zeros((), jnp.float32)))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(jnp.zeros((), jnp.float32)))
        times.append(time.perf_counter() - t0)
    body = kernels["while_bodies"][0] if kernels["while_bodies"] else None
    return {"ms": 1e3 * min(times) / reps, "compile_s": compile_s,
            "kernels": body["launches"] + body["condition_launches"] if body else None}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variants", nargs="+", default=["bfloat16:fused"],
                    help="DTYPE:ORDER[:FIELD=VALUE,...] as in train_throughput.py")
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--reps", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--pieces", nargs="+", default=None, help="subset of the pieces (default all)")
    ap.add_argument("--obs", choices=("state", "pixels"), default="state",
                    help="pixels: the paper_pixels encoder on synthetic uint8 3 x 84x84 x 4-frame "
                         "images + proprioception (adds the encoder and RandomShift pieces)")
    ap.add_argument("--image-size", type=int, default=84)
    ap.add_argument("--small", action="store_true",
                    help="tiny networks and chunks (width 32, C = 4, n = 2; CPU check)")
    ap.add_argument("--out", default=str(ROOT / "experiments/results/update_breakdown.json"))
    args = ap.parse_args(argv)
    preset = load_preset("paper")
    res = {"device": jax.devices()[0].device_kind, "backend": jax.default_backend(),
           "jax": jax.__version__, "date": datetime.now(timezone.utc).isoformat(),
           "command": " ".join(sys.argv), "xla_flags": os.environ.get("XLA_FLAGS", ""),
           "batch_size": args.batch_size, "obs": args.obs, "rows": []}
    for v in args.variants:
        dtype, fused, extra = parse_variant(v)
        net = NetworkConfig(32, 32, 32, 16) if args.small else preset.network
        net = dataclasses.replace(net, dtype=dtype, **extra["network"])
        small = dict(chunk_len=4, nstep=2) if args.small else {}
        acfg = dataclasses.replace(preset.agent, batch_size=args.batch_size, fused_update=fused,
                                   **small, **extra["agent"])
        pixels = args.obs == "pixels"
        dims = {"proprio": OBS_DIMS["proprio"]} if pixels else OBS_DIMS
        shape = (PIXEL_SHAPE[0], args.image_size, args.image_size, PIXEL_SHAPE[3]) if pixels else None
        agent = Agent(ACTION_SIZE, args.obs, tuple(sorted(dims)), acfg, net)
        batch = synthetic_batch(jax.random.PRNGKey(0), args.batch_size, acfg.chunk_len, acfg.nstep,
                                ACTION_SIZE, dims, shape)
        # Agent.init runs the initialisers as one program (op by op a pixel agent's took 43 s on
        # the 2-core CPU)
        k = jax.random.PRNGKey(1)
        state = agent.init(k, batch.obs)
        for name, fn in pieces(agent, state, batch, jax.random.PRNGKey(2)).items():
            if args.pieces and name not in args.pieces:
                continue
            row = {"variant": v, "piece": name, **time_piece(fn, args.reps, args.repeats)}
            print(json.dumps(row), flush=True)
            res["rows"].append(row)
            Path(args.out).parent.mkdir(parents=True, exist_ok=True)
            Path(args.out).write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
