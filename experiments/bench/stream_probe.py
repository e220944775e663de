"""Which shapes of a stream-annotated region does XLA's GPU compiler accept? (issue 3)

``agent.side_streams`` failed to compile on the H100 (jax 0.11.2, 2026-12-21) with
"NOT_FOUND: No ExecutionStreamId found for call-start ... only reachable through embedded
calls" for a region inside the timed ``lax.scan`` of updates. This probe compiles and runs a
few tiny programs, one per case, and prints ok or the first line of the error for each, so
one device call says which construct the compiler refuses:
  top        an annotated region at the top level of a jit
  scan       the same inside lax.scan
  where      a region holding jnp.where (the failing region's first op was select_n) in scan
  grad       jax.grad through a region inside scan
  two        two regions on streams 1 and 2 inside scan
  nested_jit a region whose function calls a jitted helper, inside scan
  inner_scan a region holding a scan whose body calls jnp.where (the GRU's shape), inside scan
Each case runs twice: as ``on_stream`` marks regions (nested jits traced inline, ``*_inl``)
and with ``inline=False`` (the code that failed on 2026-12-21).
Usage (GPU): XLA_FLAGS=--xla_gpu_experimental_stream_annotation=true \
    python experiments/bench/stream_probe.py [--out F.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", ".."))

from ac3_jax import streams  # noqa: E402

streams.ensure_xla_flag()
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402


def f(x):
    return jnp.tanh(x @ x.T) * 0.5


def f_where(x):
    return jnp.where(x > 0, f(x), -x)


@jax.jit
def helper(x):
    return jnp.sin(x) + 1.0


def f_nested(x):
    return helper(f(x))


def f_inner_scan(x):  # a region holding its own scan whose body calls jnp.where (a jit)
    return jax.lax.scan(lambda c, _: (f_where(c), None), x, None, length=3)[0]


def in_scan(body):
    def run(x):
        def step(c, _):
            return body(c), None
        return jax.lax.scan(step, x, None, length=8)[0]
    return run


def cases(inline: bool):
    s1 = lambda g: streams.on_stream(g, 1, inline=inline)  # noqa: E731
    s2 = lambda g: streams.on_stream(g, 2, inline=inline)  # noqa: E731
    sfx = "_inl" if inline else ""
    return {
        "top" + sfx: lambda x: s1(f)(x) + x,
        "scan" + sfx: in_scan(lambda c: s1(f)(c) + c),
        "where" + sfx: in_scan(lambda c: s1(f_where)(c) + c),
        "grad" + sfx: in_scan(lambda c: c - 0.01 * jax.grad(lambda y: s1(f_where)(y).sum())(c)),
        "two" + sfx: in_scan(lambda c: s1(f)(c) + s2(f_where)(c)),
        "nested_jit" + sfx: in_scan(lambda c: s1(f_nested)(c) + c),
        "inner_scan" + sfx: in_scan(lambda c: s1(f_inner_scan)(c) + c),
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    x = jnp.ones((64, 64), jnp.float32) * 0.01
    res = {"jax": jax.__version__, "backend": jax.default_backend(),
           "device": str(jax.devices()[0].device_kind), "xla_flags": os.environ.get("XLA_FLAGS", "")}
    for name, fn in {**cases(True), **cases(False)}.items():
        try:
            y = jax.jit(fn)(x)
            res[name] = f"ok {float(jnp.abs(y).sum()):.4f}"
        except Exception as e:  # noqa: BLE001 - the probe reports every failure
            res[name] = "error: " + str(e).splitlines()[0][:300]
        print(name, res[name], flush=True)
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(res, fh, indent=1)


if __name__ == "__main__":
    main()
