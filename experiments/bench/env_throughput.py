"""Control steps per second of an MJX task (default saucepan_to_hob, state obs) under
``jit(lax.scan(BatchEnv.step))``, per batch size; compile time reported separately.

Examples::

    python experiments/bench/env_throughput.py                       # 1 ... 8192 (GPU)
    python experiments/bench/env_throughput.py --batch-sizes 1,4,16 --steps 20   # CPU check

Writes a JSON (default experiments/results/env_throughput.json) with device kind, jax / mujoco
versions, date, command line and, per batch size: compile_s, run_s (median of repeats),
control_steps_per_s = batch * steps / run_s, physics_steps_per_s (x substeps).
Actions: the neutral pose (base still, arms at zero, grips open) plus uniform noise of
``--noise`` in normalised units, drawn inside the scan; envs auto-reset as in training.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shlex
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..")))

from envs import make  # noqa: E402
from envs.core import BatchEnv  # noqa: E402

DEFAULT_BATCHES = "1,8,64,256,1024,2048,4096,8192"


def measure(env, batch: int, steps: int, repeats: int, noise: float, seed: int = 0) -> dict:
    benv = BatchEnv(env, batch)
    neutral = env.layout.encode(jnp.zeros(4), jnp.zeros((2, 5)), jnp.zeros(2))

    def rollout(state, key):
        def body(carry, _):
            s, k = carry
            k, ka = jax.random.split(k)
            a = neutral[None] + noise * jax.random.uniform(ka, (batch, env.action_size), minval=-1.0, maxval=1.0)
            s, info = benv.step(s, a)
            return (s, k), info.done.sum()

        (state, key), dones = jax.lax.scan(body, (state, key), None, length=steps)
        return state, key, dones.sum()

    reset = jax.jit(benv.reset)
    t0 = time.perf_counter()
    state = jax.block_until_ready(reset(jax.random.key(seed)))
    reset_s = time.perf_counter() - t0

    fn = jax.jit(rollout, donate_argnums=(0,))
    key = jax.random.key(seed + 1)
    t0 = time.perf_counter()
    compiled = fn.lower(state, key).compile()
    compile_s = time.perf_counter() - t0

    # one warm-up call, then timed repeats
    state, key, _ = jax.block_until_ready(compiled(state, key))
    times = []
    episodes = 0
    for _ in range(repeats):
        t0 = time.perf_counter()
        state, key, d = jax.block_until_ready(compiled(state, key))
        times.append(time.perf_counter() - t0)
        episodes += int(d)
    run_s = float(np.median(times))
    return {
        "batch": batch,
        "steps": steps,
        "repeats": repeats,
        "reset_compile_and_run_s": round(reset_s, 3),
        "compile_s": round(compile_s, 3),
        "run_s": round(run_s, 5),
        "run_s_all": [round(t, 5) for t in times],
        "control_steps_per_s": round(batch * steps / run_s, 2),
        "physics_steps_per_s": round(batch * steps * env.substeps / run_s, 2),
        "episodes_finished": episodes,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="saucepan_to_hob")
    p.add_argument("--batch-sizes", default=DEFAULT_BATCHES, help="comma-separated list")
    p.add_argument("--steps", type=int, default=100, help="control steps per timed call (one lax.scan)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--noise", type=float, default=0.1)
    p.add_argument("--substeps", type=int, default=None, help="override the task's physics substeps")
    p.add_argument("--out", default=os.path.join("experiments", "results", "env_throughput.json"))
    args = p.parse_args(argv)
    batches = [int(b) for b in args.batch_sizes.split(",") if b.strip()]
    opts = {"obs": "state"}
    if args.substeps is not None:
        opts["substeps"] = args.substeps
    env = make(args.task, **opts)
    dev = jax.devices()[0]
    import mujoco

    result = {
        "task": args.task,
        "env_config": env.config,
        "device_kind": dev.device_kind,
        "platform": dev.platform,
        "num_devices": jax.device_count(),
        "host": platform.node(),
        "cpu_count": os.cpu_count(),
        "jax_version": jax.__version__,
        "mujoco_version": mujoco.__version__,
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv]),
        "timing": "run_s = median wall time of one jitted lax.scan of `steps` BatchEnv.step calls "
        "(after one warm-up call); compile_s = lower+compile of that scan",
        "results": [],
    }
    for b in batches:
        r = measure(env, b, args.steps, args.repeats, args.noise)
        result["results"].append(r)
        print(
            f"batch {b:6d}: compile {r['compile_s']:7.1f} s, run {r['run_s']:.4f} s for {args.steps} steps, "
            f"{r['control_steps_per_s']:12.1f} control steps/s",
            flush=True,
        )
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
