"""experiments/bench/ln_backward.py: every LayerNorm variant has flax's forward and gradients, and
the bench runs (CPU, toy size)."""

import json
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from experiments.bench import ln_backward as L  # noqa: E402


@pytest.mark.parametrize("name", ["custom", "custom_gemm", "rows_major"])
def test_variants_match_flax(name):
    x, scale, bias, w = L.inputs(jax.random.PRNGKey(1), 6, 4, 32)
    ref_y = L.variant("flax")(x, scale, bias).astype(np.float32)
    y = L.variant(name)(x, scale, bias).astype(np.float32)
    np.testing.assert_allclose(np.asarray(y), np.asarray(ref_y), atol=2e-2)  # bf16 output of flax
    ref = L.grads_fn("flax")(x, scale, bias, w)
    got = L.grads_fn(name)(x, scale, bias, w)
    for r, g in zip(ref, got):
        assert g.shape == r.shape and g.dtype == r.dtype
        np.testing.assert_allclose(np.asarray(g, np.float32), np.asarray(r, np.float32), rtol=2e-2, atol=2e-2)
    # the parameter gradients against NumPy: d_scale = Σ w·x̂, d_bias = Σ w over the rows, with
    # w rounded to bf16 as the cotangent is by the loss's cast of y to bf16
    x32 = np.asarray(x, np.float32)
    mean = x32.mean(-1, keepdims=True)
    xhat = (x32 - mean) / np.sqrt(x32.var(-1, keepdims=True) + L.EPS)
    wb = np.asarray(w.astype(jax.numpy.bfloat16), np.float32)
    np.testing.assert_allclose(np.asarray(got[1]), (wb * xhat).sum((2, 3)), rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(np.asarray(got[2]), wb.sum((2, 3)), rtol=1e-4, atol=1e-4)


def test_bench_runs(tmp_path):
    out = tmp_path / "ln.json"
    subprocess.run([sys.executable, "experiments/bench/ln_backward.py", "--batch", "4", "--chunk", "2",
                    "--width", "16", "--reps", "2", "--repeats", "1", "--out", str(out)],
                   cwd=ROOT, check=True, capture_output=True)
    rows = json.loads(out.read_text())["rows"]
    assert [r["variant"] for r in rows] == list(L.VARIANTS) and all(r["us_per_call"] > 0 for r in rows)
