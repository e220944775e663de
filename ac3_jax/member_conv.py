"""A convolution that stays one ordinary convolution per member when it is vmapped
(``network.vmapped_convs = "loop"``; issue 5's pixel runs, 2026-12-25).

Why: ``jax.vmap`` of a convolution whose kernel is batched too (each vmapped seed of a
``--vmap-seeds`` grid has its own encoder parameters) lowers to ONE grouped convolution
(``feature_group_count`` = members in the forward and the input gradient, ``batch_group_count``
in the filter gradient). On the GPU cuDNN runs grouped convolutions through slicing and
transposing kernels: the camera-vmapped towers, the same pattern with the 3 cameras as groups,
ran the pixel update at 69.1 against 97.5 updates/s for one conv per camera (H200,
experiments/results/h200_pixel_towers_2026-12-25/). A 3-seed pixel grid vmaps its seeds the
same way, so its convolutions are grouped convolutions again.

``conv_general_dilated`` here has ``lax.conv_general_dilated``'s signature (it is handed to
``flax.linen.Conv(conv_general_dilated=...)``) and its values. Unvmapped it is that conv.
Under ``vmap`` with a batched kernel, its batching rule runs one ordinary convolution per
member and stacks the outputs. Reverse mode goes through a ``custom_vjp`` whose backward is
itself a per-member rule, since ``custom_vmap`` has no autodiff of its own. Under nested vmaps
(seeds, then the camera-vmapped towers) each level unrolls its own axis.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax
from jax.custom_batching import custom_vmap

VMAPPED_CONVS = ("grouped", "loop")


def _hashable(v):
    """Lists (Flax passes the padding as one) as tuples, so the static arguments can key a
    cache; named tuples (lax.ConvDimensionNumbers) are kept as they are."""
    if isinstance(v, list) or type(v) is tuple:
        return tuple(_hashable(u) for u in v)
    return v


def _members(fn, axis_size: int, in_batched, args):
    """fn on each member's slice (unbatched arguments shared), outputs stacked on axis 0."""
    outs = [fn(*[a[i] if b else a for a, b in zip(args, in_batched)]) for i in range(axis_size)]
    return jax.tree.map(lambda *xs: jnp.stack(xs), *outs)


@functools.lru_cache(maxsize=None)
def _member_conv(static: tuple):
    """The custom-vjp conv for one set of static conv arguments (cached, so that every call
    with the same arguments is one function: one trace, one cache entry)."""
    kw = dict(static)

    def conv(x, w):
        return lax.conv_general_dilated(x, w, **kw)

    @custom_vmap
    def fwd(x, w):
        return conv(x, w)

    @fwd.def_vmap
    def _fwd_rule(axis_size, in_batched, x, w):
        if not in_batched[1]:  # a shared kernel: JAX's own batching folds members into N
            return jax.vmap(conv, in_axes=(0, None))(x, w), True
        return _members(fwd, axis_size, in_batched, (x, w)), True

    @custom_vmap
    def bwd(x, w, g):
        return jax.vjp(conv, x, w)[1](g)

    @bwd.def_vmap
    def _bwd_rule(axis_size, in_batched, x, w, g):
        return _members(bwd, axis_size, in_batched, (x, w, g)), (True, True)

    @jax.custom_vjp
    def member_conv(x, w):
        return fwd(x, w)

    member_conv.defvjp(lambda x, w: (fwd(x, w), (x, w)), lambda res, g: bwd(*res, g))
    return member_conv


def conv_general_dilated(lhs, rhs, window_strides, padding, lhs_dilation=None, rhs_dilation=None,
                         dimension_numbers=None, feature_group_count=1, batch_group_count=1,
                         precision=None, preferred_element_type=None):
    """``lax.conv_general_dilated`` that a vmap with a batched kernel runs as one ordinary
    convolution per member instead of one grouped convolution (module docstring)."""
    static = (("window_strides", _hashable(window_strides)), ("padding", _hashable(padding)),
              ("lhs_dilation", _hashable(lhs_dilation)), ("rhs_dilation", _hashable(rhs_dilation)),
              ("dimension_numbers", _hashable(dimension_numbers)),
              ("feature_group_count", feature_group_count), ("batch_group_count", batch_group_count),
              ("precision", precision), ("preferred_element_type", preferred_element_type))
    return _member_conv(static)(lhs, rhs)

