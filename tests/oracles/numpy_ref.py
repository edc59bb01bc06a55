"""A straightforward NumPy implementation of the same 2-link NCLPTC closed loop, one
environment at a time: what a user would write without JAX. The derivatives that the
library takes by jax.jvp (q_dd_r, the reference's derivatives, H_dot qd) are central
finite differences here. It reproduces the library's trajectory
(tests/test_numpy_reference.py: the test oracle) and is the speed baseline of
benchmarks/numpy_baseline.py. It lives in the checkout (tests/oracles/), not in the
installed package: tests import it as `from oracles import numpy_ref` (pytest puts tests/
on sys.path, as for `helpers`), the benchmark script puts tests/ on sys.path itself."""
from __future__ import annotations

import math

import numpy as np



def chi(p, t):
    c0, ci, l, T = p["chi0"], p["chi_inf"], p["l"], p["T"]
    if t >= T[0]:
        return ci.copy(), np.zeros_like(ci)
    e = np.exp(-l * T * t / (T - t))
    return (c0 - ci) * e + ci, -(c0 - ci) * l * T**2 / (T - t) ** 2 * e


def step_ref(ref, t):
    tau = t - ref["times"]
    h = np.where(tau > 0, 1 - (1 + ref["wn"] * np.maximum(tau, 0)) * np.exp(-ref["wn"] * np.maximum(tau, 0)), 0)
    return ref["levels"][0] + h @ np.diff(ref["levels"], axis=0)


def ref_derivs(ref, t, h=1e-5):
    q = step_ref(ref, t)
    qp, qm = step_ref(ref, t + h), step_ref(ref, t - h)
    return q, (qp - qm) / (2 * h), (qp - 2 * q + qm) / h**2


def qd_r(g, t, q, ref):
    q_d, qd_d, _ = ref_derivs(ref, t)
    e = q - q_d
    c, cd = chi(g["ppf"], t)
    rho = e / c
    lo, hi = g["d_lo"], g["d_hi"]
    w = hi - lo
    rho = np.clip(rho, lo + 1e-6 * w, hi - 1e-6 * w)
    zeta = np.log(hi * (rho - lo)) - np.log(-lo * (hi - rho))
    beta = (1 / (rho - lo) + 1 / (hi - rho)) / c
    alpha = -cd / c
    p = g["lam"] * zeta**2 / (1 + g["mu"] * zeta**2)
    mag = np.where(np.abs(zeta) > 1e-30, np.exp(p * np.log(np.maximum(np.abs(zeta), 1e-300))), 1.0)
    phi = g["omega"] * g["k"] / g["Ts"] * mag * np.clip(zeta / g["delta"], -1, 1)
    return qd_d - alpha * e - phi / beta, beta


def run(g, theta, q0, qd0, ref, dt, steps):
    """Returns dict of arrays t, q, tau, theta_hat (each per step)."""
    n, m = 2, 7
    lg = g["learn"]
    q, qd = q0.copy(), qd0.copy()
    th = g["theta_hat0"].copy()
    Y1, _ = split(q, qd)
    Y1f, Y2f, tauf = Y1.copy(), np.zeros((n, m)), np.zeros(n)
    Y1p, Y2p, taup, started = Y1.copy(), split(q, qd)[1], np.zeros(n), False
    K, B = g["blocks"], g["block_steps"]
    bT, bN, idx, cnt = np.zeros((K, m, m)), np.zeros((K, m)), 0, 0
    Tb, Nb = np.zeros((m, m)), np.zeros(m)
    out = {"q": [], "tau": [], "theta_hat": []}
    t = 0.0
    for k in range(steps):
        h = 1e-6
        vr, beta = qd_r(g, t, q, ref)
        vp, _ = qd_r(g, t + h, q + h * qd, ref)
        vm, _ = qd_r(g, t - h, q - h * qd, ref)
        qdd_r = (vp - vm) / (2 * h)
        sigma = qd - vr
        s = beta * sigma
        Y = regressor(q, qd, vr, qdd_r)
        Y1, Y2 = split(q, qd)
        a = lg["a"]
        if started:
            hh = a * dt
            c0 = -math.expm1(-hh)
            c1 = 1 - c0 / hh
            Y1f = Y1f + c0 * (Y1p - Y1f) + c1 * (Y1 - Y1p)
            Y2f = Y2f + c0 * (Y2p - Y2f) + c1 * (Y2 - Y2p)
            tauf = tauf + c0 * (taup - tauf)
        Y1p, Y2p = Y1, Y2
        Wf = a * (Y1 - Y1f) + Y2f
        bT[idx] += dt * Wf.T @ Wf
        bN[idx] += dt * Wf.T @ tauf
        cnt += 1
        if cnt >= B:
            idx = (idx + 1) % K
            bT[idx] = 0
            bN[idx] = 0
            cnt = 0
        if t < lg["T_e"]:
            Tb, Nb = bT.sum(0), bN.sum(0)
        # composite learning law, implicit (proximal) step
        G = lg["Gamma"]
        eps = Nb - Tb @ th
        V = max(0.5 * np.sum(eps**2 / G), lg["v_floor"])
        kap = lg["eps_gain"] * math.pi / (2 * lg["eta"] * lg["Tc"]) * (V ** (-lg["eta"] / 2) + V ** (lg["eta"] / 2))
        rg = np.sqrt(G)
        S = rg[:, None] * (0.5 * (Tb + Tb.T)) * rg[None, :]
        ev, U = np.linalg.eigh(S)
        cc = dt * kap
        w = 1 / (1 + cc * ev**2)
        z = U.T @ (th / rg - dt * rg * (Y.T @ sigma))
        nz = U.T @ (rg * Nb)
        th = np.clip(rg * (U @ (w * z + cc * ev * w * nz)), lg["lower"], lg["upper"])
        # control law
        Vs = np.maximum(0.5 * s**2 / g["Gamma_s"], 1e-12)
        kp = math.pi / (2 * g["eta"] * g["Tc"]) * (Vs ** (-g["eta"] / 2) + Vs ** (g["eta"] / 2))
        kp = np.minimum(kp, g["kappa_cap"] / dt) + g["k0"]
        tau = Y @ th - kp * g["Lambda"] * sigma
        taup, started = tau, True
        out["q"].append(q.copy())
        out["tau"].append(tau.copy())
        out["theta_hat"].append(th.copy())
        q, qd = rk4(theta, q, qd, tau, dt)
        t += dt
    return {k: np.asarray(v) for k, v in out.items()}


