import math

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from ncptc_jax.laws import ppf
from ncptc_jax.laws import references
from ncptc_jax.laws import sliding


def gains(lam=5.4, mu=1.7, k=5.0):
    f = lambda v: jnp.full((2,), v)
    om = sliding.omega_bound(f(k), f(lam), f(mu)) * 1.05
    return sliding.NFPTSMGains(f(k), f(lam), f(mu), om, f(1.0), f(0.05))


def test_omega_bound_formula():
    k, lam, mu = 5.0, 5.4, 1.7
    iota = lam / (1 + mu)
    expect = 1 / (k * (iota - 1)) + math.exp(lam / (2 * math.e)) / k
    np.testing.assert_allclose(sliding.omega_bound(k, lam, mu), expect, rtol=1e-14)


def test_phi_closed_form():
    g = gains()
    z = jnp.array([0.7, -2.0])
    p = 5.4 * z**2 / (1 + 1.7 * z**2)
    expect = g.omega * g.k / g.Ts * np.abs(z) ** p * np.sign(z)  # |z| > delta: sat = sgn
    np.testing.assert_allclose(sliding.phi(g, z), expect, rtol=1e-12)


def test_phi_finite_value_and_gradient_at_zero():
    g = gains()
    for sw in ("sat", "tanh", "softsat"):
        v = sliding.phi(g, jnp.zeros(2), sw)
        np.testing.assert_array_equal(v, [0.0, 0.0])
        gr = jax.jacfwd(lambda z: sliding.phi(g, z, sw))(jnp.zeros(2))
        assert np.all(np.isfinite(gr))
        gr2 = jax.grad(lambda z, gg: jnp.sum(sliding.phi(gg, z, sw)), argnums=(0, 1))(jnp.zeros(2), g)
        assert all(np.all(np.isfinite(x)) for x in jax.tree_util.tree_leaves(gr2))


@settings(max_examples=100, deadline=None)
@given(st.floats(-20, 20), st.floats(2.8, 12.0), st.floats(0.1, 1.7))
def test_property_phi_odd_sign_preserving_finite(z, lam, mu):
    """phi is odd, has the sign of zeta (zeta phi(zeta) >= 0: what the reaching law needs)
    and finite values and slopes. It is *not* monotone everywhere: |zeta|^p(zeta) with the
    exponent p = lam zeta^2 / (1 + mu zeta^2) growing in |zeta| decreases somewhere in
    |zeta| < 1 (e.g. slope -0.34 at zeta = 0.5, lam = 3, mu = 1); it is increasing for
    |zeta| >= 1, where both the base and the exponent grow."""
    g = gains(lam=max(lam, 1.01 * (1 + mu)), mu=mu)
    zz = jnp.array([z, -z])
    v = sliding.phi(g, zz)
    assert np.all(np.isfinite(v))
    np.testing.assert_allclose(v[0], -v[1], atol=1e-12)
    assert np.all(np.asarray(zz) * np.asarray(v) >= 0)
    gr = jax.jacfwd(lambda x: sliding.phi(g, x))(zz)
    assert np.all(np.isfinite(gr))
    if abs(z) >= 1.0:
        assert np.all(np.diag(np.asarray(gr)) >= 0)


def test_phi_is_not_monotone_inside_the_unit_interval():
    g = gains(lam=3.0, mu=1.0)
    slope = jax.grad(lambda x: sliding.phi(g, x)[0])(jnp.array([0.5, 0.5]))
    assert float(slope[0]) < 0


def _setup():
    f = lambda v: jnp.asarray(v)
    pp = ppf.PPFParams(f([0.5, 0.1]), f([0.02, 0.02]), f([1.5, 1.5]), f([0.9, 0.9]), f([0.2, 0.2]))
    ref = references.StepReference(f([0.5]), f([[0.0, 0.0], [0.3, -0.2]]), f(6.0))
    d_lo, d_hi = ppf.bounds_from_initial_error(pp, jnp.array([0.2, -0.03]))
    return pp, gains(), ref, d_lo, d_hi


def test_qdd_r_against_finite_differences_along_motion():
    pp, g, ref, d_lo, d_hi = _setup()
    q_fn = lambda t: references.derivatives(ref, t)[0] + ppf.chi(pp, t)[0] * jnp.array([0.4 + 0.1 * jnp.sin(7 * t), -0.3])
    for t in [0.05, 0.4, 0.7, 1.3]:
        t = jnp.asarray(t)
        q, qd = jax.jvp(q_fn, (t,), (jnp.ones_like(t),))
        sl = sliding.sliding(pp, g, d_lo, d_hi, ref, t, q, qd)
        h = 1e-6
        vr = lambda tt: sliding.reference_velocity(pp, g, d_lo, d_hi, ref, tt, q_fn(tt))[0]
        fd = (vr(t + h) - vr(t - h)) / (2 * h)
        np.testing.assert_allclose(sl.qdd_r, fd, rtol=1e-5, atol=1e-6)


def test_s_equals_zeta_dot_plus_phi():
    pp, g, ref, d_lo, d_hi = _setup()
    t = jnp.asarray(0.3)
    q_d, qd_d, _ = references.derivatives(ref, t)
    q = q_d + jnp.array([0.05, -0.01])
    qd = qd_d + jnp.array([0.3, 0.2])
    sl = sliding.sliding(pp, g, d_lo, d_hi, ref, t, q, qd)
    zd = sliding.zeta_dot(sl.tr, sl.e, qd - qd_d)
    np.testing.assert_allclose(sl.s, zd + sliding.phi(g, sl.tr.zeta), rtol=1e-10)
    np.testing.assert_allclose(sl.s, sl.tr.beta * sl.sigma, rtol=1e-12)


def test_sliding_finite_at_zero_error():
    pp, g, ref, d_lo, d_hi = _setup()
    t = jnp.asarray(0.2)
    q_d, qd_d, _ = references.derivatives(ref, t)
    sl = sliding.sliding(pp, g, d_lo, d_hi, ref, t, q_d, qd_d)
    np.testing.assert_allclose(sl.s, 0.0, atol=1e-15)
    gr = jax.grad(lambda q: jnp.sum(sliding.sliding(pp, g, d_lo, d_hi, ref, t, q, qd_d).qdd_r))(q_d)
    assert np.all(np.isfinite(gr))


def test_soft_sat_is_c1_odd_and_within_r_over_4_of_sat():
    from ncptc_jax.laws._numerics import sat, soft_sat

    x = jnp.linspace(-3.0, 3.0, 60001, dtype=jnp.float64)
    for r in (0.1, 0.5):
        y = soft_sat(x, r)
        np.testing.assert_allclose(y, -soft_sat(-x, r), atol=0)
        assert float(jnp.max(jnp.abs(y - sat(x)))) <= r / 4 + 1e-12
        np.testing.assert_array_equal(np.asarray(soft_sat(jnp.array([0.2, 1.0 + r, 2.5]), r)), [0.2, 1.0, 1.0])
        d = jax.vmap(jax.grad(lambda v: soft_sat(v, r)))(x)
        # C^1: the derivative is continuous (no jump larger than its slope times the grid step)
        assert float(jnp.max(jnp.abs(jnp.diff(d)))) < 2.0 * float(x[1] - x[0]) / (2 * r)
        assert float(jnp.min(d)) >= 0.0 and float(jnp.max(d)) <= 1.0
        assert float(jax.grad(lambda v: soft_sat(v, r))(0.0)) == 1.0  # also exactly at 0
        assert float(jax.jacfwd(lambda v: soft_sat(v, r))(0.0)) == 1.0
