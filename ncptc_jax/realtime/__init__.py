"""Real-time control: any controller of the library in a torque loop, one compiled call per
control period, state held between calls.

    from ncptc_jax import realtime
    rt = realtime.RealTimeController(cfg).configure()   # build, compile ahead of time, warm up
    rt.activate(q, qd)                                  # reset the state at the measured q, qd
    tau = rt.update(t, q, qd)                           # each period: (t, q (n,), qd (n,)) -> tau (n,)
    rt.deactivate()                                     # stop; rt.stats() holds the deadline account

This is the lifecycle robot middleware expects (ros2_control's on_configure / on_activate /
update / on_deactivate; libfranka's torque callback is `update`). One concept a module:

* realtime.controller: RealTimeController, the guard on its torque path (Safety,
  safety_from_config) and the check of each measurement;
* realtime.latency: the deadline account in fixed memory (LatencyStats: a preallocated
  ring of the last periods, streaming totals, an optional bounded trace);
* realtime.packing: the step's state layout (StatePacker, SplitRing), every buffer small
  so that XLA:CPU runs the step on the calling thread;
* realtime.host: the loop thread's operating-system settings (HostSettings,
  host_settings), the XLA flags of a real-time process, a probe of the host's noise;
* realtime.loop: the loop on MuJoCo's C engine (run_loop), its response figures and its
  metrics (loop_metrics).
"""
from ncptc_jax.realtime.controller import RealTimeController, Safety, safety_from_config
from ncptc_jax.realtime.host import HostSettings, host_probe, host_settings, single_thread_cpu_flags
from ncptc_jax.realtime.latency import LatencyStats
from ncptc_jax.realtime.loop import AUTO_MARGIN_S, check_pacing, loop_metrics, mujoco_robot, response_stats, run_loop
from ncptc_jax.realtime.packing import SMALL_BUFFER, SMALL_BUFFER_BYTES, SplitRing, StatePacker

__all__ = [
    "AUTO_MARGIN_S", "HostSettings", "LatencyStats", "RealTimeController", "SMALL_BUFFER", "SMALL_BUFFER_BYTES",
    "Safety", "SplitRing", "StatePacker", "check_pacing", "host_probe", "host_settings", "loop_metrics", "mujoco_robot",
    "response_stats", "run_loop", "safety_from_config", "single_thread_cpu_flags",
]
