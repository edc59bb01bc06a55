"""`ncptc bench --out DIR [--quick] [--parts ...]`: env-steps per second of the full NCLPTC
loop (plant + controller + learning law) against batch size, for the closed-form 2-link
plant and the MJX plants (2-link, 6-joint), with references measured in the same process:
bare mjx.step at the same batch and MuJoCo's C mj_step; the n-link regressor and control
step against MuJoCo's C functions and Pinocchio (`nlink`), a breakdown of the learning
law's cost (`ablation`) and one control step's latency (`latency`). Writes DIR/bench.json
(device named) atomically after every case.

This module is what an installed `ncptc bench` needs. The NumPy implementation of the
same loop, the baseline the JAX loop was compared with (`speedup_vs_numpy_at_1024`), is a
test oracle kept in the checkout: `python benchmarks/numpy_baseline.py` (benchmarks/README.md).
"""
from __future__ import annotations

import argparse
import copy
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ncptc_jax.app import build
from ncptc_jax.app import config
from ncptc_jax.sim import rollout
from ncptc_jax.app.io import atomic_write_json
from ncptc_jax.app.shipped import shipped_config

# the parts of `ncptc bench --parts` and the default selection
PARTS = ("closed", "mjx2", "mjx6", "nlink", "ablation", "latency")
DEFAULT_PARTS = ("closed", "mjx2", "mjx6", "latency")
NUMPY_PART = ("numpy: the NumPy baseline is not in the installed package; it runs from a checkout of the "
              "repository: python benchmarks/numpy_baseline.py [--quick] [--out FILE] (the NumPy loop beside "
              "the closed-form JAX loop, with speedup_vs_numpy_at_1024)")


def check_parts(parts: str | None) -> set:
    """The parts a `--parts` value names (None or empty: DEFAULT_PARTS). ConfigError naming
    `--parts` for `numpy` (a checkout script now) and for a name that is not a part."""
    names = [p.strip() for p in (parts or "").split(",") if p.strip()] or list(DEFAULT_PARTS)
    if "numpy" in names:
        raise config.ConfigError("--parts", NUMPY_PART)
    unknown = [p for p in names if p not in PARTS]
    if unknown:
        raise config.ConfigError("--parts", f"{','.join(unknown)}: not a part; choose from {','.join(PARTS)}")
    return set(names)


def bench_config(name, steps, dt=0.001, **over):
    """The shipped config `name` for a benchmark of `steps` steps: metrics only (one
    sample kept), T_e no longer than the horizon, `over` ("section.key": value) applied."""
    cfg = config.load(shipped_config(name))
    cfg = copy.deepcopy(cfg)
    cfg["run"]["horizon"] = steps * dt
    cfg["run"]["record_every"] = steps  # metrics only: one sample kept
    cfg["learning"]["T_e"] = min(cfg["learning"]["T_e"], steps * dt)
    for k, v in over.items():
        sec, key = k.split(".")
        cfg[sec][key] = v
    return cfg


def _time(f, *a, reps=2):
    t0 = time.perf_counter()
    jax.block_until_ready(f(*a))
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*a))
        best = min(best, time.perf_counter() - t0)
    return first, best


def _memory_per_env(f, p, batch):
    try:
        ma = f.lower(p).compile().memory_analysis()
        tot = ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes
        return tot / batch
    except Exception:  # noqa: BLE001 - not every backend reports it
        return None


def _hlo_counts(compiled):
    """Kernel-level size of a compiled rollout: fusions and library (custom) calls."""
    try:
        txt = compiled.as_text()
    except Exception:  # noqa: BLE001
        return {}
    return {"fusions": txt.count(" fusion("), "custom_calls": txt.count("custom-call("),
            "library_calls": sum(txt.count(k) for k in ("cusolver", "lapack", "cublas"))}


