import jax
import jax.numpy as jnp
import numpy as np

from ncptc_jax.app import build
from ncptc_jax.sim import rollout
from ncptc_jax.app.api import simulate

from helpers import short_config


def test_vmap_over_initial_conditions_matches_single_runs():
    cfg = short_config(horizon=0.2)
    b = build.build(cfg)
    e0s = jnp.array([[0.1, -0.02], [0.1, 0.02], [-0.05, -0.04]], b.params.q0.dtype)
    q_d0 = b.params.q0 - jnp.asarray(cfg["initial"]["e0"], b.params.q0.dtype)
    batch = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (3,) + jnp.shape(x)), b.params)
    batch = batch._replace(q0=q_d0[None] + e0s)
    out = rollout.make_rollout(b.scenario, batched=True)(batch)
    single = rollout.make_rollout(b.scenario)
    for i in range(3):
        one = single(b.params._replace(q0=q_d0 + e0s[i]))
        np.testing.assert_allclose(out.record.q[i], one.record.q, rtol=1e-5, atol=1e-6)
        assert int(out.metrics.violations[i]) == int(one.metrics.violations)


def test_gains_are_traced_no_recompile():
    cfg = short_config(horizon=0.05)
    b = build.build(cfg)
    f = rollout.make_rollout(b.scenario)
    f(b.params)
    n0 = f._cache_size()
    g = b.params.gains
    g2 = g._replace(smc=g.smc._replace(k=g.smc.k * 1.3), Tc=g.Tc * 0.9, learn=g.learn._replace(Gamma=g.learn.Gamma * 2))
    out = f(b.params._replace(gains=g2))
    assert f._cache_size() == n0
    assert np.all(np.isfinite(out.record.q))


def test_lyapunov_decreases_with_true_model():
    """With theta_hat = theta and learning off, V1 = 1/2 sigma^T H sigma decreases (docs/method.md §6)."""
    cfg = short_config(horizon=0.99, **{"learning.learn": False, "run.dtype": "float64"})
    b = build.build(cfg)
    p = b.params._replace(gains=b.params.gains._replace(theta_hat0=jnp.asarray(b.theta)))
    scn = b.scenario
    from ncptc_jax.laws import sliding
    from ncptc_jax.models import two_link

    tr = rollout.make_rollout(scn)(p)
    g = p.gains
    st = scn.controller.init(g, 0.0, p.q0, p.qd0, p.ref)

    def V(t, q, qd):
        sl = sliding.sliding(g.ppf, g.smc, st.d_lo, st.d_hi, p.ref, t, q, qd)
        return 0.5 * sl.sigma @ two_link.mass_matrix(jnp.asarray(b.theta), q) @ sl.sigma

    Vs = np.asarray(jax.vmap(V)(tr.record.t, tr.record.q, tr.record.qd))
    assert Vs[-1] < 1e-6 * Vs[0]
    # non-increasing up to sampled-data effects far below V(0) (the reference's
    # acceleration jumps at its steps, the sat layer's kink)
    assert np.max(np.diff(Vs)) < 1e-5 * Vs[0]
    assert np.all(np.diff(Vs[:200]) < 0)
    e = np.asarray(tr.record.q - tr.record.q_d)
    assert np.abs(e[-1]).max() < 1e-4  # inside the steady band d chi_inf = 4e-3
    assert int(tr.metrics.violations) == 0


def test_subsampled_recording_keeps_exact_metrics():
    cfg = short_config(horizon=0.2)
    b, t1, _ = simulate(cfg)
    cfg2 = short_config(horizon=0.2, **{"run.record_every": 10})
    b2, t2, _ = simulate(cfg2)
    assert t2.record.t.shape[0] == t1.record.t.shape[0] // 10
    np.testing.assert_allclose(t2.metrics.ise, t1.metrics.ise, rtol=1e-6)
    assert int(t2.metrics.violations) == int(t1.metrics.violations)
    np.testing.assert_allclose(t2.record.q, t1.record.q[::10], rtol=1e-6)


def test_violation_reported_not_nan():
    """A large disturbance pushes the error out of the bounds: counted, finite, never NaN."""
    cfg = short_config(horizon=0.3, **{"faults.d_bias": [40.0, 10.0], "faults.plant_tau_max": [3.0, 3.0]})
    b, tr, _ = simulate(cfg)
    assert int(tr.metrics.violations) > 0
    assert np.isfinite(float(tr.metrics.first_violation))
    assert np.all(np.isfinite(tr.record.q)) and np.all(np.isfinite(tr.record.tau))


def test_closed_form_and_mjx_plants_agree():
    """The 2-link arm in closed form (RK4) and as MJCF stepped by MJX (RK4): with the
    library's RK4 around mjx.forward (the default) and with mjx.step itself."""
    c1 = short_config(horizon=0.3, **{"run.dtype": "float64"})
    c2 = short_config(horizon=0.3, **{"run.dtype": "float64", "plant.kind": "mjx"})
    c3 = short_config(horizon=0.3, **{"run.dtype": "float64", "plant.kind": "mjx", "plant.mjx_rk4": "mjx"})
    _, t1, _ = simulate(c1)
    b2, t2, _ = simulate(c2)
    b3, t3, _ = simulate(c3)
    assert (b2.scenario.plant.rk4, b3.scenario.plant.rk4) == ("scan", "mjx")
    np.testing.assert_allclose(t2.record.q, t1.record.q, atol=1e-12)
    np.testing.assert_allclose(t2.record.tau, t1.record.tau, atol=1e-9)
    np.testing.assert_allclose(t3.record.q, t2.record.q, atol=1e-13)


