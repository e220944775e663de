"""Helpers for the Q-value diagnostics notebooks (q_diagnostics, compare_runs).

Reads a run folder written by ``ac3_jax.train`` (config.json, metrics.jsonl, checkpoints/),
computes the return bound and the explosion flag, restores the latest checkpoint and probes the
critic around the actor's chunk on demo states. Plotting stays in the notebooks.

Return bound. Per-step rewards are at most r_max = max(1, reward.bonus) (task reward ∈ {0, 1};
the anchor reward a, or a·t/L for 'linear', replaces it on non-terminal steps), so every
discounted return is ≤ r_max / (1 − γ): a TD target above that is impossible for any policy and
flags a diverging critic ("exploded"). A tighter bound that uses the reward's structure (success
once, at the terminal step; the anchor reward only every K steps) is
    tight = 1 + a / (1 − γ^K)   (shaping on),   1   (shaping 'none'),
reported as a warning only.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np


# ---- paths -----------------------------------------------------------------------------------
def repo_root() -> Path:
    """$AC3_JAX_ROOT, else the first folder at or above this file / the cwd holding ac3_jax/."""
    env = os.environ.get("AC3_JAX_ROOT")
    if env:
        return Path(env).resolve()
    for start in (Path(__file__).resolve().parent, Path.cwd().resolve()):
        for p in (start, *start.parents):
            if (p / "ac3_jax").is_dir() and (p / "envs").is_dir():
                return p
    raise RuntimeError("cannot find the ac3-jax repository root; set AC3_JAX_ROOT")


def setup_path() -> Path:
    root = repo_root()
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    return root


def resolve_run_dir(run_dir: str | os.PathLike) -> Path:
    """An absolute path as is; a relative one against the cwd, else against the repo root."""
    p = Path(run_dir).expanduser()
    if p.is_absolute() or p.exists():
        return p.resolve()
    q = repo_root() / p
    return q.resolve() if q.exists() else p.resolve()


# ---- config and metrics ----------------------------------------------------------------------
def load_config(run_dir: Path):
    setup_path()
    from ac3_jax.config import from_dict

    path = Path(run_dir) / "config.json"
    if not path.exists():
        raise FileNotFoundError(f"{run_dir} is not a run folder of ac3_jax.train (no config.json)")
    d = json.loads(path.read_text())
    return from_dict(d)


def load_metrics(run_dir: Path) -> dict[str, dict[str, np.ndarray]]:
    """{kind: {key: f64 array}} from metrics.jsonl, 'step' sorted; a key a row lacks is NaN.
    A resumed run may repeat steps: the last row of each step wins.
    The writer stores non-finite values as null: those are NaN here too, and
    ``out["_null"][kind][key]`` (bool array) marks them, so a NaN/inf critic is not mistaken
    for a metric that was never logged."""
    setup_path()
    from ac3_jax.metrics import read_jsonl

    rows = read_jsonl(Path(run_dir) / "metrics.jsonl")
    out: dict[str, Any] = {"_null": {}}
    for kind in sorted({r.get("kind", "") for r in rows}):
        by_step: dict[int, dict] = {}
        for r in rows:
            if r.get("kind") == kind:
                by_step[int(r["step"])] = r
        ordered = [by_step[s] for s in sorted(by_step)]
        keys = sorted({k for r in ordered for k in r if k != "kind"})
        out[kind] = {
            k: np.array([np.nan if r.get(k) is None else float(r[k]) for r in ordered], np.float64)
            for k in keys
        }
        out["_null"][kind] = {k: np.array([k in r and r[k] is None for r in ordered], bool)
                              for k in keys}
    return out


def series(metrics: dict, kind: str, key: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps, values) of one metric; empty arrays when the run never logged it."""
    m = metrics.get(kind, {})
    if key not in m:
        return np.zeros(0), np.zeros(0)
    return m["step"], m[key]


def has(metrics: dict, kind: str, key: str) -> bool:
    _, v = series(metrics, kind, key)
    return bool(np.isfinite(v).any())


