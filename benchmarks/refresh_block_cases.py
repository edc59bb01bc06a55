"""The effect of `learning.refresh = "block"` on the paper's cases: each case run as
configured (`refresh = "step"`, the paper's eq. 25) and with the block refresh, one rollout
each, the metrics that `ncptc run` writes side by side.

The block refresh updates Theta_bar, N_bar at block ends only and keeps the
eigendecomposition of the learning step's matrix from there, so a step needs no
eigensolve (its speed-up of the batched CPU loop: benchmarks/cpu_loop.py). This measures
what it changes in the results the paper reports: bound violations and margin, settling,
RMSE, the parameter errors and when they fall under 5 %.

    python benchmarks/refresh_block_cases.py --out benchmarks/results/compare/refresh_block_cases_cpu2_YYYYMMDD.json
"""
from __future__ import annotations

import argparse
import platform
import subprocess
from pathlib import Path

import jax

from ncptc_jax.app import api, config
from ncptc_jax.app.io import atomic_write_json

CASES = ("configs/case1_regulation.toml", "configs/case2_tracking.toml")
KEYS = ("ppb_violations", "ppb_min_margin", "settle_time", "rmse", "iae", "tau_peak", "tau_tv", "effort",
        "param_error_final", "param_error_worst_final", "param_worst_name", "param_time_5pct",
        "param_time_5pct_all", "ie_time", "lambda_min_final", "final_abs_error", "diverged")


def main(argv=None):
    import sys

    argv = sys.argv[1:] if argv is None else list(argv)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="out/refresh_block_cases.json")
    a = ap.parse_args(argv)
    res = {"command": "python benchmarks/refresh_block_cases.py " + " ".join(argv),
           "device": str(jax.devices()[0].device_kind), "host": platform.node(),
           "commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip(),
           "cases": {}}
    for path in CASES:
        rows = {}
        for refresh in ("step", "block"):
            cfg = config.load(path, {"learning.refresh": refresh})
            b, traj, _ = api.simulate(cfg)
            m = api.run_metrics(cfg, b, traj)
            rows[refresh] = {k: m.get(k) for k in KEYS}
            print(f"{path} refresh={refresh}: violations {m['ppb_violations']}, margin {m['ppb_min_margin']:.4g}, "
                  f"rmse {m['rmse']}, param error {m['param_error_final']:.4g} (worst {m['param_error_worst_final']:.4g})",
                  flush=True)
        res["cases"][path] = rows
        atomic_write_json(Path(a.out), res)
    print(f"-> {a.out}")


if __name__ == "__main__":
    main()
