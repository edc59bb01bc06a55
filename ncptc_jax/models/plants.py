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
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp


class RigidState(NamedTuple):
    q: jax.Array
    qd: jax.Array


# Up to this many joints the plant solves H qdd = rhs by an unrolled Cholesky factorisation
# in plain jnp; above it by jnp.linalg.solve. Why: on a CPU, jnp.linalg.solve of a batch of
# small matrices is one LAPACK call per matrix outside XLA's fusions, while the unrolled
# factorisation is a few dozen fused elementwise ops over the batch. The cost of unrolling
# grows as n^3, so large n keeps the library solve.
SPD_UNROLL_MAX_N = 8


def spd_solve(A, b):
    """x = A^-1 b for symmetric positive definite A (..., n, n) and b (..., n), by an
    unrolled Cholesky factorisation A = L L^T (static n <= SPD_UNROLL_MAX_N; larger n falls
    back to jnp.linalg.solve). The unrolled path reads A's lower triangle and diagonal only
    (so its gradient in A lives there; A is assumed symmetric). Differentiable in A and b. A
    pivot that is not positive (A not positive definite to working precision, never the case
    for a physical arm's H) is clamped to the dtype's tiny rather than taking the square root
    of a negative number; the solution is then meaningless (huge or non-finite)."""
    n = A.shape[-1]
    if n > SPD_UNROLL_MAX_N:
        return jnp.linalg.solve(A, b[..., None])[..., 0]
    tiny = jnp.finfo(A.dtype).tiny
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        s = A[..., j, j] - sum((L[j][k] * L[j][k] for k in range(j)), 0.0)
        L[j][j] = jnp.sqrt(jnp.maximum(s, tiny))
        for i in range(j + 1, n):
            L[i][j] = (A[..., i, j] - sum((L[i][k] * L[j][k] for k in range(j)), 0.0)) / L[j][j]
    y = []
    for i in range(n):  # L y = b
        y.append((b[..., i] - sum((L[i][k] * y[k] for k in range(i)), 0.0)) / L[i][i])
    x = [None] * n
    for i in reversed(range(n)):  # L^T x = y
        x[i] = (y[i] - sum((L[k][i] * x[k] for k in range(i + 1, n)), 0.0)) / L[i][i]
    return jnp.stack(x, axis=-1)


def forward_dynamics(arm, theta, q, qd, tau):
    """qdd = H(q)^-1 (tau - C qd - F qd - g), (n,), by spd_solve (H is the arm's mass matrix,
    symmetric positive definite for physical parameters)."""
    H = arm.mass_matrix(theta, q)
    return spd_solve(H, tau - arm.bias(theta, q, qd))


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


class MJXState(NamedTuple):
    """State of the MJX plant between steps: qpos (nq,), qvel (nv,), time ()."""

    qpos: jax.Array
    qvel: jax.Array
    time: jax.Array


