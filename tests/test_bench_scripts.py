"""The update-rate benchmark scripts on CPU with tiny networks: train_throughput.py writes its
rows with the kernel count of the update (hlo_stats) and the XLA flags it ran under;
xla_flags.py runs each flag variant in its own process, records the flags each row ran with,
and keeps going past a variant that times out."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["--small", "--task", "probe_countdown", "--preset", "smoke", "--batch-sizes", "16",
         "--no-iteration", "--updates", "10", "--repeats", "2"]


def test_xla_flag_variants_each_in_their_own_process(tmp_path):
    out = tmp_path / "xla.json"
    cmd = [sys.executable, str(ROOT / "experiments/bench/xla_flags.py"), "--variants", "default",
           "no_graphs", "--timeout", "300", "--out", str(out), "--", *SMALL]
    base = os.environ.get("XLA_FLAGS", "")  # the suite's (tests/conftest.py), kept by every variant
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=900,
                       env={**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": base})
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    res = json.loads(out.read_text())
    assert [v["variant"] for v in res["variants"]] == ["default", "no_graphs"]
    for v in res["variants"]:
        assert v["returncode"] == 0 and len(v["rows"]) == 1
        row = v["rows"][0]
        assert row["batch_size"] == 16 and row["updates_per_s"] > 0
        assert row["kernels_per_update"] > 10  # an update is many kernels, counted from its HLO
        assert abs(row["us_per_kernel"] - 1e3 * row["ms_per_update"] / row["kernels_per_update"]) < 1e-6
    assert res["variants"][0]["xla_flags"] == base
    assert res["variants"][1]["xla_flags"] == f"{base} --xla_gpu_enable_command_buffer=".strip()


def test_xla_flag_variant_that_times_out_is_recorded(tmp_path):
    out = tmp_path / "xla.json"
    cmd = [sys.executable, str(ROOT / "experiments/bench/xla_flags.py"), "--variants", "default",
           "--timeout", "2", "--out", str(out), "--", *SMALL]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300,
                       env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    (v,) = json.loads(out.read_text())["variants"]
    assert v["returncode"] == "timeout" and v["rows"] == [] and "output_tail" in v


def test_update_variants_with_speed_options(tmp_path):
    """``--variants DTYPE:ORDER:FIELD=VALUE,...`` times the update with the speed options, and the
    row says which, and the options reach the compiled update (its launch count changes)."""
    out = tmp_path / "tt.json"
    cmd = [sys.executable, str(ROOT / "experiments/bench/train_throughput.py"), *SMALL,
           "--variants", "float32:fused:network.gru_impl=autodiff",
           "float32:fused:network.gru_impl=custom,agent.flat_optimizer=true,agent.target_in_joint_pass=true",
           "--out", str(out)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=900,
                       env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    base, opt = json.loads(out.read_text())["update_only"]
    assert base["options"] == {"network.gru_impl": "autodiff"} and base["gru_impl"] == "autodiff"
    assert opt["options"] == {"network.gru_impl": "custom", "agent.flat_optimizer": True,
                              "agent.target_in_joint_pass": True} and opt["flat_optimizer"]
    assert opt["kernels_per_update"] != base["kernels_per_update"]
    bad = subprocess.run(cmd[:-5] + ["--variants", "float32:fused:network.gru_impl"], capture_output=True,
                         text=True, timeout=300, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert bad.returncode != 0 and "allowed" in bad.stderr


def test_update_breakdown_times_each_piece(tmp_path):
    out = tmp_path / "ub.json"
    cmd = [sys.executable, str(ROOT / "experiments/bench/update_breakdown.py"), "--small",
           "--batch-size", "8", "--reps", "3", "--repeats", "1", "--pieces", "actor_fwd", "agent_update",
           "--out", str(out)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=600,
                       env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    rows = json.loads(out.read_text())["rows"]
    assert [r["piece"] for r in rows] == ["actor_fwd", "agent_update"]
    fwd, upd = rows
    assert fwd["ms"] > 0 and upd["kernels"] > fwd["kernels"] > 5  # the update contains the forward


def test_update_breakdown_pixels_and_view_tower_option(tmp_path):
    out = tmp_path / "ubp.json"
    cmd = [sys.executable, str(ROOT / "experiments/bench/update_breakdown.py"), "--small", "--obs", "pixels",
           "--image-size", "16", "--batch-size", "4", "--reps", "2", "--repeats", "1",
           "--pieces", "encoder_fwd", "random_shift",
           "--variants", "bfloat16:fused:network.view_towers=vmap", "--out", str(out)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=600,
                       env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    res = json.loads(out.read_text())
    assert res["obs"] == "pixels"
    rows = res["rows"]
    # one variant, the towers that are not the default (test_networks compares the two forms)
    assert [(r["variant"].split(":")[-1], r["piece"]) for r in rows] == [
        ("network.view_towers=vmap", "encoder_fwd"), ("network.view_towers=vmap", "random_shift")]
    assert all(r["ms"] > 0 and r["kernels"] > 0 for r in rows)


def test_pallas_tile_variant_options_parse_and_are_refused_without_pallas():
    sys.path.insert(0, str(ROOT))
    from experiments.bench.train_throughput import parse_variant

    dtype, fused, extra = parse_variant("bfloat16:fused:network.gru_impl=pallas,pallas.rows=16,pallas.warps=8")
    assert (dtype, fused) == ("bfloat16", True)
    assert extra["network"] == {"gru_impl": "pallas"} and extra["pallas"] == {"ROW_BLOCK": 16, "NUM_WARPS": 8}
    assert parse_variant("float32:fused")[2]["pallas"] == {}
    with pytest.raises(SystemExit, match="Pallas tile without network.gru_impl=pallas"):
        parse_variant("bfloat16:fused:pallas.cols=32")
    with pytest.raises(SystemExit, match=r"pallas.rows='48'.*allowed: 16, 32, 64"):
        parse_variant("bfloat16:fused:network.gru_impl=pallas,pallas.rows=48")


def test_conv_padding_and_channel_pad_variants_parse_and_bad_values_are_refused():
    sys.path.insert(0, str(ROOT))
    from experiments.bench.train_throughput import parse_variant

    _, _, extra = parse_variant("bfloat16:fused:network.encoder_sharing=joint,network.conv_padding=symmetric")
    assert extra["network"] == {"encoder_sharing": "joint", "conv_padding": "symmetric"}
    with pytest.raises(SystemExit, match=r"network.conv_padding='valid'.*allowed: same, symmetric"):
        parse_variant("bfloat16:fused:network.conv_padding=valid")
    assert parse_variant("bfloat16:fused:network.pad_input_channels=16")[2]["network"] == {"pad_input_channels": 16}
    with pytest.raises(SystemExit, match=r"network.pad_input_channels='12'.*allowed: 0, 8, 16"):
        parse_variant("bfloat16:fused:network.pad_input_channels=12")
    assert parse_variant("bfloat16:fused:network.vmapped_convs=loop")[2]["network"] == {"vmapped_convs": "loop"}
    with pytest.raises(SystemExit, match=r"network.vmapped_convs='seed'.*allowed: grouped, loop"):
        parse_variant("bfloat16:fused:network.vmapped_convs=seed")


def test_side_streams_variant_parses():
    sys.path.insert(0, str(ROOT))
    from experiments.bench.train_throughput import parse_variant

    assert parse_variant("bfloat16:fused:agent.side_streams=true")[2]["agent"] == {"side_streams": True}
    with pytest.raises(SystemExit, match=r"agent.side_streams='on'.*allowed: true, false"):
        parse_variant("bfloat16:fused:agent.side_streams=on")


def test_train_group_variants_keep_their_types():
    sys.path.insert(0, str(ROOT))
    from experiments.bench.train_throughput import parse_variant

    extra = parse_variant("bfloat16:fused:train.augment_impl=gather,train.presample_block=25")[2]
    assert extra["train"] == {"augment_impl": "gather", "presample_block": 25}
    with pytest.raises(SystemExit, match=r"train.augment_impl='roll'.*allowed: pad, gather"):
        parse_variant("bfloat16:fused:train.augment_impl=roll")


def test_no_update_only_with_no_iteration_is_refused():
    """``--no-update-only`` skips the rows and ``--no-iteration`` the iteration: both at once
    would time nothing, and the script says so instead of writing an empty result."""
    cmd = [sys.executable, str(ROOT / "experiments/bench/train_throughput.py"), *SMALL, "--no-update-only"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300,
                       env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert p.returncode == 2 and "--no-update-only" in p.stderr and "nothing to time" in p.stderr
