"""Demos for training: load the task's demo file or make it with the scripted expert, and pad a
list of demos into the arrays the trainer's demo store takes.

Default file: ``demos/<task>.npz`` (``demos/<task>-<hash of env options>.npz`` with env options).
A file that exists is always loaded through :func:`envs.demos.load`, which refuses another format
version, another task, or a damaged file, so a bad file stops the run instead of being replaced.
"""

from __future__ import annotations

import hashlib
import json
import os
from typing import Any

import jax
import numpy as np

from envs import demos as demo_lib


def default_path(task: str, env_options: dict[str, Any] | None = None) -> str:
    if not env_options:
        return os.path.join("demos", f"{task}.npz")
    h = hashlib.sha1(json.dumps(env_options, sort_keys=True).encode()).hexdigest()[:8]
    return os.path.join("demos", f"{task}-{h}.npz")


def _probe_demos(num: int, seed: int, env_options: dict[str, Any]) -> list[demo_lib.Demo]:
    """probe_countdown has no MJX expert: its demos are its own noise actions."""
    from envs.tasks.probe import ProbeCountdown

    env = ProbeCountdown(**env_options)
    out = []
    for i in range(num):
        key = jax.random.PRNGKey(seed + i)
        s = env.reset(key)
        acts = np.asarray(env.expert_actions(key), np.float32)
        obs, rewards = [s.obs], []
        for t in range(env.length):
            s = env.step(s, acts[t])
            obs.append(s.obs)
            rewards.append(float(s.reward))
        out.append(demo_lib.Demo(
            task="probe_countdown", seed=seed + i,
            obs={k: np.stack([np.asarray(o[k]) for o in obs]) for k in obs[0]},
            actions=acts, rewards=np.asarray(rewards, np.float32), success=bool(s.success),
            config=json.dumps({"task": "probe_countdown", "env_options": env_options}),
        ))
    return out


def load_or_generate(task: str, num_demos: int, path: str | None = None, seed: int = 0,
                     env_options: dict[str, Any] | None = None, verbose: bool = True
                     ) -> list[demo_lib.Demo]:
    env_options = dict(env_options or {})
    if env_options.get("obs") == "state":
        env_options.pop("obs")  # the default: state demos share demos/<task>.npz
    path = path or default_path(task, env_options)
    if os.path.exists(path):
        demos = demo_lib.load(path, task=task)
        if len(demos) < num_demos:
            raise ValueError(f"{path} holds {len(demos)} demos, num_demos={num_demos} asked; "
                             "regenerate it with a larger --num-demos or lower num_demos")
        if verbose:
            print(f"loaded {num_demos} of {len(demos)} demos from {path}")
        return demos[:num_demos]
    if task == "probe_countdown":
        return _probe_demos(num_demos, seed, env_options)
    if verbose:
        print(f"{path} not found: generating {num_demos} demos with the scripted expert")
    demos = demo_lib.generate(task, num_demos=num_demos, seed=seed, env_options=env_options,
                              verbose=verbose)
    demo_lib.save(path, demos)
    return demos


def to_padded_arrays(demos: list[demo_lib.Demo]) -> dict[str, Any]:
    """→ dict(obs={k: [D, L_max+1, ...]}, actions [D, L_max, A], rewards [D, L_max],
    lengths int32 [D], terminated bool [D]) — the fields of ``ac3_jax.train.DemoArrays``.
    Padding repeats the terminal observation (never sampled: the demo store marks it `last`)."""
    lengths = np.array([d.length for d in demos], np.int32)
    lmax = int(lengths.max())
    n, a_dim = len(demos), demos[0].actions.shape[1]
    actions = np.zeros((n, lmax, a_dim), np.float32)
    rewards = np.zeros((n, lmax), np.float32)
    obs = {k: np.zeros((n, lmax + 1) + v.shape[1:], v.dtype) for k, v in demos[0].obs.items()}
    for i, d in enumerate(demos):
        L = d.length
        actions[i, :L] = d.actions
        rewards[i, :L] = d.rewards
        for k in obs:
            obs[k][i, : L + 1] = d.obs[k]
            obs[k][i, L + 1:] = d.obs[k][L]
    # Kept demos succeeded, and success terminates the episode.
    terminated = np.array([bool(d.success) for d in demos], bool)
    return dict(obs=obs, actions=actions, rewards=rewards, lengths=lengths, terminated=terminated)
