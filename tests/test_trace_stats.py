"""experiments/bench/trace_stats.py: interval arithmetic against a NumPy raster, the per-update
read-out on hand-made kernels, and a real CPU trace of a jitted scan."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.bench import trace_stats as T


def _raster(intervals, size):
    busy = np.zeros(size, bool)
    for s, e in intervals:
        busy[s:e] = True
    return busy


@pytest.mark.parametrize("seed", range(5))
def test_union_and_gaps_match_a_raster(seed):
    rng = np.random.default_rng(seed)
    starts = rng.integers(0, 200, 40)
    iv = [(int(s), int(s + d)) for s, d in zip(starts, rng.integers(1, 12, 40))]
    busy = _raster(iv, 260)
    assert T.union_ns(iv) == busy.sum()
    # idle runs strictly between the first busy slot and the last
    lo, hi = np.flatnonzero(busy)[[0, -1]]
    runs, cur = [], 0
    for b in busy[lo:hi + 1]:
        if b and cur:
            runs.append(cur)
            cur = 0
        elif not b:
            cur += 1
    assert sorted(T.gaps_ns(iv)) == sorted(runs)
    assert T.union_ns([]) == 0 and T.gaps_ns([]) == []


HLO = """\
HloModule jit_run, entry_computation_layout={()->f32[]}

%fused_a (p: f32[4]) -> f32[4] {
  %p = f32[4]{0} parameter(0)
  ROOT %t = f32[4]{0} tanh(%p)
}

