#!/usr/bin/env bash
# One device call: the pixel update with 3 seeds vmapped in one program, as a 3-seed pixel grid
# (`run_grid.sh ... --vmap-seeds`) trains it, with the seeds' convolutions as JAX batches them
# (network.vmapped_convs=grouped, the default: one grouped conv over the seeds) against one
# ordinary conv per seed (vmapped_convs=loop, ac3_jax/member_conv.py; same values, tested).
# Why (2026-12-25, session 51): vmap over the seeds' encoder parameters lowers every conv to a
# grouped conv (feature_group_count = 3), the same form as the camera-vmapped towers, which
# cuDNN ran at 69.1 against 97.5 updates/s for one conv per camera (H200,
# results/h200_pixel_towers_2026-12-25). The 3-seed pixel AC3 grids trained at ≈ 16 updates/s
# per seed (H100, results/pixjoint_t_2026-12-22). Then the single-seed default for reference
# (per-seed rates are comparable only if the card is the same; run all rows in one call).
# Buffer 24,000 frames per seed (the pixel grids' --set buffer_size): the update samples demos
# from an empty online buffer, but 3 × 200k frames would hold 38 GB.
# Usage (on the device, after the PREFIX line): experiments/device/pixel_seeds.sh
# (AC3_T = the 3-seed step's timeout in s, default 300; needs demos/saucepan_to_hob-2e435d9a.npz).
# A dry run on the CPU (compiles the same programs at a tiny batch, ≈ 5 min on 2 cores; checked 2026-12-25):
#   OUT=/tmp/ps AC3_BS=8 AC3_UPDATES=2 AC3_REPEATS=1 PATH=.venv/bin:$PATH bash experiments/device/pixel_seeds.sh
set -u
: "${OUT:?OUT must name the folder whose files come back}"
export PYTHONUNBUFFERED=1
mkdir -p "$OUT"
j="bfloat16:fused:network.encoder_sharing=joint"
common=(--preset paper_pixels --env-options '{"image_size": 84, "obs": "pixels"}'
        --batch-sizes "${AC3_BS:-256}" --no-iteration --updates "${AC3_UPDATES:-20}"
        --repeats "${AC3_REPEATS:-2}" --buffer-size 24000)
timeout "${AC3_T:-300}" python3 experiments/bench/train_throughput.py "${common[@]}" --vmap-seeds 3 \
  --variants "$j" "$j,network.vmapped_convs=loop" --out "$OUT/train_throughput_pixel_seeds.json"
echo "3 seeds rc=$?"
timeout 150 python3 experiments/bench/train_throughput.py "${common[@]}" --variants "$j" \
  --out "$OUT/train_throughput_pixel_1seed.json"
echo "1 seed rc=$?"
ls -la "$OUT"
