"""The loop's host: operating-system settings of the loop's thread (HostSettings,
host_settings), the XLA flags of a real-time process (single_thread_cpu_flags) and a probe
of how quiet the host is (host_probe)."""
from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import os
import struct
import time

import jax
import jax.numpy as jnp
import numpy as np

CPU_DMA_LATENCY = "/dev/cpu_dma_latency"  # Linux's PM QoS device: a request holds while it is open
MCL_CURRENT, MCL_FUTURE = 1, 2  # mlockall(2) flags (Linux)


def single_thread_cpu_flags() -> str:
    """XLA flags for a real-time process on a CPU: no multi-threaded Eigen kernels inside an
    operation (a torque loop runs on one core, and splitting one small kernel over threads
    costs more than it saves). XLA:CPU still hands a program's operations to its intra-op
    pool when it runs the program concurrently, which no flag changes (docs/realtime.md,
    CPU settings; realtime.packing keeps small steps sequential instead). Set them in
    XLA_FLAGS before JAX starts (the command line does, unless XLA_FLAGS is already set)."""
    return "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


@dataclasses.dataclass
class HostSettings:
    """Operating-system settings of the loop's thread, the ones a real-time Linux loop
    takes (cyclictest's --latency, --affinity, --priority, --mlockall; libfranka's
    realtime_config), each applied for the loop and restored after (`host_settings`).

    cpu_dma_latency_us: a PM QoS request written to /dev/cpu_dma_latency (int >= 0 [us];
        None: none): CPUs stay out of idle states whose wake-up takes longer, so a thread
        that sleeps between periods wakes on a running core (0: the idle loop polls). On by
        default (0) because a loop that sleeps between periods otherwise pays an idle
        state's exit latency at each wake-up (benchmarks/realtime_loop_settings.py compares
        the settings on a host).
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
        """Raise ValueError "<field> = <value>: must be ..." naming the field and its
        allowed range; returns self."""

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
    """Apply HostSettings (default HostSettings()) to the calling thread (affinity,
    scheduler) and process (PM QoS request, memory lock) for the block; restore them after,
    in reverse order, also when the block raises.

    Yields a dict with one key per setting asked for (the fields that are not None/False):
    "applied" or "not applied: <reason>" (recorded in latency.json by `ncptc realtime`).
    A setting not applied leaves its state as it was."""
    hs = (hs or HostSettings()).validate()
    done, undo = {}, []
    if hs.cpu_dma_latency_us is not None:
        fd = None
        try:  # the request holds while the file stays open
            fd = os.open(CPU_DMA_LATENCY, os.O_WRONLY)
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
            if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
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


def host_probe(seconds: float = 1.0) -> dict:
    """How quiet the host is, measured beside a latency figure: a trivial compiled call made
    the way `RealTimeController.update` makes its call (a donated state vector, a numpy
    input, a numpy output) and a fixed pure-Python workload, each timed back to back for
    about seconds / 2, the first tenth dropped as warm-up. On a shared or virtual machine
    the same code's step latency varies with the host's load from one session to the next;
    these figures let two runs be compared.
    Returns {call_p50_us, call_p99_us, call_p999_us, python_p50_us, python_p99_us} [us]."""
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
