"""Where a compiled program's device time goes, read from a ``jax.profiler`` trace.

``hlo_stats`` counts the launches of the optimised HLO; this reads what ran: each kernel's start
and duration on each GPU stream, from the ``.xplane.pb`` that ``jax.profiler.trace`` writes,
through ``jax.profiler.ProfileData`` (no TensorBoard needed). ``summarise`` turns the kernels of
one program into per-update numbers: kernels, summed kernel time, the time at least one stream is
busy, the idle time between kernels, each stream's share, and the time by ``op_name`` scope of the
HLO instruction behind each kernel (``actor/gru``, ``transpose(jvp(TwinCritic))``, ...) and by the
instruction's kind (GEMM fusion, library call, elementwise loop fusion, reduction, copy, ...).

On a CPU backend there are no device planes; the XLA CPU runtime's thunks (host events that carry
an ``hlo_op`` stat) stand in for kernels, so the parsing is testable without a GPU.

  python experiments/bench/train_throughput.py --no-iteration --batch-sizes 256 \\
      --profile /tmp/prof --out experiments/results/update_profile.json
"""

from __future__ import annotations

import glob
import os
import re
from collections import defaultdict

from experiments.bench.hlo_stats import _opcode

# Lines of a device plane that hold no kernels of their own (added by some converters).
_DERIVED_LINES = ("XLA Modules", "XLA Ops", "Steps", "Launch Stats", "Source code",
                  "XLA TraceMe", "Framework Ops", "Framework Name Scope")


def latest_xspace(trace_dir: str) -> str:
    """The newest ``*.xplane.pb`` under ``trace_dir`` (``jax.profiler.trace`` makes a dated folder)."""
    files = glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True)
    if not files:
        raise FileNotFoundError(f"no *.xplane.pb under {trace_dir!r}: did the trace run?")
    return max(files, key=os.path.getmtime)


_ANN_OP = re.compile(r"hlo_op=([^,#:]+)")
_ANN_MODULE = re.compile(r"hlo_module=([^,#:]+)")


def kernel_events(pd, module: str | None = None) -> tuple[list[dict], str]:
    """Kernels of ``pd`` (a ``ProfileData``) as dicts {line, name, hlo_op, hlo_module, start_ns,
    dur_ns}, and where they came from (``"device"`` or ``"host"``). On a device plane every
    event of a stream line counts; its HLO instruction is the ``hlo_op`` stat, else the
    ``hlo_op=`` of its ``annotation`` stat (what the CUPTI collector attaches: XLA's scoped
    annotation of the thunk, ``...#hlo_module=jit_run,...#::...#hlo_op=fusion.3#``), else the
    kernel's own name. ``module``: keep only events whose ``hlo_module`` contains it."""
    out, source = [], "device"
    planes = [p for p in pd.planes if p.name.startswith("/device:")]
    if not planes:  # CPU backend: the thunks on the host's XLA threads
        planes, source = [p for p in pd.planes if p.name == "/host:CPU"], "host"
    for plane in planes:
        for line in plane.lines:
            if line.name in _DERIVED_LINES:
                continue
            for e in line.events:
                if e.duration_ns <= 0:
                    continue
                stats = {k: (v.decode(errors="replace") if isinstance(v, bytes) else v)
                         for k, v in e.stats}
                op, mod = stats.get("hlo_op"), stats.get("hlo_module")
                ann = str(stats.get("annotation", stats.get("kernel_annotation", "")))
                if op is None and ann:
                    m = _ANN_OP.findall(ann)
                    op = m[-1] if m else None  # the innermost annotation names the thunk
                if mod is None and ann:
                    m = _ANN_MODULE.search(ann)
                    mod = m.group(1) if m else None
                if op is None and source == "host":
                    continue  # host threads: only XLA's thunks are kernels
                mod = str(mod or "")
                if module is not None and module not in mod:
                    continue
                out.append({"line": f"{plane.name}/{line.name}", "name": e.name,
                            "hlo_op": str(op if op is not None else e.name), "hlo_module": mod,
                            "start_ns": float(e.start_ns), "dur_ns": float(e.duration_ns)})
    return out, source


def union_ns(intervals) -> float:
    """Length of the union of [start, end) intervals."""
    total, cur_s, cur_e = 0.0, None, None
    for s, e in sorted(intervals):
        if cur_e is None or s > cur_e:
            if cur_e is not None:
                total += cur_e - cur_s
            cur_s, cur_e = s, e
        else:
            cur_e = max(cur_e, e)
    if cur_e is not None:
        total += cur_e - cur_s
    return total


