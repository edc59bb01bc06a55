"""A closed loop on MuJoCo's C engine: `mujoco.mj_step` on the same MJCF arm (RK4 at the
control period) as the robot, a RealTimeController as the controller, paced by the wall
clock or as fast as possible (run_loop); what a robot sees of the pacing (response_stats)
and the run's metrics with the rollout's definitions (loop_metrics). The command
`ncptc realtime` writes them with the controller's latency account."""
from __future__ import annotations

import gc
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from ncptc_jax.app import api as _api
from ncptc_jax.app import build as _build
from ncptc_jax.laws import references
from ncptc_jax.realtime.controller import RealTimeController
from ncptc_jax.sim import rollout

AUTO_MARGIN_S = 30e-6  # warm_us = "auto": the prewarm is meant to end this long [s] before the period
AUTO_WEIGHT = 0.1  # warm_us = "auto": weight of each prewarm's duration in the running estimate
AUTO_START_S = 100e-6  # warm_us = "auto": the estimate before the first prewarm [s]


def mujoco_robot(cfg, built):
    """(MjModel, MjData) of the configured arm for MuJoCo's C engine, at the built initial
    state (qpos = q0, qvel = qd0)."""
    import mujoco

    from ncptc_jax.models.mjcf import mj_model_for

    arm, _, phys = _build.make_arm(cfg)
    m = mj_model_for(cfg, phys, arm)
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(built.params.q0, float)
    d.qvel[:] = np.asarray(built.params.qd0, float)
    return m, d


def check_pacing(spin_us, warm_us):
    """Raise ValueError naming the field and its range for a bad spin_us (a number >= 0,
    inf: never sleep) or warm_us ('auto' or a finite number >= 0) [us]."""
    if isinstance(spin_us, str) or math.isnan(spin_us) or spin_us < 0:
        raise ValueError(f"spin_us = {spin_us!r}: must be a number >= 0 [us]")
    if warm_us != "auto" and (isinstance(warm_us, str) or warm_us < 0 or not math.isfinite(warm_us)):
        raise ValueError(f"warm_us = {warm_us!r}: must be 'auto' or a finite number >= 0 [us]")


def run_loop(rt: RealTimeController, seconds: float, paced: bool = True, spin_us: float = 200.0,
             gc_off: bool = True, warm_us: float | str = 0.0, after_update=None):
    """Close the loop with MuJoCo's C engine as the robot: each period read q, qd; call the
    controller; apply tau (qfrc_applied); mj_step. rt: a configured RealTimeController
    (activated here at the model's initial state, deactivated at the end); steps =
    round(seconds / rt.dt).

    Paced: each period starts at t0 + k dt on the wall clock (sleep, then a spin for the
    last `spin_us` [us]); a late step starts the next one at once. warm_us > 0 (paced
    only): `rt.prewarm()` is called `warm_us` [us] before each period starts, inside the
    spun part (so the lead is at most spin_us; best a little over the prewarm's own
    duration, so that it ends just before the period). warm_us = "auto": the lead follows
    the prewarm's own time (a running average of its durations, weight AUTO_WEIGHT, plus
    AUTO_MARGIN_S), so that it ends shortly before the period when the host is quiet and
    starts earlier when the host slows it. gc_off: Python's cyclic garbage collector is
    frozen and paused for the loop and restored after (a collection inside a period is a
    latency spike). after_update(k): called in each period right after `update`, before
    the physics step (benchmarks/realtime_host_noise.py times a fixed workload there).

    Returns the recorded arrays (dict of numpy): t (steps,), q, qd, tau (steps, n),
    theta_hat (steps, m), lambda_min, ie_time (steps,), late_us (steps,): how late each
    period started [us] (0 unpaced), latency_us (steps,): each update's compute time
    (RealTimeController.last_latency_s) [us], every period's however long the run (the
    controller's own account keeps a fixed window)."""
    check_pacing(spin_us, warm_us)
    if not gc_off:
        return _run_loop(rt, seconds, paced, spin_us, warm_us, after_update)
    was = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        return _run_loop(rt, seconds, paced, spin_us, warm_us, after_update)
    finally:
        gc.unfreeze()
        if was:
            gc.enable()