def return_bounds(cfg) -> dict[str, float]:
    """r_max, bound = r_max/(1−γ) (the explosion threshold) and the tighter structural bound."""
    g = float(cfg.agent.gamma)
    shaped = cfg.reward.shaping != "none"
    a = float(cfg.reward.bonus) if shaped else 0.0
    r_max = max(1.0, a)
    bound = r_max / (1.0 - g) if g < 1.0 else math.inf
    if shaped and a > 0:
        gk = g ** int(cfg.reward.anchor_interval)
        tight = 1.0 + a / (1.0 - gk) if gk < 1.0 else math.inf
    else:
        tight = 1.0
    return {"gamma": g, "r_max": r_max, "bound": bound, "tight_bound": tight}


def explosion(steps: np.ndarray, values: np.ndarray, bound: float,
              null: np.ndarray | None = None) -> dict[str, Any]:
    """Rows where ``values`` (target-Q max) exceed ``bound``; ±inf and rows the writer logged as
    null (non-finite, ``null`` mask) count as exceeding, NaN alone (not logged) does not."""
    v = np.asarray(values, np.float64)
    over = np.isinf(v) | (np.isfinite(v) & (v > bound))
    if null is not None and len(null) == len(v):
        over |= np.asarray(null, bool)
    idx = np.flatnonzero(over)
    return {
        "exploded": bool(idx.size),
        "first_step": int(steps[idx[0]]) if idx.size else None,
        "mask": over,
        "num_rows_over": int(idx.size),
    }


def tail_mean(x: np.ndarray, frac: float = 0.25) -> float:
    """Mean of the finite values in the last ``frac`` of the rows (at least one row)."""
    x = np.asarray(x, np.float64)
    if x.size == 0:
        return float("nan")
    k = max(1, int(math.ceil(frac * x.size)))
    t = x[-k:]
    t = t[np.isfinite(t)]
    return float(t.mean()) if t.size else float("nan")


def last_finite(x: np.ndarray) -> float:
    x = np.asarray(x, np.float64)
    f = x[np.isfinite(x)]
    return float(f[-1]) if f.size else float("nan")


def safe_ratio(a: float, b: float) -> float:
    return float(a / b) if np.isfinite(a) and np.isfinite(b) and b > 0 else float("nan")


def default_label(cfg, run_dir: Path) -> str:
    a = cfg.agent
    return f"{Path(run_dir).name} (n={a.nstep}, C={a.chunk_len})"


def jsonable(x: Any) -> Any:
    """Floats that are not finite become None; numpy scalars and arrays become Python values."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    if isinstance(x, Path):
        return str(x)
    return x


def write_json(path: Path, obj: Any) -> None:
    """``obj`` as JSON (non-finite floats as null), creating the parent folders."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(jsonable(obj), indent=2))


# ---- checkpoint ------------------------------------------------------------------------------
@dataclasses.dataclass
class Restored:
    cfg: Any
    trainer: Any
    ts: Any  # TrainState
    const: Any  # Constants
    step: int
    meta: dict


def _build_env_and_demos(cfg, root: Path):
    """The env factory and demos exactly as ``ac3_jax.train.main`` builds them (relative demo
    paths are resolved from the repo root, where training runs)."""
    from envs import demo_store
    from envs.core import BatchEnv
    from envs.registry import make

    from ac3_jax.train import DemoArrays

    env_opts = dict(cfg.env_options)
    if cfg.obs == "pixels":
        env_opts.update(obs="pixels", image_size=cfg.image_size)
    env = make(cfg.task, **env_opts)
    cwd = os.getcwd()
    os.chdir(root)
    try:
        demos = demo_store.load_or_generate(cfg.task, cfg.num_demos, cfg.demo_path or None, seed=0,
                                            env_options=env_opts, verbose=False)
    finally:
        os.chdir(cwd)
    return (lambda n: BatchEnv(env, n)), DemoArrays(**demo_store.to_padded_arrays(demos))


def abstract_target(trainer, cfg, demos, key):
    """Shapes and dtypes of ``trainer.init(key)[:2]`` without running it: the goal-net
    pre-training is skipped (the goal bank's shape is [Σ(L+1), goal_dim])."""
    import jax
    import jax.numpy as jnp

    from ac3_jax import goal

    ts, const, _ = jax.eval_shape(trainer.init, key)
    if cfg.method == "ac3" and cfg.reward.shaping != "none":
        lengths = np.asarray(demos.lengths)
        obs = {k: jnp.asarray(v) for k, v in demos.obs.items()}
        bank = jax.eval_shape(
            lambda p, norm: goal.latent_bank(trainer.goal_apply, p, obs, lengths, norm),
            const.goal_params, const.obs_norm,
        )
        const = const.replace(goal_bank=bank)
    return ts, const