def loop_case(name, plant, batches, steps, shard=False, unroll=1, sink=None, **over):
    """Rows of the loop benchmark; `sink(rows)` is called after each batch size, so a part
    cut off by a time limit keeps what it measured."""
    cfg = bench_config(name, steps, **{"plant.kind": plant, **over})
    b = build.build(cfg)
    f = rollout.make_rollout(b.scenario, batched=True, unroll=unroll)
    rows = []
    for bs in batches:
        p = rollout.batch_params(b.params, bs)
        e0 = p.q0 - b.params.q0
        p = p._replace(q0=b.params.q0[None] * jnp.linspace(0.999, 1.001, bs, dtype=b.dtype)[:, None] + e0)
        if shard and len(jax.local_devices()) > 1 and bs % len(jax.local_devices()) == 0:
            p = rollout.shard_batch(p)
        first, best = _time(f, p)
        rows.append({"batch": bs, "steps": steps, "compile_plus_first_s": first, "run_s": best,
                     "env_steps_per_s": bs * steps / best, "memory_per_env_bytes": _memory_per_env(f, p, bs)})
        print(f"  {name}/{plant} batch {bs:6d}: {bs * steps / best:12.4g} env-steps/s (first call {first:.1f}s)",
              flush=True)
        if sink is not None:
            sink(rows)
    return rows


def bare_mjx(name, batches, steps, stepper="mjx"):
    """Bare physics, vmapped over the batch: `mjx.step` ("mjx") or the library's RK4 around
    mjx.forward ("scan", plants.rk4_scan), on the same model."""
    from mujoco import mjx

    from ncptc_jax.models import plants
    from ncptc_jax.models.mjcf import mj_model_for

    stepf = {"mjx": mjx.step, "scan": plants.rk4_scan}[stepper]

    cfg = bench_config(name, steps, **{"plant.kind": "mjx"})
    b = build.build(cfg)
    arm_phys = build.make_arm(cfg)
    m = mj_model_for(cfg, arm_phys[2], arm_phys[0])
    mx = mjx.put_model(m, impl="jax")
    d0 = mjx.make_data(mx)

    @jax.jit
    def run(d):
        def body(d, _):
            return jax.vmap(lambda dd: stepf(mx, dd))(d), None
        return jax.lax.scan(body, d, None, length=steps)[0].qpos

    rows = []
    for bs in batches:
        d = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (bs,) + x.shape), d0)
        first, best = _time(run, d)
        rows.append({"batch": bs, "steps": steps, "env_steps_per_s": bs * steps / best, "run_s": best})
        print(f"  bare {'mjx.step' if stepper == 'mjx' else 'rk4_scan'} {name} batch {bs:6d}: "
              f"{bs * steps / best:12.4g} env-steps/s", flush=True)
    del b
    return rows


def c_mj_step(name, steps):
    import mujoco

    from ncptc_jax.models.mjcf import mj_model_for

    cfg = bench_config(name, steps, **{"plant.kind": "mjx"})
    arm, _, phys = build.make_arm(cfg)
    m = mj_model_for(cfg, phys, arm)
    d = mujoco.MjData(m)
    t0 = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(m, d)
    return steps / (time.perf_counter() - t0)


def step_latency(reps=2000):
    """Single-environment latency of one control step (controller only, jitted, host call)."""
    cfg = bench_config("case1_regulation", 10)
    b = build.build(cfg)
    ctrl, g, p = b.scenario.controller, b.params.gains, b.params
    st = ctrl.init(g, 0.0, p.q0, p.qd0, p.ref)
    f = jax.jit(lambda st, t, q, qd: ctrl.step(g, st, t, q, qd, p.ref)[:2])
    t = jnp.asarray(0.1, b.dtype)
    jax.block_until_ready(f(st, t, p.q0, p.qd0))
    lat = []
    for _ in range(reps):
        t0 = time.perf_counter()
        out = f(st, t, p.q0, p.qd0)
        jax.block_until_ready(out)
        lat.append(time.perf_counter() - t0)
    lat = np.asarray(lat)
    return {"median_us": float(np.median(lat) * 1e6), "p99_us": float(np.percentile(lat, 99) * 1e6)}


def _per_call_us(f, args, reps):
    """Median and p99 [us] of single host calls of f(*args) (result waited for)."""
    jax.block_until_ready(f(*args))
    ts = np.empty(reps)
    for i in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts[i] = time.perf_counter() - t0
    return float(np.median(ts) * 1e6), float(np.percentile(ts, 99) * 1e6)


