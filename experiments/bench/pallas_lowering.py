"""How the Pallas GRU (network.gru_impl = "pallas") lowers for CUDA, checked off the GPU.

Lowers (no GPU needed: ``jit(...).trace(...).lower(lowering_platforms=("cuda",))``) the GRU
gradient at the paper's shape, the same under the critics' vmap, and one whole agent update, and
counts the Triton step kernels and their grids. With ``--mosaic`` it also lowers the gradient the
way a pallas_call without compiler params does (Mosaic GPU) and records its error, which names
the shared memory a step needs. Writes JSON.
Usage: JAX_PLATFORMS=cpu python experiments/bench/pallas_lowering.py --out FILE [--mosaic]
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from datetime import datetime, timezone
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from ac3_jax import gru_pallas  # noqa: E402


def _count(txt: str) -> dict:
    return {"triton_calls": txt.count("__gpu$xla.gpu.triton"),
            "fwd_steps": txt.count('name = "gru_fwd_step"'), "bwd_steps": txt.count('name = "gru_bwd_step"'),
            "grids": sorted(set(re.findall(r"grid_x = (\d+) : i32, grid_y = (\d+) : i32, grid_z = (\d+)", txt))),
            "mosaic": "mosaic" in txt.lower()}


def _lower(f, *args) -> str:
    return jax.jit(f).trace(*args).lower(lowering_platforms=("cuda",)).as_text()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--chunk", type=int, default=16)
    ap.add_argument("--gru", type=int, default=512)
    ap.add_argument("--mosaic", action="store_true", help="also lower without compiler params")
    args = ap.parse_args()
    gru_pallas._interpret = lambda: False  # the GPU path, lowered on this machine
    B, C, H = args.batch, args.chunk, args.gru
    xi, w, b = jnp.zeros((B, C, 3 * H)), jnp.zeros((H, 3 * H)), jnp.zeros((H,))
    rec = lambda xi, w, b: gru_pallas.gru_recurrence_pallas(xi, w, b, jnp.bfloat16)
    grad = jax.grad(lambda *a: rec(*a).sum(), (0, 1, 2))
    vgrad = jax.grad(lambda *a: jax.vmap(rec)(*a).sum(), (0, 1, 2))
    two = lambda x: jnp.stack([x, x])
    out = {"date": datetime.now(timezone.utc).isoformat(), "jax": jax.__version__,
           "command": " ".join(sys.argv), "shape": {"B": B, "C": C, "H": H},
           "tile": {k: getattr(gru_pallas, k) for k in ("ROW_BLOCK", "COL_BLOCK", "NUM_WARPS")},
           "gru_grad": _count(_lower(grad, xi, w, b)),
           "gru_grad_vmapped_twins": _count(_lower(vgrad, two(xi), two(w), two(b)))}

    # one whole fused bf16 agent update (paper chunk length and batch, narrow layers for speed)
    from ac3_jax.agent import Agent
    from ac3_jax.config import AgentConfig, NetworkConfig
    from tests.test_agent import A, N, _batch, n  # the test suite's small state batch

    ag = Agent(A, "state", ("privileged", "proprio"), AgentConfig(chunk_len=4, nstep=n, batch_size=N),
               NetworkConfig(hidden=64, gru=64, feature_dim=16, goal_dim=8, gru_impl="pallas", dtype="bfloat16"))
    batch = _batch(jax.random.PRNGKey(5))
    s0 = ag.init(jax.random.PRNGKey(1), batch.obs)
    out["agent_update_C4"] = _count(_lower(ag.update, s0, batch, jax.random.PRNGKey(2)))

    if args.mosaic:
        gru_pallas._compiler_params = lambda: None  # what a pallas_call gets without them
        # fresh functions, not the traced ones: jit would reuse their Triton lowering
        for name, f in (("forward", lambda *a: rec(*a)), ("gradient", jax.grad(lambda *a: rec(*a).sum(), (0, 1, 2)))):
            try:
                _lower(f, xi, w, b)
                out[f"mosaic_default_{name}"] = "lowered"
            except Exception as e:  # noqa: BLE001 - the error is the record
                out[f"mosaic_default_{name}"] = f"{type(e).__name__}: {str(e).splitlines()[0][:300]}"
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
