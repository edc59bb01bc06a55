"""A real-time controller: one compiled call per control period, state held between calls.

    rt = RealTimeController(cfg)            # any controller of the library, from a config
    rt.configure()                          # build, compile ahead of time, warm up
    rt.activate(q, qd)                      # reset the state at the measured q, qd
    tau = rt.update(t, q, qd)               # each period: (t since activation, q, qd) -> tau
    rt.deactivate()                         # stop; rt.stats() holds the deadline account

This is the lifecycle robot middleware expects (ros2_control's on_configure / on_activate /
update / on_deactivate; libfranka's torque callback is `update`): nothing is traced or
compiled after `configure`, and each `update` passes the state packed into a few vectors
(donated, so updated in place; StatePacker), one input vector [t, q, qd, tau_last] and gets
one output vector back: no new shapes, little per-leaf dispatch cost (measured: a state
pytree of ~40 small arrays cost about 6 us per leaf per call on the 2-core CPU, more than the
7-joint regressor). For small arms the vectors are at most 512 bytes each, so that XLA:CPU
runs the step on the calling thread (StatePacker); for n-link arms the state is one vector.

The torque path is guarded, every limit a field of the config's `[realtime]` table:

* non-finite guard: a NaN or inf in q, qd, the controller's torque or its new state never
  reaches the output: the last good torque is held and the state is kept; after
  `max_bad_steps` consecutive bad steps the controller faults (`fault` says why) and from
  then on outputs zero torque until it is activated again;
* torque-rate limit `rate_max` [N m/s] (per period: |tau - tau_last| <= rate_max dt);
* torque saturation `tau_max` [N m] (default: controller.tau_max);
* deadline account: each update's own compute time (the host call, dispatch included)
  against `deadline` (default: the control period); misses counted, the longest kept.

The learning controllers' filters are given the torque actually applied (after the guard,
rate limit and saturation), so that the filtered torque matches what the arm received.

`run_loop` closes the loop on MuJoCo's C engine (`mujoco.mj_step` on the same MJCF arm,
RK4 at the control period), paced by the wall clock or as fast as possible; the command
`ncptc realtime` writes its latency account, metrics and a latency histogram.
"""
from __future__ import annotations

import contextlib
import dataclasses
import math
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ncptc_jax.app import build as _build
from ncptc_jax.laws import ppf as _ppf
from ncptc_jax.laws import references
from ncptc_jax.sim import rollout


def single_thread_cpu_flags() -> str:
    """XLA flags for a real-time process on a CPU: no multi-threaded Eigen kernels inside an
    operation (measured on the 2-core machine: the 7-joint regressor per call 26 -> 18-23 us,
    a 2-link control step's p99 roughly halved; a torque loop runs on one core). XLA:CPU
    still hands a program's operations to its intra-op pool when it runs the program
    concurrently, which no flag changes (docs/realtime.md, CPU settings). Set them in
    XLA_FLAGS before JAX starts (the command line does, unless XLA_FLAGS is already set)."""
    return "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


@dataclasses.dataclass
class Safety:
    """Limits of the torque path; see the module docstring. tau_max (n,) [N m]; rate_max
    [N m/s] (inf: off); max_bad_steps: consecutive bad steps before a fault (libfranka stops
    after 20 lost packets); deadline [s] (None: the control period)."""

    tau_max: Any = math.inf
    rate_max: float = math.inf
    max_bad_steps: int = 20
    deadline: float | None = None


def safety_from_config(cfg) -> Safety:
    rt = cfg.get("realtime") or {}
    n = cfg["n"]
    tau_max = np.broadcast_to(np.asarray(rt.get("tau_max", math.inf), float), (n,))
    ctrl_max = np.broadcast_to(np.asarray(cfg["controller"]["tau_max"], float), (n,))
    tau_max = np.where(np.isfinite(tau_max), tau_max, ctrl_max)
    return Safety(tau_max.copy(), float(rt.get("rate_max", math.inf)), int(rt.get("max_bad_steps", 20)),
                  rt.get("deadline") or None)


