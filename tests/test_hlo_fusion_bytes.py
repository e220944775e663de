"""experiments/bench/hlo_fusion_bytes.py: a fusion's operand and output bytes, on a hand-written
module whose sizes are known."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.bench.hlo_fusion_bytes import fusion_bytes, shape_bytes  # noqa: E402

MODULE = """HloModule m, is_scheduled=true

%fused_stack (p0: f32[2,3], p1: bf16[2,3], p2: u16[4]) -> f32[2,2,3] {
  %p0 = f32[2,3]{1,0} parameter(0)
  %p1 = bf16[2,3]{1,0} parameter(1)
  %p2 = u16[4]{0} parameter(2)
  %c = f32[2,3]{1,0} convert(%p1)
  %a = f32[2,1,3]{2,1,0} bitcast(%p0)
  %b = f32[2,1,3]{2,1,0} bitcast(%c)
  ROOT %s = f32[2,2,3]{2,1,0} concatenate(%a, %b), dimensions={1}
}

%fused_other (q: f32[2,3]) -> f32[2,3] {
  %q = f32[2,3]{1,0} parameter(0)
  ROOT %e = f32[2,3]{1,0} exponential(%q)
}

ENTRY %main (x: f32[2,3], y: bf16[2,3], z: u16[4]) -> f32[2,2,3] {
  %x = f32[2,3]{1,0} parameter(0)
  %y = bf16[2,3]{1,0} parameter(1)
  %z = u16[4]{0} parameter(2)
  %o = f32[2,3]{1,0} fusion(%x), kind=kLoop, calls=%fused_other
  ROOT %loop_stack_fusion = f32[2,2,3]{2,1,0} fusion(%o, %y, %z), kind=kLoop, calls=%fused_stack
}
"""


def test_fusion_bytes_counts_a_known_module():
    rows = fusion_bytes(MODULE, "2,2,3")
    assert len(rows) == 1  # the [2, 3] fusion is not asked for
    r = rows[0]
    assert (r["fusion"], r["output"], r["computation"]) == ("%loop_stack_fusion", "f32[2,2,3]", "fused_stack")
    assert r["parameters"] == {"f32[2,3]": 1, "bf16[2,3]": 1, "u16[4]": 1}
    assert r["read_bytes"] == 6 * 4 + 6 * 2 + 4 * 2
    assert r["write_bytes"] == 12 * 4
    assert r["instructions"] == 7
    assert fusion_bytes(MODULE, "bf16[2,2,3]") == []  # a dtype that does not match
    assert [x["fusion"] for x in fusion_bytes(MODULE, "f32[2,3]")] == ["%o"]


def test_shape_bytes_refuses_unknown_dtypes():
    assert shape_bytes("bf16[2,512,16,1536]") == 2 * 512 * 16 * 1536 * 2
    assert shape_bytes("f32[]") == 4
    with pytest.raises(ValueError, match="expected dtype"):
        shape_bytes("c64[2]")