def _run_loop(rt: RealTimeController, seconds: float, paced: bool, spin_us: float, warm_us: float | str,
              after_update):
    import mujoco

    m, d = mujoco_robot(rt.cfg, rt.built)
    dt = rt.dt
    steps = int(round(seconds / dt))
    n = rt.n
    rec = {k: np.zeros((steps, n)) for k in ("q", "qd", "tau")}
    rec["theta_hat"] = np.zeros((steps, rt.m))
    rec["lambda_min"] = np.zeros(steps)
    rec["ie_time"] = np.full(steps, np.inf)
    rec["t"] = np.arange(steps) * dt
    rec["late_us"] = np.zeros(steps)
    rec["latency_us"] = np.zeros(steps)
    rt.activate(d.qpos.copy(), d.qvel.copy())
    auto = warm_us == "auto"  # lead = a running estimate of the prewarm's own time + AUTO_MARGIN_S
    est = AUTO_START_S
    warm = min(est + AUTO_MARGIN_S if auto else warm_us * 1e-6, spin_us * 1e-6)
    start = time.perf_counter()
    for k in range(steps):
        if paced:
            target = start + k * dt
            now = time.perf_counter()
            if target - now > spin_us * 1e-6:
                time.sleep(target - now - spin_us * 1e-6)
            if warm > 0 and time.perf_counter() < target - warm:
                while time.perf_counter() < target - warm:
                    pass
                w0 = time.perf_counter()
                rt.prewarm()
                if auto:
                    est += AUTO_WEIGHT * (time.perf_counter() - w0 - est)
                    warm = min(est + AUTO_MARGIN_S, spin_us * 1e-6)
            while time.perf_counter() < target:
                pass
            rec["late_us"][k] = (time.perf_counter() - target) * 1e6
        q, qd = d.qpos.copy(), d.qvel.copy()
        tau = rt.update(k * dt, q, qd)
        if after_update is not None:
            after_update(k)
        rec["q"][k], rec["qd"][k], rec["tau"][k] = q, qd, tau
        rec["theta_hat"][k] = rt.theta_hat
        rec["lambda_min"][k] = rt.lambda_min
        rec["ie_time"][k] = rt.ie_time
        rec["latency_us"][k] = rt.last_latency_s * 1e6
        d.qfrc_applied[:] = tau
        mujoco.mj_step(m, d)
    rt.deactivate()
    return rec


def response_stats(late_us, latency_us, period_s) -> dict:
    """What a robot sees of a paced loop: per period, the torque is ready `late + compute`
    after the period's start (late_us: how late the period started, run_loop's; latency_us:
    update's compute time, run_loop's latency_us) [us], arrays of one length.
    Returns response_p50_us, response_p99_us, response_p999_us and response_misses (the
    periods whose torque was ready after the period of period_s [s] ended)."""
    r = np.asarray(late_us, float) + np.asarray(latency_us, float)
    return {"response_p50_us": float(np.percentile(r, 50)), "response_p99_us": float(np.percentile(r, 99)),
            "response_p999_us": float(np.percentile(r, 99.9)), "response_misses": int(np.sum(r > period_s * 1e6))}


def loop_metrics(rt: RealTimeController, rec: dict):
    """(metrics.json content, rollout.Trajectory) of a loop run (run_loop's rec), with the
    definitions of `ncptc run`: the rollout's own streaming metrics (rollout.update_metrics)
    scanned over the recorded samples, against the run's bounds (api.initial_error_bounds),
    and the figures of api.trajectory_metrics over len(t) * dt. The keys are those of
    api.run_metrics but nominal_model_source; MuJoCo's arm keeps its parameters, so no
    payload change is counted."""
    b = rt.built
    p = b.params
    dtype = b.dtype
    t = jnp.asarray(rec["t"], dtype)
    q = jnp.asarray(rec["q"], dtype)
    qd = jnp.asarray(rec["qd"], dtype)
    tau = jnp.asarray(rec["tau"], dtype)
    q_d, qd_d, _ = jax.vmap(lambda tt: references.derivatives(p.ref, tt))(t)
    d_lo, d_hi = (jnp.asarray(x, dtype) for x in _api.initial_error_bounds(b))

    def body(c, x):
        met, tau_prev, k = c
        tt, qq, qqd, qq_d, ta, ie = x
        met, tr, tau_safe = rollout.update_metrics(p.ppf, met, d_lo, d_hi, tt, k, qq, qqd, qq_d, ta, tau_prev, ie, rt.dt)
        return (met, tau_safe, k + 1), (d_lo * tr.chi, d_hi * tr.chi)

    (met, _, _), (lower, upper) = jax.lax.scan(body, (rollout.init_metrics(rt.n, dtype), jnp.zeros(rt.n, dtype),
                                                      jnp.int32(0)),
                                               (t, q, qd, q_d, tau, jnp.asarray(rec["ie_time"], dtype)))
    th = rec["theta_hat"] if rt.m else np.zeros((len(rec["t"]), 0))
    record = rollout.Record(np.asarray(t), np.asarray(q), np.asarray(qd), np.asarray(q_d), np.asarray(qd_d),
                            np.asarray(tau), th, np.asarray(lower), np.asarray(upper), rec["lambda_min"])
    traj = rollout.Trajectory(record, jax.tree_util.tree_map(np.asarray, met), th[-1])
    return _api.trajectory_metrics(b, traj, len(rec["t"]) * rt.dt), traj