SMALL_BUFFER_BYTES = 512  # XLA:CPU's limit for sequential execution
SMALL_BUFFER = 128  # values of float32 in SMALL_BUFFER_BYTES (64 of float64)


def _small(dtype) -> int:
    """Values of `dtype` in SMALL_BUFFER_BYTES."""
    return SMALL_BUFFER_BYTES // np.dtype(dtype).itemsize


def _split_rings(state, limit: int = SMALL_BUFFER):
    """The controller state with every excitation ring of small blocks (m * m <= limit
    values) held as K separate blocks (learning.split_ring): the same numbers."""
    from ncptc_jax.laws import learning

    def f(x):
        if isinstance(x, learning.ExcitationState) and x.cur_T.size <= limit:
            return learning.split_ring(x)
        return x

    return jax.tree_util.tree_map(f, state, is_leaf=lambda x: isinstance(x, learning.ExcitationState))


class StatePacker:
    """A controller state as a tuple of vectors of one dtype, and back.

    When every array of the state has at most `chunk` values (512 bytes of `dtype`), they
    are packed into vectors of at most `chunk` values (first fit, largest first): then no buffer of
    the compiled step exceeds 512 bytes, and jaxlib's CPU runtime runs the step's
    operations in order on the calling thread instead of handing them to its thread pool
    (measured: the 2-link NCLPTC step about 5x faster, README, Real-time control). Otherwise
    one vector of the whole state, in leaf order (as jax.flatten_util.ravel_pytree)."""

    def __init__(self, st0, dtype, chunk: int | None = None):
        chunk = _small(dtype) if chunk is None else chunk
        leaves, self.treedef = jax.tree_util.tree_flatten(st0)
        self.shapes = [np.shape(x) for x in leaves]
        self.dtypes = [jnp.asarray(x).dtype for x in leaves]
        self.dtype = dtype
        sizes = [int(np.prod(sh)) for sh in self.shapes]
        if chunk and sizes and max(sizes) <= chunk:
            bins, loads = [], []
            for i in sorted(range(len(sizes)), key=lambda i: -sizes[i]):
                for b in range(len(bins)):
                    if loads[b] + sizes[i] <= chunk:
                        bins[b].append(i)
                        loads[b] += sizes[i]
                        break
                else:
                    bins.append([i])
                    loads.append(sizes[i])
            self.bins = bins
        else:
            self.bins = [list(range(len(leaves)))]
        self.small = bool(chunk) and bool(sizes) and max(sizes) <= chunk
        self.sizes = sizes

    def pack(self, state):
        leaves = jax.tree_util.tree_leaves(state)
        return tuple(jnp.concatenate([jnp.ravel(leaves[i]).astype(self.dtype) for i in b] or
                                     [jnp.zeros((0,), self.dtype)]) for b in self.bins)

    def unpack(self, chunks):
        leaves = [None] * len(self.shapes)
        for c, b in zip(chunks, self.bins):
            o = 0
            for i in b:
                leaves[i] = c[o:o + self.sizes[i]].reshape(self.shapes[i]).astype(self.dtypes[i])
                o += self.sizes[i]
        return jax.tree_util.tree_unflatten(self.treedef, leaves)


def _commit_applied(state, tau):
    """The learning controllers' filters get the applied torque (their filt.taup)."""
    filt = getattr(state, "filt", None)
    if filt is None or not hasattr(filt, "taup"):
        return state
    return state._replace(filt=filt._replace(taup=tau.astype(filt.taup.dtype)))


