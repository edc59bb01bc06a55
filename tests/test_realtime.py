"""The real-time wrapper: equal to the rollout when unpaced, a guarded torque path, the
small-buffer state layout and the loop thread's host settings."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from ncptc_jax import realtime
from ncptc_jax.app import api
from ncptc_jax.realtime import packing

from helpers import short_config


@pytest.fixture(scope="module")
def case1_rt():
    cfg = short_config("case1_regulation", horizon=0.3, **{"plant.kind": "mjx", "run.dtype": "float64"})
    return cfg, realtime.RealTimeController(cfg).configure()


def test_unpaced_loop_equals_the_mjx_rollout(case1_rt):
    """MuJoCo's C engine as the robot, the wrapper as the controller, as fast as possible:
    the same trajectory and metrics as `ncptc run` with the MJX plant (float64)."""
    cfg, rt = case1_rt
    b, traj, _ = api.simulate(cfg, "nclptc")
    rec = realtime.run_loop(rt, 0.3, paced=False)
    np.testing.assert_allclose(rec["q"], traj.record.q, atol=1e-10)
    np.testing.assert_allclose(rec["tau"], traj.record.tau, atol=1e-8)
    met, _ = realtime.loop_metrics(rt, rec)
    ref = api.run_metrics(cfg, b, traj)
    assert met["ppb_violations"] == ref["ppb_violations"] == 0
    for k in ("rmse", "iae", "tau_peak", "effort"):
        np.testing.assert_allclose(met[k], ref[k], rtol=1e-8, atol=1e-12)
    assert met["param_error_final"] == pytest.approx(ref["param_error_final"], rel=1e-6)
    st = rt.stats()
    assert st["steps"] == 300 and st["bad_steps_total"] == 0 and st["fault"] is None
    # the wrapper's monitor solves with LAPACK, the rollout's with the Jacobi sweeps
    assert rt.monitor_eigh == "lapack" and b.scenario.controller.monitor_eigh == "auto"
    lam_loop, lam_roll = rec["lambda_min"], np.asarray(traj.record.lambda_min)
    assert np.max(lam_roll) > 1e-6  # block ends were monitored (0.3 s of regulation: little excitation)
    np.testing.assert_allclose(lam_loop, lam_roll, rtol=1e-6, atol=1e-12)


def test_prewarm_leaves_the_controller_unchanged(case1_rt):
    """A scratch step before each period (run_loop's warm_us): the same torques, state and
    reports bit for bit as without; the prewarm's own time is reported apart."""
    cfg, rt = case1_rt
    q0, qd0 = np.asarray(rt.built.params.q0), np.asarray(rt.built.params.qd0)
    out = []
    for warm in (False, True):
        rt.activate(q0, qd0)
        taus, lams = [], []
        for k in range(150):  # one block end (100 steps) inside
            if warm:
                rt.prewarm()
            q = q0 + 0.05 * np.sin(3.0 * k * rt.dt + np.arange(2))
            taus.append(rt.update(k * rt.dt, q, qd0).copy())
            lams.append(rt.lambda_min)
        st = rt.stats()
        out.append((np.array(taus), np.array(lams), rt.theta_hat.copy(), st))
    np.testing.assert_array_equal(out[0][0], out[1][0])
    np.testing.assert_array_equal(out[0][1], out[1][1])
    np.testing.assert_array_equal(out[0][2], out[1][2])
    assert out[1][3]["steps"] == 150 and out[1][3]["prewarm_calls"] == 150 and "prewarm_calls" not in out[0][3]
    assert 0 < out[1][3]["prewarm_p50_us"] <= out[1][3]["prewarm_p99_us"]
    rt.deactivate()


CPU_DMA_LATENCY = "/dev/cpu_dma_latency"

# Run in a fresh process (mlockall locks every mapped page: not the test process's
# gigabytes): probe each setting independently of host_settings (try it, undo it), then
# record the state before, inside and after `host_settings` with all four settings. argv[1]:
# "as_is" (this process's privileges) or "unprivileged" (root only: uid 65534, no locked
# memory allowed; affinity of one's own thread stays allowed), so that both outcomes run.
_HOST_SCRIPT = r"""
import ctypes, json, os, struct, sys
from ncptc_jax import realtime

DEV = "/dev/cpu_dma_latency"
libc = ctypes.CDLL(None, use_errno=True)
if sys.argv[1] == "unprivileged":
    import resource
    resource.setrlimit(resource.RLIMIT_MEMLOCK, (0, 0))
    os.setgroups([])
    os.setresgid(65534, 65534, 65534)
    os.setresuid(65534, 65534, 65534)
    libc.prctl(4, 1, 0, 0, 0)  # PR_SET_DUMPABLE: /proc/self/fd stays ours to read

def probe_dma():
    try:
        fd = os.open(DEV, os.O_WRONLY)
    except OSError as e:
        return str(e)
    os.close(fd)

def probe_cpu(cpu):
    was = os.sched_getaffinity(0)
    try:
        os.sched_setaffinity(0, {cpu})
    except OSError as e:
        return str(e)
    os.sched_setaffinity(0, was)

def probe_fifo():
    pol, par = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    except OSError as e:
        return str(e)
    os.sched_setscheduler(0, pol, par)

def probe_mlock():
    if libc.mlockall(3) != 0:
        return os.strerror(ctypes.get_errno())
    libc.munlockall()

def dma_value():
    try:
        fd = os.open(DEV, os.O_RDONLY)
    except OSError:
        return None
    try:
        return struct.unpack("i", os.read(fd, 4))[0]
    finally:
        os.close(fd)

def state():
    fds = 0
    for f in os.listdir("/proc/self/fd"):
        try:
            fds += os.readlink("/proc/self/fd/" + f) == DEV
        except OSError:
            pass
    vmlck = [l for l in open("/proc/self/status") if l.startswith("VmLck")][0].split()[1]
    return {"dma_fds": fds, "dma_value": dma_value(), "affinity": sorted(os.sched_getaffinity(0)),
            "policy": os.sched_getscheduler(0), "priority": os.sched_getparam(0).sched_priority,
            "vmlck_kb": int(vmlck)}

cpu = max(os.sched_getaffinity(0))
probes = {"cpu_dma_latency_us": probe_dma(), "cpu": probe_cpu(cpu), "priority": probe_fifo(), "mlock": probe_mlock()}
before = state()
hs = realtime.HostSettings(cpu_dma_latency_us=0, cpu=cpu, priority=10, mlock=True)
with realtime.host_settings(hs) as applied:
    inside = state()
after = state()
print(json.dumps({"mode": sys.argv[1], "euid": os.geteuid(), "cpu": cpu, "probes": probes, "applied": applied,
                  "before": before, "inside": inside, "after": after}))
"""


@pytest.fixture(scope="module", params=["as_is"] + (["unprivileged"] if os.geteuid() == 0 else []))
def host_run(request):
    out = subprocess.run([sys.executable, "-c", _HOST_SCRIPT, request.param], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    run = json.loads(out.stdout.strip().splitlines()[-1])
    assert set(run["applied"]) == {"cpu_dma_latency_us", "cpu", "priority", "mlock"}
    if run["mode"] == "unprivileged":  # the variant is what it says: the refusal paths run
        assert run["euid"] != 0 and run["probes"]["mlock"] is not None
    return run


def _applies(run, key) -> bool:
    """Whether `key` must have been applied, from the subprocess's own probe; asserts that
    host_settings reported exactly that outcome ("applied", or "not applied: <reason>")."""
    expected = run["probes"][key] is None
    got = run["applied"][key]
    if expected:
        assert got == "applied", (key, run["probes"], got)
    else:
        assert got.startswith("not applied: ") and got[len("not applied: "):].strip(), (key, run["probes"], got)
    return expected


def test_pm_qos_request_is_held_inside_the_block_and_released_after(host_run):
    b, i, a = host_run["before"], host_run["inside"], host_run["after"]
    assert b["dma_fds"] == 0
    if _applies(host_run, "cpu_dma_latency_us"):
        assert i["dma_fds"] == 1  # the request holds while the device stays open
        assert i["dma_value"] == 0  # the effective limit: the least request, ours (0)
    else:
        assert i["dma_fds"] == 0
    assert a["dma_fds"] == 0  # released


def test_cpu_pinning_applies_inside_the_block_and_is_restored_after(host_run):
    b, i, a = host_run["before"], host_run["inside"], host_run["after"]
    if _applies(host_run, "cpu"):
        assert i["affinity"] == [host_run["cpu"]]
    else:
        assert i["affinity"] == b["affinity"]
    assert a["affinity"] == b["affinity"]


def test_sched_fifo_applies_inside_the_block_and_is_restored_after(host_run):
    b, i, a = host_run["before"], host_run["inside"], host_run["after"]
    assert b["policy"] != os.SCHED_FIFO
    if _applies(host_run, "priority"):
        assert (i["policy"], i["priority"]) == (os.SCHED_FIFO, 10)
    else:
        assert (i["policy"], i["priority"]) == (b["policy"], b["priority"])
    assert (a["policy"], a["priority"]) == (b["policy"], b["priority"])


def test_mlockall_locks_inside_the_block_and_unlocks_after(host_run):
    b, i, a = host_run["before"], host_run["inside"], host_run["after"]
    assert b["vmlck_kb"] == 0
    if _applies(host_run, "mlock"):
        assert i["vmlck_kb"] > 0
    else:
        assert i["vmlck_kb"] == 0
    assert a["vmlck_kb"] == 0


def _dma_fds():
    n = 0
    for f in os.listdir("/proc/self/fd"):
        try:
            n += os.readlink(f"/proc/self/fd/{f}") == CPU_DMA_LATENCY
        except OSError:
            pass
    return n


def test_host_settings_asked_for_nothing_change_nothing():
    state = lambda: (os.sched_getaffinity(0), os.sched_getscheduler(0), os.sched_getparam(0).sched_priority, _dma_fds())
    s0 = state()
    with realtime.host_settings(realtime.HostSettings(cpu_dma_latency_us=None)) as applied:
        assert applied == {} and state() == s0
    assert state() == s0


def test_host_settings_refuse_bad_values_naming_the_field():
    for kw, field in ((dict(cpu=os.cpu_count()), "cpu"), (dict(priority=0), "priority"),
                      (dict(priority=100), "priority"), (dict(cpu_dma_latency_us=-1), "cpu_dma_latency_us"),
                      (dict(mlock="yes"), "mlock"), (dict(cpu=1.5), "cpu"), (dict(cpu=True), "cpu")):
        with pytest.raises(ValueError, match=rf"^{field} = .*must be"):
            realtime.HostSettings(**kw).validate()
        with pytest.raises(ValueError, match=rf"^{field} = .*must be"):
            with realtime.host_settings(realtime.HostSettings(**kw)):
                pass


def test_run_loop_refuses_a_bad_prewarm_lead(case1_rt):
    _, rt = case1_rt
    for bad in (-1.0, float("nan"), float("inf"), "soon"):
        with pytest.raises(ValueError, match="warm_us"):
            realtime.run_loop(rt, 0.01, warm_us=bad)


def test_realtime_command_refuses_bad_loop_flags_before_building(capsys):
    from ncptc_jax.cli import main

    for argv, flag in ((["--rt-priority", "120"], "--rt-priority"), (["--cpu", "-1"], "--cpu"),
                       (["--warm-us", "-5"], "--warm-us"), (["--warm-us", "inf"], "--warm-us"),
                       (["--warm-us", "early"], "--warm-us"),
                       (["--spin-us", "nan"], "--spin-us"), (["--seconds", "0"], "--seconds")):
        assert main(["realtime", str(RT_CONFIG), *argv]) == 2
        err = capsys.readouterr().err
        assert f"{flag}:" in err and "must be" in err


def test_bad_measurements_never_reach_the_torque(case1_rt):
    cfg, rt = case1_rt
    q0, qd0 = np.asarray(rt.built.params.q0), np.asarray(rt.built.params.qd0)
    rt.activate(q0, qd0)
    taus = [rt.update(k * rt.dt, q0, qd0) for k in range(5)]
    good = taus[-1].copy()
    for k, (q, qd) in enumerate([(q0 * np.nan, qd0), (q0, qd0 + np.inf), (q0, np.full_like(qd0, -np.inf))]):
        tau = rt.update((5 + k) * rt.dt, q, qd)
        assert np.all(np.isfinite(tau))
        np.testing.assert_array_equal(tau, good)  # the last good torque is held
    assert rt.bad_steps == 3 and rt.fault is None
    # a jump of q (1 rad, far outside the bounds): finite, within the saturation
    tau = rt.update(8 * rt.dt, q0 + 1.0, qd0)
    assert np.all(np.isfinite(tau)) and rt.bad_steps == 0
    rt.deactivate()


def test_fault_after_consecutive_bad_steps(case1_rt):
    cfg, _ = case1_rt
    rt = realtime.RealTimeController(cfg, safety=realtime.Safety(tau_max=np.array([5.0, 2.0]), max_bad_steps=4)).configure()
    q0, qd0 = np.asarray(rt.built.params.q0), np.asarray(rt.built.params.qd0)
    rt.activate(q0, qd0)
    rt.update(0.0, q0, qd0)
    for k in range(3):
        rt.update((k + 1) * rt.dt, q0 * np.nan, qd0)
        assert rt.fault is None
    rt.update(4 * rt.dt, q0 * np.nan, qd0)
    assert rt.fault is not None and "4 consecutive" in rt.fault
    np.testing.assert_array_equal(rt.update(5 * rt.dt, q0, qd0), 0.0)  # faulted: zero torque
    rt.activate(q0, qd0)  # a new activation clears the fault
    assert rt.fault is None and np.all(np.isfinite(rt.update(0.0, q0, qd0)))


def test_rate_limit_and_saturation_hold_at_every_step(case1_rt):
    cfg, _ = case1_rt
    lim, rate = np.array([3.0, 1.0]), 500.0
    rt = realtime.RealTimeController(cfg, safety=realtime.Safety(tau_max=lim, rate_max=rate)).configure()
    rec = realtime.run_loop(rt, 0.3, paced=False)
    tau = rec["tau"]
    assert np.all(np.abs(tau) <= lim + 1e-12)
    dtau = np.diff(np.vstack([np.zeros((1, 2)), tau]), axis=0)
    assert np.all(np.abs(dtau) <= rate * rt.dt * (1 + 1e-9))
    assert np.max(np.abs(tau[:, 0])) == pytest.approx(lim[0])  # the limit was reached: the test bites


def test_realtime_command_writes_latency_and_metrics(tmp_path):
    from ncptc_jax.cli import main

    cfg_path = tmp_path / "c.toml"
    cfg_path.write_text('base = "%s"\n[run]\nhorizon = 0.2\n[learning]\nT_e = 0.2\n'
                        % (RT_CONFIG.as_posix()))
    out = tmp_path / "rt"
    try:  # whether the default PM QoS request can be applied here, probed independently
        os.close(os.open(CPU_DMA_LATENCY, os.O_WRONLY))
        dma_writable = True
    except OSError:
        dma_writable = False
    dma_fds0 = _dma_fds()
    # spinning the whole period leaves each period's idle time to the prewarm
    assert main(["realtime", str(cfg_path), "--seconds", "0.2", "--out", str(out), "--warm-us", "auto",
                 "--spin-us", "1000"]) == 0
    lat = json.loads((out / "latency.json").read_text())
    for k in ("steps", "misses", "p50_us", "p99_us", "p999_us", "max_us"):
        assert k in lat
    assert lat["steps"] == 200
    hs = lat["host_settings"]  # the default PM QoS request; the prewarm asked for
    assert hs["cpu_dma_latency_us"] == 0 and set(hs["applied"]) == {"cpu_dma_latency_us"}
    if dma_writable:
        assert hs["applied"]["cpu_dma_latency_us"] == "applied"
    else:
        assert hs["applied"]["cpu_dma_latency_us"].startswith("not applied: ")
    assert _dma_fds() == dma_fds0  # the request was released
    # how many periods leave the prewarm time depends on the machine's load (on a loaded one
    # every update can run late, leaving none), so only the accounting is checked here; that
    # a prewarm changes nothing is test_prewarm_leaves_the_controller_unchanged
    assert lat["warm_us"] == "auto"
    calls = lat.get("prewarm_calls", 0)
    assert 0 <= calls <= 200 and (calls == 0) == ("prewarm_p50_us" not in lat)
    for k in ("response_p50_us", "response_p99_us", "response_p999_us", "response_misses"):
        assert k in lat
    assert lat["response_p99_us"] >= lat["p50_us"]
    probe = lat["host_probe"]  # the host's own latency, recorded beside the loop's
    assert set(probe) == {"call_p50_us", "call_p99_us", "call_p999_us", "python_p50_us", "python_p99_us"}
    assert 0 < probe["call_p50_us"] <= probe["call_p99_us"] <= probe["call_p999_us"]
    assert 0 < probe["python_p50_us"] <= probe["python_p99_us"]
    met = json.loads((out / "metrics.json").read_text())
    assert met["ppb_violations"] == 0 and not met["diverged"]
    assert (out / "figures" / "latency.png").exists()


from pathlib import Path  # noqa: E402

RT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "case1_regulation.toml"


def test_driver_examples_in_the_docs_run(monkeypatch):
    """The libfranka-style and ros2_control-style sketches of docs/realtime.md run as written."""
    import re

    root = Path(__file__).resolve().parents[1]
    monkeypatch.chdir(root)
    blocks = re.findall(r"```python\n(.*?)```", (root / "docs" / "realtime.md").read_text(), re.S)
    assert len(blocks) == 2
    for code in blocks:
        exec(compile(code, "docs/realtime.md", "exec"), {})


def test_split_ring_operations_equal_the_stacked_ones_bit_for_bit():
    """learning.ring_write / ring_sum_but dispatch on the ring's container: SplitRing's
    implementations (realtime.packing) give the stacked array's numbers, for every slot."""
    import jax.numpy as jnp

    from ncptc_jax.laws import learning

    rng = np.random.default_rng(0)
    for shape in ((5, 3, 3), (7, 4)):
        stacked = jnp.asarray(rng.standard_normal(shape), jnp.float32)
        split = packing.SplitRing.from_stacked(stacked)
        assert isinstance(split, packing.SplitRing) and len(split) == shape[0]
        new = jnp.asarray(rng.standard_normal(shape[1:]), jnp.float32)
        for idx in range(shape[0]):
            i = jnp.int32(idx)
            np.testing.assert_array_equal(learning.ring_sum_but(split, i), learning.ring_sum_but(stacked, i))
            for wrap in (True, False):
                w = learning.ring_write(split, i, jnp.asarray(wrap), new)
                assert isinstance(w, packing.SplitRing)
                np.testing.assert_array_equal(w.stacked(), learning.ring_write(stacked, i, jnp.asarray(wrap), new))


def test_split_ring_and_packed_state_give_the_stacked_layouts_numbers_bit_for_bit():
    """The real-time wrapper holds the excitation ring as separate blocks and packs the
    state into vectors of at most 128 values (so XLA:CPU runs the step sequentially): over
    350 steps (three block ends, learning from data) every torque and the final state are
    the same float32 numbers as with the stacked ring of the batched rollouts."""
    import jax
    import jax.numpy as jnp

    from ncptc_jax.app import build

    cfg = short_config("case1_regulation", horizon=0.35)
    b = build.build(cfg)
    ctrl, g, ref = b.scenario.controller, b.params.gains, b.params.ref
    dt = b.scenario.dt
    st = ctrl.init(g, jnp.float32(0.0), b.params.q0, b.params.qd0, ref)
    st_split = packing._split_rings(st)
    assert isinstance(st_split.exc.blocks_T, packing.SplitRing)
    assert len(st_split.exc.blocks_T) == st.exc.blocks_T.shape[0]
    layout = packing.small_layout(st, jnp.float32)  # what the wrapper holds: the split ring
    assert jax.tree_util.tree_structure(layout(st)) == jax.tree_util.tree_structure(st_split)
    packer = packing.StatePacker(st_split, jnp.float32)
    chunks = packer.pack(st_split)
    assert packer.small and len(chunks) > 1 and max(c.nbytes for c in chunks) <= packing.SMALL_BUFFER_BYTES
    for x, y in zip(jax.tree_util.tree_leaves(packer.unpack(chunks)), jax.tree_util.tree_leaves(st_split)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))

    @jax.jit
    def run(s0):
        def body(s, k):
            t = k.astype(jnp.float32) * dt
            ph = 3.0 * t + jnp.arange(2, dtype=jnp.float32)
            q = (b.params.q0 + 0.3 * jnp.sin(ph)).astype(jnp.float32)  # a moving arm: excitation
            qd = (0.9 * jnp.cos(ph)).astype(jnp.float32)
            tau, s, _ = ctrl.step(g, s, t, q, qd, ref)
            return s, tau
        return jax.lax.scan(body, s0, jnp.arange(350))

    s_a, tau_a = run(st)
    s_b, tau_b = run(st_split)
    assert isinstance(s_b.exc.blocks_T, packing.SplitRing)  # the layout survives the step
    np.testing.assert_array_equal(np.asarray(tau_a), np.asarray(tau_b))
    s_b = packing._stack_rings(s_b)
    assert jax.tree_util.tree_structure(s_b) == jax.tree_util.tree_structure(s_a)
    for x, y in zip(jax.tree_util.tree_leaves(s_a), jax.tree_util.tree_leaves(s_b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert float(jnp.max(jnp.abs(s_a.exc.Theta_bar))) > 0  # the window did fill


# ---------------------------------------------------------------- fixed-memory account, checked input


def test_latency_stats_equal_numpy_over_the_window_and_totals_over_the_run():
    """LatencyStats fed known latencies: p50 / p99 / p99.9 / max / misses / mean of the
    window are numpy's over the last `window` values (all while fewer), the totals are over
    every value, window_us and trace_us give the last values in time order; the buffers'
    size never changes."""
    window, trace, dl = 1000, 300, 1e-3
    acc = realtime.LatencyStats(dl, window=window, trace=trace)
    nbytes, buf = acc.nbytes, acc._ring.buf
    assert nbytes == 8 * (window + trace) and acc.summary() == {"count": 0}
    rng = np.random.default_rng(3)
    lat = rng.lognormal(np.log(4e-4), 0.6, 2 * window + 537)  # about 6 % over the deadline
    fed = 0
    for upto in (1, 17, window - 1, window, window + 1, len(lat)):
        for s in lat[fed:upto]:
            acc.record(float(s))
        fed = upto
        w = lat[max(0, upto - window):upto]
        got = acc.summary()
        np.testing.assert_allclose([got["p50_us"], got["p99_us"], got["p999_us"]],
                                   np.percentile(w, [50, 99, 99.9]) * 1e6, rtol=1e-12)
        assert got["window_max_us"] == pytest.approx(w.max() * 1e6, rel=1e-15)
        assert got["window_mean_us"] == pytest.approx(w.mean() * 1e6, rel=1e-12)
        assert got["window_misses"] == int(np.sum(w > dl)) and got["window_count"] == w.size
        assert got["count"] == upto and got["misses"] == int(np.sum(lat[:upto] > dl))
        assert got["max_us"] == pytest.approx(lat[:upto].max() * 1e6, rel=1e-15)
        assert got["mean_us"] == pytest.approx(lat[:upto].mean() * 1e6, rel=1e-12)
        np.testing.assert_allclose(acc.window_us(), w * 1e6, rtol=1e-15)
        np.testing.assert_allclose(acc.trace_us(), lat[max(0, upto - trace):upto] * 1e6, rtol=1e-15)
    assert got["misses"] > 0 and got["window_misses"] < got["misses"]  # the two kinds differ here
    assert acc.nbytes == nbytes and acc._ring.buf is buf
    acc.reset()
    assert acc.summary() == {"count": 0} and acc.window_us().size == 0 and acc._ring.buf is buf
    assert realtime.LatencyStats(dl, window=4).trace_us() is None  # the trace is off by default
    for bad in (dict(window=0), dict(trace=-1)):
        with pytest.raises(ValueError):
            realtime.LatencyStats(dl, **bad)


def test_update_memory_does_not_grow_with_the_number_of_updates(case1_rt):
    """The deadline account is preallocated: after N and after 11 N updates the account's
    buffers are the same arrays, and the Python heap traced by tracemalloc is the same
    within a few KiB (a list append per update would add about 32 bytes an update: 64 KiB
    here); the controller's account agrees with run_loop's per-period record."""
    import tracemalloc

    _, rt = case1_rt
    q0, qd0 = np.asarray(rt.built.params.q0), np.asarray(rt.built.params.qd0)
    rt.activate(q0, qd0)
    bufs, nbytes = (rt.latency._ring.buf, rt._warm_lat._ring.buf), rt.latency.nbytes
    dt, n0 = rt.dt, 200
    for k in range(n0):
        rt.update(k * dt, q0, qd0)
    tracemalloc.start()
    try:
        for k in range(n0, 2 * n0):
            rt.update(k * dt, q0, qd0)
        a = tracemalloc.get_traced_memory()[0]
        for k in range(2 * n0, 12 * n0):
            rt.update(k * dt, q0, qd0)
        b = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert b - a < 8 * 1024, f"the heap grew by {b - a} bytes over {10 * n0} updates"
    assert (rt.latency._ring.buf, rt._warm_lat._ring.buf) == bufs and rt.latency.nbytes == nbytes
    st = rt.stats()
    assert st["steps"] == st["window_steps"] == 12 * n0 and st["window"] == 2 ** 16 and st["trace"] == 0
    assert st["p50_us"] == pytest.approx(np.percentile(rt.latencies_us(), 50), rel=1e-12)
    rec = realtime.run_loop(rt, 0.05, paced=False)
    np.testing.assert_array_equal(rec["latency_us"], rt.latencies_us())  # every period's, in order
    assert rt.trace_us() is None


def test_a_window_shorter_than_the_run_keeps_the_last_updates(case1_rt, monkeypatch):
    """With a window of 64 updates, after 200: the totals count all 200, latencies_us holds
    the last 64 update times in order (each update's last_latency_s), the trace its last 32."""
    _, rt = case1_rt
    q0, qd0 = np.asarray(rt.built.params.q0), np.asarray(rt.built.params.qd0)
    monkeypatch.setattr(rt, "latency", realtime.LatencyStats(rt.dt, window=64, trace=32))
    rt.activate(q0, qd0)
    seen = np.zeros(200)
    for k in range(200):
        rt.update(k * rt.dt, q0, qd0)
        seen[k] = rt.last_latency_s * 1e6
    st = rt.stats()
    assert st["steps"] == 200 and st["window_steps"] == 64 and st["window"] == 64 and st["trace"] == 32
    np.testing.assert_array_equal(rt.latencies_us(), seen[-64:])
    np.testing.assert_array_equal(rt.trace_us(), seen[-32:])
    assert st["max_us"] == seen.max() and st["window_max_us"] == seen[-64:].max()
    assert st["mean_us"] == pytest.approx(seen.mean(), rel=1e-9)
    rt.deactivate()


def _malformed(q0):
    """Measurements update must refuse for one of q, qd, each with what last_bad names."""
    n = q0.size
    return [(0.1, "shape"), (np.float64(0.1), "shape"), (np.zeros(1), "shape"), (np.zeros(n + 1), "shape"),
            (q0.reshape(n, 1), "shape"), (q0.reshape(1, n), "shape"), ([0.1], "shape"), (None, "shape"),
            ("ab", "shape"), (np.array(["a", "b"]), "dtype"), (np.array([0.1, None], dtype=object), "dtype"),
            (q0.astype(complex), "dtype"), (np.array([True, False]), "dtype"),
            (np.where(np.arange(n) == 0, np.nan, q0), "not finite"), (np.where(np.arange(n) == n - 1, np.inf, q0),
                                                                     "not finite"),
            (np.full(n, -np.inf), "not finite")]


def test_malformed_measurements_are_bad_steps_never_broadcast(case1_rt, monkeypatch):
    """A scalar, a wrong length, (n, 1), NaN, inf, a string or object array, ... as q or qd,
    and a t that is not one real number: no exception, the last good torque held and the
    state kept (the safety path of a non-finite step); a good measurement after them gives
    the torque of a run that never saw them, bit for bit; max_bad_steps of them in a row
    fault the controller (zero torque until activate)."""
    _, rt = case1_rt
    q0, qd0 = np.asarray(rt.built.params.q0), np.asarray(rt.built.params.qd0)
    dt = rt.dt
    bad = [(("q", m, why) if i % 3 else ("qd", m, why)) for i, (m, why) in enumerate(_malformed(q0))]
    bad += [("t", np.nan, "not finite"), ("t", np.array([0.1, 0.2]), "t: not one real number"),
            ("t", "0.1", "t: not one real number"), ("t", 1j, "t: not one real number")]
    monkeypatch.setattr(rt.safety, "max_bad_steps", len(bad) + 1)
    q_good = lambda k: q0 + 0.02 * np.sin(3.0 * k * dt + np.arange(q0.size))  # noqa: E731

    def good_start():
        rt.activate(q0, qd0)
        for k in range(5):
            tau = rt.update(k * dt, q_good(k), qd0)
        return tau.copy()

    held = good_start()
    for i, (what, m, why) in enumerate(bad):
        t, q, qd = (5 + i) * dt, q_good(5 + i), qd0
        if what == "t":
            t = m
        elif what == "q":
            q = m
        else:
            qd = m
        tau = rt.update(t, q, qd)
        np.testing.assert_array_equal(tau, held, err_msg=f"{what} = {m!r}")  # held, not a broadcast q's torque
        assert rt.bad_steps == i + 1 and rt.fault is None
        assert rt.last_bad is not None and why in rt.last_bad, (what, m, rt.last_bad)
        if why != "not finite":
            assert rt.last_bad.startswith(what), (what, m, rt.last_bad)
    k_next = 5 + len(bad)
    tau_after, th_after = rt.update(k_next * dt, q_good(k_next), qd0).copy(), rt.theta_hat.copy()
    assert rt.bad_steps == 0 and rt.stats()["bad_steps_total"] == len(bad)
    good_start()  # the same run without the bad measurements
    np.testing.assert_array_equal(rt.update(k_next * dt, q_good(k_next), qd0), tau_after)
    np.testing.assert_array_equal(rt.theta_hat, th_after)
    # accepted forms: a list of floats, an integer array
    assert np.all(np.isfinite(rt.update((k_next + 1) * dt, list(q_good(k_next + 1)), np.zeros(q0.size, int))))
    assert rt.bad_steps == 0
    # max_bad_steps in a row: the fault, zero torque until activate
    monkeypatch.setattr(rt.safety, "max_bad_steps", 3)
    for k in range(3):
        assert rt.fault is None
        rt.update((k_next + 2 + k) * dt, 0.1, qd0)
    assert rt.fault is not None and "3 consecutive" in rt.fault and "q: shape ()" in rt.fault
    np.testing.assert_array_equal(rt.update((k_next + 5) * dt, q0, qd0), 0.0)
    for m, _ in _malformed(q0):  # activation is not a period: a bad measurement raises there
        with pytest.raises(ValueError, match="activate: q"):
            rt.activate(m, qd0)
    rt.activate(q0, qd0)
    assert rt.fault is None and rt.last_bad is None and np.all(np.isfinite(rt.update(0.0, q0, qd0)))
    rt.deactivate()
