"""Environment protocol: a frozen State pytree plus pure ``reset(key)`` / ``step(state, action)``.

Every task is an :class:`Env`. Single-env functions are pure and jittable; batching lives in the
thin :class:`BatchEnv` wrapper (vmap + auto-reset + episode bookkeeping).

Conventions
-----------
* Actions given to ``step`` are normalised to [-1, 1]; ``Env.action_size`` is their length.
  Values outside [-1, 1] are clipped.
* ``State.obs`` is a dict of arrays. State mode: ``{"proprio": f32[P], "privileged": f32[O]}``.
  Pixel mode adds ``"pixels": uint8[cams, H, W, 3]`` and drops ``"privileged"``.
* ``reward`` is the sparse task reward of the transition that produced this state (1.0 on success).
* ``terminated``: success or a fail rule fired (no bootstrap). ``truncated``: the step limit was
  reached without termination (bootstrap).
* Auto-reset in :class:`BatchEnv` is *delayed by one call*: when ``state.done`` is set, the next
  ``step`` ignores its action and returns a fresh reset state. So a trainer sees every terminal
  observation exactly once as ``state.obs`` with ``state.done`` set, and replay needs no separate
  ``final_obs`` storage.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

Obs = dict[str, jax.Array]


@struct.dataclass
class State:
    """One environment's state. All leaves are arrays (batched by :class:`BatchEnv`)."""

    data: Any  # mjx.Data for MJX tasks; any pytree for pure-JAX probe envs.
    obs: Obs
    reward: jax.Array  # f32 []
    terminated: jax.Array  # bool []
    truncated: jax.Array  # bool []
    success: jax.Array  # bool [] task success on this state
    step: jax.Array  # int32 [] control steps taken in this episode
    key: jax.Array  # PRNG key owned by the env (used for auto-reset)
    info: dict[str, jax.Array] = struct.field(default_factory=dict)

    @property
    def done(self) -> jax.Array:
        return jnp.logical_or(self.terminated, self.truncated)


class Env:
    """Base class. Subclasses implement ``reset`` and ``step`` (pure, single env).

    Class-level metadata a subclass sets: ``name``, ``max_episode_steps``, ``control_hz``.
    """

    name: str = "env"
    max_episode_steps: int = 100
    control_hz: float = 50.0
    # Named sub-goals of the task, in the order an episode usually meets them. Read out by the
    # evaluator (``eval/progress/<name>``: the share of episodes whose states reached each) to
    # show where failed episodes stop; never part of the reward.
    progress_names: tuple[str, ...] = ()

    def progress(self, state: State) -> jax.Array:
        """bool [len(progress_names)]: the sub-goals that ``state`` (one env) shows reached."""
        return jnp.zeros((len(self.progress_names),), bool)

    @property
    def action_size(self) -> int:
        raise NotImplementedError

    def reset(self, key: jax.Array) -> State:
        raise NotImplementedError

    def step(self, state: State, action: jax.Array) -> State:
        raise NotImplementedError

    # ---- split observation (optional) ------------------------------------------------------
    # ``reset(key) == render_obs(reset_unrendered(key))`` and likewise for ``step``. An env with
    # an expensive observation (pixels) overrides all four so that BatchEnv, whose auto-reset
    # select evaluates both the reset and the step branch under vmap, renders once per env and
    # call (after the select) instead of once per branch. The defaults do no splitting.
    def reset_unrendered(self, key: jax.Array) -> State:
        return self.reset(key)

    def step_unrendered(self, state: State, action: jax.Array) -> State:
        return self.step(state, action)

    def render_obs(self, state: State) -> State:
        return state

    # ---- derived helpers -------------------------------------------------------------------
    def observation_spec(self) -> dict[str, jax.ShapeDtypeStruct]:
        """Shapes and dtypes of ``State.obs`` for one env (via ``jax.eval_shape``; no compute)."""
        st = jax.eval_shape(self.reset, jax.random.key(0))
        return {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in st.obs.items()}

    def finish_step(
        self,
        state: State,
        data: Any,
        obs: Obs,
        success: jax.Array,
        fail: jax.Array,
        info: dict[str, jax.Array] | None = None,
    ) -> State:
        """Common bookkeeping for ``step``: sparse reward, termination, truncation, counters."""
        success = jnp.asarray(success, bool)
        fail = jnp.logical_and(jnp.asarray(fail, bool), ~success)
        step = state.step + 1
        terminated = jnp.logical_or(success, fail)
        truncated = jnp.logical_and(step >= self.max_episode_steps, ~terminated)
        return state.replace(
            data=data,
            obs=obs,
            reward=success.astype(jnp.float32),
            terminated=terminated,
            truncated=truncated,
            success=success,
            step=step.astype(jnp.int32),
            info=state.info if info is None else info,
        )

    def initial_state(
        self, data: Any, obs: Obs, key: jax.Array, info: dict[str, jax.Array] | None = None
    ) -> State:
        f = jnp.zeros((), bool)
        return State(
            data=data,
            obs=obs,
            reward=jnp.zeros((), jnp.float32),
            terminated=f,
            truncated=f,
            success=f,
            step=jnp.zeros((), jnp.int32),
            key=key,
            info={} if info is None else info,
        )