class RealTimeController:
    """Stateful real-time wrapper around any controller of the library (see module doc).

    cfg: a validated config (config.load); controller: a name (default controller.name);
    safety: a Safety (default from the config's [realtime] table).
    Attributes after configure: n, m, dt, dtype, compile_s; after each update:
    last_tau (n,), theta_hat (m,), lambda_min, fault (None or a reason), bad_steps.
    """

    def __init__(self, cfg, controller: str | None = None, safety: Safety | None = None):
        self.cfg = cfg
        self.name = controller or cfg["controller"]["name"]
        self.safety = safety or safety_from_config(cfg)
        self._configured = False
        self.active = False

    # ------------------------------------------------------------------ lifecycle
    def configure(self):
        """Build the controller, compile the step for one environment, warm it up.
        learning.monitor_eigh = "auto" becomes "lapack" here (the learning controllers'
        lambda_min monitor): one environment's step runs one library call at a time, and
        LAPACK's syevd is cheaper per call than the fused Jacobi sweeps (measured on the
        2-core CPU, back to back: the 2-link block-end step 74 -> 43 us,
        benchmarks/realtime_step_parts.py, README, Real-time control)."""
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
        # split the rings only where that makes every array small (else one vector, stacked)
        lim = _small(b.dtype)
        split = StatePacker(_split_rings(st0, lim), b.dtype).small
        layout = (lambda st: _split_rings(st, lim)) if split else (lambda st: st)
        st0 = layout(st0)
        packer = self.packer = StatePacker(st0, b.dtype)
        flat0 = packer.pack(st0)
        self.m = int(self.step_info_size(st0))
        n, dt = self.n, self.dt
        tau_max = jnp.asarray(self.safety.tau_max, b.dtype)
        dtau = jnp.asarray(self.safety.rate_max * dt, b.dtype)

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
            diag = jnp.stack([ok.astype(tau.dtype), jnp.asarray(info.lambda_min, tau.dtype),
                              jnp.asarray(info.ie_time, tau.dtype)])
            out = jnp.concatenate([tau, diag, th.astype(tau.dtype)])
            return out_flat, out

        inp0 = jnp.zeros((1 + 3 * n,), b.dtype)
        t0 = time.perf_counter()
        self._step = jax.jit(step, donate_argnums=(0,)).lower(flat0, inp0).compile()
        self._init = jax.jit(lambda q, qd: packer.pack(layout(ctrl.init(g, jnp.asarray(0.0, b.dtype), q, qd, ref)))) \
            .lower(b.params.q0, b.params.qd0).compile()
        self.compile_s = time.perf_counter() - t0
        self._configured = True
        # warm-up on a scratch state (first executions touch fresh memory)
        self.activate(np.asarray(b.params.q0), np.asarray(b.params.qd0))
        for k in range(20):
            self.update(k * dt, np.asarray(b.params.q0), np.asarray(b.params.qd0))
        self.deactivate()
        return self

    @staticmethod
    def step_info_size(st0):
        th = getattr(st0, "theta_hat", None)
        return 0 if th is None else int(np.size(th))

    def activate(self, q, qd):
        """Reset the controller state at the measured q, qd (time restarts at 0)."""
        if not self._configured:
            raise RuntimeError("configure() first")
        q = jnp.asarray(np.asarray(q, float), self.dtype)
        qd = jnp.asarray(np.asarray(qd, float), self.dtype)
        self._state = self._init(q, qd)
        self._inp = np.zeros((1 + 3 * self.n,), dtype=np.dtype(self.dtype))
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
        self._lat = []
        self._warm_lat = []
        self._bad_total = 0
        self.active = True

    def update(self, t, q, qd):
        """One control period: (t [s] since activation, q (n,), qd (n,)) -> tau (n,)."""
        t0 = time.perf_counter()
        if not self.active or self.fault is not None:
            tau = np.zeros(self.n, dtype=np.dtype(self.dtype))
            self._lat.append(time.perf_counter() - t0)
            return tau
        n = self.n
        inp = self._inp
        inp[0] = t
        inp[1:1 + n] = q
        inp[1 + n:1 + 2 * n] = qd
        inp[1 + 2 * n:] = self.last_tau
        self._state, out = self._step(self._state, inp)
        out = np.asarray(out)
        tau = out[:n]
        ok = out[n] > 0.5
        self.lambda_min = float(out[n + 1])
        self.ie_time = float(out[n + 2])
        if self.m:
            self.theta_hat = out[n + 3:]
        if ok:
            self.bad_steps = 0
        else:
            self.bad_steps += 1
            self._bad_total += 1
            if self.bad_steps >= self.safety.max_bad_steps:
                self.fault = (f"{self.bad_steps} consecutive steps with a non-finite measurement, torque or "
                              f"controller state (last at t = {float(t):.6g} s); torque set to zero")
        self.last_tau = tau
        self._lat.append(time.perf_counter() - t0)
        return tau

    def prewarm(self):
        """Run the compiled step once on a scratch state, shortly before a period starts:
        the step's code and the runtime's call path are then in the CPU's caches when
        `update` comes. The controller's state, outputs and deadline account are not
        touched. On the README's VM a step after 150 us or more of idle time (sleeping or
        spinning) ran about twice as slow as back to back; calling this so that it ends
        just before the period (100 us ahead for the 2-link step) took the paced step's
        median from 142-169 to 83-97 us sleeping and from 87-103 to 58-67 us spinning
        (`run_loop(warm_us=...)`, benchmarks/realtime_loop_settings.py, README,
        Real-time control). It costs one more step of CPU time per period, and when the
        host is slow it runs long and delays the period's start (see the README's
        response figures); run_loop(warm_us="auto") sets the lead from its measured
        duration, and stats() reports that duration (prewarm_p50_us)."""
        if not self.active:
            return
        t0 = time.perf_counter()
        self._scratch, out = self._step(self._scratch, self._scratch_inp)
        np.asarray(out)
        self._warm_lat.append(time.perf_counter() - t0)

    def deactivate(self):
        self.active = False

    # ------------------------------------------------------------------ accounting
    def stats(self) -> dict:
        """Deadline account of the updates since activation: compute time per update [us]."""
        lat = np.asarray(self._lat) * 1e6
        dl = (self.safety.deadline or self.dt) * 1e6
        if lat.size == 0:
            return {"steps": 0}
        return {"steps": int(lat.size), "period_us": self.dt * 1e6, "deadline_us": dl,
                "misses": int(np.sum(lat > dl)), "miss_fraction": float(np.mean(lat > dl)),
                "p50_us": float(np.percentile(lat, 50)), "p99_us": float(np.percentile(lat, 99)),
                "p999_us": float(np.percentile(lat, 99.9)), "max_us": float(lat.max()),
                "mean_us": float(lat.mean()), "bad_steps_total": int(self._bad_total), "fault": self.fault,
                **({"prewarm_calls": len(self._warm_lat),
                    "prewarm_p50_us": float(np.percentile(self._warm_lat, 50) * 1e6),
                    "prewarm_p99_us": float(np.percentile(self._warm_lat, 99) * 1e6)} if self._warm_lat else {})}

    def latencies_us(self) -> np.ndarray:
        return np.asarray(self._lat) * 1e6


