import jax.numpy as jnp
import numpy as np

from ac3_jax import framestack


def test_push_and_reset_against_python_reference():
    B, F = 2, 3
    frames = np.arange(6 * B).reshape(6, B, 1).astype(np.float32)  # frame t of env b = value
    first = np.zeros((6, B), bool)
    first[0] = True
    first[3, 1] = True  # env 1 starts a new episode at t = 3
    st = framestack.init(jnp.asarray(frames[0]), F)
    ref = [[frames[0, b]] * F for b in range(B)]
    for t in range(6):
        st = framestack.push(st, jnp.asarray(frames[t]), jnp.asarray(first[t]))
        for b in range(B):
            ref[b] = [frames[t, b]] * F if first[t, b] else ref[b][1:] + [frames[t, b]]
        np.testing.assert_array_equal(np.asarray(st.frames), np.asarray(ref))


def test_to_channels_orders_frames_oldest_first():
    x = jnp.arange(2 * 3 * 1 * 2 * 2 * 3).reshape(2, 3, 1, 2, 2, 3)  # [N, F, cams, H, W, C]
    y = framestack.to_channels(x)
    assert y.shape == (2, 1, 2, 2, 9)
    np.testing.assert_array_equal(y[1, 0, 1, 0, 3:6], x[1, 1, 0, 1, 0])
