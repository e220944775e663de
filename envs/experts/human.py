"""Human-like demos: a wrapper that makes any scripted expert move like a tele-operator.

BiGym's demos are human tele-operation: noisy, hesitant, at varying speed. Our scripted experts
are smooth and punctual, so chunk-wise BC on them is easier than on BiGym's. ``HumanLike`` wraps
an expert (protocol of ``envs.experts.common``: pure ``init(key, state)`` / ``act(carry, state)``)
and adds, per episode:

* **varied speed**: the wrapper keeps its own clock and shows the inner expert
  ``state.step = floor(clock)``; the clock advances by a per-seed factor drawn uniformly from
  ``speed`` each control step, so the whole plan runs slower or faster;
* **hesitation**: after each step in which the clock advanced, a pause begins with probability
  ``pause_prob``; it lasts an integer number of steps drawn uniformly from ``pause_len``
  (inclusive), during which the clock stands still (the expert keeps asking for the same
  targets, so the robot settles where it is);
* **jitter**: AR(1) noise ``n_{t+1} = jitter_corr * n_t + sqrt(1 - jitter_corr**2) * jitter * e``
  (stationary std ``jitter``, lag-1 autocorrelation ``jitter_corr``; the first value is drawn
  from the stationary law) added to the continuous action dims 0-13 (base deltas, arm joint
  targets), never to the grips 14, 15; the result is clipped to [-1, 1].

Time: both experts read time only from ``state.step`` (``t = state.step + 1`` in their ``act``);
their other inputs are the real state (``data.qpos``, ``data.ctrl``, the privileged vector) and
their carry (plan + IK warm start), which are not time-like. The base action is a delta computed
from the *actual* base target ``data.ctrl`` each step, so base jitter does not accumulate; arm
targets are absolute, so arm jitter does not accumulate either.

The inner expert's ``init`` gets the episode key unchanged (the plan of seed s is the scripted
plan of seed s); the wrapper's own randomness comes from ``fold_in(key, _SALT)`` and is split
each step inside the carry, so everything is deterministic given the key, jittable and
vmappable. With ``speed=(1, 1)``, ``pause_prob=0`` and ``jitter=0`` the actions are exactly the
inner expert's.

Not done here (expert- or task-specific): regrasps, other approach strategies, wider reset
randomisation.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp

# The preset used by ``make_expert(env, human={})`` (every field may be overridden). See
# envs/README_envs.md ("Human-like demos") for the reasoning and the measured success rates.
HUMAN_PRESET: dict[str, Any] = {
    "speed": (0.7, 1.2),
    "pause_prob": 0.01,
    "pause_len": (3, 12),
    "jitter": 0.0075,
    "jitter_corr": 0.9,
}
HUMAN_FIELDS = tuple(HUMAN_PRESET)
NUM_CONTINUOUS = 14  # action dims 0-13: base deltas and arm joint targets; 14, 15 are the grips
_SALT = 0x68756D  # "hum": separates the wrapper's key stream from the inner expert's


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(float(x))


def _pair(name: str, value: Any, allowed: str, integer: bool = False) -> tuple:
    ok = isinstance(value, (tuple, list)) and len(value) == 2 and all(_is_number(v) for v in value)
    if ok and integer:
        ok = all(float(v).is_integer() for v in value)
    if not ok:
        raise ValueError(f"human option {name!r} must be a pair (lo, hi) of {allowed}, got {value!r}")
    lo, hi = (int(v) for v in value) if integer else (float(v) for v in value)
    return lo, hi


def resolve_human_options(options: dict[str, Any] | None = None) -> dict[str, Any]:
    """``HUMAN_PRESET`` updated with ``options``, validated. Raises ValueError naming the field
    and the allowed values for an unknown field or a bad value."""
    options = {} if options is None else options
    if not isinstance(options, dict):
        raise ValueError(f"human options must be a dict with fields {list(HUMAN_FIELDS)}, got {options!r}")
    unknown = sorted(set(options) - set(HUMAN_FIELDS))
    if unknown:
        raise ValueError(f"unknown human option(s) {unknown}; allowed: {list(HUMAN_FIELDS)}")
    o = {**HUMAN_PRESET, **options}

    lo, hi = _pair("speed", o["speed"], "finite numbers with 0 < lo <= hi")
    if not 0.0 < lo <= hi:
        raise ValueError(f"human option 'speed' must satisfy 0 < lo <= hi, got {o['speed']!r}")
    speed = (lo, hi)

    p = o["pause_prob"]
    if not _is_number(p) or not 0.0 <= float(p) <= 1.0:
        raise ValueError(f"human option 'pause_prob' must be a probability in [0, 1], got {p!r}")

    lo, hi = _pair("pause_len", o["pause_len"], "integers with 1 <= lo <= hi", integer=True)
    if not 1 <= lo <= hi:
        raise ValueError(f"human option 'pause_len' must satisfy 1 <= lo <= hi (steps), got {o['pause_len']!r}")
    pause_len = (lo, hi)

    j = o["jitter"]
    if not _is_number(j) or float(j) < 0.0:
        raise ValueError(f"human option 'jitter' must be a finite number >= 0 (std, normalised action units), got {j!r}")

    r = o["jitter_corr"]
    if not _is_number(r) or not 0.0 <= float(r) <= 1.0:
        raise ValueError(f"human option 'jitter_corr' must be in [0, 1] (AR(1) coefficient), got {r!r}")

    return {
        "speed": speed,
        "pause_prob": float(p),
        "pause_len": pause_len,
        "jitter": float(j),
        "jitter_corr": float(r),
    }


class HumanLike:
    """Wraps ``expert`` (for ``env``) with varied speed, pauses and correlated jitter; see the
    module docstring. Keyword defaults are :data:`HUMAN_PRESET`."""

    def __init__(self, expert: Any, env: Any, **options: Any):
        o = resolve_human_options(options)
        self.expert = expert
        self.env = env
        self.speed, self.pause_len = o["speed"], o["pause_len"]
        self.pause_prob, self.jitter, self.jitter_corr = o["pause_prob"], o["jitter"], o["jitter_corr"]
        # The resolved settings as JSON-friendly values (pairs as lists), for the demo config.
        self.human_options = {k: list(v) if isinstance(v, tuple) else v for k, v in o.items()}
        self.action_size = int(getattr(env, "action_size", 16))
        self._mask = jnp.arange(self.action_size) < min(NUM_CONTINUOUS, self.action_size)

    @property
    def options(self) -> dict[str, Any]:
        """The inner expert's resolved options (if it reports them) plus ``"human"``: the
        wrapper's resolved settings — the same shape as ``make_expert``'s keywords."""
        inner = getattr(self.expert, "options", None)
        return {**(dict(inner) if isinstance(inner, dict) else {}), "human": self.human_options}

    # ---- protocol -------------------------------------------------------------------------
    def _noise(self, key: jax.Array) -> jax.Array:
        return self.jitter * jax.random.normal(key, (self.action_size,), jnp.float32)

    def init(self, key: jax.Array, state) -> dict[str, Any]:
        inner = self.expert.init(key, state)  # same plan as the unwrapped expert for this key
        k_speed, k_noise, k_run = jax.random.split(jax.random.fold_in(key, _SALT), 3)
        speed = jax.random.uniform(k_speed, (), jnp.float32, self.speed[0], self.speed[1])
        return {
            "inner": inner,
            "speed": speed,
            "moved": jnp.zeros((), jnp.int32),  # steps in which the clock advanced (clock = speed * moved)
            "pause_left": jnp.zeros((), jnp.int32),  # steps the clock still stands still
            "noise": self._noise(k_noise),  # AR(1) state, stationary from the start
            "key": k_run,
        }

    def act(self, c: dict[str, Any], state) -> tuple[jax.Array, dict[str, Any]]:
        clock = c["speed"] * c["moved"].astype(jnp.float32)
        seen = jnp.floor(clock).astype(jnp.asarray(state.step).dtype)
        action, inner = self.expert.act(c["inner"], state.replace(step=seen))
        action = jnp.clip(action + jnp.where(self._mask, c["noise"], 0.0), -1.0, 1.0)

        key, k_pause, k_len, k_noise = jax.random.split(c["key"], 4)
        paused = c["pause_left"] > 0
        moved = c["moved"] + jnp.where(paused, 0, 1).astype(jnp.int32)
        begin = jnp.logical_and(~paused, jax.random.bernoulli(k_pause, self.pause_prob))
        new_len = jax.random.randint(k_len, (), self.pause_len[0], self.pause_len[1] + 1, jnp.int32)
        pause_left = jnp.where(paused, c["pause_left"] - 1, jnp.where(begin, new_len, 0))
        rho = self.jitter_corr
        noise = rho * c["noise"] + math.sqrt(max(1.0 - rho * rho, 0.0)) * self._noise(k_noise)
        return action, {
            **c,
            "inner": inner,
            "moved": moved,
            "pause_left": pause_left.astype(jnp.int32),
            "noise": noise,
            "key": key,
        }
