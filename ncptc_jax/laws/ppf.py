"""Prescribed performance: the predefined-time PPF (paper eq. 3) and the asymmetric
error transform (eqs. 6-13, with the bounds of eq. 9 corrected as in docs/method.md §3).

All functions are pure, jittable and act per joint on (n,) arrays.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class PPFParams(NamedTuple):
    """Parameters of the performance function, each (n,) (traced leaves).

    chi0: chi(0) > chi_inf;  chi_inf: steady band > 0;  l: rate > 1;  T: settling time > 0;
    vartheta: overshoot fraction in (0, 1) (eq. 9);  t0: the time origin of the function
    (0: the paper's; the recovery policy `reinit` restarts it, see `reinit_outside`).
    """

    chi0: jax.Array
    chi_inf: jax.Array
    l: jax.Array
    T: jax.Array
    vartheta: jax.Array
    t0: jax.Array = 0.0


def chi(p: PPFParams, t):
    """PPF chi(t) and its derivative, eq. (3), in the time t - p.t0 since the function's
    origin. t: scalar. Returns (chi, chi_dot), each (n,).

    Evaluated in log space: exp(varpi) and (T - t)**-2 are combined inside one exp, so no
    inf*0 appears near t = T; for t >= T, chi = chi_inf and chi_dot = 0 exactly.
    """
    t = jnp.asarray(t, dtype=p.T.dtype) - p.t0  # time since the function's origin
    before = t < p.T
    gap = jnp.where(before, p.T - t, 1.0)  # double-where: never divide by 0
    varpi = -p.l * p.T * t / gap
    amp = p.chi0 - p.chi_inf
    e = jnp.where(before, jnp.exp(varpi), 0.0)
    c = amp * e + p.chi_inf
    # chi_dot = -amp * l T^2 / (T-t)^2 * exp(varpi), in log space
    log_rate = jnp.log(p.l * p.T**2) - 2.0 * jnp.log(gap) + varpi
    cd = jnp.where(before, -amp * jnp.exp(jnp.minimum(log_rate, 80.0)), 0.0)
    return c, cd


def bounds_from_initial_error(p: PPFParams, e0):
    """Corrected eq. (9): e0 >= 0 -> (d_lo, d_hi) = (-vartheta, 1); e0 < 0 -> (-1, vartheta).

    e0: (n,). Returns (d_lo, d_hi), each (n,).
    """
    pos = e0 >= 0
    d_lo = jnp.where(pos, -p.vartheta, -1.0)
    d_hi = jnp.where(pos, 1.0, p.vartheta)
    return d_lo, d_hi


def psi(rho, d_lo, d_hi):
    """Transform zeta = psi(rho) = ln( d_hi (rho - d_lo) / (-d_lo (d_hi - rho)) ), eq. (6)/(11).

    Defined on the open interval (d_lo, d_hi); psi(0) = 0. Callers clamp rho first.
    """
    return jnp.log(d_hi * (rho - d_lo)) - jnp.log(-d_lo * (d_hi - rho))


def psi_inv(z, d_lo, d_hi):
    """Inverse transform rho = d_lo d_hi (e^z - 1) / (d_lo e^z - d_hi), eq. (7).

    Written with tanh-like forms so it stays finite for any real z: for z > 0 divide
    numerator and denominator by e^z.
    """
    pos = z > 0
    zn = jnp.where(pos, -z, z)  # <= 0, exp(zn) in (0, 1]
    ez = jnp.exp(zn)
    # z <= 0:  d_lo d_hi (e^z - 1) / (d_lo e^z - d_hi)
    neg_branch = d_lo * d_hi * (ez - 1.0) / (d_lo * ez - d_hi)
    # z > 0 :  d_lo d_hi (1 - e^-z) / (d_lo - d_hi e^-z)
    pos_branch = d_lo * d_hi * (1.0 - ez) / (d_lo - d_hi * ez)
    return jnp.where(pos, pos_branch, neg_branch)


def psi_prime(rho, d_lo, d_hi):
    """d psi / d rho = 1/(rho - d_lo) + 1/(d_hi - rho) > 0 (the v(rho) of eq. 13)."""
    return 1.0 / (rho - d_lo) + 1.0 / (d_hi - rho)


class Transformed(NamedTuple):
    """Result of :func:`transform`, each (n,)."""

    zeta: jax.Array  # psi(rho)
    alpha: jax.Array  # -chi_dot / chi >= 0
    beta: jax.Array  # psi'(rho) / chi > 0
    rho: jax.Array  # e / chi (unclamped)
    margin: jax.Array  # min(rho - d_lo, d_hi - rho): distance to the nearer bound over chi
    chi: jax.Array
    inside: jax.Array  # bool: d_lo < rho < d_hi and finite


def transform(p: PPFParams, d_lo, d_hi, t, e, clamp_frac=1e-6):
    """Error transform of eqs. (10)-(13) at time t for error e (n,).

    rho is clamped to [d_lo + c, d_hi - c] with c = clamp_frac (d_hi - d_lo) before the
    logs, so the arithmetic is always finite; the true margin and an `inside` flag are
    returned so that violations are reported, never hidden (docs/method.md §4). NaN errors count as
    outside.
    """
    c, cd = chi(p, t)
    rho = e / c
    width = d_hi - d_lo
    lo = d_lo + clamp_frac * width
    hi = d_hi - clamp_frac * width
    finite = jnp.isfinite(rho)
    rho_c = jnp.clip(jnp.where(finite, rho, 0.0), lo, hi)
    zeta = psi(rho_c, d_lo, d_hi)
    beta = psi_prime(rho_c, d_lo, d_hi) / c
    alpha = -cd / c
    margin = jnp.where(finite, jnp.minimum(rho - d_lo, d_hi - rho), -jnp.inf)
    inside = finite & (rho > d_lo) & (rho < d_hi)
    return Transformed(zeta, alpha, beta, rho, margin, c, inside)


# ----------------------------------------------------------------------------- recovery
RECOVERY = ("reinit", "none")


def reinit_outside(p: PPFParams, d_lo, d_hi, t, e, fraction, guard=1e-3):
    """The recovery policy 'reinit' (docs/method.md §12.21): a joint whose error has left its
    bounds (or come within guard x (d_hi - d_lo) of them, where the clamped transform leaves
    almost no position feedback) gets a new performance function from the current time:

        t0 <- t,   chi0 <- max(|e| / (fraction * side), chi_inf),   side = d_hi if e >= 0 else -d_lo,

    so the error starts at `fraction` of the new bound on its side; the bounds' orientation
    (d_lo, d_hi) and chi_inf, l, T are kept, so after the predefined time T the new function
    is the configured steady band again. p: PPFParams in use (its chi0, t0 per joint);
    t: scalar; e: (n,). Returns (PPFParams with the new chi0, t0; reset (n,) bool). A
    non-finite error never resets (the non-finite guards handle it)."""
    c, _ = chi(p, t)
    rho = e / c
    width = d_hi - d_lo
    inside = (rho > d_lo + guard * width) & (rho < d_hi - guard * width)
    finite = jnp.isfinite(e)
    reset = finite & ~inside
    side = jnp.where(e >= 0, d_hi, -d_lo)
    chi0 = jnp.maximum(jnp.abs(jnp.where(finite, e, 0.0)) / (fraction * side), p.chi_inf)
    t = jnp.asarray(t, p.chi0.dtype)
    return p._replace(chi0=jnp.where(reset, chi0, p.chi0), t0=jnp.where(reset, t, p.t0 + jnp.zeros_like(p.chi0))), reset
