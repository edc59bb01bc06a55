"""The real-time wrapper: equal to the rollout when unpaced, and a guarded torque path."""
import json

import numpy as np
import pytest

from ncptc_jax.app import api
from ncptc_jax.app import realtime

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


def test_host_settings_apply_and_restore():
    """HostSettings for the loop's thread: applied (or reported as not applied, with the
    reason) inside the block, the thread's affinity and scheduler restored after; bad
    values are refused naming the field and the range."""
    import os

    cpus0, pol0 = os.sched_getaffinity(0), os.sched_getscheduler(0)
    cpu = min(cpus0)
    hs = realtime.HostSettings(cpu_dma_latency_us=0, cpu=cpu, priority=10)  # mlock: below, in a small process
    with realtime.host_settings(hs) as applied:
        assert set(applied) == {"cpu_dma_latency_us", "cpu", "priority"}
        for v in applied.values():
            assert v == "applied" or v.startswith("not applied: ")
        assert applied["cpu"] == "applied" and os.sched_getaffinity(0) == {cpu}
        if applied["priority"] == "applied":
            assert os.sched_getscheduler(0) == os.SCHED_FIFO and os.sched_getparam(0).sched_priority == 10
    assert os.sched_getaffinity(0) == cpus0 and os.sched_getscheduler(0) == pol0
    with realtime.host_settings(realtime.HostSettings(cpu_dma_latency_us=None)) as applied:
        assert applied == {}
    # mlockall locks every mapped page: in a fresh process (not the test process's gigabytes)
    import subprocess
    import sys

    code = ("from ncptc_jax.app import realtime\n"
            "def locked():\n"
            "    return [l for l in open('/proc/self/status') if l.startswith('VmLck')][0].split()[1]\n"
            "with realtime.host_settings(realtime.HostSettings(cpu_dma_latency_us=None, mlock=True)) as a:\n"
            "    inside = locked()\n"
            "print(a['mlock'], inside, locked())\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    line = out.stdout.strip().splitlines()[-1]
    if line.startswith("applied"):
        _, inside, after = line.split()
        assert int(inside) > 0 and int(after) == 0  # locked inside, unlocked after
    else:
        assert line.startswith("not applied: ")
    for kw, field in ((dict(cpu=os.cpu_count()), "cpu"), (dict(priority=0), "priority"),
                      (dict(priority=100), "priority"), (dict(cpu_dma_latency_us=-1), "cpu_dma_latency_us"),
                      (dict(mlock="yes"), "mlock"), (dict(cpu=1.5), "cpu")):
        with pytest.raises(ValueError, match=rf"^{field} = .*must be"):
            realtime.HostSettings(**kw).validate()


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
    # spinning the whole period leaves each period's idle time to the prewarm (sleeping, a late
    # wake-up on a loaded machine can leave it none: the full suite once ran no prewarm at all)
    assert main(["realtime", str(cfg_path), "--seconds", "0.2", "--out", str(out), "--warm-us", "auto",
                 "--spin-us", "1000"]) == 0
    lat = json.loads((out / "latency.json").read_text())
    for k in ("steps", "misses", "p50_us", "p99_us", "p999_us", "max_us"):
        assert k in lat
    assert lat["steps"] == 200
    hs = lat["host_settings"]  # the default PM QoS request; the prewarm asked for
    assert hs["cpu_dma_latency_us"] == 0 and set(hs["applied"]) == {"cpu_dma_latency_us"}
    assert lat["warm_us"] == "auto" and 0 < lat["prewarm_calls"] <= 200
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
    st_split = realtime._split_rings(st)
    assert isinstance(st_split.exc.blocks_T, tuple) and len(st_split.exc.blocks_T) == st.exc.blocks_T.shape[0]
    packer = realtime.StatePacker(st_split, jnp.float32)
    chunks = packer.pack(st_split)
    assert packer.small and len(chunks) > 1 and max(c.nbytes for c in chunks) <= realtime.SMALL_BUFFER_BYTES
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
    np.testing.assert_array_equal(np.asarray(tau_a), np.asarray(tau_b))
    s_b = s_b._replace(exc=s_b.exc._replace(blocks_T=jnp.stack(s_b.exc.blocks_T), blocks_N=jnp.stack(s_b.exc.blocks_N)))
    for x, y in zip(jax.tree_util.tree_leaves(s_a), jax.tree_util.tree_leaves(s_b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert float(jnp.max(jnp.abs(s_a.exc.Theta_bar))) > 0  # the window did fill
