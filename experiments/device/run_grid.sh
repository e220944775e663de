#!/usr/bin/env bash
# One device call = one grid (see experiments/device/README.md):
#   1. train the grid (experiments.run) under a hard deadline, logging GPU utilisation;
#   2. run the q_diagnostics notebook as a script (no Jupyter on the GPU image) on every AC3 run
#      that left a checkpoint, all in parallel, under a second deadline (with AC3_QASCENT_S > 0,
#      each state run then gets the test-time Q-ascent check under a deadline of that many s);
#   3. pack the grid folder without its checkpoints into $OUT/<name>.tgz, because the device
#      returns at most 8 files.
# Usage: experiments/device/run_grid.sh NAME TRAIN_DEADLINE_S DIAG_DEADLINE_S -- <experiments.run args>
# Set each run's --set max_wall_s a minute below TRAIN_DEADLINE_S so the runs stop themselves
# (final eval, checkpoint, summary); the deadline is the safety net.
set -u
if [ $# -lt 4 ] || [ "$4" != "--" ]; then
  echo "usage: $0 NAME TRAIN_DEADLINE_S DIAG_DEADLINE_S -- <experiments.run args>" >&2; exit 2
fi
name=$1; train_deadline=$2; diag_deadline=$3; shift 4
# Every --set [LABEL:]max_wall_s=W must leave the runs AC3_MIN_MARGIN_S (default 60) before the
# deadline: the trainer's clock starts ~10 s after this script's, and after W come the final
# evaluation (~20 s on a shared card), the final checkpoint and the summary. On 2026-12-16
# (pan_long) a 40-s margin killed every run while it saved, leaving no summary and no checkpoint.
min_margin=${AC3_MIN_MARGIN_S:-60}
for a in "$@"; do
  case "$a" in
    *max_wall_s=*)
      w=${a##*=}
      if ! awk -v d="$train_deadline" -v w="$w" -v m="$min_margin" 'BEGIN { exit !(w + 0 == w && d - w >= m) }'; then
        echo "error: $a leaves less than ${min_margin} s before the ${train_deadline}-s training deadline" \
             "(or is not a number); use max_wall_s <= $(( train_deadline - min_margin ))" \
             "or set AC3_MIN_MARGIN_S" >&2
        exit 2
      fi ;;
  esac
done
# AC3_CHECK_ONLY=1: stop after the checks above and experiments.run's own (--check: every run's
# config built and validated, nothing trained or written), e.g. here before a device call.
if [ "${AC3_CHECK_ONLY:-0}" = 1 ]; then
  exec python -m experiments.run --name "$name" "$@" --check
fi
: "${OUT:?OUT must name the folder whose files come back}"
export PYTHONUNBUFFERED=1 MPLBACKEND=Agg
# AC3_GRID_ROOT: where the grid folder lives (default experiments/results). Put it outside the
# carried .snap/ (e.g. $HOME/grids) to continue runs in the next call on the same warm machine:
# the carried folder is replaced on every call, $HOME is not. Add --extend to the
# experiments.run args of that next call so runs stopped by max_wall_s resume.
root=${AC3_GRID_ROOT:-experiments/results}
grid=$root/$name
# The second call of a two-call run (--extend) must find the first call's checkpoints on this
# machine; if the machine was released between the calls they are gone, and the grid would
# start over from scratch and spend the call repeating the first one. Refuse instead.
case " $* " in
  *" --extend "*)
    if ! ls -d "$grid"/*/checkpoints > /dev/null 2>&1; then
      echo "error: --extend but no run of $grid has a checkpoint on this machine (released" \
           "between the calls?); nothing to continue, nothing run" >&2
      exit 3
    fi ;;
esac
mkdir -p "$OUT" "$grid"
# XLA's persistent compilation cache (experiments.run's default --compile-cache): seeded from
# AC3_CACHE_SEED (a jaxcache.tgz an earlier call returned, carried along) and returned as
# $OUT/jaxcache.tgz when under 15 MiB, so a later call on the same kind of card with the same
# code and shapes skips its compiles. JAX's cache keys include the cache directory's path, so
# an entry only hits when extracted into the path that made it (the default under /root on
# the device; checked on CPU: same path 50 -> 10 s for a smoke grid, another path 0 hits).
cache=${AC3_CACHE_DIR:-$HOME/.cache/ac3-jax/jax}
mkdir -p "$cache"
if [ -n "${AC3_CACHE_SEED:-}" ] && [ -f "$AC3_CACHE_SEED" ]; then
  tar xzf "$AC3_CACHE_SEED" -C "$cache" && echo "compile cache seeded: $(ls "$cache" | wc -l) entries"
fi
pack() {
  tar czf "$OUT/$name.tgz" --exclude=checkpoints -C "$root" "$name"
  tar czf "$OUT/jaxcache.tgz" -C "$cache" . 2>/dev/null
  if [ "$(stat -c %s "$OUT/jaxcache.tgz" 2>/dev/null || echo 0)" -gt 15728640 ]; then
    echo "compile cache too large to return: $(du -sh "$cache" | cut -f1)"; rm -f "$OUT/jaxcache.tgz"
  fi
  ls -la "$OUT"
}
trap pack EXIT

before=$(mktemp); ls "$cache" | sort > "$before"  # the cache's entries before this call (below)
nvidia-smi --query-gpu=timestamp,utilization.gpu,memory.used --format=csv -l 20 > "$grid/nvidia_smi.csv" 2>&1 &
smi=$!
t0=$(date +%s)
echo "== $(date -u +%FT%TZ) run_grid.sh $name $train_deadline $diag_deadline -- $*" >> "$grid/grid.log"
timeout --kill-after=20 "$train_deadline" python -m experiments.run --name "$name" --out-root "$root" --compile-cache "$cache" "$@" >> "$grid/grid.log" 2>&1
echo "grid exit $? after $(( $(date +%s) - t0 )) s" | tee -a "$grid/grid.log"
kill $smi 2>/dev/null
# Which programs this call added to the compile cache: a resumed call that lists its iteration
# here (jit__iteration_impl / jit__vmapped_impl) missed the entry the earlier call wrote. Asked
# because on the H100 (2026-12-22, pixjoint_t) a resumed pixel call on the warm machine still
# waited 80 s for its iteration's compile, where on the CPU the resume hits the cache.
{ echo "compile cache: $(ls "$cache" | wc -l) entries, $(du -sh "$cache" | cut -f1); added by this call (> 200 kB):"
  ls "$cache" | sort | comm -13 "$before" - | while read -r f; do
    s=$(stat -c %s "$cache/$f"); [ "$s" -gt 204800 ] && echo "  ${f%%-*} $s B"
  done
} >> "$grid/grid.log" 2>&1
rm -f "$before"

t1=$(date +%s)
for run in "$grid"/*/; do
  [ -d "$run/checkpoints" ] && grep -q '"method": "ac3"' "$run/config.json" 2>/dev/null || continue
  # no preallocation: three notebooks at once each asked for 75 % of the card and two died of
  # CUDA out-of-memory (2026-12-16, pan_ac3_2026-12-16)
  (
    XLA_PYTHON_CLIENT_PREALLOCATE=false \
    timeout --kill-after=10 "$diag_deadline" python experiments/notebooks/run_notebook.py q_diagnostics \
      --script --param "run_dir=$run" > "$run/diagnostics.log" 2>&1
    # AC3_QASCENT_S > 0: then test-time Q-ascent on the run's checkpoint (state runs), under that
    # deadline: does the critic's action gradient point to success (experiments/diagnostics/q_ascent.py)?
    if [ "${AC3_QASCENT_S:-0}" -gt 0 ] && grep -q '"obs": "state"' "$run/config.json"; then
      XLA_PYTHON_CLIENT_PREALLOCATE=false \
      timeout --kill-after=10 "$AC3_QASCENT_S" python -m experiments.diagnostics.q_ascent "$run" \
        --etas 0 0.03 0.1 --steps 5 --episodes "${AC3_QASCENT_EPISODES:-50}" --out "$run/q_ascent.json" \
        > "$run/q_ascent.log" 2>&1
    fi
  ) &
done
wait
echo "diagnostics done after $(( $(date +%s) - t1 )) s" | tee -a "$grid/grid.log"
tail -n 3 "$grid"/*/diagnostics.log 2>/dev/null | tail -n 40
tail -n 4 "$grid"/*/q_ascent.log 2>/dev/null | tail -n 40
tail -n 25 "$grid/grid.log"