def restore_latest(run_dir: Path, step: int | None = None) -> Restored:
    """Restore the latest (or the given) checkpoint of a run into its TrainState and Constants."""
    root = setup_path()
    import jax

    from ac3_jax.checkpoint import Checkpointer
    from ac3_jax.train import Trainer

    run_dir = Path(run_dir)
    cfg = load_config(run_dir)
    # The trainer built with shaping 'none' has the same state structure (the reward config
    # changes no shapes) and its init traces without the goal-net pre-training loop.
    cfg_probe = dataclasses.replace(cfg, reward=dataclasses.replace(cfg.reward, shaping="none"),
                                    progress=False)
    mk, demos = _build_env_and_demos(cfg, root)
    trainer = Trainer(cfg_probe, mk, demos)
    target = abstract_target(trainer, cfg, demos, jax.random.PRNGKey(cfg.seed))
    ckpt = Checkpointer(run_dir / "checkpoints")
    try:
        step = ckpt.latest_step() if step is None else step
        (ts, const), meta = ckpt.restore(target, step)
    finally:
        ckpt.close()
    return Restored(cfg=cfg, trainer=trainer, ts=ts, const=const, step=int(step), meta=meta)


# ---- critic probes on demo states -------------------------------------------------------------
def demo_states(const, max_states: int, seed: int = 0) -> tuple[dict, np.ndarray]:
    """Up to ``max_states`` demo states (rows with last == False), drawn without replacement.
    Returns (obs dict [N, ...] as stored, index int [N, 2] of (row t, demo d))."""
    last = np.asarray(const.demos.last)  # [T, D]
    idx = np.argwhere(~last)
    if idx.size == 0:
        raise ValueError("the demo store holds no non-terminal rows")
    if len(idx) > max_states:
        rng = np.random.default_rng(seed)
        idx = idx[np.sort(rng.choice(len(idx), max_states, replace=False))]
    obs = {k: np.asarray(v)[idx[:, 0], idx[:, 1]] for k, v in const.demos.obs.items()}
    return obs, idx


def demo_chunks(const, idx: np.ndarray, chunk_len: int) -> np.ndarray:
    """Executed demo chunks a_t..a_{t+C-1} for rows idx (padded with the demo's last action,
    as replay does) → f32 [N, C, A]."""
    act = np.asarray(const.demos.action)  # [T, D, A]
    last = np.asarray(const.demos.last)
    L = (~last).sum(0)  # actions per demo (rows 0..L-1)
    t = idx[:, 0][:, None] + np.arange(chunk_len)[None]
    t = np.minimum(t, (L[idx[:, 1]] - 1)[:, None])
    return act[t, idx[:, 1][:, None]].astype(np.float32)


def demo_returns(const, gamma: float) -> np.ndarray:
    """Discounted return from every demo row with the trainer's shaped reward
    (r' = task reward on terminal rows, the stored intrinsic reward elsewhere) → f32 [T, D]
    (0 on terminal/padding rows; a truncated demo's sum stops at its end: no bootstrap)."""
    rew = np.asarray(const.demos.reward, np.float64)
    intr = np.asarray(const.demos.intrinsic, np.float64)
    term = np.asarray(const.demos.terminated)
    last = np.asarray(const.demos.last)
    r = np.where(term, rew, intr) * ~last
    G = np.zeros_like(r)
    acc = np.zeros(r.shape[1])
    for t in range(r.shape[0] - 1, -1, -1):
        acc = r[t] + gamma * acc * ~(term[t] | last[t])
        G[t] = np.where(last[t], 0.0, acc)
    return G.astype(np.float32)


