"""Side GPU streams for independent parts of the fused update (``agent.side_streams``).

The batch-256 update is latency-bound: ~457 small kernels run one after the other on one
stream while most SMs idle (experiments/NOTES.md, "Trainer"). Two parts of the fused update do
not feed the chain that follows them:
  * the target twins' forward at (s', π(s') + ε) (y), needed only by the TD loss's backward,
    can run beside the joint critic forward;
  * the critic's optimiser step and the soft target update, which nothing reads until the next
    update, can run beside the actor's backward.
``on_stream`` marks such a function for XLA's stream annotation (jax's ``compute_on2`` with
``gpu_stream:N``). XLA honours it only with ``--xla_gpu_experimental_stream_annotation=true``
in ``XLA_FLAGS`` before the backend starts (``ensure_xla_flag``); without the flag it runs
inline with the same arithmetic. On the CPU the agent does not mark anything (``active``): there
the marked functions stay un-inlined calls, and the update ran at half the speed (bench --small).
"""

from __future__ import annotations

import os
from typing import Callable

import jax
from jax._src import core  # MemorySpace: compute_on2 asks where each output lives
from jax.experimental import compute_on as _compute_on

# jax 0.10 calls the function form compute_on2; later jax (0.11.2 on the GPU image) renamed it
# compute_on, with the same keyword-only compute_type and out_memory_spaces.
_compute_on2 = getattr(_compute_on, "compute_on2", None) or _compute_on.compute_on

XLA_FLAG = "--xla_gpu_experimental_stream_annotation=true"


def inline_jits(fn: Callable) -> Callable:
    """``fn`` with every jit it calls at its top level (``jnp.where``, optax's helpers, ...)
    traced inline instead of as a nested call; same outputs. On the H100 (jax 0.11.2) a nested
    jit inside an annotated region became its own annotated ``call-start`` that XLA's stream
    assignment could not place ("No ExecutionStreamId found ... only reachable through embedded
    calls"; experiments/results/update_rate_2026-12-21/)."""

    def inlined(*args):
        closed, shapes = jax.make_jaxpr(fn, return_shape=True)(*args)
        outs = _eval_inlined(closed.jaxpr, closed.consts, jax.tree.leaves(args))
        return jax.tree.unflatten(jax.tree.structure(shapes), outs)

    return inlined


def _eval_inlined(jaxpr, consts, args):
    env = {}

    def read(v):
        return v.val if isinstance(v, core.Literal) else env[v]

    for v, x in zip(jaxpr.constvars, consts):
        env[v] = x
    for v, x in zip(jaxpr.invars, args):
        env[v] = x
    for eqn in jaxpr.eqns:
        ins = [read(v) for v in eqn.invars]
        if eqn.primitive.name in ("pjit", "jit"):
            sub = eqn.params["jaxpr"]
            outs = _eval_inlined(sub.jaxpr, sub.consts, ins)
        else:
            params = eqn.primitive.get_bind_params(eqn.params)  # older jax: (subfuns, params)
            subfuns, params = params if isinstance(params, tuple) else ((), params)
            with eqn.ctx.manager:
                outs = eqn.primitive.bind(*subfuns, *ins, **params)
            if not eqn.primitive.multiple_results:
                outs = [outs]
        for v, x in zip(eqn.outvars, outs):
            env[v] = x
    return [read(v) for v in jaxpr.outvars]


def on_stream(fn: Callable, stream: int, inline: bool = True) -> Callable:
    """``fn`` (arrays in, a pytree of arrays out) annotated to run on GPU stream ``stream``
    (>= 1; 0 is the main stream). Differentiable and vmappable (compute_on2's rules).
    ``inline``: trace the jits ``fn`` calls inline first (``inline_jits``)."""
    if stream < 1:
        raise ValueError(f"stream={stream}; allowed: an integer >= 1 (0 is the main stream)")
    if inline:
        fn = inline_jits(fn)

    def wrapped(*args):
        out = jax.eval_shape(fn, *args)
        spaces = jax.tree.map(lambda _: core.MemorySpace.Device, out)
        return _compute_on2(fn, compute_type=f"gpu_stream:{stream}", out_memory_spaces=spaces)(*args)

    return wrapped


def active() -> bool:
    """Whether marking for side streams can pay: the default backend is a GPU."""
    return jax.default_backend() == "gpu"


def ensure_xla_flag_if_asked(argv) -> bool:
    """``ensure_xla_flag`` when a command line asks for ``agent.side_streams`` (any spelling:
    ``--agent.side-streams``, ``--set agent.side_streams=true``, a bench variant). The entry
    points (the trainer's CLI, ``experiments.run`` and its workers, the bench) call it first,
    before anything starts jax's backend. False: not asked for, or too late."""
    if any("side-streams" in a or "side_streams" in a for a in argv):
        return ensure_xla_flag()
    return False


def ensure_xla_flag() -> bool:
    """Add ``XLA_FLAG`` to ``XLA_FLAGS`` unless present. Returns False (and leaves the
    environment alone) when jax's backends already started, where the flag can no longer act."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_gpu_experimental_stream_annotation" in flags:
        return True
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {XLA_FLAG}".strip()
    return True