def gaps_ns(intervals) -> list[float]:
    """Idle stretches between consecutive busy stretches of the union of the intervals."""
    out, cur_e = [], None
    for s, e in sorted(intervals):
        if cur_e is not None and s > cur_e:
            out.append(s - cur_e)
        cur_e = e if cur_e is None else max(cur_e, e)
    return out


_INSTR = re.compile(r"^\s+(?:ROOT\s+)?%([\w.\-]+)\s*=\s*(.*)$")
_OP_NAME = re.compile(r'op_name="([^"]*)"')
_KIND = re.compile(r"kind=(k\w+)")
_TARGET = re.compile(r'custom_call_target="([^"]*)"')
_WRAPPER_SCOPES = ("while", "body", "cond", "checkpoint", "remat", "pjit", "closed_call", "core_call")


def hlo_index(text: str, depth: int = 2) -> dict[str, tuple[str, str]]:
    """Optimised HLO text → {instruction name: (scope, kind)}. ``scope`` is the first ``depth``
    parts of its ``op_name`` after the jit/while prefixes ("?" without metadata); ``kind`` is
    ``gemm`` (a fusion whose name or backend config names a GEMM/dot, or a BLAS custom call),
    ``custom-call:<target>``, ``loop``/``input``/``output`` (the fusion kind), or the opcode."""
    out = {}
    for line in text.splitlines():
        m = _INSTR.match(line)
        if not m:
            continue
        name, rhs = m.group(1), m.group(2)
        on = _OP_NAME.search(rhs)
        if on:
            parts = [s for s in on.group(1).split("/")
                     if not (s.startswith("jit(") and s.endswith(")")) and s not in _WRAPPER_SCOPES]
            scope = "/".join(parts[:depth]) or "(top)"
        else:
            scope = "?"
        op = _opcode(rhs)
        if op == "custom-call":
            t = _TARGET.search(rhs)
            target = t.group(1) if t else "?"
            kind = "gemm" if re.search(r"gemm|matmul|blas", target, re.I) else f"custom-call:{target}"
        elif op == "fusion":
            k = _KIND.search(rhs)
            if re.search(r"gemm|dot", name, re.I) or "triton_gemm" in rhs:
                kind = "gemm"
            else:
                kind = {"kLoop": "loop", "kInput": "input", "kOutput": "output"}.get(
                    k.group(1), k.group(1)) if k else "fusion"
        else:
            kind = op or "?"
        out[name] = (scope, kind)
    return out


def hlo_op_names(text: str, limit: int = 200) -> dict[str, str]:
    """Optimised HLO text → {instruction name: its full ``op_name`` metadata (cut at ``limit``)},
    e.g. ``jit(run)/while/body/transpose(jvp(vmap(TwinCritic)))/.../gru/input/reduce_sum``."""
    out = {}
    for line in text.splitlines():
        m = _INSTR.match(line)
        if m:
            on = _OP_NAME.search(m.group(2))
            if on:
                out[m.group(1)] = on.group(1)[-limit:]
    return out


def _quantiles(xs: list[float], qs=(0.1, 0.5, 0.9, 0.99)) -> dict:
    if not xs:
        return {}
    s = sorted(xs)
    return {f"p{int(q * 100)}": s[min(len(s) - 1, int(q * (len(s) - 1) + 0.5))] for q in qs}


