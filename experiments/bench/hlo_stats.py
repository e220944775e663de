"""Count what a compiled XLA program launches: per computation of the optimised HLO
(``jax.jit(f).lower(...).compile().as_text()``), the instructions that become device work
(fusions, library calls such as cuBLAS GEMMs, unfused dots/convolutions, copies, ...), and
which computations are the bodies of while loops. For the update scan of
``train_throughput.py`` the largest while body is one gradient update, so its count is the
number of kernels one update runs one after the other: time per update / that count is the
average cost of a kernel, which tells a latency-bound update (many kernels of a few µs) from a
FLOP-bound one.

Fused computations (``%fused_*``) and the small reducer regions that other instructions apply
are not counted on their own: they run inside the instruction that calls them. A ``call``, an
``async-start`` or a ``call-start`` (what ``agent.side_streams``' stream annotations become)
launches nothing itself; the launches of the computation it runs count where it stands, and a body's
``side_launches`` says how many of its launches sit behind an ``async-start`` (another stream).
"""

from __future__ import annotations

import re
from collections import Counter

# Instructions that launch no device work of their own.
FREE = frozenset({"parameter", "constant", "get-tuple-element", "tuple", "bitcast",
                  "after-all", "partition-id", "replica-id", "opt-barrier"})

_COMP = re.compile(r"^(ENTRY\s+)?%([\w.\-]+)\s*\(.*\)\s*->.*\{\s*$")
_INSTR = re.compile(r"^\s+(ROOT\s+)?%[\w.\-]+\s*=\s*(.*)$")
_OPCODE = re.compile(r"([a-z][a-z0-9\-]*)\(")
_BODY = re.compile(r"body=%([\w.\-]+)")
_COND = re.compile(r"condition=%([\w.\-]+)")
_CALLEE = {"call": re.compile(r"to_apply=%([\w.\-]+)"), "async-start": re.compile(r"calls=%([\w.\-]+)"),
           "call-start": re.compile(r"to_apply=%([\w.\-]+)")}
# Wrappers: a call runs its computation inline, async-start/-done bracket one on another stream;
# so do call-start/-done, the form stream-annotated calls took on the H100 (jax 0.11.2, XLA of
# 2026-12): ``call-start(...), to_apply=%c, frontend_attributes={_xla_stream_annotation="2"}``.
WRAPPERS = frozenset({"call", "async-start", "async-update", "async-done", "call-start", "call-done"})
SIDE = frozenset({"async-start", "call-start"})  # what they run is on another stream


def _opcode(rhs: str) -> str | None:
    """The opcode of an instruction's right-hand side ``TYPE opcode(operands), attrs``: the
    first ``name(`` after the (possibly tuple-shaped) type."""
    depth = 0
    for i, ch in enumerate(rhs):  # skip a tuple type "(f32[2], s32[])" first
        if ch == "(":
            depth += 1
        elif ch == ")":
            depth -= 1
        elif ch == " " and depth == 0:
            m = _OPCODE.search(rhs, i)
            return m.group(1) if m else None
    return None


def _instructions(text: str):
    """Yield (computation name, is entry, opcode or None, line) for every instruction line; a
    computation's header yields (name, is entry, None, line) first."""
    cur, is_entry = None, False
    for line in text.splitlines():
        m = _COMP.match(line)
        if m:
            cur, is_entry = m.group(2), bool(m.group(1))
            yield cur, is_entry, None, line
            continue
        if line.strip() == "}":
            cur = None
            continue
        if cur is None:
            continue
        mi = _INSTR.match(line)
        if mi:
            op = _opcode(mi.group(2))
            if op is not None:
                yield cur, is_entry, op, line