def _in_scan_us(fn, n, reps=5, length=1000):
    """[us] per evaluation of fn(q, qd, v, a) inside one compiled lax.scan over `length`
    random states (no host dispatch per call: the cost inside a control loop)."""
    X = jnp.asarray(np.random.default_rng(0).uniform(-1.5, 1.5, (length, 4, n)), jnp.float32)

    @jax.jit
    def many(X):
        return jax.lax.scan(lambda c, x: (c + jnp.sum(fn(x[0], x[1], x[2], x[3])), None), jnp.float32(0.0), X)[0]

    _, best = _time(many, X, reps=reps)
    return best / length * 1e6


def nlink_part(quick):
    """Per arm (2-, 6-, 7-joint): the regressor per call for the recursive implementation,
    the previous (Lagrangian) one, MuJoCo's C mj_inverse and Pinocchio's
    computeJointTorqueRegressor (if `pin` is installed), all in this process; one full
    NCLPTC control step through the real-time wrapper against MuJoCo's C engine (median,
    p99); the compile time of a rollout. `main` makes CPU dispatch synchronous for it."""
    import mujoco

    from ncptc_jax import realtime
    from ncptc_jax.models.arm import MODELS, load_arm

    reps = 300 if quick else 2000
    try:
        import pinocchio as pin
    except ImportError:  # the optional benchmark extra
        pin = None
    rows = []
    for name, cfg_name in (("two_link", "case1_regulation"), ("vp6242", "vp6242_tracking"), ("panda", "panda_tracking")):
        t0 = time.perf_counter()
        arm = load_arm.__wrapped__(name)  # uncached: the start-up cost of a run
        load_s = time.perf_counter() - t0
        n = arm.n
        x = [jnp.asarray(v, jnp.float32) for v in np.random.default_rng(1).uniform(-1, 1, (4, n))]
        row = {"arm": name, "n": n, "m_full": arm.m_full, "r_base": arm.m, "load_arm_s": load_s}
        for label, fn in (("recursive", arm.full_regressor), ("lagrangian_previous", arm.lagrangian_full_regressor)):
            f = jax.jit(fn)
            t0 = time.perf_counter()
            jax.block_until_ready(f(*x))
            row[f"regressor_{label}_compile_s"] = time.perf_counter() - t0
            med, p99 = _per_call_us(f, x, reps if label == "recursive" else max(100, reps // 10))
            row[f"regressor_{label}_call_us"] = med
            row[f"regressor_{label}_call_p99_us"] = p99
            row[f"regressor_{label}_in_scan_us"] = _in_scan_us(fn, n, length=1000 if label == "recursive" else 100)
        m = mujoco.MjModel.from_xml_path(str(MODELS / f"{name}.xml"))
        d = mujoco.MjData(m)
        d.qpos[:], d.qvel[:], d.qacc[:] = (np.asarray(v, float) for v in x[:3])
        ts = np.empty(reps)
        for i in range(reps):
            t0 = time.perf_counter()
            mujoco.mj_inverse(m, d)
            ts[i] = time.perf_counter() - t0
        row["mj_inverse_call_us"] = float(np.median(ts) * 1e6)
        if pin is not None:
            pm = pin.buildModelFromMJCF(str(MODELS / f"{name}.xml"))
            pm.gravity.linear = np.asarray(m.opt.gravity)
            pd = pm.createData()
            q, v, a = (np.asarray(u, float) for u in x[:3])
            for i in range(reps):
                t0 = time.perf_counter()
                pin.computeJointTorqueRegressor(pm, pd, q, v, a)
                ts[i] = time.perf_counter() - t0
            row["pinocchio_regressor_call_us"] = float(np.median(ts) * 1e6)
            # the yardstick computes the same dynamics: RNEA against mj_inverse less damping and armature
            mujoco.mj_inverse(m, d)
            ref = d.qfrc_inverse - m.dof_damping * d.qvel - m.dof_armature * d.qacc
            row["pinocchio_rnea_vs_mj_inverse_max_abs"] = float(np.max(np.abs(pin.rnea(pm, pd, q, v, a) - ref)))
            row["ratio_recursive_in_scan_to_pinocchio"] = row["regressor_recursive_in_scan_us"] / row["pinocchio_regressor_call_us"]
            row["ratio_recursive_call_to_pinocchio"] = row["regressor_recursive_call_us"] / row["pinocchio_regressor_call_us"]
        # one full control step (the real-time wrapper, MuJoCo C as the robot, unpaced); for the
        # 7-joint arm also its real-time config (refresh = "block", no lambda_min monitor)
        for key, cname in (("control_step", cfg_name),) + ((("control_step_realtime", "panda_realtime"),)
                                                           if name == "panda" else ()):
            cfg = config.load(shipped_config(cname))
            rt = realtime.RealTimeController(cfg).configure()
            realtime.run_loop(rt, 0.5 if quick else 3.0, paced=False)
            st = rt.stats()
            row.update({f"{key}_config": cname, f"{key}_refresh": cfg["learning"]["refresh"],
                        **{f"{key}_{q}_us": st[f"{q}_us"] for q in ("p50", "p99", "p999", "max")},
                        f"{key}_compile_s": rt.compile_s})
        # compile time of a (short) rollout of the config, MJX plant for the n-link arms
        cfg = bench_config(cfg_name, 20)
        b = build.build(cfg)
        t0 = time.perf_counter()
        rollout.make_rollout(b.scenario).lower(b.params).compile()
        row["rollout_compile_s"] = time.perf_counter() - t0
        rows.append(row)
        print("  " + ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()),
              flush=True)
    return rows


ABLATION = {  # what each learning-law piece costs in the scan body (closed-form 2-link)
    "full (lapack eigh)": {},
    "full (jacobi eigh)": {"learning.eigh": "jacobi"},
    "no lambda_min monitor (lapack)": {"learning.monitor": False},
    "explicit step, no monitor (no eigh at all)": {"learning.monitor": False, "learning.step": "explicit"},
    "no learning (learn=false, no monitor)": {"learning.monitor": False, "learning.learn": False},
}


def ablation(batch, steps, unrolls=(1, 4)):
    """Throughput of the closed-form 2-link loop with parts of the learning law switched off
    or replaced, at one batch size: a measured breakdown of where a step's time goes."""
    rows = []
    for label, over in ABLATION.items():
        for u in (unrolls if label == "full (lapack eigh)" else (1,)):
            cfg = bench_config("case1_regulation", steps, **{"plant.kind": "closed_form", **over})
            b = build.build(cfg)
            f = rollout.make_rollout(b.scenario, batched=True, unroll=u)
            p = rollout.batch_params(b.params, batch)
            t0 = time.perf_counter()
            compiled = f.lower(p).compile()  # compiled once: timed and inspected
            compile_s = time.perf_counter() - t0
            first, best = _time(compiled, p)
            row = {"variant": label, "unroll": u, "batch": batch, "steps": steps,
                   "compile_plus_first_s": compile_s + first, "run_s": best,
                   "env_steps_per_s": batch * steps / best, "us_per_step": 1e6 * best / steps,
                   **_hlo_counts(compiled)}
            rows.append(row)
            print(f"  ablation {label:45s} unroll {u}: {row['env_steps_per_s']:10.4g} env-steps/s, "
                  f"{row['us_per_step']:8.1f} us/step, {row.get('fusions')} fusions, "
                  f"{row.get('custom_calls')} custom calls", flush=True)
    return rows


def main(args):
    parts = check_parts(getattr(args, "parts", None))
    out = Path(args.out)
    if "nlink" in parts:
        # latency figures: each call on the calling thread; this must be set before the
        # CPU client exists (before jax.devices()), later it has no effect
        jax.config.update("jax_cpu_enable_async_dispatch", False)
    dev = jax.devices()[0]
    gpu = dev.platform == "gpu"
    quick = args.quick
    over = {"learning.eigh": args.eigh} if getattr(args, "eigh", None) else {}
    if getattr(args, "refresh", None):
        over["learning.refresh"] = args.refresh
    res = {"device": f"{dev.platform}: {dev.device_kind}", "devices": len(jax.devices()), "jax": jax.__version__,
           "eigh": getattr(args, "eigh", None) or "config default",
           "refresh": getattr(args, "refresh", None) or "config default",
           "host": platform.processor() or platform.machine(), "python": sys.version.split()[0], "quick": quick}
    path = out / "bench.json"

    def save():
        atomic_write_json(path, res)

    def sink(key):
        def f(rows):
            res[key] = rows
            save()
        return f

    steps = 200 if quick else 1000
    if gpu:
        batches = [1, 4096, 65536, 262144, 524288] if not quick else [1, 1024, 16384]
    else:
        batches = [1, 16, 256, 1024, 4096] if not quick else [1, 64, 1024]
    print(f"device {res['device']}", flush=True)
    if "closed" in parts:
        res["closed_form_2link"] = loop_case("case1_regulation", "closed_form", batches, steps,
                                             sink=sink("closed_form_2link"), **over)
        save()
    if "closed" in parts and len(jax.local_devices()) > 1:
        res["closed_form_2link_sharded"] = loop_case("case1_regulation", "closed_form", batches, steps, shard=True,
                                                     **over)
        save()
    mjx_b = [1, 256, 4096] if gpu else ([1, 64] if quick else [1, 64, 512])
    if "mjx2" in parts:
        res["mjx_2link"] = loop_case("case1_regulation", "mjx", mjx_b, steps, sink=sink("mjx_2link"), **over)
        res["bare_mjx_2link"] = bare_mjx("case1_regulation", mjx_b, steps)
        res["c_mj_step_2link_steps_per_s"] = c_mj_step("case1_regulation", 20000)
        save()
    if "mjx6" in parts and (not quick or gpu):
        b6 = [256, 4096] if gpu else [1, 8]
        s6 = 200 if gpu else 50
        res["mjx_6joint"] = loop_case("vp6242_tracking", "mjx", b6, s6, sink=sink("mjx_6joint"), **over)
        res["bare_mjx_6joint"] = bare_mjx("vp6242_tracking", b6, s6)
        res["mjx_6joint_loop_over_bare"] = {r["batch"]: r["env_steps_per_s"] / bb["env_steps_per_s"]
                                            for r, bb in zip(res["mjx_6joint"], res["bare_mjx_6joint"])}
        save()
        # the physics alone with the loop's own stepper (plant.mjx_rk4 = "scan"), and the loop
        # stepped by mjx.step ("mjx"): like-for-like ratios beside the one against mjx.step
        res["bare_rk4_scan_6joint"] = bare_mjx("vp6242_tracking", b6, s6, stepper="scan")
        res["mjx_6joint_loop_over_bare_rk4_scan"] = {
            r["batch"]: r["env_steps_per_s"] / bb["env_steps_per_s"]
            for r, bb in zip(res["mjx_6joint"], res["bare_rk4_scan_6joint"])}
        save()
        res["mjx_6joint_mjx_step"] = loop_case("vp6242_tracking", "mjx", b6, s6, sink=sink("mjx_6joint_mjx_step"),
                                               **{**over, "plant.mjx_rk4": "mjx"})
        res["mjx_6joint_mjx_step_loop_over_bare"] = {
            r["batch"]: r["env_steps_per_s"] / bb["env_steps_per_s"]
            for r, bb in zip(res["mjx_6joint_mjx_step"], res["bare_mjx_6joint"])}
        res["c_mj_step_6joint_steps_per_s"] = c_mj_step("vp6242_tracking", 20000)
        save()
    if "nlink" in parts:
        res["nlink"] = nlink_part(quick)
        res["xla_flags"] = __import__("os").environ.get("XLA_FLAGS", "")
        save()
    if "ablation" in parts:
        res["ablation_closed_form_2link"] = ablation(65536 if gpu else 1024, 200 if gpu else 100)
        save()
    if "latency" in parts:
        res["control_step_latency"] = step_latency(300 if quick else 2000)
        save()
    print(f"-> {path}")
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="out/bench")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--parts", default=None,
                    help=f"comma list of {','.join(PARTS)} (default {','.join(DEFAULT_PARTS)})")
    ap.add_argument("--eigh", default=None, choices=["lapack", "jacobi"], help="override learning.eigh")
    ap.add_argument("--refresh", default=None, choices=["step", "block"], help="override learning.refresh")
    sys.exit(main(ap.parse_args()))
