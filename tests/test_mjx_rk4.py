"""The library's RK4 around mjx.forward (plants.rk4_scan) against mjx.step's own RK4 and
against MuJoCo's C engine (mj_step, RK4): the same arithmetic, so the same state."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from ncptc_jax.models import plants
from ncptc_jax.models.arm import MODELS
from ncptc_jax.models.mjcf import rk4_scan_applies


def _model(xml_path, dt=0.001):
    m = mujoco.MjModel.from_xml_path(str(xml_path))
    m.opt.timestep = dt
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    return m


@pytest.mark.parametrize("name", ["vp6242"])
def test_rk4_scan_equals_mjx_step_and_mj_step(name):
    m = _model(MODELS / f"{name}.xml")
    assert rk4_scan_applies(m)
    mx = mjx.put_model(m, impl="jax")
    rng = np.random.default_rng(0)
    q, v, tau = rng.uniform(-1, 1, (3, m.nv))
    d = mjx.make_data(mx)
    f = d.qpos.dtype  # float64 under the tests' x64 setting
    d = d.replace(qpos=jnp.asarray(q, f), qvel=jnp.asarray(v, f), qfrc_applied=jnp.asarray(tau, f))
    # 5 steps each, inside one compiled scan (as in a rollout)
    roll = lambda f: jax.jit(lambda d: jax.lax.scan(lambda dd, _: (f(mx, dd), None), d, None, length=5)[0])
    a, b = roll(plants.rk4_scan)(d), roll(mjx.step)(d)
    # the same stages and the same arithmetic: equal up to XLA's fusion of the two programs
    np.testing.assert_allclose(np.asarray(a.qpos), np.asarray(b.qpos), rtol=0, atol=1e-13)
    np.testing.assert_allclose(np.asarray(a.qvel), np.asarray(b.qvel), rtol=0, atol=1e-12)
    assert float(a.time) == pytest.approx(5 * m.opt.timestep)
    # and MuJoCo's C engine
    dc = mujoco.MjData(m)
    dc.qpos[:], dc.qvel[:], dc.qfrc_applied[:] = q, v, tau
    for _ in range(5):
        mujoco.mj_step(m, dc)
    np.testing.assert_allclose(np.asarray(a.qpos), dc.qpos, rtol=0, atol=1e-11)
    np.testing.assert_allclose(np.asarray(a.qvel), dc.qvel, rtol=0, atol=1e-9)


def test_rk4_scan_not_applied_to_free_joints():
    m = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><body><freejoint/><geom size='0.1'/></body></worldbody></mujoco>")
    assert not rk4_scan_applies(m)


def test_bad_stepper_names_the_field():
    from ncptc_jax.app.config import ConfigError, validate
    from helpers import raw_config

    raw = raw_config()
    raw.setdefault("plant", {})["mjx_rk4"] = "euler"
    with pytest.raises(ConfigError) as ei:
        validate(raw)
    assert ei.value.field == "plant.mjx_rk4"
    assert "scan" in str(ei.value) and "mjx" in str(ei.value)


def test_equal_plants_share_one_jitted_step():
    """Two builds of the same config give equal MJX plants and one jitted step (so MJX is
    traced once per process); another stepper is another plant."""
    from ncptc_jax.app import build
    from helpers import short_config

    p1 = build.build(short_config(**{"plant.kind": "mjx"})).scenario.plant
    p2 = build.build(short_config(**{"plant.kind": "mjx"})).scenario.plant
    p3 = build.build(short_config(**{"plant.kind": "mjx", "plant.mjx_rk4": "mjx"})).scenario.plant
    assert p1 is not p2 and p1 == p2
    assert plants._jitted_step(p1) is plants._jitted_step(p2)
    assert p3 != p1 and plants._jitted_step(p3) is not plants._jitted_step(p1)


def test_six_joint_mjx_rollout_equals_the_closed_form_plant():
    """The VP-6242 NCLPTC rollout with the MJX plant (the library's RK4 around mjx.forward)
    and with the closed-form plant (the spatial recursions, RK4): one closed loop, float64."""
    from ncptc_jax.app.api import simulate
    from helpers import short_config

    over = {"run.dtype": "float64"}
    _, t1, _ = simulate(short_config("vp6242_tracking", horizon=0.05, **over, **{"plant.kind": "closed_form"}))
    b2, t2, _ = simulate(short_config("vp6242_tracking", horizon=0.05, **over, **{"plant.kind": "mjx"}))
    assert b2.scenario.plant.rk4 == "scan"
    # measured: 1.1e-16 rad and 1.3e-14 N m over these 50 steps
    assert np.max(np.abs(t1.record.q - t2.record.q)) < 1e-13
    assert np.max(np.abs(t1.record.tau - t2.record.tau)) < 1e-11
