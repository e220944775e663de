"""Frame stacking for pixel observations at acting time (the replay stacks by index instead).

A stack holds the last F frames of each env, oldest first; at an episode start every slot is the
first frame, as the replay's gather does. The encoder sees the frames on the channel axis.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class FrameStack:
    frames: jax.Array  # [B, F, ...] oldest first


def init(frame: jax.Array, num_frames: int) -> FrameStack:
    """frame: [B, ...] → every slot holds it."""
    return FrameStack(frames=jnp.repeat(frame[:, None], num_frames, axis=1))


def push(stack: FrameStack, frame: jax.Array, first: jax.Array) -> FrameStack:
    """Append frame [B, ...]; envs with first[B] set restart their stack from this frame."""
    rolled = jnp.concatenate([stack.frames[:, 1:], frame[:, None]], axis=1)
    fresh = jnp.repeat(frame[:, None], stack.frames.shape[1], axis=1)
    m = first.reshape(first.shape + (1,) * (rolled.ndim - 1))
    return FrameStack(frames=jnp.where(m, fresh, rolled))


def to_channels(x: jax.Array) -> jax.Array:
    """[N, F, cams, H, W, C] → [N, cams, H, W, F·C] (frames oldest first along channels)."""
    n, f, cams, h, w, c = x.shape
    return jnp.transpose(x, (0, 2, 3, 4, 1, 5)).reshape(n, cams, h, w, f * c)