def parse(text: str) -> dict:
    """→ {"computations": {name: Counter(opcode)}, "entry": name, "while_bodies": [names],
    "while_conditions": {body name: condition name}}."""
    comps: dict[str, Counter] = {}
    calls: dict[str, list[tuple[str, str]]] = {}
    entry, bodies, conds = None, [], {}
    for cur, is_entry, op, line in _instructions(text):
        if op is None:  # computation header
            comps[cur] = Counter()
            if is_entry:
                entry = cur
            continue
        comps[cur][op] += 1
        if op in _CALLEE:
            m = _CALLEE[op].search(line)
            if m:
                calls.setdefault(cur, []).append((op, m.group(1)))
        if op == "while":
            b, c = _BODY.search(line), _COND.search(line)
            if b:
                bodies.append(b.group(1))
                if c:
                    conds[b.group(1)] = c.group(1)
    return {"computations": comps, "entry": entry, "while_bodies": bodies,
            "while_conditions": conds, "calls": calls}


def _launches(c: Counter) -> int:
    return sum(n for op, n in c.items() if op not in FREE and op not in WRAPPERS)


def _total(p: dict, name: str, side: bool = False) -> int:
    """Launches of computation ``name`` with those of the computations its calls and
    async-starts run (HLO has no recursion); ``side``: only those behind an async-start."""
    own = 0 if side else _launches(p["computations"].get(name, Counter()))
    for op, callee in p["calls"].get(name, ()):
        own += _total(p, callee, side and op not in SIDE)
    return own


def kernel_stats(text: str) -> dict:
    """Launch counts of the entry computation and of each while body (largest first; its
    condition, run once per trip too, apart), with the opcode mix of the largest body.
    Computations that other instructions run inside themselves (fused computations, reducer
    regions) are not listed."""
    p = parse(text)
    comps = p["computations"]
    bodies = sorted(set(p["while_bodies"]), key=lambda b: -_total(p, b))
    conds = p["while_conditions"]
    out = {"entry_launches": _total(p, p["entry"]) if p["entry"] else 0,
           "while_bodies": [{"name": b, "launches": _total(p, b), "side_launches": _total(p, b, side=True),
                             "condition_launches": _total(p, conds[b]) if b in conds else 0}
                            for b in bodies]}
    if bodies:
        mix = comps.get(bodies[0], Counter())
        out["largest_body_opcodes"] = dict(sorted(((k, v) for k, v in mix.items() if k not in FREE),
                                                  key=lambda kv: -kv[1]))
    return out


_OP_NAME = re.compile(r'op_name="([^"]+)"')
_WRAPPER_SCOPES = ("while", "body", "closed_call", "eval_jaxpr")  # say nothing about the model


def launches_by_scope(text: str, depth: int = 3, body: str | None = None) -> Counter:
    """Launches of one while body (default: the largest) grouped by the first ``depth`` parts
    of their ``op_name`` metadata after the jit/while prefixes (e.g.
    ``transpose(jvp(ChunkActor))/gru``); "?" for instructions XLA made without metadata (most
    copies). Tells which part of the update the kernels belong to."""
    p = parse(text)
    comps = p["computations"]
    if body is None:
        body = max(p["while_bodies"], key=lambda b: _launches(comps.get(b, Counter())))
    out = Counter()
    for cur, _, op, line in _instructions(text):
        if cur != body or op is None or op in FREE:
            continue
        on = _OP_NAME.search(line)
        if not on:
            out["?"] += 1
            continue
        parts = [s for s in on.group(1).split("/")
                 if not (s.startswith("jit(") and s.endswith(")")) and s not in _WRAPPER_SCOPES]
        out["/".join(parts[:depth]) or "(top)"] += 1
    return out


if __name__ == "__main__":
    import argparse
    import json

    ap = argparse.ArgumentParser(description="Launch counts of an optimised HLO text dump "
                                             "(train_throughput.py --dump-hlo).")
    ap.add_argument("hlo")
    ap.add_argument("--depth", type=int, default=2)
    ap.add_argument("--top", type=int, default=40)
    a = ap.parse_args()
    txt = open(a.hlo).read()
    st = kernel_stats(txt)
    print(json.dumps({k: v for k, v in st.items() if k != "while_bodies"}, indent=1))
    print("largest while body:", st["while_bodies"][0] if st["while_bodies"] else None)
    for k, v in launches_by_scope(txt, a.depth).most_common(a.top):
        print(f"{v:6d}  {k}")
