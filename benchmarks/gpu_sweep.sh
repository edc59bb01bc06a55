#!/usr/bin/env bash
# `ncptc sweep` of Case 1 (configs/case1_regulation.toml's [sweep] table, full 7 s horizon)
# on one accelerator: N rollouts at each chunk size of CHUNKS, each in its own output folder
# (compilation included in the wall time, as a user sees it). Writes each run's wall time and
# summary.json to OUT/sweep_chunkC.json with its log, and the table and figures of the first
# chunk size as one archive (few files: the device tool brings back at most 8).
# usage (from the repository root): [N=10000] [CHUNKS="1024 4096"] benchmarks/gpu_sweep.sh WORK OUT
# Its outputs, once run, belong under benchmarks/results/sweep/ named by the card (MANIFEST.toml).
set -u
work=${1:?WORK}; out=${2:?OUT}
n=${N:-10000}; mkdir -p "$work" "$out"
first=1
for c in ${CHUNKS:-1024 4096}; do
  d="$work/chunk$c"
  t0=$(date +%s.%N)
  python3 -m ncptc_jax.cli sweep configs/case1_regulation.toml --n "$n" --chunk "$c" --out "$d" --no-progress \
    > "$out/sweep_chunk$c.log" 2>&1
  rc=$?
  t1=$(date +%s.%N)
  python3 - "$d" "$c" "$n" "$t0" "$t1" "$rc" "$out/sweep_chunk$c.json" <<'PY'
import json, sys, jax
d, c, n, t0, t1, rc, dst = sys.argv[1:]
s = json.load(open(f"{d}/summary.json")) if rc == "0" else None
json.dump({"chunk": int(c), "n": int(n), "wall_s": float(t1) - float(t0), "rc": int(rc),
           "device": jax.devices()[0].device_kind, "summary": s}, open(dst, "w"), indent=1)
PY
  if [ "$first" = 1 ] && [ "$rc" = 0 ]; then
    tar -C "$d" -czf "$out/sweep_chunk$c.tgz" . ; first=0
  fi
  tail -3 "$out/sweep_chunk$c.log"
done
