"""Several seeds of one config trained in one process: their train states stacked on a leading
seed axis and run through one jitted ``jax.vmap`` of the trainer's iteration and evaluator.
More generally (``train_members``), runs whose configs differ only in the seed, the run folder,
``agent.nstep`` and ``agent.lambda_q``: n is then a traced per-run value (``train.Hyper``) over a
window of ``agent.chunk_len`` steps masked to k < n, so the n-C ablation's C = 16 variants share
a program, and so does a λ_Q sweep (λ_Q traced: the actor loss always has its Q term).

On a GPU one update at batch 256 is about half pass latency (experiments/NOTES.md), so S seeds
in one vmapped program cost far less than S processes: on an H100, 3 seeds ran 1.51× one
seed's update rate, while processes side by side time-slice the GPU for no gain
(experiments/results/concurrency_2026-12-15/). The memory
is S train states (the replay buffers above all), plus, while they are stacked at the start,
S more copies of the largest leaf.

Seed s here is the same run as ``train(dataclasses.replace(cfg, seed=s))``: the same key
derivation (``PRNGKey(s)`` split into init and eval keys), the same ``Trainer.init``, the same
iteration (vmap may reorder float reductions, so losses agree to float rounding, not bit for
bit), the same schedules. Each seed writes its own run folder, laid out as a single run's
(config.json with its seed, metrics.jsonl/CSV/TensorBoard with the same rows, checkpoints of its
own slice of the state, summary.json with ``"vmapped_seeds": S`` added — S counts the runs of
the program, whatever they differ in), so the diagnostics, ``experiments.run``'s readers and
``train(resume=True)`` of one seed work on it. Shared by all seeds: the wall clock (time/*,
wall_s, max_wall_s), the progress bar. No videos. A run with its own n is likewise
``train(its config)``: the same draws (the start window is max(C, n) = C either way), its n-step
rewards padded with zeros to C steps, so losses agree to float rounding.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from ac3_jax.config import TrainConfig, validate
from ac3_jax.metrics import to_python
from ac3_jax.train import (DemoArrays, Hyper, RunLog, Trainer, bar_postfix, next_multiple,
                           StartupClock, precompile_async, per_iteration, progress_step,
                           start_schedules)

MEMBER_FIELDS = ("seed", "run_dir", "agent.nstep", "agent.lambda_q")
"""The config fields in which the runs of one vmapped program may differ."""


def seed_configs(cfg: TrainConfig, seeds: list[int],
                 run_dirs: list[Path] | None = None) -> list[TrainConfig]:
    """One config per seed: ``cfg`` with that seed, and its run folder: ``run_dirs[i]``, else
    ``cfg.run_dir`` with ``{seed}`` replaced, else the folder a single run of that seed uses
    (``resolved_run_dir``: runs/<task>-<method>-s<seed>; run_dir stays empty in its config)."""
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("train_seeds: no seeds given")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"train_seeds: seeds {seeds} repeat a seed")
    if run_dirs is not None and len(run_dirs) != len(seeds):
        raise ValueError(f"train_seeds: {len(run_dirs)} run_dirs for {len(seeds)} seeds")
    out = []
    for i, s in enumerate(seeds):
        if run_dirs is not None:
            run_dir = str(run_dirs[i])
        elif "{seed}" in cfg.run_dir:
            run_dir = cfg.run_dir.replace("{seed}", str(s))
        elif cfg.run_dir and len(seeds) > 1:
            raise ValueError(f"run_dir={cfg.run_dir!r} is one folder for seeds {seeds}; put "
                             "{seed} in it (e.g. runs/x-s{seed}) or pass run_dirs")
        else:
            run_dir = cfg.run_dir
        out.append(dataclasses.replace(cfg, seed=s, run_dir=run_dir))
    _check_folders(out)
    return out


def _check_folders(cfgs: list[TrainConfig]) -> None:
    dirs = [c.resolved_run_dir().resolve() for c in cfgs]
    if len(set(dirs)) != len(dirs):
        raise ValueError(f"vmapped runs (seeds {[c.seed for c in cfgs]}) would share run folders "
                         f"{[str(d) for d in dirs]}")


def _leaves(cfg: Any, prefix: str = "") -> dict[str, Any]:
    """{dotted field name: value} of a config, nested config groups flattened."""
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out.update(_leaves(v, f"{prefix}{f.name}."))
        else:
            out[prefix + f.name] = v
    return out


def check_members(cfgs: list[TrainConfig]) -> None:
    """ValueError unless the configs agree on every field but ``MEMBER_FIELDS``; the message
    names each differing field with its values per run."""
    if not cfgs:
        raise ValueError("train_members: no configs given")
    flat = [_leaves(c) for c in cfgs]
    diff = [k for k in flat[0] if k not in MEMBER_FIELDS and any(f[k] != flat[0][k] for f in flat)]
    if diff:
        raise ValueError("vmapped runs must agree on every config field but "
                         f"{', '.join(MEMBER_FIELDS)}; they differ in "
                         + "; ".join(f"{k} ({[f[k] for f in flat]})" for k in diff))
    _check_folders(cfgs)


def stack(trees: list[Any]) -> Any:
    """S pytrees of one structure → one pytree, each leaf stacked on a new leading axis (as
    ``jax.tree.map(lambda *x: jnp.stack(x), *trees)``, but from the flat leaf lists: the
    treedefs of MJX states hold static NumPy fields and need not compare equal). ``trees`` is
    emptied and every seed's leaf dropped once stacked, so that the peak memory stays near the
    S states plus S copies of one leaf (given the caller keeps no other references)."""
    treedef = jax.tree.structure(trees[0])
    flat = [jax.tree.leaves(t) for t in trees]
    trees.clear()
    if len({len(f) for f in flat}) != 1:
        raise ValueError(f"stack: the trees have {sorted({len(f) for f in flat})} leaves")
    out = []
    for j in range(len(flat[0])):
        out.append(jnp.stack([f[j] for f in flat]))
        for f in flat:
            f[j] = None
    return jax.tree.unflatten(treedef, out)


def unstack(tree: Any, i: int) -> Any:
    """Seed ``i``'s slice of a stacked pytree (the structure a single run saves)."""
    return jax.tree.map(lambda x: x[i], tree)


