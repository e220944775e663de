"""experiments/bench/hlo_stats.py: launch counts of optimised HLO, on a hand-written module
whose counts are known, and on a jitted scan compiled here (CPU)."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.bench.hlo_stats import kernel_stats, parse  # noqa: E402

MODULE = """HloModule m, is_scheduled=true

%fused_computation (p: f32[4]) -> f32[4] {
  %p = f32[4]{0} parameter(0)
  ROOT %e = f32[4]{0} exponential(%p)
}

%body (s: (s32[], f32[4])) -> (s32[], f32[4]) {
  %s = (s32[], f32[4]{0}) parameter(0)
  %i = s32[] get-tuple-element(%s), index=0
  %x = f32[4]{0} get-tuple-element(%s), index=1
  %f = f32[4]{0} fusion(%x), kind=kLoop, calls=%fused_computation
  %g = f32[4]{0} custom-call(%f), custom_call_target="__cublas$gemm"
  %h = f32[4]{0} fusion(%g), kind=kLoop, calls=%fused_computation
  ROOT %t = (s32[], f32[4]{0}) tuple(%i, %h)
}

%cond (s: (s32[], f32[4])) -> pred[] {
  %s = (s32[], f32[4]{0}) parameter(0)
  %i = s32[] get-tuple-element(%s), index=0
  %c = s32[] constant(10)
  ROOT %lt = pred[] compare(%i, %c), direction=LT
}

ENTRY %main (a: f32[4]) -> f32[4] {
  %a = f32[4]{0} parameter(0)
  %z = s32[] constant(0)
  %t = (s32[], f32[4]{0}) tuple(%z, %a)
  %w = (s32[], f32[4]{0}) while(%t), condition=%cond, body=%body
  ROOT %r = f32[4]{0} get-tuple-element(%w), index=1
}
"""


def test_counts_of_a_known_module():
    p = parse(MODULE)
    assert p["entry"] == "main" and p["while_bodies"] == ["body"]
    assert p["while_conditions"] == {"body": "cond"}
    assert dict(p["computations"]["body"]) == {"parameter": 1, "get-tuple-element": 2,
                                               "fusion": 2, "custom-call": 1, "tuple": 1}
    s = kernel_stats(MODULE)
    assert s["entry_launches"] == 1  # the while; tuple/gte/constant/parameter launch nothing
    assert s["while_bodies"] == [{"name": "body", "launches": 3, "side_launches": 0, "condition_launches": 1}]
    assert s["largest_body_opcodes"] == {"fusion": 2, "custom-call": 1}


STREAMS = MODULE.replace(
    "%g = f32[4]{0} custom-call(%f), custom_call_target=\"__cublas$gemm\"",
    "%g = f32[4]{0} call(%f), to_apply=%inline\n"
    "  %as = ((f32[4]{0}), f32[4]{0}) async-start(%f), calls=%side\n"
    "  %ad = f32[4]{0} async-done(%as)").replace("%h = f32[4]{0} fusion(%g)", "%h = f32[4]{0} fusion(%ad)") \
    .replace("%cond (s:", """%inline (q: f32[4]) -> f32[4] {
  %q = f32[4]{0} parameter(0)
  ROOT %k = f32[4]{0} custom-call(%q), custom_call_target="__cublas$gemm"
}

%side (q: f32[4]) -> f32[4] {
  %q = f32[4]{0} parameter(0)
  %k1 = f32[4]{0} custom-call(%q), custom_call_target="__cublas$gemm"
  ROOT %k2 = f32[4]{0} fusion(%k1), kind=kLoop, calls=%fused_computation
}

%cond (s:""")


def test_calls_and_async_starts_count_what_they_run():
    """A call counts its computation's launches, an async-start (a side stream) its
    computation's, reported as side launches; the wrappers themselves launch nothing."""
    s = kernel_stats(STREAMS)
    # body: 2 fusions + the call's 1 GEMM + the async computation's GEMM and fusion
    assert s["while_bodies"] == [{"name": "body", "launches": 5, "side_launches": 2, "condition_launches": 1}]
    assert s["entry_launches"] == 1


def test_scan_body_is_the_largest_while_body():
    """One scan with a 3-matmul body and one with a 1-matmul body in one program: two while
    bodies, the longer one first, each running at least its dots."""
    def f(w, x):
        def long_body(c, _):
            return jnp.tanh(jnp.sin(c @ w) @ w) @ w, None

        def short_body(c, _):
            return jnp.tanh(c @ w), None

        a, _ = jax.lax.scan(long_body, x, None, length=5)
        b, _ = jax.lax.scan(short_body, x, None, length=7)
        return a + b

    text = jax.jit(f).lower(jnp.ones((8, 8)), jnp.ones((4, 8))).compile().as_text()
    s = kernel_stats(text)
    assert len(s["while_bodies"]) == 2
    long_, short = s["while_bodies"]
    assert long_["launches"] > short["launches"] >= 1
    assert long_["launches"] >= 3  # three dependent matmuls cannot share one kernel


def test_launches_by_scope_groups_by_op_name():
    from experiments.bench.hlo_stats import launches_by_scope
    text = MODULE.replace(
        "%f = f32[4]{0} fusion(%x), kind=kLoop, calls=%fused_computation",
        '%f = f32[4]{0} fusion(%x), kind=kLoop, calls=%fused_computation, '
        'metadata={op_name="jit(run)/while/body/closed_call/jvp(ChunkActor)/gru/mul"}').replace(
        '%g = f32[4]{0} custom-call(%f), custom_call_target="__cublas$gemm"',
        '%g = f32[4]{0} custom-call(%f), custom_call_target="__cublas$gemm", '
        'metadata={op_name="jit(run)/while/body/jvp(ChunkActor)/gru/dot_general"}')
    got = launches_by_scope(text, depth=2)
    assert got == {"jvp(ChunkActor)/gru": 2, "?": 1}


def test_call_start_counts_what_it_runs_as_side_launches():
    """The H100's form of a stream-annotated call (jax 0.11.2): call-start(...), to_apply=%c
    and call-done. They launch nothing themselves; %c's launches count, as side launches, the
    same as for the async-start form above."""
    text = STREAMS.replace(
        "%as = ((f32[4]{0}), f32[4]{0}) async-start(%f), calls=%side",
        '%as = ((f32[4]{0}), f32[4]{0}) call-start(%f), to_apply=%side, '
        'frontend_attributes={_xla_stream_annotation="2",inlineable="false"}').replace(
        "%ad = f32[4]{0} async-done(%as)", "%ad = f32[4]{0} call-done(%as)")
    assert "call-start" in text and "async-start" not in text
    s = kernel_stats(text)
    assert s["while_bodies"] == [{"name": "body", "launches": 5, "side_launches": 2, "condition_launches": 1}]
    # the opcode mix stays the raw count of the body's own instructions, wrappers included
    assert s["largest_body_opcodes"] == {"fusion": 2, "call": 1, "call-start": 1, "call-done": 1}
