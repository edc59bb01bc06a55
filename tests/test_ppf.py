import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ncptc_jax.laws import ppf


def params(dtype=jnp.float64):
    f = lambda v: jnp.asarray(v, dtype)
    return ppf.PPFParams(f([0.5, 0.1]), f([0.02, 0.02]), f([1.5, 1.5]), f([0.9, 0.9]), f([0.2, 0.2]))


def test_chi_closed_form_and_limits():
    p = params()
    for t in [0.0, 0.1, 0.45, 0.8, 0.89]:
        c, _ = ppf.chi(p, t)
        expect = (0.5 - 0.02) * np.exp(-1.5 * 0.9 * t / (0.9 - t)) + 0.02
        np.testing.assert_allclose(c[0], expect, rtol=1e-12)
    c, cd = ppf.chi(p, 0.0)
    np.testing.assert_allclose(c, [0.5, 0.1])
    for t in [0.9, 1.0, 50.0]:
        c, cd = ppf.chi(p, t)
        np.testing.assert_array_equal(c, [0.02, 0.02])
        np.testing.assert_array_equal(cd, [0.0, 0.0])


def test_chi_dot_is_the_derivative():
    p = params()
    for t in [0.0, 0.2, 0.6, 0.85, 0.899]:
        _, cd = ppf.chi(p, t)
        ad = jax.jacfwd(lambda tt: ppf.chi(p, tt)[0])(jnp.asarray(t))
        np.testing.assert_allclose(cd, ad, rtol=1e-9, atol=1e-12)
        h = 1e-6
        fd = (ppf.chi(p, t + h)[0] - ppf.chi(p, t - h)[0]) / (2 * h) if t > h else None
        if fd is not None:
            np.testing.assert_allclose(cd, fd, rtol=1e-5, atol=1e-9)


def test_chi_finite_gradients_near_and_after_T():
    p = params()
    for t in [0.9 - 1e-12, 0.9, 0.9 + 1e-9, 5.0]:
        g = jax.grad(lambda tt, pp: jnp.sum(ppf.chi(pp, tt)[0] + ppf.chi(pp, tt)[1]), argnums=(0, 1))(jnp.asarray(t), p)
        assert all(np.all(np.isfinite(x)) for x in jax.tree_util.tree_leaves(g))


def test_bounds_corrected_eq9():
    p = params()
    lo, hi = ppf.bounds_from_initial_error(p, jnp.array([0.3, -0.05]))
    np.testing.assert_allclose(lo, [-0.2, -1.0])
    np.testing.assert_allclose(hi, [1.0, 0.2])


@pytest.mark.parametrize("lo,hi", [(-0.2, 1.0), (-1.0, 0.3)])
def test_psi_inverse_pair_and_derivative(lo, hi):
    rho = jnp.linspace(lo + 1e-6, hi - 1e-6, 201)
    z = ppf.psi(rho, lo, hi)
    np.testing.assert_allclose(ppf.psi_inv(z, lo, hi), rho, atol=1e-12)
    np.testing.assert_allclose(ppf.psi(jnp.asarray(0.0), lo, hi), 0.0, atol=1e-15)
    d = jax.vmap(jax.grad(lambda r: ppf.psi(r, lo, hi)))(rho)
    np.testing.assert_allclose(d, ppf.psi_prime(rho, lo, hi), rtol=1e-9)
    assert np.all(np.diff(np.asarray(z)) > 0)
    # psi_inv maps all of R into the open interval
    big = ppf.psi_inv(jnp.array([-1e3, -50.0, 50.0, 1e3]), lo, hi)
    assert np.all(np.isfinite(big)) and np.all(big >= lo) and np.all(big <= hi)


def test_zeta_dot_identity():
    """zeta_dot = beta (e_dot + alpha e) along a smooth error path (eq. 12)."""
    p = params()
    d_lo, d_hi = ppf.bounds_from_initial_error(p, jnp.array([0.2, -0.03]))
    e_fn = lambda t: ppf.chi(p, t)[0] * jnp.array([0.5 + 0.3 * jnp.sin(3 * t), -0.4 + 0.3 * jnp.sin(5 * t)])
    for t in [0.05, 0.3, 0.7, 1.2]:
        t = jnp.asarray(t)
        zeta_fn = lambda tt: ppf.transform(p, d_lo, d_hi, tt, e_fn(tt)).zeta
        zd = jax.jvp(zeta_fn, (t,), (jnp.ones_like(t),))[1]
        tr = ppf.transform(p, d_lo, d_hi, t, e_fn(t))
        ed = jax.jvp(e_fn, (t,), (jnp.ones_like(t),))[1]
        np.testing.assert_allclose(zd, tr.beta * (ed + tr.alpha * e_fn(t)), rtol=1e-9)


def test_transform_reports_violation_never_nan():
    p = params()
    d_lo, d_hi = ppf.bounds_from_initial_error(p, jnp.array([0.2, -0.03]))
    for e in [jnp.array([0.6, 0.0]), jnp.array([jnp.nan, 0.0]), jnp.array([-0.2, 0.05])]:
        tr = ppf.transform(p, d_lo, d_hi, 0.0, e)
        assert not bool(jnp.all(tr.inside))
        assert np.all(np.isfinite(tr.zeta)) and np.all(np.isfinite(tr.beta))
        g = jax.grad(lambda ee: jnp.sum(ppf.transform(p, d_lo, d_hi, 0.0, ee).zeta))(jnp.nan_to_num(e))
        assert np.all(np.isfinite(g))


def test_float32_path():
    p = params(jnp.float32)
    tr = ppf.transform(p, *ppf.bounds_from_initial_error(p, jnp.array([0.1, -0.01], jnp.float32)), jnp.float32(0.5),
                     jnp.array([0.01, -0.001], jnp.float32))
    assert tr.zeta.dtype == jnp.float32


interval = st.sampled_from([(-0.2, 1.0), (-1.0, 0.2), (-0.3, 1.0), (-1.0, 0.05)])


@settings(max_examples=200, deadline=None)
@given(interval, st.floats(1e-9, 1 - 1e-9))
def test_property_inverse_on_open_interval(iv, u):
    lo, hi = iv
    rho = lo + u * (hi - lo)
    z = ppf.psi(jnp.asarray(rho), lo, hi)
    back = float(ppf.psi_inv(z, lo, hi))
    assert np.isfinite(float(z))
    assert abs(back - rho) <= 1e-9 * max(1.0, abs(rho)) + 1e-12 * abs(float(z))


@settings(max_examples=200, deadline=None)
@given(interval, st.floats(1e-7, 1 - 1e-7), st.floats(1e-7, 1 - 1e-7))
def test_property_monotone_and_finite_gradient(iv, u1, u2):
    lo, hi = iv
    r1, r2 = sorted([lo + u1 * (hi - lo), lo + u2 * (hi - lo)])
    if r2 - r1 > 1e-9:
        assert float(ppf.psi(jnp.asarray(r2), lo, hi)) > float(ppf.psi(jnp.asarray(r1), lo, hi))
    g = float(jax.grad(lambda r: ppf.psi(r, lo, hi))(jnp.asarray(r1)))
    gi = float(jax.grad(lambda z: ppf.psi_inv(z, lo, hi))(ppf.psi(jnp.asarray(r1), lo, hi)))
    assert np.isfinite(g) and g > 0 and np.isfinite(gi) and gi >= 0
