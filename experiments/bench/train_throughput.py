"""AC3 training throughput: gradient updates/s (pure update loop, jitted scan of U updates) at
several batch sizes, and env steps/s + updates/s of the full collect-and-update iteration.

  python experiments/bench/train_throughput.py --task saucepan_to_hob --batch-sizes 256 1024 2048

Writes experiments/results/train_throughput.json (device, jax version, date, command, XLA_FLAGS).
Each update-only row also has ``kernels_per_update`` (launches in the compiled scan body, see
``hlo_stats.py``; a nested loop counts once) and ``us_per_kernel`` (time per update divided by
it). ``xla_flags.py`` runs this script under several XLA flag settings.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import jax

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from ac3_jax import member_conv, networks  # noqa: E402
from ac3_jax.config import AgentConfig, NetworkConfig, RewardConfig, load_preset  # noqa: E402
from ac3_jax.multiseed import stack, unstack  # noqa: E402
from ac3_jax.train import DemoArrays, Trainer  # noqa: E402
from experiments.bench.hlo_stats import kernel_stats  # noqa: E402


def build(task: str, preset: str, overrides: dict, env_options: dict):
    from envs import demo_store
    from envs.core import BatchEnv
    from envs.registry import make

    cfg = load_preset(preset)
    cfg = dataclasses.replace(cfg, task=task, progress=False, env_options=env_options, **overrides)
    env = make(task, **env_options)
    demos = demo_store.load_or_generate(task, cfg.num_demos, None, seed=0, env_options=env_options)
    arrays = DemoArrays(**demo_store.to_padded_arrays(demos))
    return cfg, env, arrays, (lambda n: BatchEnv(env, n))


def time_updates(trainer: Trainer, ts, const, n_updates: int, repeats: int, seeds: int = 1,
                 hlo_path: str | None = None, profile_dir: str | None = None) -> dict:
    """``seeds`` > 1: that many copies of the state stacked and the scan vmapped over them, as
    ``--vmap-seeds`` trains (updates_per_s is then per seed). ``profile_dir``: one more call of
    the scan under ``jax.profiler.trace`` there, read out by ``trace_stats`` into ``profile``."""
    def run(ts, const):
        tables = trainer._tables(ts.online, const)

        ts, m = trainer._updates(ts, const, tables, n_updates)  # the trainer's own update scan
        return ts, m["critic/loss"] if "critic/loss" in m else m["actor/loss"]

    if seeds > 1:
        ts, const = stack([(ts, const) for _ in range(seeds)])
        f = jax.jit(jax.vmap(run), donate_argnums=(0,))
    else:
        f = jax.jit(run, donate_argnums=(0,))
    t0 = time.perf_counter()
    f = f.lower(ts, const).compile()  # ahead of time, so the optimised HLO can be counted
    hlo = f.as_text()
    kernels = kernel_stats(hlo)
    if hlo_path:  # the optimised HLO, for counting what the launches are off the device
        Path(hlo_path).parent.mkdir(parents=True, exist_ok=True)
        Path(hlo_path).write_text(hlo)
    ts, l = f(ts, const)
    jax.block_until_ready(l)
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ts, l = f(ts, const)
        jax.block_until_ready(l)
        times.append(time.perf_counter() - t0)
    best = min(times)
    prof = None
    if profile_dir:
        from experiments.bench.trace_stats import profile_call

        # a trace that cannot be read (no CUPTI, say) gives {"error": ...} and keeps the row;
        # one that cannot even start has not run the scan, so ts is still whole
        try:
            prof, (ts, l) = profile_call(f, (ts, const), n_updates * seeds, profile_dir, hlo)
        except Exception as e:  # noqa: BLE001
            prof = {"error": f"{type(e).__name__}: {e}"[:500]}
    # The scan's body is one update: its launches (+ the loop condition's) run one after the
    # other, so time per update / launches is the mean cost of one (experiments/bench/hlo_stats.py).
    # With train.presample_block the largest body is the inner scan's update, without the
    # block's sampling (in the outer body, once per block).
    body = kernels["while_bodies"][0] if kernels["while_bodies"] else None
    per_update = body["launches"] + body["condition_launches"] if body else None
    return {"compile_s": compile_s, "updates_per_s": n_updates / best,
            "ms_per_update": 1e3 * best / n_updates, "kernels_per_update": per_update,
            # of them on a side stream (agent.side_streams; hlo_stats counts async-starts' work)
            "side_stream_kernels_per_update": body["side_launches"] if body else None,
            "us_per_kernel": 1e6 * best / n_updates / per_update if per_update else None,
            "update_body_opcodes": kernels.get("largest_body_opcodes"),
            **({"profile": prof} if prof is not None else {}), "ts": ts}


VARIANT_OPTIONS = {"agent.flat_optimizer": ("true", "false"), "agent.target_in_joint_pass": ("true", "false"),
                   "agent.side_streams": ("true", "false"), "agent.split_critic_pass": ("true", "false"),
                   "agent.joint_pass": ("copies", "rows"), "agent.next_action_pass": ("joint", "separate"),
                   # TrainConfig.presample_block; must divide --updates (the timed scan's length)
                   "train.presample_block": ("0", "8", "25", "50", "100", "200"),
                   "train.augment_impl": ("pad", "gather"),  # RandomShift's implementation
                   "network.gru_impl": networks.GRU_IMPLS,
                   "network.ln_impl": ("flax", "custom", "gemm"),
                   "network.view_towers": ("vmap", "loop"), "network.encoder_sharing": ("separate", "critic", "joint"),
                   "network.conv_padding": ("same", "symmetric"), "network.pad_input_channels": ("0", "8", "16"),
                   "network.vmapped_convs": member_conv.VMAPPED_CONVS,  # matters with --vmap-seeds > 1
                   # the Pallas GRU's tile (ac3_jax/gru_pallas.py; defaults 32 x 64, 4 warps)
                   "pallas.rows": ("16", "32", "64"), "pallas.cols": ("16", "32", "64", "128"),
                   "pallas.warps": ("1", "2", "4", "8")}
PALLAS_TILE = {"pallas.rows": "ROW_BLOCK", "pallas.cols": "COL_BLOCK", "pallas.warps": "NUM_WARPS"}


def parse_variant(v: str) -> tuple[str, bool, dict]:
    """``DTYPE:ORDER[:FIELD=VALUE,...]`` → (dtype, fused, {"agent": {...}, "network": {...}}).
    FIELD is one of ``VARIANT_OPTIONS`` (the update's speed options) with one of its values."""
    parts = v.split(":", 2)
    dtype, order = parts[0], parts[1] if len(parts) > 1 else ""
    if dtype not in ("float32", "bfloat16") or order not in ("fused", "sequential"):
        raise SystemExit(f"--variants: {v!r} is not DTYPE:ORDER[:FIELD=VALUE,...] with DTYPE in "
                         "(float32, bfloat16) and ORDER in (fused, sequential)")
    extra = {"agent": {}, "network": {}, "pallas": {}, "train": {}}
    for item in (parts[2].split(",") if len(parts) > 2 and parts[2] else []):
        key, _, val = item.partition("=")
        if key not in VARIANT_OPTIONS:
            raise SystemExit(f"--variants: option {key!r} in {v!r}; allowed: {sorted(VARIANT_OPTIONS)}")
        if val not in VARIANT_OPTIONS[key]:
            raise SystemExit(f"--variants: {key}={val!r} in {v!r}; allowed: {', '.join(VARIANT_OPTIONS[key])}")
        group, field = key.split(".")
        # An option's type follows from its allowed values: true/false, all integers, or names.
        allowed = VARIANT_OPTIONS[key]
        value = ((val == "true") if allowed == ("true", "false")
                 else int(val) if all(a.isdigit() for a in allowed) else val)
        extra[group][PALLAS_TILE[key] if group == "pallas" else field] = value
    if extra["pallas"] and extra["network"].get("gru_impl") != "pallas":
        raise SystemExit(f"--variants: {v!r} sets the Pallas tile without network.gru_impl=pallas")
    return dtype, order == "fused", extra


def dump(results: dict, out: str) -> None:
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text(json.dumps(results, indent=2))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="saucepan_to_hob")
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=[256, 1024, 2048])
    ap.add_argument("--variants", nargs="+", default=["bfloat16:fused"],
                    help="update variants DTYPE:ORDER[:FIELD=VALUE,...] (float32|bfloat16 : "
                         "fused|sequential : e.g. network.gru_impl=custom,agent.flat_optimizer=true), "
                         "each timed at every batch size")
    ap.add_argument("--variant-batch-sizes", type=int, nargs="*", default=None,
                    help="batch sizes for all variants but the first (default: --batch-sizes)")
    ap.add_argument("--vmap-seeds", type=int, nargs="+", default=[1],
                    help="also time S seeds vmapped in one program (updates/s per seed) for each S")
    ap.add_argument("--updates", type=int, default=200, help="updates per timed jitted call")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--iterations", type=int, default=4, help="timed full iterations")
    ap.add_argument("--small", action="store_true",
                    help="tiny networks and chunks (width 32, C = 4, n = 2; CPU check)")
    ap.add_argument("--no-iteration", action="store_true", help="update-only numbers")
    ap.add_argument("--no-update-only", action="store_true",
                    help="skip the update-only rows: the full iteration alone (its set-up and compile "
                         "need ~150 s of a device call on their own)")
    ap.add_argument("--no-collect-only", action="store_true",
                    help="skip the collect-only iteration (one compile less)")
    ap.add_argument("--goal-epochs", type=int, default=0,
                    help="> 0: goal-net pre-training of 1 resample x this many epochs (faster set-up)")
    ap.add_argument("--buffer-size", type=int, default=0,
                    help="> 0: the online replay buffer's size instead of the preset's (the update "
                         "samples demos from an empty buffer, but its arrays are allocated: 3 seeds of "
                         "paper_pixels' 200k frames would hold 38 GB)")
    ap.add_argument("--env-options", default="{}", help="JSON dict for envs.make")
    ap.add_argument("--dump-hlo", default="", help="folder for each update scan's optimised HLO text")
    ap.add_argument("--profile", default="",
                    help="folder for a jax.profiler trace of each update-only row (one more call of "
                         "its scan), summarised into the row's 'profile' (experiments/bench/trace_stats.py)")
    ap.add_argument("--out", default=str(ROOT / "experiments/results/train_throughput.json"))
    args = ap.parse_args()
    env_options = json.loads(args.env_options)

    # C = 4: the unrolled 16-step GRUs were most of the CPU tests' compile time
    small = (dict(network=NetworkConfig(32, 32, 32, 16), agent=AgentConfig(batch_size=16, chunk_len=4, nstep=2))
             if args.small else {})
    if args.buffer_size > 0:
        small["buffer_size"] = args.buffer_size
    variants = [] if args.no_update_only else [parse_variant(v) for v in args.variants]
    if args.no_update_only and args.no_iteration:
        ap.error("--no-update-only with --no-iteration leaves nothing to time")
    from ac3_jax import streams

    streams.ensure_xla_flag_if_asked(args.variants)  # before the first jax.devices() starts the backend
    results = {"device": jax.devices()[0].device_kind, "backend": jax.default_backend(),
               "jax": jax.__version__, "date": datetime.now(timezone.utc).isoformat(),
               "command": " ".join(sys.argv), "xla_flags": os.environ.get("XLA_FLAGS", ""),
               "task": args.task, "preset": args.preset,
               "update_only": [], "iteration": None}
    preset_cfg = load_preset(args.preset)
    from ac3_jax import gru_pallas

    tile0 = {k: getattr(gru_pallas, k) for k in PALLAS_TILE.values()}
    for vi, (dtype, fused, extra) in enumerate(variants):
        for k, val in {**tile0, **extra["pallas"]}.items():  # read when the update is traced
            setattr(gru_pallas, k, val)
        sizes = args.batch_sizes if vi == 0 or args.variant_batch_sizes is None else args.variant_batch_sizes
        for bs in sizes:
            base_agent = small.get("agent", preset_cfg.agent)
            base_net = small.get("network", preset_cfg.network)
            agent = dataclasses.replace(base_agent, batch_size=bs, fused_update=fused, **extra["agent"])
            net = dataclasses.replace(base_net, dtype=dtype, **extra["network"])
            # presample_block must divide updates_per_iter, which the update-only rows do not use
            train_ov = dict(extra["train"], updates_per_iter=args.updates) if extra["train"] else {}
            ov = dict(small, agent=agent, network=net, reward=RewardConfig(shaping="none"), **train_ov)
            cfg, env, arrays, mk = build(args.task, args.preset, ov, env_options)
            tr = Trainer(cfg, mk, arrays)
            ts, const, _ = tr.init(jax.random.PRNGKey(0))
            # The online buffer is empty here (no MJX compile needed): samples come from the
            # demos, but the draw tables and gathers over the full-size online buffer are still
            # computed.
            for S in args.vmap_seeds:
                hlo_path = None
                if args.dump_hlo:
                    hlo_path = str(Path(args.dump_hlo) / f"update_v{vi}_b{bs}_s{S}.hlo.txt")
                prof_dir = str(Path(args.profile) / f"v{vi}_b{bs}_s{S}") if args.profile else None
                r = time_updates(tr, ts, const, args.updates, args.repeats, S, hlo_path, prof_dir)
                ts = unstack(r.pop("ts"), 0) if S > 1 else r.pop("ts")
                row = {"batch_size": bs, "dtype": dtype, "update_order": "fused" if fused else "sequential",
                       "options": {f"{g}.{k}": v for g in ("agent", "network", "train") for k, v in extra[g].items()},
                       "gru_impl": cfg.network.gru_impl,
                       **({"pallas_tile": {k: getattr(gru_pallas, k) for k in PALLAS_TILE.values()}}
                          if cfg.network.gru_impl == "pallas" else {}), "flat_optimizer": cfg.agent.flat_optimizer,
                       "obs": cfg.obs, "view_towers": cfg.network.view_towers,
                       "conv_padding": cfg.network.conv_padding, "pad_input_channels": cfg.network.pad_input_channels,
                       "encoder_sharing": cfg.network.encoder_sharing, "vmapped_convs": cfg.network.vmapped_convs,
                       "vmapped_seeds": S, "chunk_len": cfg.agent.chunk_len, "hidden": cfg.network.hidden,
                       "gru": cfg.network.gru, **r, "grad_samples_per_s": r["updates_per_s"] * bs * S}
                print(json.dumps(row), flush=True)
                results["update_only"].append(row)
                dump(results, args.out)
            # Free this row's replay buffer before the next row allocates its own: the pixel
            # preset's buffer is several GiB, and two alive at once OOM-killed the second row
            # on the 24-GiB CPU machine (2026-12-25, session 51).
            del tr, ts, const

    if args.no_iteration:
        return
    # Full iteration of the preset (collect E x num_envs + U updates, anchor rewards on), with the
    # preset's own network dtype and update order.
    ov = dict(small)
    if args.goal_epochs > 0:
        ov["reward"] = RewardConfig(goal_resamples=1, goal_epochs=args.goal_epochs)
    cfg, env, arrays, mk = build(args.task, args.preset, ov, env_options)
    tr = Trainer(cfg, mk, arrays)
    t0 = time.perf_counter()
    ts, const, info = tr.init(jax.random.PRNGKey(0))
    init_s = time.perf_counter() - t0
    # progress lines: a call cut by its timeout still says how far the set-up got
    print(f"iteration: init (goal pre-training included) {init_s:.1f} s", flush=True)
    t0 = time.perf_counter()
    ts, m = tr.iteration(ts, const)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    print(f"iteration: first call (compile) {compile_s:.1f} s", flush=True)
    t0 = time.perf_counter()
    for _ in range(args.iterations):
        ts, m = tr.iteration(ts, const)
    jax.block_until_ready(m)
    dt = time.perf_counter() - t0
    results["iteration"] = it = {
        "num_envs": cfg.num_envs, "env_steps_per_iter": cfg.env_steps_per_iter,
        "updates_per_iter": cfg.updates_per_iter, "batch_size": cfg.agent.batch_size,
        "dtype": cfg.network.dtype, "update_order": "fused" if cfg.agent.fused_update else "sequential",
        "init_s_incl_goal_pretrain": init_s, "goal_pretrain_s": info.get("goal/pretrain_s"),
        "compile_s": compile_s, "seconds_per_iteration": dt / args.iterations,
        "env_steps_per_s": args.iterations * cfg.transitions_per_iter / dt,
        "updates_per_s": args.iterations * cfg.updates_per_iter / dt,
        "retraces": tr.trace_count, "compiles": tr.compile_count,
    }
    dump(results, args.out)
    if args.no_collect_only:
        print(json.dumps(it), flush=True)
        print("wrote", args.out)
        return
    # Collect-only cost: the same iteration with no updates.
    cfg0 = dataclasses.replace(cfg, updates_per_iter=1)
    tr0 = Trainer(cfg0, mk, arrays)
    ts0, const0, _ = tr0.init(jax.random.PRNGKey(0))
    ts0, m0 = tr0.iteration(ts0, const0)
    jax.block_until_ready(m0)
    t0 = time.perf_counter()
    for _ in range(args.iterations):
        ts0, m0 = tr0.iteration(ts0, const0)
    jax.block_until_ready(m0)
    dt0 = time.perf_counter() - t0
    it["collect_only_env_steps_per_s"] = args.iterations * cfg.transitions_per_iter / dt0
    print(json.dumps(it), flush=True)
    results["iteration"] = it
    dump(results, args.out)
    print("wrote", args.out)


if __name__ == "__main__":
    main()
