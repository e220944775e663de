#!/usr/bin/env bash
# Everything a device call needs that a fresh checkout lacks, in one command (run from the repo
# root, on this machine, before the first device call of a session):
#   .whl/     mujoco wheels for the GPU image (../shared/device/fetch_wheels.sh), if missing
#   demos/    the state demos of both tasks (scripted experts, ~100 s each), if missing
#   .vendor/  pure-Python packages the GPU image lacks (vendor.sh; tyro since 2026-12-21)
#   .snap/    `git archive HEAD` plus demos/, so a call never ships uncommitted edits
# and the three folders in .git/info/exclude. Then call with carry [".whl", ".snap", ".vendor"]
# (experiments/device/README.md). Refuses to snapshot a tree with uncommitted tracked changes.
set -eu
cd "$(git rev-parse --show-toplevel)"
[ -x .venv/bin/python ] || make install
for d in /.whl/ /.whl-unused/ /.snap/ /.vendor/; do
  grep -qx "$d" .git/info/exclude 2>/dev/null || echo "$d" >> .git/info/exclude
done
if ! ls .whl/*.whl > /dev/null 2>&1; then bash ../shared/device/fetch_wheels.sh; fi
# mujoco_studio (the viewer, 8.7 MiB) is never imported by a run: mujoco's __init__ does not load
# it, and the trainer and envs import without it (checked 2026-12-22 with its import blocked).
# Parked outside the carry so the tracked tree (23 MiB), the wheels and a pixel demo fit 64 MiB.
if ls .whl/mujoco_studio-*.whl > /dev/null 2>&1; then
  mkdir -p .whl-unused && mv .whl/mujoco_studio-*.whl .whl-unused/
fi
for t in saucepan_to_hob reach_target_dual; do
  [ -f "demos/$t.npz" ] || .venv/bin/python -m envs.demos --task "$t" --out "demos/$t.npz"
done
bash experiments/device/vendor.sh
if ! git diff --quiet HEAD -- .; then
  echo "error: uncommitted changes to tracked files; commit them first (the snapshot is HEAD)" >&2
  exit 1
fi
# The snapshot leaves out experiments/results/ (18 MiB of earlier grids' logs and figures; no run
# reads it): the device tool refuses a call whose tracked tree plus carried paths pass 64 MiB,
# and with a pixel demo file (12 MiB) in .snap/demos the full snapshot did (2026-12-22).
rm -rf .snap && mkdir .snap && git archive HEAD -- . ':(exclude)experiments/results' | tar x -C .snap
mkdir -p .snap/experiments/results .snap/demos && cp demos/*.npz .snap/demos/
echo "snapshot of $(git rev-parse --short HEAD) in .snap ($(du -sh .snap | cut -f1)); carry .whl .snap .vendor"
# What the device tool will count: the tracked tree, untracked files git does not ignore, and
# the carried folders (limit 64 MiB), as bytes that travel, so apparent sizes: du's default
# (4-KiB blocks) counted the ~2,000 small files of experiments/results/ at 32 MiB where they
# hold 26, and refused a carry of 59 MiB as 65 (2026-12-25).
kib() { du -sk --apparent-size "$@" 2>/dev/null | awk '{s += $1} END {print s + 0}'; }
# du reads the whole list (xargs split it into several du runs, and `tail -n 1` then kept only
# the last run's total: 0 MiB tracked where the tree held 23, 2026-12-22).
tracked=$(git ls-files -z | du -ck --apparent-size --files0-from=- 2>/dev/null | tail -n 1 | cut -f1)
untracked=$(git ls-files -z -o --exclude-standard | du -ck --apparent-size --files0-from=- 2>/dev/null | tail -n 1 | cut -f1)
carried=$(kib .whl .snap .vendor)
total=$(( tracked + ${untracked:-0} + carried ))
echo "device carry: $(( total / 1024 )) MiB of 64 (tracked $(( tracked / 1024 )), untracked" \
     "$(( ${untracked:-0} / 1024 )), .whl .snap .vendor $(( carried / 1024 )))"
if [ "$total" -gt $(( 64 * 1024 )) ]; then
  echo "error: over the device tool's 64 MiB; drop a demo file from .snap/demos or an untracked file" >&2
  exit 1
fi
