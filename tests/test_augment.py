"""ac3_jax.augment.random_shift against a NumPy reference (edge padding + every possible crop)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ac3_jax.augment import random_shift

PAD = 2


def _all_crops(img: np.ndarray, pad: int) -> dict[tuple[int, int], np.ndarray]:
    """{(dy, dx): crop} for every top-left corner of the edge-padded image. img [..., H, W, C]."""
    h, w = img.shape[-3:-1]
    widths = [(0, 0)] * (img.ndim - 3) + [(pad, pad), (pad, pad), (0, 0)]
    p = np.pad(img, widths, mode="edge")
    return {(dy, dx): p[..., dy : dy + h, dx : dx + w, :]
            for dy in range(2 * pad + 1) for dx in range(2 * pad + 1)}


def _offset_of(out: np.ndarray, img: np.ndarray, pad: int) -> tuple[int, int] | None:
    for off, crop in _all_crops(img, pad).items():
        if np.array_equal(out, crop):
            return off
    return None


@pytest.mark.parametrize("dtype", [jnp.uint8, jnp.float32])
@pytest.mark.parametrize("shape", [(3, 8, 8, 6), (2, 3, 8, 8, 3)])
def test_shape_and_dtype(shape, dtype):
    x = (jnp.arange(np.prod(shape)) % 251).reshape(shape).astype(dtype)
    y = random_shift(jax.random.key(0), x, pad=PAD)
    assert y.shape == x.shape and y.dtype == x.dtype


def test_pad_zero_is_identity():
    x = jax.random.uniform(jax.random.key(1), (2, 8, 8, 3))
    np.testing.assert_array_equal(np.asarray(random_shift(jax.random.key(2), x, pad=0)), x)


def test_every_output_is_an_edge_padded_crop():
    """Each sample is exactly one replicate-padded crop (shift within [-pad, pad]); all channels
    share it; over many samples several different shifts occur."""
    rng = np.random.default_rng(0)
    x = rng.integers(0, 256, (16, 7, 9, 6), dtype=np.uint8)
    y = np.asarray(random_shift(jax.random.key(3), jnp.asarray(x), pad=PAD))
    offsets = [_offset_of(y[i], x[i], PAD) for i in range(len(x))]
    assert all(o is not None for o in offsets), offsets
    assert len(set(offsets)) > 3
    assert any(o != (PAD, PAD) for o in offsets)  # some sample actually moved


def test_single_bright_pixel_moves_at_most_pad():
    x = np.zeros((32, 12, 12, 1), np.float32)
    x[:, 5, 6, 0] = 1.0  # away from the border: no edge copies
    y = np.asarray(random_shift(jax.random.key(4), jnp.asarray(x), pad=PAD))
    moved = 0
    for img in y[..., 0]:
        assert img.sum() == 1.0
        r, c = np.argwhere(img == 1.0)[0]
        assert abs(r - 5) <= PAD and abs(c - 6) <= PAD
        moved += bool(r != 5 or c != 6)
    assert moved > 0


def test_replicate_padding_repeats_edges():
    """A horizontal ramp shifted right by the full pad starts with pad+1 copies of column 0."""
    ramp = np.broadcast_to(np.arange(10, dtype=np.float32)[None, :, None], (10, 10, 1))
    x = np.broadcast_to(ramp, (64, 10, 10, 1)).copy()
    y = np.asarray(random_shift(jax.random.key(5), jnp.asarray(x), pad=PAD))
    rows = y[:, 0, :, 0]
    # each row is clip(j + s, 0, 9) for one s in [-pad, pad]
    shifts = []
    for row in rows:
        ref = {s: np.clip(np.arange(10) + s, 0, 9) for s in range(-PAD, PAD + 1)}
        s = [s for s, r in ref.items() if np.array_equal(row, r)]
        assert len(s) == 1, row
        shifts.append(s[0])
    assert -PAD in shifts and PAD in shifts  # both extremes seen in 64 draws
    left = rows[shifts.index(-PAD)]
    np.testing.assert_array_equal(left[: PAD + 1], 0.0)  # the edge value repeated


def test_leading_dims_independent_or_shared():
    rng = np.random.default_rng(1)
    x = rng.integers(0, 256, (8, 3, 8, 8, 3), dtype=np.uint8)  # [N, cams, H, W, C]
    y = np.asarray(random_shift(jax.random.key(6), jnp.asarray(x), pad=PAD))
    per_cam = [[_offset_of(y[i, c], x[i, c], PAD) for c in range(3)] for i in range(8)]
    assert all(o is not None for row in per_cam for o in row)
    assert any(len(set(row)) > 1 for row in per_cam)  # cameras move independently by default
    z = np.asarray(random_shift(jax.random.key(6), jnp.asarray(x), pad=PAD, num_batch_dims=1))
    for i in range(8):
        assert _offset_of(z[i], x[i], PAD) is not None  # one shift shared by the sample's cams


def test_jit_and_key_dependence():
    x = jnp.asarray(np.random.default_rng(2).integers(0, 256, (4, 8, 8, 3), dtype=np.uint8))
    f = jax.jit(lambda k, im: random_shift(k, im, pad=PAD))
    a, b = f(jax.random.key(7), x), f(jax.random.key(8), x)
    np.testing.assert_array_equal(a, f(jax.random.key(7), x))  # deterministic given the key
    assert not np.array_equal(a, b)


@pytest.mark.parametrize("num_batch_dims", [None, 1, 0])
@pytest.mark.parametrize("dtype", [jnp.uint8, jnp.float32])
@pytest.mark.parametrize("pad", [1, 4])
def test_gather_impl_equals_pad_impl(num_batch_dims, dtype, pad):
    """``impl="gather"`` (clamped indices) returns the same pixels as edge-pad-and-crop, each
    output an edge-padded crop of its input (the NumPy reference above)."""
    x = (jax.random.uniform(jax.random.PRNGKey(1), (5, 2, 9, 7, 6)) * 255).astype(dtype)
    a = random_shift(jax.random.PRNGKey(3), x, pad, num_batch_dims)
    b = random_shift(jax.random.PRNGKey(3), x, pad, num_batch_dims, impl="gather")
    assert b.dtype == x.dtype and b.shape == x.shape
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for i in range(x.shape[0]):
        assert _offset_of(np.asarray(b[i, 1]), np.asarray(x[i, 1]), pad) is not None
    with pytest.raises(ValueError, match="augment_impl"):
        random_shift(jax.random.PRNGKey(3), x, pad, impl="roll")
