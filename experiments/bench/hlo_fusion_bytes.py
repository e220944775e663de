"""Operand and output bytes of the fusions in an optimised HLO dump that produce a given shape
(``train_throughput.py --dump-hlo`` writes the dumps). With a profile's kernel time this gives a
fusion's achieved bandwidth, e.g. the critic backward's [2, 512, 16, 1536] stack fusion
(experiments/NOTES.md, "Trainer", 2026-12-25):

  python experiments/bench/hlo_fusion_bytes.py /tmp/hlo256/update_v0_b256_s1.hlo.txt \
      --shape 2,512,16,1536 --out fusion_bytes.json
"""

from __future__ import annotations

import argparse
import collections
import json
import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from experiments.bench.hlo_stats import _instructions  # noqa: E402

_BYTES = {"f64": 8, "f32": 4, "s32": 4, "u32": 4, "bf16": 2, "f16": 2, "u16": 2, "s16": 2,
          "s8": 1, "u8": 1, "pred": 1}


def shape_bytes(shape: str) -> int:
    """Bytes of an HLO array shape such as ``bf16[2,512,16,1536]`` (layout suffix ignored)."""
    m = re.match(r"(\w+)\[([\d,]*)\]", shape)
    if not m or m.group(1) not in _BYTES:
        raise ValueError(f"shape {shape!r}: expected dtype[dims] with dtype in {sorted(_BYTES)}")
    n = 1
    for d in filter(None, m.group(2).split(",")):
        n *= int(d)
    return n * _BYTES[m.group(1)]


def fusion_bytes(text: str, shape: str) -> list[dict]:
    """For each fusion instruction whose output is ``shape`` (``dtype[dims]`` or just ``dims``):
    its name, output shape, called computation, that computation's instruction count and
    parameters by shape, and the bytes read (all parameters) and written (the output). Lines
    are read by ``hlo_stats._instructions``."""
    dims = shape.split("[")[-1].rstrip("]")
    want = re.compile(r"\s*(?:ROOT )?(%[\w.\-]+) = (\w+\[" + re.escape(dims) + r"\])")
    params: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    sizes: collections.Counter = collections.Counter()
    found = []
    for comp, _, op, line in _instructions(text):
        if op is None:
            continue
        sizes[comp] += 1
        if op == "parameter":  # tuple-shaped ones (while bodies) are no fusion's operands
            m = re.search(r"= (\w+\[[\d,]*\])", line)
            if m:
                params[comp][m.group(1)] += 1
        elif op == "fusion":
            m = want.match(line)
            if m and ("[" not in shape or m.group(2) == shape):
                found.append((m.group(1), m.group(2), re.search(r"calls=%([\w.\-]+)", line).group(1)))
    return [{"fusion": name, "output": out, "computation": comp, "instructions": sizes[comp],
             "parameters": dict(params[comp]),
             "read_bytes": sum(shape_bytes(k) * v for k, v in params[comp].items()),
             "write_bytes": shape_bytes(out)} for name, out, comp in found]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("hlo", nargs="+", type=Path, help="optimised HLO text dumps")
    ap.add_argument("--shape", required=True, help="output shape, e.g. 2,512,16,1536 or f32[2,512,16,1536]")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    result = {str(p): fusion_bytes(p.read_text(), args.shape) for p in args.hlo}
    for path, rows in result.items():
        for r in rows:
            print(f"{path}: {r['fusion']} {r['output']} read {r['read_bytes'] / 1e6:.0f} MB, "
                  f"write {r['write_bytes'] / 1e6:.0f} MB, {len(r['parameters'])} parameter shapes")
    if args.out:
        args.out.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