def test_sharded_batch_matches_single_device():
    """Batch rollouts split over 4 forced host devices equal the unsharded ones."""
    assert len(jax.local_devices()) >= 4
    cfg = short_config(horizon=0.1)
    b = build.build(cfg)
    p = rollout.batch_params(b.params, 8)
    p = p._replace(q0=p.q0 * jnp.linspace(0.9, 1.1, 8, dtype=p.q0.dtype)[:, None])
    f = rollout.make_rollout(b.scenario, batched=True)
    ref = f(p)
    ps = rollout.shard_batch(p)
    assert len(ps.q0.sharding.device_set) == len(jax.local_devices())
    out = f(ps)
    np.testing.assert_allclose(out.record.q, ref.record.q, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(out.metrics.violations, ref.metrics.violations)
    import pytest

    with pytest.raises(ValueError, match="multiple of the device count"):
        rollout.shard_batch(rollout.batch_params(b.params, 6))


def test_sub_batched_and_shard_mapped_rollout_match_the_vmapped_one():
    """make_rollout's sub_batch and devices together (shard_map over 2 host devices, each
    running its share of 4 as lax.map over a vmapped group of 3 and a remainder of 1) give
    the plain vmapped batch's trajectories and metrics."""
    assert len(jax.local_devices()) >= 2
    b = build.build(short_config(horizon=0.05))
    p = rollout.batch_params(b.params, 8)
    p = p._replace(q0=p.q0 * jnp.linspace(0.9, 1.1, 8, dtype=p.q0.dtype)[:, None])
    ref = rollout.make_rollout(b.scenario, batched=True)(p)
    for kw in ({"sub_batch": 3, "devices": tuple(jax.local_devices()[:2])},):
        out = rollout.make_rollout(b.scenario, batched=True, **kw)(p)
        np.testing.assert_allclose(out.record.q, ref.record.q, rtol=1e-6, atol=1e-7)
        # float32 rounding of other batch shapes, amplified by the learning law (q agrees to 1e-6)
        np.testing.assert_allclose(out.theta_hat_final, ref.theta_hat_final, rtol=5e-4, atol=1e-5)
        np.testing.assert_array_equal(out.metrics.violations, ref.metrics.violations)
    import pytest

    with pytest.raises(ValueError, match="batched"):
        rollout.make_rollout(b.scenario, sub_batch=4)


def test_metrics_do_not_depend_on_recording():
    """rmse and tau_tv use the true horizon, also when only one sample is recorded."""
    from ncptc_jax.app.api import run_metrics

    c1 = short_config(horizon=0.2)
    c2 = short_config(horizon=0.2, **{"run.record_every": 200})
    b1, t1, _ = simulate(c1)
    b2, t2, _ = simulate(c2)
    m1, m2 = run_metrics(c1, b1, t1), run_metrics(c2, b2, t2)
    np.testing.assert_allclose(m2["rmse"], m1["rmse"], rtol=1e-6)
    np.testing.assert_allclose(m2["tau_tv"], m1["tau_tv"], rtol=1e-6)


class _CompileCounter:
    """Counts XLA backend compilations (jax.monitoring's compile event) while active."""

    EVENT = "/jax/core/compile/backend_compile_duration"

    def __init__(self):
        self.n = 0
        self.active = False
        jax.monitoring.register_event_duration_secs_listener(self._on)

    def _on(self, name, duration, **kw):
        if self.active and name == self.EVENT:
            self.n += 1


def test_equal_builds_share_one_compiled_executable():
    """Two builds of the same config (and of configs that differ only in traced numbers)
    give equal, equally hashed scenarios and run on one compiled executable."""
    counter = _CompileCounter()
    cfg = short_config(horizon=0.03)
    b1 = build.build(cfg)
    b2 = build.build(short_config(horizon=0.03, **{"nclptc.Tc": 0.6, "learning.Gamma": 0.3}))
    assert b1.scenario == b2.scenario and hash(b1.scenario) == hash(b2.scenario)
    assert b1.scenario is not b2.scenario
    assert rollout.make_rollout(b1.scenario) is rollout.make_rollout(b2.scenario)
    jax.block_until_ready(rollout.make_rollout(b1.scenario)(b1.params))  # compiled here (or cached)
    counter.active = True
    out = rollout.make_rollout(b2.scenario)(b2.params)
    jax.block_until_ready(out)
    counter.active = False
    assert counter.n == 0
    # a different structure is a different scenario (and would compile)
    b3 = build.build(short_config(horizon=0.03, **{"nclptc.switch": "tanh"}))
    assert b3.scenario != b1.scenario
    counter.active = True  # the counter sees a compilation when there is one
    jax.block_until_ready(rollout.make_rollout(b3.scenario)(b3.params))
    counter.active = False
    assert counter.n >= 1


def test_mjcf_arm_and_mjx_plant_compare_by_content():
    from ncptc_jax.models import arm as arm_module
    from ncptc_jax.models import mjcf

    a = arm_module.load_arm("two_link")
    a2 = arm_module.load_arm.__wrapped__("two_link")  # a fresh load, not the cached object
    assert a is not a2 and a == a2 and hash(a) == hash(a2)
    cfg = short_config(horizon=0.03, **{"plant.kind": "mjx"})
    _, theta, phys = build.make_arm(cfg)
    arm2 = build.make_arm(cfg)[0]
    p1, _ = mjcf.mjx_plant(arm2, cfg, phys, jnp.float32)
    p2, _ = mjcf.mjx_plant(arm2, cfg, phys, jnp.float32)
    assert p1 == p2 and hash(p1) == hash(p2) and p1.model is not p2.model
    cfg5 = short_config(horizon=0.03, **{"plant.kind": "mjx", "run.dt": 0.002})
    p3, _ = mjcf.mjx_plant(arm2, cfg5, phys, jnp.float32)
    assert p3 != p1  # another timestep: another model
