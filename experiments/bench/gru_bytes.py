"""The GRU's backward alone, per ``network.gru_impl``: what XLA's cost model says it reads and
writes, and (with ``--reps`` > 0) how long it takes, at the critic's joint-pass shape.

Why (issue 3, 2026-12-24): on an H200 two fusions of the critic's GRU backward, the stack of the
per-step cotangents and the concatenate that builds d_xi from them, took 122 + 81.5 µs of the
2394-µs update (results/rows_2026-12-24). By the shapes they move ≈ 450 MB at 1024 rows (2 twins
× [TD 256; actor 256]), so bytes are the lever, and ``gru_impl = onestack`` stacks d_xi directly
(experiments/NOTES.md, "Trainer"). This bench puts numbers on the byte count without a GPU:
``compiled.cost_analysis()["bytes accessed"]`` of the jitted VJP (forward with residuals, then
the backward), per implementation, on whatever backend JAX has. The CPU's fusion decisions are
not the GPU's, so the CPU numbers rank the layouts by traffic; only a GPU's own numbers (this
script run there, or the whole update in train_throughput.py) say what it costs in time.

  python experiments/bench/gru_bytes.py --out experiments/results/onestack_2026-12-24/gru_bytes_cpu.json
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from ac3_jax import networks  # noqa: E402

IMPLS = networks.ROWS_GRU  # the hand-written backwards, by network.gru_impl


def _cost(compiled) -> dict:
    ca = compiled.cost_analysis()
    if isinstance(ca, (list, tuple)):  # older jax: one dict per computation
        ca = ca[0] if ca else {}
    out = {k: float(ca[k]) for k in ("bytes accessed", "flops") if k in ca}
    try:
        ma = compiled.memory_analysis()
        out["temp_bytes"] = float(ma.temp_size_in_bytes)
        out["output_bytes"] = float(ma.output_size_in_bytes)
    except Exception:  # noqa: BLE001 — not every backend reports it
        pass
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rows", type=int, default=1024, help="batch rows of the GRU (joint pass: 1024)")
    ap.add_argument("--param-rows", type=int, default=256, help="rows whose parameter gradients count")
    ap.add_argument("--chunk", type=int, default=16)
    ap.add_argument("--hidden", type=int, default=512)
    ap.add_argument("--dtype", choices=("bfloat16", "float32"), default="bfloat16")
    ap.add_argument("--impls", nargs="+", choices=tuple(IMPLS), default=["custom", "onestack"])
    ap.add_argument("--reps", type=int, default=0, help="timed calls per impl (0: cost model only)")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    if a.param_rows < 0 or a.param_rows > a.rows:
        ap.error(f"--param-rows must be in [0, --rows={a.rows}], got {a.param_rows}")
    dt = jnp.bfloat16 if a.dtype == "bfloat16" else jnp.float32
    k = jax.random.split(jax.random.PRNGKey(0), 4)
    b, c, h = a.rows, a.chunk, a.hidden
    xi = jax.random.normal(k[0], (b, c, 3 * h))
    w = 0.05 * jax.random.normal(k[1], (h, 3 * h))
    bn = jnp.zeros((h,))
    g_out = jax.random.normal(k[2], (b, c, h))
    rows = []
    for name in a.impls:
        f = IMPLS[name]

        def vjp(x, ww, bb, g, f=f):
            _, back = jax.vjp(lambda x_, w_, b_: f(x_, w_, b_, dt, a.param_rows), x, ww, bb)
            return back(g)

        jf = jax.jit(vjp)
        t0 = time.perf_counter()
        compiled = jf.lower(xi, w, bn, g_out).compile()
        row = {"impl": name, "compile_s": round(time.perf_counter() - t0, 2), **_cost(compiled)}
        if a.reps > 0:
            jax.block_until_ready(compiled(xi, w, bn, g_out))
            t0 = time.perf_counter()
            for _ in range(a.reps):
                out = compiled(xi, w, bn, g_out)
            jax.block_until_ready(out)
            row["ms_per_call"] = 1e3 * (time.perf_counter() - t0) / a.reps
        rows.append(row)
        print(json.dumps(row), flush=True)
    res = {"bench": "gru_bytes", "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
           "backend": jax.default_backend(), "device": str(jax.devices()[0].device_kind),
           "host": platform.processor() or platform.machine(), "jax": jax.__version__,
           "shape": {"rows": b, "param_rows": a.param_rows, "chunk": c, "hidden": h, "dtype": a.dtype},
           "command": "python experiments/bench/gru_bytes.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "rows": rows}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
