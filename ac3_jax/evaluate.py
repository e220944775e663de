"""Vectorised evaluation: N episodes in parallel, deterministic actor (no exploration noise), the
same chunk execution as training (temporal ensemble or open loop), task reward only. The
ensemble works in the agent's action space; the action norm maps its output to the env's.

Each env runs until its first episode ends; the rollout is one ``lax.scan`` of max_steps
steps inside one jit. Returns the success rate, the fail rate (episodes a fail rule ended), the
mean episode length, and, for a task that names sub-goals (``Env.progress_names``), under
``progress/<name>`` the share of episodes that reached each: seen in a state the episode acted
from (the reset state to the one before its last step), or the episode succeeded. The terminal
state of a failed episode is not looked at, so a fall counts the sub-goals before it.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp

from ac3_jax import ensemble, framestack


def make_evaluator(benv, agent, execution: str, ensemble_weight: float, chunk_len: int,
                   frame_stack: int = 0, record: bool = False,
                   ascent_steps: int = 0, open_loop_steps: int = 0) -> Callable[..., dict]:
    """``frame_stack`` > 0: pixel mode, the actor sees that many frames on the channel axis.
    ``record``: also return the env data of every step under "trajectory" ([T, N, ...]; for
    videos) and the first-episode mask under "finished_by" ([T, N]).
    ``ascent_steps`` > 0: each chunk is moved up min-Q by that many steps of
    ``agent.ascend_chunk`` before it is executed; the evaluator then takes the critic
    (``agent.critic_view(state)``) and the step η (traced: one program serves every η) as fifth
    and sixth arguments, and its metrics are named ``eval_ascent/...`` instead of ``eval/...``.
    ``open_loop_steps``: with open-loop execution, actions executed per chunk (0: C)."""
    n = benv.num_envs
    horizon = benv.env.max_episode_steps
    names = tuple(benv.env.progress_names)
    progress_of = jax.vmap(benv.env.progress)

    ascent = ascent_steps > 0
    prefix = "eval_ascent/" if ascent else "eval/"

    def run(actor_params, obs_norm, key, act_norm, critic=None, eta=None):
        """``act_norm``: the ``agent.ActionNorm`` that maps the agent's actions to the env's."""
        if (critic is not None, eta is not None) != (ascent, ascent):
            raise ValueError("the critic and eta are arguments exactly when the evaluator was "
                             f"made with ascent_steps > 0 (ascent_steps={ascent_steps})")
        state = benv.reset(key)
        ens = ensemble.init(n, chunk_len, benv.env.action_size)
        finished = jnp.zeros((n,), bool)
        success = jnp.zeros((n,), bool)
        fail = jnp.zeros((n,), bool)
        reached = jnp.zeros((n, len(names)), bool)
        length = jnp.zeros((n,), jnp.int32)

        frames = framestack.init(state.obs["pixels"], frame_stack) if frame_stack else None

        def body(carry, _):
            state, ens, finished, success, fail, reached, length, frames = carry
            if names:  # the state this step acts from, while the first episode runs
                reached = reached | (progress_of(state) & ~finished[:, None])
            obs = obs_norm(state.obs)
            if frame_stack:
                frames = framestack.push(frames, state.obs["pixels"], state.step == 0)
                obs = {**obs, "pixels": framestack.to_channels(frames.frames)}
            chunk = agent.act(actor_params, obs, key, explore=False)
            if ascent:
                chunk = agent.ascend_chunk(critic, obs, chunk, ascent_steps, eta)
            ens = ensemble.reset(ens, state.step == 0)
            ens, action = ensemble.act(ens, chunk, execution, ensemble_weight, open_loop_steps)
            out = (state.data, finished) if record else None  # the state this step acts from
            state, ep = benv.step(state, act_norm.to_env(action))
            first = jnp.logical_and(ep.done, ~finished)
            success = jnp.where(first, ep.success, success)
            # terminated without success: a fail rule (or non-finite physics) ended it
            fail = jnp.where(first, state.terminated & ~state.success, fail)
            length = jnp.where(first, ep.length, length)
            finished = jnp.logical_or(finished, ep.done)
            return (state, ens, finished, success, fail, reached, length, frames), out

        (state, ens, finished, success, fail, reached, length, frames), traj = jax.lax.scan(
            body, (state, ens, finished, success, fail, reached, length, frames), None, length=horizon
        )
        reached = reached | success[:, None]
        extra = {prefix + f"progress/{k}": reached[:, i].mean() for i, k in enumerate(names)}
        if record:
            data, fin = traj  # env data before each step's action (t = 0: the reset state)
            extra |= {"trajectory": data, "finished_by": fin}
        return extra | {
            prefix + "success_rate": success.mean(),
            prefix + "fail_rate": fail.mean(),
            prefix + "episode_length": jnp.where(finished, length, horizon).mean(),
            prefix + "finished_frac": finished.mean(),
        }

    return jax.jit(run)


def in_order(metrics: dict, progress_names=()) -> dict:
    """The evaluator's metrics in reading order (a jitted function returns its dict with the keys
    sorted): per prefix (``eval/``, then ``eval_ascent/``) success, fail rate, length, finished,
    then the sub-goals in the task's order; any other key after them, as given."""
    heads = ("success_rate", "fail_rate", "episode_length", "finished_frac",
             *(f"progress/{k}" for k in progress_names))
    order = [p + h for p in ("eval/", "eval_ascent/") for h in heads]
    return {k: metrics[k] for k in order if k in metrics} | {k: v for k, v in metrics.items() if k not in order}
