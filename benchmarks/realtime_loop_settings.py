"""Issue 16: what the operating-system settings of the loop's thread do to a paced 1 kHz
step (`realtime.HostSettings`), in one process. One config is compiled once; then, in
interleaved rounds (so that the host's drift falls on every variant alike), each variant
runs the paced loop against MuJoCo's C engine (`realtime.run_loop`) for `--segment`
seconds. Per variant: the step's compute time over all its segments (p50, p99, p99.9,
max [us], misses of the period), how late the periods started (p99 [us]), the response
(late start + compute: when the torque is ready after the period's start, what a robot
sees; realtime.response_stats), and the time
the hypervisor took from this VM's CPUs during its segments (steal, from /proc/stat, as a
fraction of the segments' CPU time).

Variants (name: pacing, prewarm, HostSettings fields):
  sleep            sleep between periods, the last 200 us spun; no prewarm; no settings
                   (what `ncptc realtime` did before these options)
  spin             spin the whole period; no settings
  dma0             sleep; cpu_dma_latency_us = 0 (the `ncptc realtime` defaults)
  dma0+warm        sleep; dma 0; `rt.prewarm()` 100 us before each period
  dma0+warm150     the same, prewarm 150 us before each period
  dma0+warmauto    the same, the prewarm's lead following its own time (warm_us="auto")
  sleep+warm       sleep; prewarm 100 us; no settings
  spin+warm        spin the whole period; prewarm 100 us; no settings
  spin+warmauto    spin the whole period; prewarm lead "auto"; no settings
  dma0+warm+cpu    dma 0, prewarm 100 us, the thread pinned to the last CPU
  dma0+warm+fifo   dma 0, prewarm 100 us, SCHED_FIFO priority 80
  dma0+warm+mlock  dma 0, prewarm 100 us, mlockall
  dma0+warm+cpu+fifo+mlock  all of them (cyclictest -m -a -p --latency=0, and prewarm)

usage: XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \
       python benchmarks/realtime_loop_settings.py configs/case1_regulation.toml \
       [--rounds 6] [--segment 3] [--variants sleep,dma0,...] [--out FILE.json]
"""
import argparse
import os
import platform

import jax
import numpy as np

jax.config.update("jax_cpu_enable_async_dispatch", False)

from ncptc_jax import realtime  # noqa: E402
from ncptc_jax.app import config  # noqa: E402
from ncptc_jax.app.io import atomic_write_json  # noqa: E402

LAST = (os.cpu_count() or 1) - 1
NONE = dict(cpu_dma_latency_us=None)
VARIANTS = {  # name: (spin the whole period, prewarm, HostSettings fields)
    "sleep": (False, False, NONE),
    "spin": (True, False, NONE),
    "dma0": (False, False, dict()),
    "dma0+warm": (False, True, dict()),
    "dma0+warm150": (False, 150.0, dict()),
    "dma0+warmauto": (False, "auto", dict()),
    "sleep+warm": (False, True, NONE),
    "spin+warm": (True, True, NONE),
    "spin+warmauto": (True, "auto", NONE),
    "dma0+warm+cpu": (False, True, dict(cpu=LAST)),
    "dma0+warm+fifo": (False, True, dict(priority=80)),
    "dma0+warm+mlock": (False, True, dict(mlock=True)),
    "dma0+warm+cpu+fifo+mlock": (False, True, dict(cpu=LAST, priority=80, mlock=True)),
}


def _warm_us(w):
    """The prewarm lead of a variant [us]: True = 100."""
    return 100.0 if w is True else w if w == "auto" else float(w or 0.0)


def _cpu_times():
    """(steal, total) jiffies of all CPUs (/proc/stat), or None off Linux."""
    try:
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
    except OSError:
        return None
    return v[7], sum(v[:8])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("config")
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--segment", type=float, default=3.0, help="seconds per variant per round")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    names = a.variants.split(",")
    for v in names:
        if v not in VARIANTS:
            raise SystemExit(f"--variants: {v!r} is not one of {', '.join(VARIANTS)}")
    cfg = config.load(a.config)
    rt = realtime.RealTimeController(cfg).configure()
    period_us = rt.dt * 1e6
    acc = {v: {"lat": [], "late": [], "steal": 0, "total": 0, "applied": None} for v in names}
    for r in range(a.rounds):
        for v in names:
            spin, warm, fields = VARIANTS[v]
            c0 = _cpu_times()
            with realtime.host_settings(realtime.HostSettings(**fields)) as applied:
                rec = realtime.run_loop(rt, a.segment, paced=True, spin_us=2 * period_us if spin else 200.0,
                                        warm_us=_warm_us(warm))
            c1 = _cpu_times()
            lat = rt.latencies_us()
            acc[v]["lat"].append(lat)
            acc[v]["late"].append(rec["late_us"])
            acc[v]["applied"] = applied
            if c0 and c1:
                acc[v]["steal"] += c1[0] - c0[0]
                acc[v]["total"] += c1[1] - c0[1]
            print(f"round {r} {v:26s} p50 {np.percentile(lat, 50):6.0f}  p99 {np.percentile(lat, 99):6.0f}  "
                  f"max {lat.max():7.0f} us  misses {int(np.sum(lat > period_us))}", flush=True)
    res = {}
    for v in names:
        lat, late = np.concatenate(acc[v]["lat"]), np.concatenate(acc[v]["late"])
        tot = acc[v]["total"]
        res[v] = {"steps": int(lat.size), "p50_us": float(np.percentile(lat, 50)),
                  "p99_us": float(np.percentile(lat, 99)), "p999_us": float(np.percentile(lat, 99.9)),
                  "max_us": float(lat.max()), "misses": int(np.sum(lat > period_us)),
                  "miss_fraction": float(np.mean(lat > period_us)), "late_start_p99_us": float(np.percentile(late, 99)),
                  **realtime.response_stats(late, lat, rt.dt),
                  "steal_fraction": (acc[v]["steal"] / tot) if tot else None,
                  "per_round_p99_us": [float(np.percentile(x, 99)) for x in acc[v]["lat"]],
                  "spin_whole_period": VARIANTS[v][0], "prewarm_us": _warm_us(VARIANTS[v][1]),
                  "settings": VARIANTS[v][2], "applied": acc[v]["applied"]}
    print(f"\n{'variant':26s} {'p50':>6s} {'p99':>6s} {'p99.9':>7s} {'max':>7s} {'misses':>7s} {'late p99':>9s} "
          f"{'resp p50':>9s} {'resp p99':>9s} {'resp miss':>9s} {'steal':>6s}")
    for v, x in res.items():
        st = f"{100 * x['steal_fraction']:.2f}%" if x["steal_fraction"] is not None else "-"
        print(f"{v:26s} {x['p50_us']:6.0f} {x['p99_us']:6.0f} {x['p999_us']:7.0f} {x['max_us']:7.0f} "
              f"{x['misses']:7d} {x['late_start_p99_us']:9.0f} {x['response_p50_us']:9.0f} {x['response_p99_us']:9.0f} "
              f"{x['response_misses']:9d} {st:>6s}")
    if a.out:
        dev = jax.devices()[0]
        atomic_write_json(a.out, {"config": a.config, "controller": rt.name, "rounds": a.rounds,
                                  "segment_s": a.segment, "period_us": period_us,
                                  "device": f"{dev.platform}: {dev.device_kind}",
                                  "host": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
                                  "xla_flags": os.environ.get("XLA_FLAGS", ""),
                                  "host_probe": realtime.host_probe(), "variants": res})
        print(f"-> {a.out}")


if __name__ == "__main__":
    main()
