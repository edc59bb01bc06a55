import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ncptc_jax.controllers import baselines
from ncptc_jax.app import build
from ncptc_jax.laws import references
from ncptc_jax.app.api import simulate

from helpers import short_config

NAMES = ["nclptc", "ftsmc", "ftsmppc", "gclftc", "slotine_li", "composite_learning"]


def test_sig_smooth_is_nonsingular_and_continuous():
    x = jnp.linspace(-0.1, 0.1, 2001)
    y = baselines.sig_smooth(x, 0.7, 0.03)
    outer = np.abs(x) ** 0.7 * np.sign(x)
    sel = np.abs(x) >= 0.03
    np.testing.assert_allclose(y[sel], outer[sel], rtol=1e-12)
    d = jax.vmap(jax.grad(lambda v: baselines.sig_smooth(v, 0.7, 0.03)))(x)
    assert np.all(np.isfinite(d)) and float(jnp.max(d)) <= 0.03 ** (0.7 - 1) * (1 + 1e-9)
    np.testing.assert_allclose(baselines.sig_smooth(jnp.asarray(0.03 - 1e-12), 0.7, 0.03), 0.03**0.7, rtol=1e-9)


def _state(name, cfg):
    b = build.build(cfg, name)
    p = b.params
    ctrl, g = b.scenario.controller, p.gains
    st = ctrl.init(g, 0.0, p.q0, p.qd0, p.ref)
    return b, ctrl, g, st, p


def _expected_scaling_and_model(cfg, name):
    """S and the fixed model as the config states them, from the config (not from the gains):
    gain_scaling 'none' -> ones, 'Lambda' -> controller.Lambda; model 'none' -> zeros."""
    sec = cfg[name]
    Lam = np.asarray(cfg["controller"]["Lambda"])
    S = Lam if sec["gain_scaling"] == "Lambda" else np.ones_like(Lam)
    return S, sec["model"]


@pytest.mark.parametrize("scaling,model", [("none", "nominal"), ("Lambda", "nominal"), ("none", "none")])
def test_ftsmc_law_matches_equations(scaling, model):
    cfg = short_config(**{"run.dtype": "float64", "ftsmc.gain_scaling": scaling, "ftsmc.model": model})
    b, ctrl, g, st, p = _state("ftsmc", cfg)
    S, mdl = _expected_scaling_and_model(cfg, "ftsmc")
    if mdl == "none":
        assert np.all(np.asarray(g.theta_nom) == 0)
    else:  # one significant figure of every true parameter (docs/baselines.md)
        th = np.asarray(b.theta)
        np.testing.assert_allclose(g.theta_nom, [float(f"{v:.0e}") for v in th], rtol=1e-12)
    t = jnp.asarray(0.2)
    q, qd = p.q0 + 0.01, jnp.array([0.3, -0.2])
    tau, _, _ = ctrl.step(g, st, t, q, qd, p.ref)
    q_d, qd_d, qdd_d = references.derivatives(p.ref, t)
    sec = cfg["ftsmc"]
    Ka, Kb, Kc = (np.asarray(sec[k]) for k in ("Ka", "Kb", "Kc"))
    dqr = lambda tt, qq: references.derivatives(p.ref, tt)[1] - Ka * baselines.sig(qq - references.derivatives(p.ref, tt)[0], sec["r"]) - \
        Kb * baselines.sig_smooth(qq - references.derivatives(p.ref, tt)[0], sec["p"], sec["delta"])
    qd_r = dqr(t, q)
    h = 1e-7
    qdd_r = (dqr(t + h, q + h * qd) - dqr(t - h, q - h * qd)) / (2 * h)
    s = qd - qd_r
    Y = b.arm.regressor(q, qd, qd_r, qdd_r)
    fb = Kc * s + sec["k"] * baselines.sig(s, sec["sigma"]) + sec["k"] * jnp.clip(s / sec["delta"], -1, 1)
    np.testing.assert_allclose(tau, Y @ g.theta_nom - S * fb, rtol=1e-6, atol=1e-6)


