"""Plants: the closed-form rigid-body plant (any arm with mass_matrix/bias) and the MuJoCo
MJX plant. Both expose

    state = plant.init(params, q0, qd0)
    state = plant.step(params, state, tau, dt)      # tau held constant over dt (ZOH)
    q, qd = plant.observe(state)

`params` is a pytree of traced numbers (theta for the closed form, an mjx.Model for MJX),
so payloads can be vmapped.
"""
from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp


class RigidState(NamedTuple):
    q: jax.Array
    qd: jax.Array


def forward_dynamics(arm, theta, q, qd, tau):
    """qdd = H(q)^-1 (tau - C qd - F qd - g), (n,)."""
    H = arm.mass_matrix(theta, q)
    return jnp.linalg.solve(H, tau - arm.bias(theta, q, qd))


@dataclasses.dataclass(frozen=True)
class ClosedFormPlant:
    """H(q) qdd + C qd + F qd + g = tau, integrated with classical RK4 (default) or
    semi-implicit Euler. RK4 is the default so that the plant's integration error
    (O(dt^4)) is far below the controller's sampled-data effects at dt = 1 ms."""

    arm: Any
    integrator: str = "rk4"
    name: str = "closed_form"

    def init(self, theta, q0, qd0):
        return RigidState(q0, qd0)

    def observe(self, st):
        return st.q, st.qd

    def step(self, theta, st, tau, dt):
        f = lambda q, qd: (qd, forward_dynamics(self.arm, theta, q, qd, tau))
        if self.integrator == "euler":
            qdd = f(st.q, st.qd)[1]
            qd = st.qd + dt * qdd
            return RigidState(st.q + dt * qd, qd)
        if self.integrator != "rk4":
            raise ValueError(f"integrator must be 'rk4' or 'euler', got {self.integrator!r}")
        k1q, k1v = f(st.q, st.qd)
        k2q, k2v = f(st.q + 0.5 * dt * k1q, st.qd + 0.5 * dt * k1v)
        k3q, k3v = f(st.q + 0.5 * dt * k2q, st.qd + 0.5 * dt * k2v)
        k4q, k4v = f(st.q + dt * k3q, st.qd + dt * k3v)
        q = st.q + dt / 6.0 * (k1q + 2 * k2q + 2 * k3q + k4q)
        qd = st.qd + dt / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
        return RigidState(q, qd)


class MJXParams(NamedTuple):
    """The traced part of the MJX plant: what a payload change scales (body masses
    (nbody,), body inertias (nbody, 3), joint damping (nv,)). The rest of the mjx.Model is
    static in MJXPlant.model, so XLA folds it as constants (measured on the 2-core CPU, the
    6-joint loop: 6.3 ms per step with the whole model traced, against 0.52 ms for bare
    mjx.step with the model constant)."""

    body_mass: jax.Array
    body_inertia: jax.Array
    dof_damping: jax.Array


@dataclasses.dataclass(frozen=True, eq=False)
class MJXPlant:
    """MuJoCo MJX plant: mjx.step with qfrc_applied = tau. `model` is the mjx.Model (static);
    the traced `params` (MJXParams) replace its masses, inertias and damping, so payload
    variations can be vmapped; dt must equal the model's timestep (checked when the plant
    is built by the config layer)."""

    template: Any  # an mjx.Data template (arrays), for init
    dtype: Any = None  # the controller's dtype; observations are cast to it
    model: Any = None  # the mjx.Model
    name: str = "mjx"
    # what the model and template were made from (mjcf.mjx_plant: the MJCF text, timestep,
    # integrator, disabled constraints); plants with the same key are equal and hash alike,
    # so equal scenarios share one compiled executable. Empty: compared by identity.
    key: tuple = ()

    def __eq__(self, other):
        if self is other:
            return True
        return (isinstance(other, MJXPlant) and bool(self.key) and self.key == other.key
                and self.dtype == other.dtype and self.name == other.name)

    def __hash__(self):
        return hash((self.key, self.dtype, self.name)) if self.key else id(self)

    def init(self, params, q0, qd0):
        d = self.template.replace(qpos=q0.astype(self.template.qpos.dtype),
                                  qvel=qd0.astype(self.template.qvel.dtype))
        return d

    def observe(self, d):
        if self.dtype is None:
            return d.qpos, d.qvel
        return d.qpos.astype(self.dtype), d.qvel.astype(self.dtype)

    def step(self, params, d, tau, dt):
        from mujoco import mjx
        model = params if self.model is None else self.model.replace(
            body_mass=params.body_mass, body_inertia=params.body_inertia, dof_damping=params.dof_damping)
        d = d.replace(qfrc_applied=tau.astype(d.qfrc_applied.dtype))
        return mjx.step(model, d)


def mjx_params(model) -> MJXParams:
    """The traced payload parameters of an mjx.Model."""
    return MJXParams(model.body_mass, model.body_inertia, model.dof_damping)


def scale_payload(params, s):
    """Plant parameters with the payload scaled by the scalar s: theta * s for the closed
    form; for an mjx.Model its body masses, body inertias and joint damping times s, the
    same change (every inertial and friction parameter is linear in them)."""
    if isinstance(params, MJXParams):
        return MJXParams(params.body_mass * s, params.body_inertia * s, params.dof_damping * s)
    if hasattr(params, "body_mass"):
        return params.replace(body_mass=params.body_mass * s, body_inertia=params.body_inertia * s,
                              dof_damping=params.dof_damping * s)
    return params * s