def _resume_decision(cfgs: list[TrainConfig], runs: list[RunLog]) -> bool:
    """Whether to restore every seed from its checkpoint (all at one step; else ValueError).
    Without resume a folder with checkpoints is refused, as ``train`` refuses it."""
    latest = [r.latest_step() for r in runs]
    if not cfgs[0].resume:
        for r in runs:
            r.refuse_overwrite()
        return False
    if all(s is None for s in latest):
        return False
    if any(s is None for s in latest) or len(set(latest)) != 1:
        found = ", ".join(f"{r.run_dir} (seed {c.seed}): "
                          f"{'no checkpoint' if s is None else f'step {s}'}"
                          for c, r, s in zip(cfgs, runs, latest))
        raise ValueError("--resume of vmapped seeds needs every seed's folder at the same latest "
                         f"checkpoint step, found {found}. Resume them as single runs (--seed) "
                         "or group the seeds by step")
    return True


def train_seeds(cfg: TrainConfig, seeds: list[int], make_batch_env: Callable[[int], Any],
                demos: DemoArrays, log: Callable[[str], None] = print,
                run_dirs: list[Path] | None = None) -> list[dict]:
    """Trains (or resumes, with ``cfg.resume``) the runs of ``cfg`` with these seeds as one
    vmapped program; returns their summaries in the order of ``seeds`` (each also written as
    that seed's summary.json). ``run_dirs``: the seeds' folders (default: see seed_configs)."""
    return train_members(seed_configs(cfg, seeds, run_dirs), make_batch_env, demos, log)


def member_hyper(cfgs: list[TrainConfig]) -> Hyper | None:
    """The traced per-run values of these runs: n when their agent.nstep differ, λ_Q when their
    agent.lambda_q differ (each an [S] array), None when neither does (the static config)."""
    nsteps = [c.agent.nstep for c in cfgs]
    lams = [c.agent.lambda_q for c in cfgs]
    nstep = jnp.asarray(nsteps, jnp.int32) if len(set(nsteps)) > 1 else None
    lambda_q = jnp.asarray(lams, jnp.float32) if len(set(lams)) > 1 else None
    if nstep is None and lambda_q is None:
        return None
    return Hyper(nstep=nstep, lambda_q=lambda_q)


