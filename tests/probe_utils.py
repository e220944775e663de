"""Helpers for trainer tests: the pure-JAX probe env and demos for it (no MuJoCo)."""

import dataclasses

import jax
import numpy as np

from ac3_jax.config import AgentConfig, NetworkConfig, RewardConfig, TrainConfig
from ac3_jax.train import DemoArrays
from envs.core import BatchEnv
from envs.tasks.probe import ProbeCountdown


def probe_demos(env: ProbeCountdown, num: int, seed: int = 0) -> DemoArrays:
    obs, acts = [], []
    for i in range(num):
        key = jax.random.PRNGKey(seed + i)
        s = env.reset(key)
        a = np.asarray(env.expert_actions(key))
        o = [s.obs]
        for t in range(env.length):
            s = env.step(s, a[t])
            o.append(s.obs)
        assert bool(s.success)
        obs.append({k: np.stack([x[k] for x in o]) for k in o[0]})
        acts.append(a)
    L = env.length
    return DemoArrays(
        obs={k: np.stack([o[k] for o in obs]) for k in obs[0]},
        actions=np.stack(acts).astype(np.float32),
        rewards=np.tile((np.arange(L) == L - 1).astype(np.float32), (num, 1)),
        lengths=np.full(num, L, np.int32),
        terminated=np.ones(num, bool),
    )


def tiny_config(tmp_path, **kw) -> TrainConfig:
    base = TrainConfig(
        task="probe_countdown", num_envs=2, env_steps_per_iter=4, updates_per_iter=4,
        total_env_steps=32, buffer_size=256, eval_every=16, eval_episodes=2, checkpoint_every=16,
        log_every=8, num_demos=2, progress=False, run_dir=str(tmp_path / "run"),
        network=NetworkConfig(hidden=16, gru=16, feature_dim=16, goal_dim=8),
        agent=AgentConfig(batch_size=8, chunk_len=4, nstep=2),
        reward=RewardConfig(goal_resamples=1, goal_epochs=1, goal_batch=32, anchor_interval=4),
    )
    return dataclasses.replace(base, **kw)


def make_benv(length=6):
    env = ProbeCountdown(length=length)
    return env, (lambda n: BatchEnv(env, n))
