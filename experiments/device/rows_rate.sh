#!/usr/bin/env bash
# Issue 3, session 40: the update-only rate (batch 256, bf16, fused, 1 seed, the paper preset on
# saucepan) of the two layouts built that day against the default, in one process (same card,
# same compile cache): agent.next_action_pass = separate (the actor's backward on the s rows
# only), agent.joint_pass = rows (the joint critic pass without a stop-gradient parameter copy),
# both, and network.gru_impl = staged (built 2026-12-24, never timed). No profile: ≈ 45 s a row.
# Usage (on the device, after the PREFIX line, inside .snap/): experiments/device/rows_rate.sh
set -u
: "${OUT:?OUT must name the folder whose files come back}"
export PYTHONUNBUFFERED=1
timeout "${AC3_T1:-300}" python3 experiments/bench/train_throughput.py --no-iteration --updates 200 --repeats 3 \
  --batch-sizes 256 --variants bfloat16:fused bfloat16:fused:agent.next_action_pass=separate \
  bfloat16:fused:agent.joint_pass=rows bfloat16:fused:agent.joint_pass=rows,agent.next_action_pass=separate \
  bfloat16:fused:network.gru_impl=staged --out "$OUT/rows_256.json" > "$OUT/rows_256.log" 2>&1
echo "rows 256 rc=$? at $SECONDS s"; grep -h updates_per_s "$OUT/rows_256.log" | cut -c1-200
