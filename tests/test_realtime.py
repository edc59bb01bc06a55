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
    assert main(["realtime", str(cfg_path), "--seconds", "0.2", "--out", str(out)]) == 0
    lat = json.loads((out / "latency.json").read_text())
    for k in ("steps", "misses", "p50_us", "p99_us", "p999_us", "max_us"):
        assert k in lat
    assert lat["steps"] == 200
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
