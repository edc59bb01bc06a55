#!/usr/bin/env bash
# `ncptc certify` on one accelerator: each CASE is NAME,CONFIG,N[,REFERENCE] (N rollouts of CONFIG's
# [sweep] distributions at --seed ${SEED:-7}, chunks of ${CHUNK:-8192}; REFERENCE gives the
# tracking_ratio). Writes OUT/NAME.certificate.json and OUT/NAME.log (the device tool brings back at
# most 8 files: four cases). Compilation is in the wall time, as a user sees it.
# usage (from the repository root): benchmarks/gpu_certify.sh WORK OUT CASE [CASE ...]
#   e.g. a run at 10^6: benchmarks/gpu_certify.sh /tmp/w OUT \
#     case1_robust_cma_es,benchmarks/results/certify/case1_robust_cma_es_tuned_config_cpu2_20261224.toml,1000000,configs/tuning/case1_tracking_reference.toml
# Its outputs, once run, belong under benchmarks/results/certify/ named by case, card and date (MANIFEST.toml).
set -u
work=${1:?WORK}; out=${2:?OUT}; shift 2
status=0
mkdir -p "$work" "$out"
for case in "$@"; do
  IFS=, read -r name config n ref <<< "$case"
  extra=(--no-progress)
  [ -n "${ref:-}" ] && extra+=(--reference "$ref")
  t0=$(date +%s)
  python3 -m ncptc_jax.cli certify "$config" --n "$n" --seed "${SEED:-7}" --chunk "${CHUNK:-8192}" \
    --out "$work/$name" "${extra[@]}" > "$out/$name.log" 2>&1
  rc=$?
  echo "rc=$rc wall_s=$(( $(date +%s) - t0 ))" >> "$out/$name.log"
  if [ "$rc" = 0 ]; then cp "$work/$name/certificate.json" "$out/$name.certificate.json"; else status=1; fi
  tail -4 "$out/$name.log"
done
exit $status
