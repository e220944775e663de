"""Host-side metric writers: JSONL (every row), CSV per prefix (train/, eval/, q/), TensorBoard."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np


def to_python(metrics: dict[str, Any]) -> dict[str, float]:
    out = {}
    for k, v in metrics.items():
        v = np.asarray(v)
        out[k] = float(v) if v.size == 1 else float(v.mean())
    return out


class MetricsWriter:
    """Appends to ``metrics.jsonl`` and ``<prefix>.csv`` and writes TensorBoard events in
    ``run_dir/tb``. Safe to reopen on resume (files are appended)."""

    def __init__(self, run_dir: Path, tensorboard: bool = True):
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._jsonl = open(self.run_dir / "metrics.jsonl", "a")
        self._csv: dict[str, tuple[Any, csv.DictWriter]] = {}
        self._tb = None
        if tensorboard:
            try:
                from tensorboardX import SummaryWriter

                self._tb = SummaryWriter(str(self.run_dir / "tb"))
            except ImportError:  # optional at run time
                self._tb = None

    def write(self, step: int, metrics: dict[str, Any], prefix: str) -> None:
        row = {"step": int(step), **{k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                                      for k, v in to_python(metrics).items()}}
        self._jsonl.write(json.dumps({"kind": prefix, **row}) + "\n")
        self._jsonl.flush()
        path = self.run_dir / f"{prefix}.csv"
        if prefix not in self._csv:
            fields = list(row)
            exists = path.exists() and path.stat().st_size > 0
            if exists:
                with open(path) as f:
                    header = next(csv.reader(f), fields)
                fields = header
            fh = open(path, "a", newline="")
            w = csv.DictWriter(fh, fieldnames=fields, extrasaction="ignore")
            if not exists:
                w.writeheader()
            self._csv[prefix] = (fh, w)
        fh, w = self._csv[prefix]
        w.writerow(row)
        fh.flush()
        if self._tb is not None:
            for k, v in row.items():
                if k != "step" and v is not None:
                    self._tb.add_scalar(k, v, step)
            self._tb.flush()

    def close(self) -> None:
        self._jsonl.close()
        for fh, _ in self._csv.values():
            fh.close()
        if self._tb is not None:
            self._tb.close()


def truncate_after(run_dir: Path, step: int) -> None:
    """Drop rows logged after ``step`` from metrics.jsonl and the CSVs (on resume from the
    checkpoint at ``step``, those rows are produced again). TensorBoard events are left as
    they are (TensorBoard shows the later write of a step)."""
    run_dir = Path(run_dir)
    path = run_dir / "metrics.jsonl"
    if path.exists():
        keep = [l for l in path.read_text().splitlines() if l.strip() and json.loads(l)["step"] <= step]
        path.write_text("".join(l + "\n" for l in keep))
    for p in run_dir.glob("*.csv"):
        with open(p, newline="") as f:
            rows = list(csv.reader(f))
        if not rows:
            continue
        header, body = rows[0], rows[1:]
        i = header.index("step") if "step" in header else None
        body = [r for r in body if i is None or int(float(r[i])) <= step]
        with open(p, "w", newline="") as f:
            csv.writer(f).writerows([header] + body)


def read_jsonl(path: Path, kind: str | None = None) -> list[dict]:
    rows = [json.loads(l) for l in Path(path).read_text().splitlines() if l.strip()]
    return [r for r in rows if kind is None or r.get("kind") == kind]
