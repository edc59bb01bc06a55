"""The NCLPTC control law (paper eq. 35, corrected as in docs/method.md §6).

tau = Y theta_hat - (kappa(s) + k0) Lambda sigma - K_r sat(sigma / delta_r),   then clip to tau_max,

kappa_i(s) = pi/(2 eta Tc) (V_i^{-eta/2} + V_i^{eta/2}),  V_i = s_i^2 / (2 Gamma_s_i)   (per joint).

Departures from the printed law, each a named gain (0 / inf recovers the paper):
  * the feedback acts on sigma = qd - qd_r with a known diagonal inertia Lambda (joint
    space, the paper's gamma1 M s = H sigma), not on s (docs/method.md §12.1);
  * kappa is capped at kappa_cap / dt (sampled-data stability, docs/method.md §12.3);
  * k0 >= 0 is a constant damping floor added to kappa (docs/method.md §12.4);
  * the robust term's boundary layer is in sigma, not s (docs/method.md §12.5).
"""
from __future__ import annotations

import math

import jax.numpy as jnp

from ncptc_jax.laws._numerics import floored_pow, sat


def predefined_time_gain(V, Tc, eta, floor):
    """pi/(2 eta Tc) (V^{-eta/2} + V^{eta/2}) with V floored at `floor` inside the powers."""
    return math.pi / (2.0 * eta * Tc) * (floored_pow(V, -eta / 2.0, floor) + floored_pow(V, eta / 2.0, floor))


def kappa(s, Gamma_s, Tc, eta, floor=1e-12):
    """Per-joint predefined-time gain kappa_i(s), (n,)."""
    V = 0.5 * s**2 / Gamma_s
    return predefined_time_gain(V, Tc, eta, floor)


def nclptc_torque(Y, theta_hat, sigma, s, Gamma_s, Tc, eta, Lambda, k0, K_r, delta_r, kappa_cap, tau_max, dt):
    """Torque of the corrected eq. (35). Shapes: Y (n, m), theta_hat (m,), the rest (n,) or scalars.

    Returns (tau (n,), kappa_eff (n,)).
    """
    kap = jnp.minimum(kappa(s, Gamma_s, Tc, eta), kappa_cap / dt) + k0
    tau = Y @ theta_hat - kap * Lambda * sigma - K_r * sat(sigma / delta_r)
    return jnp.clip(tau, -tau_max, tau_max), kap