def host_probe(seconds: float = 1.0) -> dict:
    """How quiet the host is, measured beside a latency figure: a trivial compiled call made
    the way `update` makes its call (a donated state vector, a numpy input, a numpy output)
    and a fixed pure-Python workload, each timed back to back for about seconds / 2 [us].
    On a shared or virtual machine the same code's step latency varies with the host (the
    2-core CPU of the README: the same step's median 1.5-1.8x apart in two sessions); these
    figures let two runs be compared.
    Returns {call_p50_us, call_p99_us, call_p999_us, python_p50_us, python_p99_us}."""
    f = jax.jit(lambda s, x: (s + x[0], x * 2.0), donate_argnums=(0,)).lower(
        jnp.zeros(64, jnp.float32), jnp.zeros(8, jnp.float32)).compile()
    s, x = jnp.zeros(64, jnp.float32), np.zeros(8, np.float32)
    pc = time.perf_counter

    def timed(fn):
        lat, end = [], pc() + seconds / 2
        while pc() < end:
            t0 = pc()
            fn()
            lat.append(pc() - t0)
        return np.asarray(lat[len(lat) // 10:]) * 1e6  # the first tenth as warm-up

    def call():
        nonlocal s
        s, o = f(s, x)
        np.asarray(o)

    c = timed(call)
    py = timed(lambda: sum(range(500)))
    return {"call_p50_us": float(np.percentile(c, 50)), "call_p99_us": float(np.percentile(c, 99)),
            "call_p999_us": float(np.percentile(c, 99.9)), "python_p50_us": float(np.percentile(py, 50)),
            "python_p99_us": float(np.percentile(py, 99))}


def response_stats(late_us, latency_us, period_s) -> dict:
    """What a robot sees of a paced loop: per period, the torque is ready `late + compute`
    after the period's start (late: how late the period started, run_loop's late_us;
    compute: update's time) [us]. p50, p99, p99.9 and the periods whose torque was ready
    after the period ended (`response_misses`)."""
    r = np.asarray(late_us, float) + np.asarray(latency_us, float)
    return {"response_p50_us": float(np.percentile(r, 50)), "response_p99_us": float(np.percentile(r, 99)),
            "response_p999_us": float(np.percentile(r, 99.9)), "response_misses": int(np.sum(r > period_s * 1e6))}


# ----------------------------------------------------------------------------- the loop's host
@dataclasses.dataclass
class HostSettings:
    """Operating-system settings of the loop's thread, the ones a real-time Linux loop
    takes (cyclictest's --latency, --affinity, --priority, --mlockall; libfranka's
    realtime_config), each applied for the loop and restored after (`host_settings`).

    cpu_dma_latency_us: a PM QoS request written to /dev/cpu_dma_latency (int >= 0 [us];
        None: none): CPUs stay out of idle states whose wake-up takes longer, so a thread
        that sleeps between periods wakes on a running core (0: the idle loop polls). The
        default (0) is the setting that mattered on the README's VM (measured there: the
        sleeping loop's median step 292-309 -> 142-169 us, p99 899-1162 -> 650-699 us;
        benchmarks/realtime_loop_settings.py, README, Real-time control).
    cpu: pin the loop's thread to this CPU (0 <= cpu < os.cpu_count(); None: any).
    priority: run the loop's thread SCHED_FIFO at this priority (1..99; None: the normal
        scheduler). Needs root or CAP_SYS_NICE; do not combine with spinning the whole
        period (Linux throttles real-time threads to 95 % of each second by default).
    mlock: lock the process's pages in memory (mlockall(MCL_CURRENT | MCL_FUTURE)).
    A setting the process may not take (not root, no such device) is reported, not raised:
    `host_settings` says what was applied."""

    cpu_dma_latency_us: int | None = 0
    cpu: int | None = None
    priority: int | None = None
    mlock: bool = False

    def validate(self):
        """Raise ValueError naming the field and its allowed range."""
        import os

        def _int(name, v, lo, hi):
            if v is None:
                return
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not lo <= v <= hi:
                raise ValueError(f"{name} = {v!r}: must be an integer in [{lo}, {hi}] (or unset)")

        _int("cpu_dma_latency_us", self.cpu_dma_latency_us, 0, 2 ** 31 - 1)
        _int("cpu", self.cpu, 0, (os.cpu_count() or 1) - 1)
        _int("priority", self.priority, 1, 99)
        if not isinstance(self.mlock, bool):
            raise ValueError(f"mlock = {self.mlock!r}: must be true or false")
        return self


@contextlib.contextmanager
def host_settings(hs: HostSettings | None = None):
    """Apply HostSettings to the calling thread for the block; restore them after.
    Yields a dict: setting -> "applied" or "not applied: <reason>" (recorded in
    latency.json by `ncptc realtime`)."""
    import ctypes
    import os
    import struct

    hs = (hs or HostSettings()).validate()
    done, undo = {}, []
    if hs.cpu_dma_latency_us is not None:
        fd = None
        try:  # the request holds while the file stays open
            fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
            os.write(fd, struct.pack("i", int(hs.cpu_dma_latency_us)))
            undo.append(lambda: os.close(fd))
            done["cpu_dma_latency_us"] = "applied"
        except OSError as e:
            if fd is not None:
                os.close(fd)
            done["cpu_dma_latency_us"] = f"not applied: {e.strerror or e}"
    if hs.cpu is not None:
        try:
            was = os.sched_getaffinity(0)
            os.sched_setaffinity(0, {int(hs.cpu)})
            undo.append(lambda: os.sched_setaffinity(0, was))
            done["cpu"] = "applied"
        except (OSError, AttributeError) as e:
            done["cpu"] = f"not applied: {e}"
    if hs.priority is not None:
        try:
            pol, par = os.sched_getscheduler(0), os.sched_getparam(0)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(hs.priority)))
            undo.append(lambda: os.sched_setscheduler(0, pol, par))
            done["priority"] = "applied"
        except (OSError, AttributeError) as e:
            done["priority"] = f"not applied: {e}"
    if hs.mlock:
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.mlockall(3) != 0:  # MCL_CURRENT | MCL_FUTURE
                raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
            undo.append(libc.munlockall)
            done["mlock"] = "applied"
        except (OSError, AttributeError) as e:
            done["mlock"] = f"not applied: {e}"
    try:
        yield done
    finally:
        for f in reversed(undo):
            f()