def test_slotine_li_law_matches_equations():
    cfg = short_config(**{"run.dtype": "float64"})
    b, ctrl, g, st, p = _state("slotine_li", cfg)
    t = jnp.asarray(0.1)
    q, qd = p.q0 + 0.02, jnp.array([0.1, 0.4])
    tau, st2, info = ctrl.step(g, st, t, q, qd, p.ref)
    q_d, qd_d, qdd_d = references.derivatives(p.ref, t)
    e, ed = q - q_d, qd - qd_d
    s = ed + g.Lambda_e * e
    Y = b.arm.regressor(q, qd, qd_d - g.Lambda_e * e, qdd_d - g.Lambda_e * ed)
    theta = jnp.clip(g.theta_hat0 - ctrl.dt * g.learn.Gamma * (Y.T @ s), g.learn.lower, g.learn.upper)
    np.testing.assert_allclose(info.theta_hat, theta, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(tau, Y @ theta - g.KD * g.Lambda * s, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("case", ["case1_regulation", "case2_tracking"])
def test_all_controllers_stable_identical_plant_and_reference(case):
    cfg = short_config(case, horizon=1.5)
    refs = []
    for name in NAMES:
        b, tr, _ = simulate(cfg, name)
        assert np.all(np.isfinite(tr.record.q)) and np.all(np.isfinite(tr.record.tau)), name
        assert int(tr.metrics.nonfinite) == 0, name
        e = np.abs(tr.record.q - tr.record.q_d)
        # every controller regulates joint 1 (its error shrinks by 10x within 1.5 s); the
        # model-based baselines' errors stay within 0.5 rad (FTSMPPC leaves its bounds,
        # docs/baselines.md); the learning controllers that keep the bounds on these cases
        # do so here and end within 5 mrad
        assert e[-1, 0] < 0.1 * e[0, 0], name
        assert e.max() < 0.5, name
        if name in ("nclptc", "gclftc", "composite_learning"):
            assert int(tr.metrics.violations) == 0 and e[-1].max() < 5e-3, name
        refs.append((np.asarray(tr.record.q_d), np.asarray(b.params.plant_params), np.asarray(tr.record.q[0])))
    for r in refs[1:]:
        for a, c in zip(refs[0], r):
            np.testing.assert_array_equal(a, c)


def _fd_qdd_r(fn, t, q, qd, h=1e-7):
    return (fn(t + h, q + h * qd) - fn(t - h, q - h * qd)) / (2 * h)


@pytest.mark.parametrize("scaling", ["none", "Lambda"])
def test_ftsmppc_law_matches_equations(scaling):
    from ncptc_jax.laws.ppf import transform

    cfg = short_config(**{"run.dtype": "float64", "ftsmppc.gain_scaling": scaling})
    b, ctrl, g, st, p = _state("ftsmppc", cfg)
    S, _ = _expected_scaling_and_model(cfg, "ftsmppc")
    t = jnp.asarray(0.15)
    q_d, _, _ = references.derivatives(p.ref, t)
    q, qd = q_d + jnp.array([0.05, -0.01]), jnp.array([0.2, -0.1])
    tau, _, _ = ctrl.step(g, st, t, q, qd, p.ref)

    def qdr(tt, qq):
        q_d, qd_d, _ = references.derivatives(p.ref, tt)
        e = qq - q_d
        tr = transform(g.ppf, st.d_lo, st.d_hi, tt, e)
        return qd_d - tr.alpha * e - (g.K1 * baselines.sig(tr.zeta, g.r) + g.K2 * baselines.sig_smooth(tr.zeta, g.p, g.delta)) / tr.beta

    vr = qdr(t, q)
    sg = qd - vr
    Y = b.arm.regressor(q, qd, vr, _fd_qdd_r(qdr, t, q, qd))
    fb = g.K0 * sg + g.k * baselines.sig(sg, g.sigma) + g.k * jnp.clip(sg / g.delta, -1, 1)
    np.testing.assert_allclose(tau, Y @ g.theta_nom - S * fb, rtol=1e-6, atol=1e-6)


def test_gclftc_and_composite_learning_updates_match_equations():
    cfg = short_config(**{"run.dtype": "float64"})
    for name in ("gclftc", "composite_learning"):
        b, ctrl, g, st, p = _state(name, cfg)
        # give the excitation state a known, informative pair
        rng = np.random.default_rng(0)
        A = rng.normal(size=(7, 7))
        Theta = jnp.asarray(A @ A.T * 1e-2)
        exc = st.exc._replace(Theta_bar=Theta, N_bar=Theta @ jnp.asarray(b.theta))
        st = st._replace(exc=exc, theta_hat=jnp.asarray(b.theta) * 0.5)
        t = jnp.asarray(0.5)  # after T_e: the frozen pair is kept
        q, qd = p.q0 + 0.01, jnp.array([0.1, 0.2])
        tau, st2, info = ctrl.step(g, st, t, q, qd, p.ref)
        assert np.all(np.isfinite(np.asarray(tau)))
        # the update moves theta_hat towards theta along the excited directions
        e_before = np.linalg.norm(np.asarray(st.theta_hat) - b.theta)
        e_after = np.linalg.norm(np.asarray(info.theta_hat) - b.theta)
        assert e_after < 0.5 * e_before, name
        # and equals the proximal step written out: linear (composite) or quadratic (GCLFTC) data term
        G = g.learn.Gamma
        q_d, qd_d, qdd_d = references.derivatives(p.ref, t)
        if name == "composite_learning":
            e, ed = q - q_d, qd - qd_d
            s = ed + g.Lambda_e * e
            Y = b.arm.regressor(q, qd, qd_d - g.Lambda_e * e, qdd_d - g.Lambda_e * ed)
            bvec = st.theta_hat - ctrl.dt * G * (Y.T @ s)
            Mx = np.eye(7) + ctrl.dt * float(g.kappa) * np.asarray(G[:, None] * Theta)
            direct = np.linalg.solve(Mx, np.asarray(bvec + ctrl.dt * float(g.kappa) * G * (Theta @ jnp.asarray(b.theta))))
            np.testing.assert_allclose(info.theta_hat, np.clip(direct, g.learn.lower, g.learn.upper), rtol=1e-5, atol=1e-8)


def test_gclftc_law_matches_equations():
    """GCLFTC's step written out from the config: the fixed-time reaching law
    k0 s + k1 sig^alpha_delta(s) + k2 sig^beta(s) times Lambda, and the proximal data step
    at rate c_eps (k1 V^((alpha-1)/2) + k2 V^((beta-1)/2)) on an informative frozen pair,
    solved directly."""
    cfg = short_config(**{"run.dtype": "float64", "gclftc.eps_gain": 50.0})
    b, ctrl, g, st, p = _state("gclftc", cfg)
    sec = cfg["gclftc"]
    rng = np.random.default_rng(1)
    A = rng.normal(size=(7, 7))
    Theta = A @ A.T * 1e-2
    exc = st.exc._replace(Theta_bar=jnp.asarray(Theta), N_bar=jnp.asarray(Theta @ b.theta))
    th0 = np.asarray(b.theta) * 0.7
    st = st._replace(exc=exc, theta_hat=jnp.asarray(th0))
    t = jnp.asarray(0.5)  # after T_e: the frozen pair is kept
    q, qd = p.q0 + 0.01, jnp.array([0.1, 0.2])
    tau, _, info = ctrl.step(g, st, t, q, qd, p.ref)
    q_d, qd_d, _ = references.derivatives(p.ref, t)
    Ka, Kb = np.asarray(sec["Ka"]), np.asarray(sec["Kb"])
    dqr = lambda tt, qq: references.derivatives(p.ref, tt)[1] - Ka * baselines.sig(qq - references.derivatives(p.ref, tt)[0], sec["r"]) - \
        Kb * baselines.sig_smooth(qq - references.derivatives(p.ref, tt)[0], sec["p"], sec["delta"])
    h = 1e-7
    qd_r = dqr(t, q)
    qdd_r = (dqr(t + h, q + h * qd) - dqr(t - h, q - h * qd)) / (2 * h)
    s = np.asarray(qd - qd_r)
    Y = np.asarray(b.arm.regressor(q, qd, qd_r, qdd_r))
    G = np.asarray(g.learn.Gamma)
    eps = Theta @ (np.asarray(b.theta) - th0)
    V = 0.5 * np.sum(eps**2 / G)
    k1, k2, al, be = sec["k1"], sec["k2"], sec["alpha"], sec["beta"]
    rate = k1 * V ** ((al - 1) / 2) + k2 * V ** ((be - 1) / 2)
    c = ctrl.dt * 50.0 * rate
    # proximal step of theta' = Gamma [c Theta^T Gamma eps - Y^T s]: (I + c G Theta G Theta) theta = b + c G Theta G N
    bvec = th0 - ctrl.dt * G * (Y.T @ s)
    GT = G[:, None] * Theta
    Mx = np.eye(7) + c * GT @ GT
    direct = np.linalg.solve(Mx, bvec + c * GT @ (G * (Theta @ np.asarray(b.theta))))
    theta = np.clip(direct, np.asarray(g.learn.lower), np.asarray(g.learn.upper))
    np.testing.assert_allclose(info.theta_hat, theta, rtol=1e-6, atol=1e-9)
    k0 = np.asarray(g.k0)  # the damping floor min(k0, k0_dt_max / dt) (controllers.base.damping_floor)
    np.testing.assert_allclose(k0, np.minimum(sec["k0"], sec["k0_dt_max"] / ctrl.dt))
    fb = k0 * s + k1 * np.asarray(baselines.sig_smooth(jnp.asarray(s), al, sec["delta"])) + k2 * np.abs(s) ** be * np.sign(s)
    Lam = np.asarray(cfg["controller"]["Lambda"])
    np.testing.assert_allclose(tau, Y @ theta - Lam * fb, rtol=1e-6, atol=1e-9)
