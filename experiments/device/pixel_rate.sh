#!/usr/bin/env bash
# One device call for the pixel update's cost (issue 4/5: AC3 from pixels trained at ~24
# updates/s, ≈ 40 ms per update, on an H200 in results/pix_2026-12-16): each piece of the update
# with the paper_pixels encoder on synthetic images (encoder forward/backward, RandomShift, the
# actor and critic passes), for the paper_pixels default (network.encoder_sharing=joint), the
# same with the camera-vmapped (grouped) conv towers, and the TD-only shared encoder (critic); then the
# trainer's own pixel update (frame-stack gathers and augmentation included), joint against
# critic, each with a jax.profiler read-out of its update (trace_stats.py, the row's "profile").
# Why (2026-12-22): pixel AC3 with joint trained ≈ 16 updates/s per seed with 3 seeds
# vmapped on the H100, pixel BC 35-48 (results/pixjoint_t_2026-12-22, pixbc15_2026-12-22),
# and that rate caps a session's pixel AC3 at ≈ 18k steps. Needs
# demos/saucepan_to_hob-2e435d9a.npz in the snapshot for step 2.
# Step 2 also times network.conv_padding=symmetric (one pixel of zeros on each side, PyTorch's
# padding=1, instead of "SAME", which pads an even input at the end only and so, on the GPU,
# runs behind an explicit pad copy; since 2026-12-25). Until then it timed RandomShift by
# edge-pad-and-crop (train.augment_impl=pad: 60.6 against gather's 66.0 on the H100,
# results/h100_pixel_2026-12-25). And network.pad_input_channels=16 (the 12 input channels
# zero-padded to cuDNN's alignment, same values; since 2026-12-25). Four rows: give step 2
# AC3_T2=320 (three rows took ≈ 200 s on the H100).
# Since 2026-12-25 (session 49) the default towers are the per-camera loop (97.5 updates/s
# against vmap's 69.1 on an H200, results/h200_pixel_towers_2026-12-25), so v2 is the grouped
# (camera-vmapped) form for comparison.
# Usage (on the device, after the PREFIX line): experiments/device/pixel_rate.sh
# (AC3_PIECES=0 skips step 1; AC3_T1 / AC3_T2 are the steps' timeouts in s, default 240 each)
set -u
: "${OUT:?OUT must name the folder whose files come back}"
export PYTHONUNBUFFERED=1
mkdir -p "$OUT"
v1="bfloat16:fused:network.encoder_sharing=joint"
v2="bfloat16:fused:network.encoder_sharing=joint,network.view_towers=vmap"
v3="bfloat16:fused:network.encoder_sharing=critic"
v4="bfloat16:fused:network.encoder_sharing=joint,network.conv_padding=symmetric"
v5="bfloat16:fused:network.encoder_sharing=joint,network.pad_input_channels=16"
if [ "${AC3_PIECES:-1}" = 1 ]; then  # AC3_PIECES=0: only step 2 (the trainer's update, profiled)
  timeout "${AC3_T1:-240}" python3 experiments/bench/update_breakdown.py --obs pixels --reps 20 \
    --variants "$v1" "$v2" "$v3" --out "$OUT/update_breakdown_pixels.json"
  echo "update_breakdown rc=$?"
fi
timeout "${AC3_T2:-240}" python3 experiments/bench/train_throughput.py --preset paper_pixels \
  --env-options '{"image_size": 84, "obs": "pixels"}' --batch-sizes 256 --no-iteration \
  --updates 20 --repeats 2 --variants "$v1" "$v4" "$v5" "$v3" --profile /tmp/prof_pix \
  --out "$OUT/train_throughput_pixels.json"
echo "train_throughput rc=$?"
ls -la "$OUT"
