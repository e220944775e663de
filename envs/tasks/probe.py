"""Pure-JAX probe environment whose correct Q is known (no MuJoCo; compiles in seconds).

``probe_countdown``: an episode lasts exactly ``length`` steps whatever the actions; the last
transition succeeds (reward 1, terminated). So for the state at episode step t,
Q(s_t, A) = γ^(length − 1 − t) for every chunk A. Observation: proprio = [t / length],
privileged = [1 − t / length]. ``obs="pixels"`` replaces privileged by one 8×8 camera whose
grey level encodes t (uint8 [1, 8, 8, 3]). Used by the trainer's tests and the ``smoke`` preset.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.core import Env, State


class ProbeCountdown(Env):
    name = "probe_countdown"
    control_hz = 50.0

    def __init__(self, length: int = 8, action_size: int = 2, obs: str = "state", image_size: int = 8):
        if length < 1:
            raise ValueError(f"length={length} must be >= 1")
        if obs not in ("state", "pixels"):
            raise ValueError(f"obs={obs!r}; allowed: 'state', 'pixels'")
        self.obs_mode = obs
        self.image_size = image_size
        self.max_episode_steps = length + 1  # never truncates before the success step
        self.length = length
        self._action_size = action_size

    @property
    def action_size(self) -> int:
        return self._action_size

    def _obs(self, t: jax.Array) -> dict[str, jax.Array]:
        f = t.astype(jnp.float32) / self.length
        if self.obs_mode == "pixels":
            s = self.image_size
            img = jnp.full((1, s, s, 3), jnp.round(255.0 * f), jnp.float32).astype(jnp.uint8)
            return {"proprio": f[None], "pixels": img}
        return {"proprio": f[None], "privileged": (1.0 - f)[None]}

    def reset(self, key: jax.Array) -> State:
        t = jnp.zeros((), jnp.int32)
        return self.initial_state(t, self._obs(t), key)

    def step(self, state: State, action: jax.Array) -> State:
        t = state.data + 1
        success = t >= self.length
        return self.finish_step(state, t, self._obs(t), success, jnp.zeros((), bool))

    def expert_actions(self, key: jax.Array) -> jax.Array:
        """Demo actions for one episode: [length, action_size] of small noise."""
        return 0.1 * jax.random.normal(key, (self.length, self._action_size))