def train_members(cfgs: list[TrainConfig], make_batch_env: Callable[[int], Any],
                  demos: DemoArrays, log: Callable[[str], None] = print) -> list[dict]:
    """Trains (or resumes, with ``resume``) these runs as one vmapped program; returns their
    summaries in order (each also written as that run's summary.json, config.json its own
    config). The configs may differ only in ``MEMBER_FIELDS`` (else ValueError naming the
    fields). Runs of one n use the config's static n (the seeds program of ``train_seeds``); runs
    that differ in n take it as a traced ``Hyper`` over a window of agent.chunk_len steps, and
    runs that differ in λ_Q take it traced too (``member_hyper``; with a traced λ_Q the actor
    loss always computes its Q term, so a member with λ_Q = 0 logs ``actor/q_pi`` where its
    single run would not)."""
    check_members(cfgs)
    for c in cfgs:
        validate(c)  # the trainer validates the first; n must fit each run's chunk
    cfg, S = cfgs[0], len(cfgs)
    trainer = Trainer(cfg, make_batch_env, demos)
    hyper = member_hyper(cfgs)
    runs = [RunLog(c) for c in cfgs]
    resume = _resume_decision(cfgs, runs)  # before the (slow) inits
    if cfg.video_episodes > 0:
        log(f"video_episodes={cfg.video_episodes}: no videos with vmapped seeds (train one seed "
            "with --seed for them)")
    keys = [jax.random.split(jax.random.PRNGKey(c.seed)) for c in cfgs]  # (k_init, k_eval), as train()
    k_evals = [k[1] for k in keys]

    t0 = time.time()
    clock = StartupClock()
    # The goal nets are pre-trained only after the background compiles have started (as in
    # train()): these need only the shapes, which the initial parameters and zero banks have.
    states, infos, goal_inits = [], [], []
    for run, (k_init, _) in zip(runs, keys):
        state_i = trainer.init(k_init, pretrain_goal=False)
        clock.mark("init")
        infos.append(state_i[2])
        state_i = state_i[:2]
        if resume:  # the checkpoint brings the trained goal net and bank
            state_i = run.restore(state_i, log)
            clock.mark("restore")
        elif trainer.uses_goal:
            goal_inits.append((state_i[1].goal_params, state_i[1].obs_norm))
        states.append(state_i)
        del state_i
    ts, const = stack(states)  # every leaf [S, ...]; ts is donated to each iteration
    clock.mark("stack")

    per_iter = per_iteration(cfg)
    env_h, upd_h = (np.asarray(x) for x in jax.device_get((ts.env_steps, ts.agent.updates)))
    starts = {progress_step(cfg, int(e), int(u)) for e, u in zip(env_h, upd_h)}
    if len(starts) != 1:
        raise ValueError(f"train_members: the runs start from different steps {sorted(starts)}")
    step = starts.pop()
    next_eval, next_ckpt, next_log, bar = start_schedules(cfg, step)

    def eval_keys(step):
        return jnp.stack([jax.random.fold_in(k, step) for k in k_evals])

    pre = pre_eval = None
    if cfg.precompile:  # in train()'s order: the evaluator, then the iteration
        pre_eval, pre = precompile_async(
            [("precompile-eval", trainer.vmapped_eval_jit(),
              trainer.eval_args(ts, const, eval_keys(step))),
             ("precompile", trainer.vmapped_jit(), (ts, const, hyper))], log)
        clock.mark("lower")  # tracing both programs, in this thread (their compiles run on)
    if goal_inits:  # one seed after another, each as train() would
        params, banks = [], []
        for info, (k_init, _), (p0, norm) in zip(infos, keys, goal_inits):
            p, b, ginfo = trainer.pretrain_goal(k_init, p0, norm)
            params.append(p)
            banks.append(b)
            info.update(ginfo)
        goal_inits.clear()
        const = const.replace(goal_params=stack(params), goal_bank=stack(banks))
        clock.mark("goal pre-training")
    for run, info in zip(runs, infos):
        run.open(info)
    t_log, step_log, upd_log = time.time(), step, [int(u) for u in upd_h]

    def per_seed(m: dict) -> list[dict[str, float]]:
        m = jax.device_get(m)
        return [to_python({k: v[i] for k, v in m.items()}) for i in range(S)]

    def do_eval(ts, step):
        for run, m in zip(runs, per_seed(trainer.vmapped_evaluate(ts, const, eval_keys(step)))):
            run.log_eval(step, m, time.time() - t0)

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
        ts, m = trainer.vmapped_iteration(ts, const, hyper)  # the old ts is donated: never reuse it
        step += per_iter
        stopped_early = cfg.max_wall_s > 0 and time.time() - t0 > cfg.max_wall_s
        final = step >= cfg.total_env_steps or stopped_early
        for run, mi in zip(runs, per_seed(m)):
            run.add(mi)
        clock.finish(log)
        if bar is not None:
            bar.update(per_iter)
        if step >= next_log or final:
            now = time.time()
            dt = max(now - t_log, 1e-9)
            upd = [int(u) for u in jax.device_get(ts.agent.updates)]
            rows = [run.log_train(step, dt, step - step_log, u - u0, now - t0)
                    for run, u, u0 in zip(runs, upd, upd_log)]
            if bar is not None:
                post = bar_postfix(rows[0], runs[0].last_eval)
                succ = [r.last_eval.get("eval/success_rate") for r in runs]
                succ = [s for s in succ if s is not None]
                post["succ"] = f"{np.mean(succ):.2f}" if succ else "nan"  # mean over seeds
                post["seeds"] = S
                bar.set_postfix(post)
            t_log, step_log, upd_log = now, step, upd
            next_log = next_multiple(step, cfg.log_every)
        if step >= next_eval or final:
            do_eval(ts, step)
            next_eval = next_multiple(step, cfg.eval_every)
        if step >= next_ckpt or final:
            env_h, upd_h = jax.device_get((ts.env_steps, ts.agent.updates))
            for i, run in enumerate(runs):
                run.save(step, unstack((ts, const), i), int(env_h[i]), int(upd_h[i]))
            next_ckpt = next_multiple(step, cfg.checkpoint_every)
    if bar is not None:
        bar.close()
    if stopped_early:
        log(f"stopped at step {step} of {cfg.total_env_steps}: max_wall_s={cfg.max_wall_s} reached")
    env_h, upd_h = jax.device_get((ts.env_steps, ts.agent.updates))
    for run in runs:
        run.close()
    return [run.finish(step, int(upd_h[i]), int(env_h[i]), time.time() - t0,
                       trainer.vmapped_trace_count, trainer.vmapped_compile_count, stopped_early,
                       vmapped_seeds=S)
            for i, run in enumerate(runs)]