def regressor(q, qd, v, a):
    """The 2-link Y(q, qd, v, a) (docs/method.md §1), plain NumPy."""
    c2, s2 = math.cos(q[1]), math.sin(q[1])
    c1, c12 = math.cos(q[0]), math.cos(q[0] + q[1])
    return np.array([
        [a[0], 2 * c2 * a[0] + c2 * a[1] - s2 * qd[1] * v[0] - s2 * (qd[0] + qd[1]) * v[1], a[1], c1, c12, qd[0], 0.0],
        [0.0, c2 * a[0] + s2 * qd[0] * v[0], a[0] + a[1], 0.0, c12, 0.0, qd[1]],
    ])


def split(q, qd, h=1e-6):
    """Y1 (H qd) and Y2 (-C^T qd + F qd + g) with H_dot qd by a central difference."""
    z = np.zeros(2)
    y1 = lambda qq: regressor(qq, z, z, qd) - regressor(qq, z, z, z)
    return y1(q), regressor(q, qd, qd, z) - (y1(q + h * qd) - y1(q - h * qd)) / (2 * h)


def dyn(theta, q, qd, tau):
    c2, s2 = math.cos(q[1]), math.sin(q[1])
    H = np.array([[theta[0] + 2 * theta[1] * c2, theta[2] + theta[1] * c2], [theta[2] + theta[1] * c2, theta[2]]])
    hh = theta[1] * s2
    C = np.array([[-hh * qd[1], -hh * (qd[0] + qd[1])], [hh * qd[0], 0.0]])
    c12 = math.cos(q[0] + q[1])
    g = np.array([theta[3] * math.cos(q[0]) + theta[4] * c12, theta[4] * c12])
    return np.linalg.solve(H, tau - C @ qd - theta[5:7] * qd - g)


def rk4(theta, q, qd, tau, dt):
    k1q, k1v = qd, dyn(theta, q, qd, tau)
    k2q, k2v = qd + 0.5 * dt * k1v, dyn(theta, q + 0.5 * dt * k1q, qd + 0.5 * dt * k1v, tau)
    k3q, k3v = qd + 0.5 * dt * k2v, dyn(theta, q + 0.5 * dt * k2q, qd + 0.5 * dt * k2v, tau)
    k4q, k4v = qd + dt * k3v, dyn(theta, q + dt * k3q, qd + dt * k3v, tau)
    return q + dt / 6 * (k1q + 2 * k2q + 2 * k3q + k4q), qd + dt / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)


def gains_from_built(b):
    """The numpy dict of gains from a Built NCLPTC case (float64)."""
    import jax.numpy as jnp

    from ncptc_jax.laws import ppf
    from ncptc_jax.laws import references

    p = b.params
    g = p.gains
    f = lambda x: np.asarray(x, dtype=np.float64)
    q_d0 = references.derivatives(p.ref, jnp.asarray(0.0, p.q0.dtype))[0]
    d_lo, d_hi = ppf.bounds_from_initial_error(g.ppf, p.q0 - q_d0)
    lg = g.learn
    return dict(
        ppf={k: f(getattr(g.ppf, k)) for k in ("chi0", "chi_inf", "l", "T", "vartheta")},
        d_lo=f(d_lo), d_hi=f(d_hi), k=f(g.smc.k), lam=f(g.smc.lam), mu=f(g.smc.mu), omega=f(g.smc.omega),
        Ts=f(g.smc.Ts), delta=f(g.smc.delta), Tc=float(g.Tc), eta=float(g.eta), Gamma_s=f(g.Gamma_s),
        Lambda=f(g.Lambda), k0=f(g.k0), kappa_cap=float(g.kappa_cap), theta_hat0=f(g.theta_hat0),
        blocks=b.scenario.controller.blocks, block_steps=b.scenario.controller.block_steps,
        learn=dict(a=float(lg.a), T_e=float(lg.T_e), Gamma=f(lg.Gamma), eps_gain=float(lg.eps_gain), eta=float(g.eta),
                   Tc=float(g.Tc), v_floor=float(lg.v_floor), lower=f(lg.lower), upper=f(lg.upper)),
    ), dict(times=f(p.ref.times), levels=f(p.ref.levels), wn=float(p.ref.wn))
