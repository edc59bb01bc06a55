#!/usr/bin/env bash
# GPU figures of the n-link round (one device call): the closed-form 2-link loop with both
# learning refresh modes at large batch, and the 6-joint MJX loop against bare mjx.step at
# batch 256 and 4096. Each part under its own wall-clock limit; JSON and logs to OUT.
# usage: benchmarks/gpu_nlink.sh OUT [LIMIT_S]
set -u
out=${1:?OUT}; lim=${2:-200}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader > "$out/gpu.txt" 2>&1
run() {  # name, args...
  local name=$1; shift
  { time timeout "$lim" python3 -m ncptc_jax.cli bench "$@" --out "$out/$name" ; } > "$out/$name.log" 2>&1
  tail -4 "$out/$name.log"
}
run closed_block --parts closed --refresh block
run closed_step --parts closed --refresh step
run mjx6_block --parts mjx6 --refresh block
