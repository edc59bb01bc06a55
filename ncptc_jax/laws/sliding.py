"""The nonsingular predefined-time sliding variable NFPTSM (paper eq. 28, docs/method.md §5).

phi(zeta) = (omega k / T_s) |zeta|^{p(zeta)} sw(zeta / delta),  p = lam zeta^2 / (1 + mu zeta^2),
with sw = sat or tanh in place of sgn (Remark 7). In joint space
qd_r = qd_d - alpha e - phi(zeta) / beta,  sigma = qd - qd_r,  s = beta * sigma,
and qdd_r = d/dt qd_r(t, q) along the motion, by one jax.jvp with tangent (1, qd): no
measured acceleration is needed.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ncptc_jax.laws import ppf as _ppf
from ncptc_jax.laws import references
from ncptc_jax.laws._numerics import safe_pow_abs, switch_fn


class NFPTSMGains(NamedTuple):
    """Gains of eq. (28), each (n,): k > 0, lam > 0, mu > 0 with iota = lam/(1+mu) > 1,
    omega >= omega_bound(k, lam, mu), Ts > 0 [s], delta > 0 (boundary layer in zeta)."""

    k: jax.Array
    lam: jax.Array
    mu: jax.Array
    omega: jax.Array
    Ts: jax.Array
    delta: jax.Array


def iota(lam, mu):
    """iota = lam / (1 + mu); must exceed 1."""
    return lam / (1.0 + mu)


def omega_bound(k, lam, mu):
    """Smallest omega for T_s-convergence on s = 0 (Remark 6, typos corrected, docs/method.md §5):
    omega >= 1/(k (iota - 1)) + e^{lam/(2e)} / k."""
    return 1.0 / (k * (iota(lam, mu) - 1.0)) + jnp.exp(lam / (2.0 * math.e)) / k


def exponent(g: NFPTSMGains, zeta):
    """p(zeta) = lam zeta^2 / (1 + mu zeta^2)."""
    z2 = zeta**2
    return g.lam * z2 / (1.0 + g.mu * z2)


def phi(g: NFPTSMGains, zeta, switch: str = "sat", width: float = 0.5):
    """phi(zeta), (n,). Finite values and gradients at zeta = 0 (double-where power).
    switch, width: the static stand-in for sgn (_numerics.switch_fn)."""
    mag = safe_pow_abs(zeta, exponent(g, zeta))
    return g.omega * g.k / g.Ts * mag * switch_fn(switch, width)(zeta / g.delta)


class Sliding(NamedTuple):
    """Sliding quantities at one instant, each (n,) except `tr`."""

    qd_r: jax.Array
    qdd_r: jax.Array
    sigma: jax.Array
    s: jax.Array
    e: jax.Array
    tr: _ppf.Transformed


def reference_velocity(p: _ppf.PPFParams, g: NFPTSMGains, d_lo, d_hi, ref, t, q, switch="sat", width=0.5):
    """qd_r(t, q) = qd_d - alpha e - phi(zeta)/beta, (n,); returns (qd_r, Transformed)."""
    q_d, qd_d, _ = references.derivatives(ref, t)
    e = q - q_d
    tr = _ppf.transform(p, d_lo, d_hi, t, e)
    qd_r = qd_d - tr.alpha * e - phi(g, tr.zeta, switch, width) / tr.beta
    return qd_r, (tr, e)


def sliding(p: _ppf.PPFParams, g: NFPTSMGains, d_lo, d_hi, ref, t, q, qd, switch="sat", width=0.5) -> Sliding:
    """All sliding quantities at (t, q, qd); qdd_r by one forward-mode jvp."""

    def f(tt, qq):
        return reference_velocity(p, g, d_lo, d_hi, ref, tt, qq, switch, width)

    t = jnp.asarray(t, dtype=q.dtype)
    qd_r, qdd_r, (tr, e) = jax.jvp(f, (t, q), (jnp.ones_like(t), qd), has_aux=True)
    sigma = qd - qd_r
    return Sliding(qd_r, qdd_r, sigma, tr.beta * sigma, e, tr)


def zeta_dot(tr: _ppf.Transformed, e, ed):
    """zeta_dot = beta (e_dot + alpha e), eq. (12)."""
    return tr.beta * (ed + tr.alpha * e)