ENTRY %main () -> f32[4] {
  %gemm_fusion_dot.1 = bf16[256,1536]{1,0} fusion(%x, %w), kind=kCustom, calls=%f1, metadata={op_name="jit(run)/while/body/jvp(ChunkActor)/gru/dot_general"}
  %loop_tanh_fusion = f32[4]{0} fusion(%c), kind=kLoop, calls=%fused_a, metadata={op_name="jit(run)/while/body/jvp(ChunkActor)/gru/tanh"}
  %input_reduce_fusion.2 = f32[4]{0} fusion(%c), kind=kInput, calls=%fused_a, metadata={op_name="jit(run)/TwinCritic/ln/reduce_sum"}
  %custom-call.7 = (f32[64,64]{1,0}, s8[4]{0}) custom-call(%a, %b), custom_call_target="__cublas$gemm", metadata={op_name="jit(run)/TwinCritic/dense/dot_general"}
  ROOT %copy.3 = f32[4]{0} copy(%c)
}
"""


def test_hlo_index_scopes_and_kinds():
    idx = T.hlo_index(HLO, depth=2)
    assert idx["gemm_fusion_dot.1"] == ("jvp(ChunkActor)/gru", "gemm")
    assert idx["loop_tanh_fusion"] == ("jvp(ChunkActor)/gru", "loop")
    assert idx["input_reduce_fusion.2"] == ("TwinCritic/ln", "input")
    assert idx["custom-call.7"] == ("TwinCritic/dense", "gemm")
    assert idx["copy.3"] == ("?", "copy")
    assert T.hlo_index(HLO, depth=1)["gemm_fusion_dot.1"][0] == "jvp(ChunkActor)"


def _ev(line, op, start, dur):
    return {"line": line, "name": op, "hlo_op": op, "hlo_module": "jit_run",
            "start_ns": float(start), "dur_ns": float(dur)}


def test_summarise_per_update_numbers():
    # two updates; stream B's kernel overlaps stream A's second one by 500 ns
    ev = [_ev("A", "gemm_fusion_dot.1", 0, 1000), _ev("A", "loop_tanh_fusion", 3000, 2000),
          _ev("B", "custom-call.7", 4500, 1000), _ev("A", "copy.3", 9000, 1000),
          _ev("A", "unknown.9", 12000, 4000)]
    s = T.summarise(ev, 2, HLO)
    assert s["kernels_per_update"] == 2.5
    assert s["span_us"] == pytest.approx(16.0 / 2)
    assert s["kernel_us"] == pytest.approx(9.0 / 2)
    busy = 1000 + 2500 + 1000 + 4000  # [3000, 5500) is one stretch
    assert s["busy_us"] == pytest.approx(busy / 2e3)
    assert s["idle_us"] == pytest.approx((16000 - busy) / 2e3)
    assert s["gaps_per_update"] == 1.5  # 1000→3000, 5500→9000, 10000→12000: three gaps / 2
    assert s["unmatched_kernels_per_update"] == 0.5
    kinds = {r["key"]: r for r in s["by_kind"]}
    assert kinds["gemm"]["kernels_per_update"] == 1.0 and kinds["gemm"]["us_per_update"] == pytest.approx(1.0)
    assert kinds["?"]["us_per_kernel"] == pytest.approx(4.0)
    scopes = {r["key"]: r for r in s["by_scope"]}
    assert scopes["jvp(ChunkActor)/gru"]["us_per_update"] == pytest.approx(1.5)
    streams = {r["key"]: r["kernels_per_update"] for r in s["by_stream"]}
    assert streams == {"A": 2.0, "B": 0.5}
    assert s["by_kind"][0]["key"] == "?"  # sorted by time, largest first
    assert s["top_ops"][1] == {"key": "loop_tanh_fusion", "kernels_per_update": 0.5, "us_per_update": 1.0,
                               "us_per_kernel": 2.0, "scope": "jvp(ChunkActor)/gru", "kind": "loop",
                               "op_name": "jit(run)/while/body/jvp(ChunkActor)/gru/tanh"}
    # inside a CUDA graph the annotation names the command buffer; the kernel name finds the op
    graph = [{**_ev("A", "command_buffer_3", 0, 1000), "name": "gemm_fusion_dot_1"},
             {**_ev("A", "command_buffer_3", 1000, 500), "name": "sm90_xmma_gemm"}]
    g = T.summarise(graph, 1, HLO)
    assert {r["key"]: r["kind"] for r in g["top_ops"]} == {"gemm_fusion_dot.1": "gemm", "command_buffer_3": "?"}
    assert [r["key"] for r in g["top_kernels"]] == ["gemm_fusion_dot_1", "sm90_xmma_gemm"]
    assert g["unmatched_kernels_per_update"] == 1.0
    assert T.summarise([], 3) == {"kernels": 0}


def test_profile_call_reads_a_cpu_trace(tmp_path):
    def run(x, w):
        def body(h, _):
            return jnp.tanh(h @ w) + 0.5 * h, ()
        return jax.lax.scan(body, x, None, length=8)[0].sum()

    x, w = jnp.ones((64, 64)), jnp.eye(64) * 0.5
    f = jax.jit(run).lower(x, w).compile()
    jax.block_until_ready(f(x, w))
    s, out = T.profile_call(f, (x, w), 8, str(tmp_path), f.as_text())
    assert float(out) == pytest.approx(float(run(x, w)), rel=1e-5)
    assert s["module"].startswith("jit_run") and s["source"] == "host"
    assert s["kernels_per_update"] > 0
    assert 0 < s["busy_us"] <= s["span_us"] + 1e-9 and s["busy_us"] <= s["kernel_us"] + 1e-9
    assert s["span_us"] <= s["wall_us_per_update"]
    assert s["unmatched_kernels_per_update"] < s["kernels_per_update"]


class _Obj:
    def __init__(self, **kw):
        self.__dict__.update(kw)


def test_kernel_events_read_a_gpu_plane():
    """The shape of a GPU trace: kernels on stream lines of a device plane, named by their HLO
    instruction through the CUPTI annotation (or an hlo_op stat), derived lines skipped."""
    ann = "XlaModule:#hlo_module=jit_run,program_id=7#::Thunk:#hlo_op=gemm_fusion_dot.1#"
    ev = lambda name, s, d, stats: _Obj(name=name, start_ns=s, duration_ns=d, stats=stats)
    gpu = _Obj(name="/device:GPU:0", lines=[
        _Obj(name="Stream #14(Compute)", events=[
            ev("gemm_fusion_dot_1", 100, 50, [("annotation", ann), ("correlation_id", 3)]),
            ev("loop_tanh_fusion", 160, 20, [("hlo_op", "loop_tanh_fusion"), ("hlo_module", "jit_run")]),
            ev("cutlass_kernel", 200, 30, []),
            ev("zero", 240, 0, [("annotation", ann)])]),
        _Obj(name="XLA Ops", events=[ev("gemm_fusion_dot.1", 100, 50, [("hlo_op", "x")])])])
    host = _Obj(name="/host:CPU", lines=[_Obj(name="python", events=[ev("cuLaunchKernel", 90, 4, [])])])
    pd = _Obj(planes=[host, gpu])
    events, source = T.kernel_events(pd)
    assert source == "device"
    assert [(e["hlo_op"], e["hlo_module"]) for e in events] == [
        ("gemm_fusion_dot.1", "jit_run"), ("loop_tanh_fusion", "jit_run"), ("cutlass_kernel", "")]
    assert events[0]["line"] == "/device:GPU:0/Stream #14(Compute)"
    assert [e["hlo_op"] for e in T.kernel_events(pd, module="jit_run")[0]] == [
        "gemm_fusion_dot.1", "loop_tanh_fusion"]
    assert T.host_launches(pd) == {"cuLaunchKernel": {"calls": 1, "total_us": 0.004, "us_per_call": 0.004}}


def test_profile_report_tables():
    from experiments.bench.profile_report import report

    ev = [_ev("A", "gemm_fusion_dot.1", 0, 1000), _ev("A", "loop_tanh_fusion", 3000, 2000)]
    prof = T.summarise(ev, 1, HLO)
    prof.update(source="device", module="jit_run", wall_us_per_update=6.0, host_launches={})
    row = {"batch_size": 256, "dtype": "bfloat16", "options": {}, "ms_per_update": 0.006,
           "updates_per_s": 1e3 / 0.006, "kernels_per_update": 2, "profile": prof}
    text = report({"device": "X", "jax": "0", "date": "d", "update_only": [row, {**row, "profile": {"error": "no CUPTI"}}]})
    assert "| `gemm` | 1.0 | 1.0 | 1.00 |" in text and "| `loop` | 1.0 | 2.0 | 2.00 |" in text
    assert "idle between kernels 2 µs (40.0 % of the span 5 µs)" in text
    assert "no profile: no CUPTI" in text
    assert "| `loop_tanh_fusion` | 1.0 | 2.0 | loop | `jit(run)/while/body/jvp(ChunkActor)/gru/tanh` |" in text


def test_profile_call_keeps_the_output_when_the_trace_cannot_be_read(tmp_path, monkeypatch):
    f = jax.jit(lambda x: x * 2.0)
    x = jnp.arange(3.0)
    jax.block_until_ready(f(x))
    monkeypatch.setattr(T, "_read", lambda *a, **k: (_ for _ in ()).throw(RuntimeError("no CUPTI")))
    s, out = T.profile_call(f, (x,), 1, str(tmp_path))
    assert s["error"] == "RuntimeError: no CUPTI" and s["wall_us_per_update"] > 0
    np.testing.assert_array_equal(out, [0.0, 2.0, 4.0])
