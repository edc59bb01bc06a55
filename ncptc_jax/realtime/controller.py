"""RealTimeController: one compiled call per control period, state held between calls, and
the guard on the torque path.

    rt = RealTimeController(cfg)            # any controller of the library, from a config
    rt.configure()                          # build, compile ahead of time, warm up
    rt.activate(q, qd)                      # reset the state at the measured q, qd
    tau = rt.update(t, q, qd)               # each period: (t since activation, q, qd) -> tau
    rt.deactivate()                         # stop; rt.stats() holds the deadline account

Nothing is traced or compiled after `configure`. Each `update` passes the controller state
packed into a few vectors (donated, so updated in place; packing.StatePacker) and one input
vector [t, q, qd, tau_last] (1 + 3 n), and gets one output vector back,
[tau (n), ok, lambda_min, ie_time, theta_hat (m)]: no new shapes, and a dispatch cost that
does not grow with the number of leaves of the controller's state (a state pytree passed
leaf by leaf pays a per-leaf cost on every call).

The torque path is guarded, every limit a field of Safety (the config's `[realtime]` table):

* measurement check: a measurement is refused unless t is one real number and q, qd are
  each exactly (n,) of a real floating or integer dtype (numpy casts those to the
  controller's float by kind; bool, complex, string and object arrays are refused), with
  every entry finite in the controller's dtype (a float64 beyond float32's range is inf
  there). The form is checked in Python before anything is written into the input vector
  (nothing is broadcast: a scalar q is refused, not copied to every joint); finiteness is
  checked inside the compiled step, on the values it computes with. Nothing is raised: a
  refused measurement is a bad step (below), and `last_bad` says what was wrong. Numpy
  arrays take the allocation-free path; other sequences are converted (np.asarray) first;
* non-finite guard: a bad step (a refused measurement, or a NaN or inf in the controller's
  torque or its new state) never reaches the output: the last good torque is held and the
  state is kept (a refused form skips the compiled step, the rest run it and discard its
  state); after `max_bad_steps` consecutive bad steps the controller faults (`fault` says
  why) and from then on outputs zero torque until it is activated again. The state may
  hold inf by design (ie_time before interval excitation), never NaN: the state check is
  for NaN;
* torque-rate limit `rate_max` [N m/s] (per period: |tau - tau_last| <= rate_max dt);
* torque saturation `tau_max` [N m] (default: controller.tau_max), applied last:
  |tau| <= tau_max at every output;
* deadline account: each update's own compute time (the host call, dispatch included)
  against `deadline` (default: the control period), in fixed memory (latency.LatencyStats):
  count, misses, max and mean over the whole activation, p50 / p99 / p99.9 exact over the
  last `latency_window` updates, and optionally a trace of the last `latency_trace`.

The learning controllers' filters are given the torque actually applied (after the guard,
rate limit and saturation), so that the filtered torque matches what the arm received.
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ncptc_jax.app import build as _build
from ncptc_jax.realtime import packing
from ncptc_jax.realtime.latency import DEFAULT_WINDOW, LatencyStats

_REAL_KINDS = "fiu"  # numpy dtype kinds update accepts for q, qd: real floating, signed, unsigned


@dataclasses.dataclass
class Safety:
    """Limits of the torque path (module docstring). tau_max: (n,) or scalar [N m] (inf:
    the controller's tau_max); rate_max [N m/s] (inf: off); max_bad_steps: consecutive bad
    steps before a fault (libfranka stops after 20 lost packets); deadline [s] (None: the
    control period)."""

    tau_max: Any = math.inf
    rate_max: float = math.inf
    max_bad_steps: int = 20
    deadline: float | None = None


def safety_from_config(cfg) -> Safety:
    """Safety of a validated config's `[realtime]` table (absent: the defaults); tau_max
    broadcast to (n,), its infinite entries taken from controller.tau_max."""
    rt = cfg.get("realtime") or {}
    n = cfg["n"]
    tau_max = np.broadcast_to(np.asarray(rt.get("tau_max", math.inf), float), (n,))
    ctrl_max = np.broadcast_to(np.asarray(cfg["controller"]["tau_max"], float), (n,))
    tau_max = np.where(np.isfinite(tau_max), tau_max, ctrl_max)
    return Safety(tau_max.copy(), float(rt.get("rate_max", math.inf)), int(rt.get("max_bad_steps", 20)),
                  rt.get("deadline") or None)


def _commit_applied(state, tau):
    """The learning controllers' filters get the applied torque (their filt.taup)."""
    filt = getattr(state, "filt", None)
    if filt is None or not hasattr(filt, "taup"):
        return state
    return state._replace(filt=filt._replace(taup=tau.astype(filt.taup.dtype)))


def guarded_step(ctrl, g, ref, packer: packing.StatePacker, n: int, tau_max, dtau):
    """The compiled step of RealTimeController, before jit: (packed state, input vector) ->
    (packed state, output vector), as in the module docstring. tau_max: (n,) [N m];
    dtau: the largest torque change per period (rate_max dt) [N m].

    Invariants of the output torque tau: finite; |tau - tau_last| <= dtau before the
    saturation; |tau| <= tau_max. Where the step is bad (non-finite t, q, qd or torque, or a
    NaN in the new state) the output torque is tau_last (saturated) and the output state is
    the input state. `ok` (output n): 1 for a good step, -1 for a non-finite t, q or qd, 0
    for any other bad step."""

    def step(flat, inp):
        st = packer.unpack(flat)
        t, q, qd, tau_last = inp[0], inp[1:1 + n], inp[1 + n:1 + 2 * n], inp[1 + 2 * n:]
        ok_in = jnp.isfinite(t) & jnp.all(jnp.isfinite(q)) & jnp.all(jnp.isfinite(qd))
        qs, qds = jnp.where(ok_in, q, 0.0), jnp.where(ok_in, qd, 0.0)
        ts = jnp.where(ok_in, t, 0.0)
        tau_c, st_new, info = ctrl.step(g, st, ts, qs, qds, ref)
        ok_tau = ok_in & jnp.all(jnp.isfinite(tau_c))
        tau = jnp.where(ok_tau, tau_c, tau_last)
        tau = jnp.clip(tau, tau_last - dtau, tau_last + dtau)
        tau = jnp.clip(tau, -tau_max, tau_max)
        new_flat = packer.pack(_commit_applied(st_new, tau))  # one packing per step
        # the state may hold inf by design (ie_time before IE), never NaN
        ok = ok_tau & ~jnp.any(jnp.stack([jnp.any(jnp.isnan(c)) for c in new_flat]))
        tau = jnp.where(ok, tau, jnp.clip(tau_last, -tau_max, tau_max))
        out_flat = tuple(jnp.where(ok, c, c0) for c, c0 in zip(new_flat, flat))
        th = jnp.where(ok, info.theta_hat, st.theta_hat)
        code = jnp.where(ok, 1.0, jnp.where(ok_in, 0.0, -1.0)).astype(tau.dtype)
        diag = jnp.stack([code, jnp.asarray(info.lambda_min, tau.dtype),
                          jnp.asarray(info.ie_time, tau.dtype)])
        out = jnp.concatenate([tau, diag, th.astype(tau.dtype)])
        return out_flat, out

    return step


class RealTimeController:
    """Stateful real-time wrapper around any controller of the library (module docstring).

    cfg: a validated config (config.load); controller: a name (default controller.name);
    safety: a Safety (default from the config's [realtime] table); latency_window: the
    number of last updates the deadline account's percentiles are exact over (default
    2^16, 512 KiB); latency_trace: K > 0 keeps the last K update times as well
    (trace_us(); default 0: off).
    Attributes after configure: n, m, dt, dtype, compile_s, monitor_eigh, built (the
    app.build.Built), packer, latency (the update times' latency.LatencyStats); after each
    update: last_tau (n,), theta_hat (m,), lambda_min, ie_time, fault (None or a reason),
    bad_steps, last_bad (None or why the last bad step was bad), last_latency_s.
    """

    def __init__(self, cfg, controller: str | None = None, safety: Safety | None = None,
                 latency_window: int = DEFAULT_WINDOW, latency_trace: int = 0):
        self.cfg = cfg
        self.name = controller or cfg["controller"]["name"]
        self.safety = safety or safety_from_config(cfg)
        self.latency_window = int(latency_window)
        self.latency_trace = int(latency_trace)
        if self.latency_window < 1 or self.latency_trace < 0:
            raise ValueError(f"latency_window = {latency_window!r}, latency_trace = {latency_trace!r}: "
                             "must be integers, the window >= 1 and the trace >= 0 [updates]")
        self._configured = False
        self.active = False

    # ------------------------------------------------------------------ lifecycle
    def configure(self):
        """Build the controller, compile the step for one environment, warm it up.

        learning.monitor_eigh = "auto" becomes "lapack" here (the learning controllers'
        lambda_min monitor): "auto" picks the fused Jacobi sweeps for small m, which pay off
        batched; one environment's step runs one library call at a time, where LAPACK's
        syevd costs less per call (benchmarks/realtime_step_parts.py times the parts).
        The state is held in packing.small_layout (every buffer small where that is
        possible); the deadline account's buffers (latency.LatencyStats) are allocated here.
        Returns self."""
        cfg, lc = self.cfg, self.cfg.get("learning")
        if lc is not None and lc.get("monitor_eigh", "auto") == "auto":
            cfg = {**cfg, "learning": {**lc, "monitor_eigh": "lapack"}}
        self.monitor_eigh = (cfg.get("learning") or {}).get("monitor_eigh")
        b = _build.build(cfg, self.name)
        self.built = b
        ctrl, g, ref = b.scenario.controller, b.params.gains, b.params.ref
        self.ctrl, self.gains, self.ref = ctrl, g, ref
        self.dt = float(b.scenario.dt)
        self.dtype = b.dtype
        self.n = int(b.params.q0.shape[0])
        st0 = ctrl.init(g, jnp.asarray(0.0, b.dtype), b.params.q0, b.params.qd0, ref)
        layout = packing.small_layout(st0, b.dtype)
        st0 = layout(st0)
        packer = self.packer = packing.StatePacker(st0, b.dtype)
        flat0 = packer.pack(st0)
        self.m = int(self.step_info_size(st0))
        n, dt = self.n, self.dt
        tau_max = jnp.asarray(self.safety.tau_max, b.dtype)
        dtau = jnp.asarray(self.safety.rate_max * dt, b.dtype)
        step = guarded_step(ctrl, g, ref, packer, n, tau_max, dtau)

        inp0 = jnp.zeros((1 + 3 * n,), b.dtype)
        t0 = time.perf_counter()
        self._step = jax.jit(step, donate_argnums=(0,)).lower(flat0, inp0).compile()
        self._init = jax.jit(lambda q, qd: packer.pack(layout(ctrl.init(g, jnp.asarray(0.0, b.dtype), q, qd, ref)))) \
            .lower(b.params.q0, b.params.qd0).compile()
        self.compile_s = time.perf_counter() - t0
        deadline = self.safety.deadline or self.dt
        self.latency = LatencyStats(deadline, self.latency_window, self.latency_trace)
        self._warm_lat = LatencyStats(deadline, self.latency_window)
        self._shape = (n,)
        self._configured = True
        # warm-up on a scratch state (first executions touch fresh memory)
        self.activate(np.asarray(b.params.q0), np.asarray(b.params.qd0))
        for k in range(20):
            self.update(k * dt, np.asarray(b.params.q0), np.asarray(b.params.qd0))
        self.deactivate()
        return self

    @staticmethod
    def step_info_size(st0):
        """m: the size of the state's theta_hat (0 for a controller that does not learn)."""
        th = getattr(st0, "theta_hat", None)
        return 0 if th is None else int(np.size(th))

    def activate(self, q, qd):
        """Reset the controller state at the measured q, qd (time restarts at 0); clears a
        fault and the deadline account. q, qd: (n,) finite real numbers, else ValueError
        (activation is not a period of the loop: nothing to hold)."""
        if not self._configured:
            raise RuntimeError("configure() first")
        for name, x in (("q", q), ("qd", qd)):
            why = _array_error(x, name, self._shape, self.dtype)
            if why is not None:
                raise ValueError(f"activate: {why}")
        q = jnp.asarray(np.asarray(q, float), self.dtype)
        qd = jnp.asarray(np.asarray(qd, float), self.dtype)
        self._state = self._init(q, qd)
        n = self.n
        self._inp = inp = np.zeros((1 + 3 * n,), dtype=np.dtype(self.dtype))
        # views of the input vector [t, q, qd, tau_last], made once
        self._in_q, self._in_qd, self._in_tau = inp[1:1 + n], inp[1 + n:1 + 2 * n], inp[1 + 2 * n:]
        # prewarm's scratch state: its step counter advances with the real one (one prewarm
        # per period), so it takes the block-end branch in the same periods
        self._scratch = self._init(q, qd)
        self._scratch_inp = np.zeros_like(self._inp)
        self._scratch_inp[1:1 + self.n] = np.asarray(q, float)
        self.last_tau = np.zeros(self.n, dtype=np.dtype(self.dtype))
        self.theta_hat = np.zeros(self.m)
        self.lambda_min = 0.0
        self.ie_time = math.inf
        self.fault = None
        self.bad_steps = 0
        self.last_bad = None
        self.last_latency_s = 0.0
        self.latency.reset()
        self._warm_lat.reset()
        self._bad_total = 0
        self.active = True

    def _load_input(self, t, q, qd):
        """Check the measurement's form (module docstring) and write t, q, qd into the input
        vector. Returns None, or why the measurement is refused (the input vector's t, q, qd
        are then unspecified). Finiteness is the compiled step's check (its `ok` output)."""
        shape = self._shape
        if (type(q) is not np.ndarray or type(qd) is not np.ndarray or q.shape != shape or qd.shape != shape
                or q.dtype.kind not in _REAL_KINDS or qd.dtype.kind not in _REAL_KINDS):
            why = _array_error(q, "q", shape, self.dtype) or _array_error(qd, "qd", shape, self.dtype)
            if why is not None:
                return why
            q, qd = np.asarray(q), np.asarray(qd)  # sequences of numbers, device arrays
        if type(t) is not float:
            t = _as_time(t)
            if t is None:
                return "t: not one real number"
        try:
            self._inp[0] = t
            self._in_q[:] = q
            self._in_qd[:] = qd
        except Exception as e:  # noqa: BLE001 (a cast warning made an error by np.seterr or a filter)
            return f"measurement not representable in {np.dtype(self.dtype).name} ({type(e).__name__}: {e})"
        return None

    def update(self, t, q, qd):
        """One control period: (t [s] since activation, q (n,), qd (n,)) -> tau (n,).
        Zero torque when not active or faulted. A refused measurement (module docstring) is
        a bad step: the last good torque is returned, nothing is raised."""
        t0 = time.perf_counter()
        if not self.active or self.fault is not None:
            tau = np.zeros(self.n, dtype=np.dtype(self.dtype))
            self.last_latency_s = s = time.perf_counter() - t0
            self.latency.record(s)
            return tau
        why = self._load_input(t, q, qd)
        if why is None:
            n = self.n
            self._in_tau[:] = self.last_tau
            self._state, out = self._step(self._state, self._inp)
            out = np.asarray(out)
            tau = out[:n]
            code = out[n]
            self.lambda_min = float(out[n + 1])
            self.ie_time = float(out[n + 2])
            if self.m:
                self.theta_hat = out[n + 3:]
            if code < 0.5:
                why = (f"t, q or qd not finite in {np.dtype(self.dtype).name}" if code < -0.5
                       else "non-finite controller torque or state")
        else:  # the compiled step's bad-step outputs, without running it: the state is kept
            tau = self.last_tau.copy()
        if why is None:
            self.bad_steps = 0
        else:
            self.bad_steps += 1
            self._bad_total += 1
            self.last_bad = why
            if self.bad_steps >= self.safety.max_bad_steps:
                self.fault = (f"{self.bad_steps} consecutive steps with a refused or non-finite measurement, torque "
                              f"or controller state (last at t = {_time_repr(t)} s: {why}); torque set to zero")
        self.last_tau = tau
        self.last_latency_s = s = time.perf_counter() - t0
        self.latency.record(s)
        return tau

    def prewarm(self):
        """Run the compiled step once on a scratch state, shortly before a period starts, so
        that the step's code and data and the runtime's call path are in the CPU's caches
        when `update` comes: after an idle time (sleeping or spinning) a step can run
        markedly slower than back to back, most of all on a virtual machine. The
        controller's state, outputs and deadline account are not touched (bit for bit). It
        costs one more step of CPU time per period, and on a slow host it runs long and
        delays the period's start; run_loop(warm_us="auto") sets the lead from its own
        duration, and stats() reports that duration (prewarm_p50_us, prewarm_p99_us)."""
        if not self.active:
            return
        t0 = time.perf_counter()
        self._scratch, out = self._step(self._scratch, self._scratch_inp)
        np.asarray(out)
        self._warm_lat.record(time.perf_counter() - t0)

    def deactivate(self):
        self.active = False

    # ------------------------------------------------------------------ accounting
    def stats(self) -> dict:
        """Deadline account of the updates since activation, compute time per update [us]:
        over every update, steps, misses, miss_fraction, max_us, mean_us; over the window
        (the last `window` updates, all of them while steps <= window), p50_us, p99_us,
        p999_us (numpy.percentile's), window_steps, window_misses, window_max_us,
        window_mean_us; period_us, deadline_us, window, trace (its capacity, 0: off),
        bad_steps_total, last_bad, fault; prewarm_calls, prewarm_p50_us, prewarm_p99_us
        (over the window) when the step was prewarmed. {"steps": 0} before the first
        update."""
        acc = self.latency.summary()
        if acc["count"] == 0:
            return {"steps": 0}
        out = {"steps": acc["count"], "period_us": self.dt * 1e6, "deadline_us": acc["deadline_us"],
               "misses": acc["misses"], "miss_fraction": acc["miss_fraction"],
               **{k: acc[k] for k in ("p50_us", "p99_us", "p999_us", "max_us", "mean_us")},
               "window": acc["window"], "window_steps": acc["window_count"], "window_misses": acc["window_misses"],
               "window_max_us": acc["window_max_us"], "window_mean_us": acc["window_mean_us"],
               "trace": self.latency.trace_len, "bad_steps_total": int(self._bad_total), "last_bad": self.last_bad,
               "fault": self.fault}
        if self._warm_lat.count:
            p50, p99 = self._warm_lat.percentiles_us([50, 99])
            out.update(prewarm_calls=int(self._warm_lat.count), prewarm_p50_us=float(p50), prewarm_p99_us=float(p99))
        return out

    def latencies_us(self) -> np.ndarray:
        """(window_steps,) the compute time of each of the window's updates, the last
        min(steps, latency_window) since activation, in time order (oldest first) [us]; every
        update's while steps <= latency_window. A new array."""
        return self.latency.window_us()

    def trace_us(self) -> np.ndarray | None:
        """(min(steps, latency_trace),) the trace's update times in time order [us]; None
        when the trace is off (latency_trace = 0)."""
        return self.latency.trace_us()


def _array_error(x, name, shape, dtype):
    """None if x is a measurement `update` takes for one of q, qd (module docstring), else
    why not (finiteness is checked as a number of `dtype`)."""
    try:
        a = np.asarray(x)
    except Exception as e:  # noqa: BLE001 (anything that is not an array of numbers)
        return f"{name}: not an array of numbers ({type(e).__name__})"
    if a.shape != shape:
        return f"{name}: shape {a.shape}, expected {shape}"
    if a.dtype.kind not in _REAL_KINDS:
        return f"{name}: dtype {a.dtype}, expected a real floating or integer dtype"
    with np.errstate(over="ignore"):
        if not np.all(np.isfinite(a.astype(np.dtype(dtype)))):
            return f"{name}: not finite in {np.dtype(dtype).name}"
    return None


def _as_time(t):
    """t as a float if it is one real number (a Python or numpy int or float, a 0-d real
    array), else None."""
    if type(t) is int:
        try:
            return float(t)
        except OverflowError:
            return None
    try:
        a = np.asarray(t)
    except Exception:  # noqa: BLE001
        return None
    if a.shape != () or a.dtype.kind not in _REAL_KINDS:
        return None
    return float(a)


def _time_repr(t):
    try:
        return f"{float(t):.6g}"
    except Exception:  # noqa: BLE001
        return repr(t)[:40]
