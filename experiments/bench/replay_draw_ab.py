"""A/B of the replay draw on the update-only bench: the 0/1 tables' gather (``DrawTable.binary``,
the default) against the cumsum binary search it replaced, same draws (tests/test_replay.py),
alternating runs, each in its own process.

  python experiments/bench/replay_draw_ab.py --out experiments/results/replay_draw_cpu.json -- --small --task probe_countdown --preset smoke --batch-sizes 16 --no-iteration --updates 50 --repeats 5
"""

from __future__ import annotations

import argparse
import json
import runpy
import subprocess
import sys
import tempfile
from datetime import datetime, timezone
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def child(mode: str, bench_args: list[str]) -> None:
    sys.path.insert(0, str(ROOT))
    import ac3_jax.replay as replay

    if mode == "search":  # every table as a general-weight one: the binary search
        orig = replay.draw_table
        replay.draw_table = lambda w, binary=False: orig(w, False)
    sys.argv = ["train_throughput.py", *bench_args]
    runpy.run_path(str(ROOT / "experiments/bench/train_throughput.py"), run_name="__main__")


def main() -> None:
    argv = sys.argv[1:]
    bench_args = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser()
    ap.add_argument("--child", choices=["gather", "search"])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "experiments/results/replay_draw.json"))
    args = ap.parse_args(argv)
    if args.child:
        return child(args.child, bench_args)
    res = {"date": datetime.now(timezone.utc).isoformat(), "command": " ".join(sys.argv),
           "runs": []}
    for _ in range(args.rounds):
        for mode in ("search", "gather"):
            with tempfile.TemporaryDirectory() as tmp:
                out = Path(tmp) / "tt.json"
                subprocess.run([sys.executable, __file__, "--child", mode, "--", *bench_args,
                                "--out", str(out)], check=True, capture_output=True)
                r = json.loads(out.read_text())
            row = r["update_only"][0]
            res["device"] = r["device"]
            res["runs"].append({"draw": mode, **{k: row[k] for k in (
                "batch_size", "updates_per_s", "ms_per_update", "kernels_per_update")},
                "while_in_update": row["update_body_opcodes"].get("while", 0)})
            print(res["runs"][-1], flush=True)
    Path(args.out).write_text(json.dumps(res, indent=2))
    print("wrote", args.out)


if __name__ == "__main__":
    main()
