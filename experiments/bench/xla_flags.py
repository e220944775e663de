"""The update-only benchmark of ``train_throughput.py`` under several ``XLA_FLAGS`` settings,
each in its own process (XLA reads the flags once, at start-up), into one JSON.

  python experiments/bench/xla_flags.py --out experiments/results/train_throughput_xla.json
  python experiments/bench/xla_flags.py --variants default while_graphs -- --small --task probe_countdown --preset smoke

Variants (``--variants``, default all):
  default       the flags this process was started with (none set: XLA's defaults)
  while_graphs  command buffers (CUDA graphs) also for while loops and conditionals, so a
                whole update scan can be one graph instead of a host-driven loop
  while_graphs_min1  the same with graphs of any size
  no_graphs     command buffers off: every kernel launched from the host (the baseline of
                what graphs buy)
  no_split_k    no split-K GEMMs: on an H200 (2026-12-16) each backward GRU step's d_hh·W_hᵀ
                was a split-K Triton GEMM plus a separate reduction kernel; without split-K the
                reduction and the carry update can fuse into the GEMM's epilogue (one kernel
                less per step, ~32 per update), at the price of fewer CTAs per GEMM
  force_split_k1  the same request through the flag current XLA parses (split K into 1 part)
  triton_any    Triton GEMMs for any dot (``--xla_gpu_triton_gemm_any``), so XLA may fuse a
                forward GRU step's gate arithmetic into the next step's recurrent matmul
  triton_only   the same with cuBLAS never chosen by the autotuner (``--xla_gpu_cublas_fallback=false``)
Arguments after ``--`` go to ``train_throughput.py`` (default: ``--batch-sizes 256
--no-iteration --updates 200 --repeats 3``). ``--timeout`` is per variant: a fresh GPU
machine needs more than 75 s for one (env and demo store, env reset and update-scan compiles;
2026-12-16), so the default is 180 s. A variant that fails or times out is recorded with its
exit status and the tail of its output, and the others still run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from datetime import datetime, timezone
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
_GRAPH_TYPES = "FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,CONDITIONAL,WHILE"
VARIANTS = {
    "default": None,  # inherit
    "while_graphs": f"--xla_gpu_enable_command_buffer={_GRAPH_TYPES}",
    "while_graphs_min1": f"--xla_gpu_enable_command_buffer={_GRAPH_TYPES} --xla_gpu_graph_min_graph_size=1",
    "no_graphs": "--xla_gpu_enable_command_buffer=",
    # jax 0.10.2's XLA (this checkout) no longer parses --xla_gpu_enable_split_k_autotuning
    # ("Unknown flag", the process dies at start-up; checked 2026-12-22); it does parse
    # --xla_gpu_experimental_force_split_k, read here as "split K into this many parts", so 1
    # asks for no split. Both kept: the GPU image's XLA (jax 0.11.2) may know either.
    "no_split_k": "--xla_gpu_enable_split_k_autotuning=false",
    "force_split_k1": "--xla_gpu_experimental_force_split_k=1",
    # Triton GEMMs for every dot: XLA may then fuse the GRU's gate arithmetic (the producer of
    # the next step's h) into the recurrent matmul, one kernel per step instead of two.
    "triton_any": "--xla_gpu_triton_gemm_any=true",
    "triton_only": "--xla_gpu_triton_gemm_any=true --xla_gpu_cublas_fallback=false",
}
DEFAULT_BENCH_ARGS = ["--batch-sizes", "256", "--no-iteration", "--updates", "200", "--repeats", "3"]


def run_variant(name: str, bench_args: list[str], timeout: float) -> dict:
    flags = VARIANTS[name]
    env = dict(os.environ)
    if flags is not None:
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + flags).strip()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "tt.json"
        cmd = [sys.executable, str(ROOT / "experiments/bench/train_throughput.py"), *bench_args,
               "--out", str(out)]
        rec = {"variant": name, "xla_flags": env.get("XLA_FLAGS", "")}
        try:
            p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
            rec["returncode"] = p.returncode
            tail = (p.stdout + p.stderr)[-1500:]
        except subprocess.TimeoutExpired as e:
            rec["returncode"] = "timeout"
            tail = ((e.stdout or b"").decode(errors="replace") + (e.stderr or b"").decode(errors="replace"))[-1500:]
        if out.exists():  # train_throughput writes its JSON after every row
            res = json.loads(out.read_text())
            rec.update(device=res.get("device"), jax=res.get("jax"), rows=res.get("update_only", []))
        else:
            rec["rows"] = []
        if rec["returncode"] != 0:
            rec["output_tail"] = tail
    return rec


def main(argv: list[str] | None = None) -> dict:
    argv = list(sys.argv[1:] if argv is None else argv)
    bench_args = DEFAULT_BENCH_ARGS
    if "--" in argv:
        i = argv.index("--")
        argv, bench_args = argv[:i], argv[i + 1:]
    ap = argparse.ArgumentParser(prog="experiments/bench/xla_flags.py",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--timeout", type=float, default=180.0, help="seconds per variant")
    ap.add_argument("--out", default=str(ROOT / "experiments/results/train_throughput_xla.json"))
    args = ap.parse_args(argv)
    results = {"date": datetime.now(timezone.utc).isoformat(), "command": " ".join(sys.argv),
               "bench_args": bench_args, "variants": []}
    for name in args.variants:
        rec = run_variant(name, bench_args, args.timeout)
        results["variants"].append(rec)
        best = max((r["updates_per_s"] for r in rec["rows"]), default=None)
        print(f"{name}: rc={rec['returncode']} rows={len(rec['rows'])} best updates/s={best}", flush=True)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(results, indent=2))
    print("wrote", args.out)
    return results


if __name__ == "__main__":
    main()
