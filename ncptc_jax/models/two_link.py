"""The paper's 2-link arm in a vertical plane, in closed form (docs/method.md §1, paper eqs. 1-2).

theta = [th1..th7]: th1 = m1 lc1^2 + I1 + m2 (l1^2 + lc2^2) + I2, th2 = m2 l1 lc2,
th3 = m2 lc2^2 + I2, th4 = (m1 lc1 + m2 l1) g, th5 = m2 lc2 g, th6 = f1, th7 = f2.
Angles from the horizontal; I1, I2 are the links' inertias about their centres of mass.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

PARAM_NAMES = ("I_arm", "m2_l1_lc2", "I_link2", "g_link12", "g_link2", "f1", "f2")


class TwoLinkPhysical(NamedTuple):
    """Physical link parameters (SI units)."""

    m1: float
    m2: float
    l1: float
    l2: float
    lc1: float
    lc2: float
    I1: float
    I2: float
    f1: float
    f2: float
    g: float = 9.81


def theta_from_physical(p: TwoLinkPhysical):
    """Physical parameters -> theta (7,), numpy float64."""
    return np.array([
        p.m1 * p.lc1**2 + p.I1 + p.m2 * (p.l1**2 + p.lc2**2) + p.I2,
        p.m2 * p.l1 * p.lc2,
        p.m2 * p.lc2**2 + p.I2,
        (p.m1 * p.lc1 + p.m2 * p.l1) * p.g,
        p.m2 * p.lc2 * p.g,
        p.f1,
        p.f2,
    ], dtype=np.float64)


def mass_matrix(theta, q):
    """H(q), (2, 2)."""
    c2 = jnp.cos(q[1])
    h12 = theta[2] + theta[1] * c2
    return jnp.array([[theta[0] + 2.0 * theta[1] * c2, h12], [h12, theta[2]]])


def coriolis_matrix(theta, q, qd):
    """C(q, qd), (2, 2), with H_dot - 2C skew."""
    h = theta[1] * jnp.sin(q[1])
    return jnp.array([[-h * qd[1], -h * (qd[0] + qd[1])], [h * qd[0], 0.0 * h]])


def gravity(theta, q):
    """g(q), (2,)."""
    c12 = jnp.cos(q[0] + q[1])
    return jnp.array([theta[3] * jnp.cos(q[0]) + theta[4] * c12, theta[4] * c12])


def regressor(q, qd, v, a):
    """Y(q, qd, v, a), (2, 7): Y theta = H a + C(q, qd) v + F qd + g (docs/method.md §1)."""
    c2, s2 = jnp.cos(q[1]), jnp.sin(q[1])
    c1, c12 = jnp.cos(q[0]), jnp.cos(q[0] + q[1])
    z = 0.0 * c2
    row1 = jnp.stack([
        a[0],
        2.0 * c2 * a[0] + c2 * a[1] - s2 * qd[1] * v[0] - s2 * (qd[0] + qd[1]) * v[1],
        a[1],
        c1,
        c12,
        qd[0],
        z,
    ])
    row2 = jnp.stack([z, c2 * a[0] + s2 * qd[0] * v[0], a[0] + a[1], z, c12, z, qd[1]])
    return jnp.stack([row1, row2])


@dataclasses.dataclass(frozen=True)
class TwoLinkArm:
    """Static description of the 2-link arm for controllers and the closed-form plant.

    Implements the arm protocol used across the library: `n`, `m`, `param_names`,
    `regressor(q, qd, v, a)`, `mass_matrix(theta, q)`, `bias(theta, q, qd)`.
    """

    l1: float = 0.5
    l2: float = 0.5

    n: int = 2
    m: int = 7
    param_names: tuple = PARAM_NAMES

    def regressor(self, q, qd, v, a):
        return regressor(q, qd, v, a)

    def mass_matrix(self, theta, q):
        return mass_matrix(theta, q)

    def bias(self, theta, q, qd):
        """C(q, qd) qd + F qd + g(q), (2,)."""
        return coriolis_matrix(theta, q, qd) @ qd + theta[5:7] * qd + gravity(theta, q)


def mjcf(p: TwoLinkPhysical) -> str:
    """The same arm as an MJCF string (planar x-y, hinge axes z, gravity -y).

    Each link's inertia about its COM is I about z (the plane normal); the two in-plane
    axes get the same value, which is irrelevant for planar motion but keeps MuJoCo's
    triangle inequality.
    """
    return f"""<mujoco model="two_link">
  <option gravity="0 {-p.g} 0" timestep="0.001" integrator="RK4">
    <flag contact="disable" constraint="disable"/>
  </option>
  <worldbody>
    <body name="link1" pos="0 0 0">
      <joint name="q1" type="hinge" axis="0 0 1" damping="{p.f1}"/>
      <inertial pos="{p.lc1} 0 0" mass="{p.m1}" diaginertia="{p.I1} {p.I1} {p.I1}"/>
      <body name="link2" pos="{p.l1} 0 0">
        <joint name="q2" type="hinge" axis="0 0 1" damping="{p.f2}"/>
        <inertial pos="{p.lc2} 0 0" mass="{p.m2}" diaginertia="{p.I2} {p.I2} {p.I2}"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="q1" gear="1"/>
    <motor joint="q2" gear="1"/>
  </actuator>
</mujoco>
"""
