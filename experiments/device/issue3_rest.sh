#!/usr/bin/env bash
# What issue 3 still lacks from the H100, in one call of <= ~470 s (130 + 3 x 110, and a variant
# whose flag XLA does not parse dies in seconds). Each process builds the env and demo store and
# compiles its update scan (> 75 s on a fresh machine):
#   1. the default update at batch 1024 alone (gradient samples/s; on 2026-12-21 the 80-s
#      timeout of stream_ab.sh cut this row; the last number is the H200's, 2026-12-17);
#   2. the XLA flag variants never timed on a GPU: force_split_k1 and no_split_k (one kernel less
#      per backward GRU step if the split-K reduction fuses away) and triton_any, against default in the
#      same process set (experiments/bench/xla_flags.py runs each in its own process).
# Usage (on the device, after the PREFIX line, inside .snap/): experiments/device/issue3_rest.sh
# AC3_BENCH overrides the benchmark's arguments (a CPU smoke check: AC3_BENCH='--no-iteration
# --updates 4 --repeats 1 --variants float32:fused --small --task probe_countdown --preset smoke').
set -u
: "${OUT:?OUT must name the folder whose files come back}"
export PYTHONUNBUFFERED=1
bench=${AC3_BENCH:---no-iteration --updates 200 --repeats 3 --variants bfloat16:fused}
t1=${AC3_T1:-130}; t2=${AC3_T2:-110}
echo "== batch 1024 (timeout $t1 s)"
timeout "$t1" python3 experiments/bench/train_throughput.py $bench --batch-sizes 1024 \
  --out "$OUT/tt_1024.json" > "$OUT/tt_1024.log" 2>&1
echo "batch 1024 rc=$?"; tail -n 5 "$OUT/tt_1024.log"
echo "== xla flags at 256 ($t2 s per variant, at $SECONDS s)"
python3 experiments/bench/xla_flags.py --variants default force_split_k1 no_split_k triton_any --timeout "$t2" \
  --out "$OUT/xla_flags.json" -- $bench --batch-sizes 256
echo "xla_flags rc=$? at $SECONDS s"
ls -la "$OUT"
