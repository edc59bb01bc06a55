#!/usr/bin/env bash
# Complete `ncptc tune` of Case 1 and Case 2 (NCLPTC, the configs' [tuning] tables) on
# one device, one after the other, each under its own wall-clock limit; a case cut off by
# the limit is resumed (--resume) when this runs again with the same WORK folder. Only
# the random-search chunk is raised (same candidates, hence the same results, as the
# default chunk). Copies each case's tuning.json and log to OUT (few files: the device
# tool brings back at most 8).
# BATCH / HELDOUT (optional) replace the configs' training and held-out batch sizes.
# usage (from the repository root): [CASES="case1_regulation case2_tracking"] [BATCH=256 HELDOUT=256] \
#        benchmarks/gpu_tune.sh WORK OUT [LIMIT_S]
# Committed outputs: benchmarks/results/tuning/*_h100_*.{json,log,png} (benchmarks/results/MANIFEST.toml).
set -u
work=${1:?WORK}; out=${2:?OUT}; lim=${3:-280}
mkdir -p "$work" "$out"
for c in ${CASES:-case1_regulation case2_tracking}; do
  sed 's/^seed = 1/seed = 1\nblackbox_chunk = 4096/' "configs/$c.toml" > "$work/$c.toml"
  [ -n "${BATCH:-}" ] && sed -i "s/^batch = [0-9]*/batch = $BATCH/" "$work/$c.toml"
  [ -n "${HELDOUT:-}" ] && sed -i "s/^heldout = [0-9]*/heldout = $HELDOUT/" "$work/$c.toml"
  res=""; [ -f "$work/$c/checkpoint.json" ] && res="--resume"
  { time timeout "$lim" python3 -m ncptc_jax.cli tune "$work/$c.toml" --out "$work/$c" $res ; } \
    > "$out/$c.log" 2>&1
  tr '\r' '\n' < "$out/$c.log" | tail -5
  cp "$work/$c/tuning.json" "$out/$c.tuning.json" 2>/dev/null || cp "$work/$c/checkpoint.json" "$out/$c.checkpoint.json"
  cp "$work/$c/figures/tuning_curves.png" "$out/$c.tuning_curves.png" 2>/dev/null
done
