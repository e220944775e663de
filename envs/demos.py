"""Demonstrations: generate (scripted expert, batched in MJX, success-filtered), save, load.

A :class:`Demo` holds one successful episode of L control steps: ``obs`` (the obs dict, each
array [L+1, ...]: the reset observation, then one per step, the terminal one last),
``actions`` f32[L, 16], ``rewards`` f32[L], ``success``, the integer ``seed`` that regenerates it
(``jax.random.key(seed)`` -> ``envs.experts.common.rollout``), the task name, the format version
and the generating config (JSON; ``expert_options`` as passed, ``expert_resolved_options`` with
the expert's defaults filled in, e.g. the saucepan expert's ``hand``).

File format (``.npz``, no pickles), version :data:`FORMAT_VERSION`:
  format_version int, task str, config str (JSON), lengths int32[N], seeds int64[N],
  success bool[N], actions f32[N, Lmax, A], rewards f32[N, Lmax], obs/<key> [N, Lmax+1, ...]
  (zero padded past each demo's length).

CLI: ``python -m envs.demos --task saucepan_to_hob --num-demos 10 --out demos/saucepan_to_hob.npz``
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import sys
import time
import zipfile
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

FORMAT_VERSION = 1
_OBS_PREFIX = "obs/"
_REQUIRED = ("format_version", "task", "config", "lengths", "seeds", "success", "actions", "rewards")


@dataclasses.dataclass
class Demo:
    task: str
    seed: int
    obs: dict[str, np.ndarray]  # each [L+1, ...]
    actions: np.ndarray  # f32 [L, A]
    rewards: np.ndarray  # f32 [L]
    success: bool
    config: str  # JSON
    format_version: int = FORMAT_VERSION

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])


def _versions() -> dict[str, str]:
    import mujoco

    out = {"jax": jax.__version__, "mujoco": mujoco.__version__, "numpy": np.__version__}
    try:
        from importlib.metadata import version

        out["mujoco-mjx"] = version("mujoco-mjx")
    except Exception:  # pragma: no cover - metadata missing
        pass
    return out


@functools.lru_cache(maxsize=8)
def _rollout_fn(task: str, env_options_json: str, expert_options_json: str, num_steps: int | None):
    """(env, expert, jit(vmap(rollout))) — cached so tests and repeated calls compile once."""
    from envs.experts import make_expert
    from envs.experts.common import batched_rollout
    from envs.registry import make

    env = make(task, **json.loads(env_options_json))
    expert = make_expert(env, **json.loads(expert_options_json))
    return env, expert, batched_rollout(env, expert, num_steps)


def generate(
    task: str,
    num_demos: int = 10,
    seed: int = 0,
    max_attempts: int | None = None,
    *,
    batch_size: int | None = None,
    env_options: dict[str, Any] | None = None,
    expert_options: dict[str, Any] | None = None,
    num_steps: int | None = None,
    allow_fewer: bool = False,
    verbose: bool = False,
) -> list[Demo]:
    """Run the task's expert on seeds ``seed, seed+1, ...`` in batches of ``batch_size``
    (default ``num_demos``) and keep the first ``num_demos`` episodes whose success fires.
    Raises RuntimeError if ``max_attempts`` (default ``4 * num_demos``) seeds give fewer, unless
    ``allow_fewer`` (then it returns those it got: a way to measure the expert's success rate).
    ``generate.last_stats`` holds attempts / successes of the last call."""
    if num_demos < 1:
        raise ValueError(f"num_demos must be >= 1, got {num_demos}")
    max_attempts = 4 * num_demos if max_attempts is None else int(max_attempts)
    if max_attempts < num_demos:
        raise ValueError(f"max_attempts ({max_attempts}) must be >= num_demos ({num_demos})")
    batch = num_demos if batch_size is None else int(batch_size)
    batch = max(1, min(batch, max_attempts))
    env_opts = json.dumps(env_options or {}, sort_keys=True)
    exp_opts = json.dumps(expert_options or {}, sort_keys=True)
    env, expert, fn = _rollout_fn(task, env_opts, exp_opts, num_steps)
    config = json.dumps(
        {
            "task": task,
            "env": env.config,
            "env_options": json.loads(env_opts),
            "expert_options": json.loads(exp_opts),
            # the options the expert actually ran with (defaults filled in), if it reports them
            "expert_resolved_options": getattr(expert, "options", None),
            "num_steps": num_steps or env.max_episode_steps,
            "base_seed": seed,
            "max_attempts": max_attempts,
            "versions": _versions(),
            "generator": "envs.demos.generate",
        },
        sort_keys=True,
    )
    demos: list[Demo] = []
    attempts = 0
    successes = 0
    while len(demos) < num_demos and attempts < max_attempts:
        seeds = np.arange(seed + attempts, seed + attempts + batch, dtype=np.int64)
        keys = jax.vmap(jax.random.key)(jnp.asarray(seeds, jnp.uint32))
        t0 = time.time()
        traj = jax.device_get(fn(keys))
        n_here = min(batch, max_attempts - attempts)
        for i in range(n_here):
            if not bool(traj["episode_success"][i]):
                continue
            successes += 1
            if len(demos) >= num_demos:
                continue
            length = int(traj["length"][i])
            demos.append(
                Demo(
                    task=task,
                    seed=int(seeds[i]),
                    obs={k: np.asarray(v[i, : length + 1]) for k, v in traj["obs"].items()},
                    actions=np.asarray(traj["action"][i, :length], np.float32),
                    rewards=np.asarray(traj["reward"][i, :length], np.float32),
                    success=True,
                    config=config,
                )
            )
        attempts += n_here
        if verbose:
            print(
                f"[demos] {task}: attempts {attempts}, successes {successes}, kept {len(demos)} "
                f"({time.time() - t0:.1f} s for a batch of {batch})",
                flush=True,
            )
    generate.last_stats = {"attempts": attempts, "successes": successes}
    if len(demos) < num_demos and not allow_fewer:
        raise RuntimeError(
            f"{task}: only {len(demos)} of {num_demos} demos succeeded in {attempts} attempts "
            f"(seeds {seed}..{seed + attempts - 1}); raise max_attempts"
        )
    return demos


generate.last_stats = {}


def save(path: str, demos: list[Demo]) -> None:
    """Write demos (all of one task) to a versioned ``.npz``."""
    if not demos:
        raise ValueError("no demos to save")
    tasks = {d.task for d in demos}
    if len(tasks) != 1:
        raise ValueError(f"demos of several tasks {sorted(tasks)} cannot share a file")
    lengths = np.array([d.length for d in demos], np.int32)
    lmax = int(lengths.max())
    n = len(demos)
    a_dim = demos[0].actions.shape[1]
    actions = np.zeros((n, lmax, a_dim), np.float32)
    rewards = np.zeros((n, lmax), np.float32)
    obs = {k: np.zeros((n, lmax + 1) + v.shape[1:], v.dtype) for k, v in demos[0].obs.items()}
    for i, d in enumerate(demos):
        if set(d.obs) != set(obs):
            raise ValueError("demos disagree on observation keys")
        actions[i, : d.length] = d.actions
        rewards[i, : d.length] = d.rewards
        for k in obs:
            if d.obs[k].shape[0] != d.length + 1:
                raise ValueError(f"demo {i}: obs[{k!r}] has {d.obs[k].shape[0]} steps, expected {d.length + 1}")
            obs[k][i, : d.length + 1] = d.obs[k]
    arrays = {
        "format_version": np.array(FORMAT_VERSION, np.int64),
        "task": np.array(demos[0].task),
        "config": np.array(demos[0].config),
        "lengths": lengths,
        "seeds": np.array([d.seed for d in demos], np.int64),
        "success": np.array([d.success for d in demos], bool),
        "actions": actions,
        "rewards": rewards,
        **{_OBS_PREFIX + k: v for k, v in obs.items()},
    }
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
    os.replace(tmp, path)


def load(path: str, task: str | None = None) -> list[Demo]:
    """Read a demo file; refuse (ValueError) another format version, another task than ``task``
    (when given), or a corrupt / truncated file."""
    if not os.path.exists(path):
        raise FileNotFoundError(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            files = set(z.files)
            missing = [k for k in _REQUIRED if k not in files]
            if missing:
                raise ValueError(f"{path}: not a demo file (missing {missing})")
            data = {k: z[k] for k in z.files}
    except ValueError as e:
        if str(e).startswith(f"{path}:"):
            raise
        raise ValueError(f"{path}: corrupt or truncated demo file ({type(e).__name__}: {e})") from e
    except (zipfile.BadZipFile, EOFError, OSError, KeyError) as e:
        raise ValueError(f"{path}: corrupt or truncated demo file ({type(e).__name__}: {e})") from e

    version = int(data["format_version"])
    if version != FORMAT_VERSION:
        raise ValueError(
            f"{path}: demo format version {version}, but this code reads version {FORMAT_VERSION}; "
            f"regenerate it with `python -m envs.demos --task <task> --out {path}`"
        )
    file_task = str(data["task"])
    if task is not None and file_task != task:
        raise ValueError(f"{path}: demos of task {file_task!r}, expected task {task!r}")
    lengths = data["lengths"].astype(np.int64)
    n = lengths.shape[0]
    obs_keys = sorted(k[len(_OBS_PREFIX) :] for k in data if k.startswith(_OBS_PREFIX))
    lmax = data["actions"].shape[1] if data["actions"].ndim == 3 else -1
    ok = (
        data["actions"].ndim == 3
        and data["actions"].shape[0] == n
        and data["rewards"].shape == (n, lmax)
        and data["seeds"].shape == (n,)
        and data["success"].shape == (n,)
        and bool(np.all((lengths >= 1) & (lengths <= lmax)))
        and len(obs_keys) > 0
        and all(data[_OBS_PREFIX + k].shape[:2] == (n, lmax + 1) for k in obs_keys)
    )
    if not ok:
        raise ValueError(f"{path}: inconsistent array shapes in demo file (corrupt?)")
    config = str(data["config"])
    demos = []
    for i in range(n):
        length = int(lengths[i])
        demos.append(
            Demo(
                task=file_task,
                seed=int(data["seeds"][i]),
                obs={k: data[_OBS_PREFIX + k][i, : length + 1] for k in obs_keys},
                actions=data["actions"][i, :length],
                rewards=data["rewards"][i, :length],
                success=bool(data["success"][i]),
                config=config,
                format_version=version,
            )
        )
    return demos


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Generate scripted-expert demos (success-filtered) as .npz")
    p.add_argument("--task", required=True)
    p.add_argument("--num-demos", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-attempts", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--out", required=True)
    p.add_argument(
        "--allow-fewer",
        action="store_true",
        help="keep going if fewer than --num-demos succeed within --max-attempts (prints the rate)",
    )
    p.add_argument(
        "--expert-options",
        default="{}",
        help='JSON dict for the expert, e.g. \'{"hand": "random"}\' or \'{"human": {}}\' (human-like preset)',
    )
    args = p.parse_args(argv)
    try:
        expert_options = json.loads(args.expert_options)
    except json.JSONDecodeError as e:
        p.error(f"--expert-options is not valid JSON ({e}); expected a dict such as '{{\"hand\": \"right\"}}'")
    if not isinstance(expert_options, dict):
        p.error(f"--expert-options must be a JSON dict, got {args.expert_options!r}")
    t0 = time.time()
    demos = generate(
        args.task,
        num_demos=args.num_demos,
        seed=args.seed,
        max_attempts=args.max_attempts,
        batch_size=args.batch_size,
        allow_fewer=args.allow_fewer,
        expert_options=expert_options,
        verbose=True,
    )
    if not demos:
        print(f"no successful demos of {args.task}; nothing written")
        return 1
    save(args.out, demos)
    st = generate.last_stats
    print(
        f"wrote {len(demos)} demos of {args.task} to {args.out} "
        f"(lengths {[d.length for d in demos]}; {st['successes']}/{st['attempts']} attempts succeeded; "
        f"{time.time() - t0:.0f} s)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
