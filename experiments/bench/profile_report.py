"""Markdown tables from the ``profile`` of ``train_throughput.py --profile`` rows: per row the
time per update, kernels, busy and idle time, then time by kernel kind, by op_name scope and by
stream. For a results folder's README.

  python experiments/bench/profile_report.py experiments/results/<folder>/profile_256.json --top 12
"""

from __future__ import annotations

import argparse
import json


def _table(rows: list[dict], top: int, title: str) -> list[str]:
    out = [f"| {title} | kernels/update | µs/update | µs/kernel |", "|---|---:|---:|---:|"]
    for r in rows[:top]:
        out.append(f"| `{r['key']}` | {r['kernels_per_update']:.1f} | {r['us_per_update']:.1f} | "
                   f"{r['us_per_kernel']:.2f} |")
    return out


def report(results: dict, top: int = 12) -> str:
    lines = [f"Device: {results.get('device')}, jax {results.get('jax')}, {results.get('date')}", ""]
    for row in results.get("update_only", []):
        p = row.get("profile")
        name = (f"batch {row['batch_size']}, {row['dtype']}, options {row.get('options') or '{}'}"
                f", {row.get('vmapped_seeds', 1)} seed(s)")
        lines.append(f"### {name}")
        lines.append("")
        if not p or "error" in p or not p.get("kernels_per_update"):
            lines += [f"no profile: {p.get('error') if p else 'none taken'}", ""]
            continue
        lines += [
            f"- timed: {row['ms_per_update'] * 1e3:.0f} µs per update ({row['updates_per_s']:.1f} updates/s); "
            f"the traced call: {p['wall_us_per_update']:.0f} µs per update",
            f"- kernels per update: {p['kernels_per_update']:.1f} traced ({row.get('kernels_per_update')} in the HLO body)",
            f"- some stream busy: {p['busy_us']:.0f} µs; summed kernel time {p['kernel_us']:.0f} µs; "
            f"idle between kernels {p['idle_us']:.0f} µs ({100 * p['idle_fraction']:.1f} % of the span {p['span_us']:.0f} µs)",
            f"- kernel µs quantiles {json.dumps({k: round(v, 2) for k, v in p['kernel_us_quantiles'].items()})}; "
            f"gap µs quantiles {json.dumps({k: round(v, 2) for k, v in p['gap_us_quantiles'].items()})}",
            f"- source: {p['source']}, module `{p['module']}`; kernels not matched to the HLO: "
            f"{p.get('unmatched_kernels_per_update')}; host launch calls: "
            f"{json.dumps({k: v['calls'] for k, v in p.get('host_launches', {}).items()})}",
            "",
        ]
        lines += _table(p["by_kind"], top, "kind") + [""]
        lines += _table(p["by_scope"], top, "scope") + [""]
        lines += _table(p["by_stream"], top, "stream") + [""]
        lines += ["| op | kernels/update | µs/update | kind | op_name (tail) |", "|---|---:|---:|---|---|"]
        for r in p.get("top_ops", [])[:top]:
            tail = r.get("op_name", "")[-90:]
            lines.append(f"| `{r['key']}` | {r['kernels_per_update']:.1f} | {r['us_per_update']:.1f} | "
                         f"{r.get('kind', '?')} | `{tail}` |")
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("json", nargs="+")
    ap.add_argument("--top", type=int, default=12)
    a = ap.parse_args()
    for path in a.json:
        print(f"## {path}\n")
        print(report(json.load(open(path)), a.top))


if __name__ == "__main__":
    main()
