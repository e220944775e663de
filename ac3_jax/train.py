"""The AC3 training loop: one jitted iteration = E vectorised env steps + U gradient updates.

Data flow of one iteration (all on device, one ``jax.jit``, train state donated):
  env obs → actor chunk (+ exploration noise) → temporal ensemble → BatchEnv.step (MJX)
  → anchor reward (goal latents vs demo bank) → replay.add + success relabelling      × E
  replay.sample_mixed (demos ∪ online) → critic n-step TD → success-masked actor → soft target × U
The host loop only logs, evaluates and checkpoints (``RunLog``: one run folder's files);
``ac3_jax.multiseed`` runs several seeds (and n-step horizons, through ``Hyper``) through one
vmapped iteration with the same host loop.

``ac3_jax`` never imports ``envs``: ``Trainer`` takes a factory ``make_batch_env(num_envs)``
returning an object with the BatchEnv protocol (``reset(key)``, ``step(state, action)``,
``env``); only the CLI entry point ``main`` imports ``envs`` to build the task and its demos.
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ac3_jax import augment, ensemble, framestack, goal, replay, streams, targets
from ac3_jax.agent import (Agent, AgentState, ActionNorm, ObsNorm, action_norm_from_demos,
                           obs_norm_from_demos)
from ac3_jax.checkpoint import Checkpointer
from ac3_jax.config import TrainConfig, to_dict, validate
from ac3_jax.evaluate import in_order, make_evaluator
from ac3_jax.metrics import MetricsWriter, read_jsonl, to_python, truncate_after


@struct.dataclass
class DemoArrays:
    """Demos padded to a common length. obs: dict [D, L_max+1, ...] (states 0..L incl. the
    terminal one), actions f32 [D, L_max, A], rewards f32 [D, L_max], lengths int32 [D],
    terminated bool [D] (ended by success/fail rather than the time limit)."""

    obs: dict[str, Any]
    actions: Any
    rewards: Any
    lengths: Any
    terminated: Any


def precompile_async(jobs: list[tuple[str, Any, tuple]], log: Callable[[str], None] = print
                     ) -> list[threading.Thread | None]:
    """Lower each ``(name, jitted, args)`` of ``jobs`` in order in the calling thread and
    compile it, as soon as it is lowered, in a background thread named ``name`` while the
    caller goes on (e.g. with the goal-net pre-training); join a thread before the first call
    of its program. JAX keeps the trace of ``lower`` and the executable of ``compile`` in its
    in-memory caches, so the call neither traces nor compiles again (checked on CPU with ``JAX_LOG_COMPILES=1``; the
    trainer's ``trace_count`` and ``compile_count`` stay 1).

    Why lower here, in a fixed order, and not in the threads: the lowered module, and with it
    the persistent compilation cache's key, depends on what this process traced before
    (sub-programs that jax.numpy caches are shared between call sites or emitted once per
    site). A resumed run must lower the same modules as the fresh run that wrote the cache,
    so both lower the evaluator and then the iteration, right after init, with nothing traced
    in between; lowering in threads raced the goal pre-training's trace. Seen on the CPU
    (saucepan smoke, 2026-12-22): the resumed call's evaluator missed the cache entry of the
    fresh call's (one more `jit_run` entry), and lowered in this order it hits. On the H100 a
    resumed pixel call waited 80 s for an iteration the warm machine had compiled before (the
    same cause is likely; not yet checked there). A failure here is only logged: the call then
    compiles as it would have."""
    def work(lo, name):
        try:
            lo.compile()
        except Exception as e:  # noqa: BLE001
            log(f"background compile of {name} failed ({type(e).__name__}: {e}); the first call compiles")

    threads: list[threading.Thread | None] = []
    for name, jitted, args in jobs:  # each compile starts as soon as its program is lowered
        try:
            lo = jitted.lower(*args)
        except Exception as e:  # noqa: BLE001
            log(f"background compile of {name} failed ({type(e).__name__}: {e}); the first call compiles")
            threads.append(None)
            continue
        th = threading.Thread(target=work, args=(lo, name), name=name, daemon=True)
        th.start()
        threads.append(th)
    return threads  # one per job, None where the lowering failed


class StartupClock:
    """Wall-clock of a run's start-up phases, logged once after the first iteration as
    ``start-up: init 41.0 s, lower 9.0 s, goal pre-training 30.2 s, eval compile wait 3.1 s,
    step-0 eval 7.0 s, precompile wait 0.0 s, first iteration 1.2 s (total 91.5 s)``, so that
    a device call's log says where the time before its first training row went (a pixel call
    spent ~255 s of its 545 there, 2026-12-22, with no breakdown).
    Marks of one name add up (several runs' inits and restores, one after another)."""

    def __init__(self) -> None:
        self.t = time.time()
        self.parts: dict[str, float] = {}
        self.done = False

    def mark(self, name: str) -> None:
        """The time since the last mark (or the clock's start) as (more of) phase ``name``."""
        now = time.time()
        self.parts[name] = self.parts.get(name, 0.0) + now - self.t
        self.t = now

    def line(self) -> str:
        parts = ", ".join(f"{k} {v:.1f} s" for k, v in self.parts.items())
        return f"start-up: {parts} (total {sum(self.parts.values()):.1f} s)"

    def finish(self, log: Callable[[str], None]) -> None:
        """Marks the first iteration and logs the line; later calls do nothing."""
        if not self.done:
            self.mark("first iteration")
            log(self.line())
            self.done = True


@struct.dataclass
class Constants:
    """Computed once at the start from the demos and the seed; saved with every checkpoint."""

    demos: replay.Storage  # actions in the agent's space (act_norm.to_agent of the demos')
    obs_norm: ObsNorm
    act_norm: ActionNorm
    goal_params: Any
    goal_bank: jax.Array  # f32 [M, goal_dim]


@struct.dataclass
class TrainState:
    agent: AgentState
    online: replay.Storage
    env_state: Any
    ensemble: ensemble.EnsembleState
    episode_id: jax.Array  # int32 [B]
    key: jax.Array
    env_steps: jax.Array  # int32 [] transitions collected (method=bc: always 0)
    iteration: jax.Array  # int32 []
    frames: Any = None  # framestack.FrameStack of the envs' pixels (pixel mode only)


@struct.dataclass
class Hyper:
    """Per-run values that are traced instead of static: the iteration takes them as an argument,
    so runs that differ only in them share one compiled (vmapped) program. ``None`` in place of
    a Hyper: the config's static values. Not saved in checkpoints (each run's config has them).

    nstep: int32 [] the n-step horizon n (1 <= n <= agent.chunk_len); the n-step window then has
      the static length agent.chunk_len, masked to k < n (``replay.window_len``). None: the
      config's static n.
    lambda_q: float32 [] the actor's λ_Q. None: the config's.
    """

    nstep: jax.Array | None = None
    lambda_q: jax.Array | None = None


def float_keys(spec: dict) -> tuple[str, ...]:
    """Float vector observation keys, sorted (what the state encoder concatenates)."""
    return tuple(sorted(k for k, v in spec.items() if v.dtype != jnp.uint8 and len(v.shape) == 1))


class Trainer:
    """Builds the agent, the jitted iteration and the evaluator for one config and one env."""

    def __init__(self, cfg: TrainConfig, make_batch_env: Callable[[int], Any], demos: DemoArrays):
        validate(cfg)
        self.cfg = cfg
        self.benv = make_batch_env(cfg.num_envs)
        self.env = self.benv.env
        self.demos = demos
        spec = self.env.observation_spec()
        self.obs_spec = spec
        self.state_keys = float_keys(spec)
        self.pixels = cfg.obs == "pixels"
        if self.pixels and "pixels" not in spec:
            raise ValueError(f"obs='pixels' but the env's observation has no 'pixels' key: {list(spec)}")
        self.frame_stack = (("pixels", cfg.frame_stack),) if self.pixels else ()
        A = self.env.action_size
        if demos.actions.shape[-1] != A:
            raise ValueError(f"demos have action size {demos.actions.shape[-1]}, env {A}")
        self.agent = Agent(
            A, "pixels" if cfg.obs == "pixels" else "state", self.state_keys, cfg.agent,
            cfg.network, use_critic=cfg.method == "ac3",
        )
        # G(s) as a callable hashed by the goal net's value: the goal pre-training's programs
        # take it as a static argument, so every trainer with an equal net shares them
        self.goal_apply = goal.ModuleApply(self.agent.goal_net)
        self.rows = cfg.buffer_size // cfg.num_envs
        eval_env = make_batch_env(cfg.eval_episodes)
        eval_args = (self.agent, cfg.execution, cfg.ensemble_weight, cfg.agent.chunk_len,
                     cfg.frame_stack if self.pixels else 0)
        self.evaluator = make_evaluator(eval_env, *eval_args, open_loop_steps=cfg.open_loop_steps)
        self.eval_progress_names = tuple(eval_env.env.progress_names)
        # eval_ascent_steps > 0: the same episodes (same key) again with critic ascent per chunk
        self.ascent_evaluator = (
            make_evaluator(eval_env, *eval_args, ascent_steps=cfg.eval_ascent_steps,
                           open_loop_steps=cfg.open_loop_steps)
            if cfg.eval_ascent_steps > 0 else None
        )
        self._iteration = jax.jit(self._iteration_impl, donate_argnums=(0,))
        self.trace_count = 0  # incremented when the iteration is (re)traced (vmapped too)
        self._vmapped = None  # the seeds-vmapped iteration and evaluator (train_seeds), on first use
        self._vmapped_eval = None
        self._vmapped_ascent_eval = None
        self.vmapped_trace_count = 0
        self._demo_obs = None  # demo_obs(), on first use

    # ---- setup ----------------------------------------------------------------------------------
    def init(self, key: jax.Array, pretrain_goal: bool = True
             ) -> tuple[TrainState, Constants, dict]:
        """A fresh state, its constants and the set-up info. ``pretrain_goal=False``: the goal
        net's initial parameters and a zero bank of the bank's shape and dtype, without the
        pre-training (~40 s per seed from pixels on the H100, 2026-12-22): for a resume, whose
        checkpoint brings the trained goal net and bank, or for a caller that runs
        ``pretrain_goal`` itself later (``train`` does, after starting the background compiles
        on these shapes); the values then equal those of ``pretrain_goal=True``."""
        cfg = self.cfg
        k_agent, _, k_env, k_train, k_gnet = jax.random.split(key, 5)  # [1]: pretrain_goal's
        d = self.demos
        lengths = np.asarray(d.lengths)
        # The agent's action space (the demos' range, or the env's) from the demo actions.
        act = jnp.asarray(d.actions, jnp.float32)
        act_valid = np.arange(act.shape[1])[None, :] < lengths[:, None]
        if cfg.action_norm == "demo_minmax":
            act_norm = action_norm_from_demos(act.reshape(-1, act.shape[-1]),
                                              jnp.asarray(act_valid.reshape(-1)),
                                              cfg.action_norm_margin)
        else:
            act_norm = ActionNorm.identity(act.shape[-1])
        demo_store = replay.from_demos(
            d.obs, act_norm.to_agent(act), d.rewards, jnp.asarray(d.lengths, jnp.int32),
            jnp.asarray(d.terminated, bool),
        )
        # Observation normalisation from the demo states (valid rows only).
        T = next(iter(d.obs.values())).shape[1]
        valid = (np.arange(T)[None, :] <= lengths[:, None]).reshape(-1)
        flat = {k: jnp.asarray(v).reshape((-1,) + v.shape[2:]) for k, v in d.obs.items()}
        obs_norm = obs_norm_from_demos(flat, jnp.asarray(valid), self.state_keys)

        example = {k: jnp.zeros((1,) + v.shape, v.dtype) for k, v in self.obs_spec.items()}
        agent_state = self.agent.init(k_agent, self.policy_obs(example, None))
        info = {}
        goal_params = jax.jit(self.agent.goal_net.init)(k_gnet, example)["params"]  # single frames
        if self.uses_goal:  # the bank's zeros; pretrain_goal (now or later) fills it
            demo_obs = self.demo_obs()
            like = jax.eval_shape(lambda p: goal.latent_bank(self.goal_apply, p, demo_obs, lengths,
                                                             obs_norm), goal_params)
            bank = jnp.zeros(like.shape, like.dtype)
        else:
            bank = jnp.zeros((1, cfg.network.goal_dim), jnp.float32)
        const = Constants(demos=demo_store, obs_norm=obs_norm, act_norm=act_norm,
                          goal_params=goal_params, goal_bank=bank)

        online = replay.init_storage(self.obs_spec, self.env.action_size, self.rows, cfg.num_envs)
        env_state = jax.jit(self.benv.reset)(k_env)  # eager MJX reset would dispatch op by op
        ts = TrainState(
            agent=agent_state,
            online=online,
            env_state=env_state,
            ensemble=ensemble.init(cfg.num_envs, cfg.agent.chunk_len, self.env.action_size),
            episode_id=jnp.arange(cfg.num_envs, dtype=jnp.int32),
            key=k_train,
            env_steps=jnp.zeros((), jnp.int32),
            iteration=jnp.zeros((), jnp.int32),
            frames=framestack.init(env_state.obs["pixels"], cfg.frame_stack) if self.pixels else None,
        )
        if self.uses_goal and pretrain_goal:
            params, bank, info = self.pretrain_goal(key, const.goal_params, const.obs_norm)
            const = const.replace(goal_params=params, goal_bank=bank)
        return ts, const, info

    @property
    def uses_goal(self) -> bool:
        """Whether the run has a goal net to pre-train (AC3 with anchor rewards)."""
        return self.cfg.method == "ac3" and self.cfg.reward.shaping != "none"

    def demo_obs(self) -> dict[str, jax.Array]:
        """The demo observations on the device, put there once (pixel demos: ~0.3 GB)."""
        if self._demo_obs is None:
            # concrete even when first called inside a trace (jax.eval_shape(trainer.init), as
            # experiments/notebooks/qdiag.py does): a cached tracer would leak into later calls
            with jax.ensure_compile_time_eval():
                self._demo_obs = {k: jnp.asarray(v) for k, v in self.demos.obs.items()}
        return self._demo_obs

    def pretrain_goal(self, key: jax.Array, goal_params: Any, obs_norm: ObsNorm
                      ) -> tuple[Any, jax.Array, dict]:
        """The goal net's triplet pre-training from ``goal_params`` (the initial parameters
        ``init`` made with this ``key``, the run's init key) and the frozen demo-latent bank of
        the trained net; returns (parameters, bank, set-up info). The same values as
        ``init(key)`` computes: the pre-training key is the one ``init`` splits off."""
        k_goal = jax.random.split(key, 5)[1]
        lengths = np.asarray(self.demos.lengths)
        t0 = time.time()
        params, hist = goal.pretrain(self.goal_apply, goal_params, self.demo_obs(), lengths,
                                     self.cfg.reward, k_goal, normalize=obs_norm)
        info = {"goal/pretrain_s": time.time() - t0,
                "goal/loss_first": hist[0], "goal/loss_last": hist[-1]}
        bank = goal.latent_bank(self.goal_apply, params, self.demo_obs(), lengths, obs_norm)
        return params, bank, info

    def policy_obs(self, obs, frames):
        """What the actor and critics see: pixel frames stacked on the channel axis
        ([B, cams, H, W, 3F]); ``frames`` is a FrameStack, or None to repeat the current frame."""
        if not self.pixels:
            return obs
        stacked = (frames.frames if frames is not None
                   else jnp.repeat(obs["pixels"][:, None], self.cfg.frame_stack, axis=1))
        return {**obs, "pixels": framestack.to_channels(stacked)}

    # ---- the jitted iteration ----------------------------------------------------------------
    def _collect_step(self, ts: TrainState, const: Constants):
        cfg, B = self.cfg, self.cfg.num_envs
        key, k_act = jax.random.split(ts.key)
        es = ts.env_state
        obs = es.obs
        nobs = const.obs_norm(obs)
        frames = ts.frames
        if self.pixels:
            frames = framestack.push(frames, obs["pixels"], es.step == 0)
        # act uses the critic only with agent.act_ascent_steps > 0 (the evaluator passes none)
        chunk = self.agent.act(ts.agent.actor, self.policy_obs(nobs, frames), k_act, explore=True,
                               critic=self.agent.critic_view(ts.agent), updates=ts.agent.updates)
        ens = ensemble.reset(ts.ensemble, es.step == 0)
        ens, action = ensemble.act(ens, chunk, cfg.execution, cfg.ensemble_weight, cfg.open_loop_steps)
        if cfg.reward.shaping != "none":
            dist = targets.min_sq_distance(self.goal_apply(const.goal_params, nobs), const.goal_bank)
            intrinsic = targets.anchor_reward(
                dist, es.step, cfg.reward.anchor_interval, cfg.reward.margin, cfg.reward.bonus,
                cfg.reward.shaping, self.env.max_episode_steps,
            )
        else:
            dist = jnp.zeros((B,), jnp.float32)
            intrinsic = jnp.zeros((B,), jnp.float32)
        new_es, ep = self.benv.step(es, const.act_norm.to_env(action))  # replay keeps `action`
        last = es.done
        row = replay.Row(
            obs=obs, action=action, reward=new_es.reward, intrinsic=intrinsic,
            terminated=jnp.logical_and(new_es.terminated, ~last),
            truncated=jnp.logical_and(new_es.truncated, ~last), last=last,
            step=es.step, episode=ts.episode_id,
        )
        online = replay.add(ts.online, row)
        online = replay.mark_success(online, ts.episode_id, ep.done, ep.success)
        episode_id = jnp.where(last, ts.episode_id + B, ts.episode_id)
        anchor = jnp.logical_and(~last, es.step % cfg.reward.anchor_interval == 0)
        m = {
            "env/episodes": ep.done.sum(),
            "env/successes": jnp.logical_and(ep.done, ep.success).sum(),
            "env/length_sum": jnp.where(ep.done, ep.length, 0).sum(),
            "env/intrinsic_sum": intrinsic.sum(),
            "env/anchor_hits": jnp.logical_and(anchor, intrinsic > 0).sum(),
            "env/anchor_points": anchor.sum(),
            "env/anchor_dist_sum": jnp.where(anchor, dist, 0.0).sum(),
        }
        ts = ts.replace(
            online=online, env_state=new_es, ensemble=ens, episode_id=episode_id, key=key,
            env_steps=ts.env_steps + B, frames=frames,
        )
        return ts, m

    def _nstep(self, hyper: Hyper | None) -> tuple[int | jax.Array, int]:
        """(n, n_max): the config's static n and window n, or hyper's traced n over a window of
        agent.chunk_len steps."""
        a = self.cfg.agent
        if hyper is None or hyper.nstep is None:
            return a.nstep, a.nstep
        return hyper.nstep, a.chunk_len

    def _tables(self, online, const, hyper: Hyper | None = None):
        """Draw tables for this iteration's update scan (the buffers do not change during it)."""
        a = self.cfg.agent
        if self.cfg.method == "bc":
            return None
        merged = self.cfg.merged_batch or a.actor_batch == "success"
        n, n_max = self._nstep(hyper)
        return replay.prepare_mixed(online, const.demos, a.chunk_len, n, merged, n_max)

    def _sample(self, online, const, key, tables=None, success_only: bool = False,
                hyper: Hyper | None = None):
        """A normalised (and, for pixels, augmented) batch; ``success_only``: every sample from a
        successful episode (the actor's own batch for agent.actor_batch='success')."""
        cfg, a = self.cfg, self.cfg.agent
        n, n_max = self._nstep(hyper)
        if cfg.method == "bc":
            batch = replay.sample(const.demos, key, a.batch_size, a.chunk_len, n,
                                  frame_stack=self.frame_stack, n_max=n_max)
        else:
            frac = cfg.actor_demo_fraction if success_only and cfg.actor_demo_fraction >= 0 \
                else cfg.demo_fraction
            batch = replay.sample_mixed(
                online, const.demos, key, a.batch_size, a.chunk_len, n,
                demo_fraction=None if frac < 0 else frac,
                success_only_fraction=1.0 if success_only else (0.5 if cfg.merged_batch else None),
                frame_stack=self.frame_stack, tables=tables, n_max=n_max,
            )
        obs, next_obs = const.obs_norm(batch.obs), const.obs_norm(batch.next_obs)
        if self.pixels:
            k_o, k_n = jax.random.split(jax.random.fold_in(key, 1))
            obs = {**obs, "pixels": framestack.to_channels(obs["pixels"])}
            next_obs = {**next_obs, "pixels": framestack.to_channels(next_obs["pixels"])}
            if cfg.augment_pad > 0:  # DrQ RandomShift on s_t and s_{t+n}
                obs["pixels"] = augment.random_shift(k_o, obs["pixels"], cfg.augment_pad,
                                                     impl=cfg.augment_impl)
                next_obs["pixels"] = augment.random_shift(k_n, next_obs["pixels"], cfg.augment_pad,
                                                          impl=cfg.augment_impl)
        return batch.replace(obs=obs, next_obs=next_obs)

    def _batches(self, online, const, k_s, k_a, tables=None, hyper: Hyper | None = None):
        """One update's (batch, actor batch or None) from its two sampling keys."""
        batch = self._sample(online, const, k_s, tables, hyper=hyper)
        actor_batch = None
        if self.cfg.method == "ac3" and self.cfg.agent.actor_batch == "success":
            actor_batch = self._sample(online, const, k_a, tables, success_only=True, hyper=hyper)
        return batch, actor_batch

    def _apply_update(self, agent, batch, actor_batch, k_u, hyper: Hyper | None = None):
        agent, m = self.agent.update(agent, batch, k_u, actor_batch,
                                     lambda_q=None if hyper is None else hyper.lambda_q)
        m["batch/valid_frac"] = batch.valid.mean()
        m["batch/success_frac"] = jnp.logical_and(batch.valid, batch.success).mean()
        return agent, m

    def _update_step(self, ts: TrainState, const: Constants, tables=None,
                     hyper: Hyper | None = None):
        key, k_s, k_u, k_a = jax.random.split(ts.key, 4)
        batch, actor_batch = self._batches(ts.online, const, k_s, k_a, tables, hyper)
        agent, m = self._apply_update(ts.agent, batch, actor_batch, k_u, hyper)
        return ts.replace(agent=agent, key=key), (m, batch)

    def _updates(self, ts: TrainState, const: Constants, tables, length: int,
                 hyper: Hyper | None = None):
        """``length`` updates in a scan: (new state, their metrics stacked [length]). With
        ``cfg.presample_block`` = k, blocks of k updates whose batches are drawn first, all in
        one vmapped sample, from the keys the k ``_update_step`` calls would split."""
        k = self.cfg.presample_block
        if k == 0:
            def upd(c, _):
                c, (m, _) = self._update_step(c, const, tables, hyper)
                return c, m

            return jax.lax.scan(upd, ts, None, length=length)
        if length % k:
            raise ValueError(f"presample_block={k} must divide the {length} updates of the scan")

        def split(key, _):
            key, k_s, k_u, k_a = jax.random.split(key, 4)
            return key, (k_s, k_u, k_a)

        def block(c, _):
            key, (ks, ku, ka) = jax.lax.scan(split, c.key, None, length=k)
            batches = jax.vmap(lambda a, b: self._batches(c.online, const, a, b, tables, hyper))(ks, ka)

            def one(agent, xs):
                (batch, actor_batch), k_u = xs
                return self._apply_update(agent, batch, actor_batch, k_u, hyper)

            agent, ms = jax.lax.scan(one, c.agent, (batches, ku))
            return c.replace(agent=agent, key=key), ms

        ts, ms = jax.lax.scan(block, ts, None, length=length // k)
        return ts, jax.tree.map(lambda x: x.reshape(length, *x.shape[2:]), ms)

    def _iteration_impl(self, ts: TrainState, const: Constants, hyper: Hyper | None = None):
        self.trace_count += 1  # Python side effect: runs only while tracing
        cfg = self.cfg
        env_m = {}
        if cfg.method == "ac3":
            ts, env_ms = jax.lax.scan(lambda c, _: self._collect_step(c, const), ts, None,
                                      length=cfg.env_steps_per_iter)
            env_m = jax.tree.map(lambda x: x.sum(0), env_ms)

        tables = self._tables(ts.online, const, hyper)

        ts, upd_ms = self._updates(ts, const, tables, cfg.updates_per_iter, hyper)
        m = {k: v.mean(0) for k, v in upd_ms.items() if not k.endswith("target_q_max")}
        for k, v in upd_ms.items():
            if k.endswith("target_q_max"):
                m[k] = v.max(0)
        if cfg.method == "ac3":
            key, k_s = jax.random.split(ts.key)
            batch = self._sample(ts.online, const, k_s, tables, hyper=hyper)
            m.update(self.agent.q_diagnostics(ts.agent, batch, self._nstep(hyper)[0]))
            ts = ts.replace(key=key)
        m.update(env_m)
        return ts.replace(iteration=ts.iteration + 1), m

    def iteration(self, ts: TrainState, const: Constants, hyper: Hyper | None = None):
        """One jitted iteration (``ts`` donated). ``hyper``: traced per-run values (``Hyper``)
        in place of the config's static ones; None and a Hyper compile separately."""
        return self._iteration(ts, const, hyper)

    @property
    def compile_count(self) -> int:
        """Executables compiled for the iteration (a retrace-free recompilation, e.g. from inputs
        of another sharding or layout, counts too)."""
        return self._iteration._cache_size()

    @staticmethod
    def eval_args(ts: TrainState, const: Constants, key: jax.Array) -> tuple:
        """The arguments of ``evaluator`` (and of the vmapped one, for stacked states)."""
        return (ts.agent.actor, const.obs_norm, key, const.act_norm)

    def evaluate(self, ts: TrainState, const: Constants, key: jax.Array) -> dict:
        m = self.evaluator(*self.eval_args(ts, const, key))
        if self.ascent_evaluator is not None:
            m = m | self.ascent_evaluator(ts.agent.actor, const.obs_norm, key, const.act_norm,
                                          self.agent.critic_view(ts.agent),
                                          jnp.float32(self.cfg.eval_ascent_eta))
        return in_order(m, self.eval_progress_names)

    # ---- several seeds on a leading axis (ac3_jax.multiseed) ---------------------------------
    def _vmapped_impl(self, ts: TrainState, const: Constants, hyper: Hyper | None = None):
        self.vmapped_trace_count += 1  # runs only while tracing
        return jax.vmap(self._iteration_impl)(ts, const, hyper)

    def vmapped_iteration(self, ts: TrainState, const: Constants, hyper: Hyper | None = None):
        """One iteration of S runs at once: ``ts`` and ``const`` stacked on a leading axis
        (every leaf [S, ...]), and ``hyper`` (a ``Hyper`` of [S] leaves, or None: the config's
        static values for all); one jit of ``jax.vmap`` of the iteration, the stacked train state
        donated (do not use ``ts`` after the call). Metrics come back as [S, ...]."""
        return self.vmapped_jit()(ts, const, hyper)

    def vmapped_jit(self):
        """The jitted vmapped iteration (built on first use)."""
        if self._vmapped is None:
            self._vmapped = jax.jit(self._vmapped_impl, donate_argnums=(0,))
        return self._vmapped

    @property
    def vmapped_compile_count(self) -> int:
        """Executables compiled for the vmapped iteration (0 before its first call)."""
        return 0 if self._vmapped is None else self._vmapped._cache_size()

    def vmapped_eval_jit(self):
        """The jitted vmapped evaluator (built on first use; with ``eval_ascent_steps`` its
        ascent twin too)."""
        if self._vmapped_eval is None:
            self._vmapped_eval = jax.jit(jax.vmap(self.evaluator))
            if self.ascent_evaluator is not None:  # η shared by the seeds
                self._vmapped_ascent_eval = jax.jit(jax.vmap(self.ascent_evaluator,
                                                             in_axes=(0, 0, 0, 0, 0, None)))
        return self._vmapped_eval

    def vmapped_evaluate(self, ts: TrainState, const: Constants, keys: jax.Array) -> dict:
        """``evaluate`` of S stacked seeds, ``keys`` [S, 2]; metrics [S]."""
        m = self.vmapped_eval_jit()(*self.eval_args(ts, const, keys))
        if self.ascent_evaluator is not None:
            m = m | self._vmapped_ascent_eval(ts.agent.actor, const.obs_norm, keys, const.act_norm,
                                              jax.vmap(self.agent.critic_view)(ts.agent),
                                              jnp.float32(self.cfg.eval_ascent_eta))
        return in_order(m, self.eval_progress_names)

    def record(self, ts: TrainState, const: Constants, key: jax.Array, make_batch_env) -> dict:
        """Evaluation episodes with their per-step env data (for videos); built on first use."""
        if not hasattr(self, "_recorder"):
            cfg = self.cfg
            self._recorder = make_evaluator(
                make_batch_env(cfg.video_episodes), self.agent, cfg.execution,
                cfg.ensemble_weight, cfg.agent.chunk_len, cfg.frame_stack if self.pixels else 0,
                record=True, open_loop_steps=cfg.open_loop_steps,
            )
        return self._recorder(ts.agent.actor, const.obs_norm, key, const.act_norm)


# ---- the host loop -------------------------------------------------------------------------
def _progress(enabled: bool, total: int):
    if not enabled:
        return None
    try:
        from tqdm import tqdm

        return tqdm(total=total, unit="step", dynamic_ncols=True, smoothing=0.1)
    except ImportError:
        return None


def next_multiple(step: int, every: int) -> int:
    """The first multiple of ``every`` after ``step`` (the eval/checkpoint/log schedules)."""
    return (step // every + 1) * every


def progress_step(cfg: TrainConfig, env_steps: int, updates: int) -> int:
    """The step the schedules and total_env_steps count: transitions, or updates for bc."""
    return updates if cfg.method == "bc" else env_steps


def per_iteration(cfg: TrainConfig) -> int:
    """How far one iteration moves ``progress_step``."""
    return cfg.updates_per_iter if cfg.method == "bc" else cfg.transitions_per_iter


def start_schedules(cfg: TrainConfig, step: int):
    """(next eval step, next checkpoint step, next log step, progress bar or None) for a run
    that stands at ``step``; the bar already shows ``step``."""
    bar = _progress(cfg.progress, cfg.total_env_steps)
    if bar is not None:
        bar.update(step)
    return (next_multiple(step, cfg.eval_every), next_multiple(step, cfg.checkpoint_every),
            next_multiple(step, cfg.log_every), bar)


def bar_postfix(row: dict, last_eval: dict) -> dict:
    return {
        "sps": f"{row['time/env_steps_per_s']:.0f}", "ups": f"{row['time/updates_per_s']:.0f}",
        "succ": f"{last_eval.get('eval/success_rate', float('nan')):.2f}",
        "Q": f"{row.get('critic/q_mean', float('nan')):.3f}",
    }


# Config fields a resumed run must share with its checkpoint (the state's structure is checked
# separately). network.goal_latent: the saved goal bank was encoded in that form; checkpoints
# from before the field existed (RESUME_LEGACY) used raw latents.
RESUME_FIELDS = ("task", "method", "obs", "num_envs", "seed", "network.goal_latent")
RESUME_LEGACY = {"network.goal_latent": "raw"}


class RunLog:
    """One run folder and the host-side bookkeeping behind it: config.json, the checkpoints,
    metrics.jsonl / CSV / TensorBoard (train rows over a logging window: mean, max for the *_max
    keys, train/* episode statistics; eval rows), the evaluation history and summary.json.
    ``train`` keeps one; ``ac3_jax.multiseed.train_seeds`` one per seed, so that a vmapped
    seed's folder is laid out as a single run's."""

    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg
        self.run_dir = cfg.resolved_run_dir()
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.ckpt = Checkpointer(self.run_dir / "checkpoints", cfg.max_checkpoints)
        self.writer: MetricsWriter | None = None
        self.acc: dict[str, float] = {}
        self.n_acc = 0
        self.eval_hist: list[dict] = []
        self.last_eval: dict = {}

    def latest_step(self) -> int | None:
        return self.ckpt.latest_step()

    def refuse_overwrite(self) -> None:
        """A fresh (non-resume) run never trains into a folder that holds checkpoints."""
        if self.ckpt.latest_step() is not None:
            raise ValueError(f"{self.run_dir} already holds checkpoints; pass --resume to continue it or "
                             "choose another --run-dir")

    def restore(self, target: Any, log: Callable[[str], None]) -> Any:
        """The latest checkpoint restored into ``target``'s structure, its config checked
        against this run's; the metrics rows after it are dropped (they are logged again)."""
        cfg = self.cfg
        state, meta = self.ckpt.restore(target)
        saved = meta.get("config", {})
        for f in RESUME_FIELDS:
            head, _, leaf = f.rpartition(".")
            s_part, c_part = saved, cfg
            for part in filter(None, head.split(".")):
                s_part, c_part = s_part.get(part, {}), getattr(c_part, part)
            have, want = s_part.get(leaf, RESUME_LEGACY.get(f)), getattr(c_part, leaf)
            if have != want:
                raise ValueError(f"--resume: checkpoint has {f}={have!r}, config has {want!r}; "
                                 f"pass --{f.replace('_', '-')} {have} to continue it")
        log(f"resumed from {self.ckpt.directory} at step {self.ckpt.latest_step()}")
        truncate_after(self.run_dir, int(self.ckpt.latest_step()))
        return state

    def open(self, info: dict) -> None:
        """config.json, the metrics writer and the set-up row (fresh runs); on resume the
        evaluations before the checkpoint come back from the log (for the summary)."""
        cfg, run_dir = self.cfg, self.run_dir
        (run_dir / "config.json").write_text(json.dumps(to_dict(cfg), indent=2))
        self.writer = MetricsWriter(run_dir)
        if info and not cfg.resume:
            self.writer.write(0, info, "setup")
        self.eval_hist = ([r for r in read_jsonl(run_dir / "metrics.jsonl", "eval")]
                          if cfg.resume and (run_dir / "metrics.jsonl").exists() else [])
        self.last_eval = self.eval_hist[-1] if self.eval_hist else {}

    def add(self, m: dict[str, float]) -> None:
        """One iteration's metrics (host floats) into the logging window."""
        acc = self.acc
        for k, v in m.items():  # window mean, but a window max for the *_max metrics
            acc[k] = max(acc.get(k, -np.inf), v) if k.endswith("_max") else acc.get(k, 0.0) + v
        self.n_acc += 1

    def log_train(self, step: int, dt: float, steps_done: int, updates_done: int,
                  wall_s: float) -> dict:
        """Writes the window's train row (``dt`` seconds, ``steps_done`` progress steps and
        ``updates_done`` updates since the last row) and starts a new window; returns the row."""
        cfg, acc, n_acc = self.cfg, self.acc, self.n_acc
        row = {k: (v if k.endswith("_max") else v / n_acc) for k, v in acc.items()
               if not k.startswith("env/")}
        if "env/episodes" in acc:
            eps = acc["env/episodes"]
            row["train/episodes"] = eps
            row["train/success_rate"] = acc["env/successes"] / eps if eps else float("nan")
            row["train/episode_length"] = acc["env/length_sum"] / eps if eps else float("nan")
            row["train/intrinsic_per_step"] = acc["env/intrinsic_sum"] / (n_acc * cfg.transitions_per_iter)
            pts = acc["env/anchor_points"]
            row["train/anchor_hit_rate"] = acc["env/anchor_hits"] / pts if pts else float("nan")
            row["train/anchor_dist"] = acc["env/anchor_dist_sum"] / pts if pts else float("nan")
        row["time/env_steps_per_s"] = steps_done / dt if cfg.method == "ac3" else 0.0
        row["time/updates_per_s"] = updates_done / dt
        row["time/wall_s"] = wall_s
        self.writer.write(step, row, "train")
        self.acc, self.n_acc = {}, 0
        return row

    def log_eval(self, step: int, m: dict[str, float], wall_s: float) -> dict:
        m["time/wall_s"] = wall_s
        self.writer.write(step, m, "eval")
        self.eval_hist.append({"step": step, **m})
        self.last_eval = m
        return m

    def save(self, step: int, state: Any, env_steps: int, updates: int) -> None:
        self.ckpt.save(step, state, to_dict(self.cfg), {"env_steps": env_steps, "updates": updates})

    def close(self) -> None:
        self.ckpt.close()
        self.writer.close()

    def finish(self, step: int, updates: int, env_steps: int, wall_s: float, retraces: int,
               compiles: int, stopped_early: bool, **extra) -> dict:
        """The run's summary (score: mean eval success of the last three evaluations), also
        written as summary.json."""
        cfg = self.cfg
        last3 = [e["eval/success_rate"] for e in self.eval_hist[-3:]]
        asc3 = [e["eval_ascent/success_rate"] for e in self.eval_hist[-3:] if "eval_ascent/success_rate" in e]
        if asc3:  # eval_ascent_steps > 0: the same score with critic ascent (a diagnostic)
            extra = {"ascent_success_last3_mean": float(np.mean(asc3)), **extra}
        summary = {
            "task": cfg.task, "method": cfg.method, "obs": cfg.obs, "seed": cfg.seed,
            "steps": step, "updates": updates, "env_steps": env_steps,
            "wall_s": wall_s, "final_success_rate": self.last_eval.get("eval/success_rate"),
            "success_last3_mean": float(np.mean(last3)) if last3 else None,
            "device": jax.devices()[0].device_kind, "retraces": retraces,
            "compiles": compiles, "stopped_early": stopped_early, **extra,
        }
        (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        return summary


def train(cfg: TrainConfig, make_batch_env: Callable[[int], Any], demos: DemoArrays,
          log: Callable[[str], None] = print,
          write_video: Callable[[Any, Any, Path], None] | None = None) -> dict:
    """Runs (or resumes) one training run; returns a summary dict (also written as summary.json).

    ``write_video(trajectory, finished_by, path)``: with ``cfg.video_episodes > 0`` it is called
    after the final evaluation with the recorded episodes' env data ([T, N, ...]).
    Several seeds of one config in one vmapped program: ``ac3_jax.multiseed.train_seeds``."""
    trainer = Trainer(cfg, make_batch_env, demos)
    run = RunLog(cfg)
    run_dir = run.run_dir
    key = jax.random.PRNGKey(cfg.seed)
    k_init, k_eval = jax.random.split(key)

    t0 = time.time()
    clock = StartupClock()
    resuming = cfg.resume and run.latest_step() is not None
    # The goal net is pre-trained only after the background compiles have started: they need
    # only the shapes, which the initial goal parameters and the zero bank already have.
    ts, const, info = trainer.init(k_init, pretrain_goal=False)
    clock.mark("init")
    if resuming:
        ts, const = run.restore((ts, const), log)
        clock.mark("restore")
    else:
        run.refuse_overwrite()

    per_iter = per_iteration(cfg)
    step = progress_step(cfg, int(ts.env_steps), int(ts.agent.updates))
    next_eval, next_ckpt, next_log, bar = start_schedules(cfg, step)

    def eval_key(step):
        return jax.random.fold_in(k_eval, step)

    pre = pre_eval = None
    if cfg.precompile:  # the evaluator too when resuming: its first evaluation comes later
        pre_eval, pre = precompile_async(
            [("precompile-eval", trainer.evaluator, trainer.eval_args(ts, const, eval_key(step))),
             ("precompile", trainer._iteration, (ts, const, None))], log)
        clock.mark("lower")  # tracing both programs, in this thread (their compiles run on)
    if trainer.uses_goal and not resuming:
        params, bank, ginfo = trainer.pretrain_goal(k_init, const.goal_params, const.obs_norm)
        const = const.replace(goal_params=params, goal_bank=bank)
        info.update(ginfo)
        clock.mark("goal pre-training")
    run.open(info)
    t_log, step_log, upd_log = time.time(), step, int(ts.agent.updates)

    def do_eval(ts, step):
        m = to_python(trainer.evaluate(ts, const, eval_key(step)))
        return run.log_eval(step, m, time.time() - t0)

    if pre_eval is not None:
        pre_eval.join()
        clock.mark("eval compile wait")
    if step == 0:
        do_eval(ts, 0)
        clock.mark("step-0 eval")
    if pre is not None:
        pre.join()
        clock.mark("precompile wait")
    stopped_early = False
    while step < cfg.total_env_steps and not stopped_early:
        ts, m = trainer.iteration(ts, const)
        step += per_iter
        stopped_early = cfg.max_wall_s > 0 and time.time() - t0 > cfg.max_wall_s
        final = step >= cfg.total_env_steps or stopped_early
        run.add(to_python(jax.device_get(m)))
        clock.finish(log)
        if bar is not None:
            bar.update(per_iter)
        if step >= next_log or final:
            now = time.time()
            dt = max(now - t_log, 1e-9)
            upd = int(ts.agent.updates)
            row = run.log_train(step, dt, step - step_log, upd - upd_log, now - t0)
            if bar is not None:
                bar.set_postfix(bar_postfix(row, run.last_eval))
            t_log, step_log, upd_log = now, step, upd
            next_log = next_multiple(step, cfg.log_every)
        if step >= next_eval or final:
            do_eval(ts, step)
            next_eval = next_multiple(step, cfg.eval_every)
        if step >= next_ckpt or final:
            run.save(step, (ts, const), int(ts.env_steps), int(ts.agent.updates))
            next_ckpt = next_multiple(step, cfg.checkpoint_every)
    if bar is not None:
        bar.close()
    if stopped_early:
        log(f"stopped at step {step} of {cfg.total_env_steps}: max_wall_s={cfg.max_wall_s} reached")
    if cfg.video_episodes > 0 and write_video is not None:
        rec = jax.device_get(trainer.record(ts, const, jax.random.fold_in(k_eval, -1), make_batch_env))
        video_dir = run_dir / "videos"
        video_dir.mkdir(exist_ok=True)
        write_video(rec["trajectory"], rec["finished_by"], video_dir / f"eval_step{step}.gif")
        log(f"wrote {video_dir}/eval_step{step}.gif")
    run.close()
    return run.finish(step, int(ts.agent.updates), int(ts.env_steps), time.time() - t0,
                      trainer.trace_count, trainer.compile_count, stopped_early)


# ---- CLI -------------------------------------------------------------------------------------
def build_config(argv: list[str] | None = None) -> TrainConfig:
    """--preset NAME picks the defaults (experiments/configs/NAME.json); other flags override.
    With no --preset: 'paper' on an accelerator, 'cpu' otherwise (and says so)."""
    import sys

    import tyro

    from ac3_jax.config import load_preset

    argv = list(sys.argv[1:] if argv is None else argv)
    streams.ensure_xla_flag_if_asked(argv)  # before jax.default_backend() below starts the backend
    preset = None
    for i, a in enumerate(argv):
        if a == "--preset" and i + 1 < len(argv):
            preset = argv[i + 1]
            del argv[i : i + 2]
            break
        if a.startswith("--preset="):
            preset = a.split("=", 1)[1]
            del argv[i]
            break
    if not preset:
        accel = jax.default_backend() != "cpu"
        preset = "paper" if accel else "cpu"
        if not accel:
            print("No accelerator found: using the 'cpu' preset (pass --preset paper to override).")
    base = load_preset(preset)
    return tyro.cli(TrainConfig, default=base, args=argv)


def pop_seeds(argv: list[str]) -> tuple[list[str], list[int] | None]:
    """Takes ``--seeds 0 1 2`` (or ``--seeds=0,1,2``) out of ``argv`` (it is no TrainConfig
    field, so tyro never sees it). Returns (the other arguments, the seeds or None)."""
    out, seeds, i = [], None, 0
    while i < len(argv):
        a = argv[i]
        if a == "--seeds" or a.startswith("--seeds="):
            if seeds is not None:
                raise ValueError("--seeds given twice")
            vals = [v for v in a.split("=", 1)[1].split(",") if v] if "=" in a else []
            i += 1
            while "=" not in a and i < len(argv) and argv[i].lstrip("-").isdigit():
                vals.append(argv[i])
                i += 1
            try:
                seeds = [int(v) for v in vals]
            except ValueError:
                raise ValueError(f"--seeds {vals}: expected integers, e.g. --seeds 0 1 2") from None
            if not seeds:
                raise ValueError("--seeds needs at least one integer, e.g. --seeds 0 1 2")
            if len(set(seeds)) != len(seeds):
                raise ValueError(f"--seeds {seeds} repeats a seed")
            continue
        out.append(a)
        i += 1
    return out, seeds


def build_task(cfg: TrainConfig) -> tuple[Any, Callable[[int], Any], DemoArrays]:
    """The CLI's environment and demos for ``cfg``: (env, make_batch_env, demo arrays)."""
    from envs.core import BatchEnv
    from envs.registry import TASKS, make
    from envs import demo_store

    validate(cfg, tuple(TASKS))
    env_opts = dict(cfg.env_options)
    if cfg.obs == "pixels":
        env_opts.update(obs="pixels", image_size=cfg.image_size)
    env = make(cfg.task, **env_opts)
    demos = demo_store.load_or_generate(cfg.task, cfg.num_demos, cfg.demo_path or None, seed=0,
                                        env_options=env_opts)
    arrays = DemoArrays(**demo_store.to_padded_arrays(demos))
    return env, (lambda n: BatchEnv(env, n)), arrays


def main(argv: list[str] | None = None) -> dict | list[dict]:
    """``--seeds 0 1 2`` (not a config field): the seeds trained in one process, vmapped
    (``ac3_jax.multiseed.train_seeds``), each into the folder ``--seed`` would use (a
    ``--run-dir`` must then hold ``{seed}``); returns one summary per seed. One seed given
    this way is an ordinary run with that ``--seed``."""
    import sys

    argv = list(sys.argv[1:] if argv is None else argv)
    argv, seeds = pop_seeds(argv)
    if seeds is not None and any(a == "--seed" or a.startswith("--seed=") for a in argv):
        raise ValueError("give either --seed or --seeds, not both")
    if seeds is not None and any(a in ("-h", "--help") for a in argv):
        print("--seeds S [S ...]: train these seeds in one process, vmapped (see ac3_jax/multiseed.py)")
    cfg = build_config(argv)
    if seeds is not None and len(seeds) == 1:
        cfg = dataclasses.replace(cfg, seed=seeds[0],
                                  run_dir=cfg.run_dir.replace("{seed}", str(seeds[0])))
    env, make_batch_env, arrays = build_task(cfg)
    print(f"task={cfg.task} method={cfg.method} obs={cfg.obs} preset={cfg.preset} "
          f"device={jax.devices()[0].device_kind} demos={len(arrays.lengths)}"
          + (f" seeds={seeds} (vmapped)" if seeds is not None and len(seeds) > 1 else ""))
    if seeds is not None and len(seeds) > 1:
        from ac3_jax.multiseed import train_seeds

        summaries = train_seeds(cfg, seeds, make_batch_env, arrays)
        print(json.dumps(summaries, indent=2))
        return summaries
    summary = train(cfg, make_batch_env, arrays,
                    write_video=lambda traj, fin, path: write_eval_gif(env, traj, fin, path, cfg.video_size))
    print(json.dumps(summary, indent=2))
    return summary


def main_members(argvs: list[list[str]]) -> list[dict]:
    """The runs of these single-run CLI argvs (each as ``main`` takes it, with ``--seed`` and its
    own ``--run-dir``) trained as one vmapped program (``ac3_jax.multiseed.train_members``: the
    configs may differ only in seed, run folder and agent.nstep); returns their summaries.
    ``experiments.run --vmap-seeds`` calls it for the n-step variants of an ablation."""
    from ac3_jax.multiseed import check_members, train_members

    cfgs = []
    for argv in argvs:
        argv, seeds = pop_seeds(list(argv))
        if seeds is not None:
            raise ValueError("main_members: give each run --seed, not --seeds")
        cfgs.append(build_config(argv))
    check_members(cfgs)  # before the task and demos are built
    env, make_batch_env, arrays = build_task(cfgs[0])
    print(f"task={cfgs[0].task} method={cfgs[0].method} obs={cfgs[0].obs} preset={cfgs[0].preset} "
          f"device={jax.devices()[0].device_kind} demos={len(arrays.lengths)} runs (seed, nstep, "
          f"lambda_q)={[(c.seed, c.agent.nstep, c.agent.lambda_q) for c in cfgs]} (vmapped)")
    summaries = train_members(cfgs, make_batch_env, arrays)
    print(json.dumps(summaries, indent=2))
    return summaries


def write_eval_gif(env, trajectory, finished_by, path: Path, size: int, fps: int = 20) -> None:
    """One GIF per call: the recorded episodes side by side (rows), each row the env's cameras
    at ``size``; an episode's frames stop changing once it has ended."""
    import imageio.v2 as imageio

    from envs.views import render_views

    T = int(np.asarray(finished_by).shape[0])
    active = ~np.asarray(finished_by)  # [T, N]
    last_t = max(1, int(active.any(axis=1).sum()))
    frames = []
    for t in range(min(T, last_t + 1)):
        data_t = jax.tree.map(lambda x: x[t], trajectory)
        views = render_views(env, data_t, size=size)  # [N, cams, S, S, 3]
        rows = [np.concatenate(list(v), axis=1) for v in views]
        frames.append(np.concatenate(rows, axis=0))
    imageio.mimsave(str(path), frames, duration=1.0 / fps, loop=0)


if __name__ == "__main__":
    main()