# ----------------------------------------------------------------------------- the loop
def mujoco_robot(cfg, built):
    """(MjModel, MjData) of the configured arm for MuJoCo's C engine, at the built initial state."""
    import mujoco

    from ncptc_jax.models.mjcf import mj_model_for

    arm, _, phys = _build.make_arm(cfg)
    m = mj_model_for(cfg, phys, arm)
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(built.params.q0, float)
    d.qvel[:] = np.asarray(built.params.qd0, float)
    return m, d


AUTO_MARGIN_S = 30e-6  # warm_us = "auto": the prewarm is meant to end this long before the period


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
    controller; apply tau (qfrc_applied); mj_step. Paced: each period starts at
    t0 + k dt on the wall clock (sleep, then a short spin for the last `spin_us`); a late
    step starts the next one at once. warm_us > 0 (paced only): `rt.prewarm()` is called
    once `warm_us` before each period starts, inside the spun part (so at most spin_us;
    best a little over the prewarm's own duration, so that it ends just before the period).
    warm_us = "auto": the lead follows the prewarm's own time
    (an exponential average of its durations, weight 0.1, plus AUTO_MARGIN_S = 30 us), so
    that it ends shortly before the period when the host is quiet and starts earlier when
    the host slows it. gc_off: Python's cyclic garbage collector is frozen and paused for
    the loop and restored after (the usual practice in a Python real-time loop: a
    collection inside a period is a latency spike). after_update(k): called in each period
    right after `update`, before the physics step (benchmarks/realtime_host_noise.py times
    a fixed workload there).
    Returns the recorded arrays (dict of numpy)."""
    import gc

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
    rt.activate(d.qpos.copy(), d.qvel.copy())
    auto = warm_us == "auto"  # lead = a running estimate of the prewarm's own time + AUTO_MARGIN
    est = 100e-6  # [s], updated from each prewarm (exponential average, weight 0.1)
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
                    est += 0.1 * (time.perf_counter() - w0 - est)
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
        d.qfrc_applied[:] = tau
        mujoco.mj_step(m, d)
    rt.deactivate()
    return rec


def loop_metrics(rt: RealTimeController, rec: dict):
    """metrics.json content of a loop run, with the rollout's own streaming metrics
    (rollout.update_metrics) scanned over the recorded samples: the same definitions."""
    from ncptc_jax.sim import metrics as _metrics

    b = rt.built
    p = b.params
    dtype = b.dtype
    t = jnp.asarray(rec["t"], dtype)
    q = jnp.asarray(rec["q"], dtype)
    qd = jnp.asarray(rec["qd"], dtype)
    tau = jnp.asarray(rec["tau"], dtype)
    q_d, qd_d, _ = jax.vmap(lambda tt: references.derivatives(p.ref, tt))(t)
    e0 = q[0] - q_d[0]
    d_lo, d_hi = _ppf.bounds_from_initial_error(p.ppf, e0)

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
    horizon = len(rec["t"]) * rt.dt
    out = _metrics.compute(traj, b.theta, horizon, b.Tf_bound, np.asarray(d_lo), np.asarray(d_hi),
                           np.asarray(p.ppf.chi_inf), learns=b.scenario.controller.learns, dt=rt.dt)
    return out, traj
