#!/usr/bin/env bash
# One device call for the update rate (issue 3): the update-only benchmark (each scan's
# optimised HLO kept for counting off the device with hlo_stats.py), the full paper iteration,
# and the update under XLA flag variants. Everything lands in $OUT (HLO as one
# tarball). Session 9's version of this call is results/update_rate_2026-12-16/README.md.
# Usage (on the device, after the PREFIX line): experiments/device/update_rate.sh
set -u
: "${OUT:?OUT must name the folder whose files come back}"
export PYTHONUNBUFFERED=1
mkdir -p "$OUT/hlo/pallas"
# Session 9 measured the options (results/update_rate_2026-12-16). Session 10: the default (custom
# GRU backward) at 256 and 1024 with its HLO, the full paper iteration with it, and whether
# Triton GEMMs for every dot fuse a GRU step's gates into its matmul (one kernel per step).
base="bfloat16:fused"
bench="--no-iteration --updates 200 --repeats 3"
# Session 12: the target twins folded into the joint critic pass (one chained GRU forward fewer).
timeout "${AC3_T1:-150}" python3 experiments/bench/train_throughput.py $bench --batch-sizes 256 1024 \
  --variants "$base" "$base:agent.target_in_joint_pass=true" --dump-hlo "$OUT/hlo" \
  --out "$OUT/train_throughput_options.json"
echo "train_throughput rc=$?"
# Session 14: the Pallas GRU (one kernel per step each way), in a process of its own so a
# lowering failure cannot cost the rows above; its log comes back.
# Session 15: its tile too (rows 32 -> 16: twice the programs; cols 64 -> 32: the same), each
# variant a compile of its own, so the first rows come back even if the later ones time out.
# Session 16 timed it on an H200 (results/update_rate_2026-12-17/): slower than XLA at every
# tile, so it is off unless AC3_T0 gives it a timeout (its four variants need > 200 s).
if [ "${AC3_T0:-0}" -gt 0 ]; then
  p="$base:network.gru_impl=pallas"
  timeout "$AC3_T0" python3 experiments/bench/train_throughput.py $bench --batch-sizes 256 \
    --variants "$p" "$p,pallas.rows=16" "$p,pallas.cols=32" "$p,agent.target_in_joint_pass=true" \
    --dump-hlo "$OUT/hlo/pallas" --out "$OUT/train_throughput_pallas.json" > "$OUT/train_throughput_pallas.log" 2>&1
  echo "pallas rc=$?"; tail -c 2000 "$OUT/train_throughput_pallas.log"
fi
# The full paper iteration (32 envs x 8 MJX steps + 256 updates) with the default update:
# env steps/s and updates/s while training (the README's number is from 2026-12-14, autodiff).
timeout "${AC3_T2:-140}" python3 experiments/bench/train_throughput.py --batch-sizes 256 --variants "$base" \
  --updates 50 --repeats 1 --iterations 3 --goal-epochs 1 --no-collect-only \
  --out "$OUT/train_throughput_iteration.json"
echo "iteration rc=$?"
# The defaults add up to 150 + 140 = 290 s, inside one 600-s device call. The XLA flag
# variant (triton_any) is off unless AC3_T3 gives it a timeout (>= 130 s).
if [ "${AC3_T3:-0}" -gt 0 ]; then
  timeout "$AC3_T3" python3 experiments/bench/xla_flags.py --variants triton_any --timeout 120 \
    --out "$OUT/train_throughput_xla.json" -- $bench --batch-sizes 256 --variants "$base"
  echo "xla_flags rc=$?"
fi
tar czf "$OUT/hlo.tgz" -C "$OUT" hlo && rm -rf "$OUT/hlo"
ls -la "$OUT"
