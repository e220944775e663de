#!/usr/bin/env bash
# One short device call for the update-speed options of sessions 27-28 (issue 3), sized by a
# deadline so that a small device budget still brings back the same-card A/B that matters most.
# Usage (on the device, after the PREFIX line, from the snapshot root):
#   experiments/device/stream_ab.sh DEADLINE_S     (seconds the whole script may take)
# Order, most informative first; each step is skipped when less than 45 s are left, and each
# process is cut at the deadline:
#   1. one process, batch 256: the default, side_streams + split_critic_pass, side_streams,
#      side_streams + split_critic_pass + presample_block=25. One process saves three env and
#      demo-store builds; XLA's stream-annotation flag is then on for the default row too, but
#      that row's HLO carries no annotation, so the flag has nothing to act on (step 2 checks).
#   2. the default alone (no flag) at 256 and 1024 (grad samples/s at 1024).
#   3. the full paper iteration (env steps/s and updates/s while training).
# Rows are printed as each variant finishes and every JSON is rewritten after each row, so a
# process killed at the deadline still returns its earlier rows.
set -u
: "${OUT:?OUT must name the folder whose files come back}"
export PYTHONUNBUFFERED=1
DL=${1:-300}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name --format=csv; date -u
B=experiments/bench/train_throughput.py
U="--no-iteration --updates 200 --repeats 3"  # presample_block must divide --updates
run() {  # NAME TIMEOUT_S ARGS...
  local n=$1 t=$2; shift 2
  local left=$((DL - SECONDS))
  if [ "$left" -lt 45 ]; then echo "skip $n (${left} s left)"; return; fi
  [ "$t" -gt "$left" ] && t=$left
  echo "== $n (timeout $t s, at $SECONDS s)"
  timeout "$t" python3 $B "$@" --out "$OUT/tt_$n.json" > "$OUT/tt_$n.log" 2>&1
  echo "rc=$? at $SECONDS s"
  grep '^{' "$OUT/tt_$n.log" | cut -c1-600
  grep -i 'error' "$OUT/tt_$n.log" | tail -3 | cut -c1-300
}
s="bfloat16:fused:agent.side_streams=true"
run streams 170 $U --batch-sizes 256 --variants bfloat16:fused "$s,agent.split_critic_pass=true" "$s" \
  "$s,agent.split_critic_pass=true,train.presample_block=25"
run default 80 $U --batch-sizes 256 1024 --variants bfloat16:fused
run iter 200 --batch-sizes 256 --variants bfloat16:fused --updates 50 --repeats 1 --iterations 3 \
  --goal-epochs 1 --no-collect-only
date -u
