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
for d in /.whl/ /.snap/ /.vendor/; do
  grep -qx "$d" .git/info/exclude 2>/dev/null || echo "$d" >> .git/info/exclude
done
if ! ls .whl/*.whl > /dev/null 2>&1; then bash ../shared/device/fetch_wheels.sh; fi
for t in saucepan_to_hob reach_target_dual; do
  [ -f "demos/$t.npz" ] || .venv/bin/python -m envs.demos --task "$t" --out "demos/$t.npz"
done
bash experiments/device/vendor.sh
if ! git diff --quiet HEAD -- .; then
  echo "error: uncommitted changes to tracked files; commit them first (the snapshot is HEAD)" >&2
  exit 1
fi
rm -rf .snap && mkdir .snap && git archive HEAD | tar x -C .snap
mkdir -p .snap/demos && cp demos/*.npz .snap/demos/
echo "snapshot of $(git rev-parse --short HEAD) in .snap ($(du -sh .snap | cut -f1)); carry .whl .snap .vendor"
