"""The update-rate benchmark scripts on CPU with tiny networks: train_throughput.py writes its
rows with the kernel count of the update (hlo_stats) and the XLA flags it ran under;
xla_flags.py runs each flag variant in its own process, records the flags each row ran with,
and keeps going past a variant that times out."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["--small", "--task", "probe_countdown", "--preset", "smoke", "--batch-sizes", "16",
         "--no-iteration", "--updates", "10", "--repeats", "2"]


def test_xla_flag_variants_each_in_their_own_process(tmp_path):
    out = tmp_path / "xla.json"
    cmd = [sys.executable, str(ROOT / "experiments/bench/xla_flags.py"), "--variants", "default",
           "no_graphs", "--timeout", "300", "--out", str(out), "--", *SMALL]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=900,
                       env={**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": ""})
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    res = json.loads(out.read_text())
    assert [v["variant"] for v in res["variants"]] == ["default", "no_graphs"]
    for v in res["variants"]:
        assert v["returncode"] == 0 and len(v["rows"]) == 1
        row = v["rows"][0]
        assert row["batch_size"] == 16 and row["updates_per_s"] > 0
        assert row["kernels_per_update"] > 10  # an update is many kernels, counted from its HLO
        assert abs(row["us_per_kernel"] - 1e3 * row["ms_per_update"] / row["kernels_per_update"]) < 1e-6
    assert res["variants"][0]["xla_flags"] == ""
    assert res["variants"][1]["xla_flags"] == "--xla_gpu_enable_command_buffer="


def test_xla_flag_variant_that_times_out_is_recorded(tmp_path):
    out = tmp_path / "xla.json"
    cmd = [sys.executable, str(ROOT / "experiments/bench/xla_flags.py"), "--variants", "default",
           "--timeout", "2", "--out", str(out), "--", *SMALL]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300,
                       env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    (v,) = json.loads(out.read_text())["variants"]
    assert v["returncode"] == "timeout" and v["rows"] == [] and "output_tail" in v