def scale_action(action: jax.Array, low: jax.Array, high: jax.Array) -> jax.Array:
    """Map a normalised action in [-1, 1] (clipped) to [low, high] elementwise."""
    a = jnp.clip(action, -1.0, 1.0)
    return low + (a + 1.0) * 0.5 * (high - low)


def normalize_action(value: jax.Array, low: jax.Array, high: jax.Array) -> jax.Array:
    """Inverse of :func:`scale_action` (no clipping)."""
    return 2.0 * (value - low) / (high - low) - 1.0


def substep_scan(step_fn: Callable[[Any], Any], data: Any, n_substeps: int) -> Any:
    """Run ``step_fn`` ``n_substeps`` times inside one ``lax.scan`` (no Python unrolling)."""

    def body(d, _):
        return step_fn(d), None

    data, _ = jax.lax.scan(body, data, None, length=n_substeps)
    return data


@struct.dataclass
class EpisodeInfo:
    """Per-env report of the ``BatchEnv.step`` call: which episodes just finished, and how."""

    done: jax.Array  # bool [B] an episode ended on this call (state.done became True)
    length: jax.Array  # int32 [B] its length in control steps (valid where done)
    success: jax.Array  # bool [B] whether it succeeded (valid where done)


class BatchEnv:
    """vmapped env with delayed auto-reset. Pure; jit the calls (or the loop around them)."""

    def __init__(self, env: Env, num_envs: int):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.env = env
        self.num_envs = num_envs

    @property
    def action_size(self) -> int:
        return self.env.action_size

    def reset(self, key: jax.Array) -> State:
        return jax.vmap(self.env.reset)(jax.random.split(key, self.num_envs))

    def step(self, state: State, action: jax.Array) -> tuple[State, EpisodeInfo]:
        """action: f32 [B, action_size] in [-1, 1]. Envs whose ``state.done`` is set are reset
        instead of stepped (their action is ignored)."""

        def one(s: State, a: jax.Array) -> State:
            def do_reset(s):
                k_next, k_reset = jax.random.split(s.key)
                fresh = self.env.reset_unrendered(k_reset)
                return fresh.replace(key=k_next)

            s = jax.lax.cond(s.done, do_reset, lambda s: self.env.step_unrendered(s, a), s)
            return self.env.render_obs(s)  # pixels: rendered once, for the branch taken

        new = jax.vmap(one)(state, action)
        just_done = jnp.logical_and(new.done, ~state.done)
        return new, EpisodeInfo(done=just_done, length=new.step, success=new.success)