class CriticProbe:
    """Jitted min-Q of the twin critics on normalised demo states and its action gradient."""

    def __init__(self, restored: Restored, obs: dict):
        import jax
        import jax.numpy as jnp

        r = restored
        self.tr, self.ts = r.trainer, r.ts
        self.C = r.cfg.agent.chunk_len
        self.n = r.cfg.agent.nstep
        nobs = self.tr.policy_obs(r.const.obs_norm({k: jnp.asarray(v) for k, v in obs.items()}), None)
        self.nobs = nobs
        agent = self.tr.agent
        self._actor = jax.jit(agent.actor_apply)
        self._q = jax.jit(lambda p, o, a: agent.critic_apply(p, o, a).min(0))
        self._g = jax.jit(jax.grad(lambda a, p, o: agent.critic_apply(p, o, a).min(0).sum()))
        self.pi = np.asarray(self._actor(self.ts.agent.actor, nobs))  # [N, C, A]
        self.N, _, self.A = self.pi.shape

    def q(self, actions: np.ndarray, nobs=None) -> np.ndarray:
        return np.asarray(self._q(self.tr.agent.critic_view(self.ts.agent), self.nobs if nobs is None else nobs,
                                  np.asarray(actions, np.float32)))

    def grad(self, actions: np.ndarray) -> np.ndarray:
        """dQ/dA [N, C, A] (min over the twins, per state)."""
        return np.asarray(self._g(np.asarray(actions, np.float32), self.tr.agent.critic_view(self.ts.agent), self.nobs))

    def perturbation_curves(self, eps: np.ndarray, num_dirs: int = 4, seed: int = 0) -> dict:
        """Q(s, clip(π(s) + ε·u, −1, 1)) − Q(s, π(s)) for a random direction u of unit Frobenius
        norm over the chunk head (first n actions) or the tail (the rest), ``num_dirs``
        directions per state. Returns per region: mean and std over states of the signed ΔQ and
        the mean |ΔQ| (each state's value averaged over its directions), for every ε."""
        import jax

        rng = np.random.default_rng(seed)
        K, N, C, A, n = num_dirs, self.N, self.C, self.A, self.n
        nobs_k = jax.tree.map(lambda x: np.repeat(np.asarray(x), K, 0), self.nobs)
        pi_k = np.repeat(self.pi, K, 0)  # [N*K, C, A]
        q0 = self.q(pi_k, nobs_k).reshape(N, K)  # same batch as the perturbed calls: ΔQ(0) = 0
        out = {"eps": np.asarray(eps, np.float64), "q_pi_mean": float(q0.mean())}
        regions = {"head": np.arange(C) < n, "tail": np.arange(C) >= n}
        for name, sel in regions.items():
            if not sel.any():
                continue
            u = rng.standard_normal((N * K, C, A)) * sel[None, :, None]
            u /= np.sqrt((u**2).sum((1, 2), keepdims=True))
            d_signed, d_std, d_abs = [], [], []
            for e in eps:
                q = self.q(np.clip(pi_k + e * u, -1.0, 1.0), nobs_k).reshape(N, K)
                dq = q - q0
                d_signed.append(dq.mean(1).mean())
                d_std.append(dq.mean(1).std())
                d_abs.append(np.abs(dq).mean())
            out[name] = {"dq_mean": np.array(d_signed), "dq_std": np.array(d_std),
                         "dq_abs": np.array(d_abs)}
        return out

    def position_sensitivity(self, eps: float = 0.5, num_dirs: int = 4, seed: int = 1) -> dict:
        """Per chunk position k: mean ‖dQ/da_k‖ at π(s), and mean |ΔQ| when only a_k moves by
        ε along a random unit direction (clipped to [−1, 1])."""
        import jax

        rng = np.random.default_rng(seed)
        K, N, C, A = num_dirs, self.N, self.C, self.A
        g = self.grad(self.pi)
        gnorm = np.sqrt((g**2).sum(-1)).mean(0)  # [C]
        nobs_k = jax.tree.map(lambda x: np.repeat(np.asarray(x), K, 0), self.nobs)
        pi_k = np.repeat(self.pi, K, 0)
        q0 = self.q(pi_k, nobs_k).reshape(N, K)
        dabs = []
        for k in range(C):
            u = np.zeros((N * K, C, A))
            v = rng.standard_normal((N * K, A))
            u[:, k] = v / np.linalg.norm(v, axis=-1, keepdims=True)
            q = self.q(np.clip(pi_k + eps * u, -1.0, 1.0), nobs_k).reshape(N, K)
            dabs.append(np.abs(q - q0).mean())
        return {"eps": float(eps), "grad_norm": gnorm, "dq_abs": np.array(dabs)}
