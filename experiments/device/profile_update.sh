#!/usr/bin/env bash
# Where the update's time goes, measured instead of estimated (issue 3): the update-only bench
# with --profile, i.e. one more call of each row's 200-update scan under jax.profiler.trace,
# read out by experiments/bench/trace_stats.py into the row's "profile" (kernels per update,
# summed kernel time, the time some stream is busy, the idle time between kernels, time by
# op_name scope and by kernel kind, the host's launch calls). Until 2026-12-24 every statement
# of where the 3.3 ms go was a launch count from the HLO and a subtraction (NOTES, "Trainer").
# Rows (since 2026-12-25, session 48): the default and network.gru_impl = dus (the GRU
# backward's cotangents written step by step into [B, C, ·] buffers in place, instead of one
# fusion that assembles the whole stack: the ≈ 120-µs pass that five layouts left in place,
# NOTES "Trainer") at batch 256, profiled, their optimised HLO kept; then both at 1024.
# Before: default vs lowres (session 47's rows; results/h100_lowres_2026-12-25,
# h200_lowres_bits_2026-12-25). The full paper iteration is its own call (NOTES, "Device
# time", session 47: its set-up and compile outlast what this call leaves).
# Usage (on the device, after the PREFIX line, inside .snap/): experiments/device/profile_update.sh
set -u
: "${OUT:?OUT must name the folder whose files come back}"
export PYTHONUNBUFFERED=1
t=${AC3_T1:-240}
timeout "$t" python3 experiments/bench/train_throughput.py --no-iteration --updates 200 --repeats 3 \
  --batch-sizes 256 --variants bfloat16:fused bfloat16:fused:network.gru_impl=dus \
  --dump-hlo /tmp/hlo256 \
  --profile /tmp/prof256 --out "$OUT/profile_256.json" > "$OUT/profile_256.log" 2>&1
echo "profile 256 rc=$? at $SECONDS s"; tail -c 1500 "$OUT/profile_256.log"
# The optimised HLO of both rows (≈ 4 MB of text each, ≈ 0.5 MB compressed): what the critic's
# slow backward stack fusion (≈ 120 µs, whether its inputs are materialised or not) computes,
# and which 16 kernels the unnamed command buffer runs, read off the device.
tar czf "$OUT/hlo256.tgz" -C /tmp/hlo256 . 2>/dev/null; ls -la "$OUT/hlo256.tgz" 2>/dev/null
timeout "${AC3_T2:-170}" python3 experiments/bench/train_throughput.py --no-iteration --updates 100 \
  --repeats 2 --batch-sizes 1024 --variants bfloat16:fused bfloat16:fused:network.gru_impl=dus \
  --profile /tmp/prof1024 --out "$OUT/profile_1024.json" > "$OUT/profile_1024.log" 2>&1
echo "profile 1024 rc=$? at $SECONDS s"
# The critic's LayerNorm backward alone, four formulations (experiments/bench/ln_backward.py):
# its two reduction fusions were the update's slowest kernels (226 + 202 us, H200, 2026-12-24).
# Off by default since it ran on the H100 (results/ln_gemm_2026-12-24): AC3_T3=90 turns it on.
# With it off the call stays ≈ 6–7 min (calls taken back mid-run return nothing: keep them short).
[ "${AC3_T3:-0}" -gt 0 ] && timeout "${AC3_T3}" python3 experiments/bench/ln_backward.py --profile /tmp/prof_ln \
  --out "$OUT/ln_backward.json" > "$OUT/ln_backward.log" 2>&1
echo "ln_backward rc=$? at $SECONDS s"
ls -la "$OUT"
