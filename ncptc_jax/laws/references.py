"""Desired trajectories q_d(t), as pytrees with a `position(t)` method.

Velocities and accelerations come from `jax.jvp` of the position (see
:func:`derivatives`), so every reference is exact to machine precision and differentiable
in its own parameters (which are traced leaves: vmap over references works).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class StepReference(NamedTuple):
    """Case 1 (paper eq. 49): step commands q_c through the critically damped filter
    q_dd = -wn^2 q_d - 2 wn q_dd + wn^2 q_c (wn = 6 gives the paper's 36 and 12).

    times: (K,) step instants (> 0);  levels: (K+1, n) command levels, levels[0] at t = 0
    (q_d(0) = levels[0], q_d'(0) = 0);  wn: scalar natural frequency [rad/s].
    The filter's step response is written in closed form, so q_d is a pure function of t.
    """

    times: jax.Array
    levels: jax.Array
    wn: jax.Array

    def position(self, t):
        tau = t - self.times  # (K,)
        after = tau > 0
        tau_s = jnp.where(after, tau, 0.0)  # double-where: exp never overflows
        h = jnp.where(after, 1.0 - (1.0 + self.wn * tau_s) * jnp.exp(-self.wn * tau_s), 0.0)
        jumps = self.levels[1:] - self.levels[:-1]  # (K, n)
        return self.levels[0] + h @ jumps


class CircleReference(NamedTuple):
    """Case 2 (paper eq. 50, corrected): a Cartesian circle x_d(t) mapped to joint space by
    the exact 2-link inverse kinematics (docs/method.md §2).

    center: (2,) [m];  radius: scalar [m];  omega: scalar [rad/s];  phase: scalar [rad];
    l1, l2: link lengths [m];  elbow: +1 or -1 (sign of q2).
    Angles are measured from the horizontal (the plant's convention).
    """

    center: jax.Array
    radius: jax.Array
    omega: jax.Array
    phase: jax.Array
    l1: jax.Array
    l2: jax.Array
    elbow: jax.Array

    def cartesian(self, t):
        a = self.omega * t + self.phase
        return self.center + self.radius * jnp.stack([jnp.cos(a), jnp.sin(a)])

    def position(self, t):
        x = self.cartesian(t)
        return two_link_ik(x, self.l1, self.l2, self.elbow)


class SinesReference(NamedTuple):
    """Joint-space multisine: q_d = offset + sum_j amp[:, j] sin(freq[j] t + phase[:, j]).

    offset: (n,);  amp: (n, K);  freq: (K,) [rad/s];  phase: (n, K).
    Used for the n-link arms (rich enough to excite the base parameters).
    """

    offset: jax.Array
    amp: jax.Array
    freq: jax.Array
    phase: jax.Array

    def position(self, t):
        return self.offset + jnp.sum(self.amp * jnp.sin(self.freq * t + self.phase), axis=-1)


class FourierReference(NamedTuple):
    """Finite Fourier series per joint, the excitation trajectory of robot identification
    (Swevers, Ganseman, Tukel, De Schutter & Van Brussel, IEEE Trans. Robot. Autom. 13(5),
    1997):

      q_i(t) = offset_i + sum_{l=1}^{L} [a_il sin(l w t) - b_il cos(l w t)] / (l w),

    so qd_i = sum_l a_il cos(l w t) + b_il sin(l w t): a and b are velocity amplitudes
    [rad/s], the trajectory is periodic with period 2 pi / w, and scaling (a, b) scales the
    excursion, velocity and acceleration together (ncptc_jax/tune/excite.py uses this to keep
    limits exactly).

    offset: (n,) [rad];  a, b: (n, L) [rad/s];  w: scalar base frequency [rad/s].
    """

    offset: jax.Array
    a: jax.Array
    b: jax.Array
    w: jax.Array

    def position(self, t):
        lw = self.w * jnp.arange(1, self.a.shape[-1] + 1, dtype=self.a.dtype)  # (L,)
        return self.offset + jnp.sum((self.a * jnp.sin(lw * t) - self.b * jnp.cos(lw * t)) / lw, axis=-1)


def two_link_ik(x, l1, l2, elbow=1.0):
    """Inverse kinematics of a planar 2-link arm: x (2,) -> q (2,).

    c2 = (|x|^2 - l1^2 - l2^2) / (2 l1 l2); q2 = elbow * atan2(sqrt(1 - c2^2), c2);
    q1 = atan2(x2, x1) - atan2(l2 sin q2, l1 + l2 cos q2). For l1 = l2 = 0.5 this is the
    paper's eq. (50) with its 'arctan' read as the correct atan2/arccos.

    c2 is clamped to [-1 + margin, 1 - margin] so that a target on or beyond the workspace
    boundary (|x| >= l1 + l2, or the folded arm at |x| = |l1 - l2|) gives a finite angle and
    a finite derivative (d sqrt(1 - c2^2) / d c2 is infinite at |c2| = 1). margin =
    max(1e-9, 4 eps) of c2's dtype: 1e-9 in float64 (as before); in float32, where
    1 - 1e-9 rounds to 1 and would clamp nothing, 4 eps = 4.8e-7, i.e. |sin q2| >= 1e-3.
    """
    r2 = jnp.sum(x**2)
    c2 = (r2 - l1**2 - l2**2) / (2.0 * l1 * l2)
    margin = max(1e-9, 4.0 * float(jnp.finfo(c2.dtype).eps))  # dtype is static: a Python float
    c2 = jnp.clip(c2, -1.0 + margin, 1.0 - margin)
    s2 = elbow * jnp.sqrt(1.0 - c2**2)
    q2 = jnp.arctan2(s2, c2)
    q1 = jnp.arctan2(x[1], x[0]) - jnp.arctan2(l2 * s2, l1 + l2 * c2)
    return jnp.stack([q1, q2])


def two_link_fk(q, l1, l2):
    """Forward kinematics of the planar 2-link arm: q (2,) -> tip position (2,)."""
    return jnp.stack([
        l1 * jnp.cos(q[0]) + l2 * jnp.cos(q[0] + q[1]),
        l1 * jnp.sin(q[0]) + l2 * jnp.sin(q[0] + q[1]),
    ])


def derivatives(ref, t):
    """(q_d, qd_d, qdd_d) at scalar t, each (n,), by nested jax.jvp of ref.position."""
    t = jnp.asarray(t)

    def vel(tt):
        return jax.jvp(ref.position, (tt,), (jnp.ones_like(tt),))

    (q, qd), (_, qdd) = jax.jvp(vel, (t,), (jnp.ones_like(t),))
    return q, qd, qdd