class MJXParams(NamedTuple):
    """The traced part of the MJX plant: what a payload change scales (body masses
    (nbody,), body inertias (nbody, 3), joint damping (nv,)). The rest of the mjx.Model is
    static in MJXPlant.model, so XLA folds it as constants, which makes the step much
    cheaper than with the whole model traced."""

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
    # "scan": the library's RK4 (rk4_scan: one mjx.forward in a 4-stage lax.scan, the same
    # arithmetic as mjx.step's RK4); "mjx": mjx.step itself (its stages unrolled: four
    # copies of mjx.forward in the compiled step)
    rk4: str = "scan"

    def __eq__(self, other):
        if self is other:
            return True
        return (isinstance(other, MJXPlant) and bool(self.key) and self.key == other.key
                and self.dtype == other.dtype and self.name == other.name and self.rk4 == other.rk4)

    def __hash__(self):
        return hash((self.key, self.dtype, self.name, self.rk4)) if self.key else id(self)

    def init(self, params, q0, qd0):
        tp = self.template
        return MJXState(q0.astype(tp.qpos.dtype), qd0.astype(tp.qvel.dtype), jnp.zeros((), tp.time.dtype))

    def observe(self, st):
        if self.dtype is None:
            return st.qpos, st.qvel
        return st.qpos.astype(self.dtype), st.qvel.astype(self.dtype)

    def step(self, params, st, tau, dt):
        """One timestep from the state (qpos, qvel, time): the mjx.Data is the template
        with these and qfrc_applied = tau, so nothing else is carried between steps (with
        contacts, constraints and actuators off, mjx.step reads nothing else of the
        previous Data) and XLA drops every quantity the accelerations do not need. The
        step is one jitted function per plant (`_jitted_step`), so MJX's Python is traced
        once per process and plant, not in every rollout that contains it."""
        return _jitted_step(self)(params, st, tau)

    def _step(self, params, st, tau):
        from mujoco import mjx
        model = params if self.model is None else self.model.replace(
            body_mass=params.body_mass, body_inertia=params.body_inertia, dof_damping=params.dof_damping)
        tp = self.template
        d = tp.replace(qpos=st.qpos, qvel=st.qvel, time=st.time, qfrc_applied=tau.astype(tp.qfrc_applied.dtype))
        if self.rk4 == "scan":
            d = rk4_scan(model, d)
        elif self.rk4 == "mjx":
            d = mjx.step(model, d)
        else:
            raise ValueError(f"rk4 must be 'scan' or 'mjx', got {self.rk4!r}")
        return MJXState(d.qpos, d.qvel, d.time)


@functools.lru_cache(maxsize=32)
def _jitted_step(plant: MJXPlant):
    """jax.jit of plant._step, one per (equal) plant: its jaxpr is cached by JAX, so every
    rollout of a comparison or a tuner reuses one trace of MJX's forward dynamics (tracing
    mjx.forward is expensive, and without the cache it would be traced again in every
    rollout). Inside a rollout it is inlined by XLA like any nested jit."""
    return jax.jit(plant._step)


_RK4 = ((0.0, 1.0 / 6.0), (0.5, 1.0 / 3.0), (0.5, 1.0 / 3.0), (1.0, 1.0 / 6.0))  # (a_i, b_i)


def rk4_scan(model, d):
    """One step of classical RK4 of an mjx.Model with hinge and slide joints only (qpos and
    qvel of equal size, no activations), qfrc_applied held over the step: the four stages
    are one `mjx.forward` in a `lax.scan` of length 4 (unroll 1), so the compiled step holds
    one copy of the forward dynamics. mjx.step's RK4 (mujoco-mjx 3.17) evaluates the same
    stages with the same arithmetic (stage i at qpos0 + dt (a_i kqvel), qvel0 + (a_i qacc) dt;
    qpos1 = qpos0 + dt sum b_i kqvel_i, qvel1 = qvel0 + (sum b_i qacc_i) dt) but with its
    first stage outside the scan and the other three unrolled: four copies of forward.
    Tested against mjx.step and mj_step (tests/test_mjx_rk4.py).

    model: mjx.Model, d: mjx.Data -> d with qpos, qvel and time advanced by one timestep;
    its other fields are d's (mjx.step would leave those of its last stage, which are not
    the new state's either: call mjx.forward for the new state's kinematics)."""
    from mujoco import mjx

    dt = model.opt.timestep
    q0, v0, t0 = d.qpos, d.qvel, d.time
    ab = jnp.asarray(_RK4, d.qvel.dtype)

    def stage(carry, x):
        sq, sv, kq_prev, kv_prev = carry  # sums of b_i k_i; the previous stage's qvel, qacc
        a, b = x[0], x[1]
        kq = (v0 + (a * kv_prev) * dt).astype(v0.dtype)  # this stage's qvel
        qs = (q0 + dt * (a * kq_prev)).astype(q0.dtype)  # and qpos
        kv = mjx.forward(model, d.replace(qpos=qs, qvel=kq, time=t0 + a * dt)).qacc.astype(v0.dtype)
        return (sq + b * kq, sv + b * kv, kq, kv), None

    z = jnp.zeros_like(v0)
    (sq, sv, _, _), _ = jax.lax.scan(stage, (z, z, z, z), ab)
    return d.replace(qpos=q0 + dt * sq, qvel=v0 + sv * dt, time=t0 + dt)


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
