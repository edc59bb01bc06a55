"""Whether a real-time loop's memory stays flat: `--updates` unpaced periods (default 3.6
million, an hour at 1 kHz) of RealTimeController.update closed with MuJoCo's C engine as the
robot (read q, qd; update; apply tau; mj_step, as realtime.run_loop does, but nothing
recorded per period), in one activation. The process's resident memory (VmRSS of
/proc/self/status; resource.getrusage's peak where there is no /proc) is read after
`--warmup` periods (compilation and the first executions done) and at `--points` evenly
spaced points after, with the wall time, Python's count of tracked objects (and how many
of them the updates since the last point made, the reading's own left out) and the
deadline account (RealTimeController.stats) at each. Python's cyclic garbage collector is
frozen and paused for the run, as run_loop does (--gc-on: left running), so that garbage
made per period would show as growth. The criterion: RSS grows by less than 10 MB from the
start to the end (`rss_growth_mb`, `passed`). The JSON is rewritten at every point.

usage: python benchmarks/realtime_soak.py [configs/case1_regulation.toml] [--updates 3600000]
       [--warmup 10000] [--points 8] [--out FILE.json]
(XLA_FLAGS as `ncptc realtime` sets them, realtime.single_thread_cpu_flags, unless set)
"""
import argparse
import gc
import os
import platform
import resource
import sys
import time

LIMIT_MB = 10.0  # the acceptance criterion: RSS growth over the run [MB]


def rss_kb() -> tuple[int, str]:
    """(resident memory [KiB], where it was read)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]), "VmRSS"
    except OSError:
        pass
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss), "ru_maxrss (peak)"


def hwm_kb():
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except OSError:
        return None


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("config", nargs="?", default="configs/case1_regulation.toml")
    ap.add_argument("--updates", type=int, default=3_600_000, help="periods after the warm-up")
    ap.add_argument("--warmup", type=int, default=10_000, help="periods before the start's RSS is read")
    ap.add_argument("--points", type=int, default=8, help="RSS readings after the start, evenly spaced")
    ap.add_argument("--gc-on", action="store_true", help="leave Python's garbage collector running")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    if a.updates < 1 or a.warmup < 0 or a.points < 1:
        raise SystemExit("--updates and --points must be >= 1, --warmup >= 0")
    from ncptc_jax.realtime.host import single_thread_cpu_flags

    os.environ.setdefault("XLA_FLAGS", single_thread_cpu_flags())
    import jax
    import mujoco
    import numpy as np

    jax.config.update("jax_cpu_enable_async_dispatch", False)
    from ncptc_jax import realtime
    from ncptc_jax.app import config
    from ncptc_jax.app.io import atomic_write_json

    t_build = time.perf_counter()
    cfg = config.load(a.config)
    rt = realtime.RealTimeController(cfg).configure()
    m, d = realtime.mujoco_robot(cfg, rt.built)
    dt = rt.dt
    rss0_kb, rss_src = rss_kb()
    res = {"config": a.config, "controller": rt.name, "dtype": str(np.dtype(rt.dtype)), "updates": a.updates,
           "warmup": a.warmup, "gc": "running" if a.gc_on else "frozen and paused (as run_loop)", "paced": False,
           "rss_source": rss_src, "limit_mb": LIMIT_MB, "latency_window": rt.latency_window,
           "latency_buffers_bytes": rt.latency.nbytes, "compile_s": rt.compile_s,
           "build_s": time.perf_counter() - t_build, "rss_after_configure_kb": rss0_kb,
           "device": jax.devices()[0].device_kind, "cpus": os.cpu_count(),
           "host": platform.processor() or platform.machine(), "python": sys.version.split()[0],
           "jax": jax.__version__, "numpy": np.__version__, "mujoco": mujoco.__version__,
           "xla_flags": os.environ.get("XLA_FLAGS", ""), "argv": sys.argv[1:], "points": []}

    def point(k, t_start):
        wall = time.perf_counter() - t_start
        objects = len(gc.get_objects())  # before RSS is read, at every point alike (its list is freed)
        st = rt.stats()
        rss, _ = rss_kb()
        p = {"updates": k, "wall_s": wall, "rss_kb": rss, "hwm_kb": hwm_kb(), "gc_objects": objects,
             **{f: st.get(f) for f in ("steps", "misses", "p50_us", "p99_us", "p999_us", "max_us", "mean_us",
                                         "bad_steps_total", "fault")}}
        res["points"].append(p)
        print(f"{k:9d} updates  {p['wall_s']:8.1f} s  RSS {rss / 1024:8.2f} MB  objects {p['gc_objects']}  "
              f"p50 {p['p50_us']:.1f} us  p99 {p['p99_us']:.1f} us  max {p['max_us']:.0f} us", flush=True)
        if a.out:
            atomic_write_json(a.out, res)
        # what this reading made itself (with the collector paused, its garbage stays): the
        # next point counts the updates' objects from here
        p["gc_objects_after_point"] = len(gc.get_objects())
        if len(res["points"]) > 1:
            p["gc_objects_made_by_updates"] = objects - res["points"][-2]["gc_objects_after_point"]

    was = gc.isenabled()
    if not a.gc_on:
        gc.collect()
        gc.freeze()
        gc.disable()
    marks = set(np.linspace(0, a.updates, a.points + 1).round().astype(int).tolist()) - {0}
    rt.activate(d.qpos.copy(), d.qvel.copy())
    try:
        k = 0
        for _ in range(a.warmup):
            tau = rt.update(k * dt, d.qpos.copy(), d.qvel.copy())
            d.qfrc_applied[:] = tau
            mujoco.mj_step(m, d)
            k += 1
        t_start = time.perf_counter()
        point(0, t_start)
        start_kb = res["points"][0]["rss_kb"]
        for i in range(1, a.updates + 1):
            tau = rt.update(k * dt, d.qpos.copy(), d.qvel.copy())
            d.qfrc_applied[:] = tau
            mujoco.mj_step(m, d)
            k += 1
            if i in marks:
                point(i, t_start)
        wall = time.perf_counter() - t_start
    finally:
        rt.deactivate()
        if not a.gc_on:
            gc.unfreeze()
            if was:
                gc.enable()
    end_kb = res["points"][-1]["rss_kb"]
    growth_mb = (end_kb - start_kb) / 1024
    res.update({"wall_s": wall, "wall_per_update_us": wall / a.updates * 1e6, "rss_start_kb": start_kb,
                "rss_end_kb": end_kb, "rss_growth_mb": growth_mb,
                "rss_max_growth_mb": (max(p["rss_kb"] for p in res["points"]) - start_kb) / 1024,
                "passed": bool(growth_mb < LIMIT_MB), "stats": rt.stats(), "fault": rt.fault,
                "simulated_s": k * dt, "q_final": d.qpos.tolist()})
    print(f"{a.updates} updates in {wall:.0f} s ({res['wall_per_update_us']:.1f} us a period): RSS "
          f"{start_kb / 1024:.2f} -> {end_kb / 1024:.2f} MB ({growth_mb:+.3f} MB; limit {LIMIT_MB} MB: "
          f"{'passed' if res['passed'] else 'FAILED'}); fault {rt.fault}")
    if a.out:
        atomic_write_json(a.out, res)
    return 0 if res["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