def summarise(events: list[dict], n_updates: int, hlo_text: str | None = None, depth: int = 2,
              top: int = 30) -> dict:
    """Per-update read-out of the kernels of ``n_updates`` updates (all times in µs per update
    unless named otherwise). ``busy_us`` is the union over streams, ``kernel_us`` the sum (more
    than busy when streams overlap), ``idle_us`` = span − busy, the time no kernel runs between
    the first kernel's start and the last one's end."""
    if not events:
        return {"kernels": 0}
    n = float(n_updates)
    iv = [(e["start_ns"], e["start_ns"] + e["dur_ns"]) for e in events]
    span = max(b for _, b in iv) - min(a for a, _ in iv)
    busy = union_ns(iv)
    gaps = gaps_ns(iv)
    index = hlo_index(hlo_text, depth) if hlo_text else {}
    # XLA names a fusion's kernel after the instruction with "." → "_" (loop_add_fusion.3 →
    # loop_add_fusion_3): inside a CUDA graph the annotation names only the command buffer, so
    # the kernel's own name is what finds its instruction.
    by_kernel_name = {k.replace(".", "_"): k for k in index}
    op_names = hlo_op_names(hlo_text) if hlo_text else {}

    def resolve(e) -> str:
        if e["hlo_op"] in index:
            return e["hlo_op"]
        return by_kernel_name.get(e["name"], e["hlo_op"])

    by_line, by_scope, by_kind, by_op, by_name = (defaultdict(lambda: [0, 0.0]) for _ in range(5))
    resolved = [resolve(e) for e in events]
    for e, op in zip(events, resolved):
        scope, kind = index.get(op, ("?", "?"))
        for table, key in ((by_line, e["line"]), (by_scope, scope), (by_kind, kind), (by_op, op),
                           (by_name, e["name"])):
            table[key][0] += 1
            table[key][1] += e["dur_ns"]

    def rows(table, limit=None, annotate=False):
        items = sorted(table.items(), key=lambda kv: -kv[1][1])[:limit]
        out = [{"key": k, "kernels_per_update": c / n, "us_per_update": t / n / 1e3,
                "us_per_kernel": t / c / 1e3} for k, (c, t) in items]
        if annotate:  # the instruction's scope, kind and op_name, where the HLO names it
            for r in out:
                r["scope"], r["kind"] = index.get(r["key"], ("?", "?"))
                r["op_name"] = op_names.get(r["key"], "")
        return out

    durs = [e["dur_ns"] / 1e3 for e in events]
    unmatched = sum(op not in index for op in resolved) if index else None
    return {
        "updates": n_updates, "kernels_per_update": len(events) / n,
        "span_us": span / n / 1e3, "busy_us": busy / n / 1e3,
        "kernel_us": sum(e["dur_ns"] for e in events) / n / 1e3,
        "idle_us": (span - busy) / n / 1e3, "idle_fraction": (span - busy) / span if span else 0.0,
        "kernel_us_quantiles": _quantiles(durs), "gap_us_quantiles": _quantiles([g / 1e3 for g in gaps]),
        "gaps_per_update": len(gaps) / n,
        # kernels whose hlo_op names no instruction of hlo_text (scope and kind then "?")
        "unmatched_kernels_per_update": None if unmatched is None else unmatched / n,
        "by_stream": rows(by_line), "by_scope": rows(by_scope), "by_kind": rows(by_kind),
        "top_ops": rows(by_op, top, annotate=True),
        "top_kernels": rows(by_name, top),  # by the kernel's own (library or fusion) name
    }


def host_launches(pd) -> dict:
    """Host-side CUDA launch calls in the trace (``cuLaunchKernel``, ``cudaLaunchKernel``,
    ``cuGraphLaunch``, ...): count and summed duration per name. Launch calls that take as long
    as the kernels they start mean the host, not the GPU, sets the pace."""
    out = defaultdict(lambda: [0, 0.0])
    for plane in pd.planes:
        if not plane.name.startswith("/host:"):
            continue
        for line in plane.lines:
            for e in line.events:
                if re.search(r"launch", e.name, re.I) and re.search(r"cu|graph|kernel", e.name, re.I):
                    out[e.name][0] += 1
                    out[e.name][1] += e.duration_ns
    return {k: {"calls": c, "total_us": t / 1e3, "us_per_call": t / c / 1e3} for k, (c, t) in out.items()}


def profile_call(fn, args: tuple, n_updates: int, trace_dir: str, hlo_text: str | None = None,
                 depth: int = 2):
    """Run ``fn(*args)`` once under ``jax.profiler.trace(trace_dir)`` (compile and warm it first)
    and summarise the kernels of the program that ran most of them. Returns the summary with
    ``module``, ``source`` (device or host), the host launch calls and the call's wall time
    (``{"error": ...}`` and the wall time if the trace cannot be read), and ``fn``'s output
    (its donated inputs are gone)."""
    import time

    import jax

    with jax.profiler.trace(trace_dir):
        t0 = time.perf_counter()
        out = fn(*args)
        jax.block_until_ready(out)
        wall = time.perf_counter() - t0
    try:  # the call's output (its donated inputs are gone) comes back even if reading fails
        s = _read(trace_dir, n_updates, hlo_text, depth)
    except Exception as e:  # noqa: BLE001
        s = {"error": f"{type(e).__name__}: {e}"[:500]}
    s["wall_us_per_update"] = 1e6 * wall / n_updates
    return s, out


def _read(trace_dir: str, n_updates: int, hlo_text: str | None, depth: int) -> dict:
    from jax.profiler import ProfileData

    pd = ProfileData.from_file(latest_xspace(trace_dir))
    events, source = kernel_events(pd)
    modules = defaultdict(int)
    for e in events:
        modules[e["hlo_module"]] += 1
    module = max(modules, key=modules.get) if modules else None
    events = [e for e in events if e["hlo_module"] == module]
    s = summarise(events, n_updates, hlo_text, depth)
    s.update(module=module, source=source,
             other_modules={k: v for k, v in modules.items() if k != module},
             host_launches=host_launches(pd))
    return s
