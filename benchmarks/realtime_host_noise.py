"""Issue 16: how much of a paced step's latency tail is the host's. The paced 1 kHz loop
of `ncptc realtime` (`realtime.run_loop`'s pacing, MuJoCo's C engine as the robot, the
`ncptc realtime` defaults: HostSettings(), prewarm `--warm-us`), with one addition:
after each `update`, inside the same period (run_loop's after_update), a fixed NumPy
workload (a chain of `--work` 8x8 matrix products, ~30 us when the host is quiet) is timed
too. The workload's code and data never change, so its
time measures how fast the host runs this VM's thread at that moment.

Reported: p50/p99/p99.9 of `update` and of the workload [us]; their rank correlation per
step; the loop cut into 100 ms windows, each window's median workload time against the
quietest windows' (the 10th percentile of the window medians), and `update`'s p99 over
the windows where the workload ran within `--quiet` (default 1.25x) of that, beside its
p99 over the others; and, step by step, of the steps over 200 us, the share whose workload
(run right after, in the same period) also ran over 1.5x its quiet time. A step whose
slowness is the host's shows in both.

usage: XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \
       python benchmarks/realtime_host_noise.py configs/case1_regulation.toml \
       [--seconds 30] [--quiet 1.25] [--out FILE.json]
"""
import argparse
import os
import platform
import time

import jax
import numpy as np

jax.config.update("jax_cpu_enable_async_dispatch", False)

from ncptc_jax import realtime  # noqa: E402
from ncptc_jax.app import config  # noqa: E402
from ncptc_jax.app.io import atomic_write_json  # noqa: E402


def _pct(x):
    return {"p50_us": float(np.percentile(x, 50)), "p99_us": float(np.percentile(x, 99)),
            "p999_us": float(np.percentile(x, 99.9)), "max_us": float(np.max(x))}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("config")
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--quiet", type=float, default=1.25, help="a window is quiet when its median workload time "
                                                               "is within this factor of the quietest windows'")
    ap.add_argument("--work", type=int, default=40, help="8x8 matrix products per workload")
    ap.add_argument("--warm-us", default="0", help="prewarm lead, as ncptc realtime's (0: off, the default; auto)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    warm_us = a.warm_us if a.warm_us == "auto" else float(a.warm_us)
    cfg = config.load(a.config)
    rt = realtime.RealTimeController(cfg).configure()
    A = np.random.default_rng(0).random((8, 8)) / 8
    steps = int(round(a.seconds / rt.dt))
    lw = np.zeros(steps)
    pc = time.perf_counter

    def work(k):  # inside the period, right after update (run_loop's after_update)
        b = pc()
        x = A
        for _ in range(a.work):
            x = x @ A
        lw[k] = pc() - b

    with realtime.host_settings(realtime.HostSettings()) as applied:
        realtime.run_loop(rt, a.seconds, paced=True, warm_us=warm_us, after_update=work)
    dt = rt.dt
    lu, lw = rt.latencies_us(), lw * 1e6
    rank = lambda x: np.argsort(np.argsort(x))
    win = int(round(0.1 / dt))
    nw = steps // win
    wmed = np.median(lw[:nw * win].reshape(nw, win), axis=1)
    ref = np.percentile(wmed, 10)
    quiet = np.repeat(wmed <= a.quiet * ref, win)
    lu_w = lu[:nw * win]
    res = {"config": a.config, "controller": rt.name, "seconds": a.seconds, "period_us": dt * 1e6,
           "update": _pct(lu), "workload": _pct(lw), "workload_matmuls": a.work,
           "rank_correlation": float(np.corrcoef(rank(lu), rank(lw))[0, 1]),
           "window_ms": win * dt * 1e3, "quiet_factor": a.quiet, "quiet_reference_workload_us": float(ref),
           "quiet_window_fraction": float(np.mean(wmed <= a.quiet * ref)),
           "update_in_quiet_windows": _pct(lu_w[quiet]) if quiet.any() else None,
           "update_in_other_windows": _pct(lu_w[~quiet]) if (~quiet).any() else None,
           "update_over_200us_fraction": float(np.mean(lu > 200)),
           "over_200us_with_slow_workload_fraction": float(np.mean(lw[lu > 200] > 1.5 * ref)) if (lu > 200).any() else None,
           "slow_workload_fraction_all_steps": float(np.mean(lw > 1.5 * ref)), "warm_us": warm_us,
           "host_settings_applied": applied, "device": f"{jax.devices()[0].platform}",
           "host": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
           "xla_flags": os.environ.get("XLA_FLAGS", ""), "host_probe": realtime.host_probe()}
    print(f"update   p50 {res['update']['p50_us']:6.0f}  p99 {res['update']['p99_us']:6.0f}  "
          f"p99.9 {res['update']['p999_us']:6.0f} us")
    print(f"workload p50 {res['workload']['p50_us']:6.0f}  p99 {res['workload']['p99_us']:6.0f}  "
          f"p99.9 {res['workload']['p999_us']:6.0f} us   rank correlation with update {res['rank_correlation']:.2f}")
    print(f"quiet windows (workload median <= {a.quiet} x {ref:.0f} us): {100 * res['quiet_window_fraction']:.0f} %")
    for key in ("update_in_quiet_windows", "update_in_other_windows"):
        if res[key]:
            print(f"  {key:24s} p50 {res[key]['p50_us']:6.0f}  p99 {res[key]['p99_us']:6.0f}  "
                  f"p99.9 {res[key]['p999_us']:6.0f} us")
    if res["over_200us_with_slow_workload_fraction"] is not None:
        print(f"steps over 200 us: {100 * res['update_over_200us_fraction']:.2f} %; of them "
              f"{100 * res['over_200us_with_slow_workload_fraction']:.0f} % had the workload over 1.5x its quiet time "
              f"(all steps: {100 * res['slow_workload_fraction_all_steps']:.0f} %)")
    if a.out:
        atomic_write_json(a.out, res)
        print(f"-> {a.out}")


if __name__ == "__main__":
    main()
