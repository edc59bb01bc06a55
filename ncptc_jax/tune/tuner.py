"""Gradient-based gain tuning through batched rollouts (docs/method.md §13), for NCLPTC and for
every baseline.

Decision variables u (unconstrained: a pytree of scalars, or of (n,) leaves for k, mu, lam,
omega with TuneSpec.per_joint) map to gains that satisfy the constraints *by construction*
at every iterate: for NCLPTC the predefined-time constraints iota = lam/(1+mu) > 1 and
omega >= 1/(k(iota-1)) + e^{lam/2e}/k, through softplus maps written out in
`controllers/nclptc.py: PredefinedTimeTuning`.

Each controller's map is its registry entry's `tuning` (controllers/registry.py: the
baselines' `MultiplierTuning`, NCLPTC's `PredefinedTimeTuning` in controllers/nclptc.py).
Baselines: each positive gain g of the table is g_0 exp(u_g), a multiplier of the
configured value (all joints together), so positivity holds exactly and u = 0 is the
configured controller; exponents, boundary layers and shape parameters (p, r, delta,
sigma) are not tuned.

The cost is the batch mean of weighted streaming metrics of each rollout (ISE, effort,
total variation of tau, a barrier on the performance-bound margin); torques are limited
by `controller.tau_max` inside the loop (the tuning table's `tau_max` replaces it). Gradients: forward mode (jax.jacfwd over the few
decision variables: p rollouts' work, no per-step memory) or reverse mode (jax.grad
through the scan).

Surrogate gradients (`surrogate`): NCLPTC's boundary-layer switch sat(zeta/delta) has a
kink at |zeta| = delta that the 1 kHz loop crosses many times, so the cost as a function of
the gains is a sawtooth at fine scale (measured on Case 1, 0.5 s rollouts, float64: ripple
about 4e-4 of each rollout's cost, period about 0.03 in u) and the pathwise derivative --
exact, it matches central differences at h = 1e-5 -- is the slope of one tooth, not of the
trend: at u0 it was 0.56x the trend slope in u_lam and 0.33x in u_k, and at the iterate
where the first tuner turned back its sign in u_lam was opposite to the trend's. The tuner
therefore follows the gradient of the same controller with sat replaced by a smooth switch
('softsat': C^1, within 1/8 of sat; or 'tanh'), whose ripple is 100x smaller and whose
pathwise gradient matches the sat cost's trend (softsat: 3.34e-5 vs 3.38e-5 in u_lam,
-2.40e-6 vs -2.65e-6 in u_k), while every reported cost, the iterate selection, the
held-out check and the black box evaluate the controller as configured (sat).
"""
from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ncptc_jax.models import plants
from ncptc_jax.sim import rollout
from ncptc_jax.controllers import registry
from ncptc_jax.controllers.nclptc import softplus_inv  # noqa: F401  (re-exported)


class TuneSpec(NamedTuple):
    k_min: float = 0.1
    mu_min: float = 0.05
    iota_margin_min: float = 1e-3
    Tc_floor: float = 0.3
    w_ise: float = 1.0
    w_effort: float = 1e-4
    w_tv: float = 1e-5
    w_barrier: float = 1e-3
    barrier_level: float = 0.05
    per_joint: bool = False  # NCLPTC: k, mu, lam, omega one per joint (else one shared scalar each)


def tuning_map(name: str):
    """The tuning map of controller `name`, from its registry entry (init_u, constrained,
    apply, margins, write_config; registry.MultiplierTuning or NCLPTC's
    PredefinedTimeTuning)."""
    return registry.get(name).tuning


def tunable(name: str) -> tuple:
    """The names of u for controller `name`."""
    return tuple(tuning_map(name).names)


def init_u(gains, spec: TuneSpec, name: str = "nclptc"):
    """Unconstrained variables reproducing the given gains (joint-averaged scalars for
    NCLPTC; zeros, i.e. multipliers of 1, for a baseline)."""
    return tuning_map(name).init_u(gains, spec)


def constrained(u, spec: TuneSpec, name: str = "nclptc"):
    """The tuned values from u, constraints exact: NCLPTC's (k, mu, lam, omega, Tc, Gamma
    multiplier), or a baseline's multipliers exp(u_g) > 0."""
    return tuning_map(name).constrained(u, spec)


def apply(gains, u, spec: TuneSpec, name: str = "nclptc"):
    """The controller's gains with u applied (traced: no recompilation per iterate)."""
    return tuning_map(name).apply(gains, u, spec)


def margins(u, spec: TuneSpec, name: str = "nclptc"):
    """(omega_margin, iota_margin) as the tuning.json reports them, the smallest over the
    joints with per-joint gains (None for a controller without a predefined-time bound)."""
    return tuning_map(name).margins(u, spec)


def as_number(x):
    """A gain for JSON/TOML: a float, or a list of floats for a per-joint gain."""
    a = np.asarray(x, np.float64)
    return float(a) if a.ndim == 0 else a.tolist()


def surrogate(scn: rollout.Scenario, kind: str = "softsat") -> rollout.Scenario:
    """The scenario whose gradients the tuner follows: kind 'softsat' or 'tanh' replaces a
    controller's switch 'sat' by that smooth switch (same boundary layer delta; see the
    module docstring); 'none' (or a controller without a sat switch, as the baselines)
    returns `scn` itself."""
    if kind not in ("softsat", "tanh", "none"):
        raise ValueError(f"surrogate must be 'softsat', 'tanh' or 'none', got {kind!r}")
    c = scn.controller
    if kind == "none" or getattr(c, "switch", None) != "sat":
        return scn
    return dataclasses.replace(scn, controller=dataclasses.replace(c, switch=kind))


def rollout_cost(metrics: rollout.Metrics, spec: TuneSpec):
    """Scalar cost of one rollout from its streaming metrics."""
    barrier = jax.nn.softplus((spec.barrier_level - metrics.min_margin) / spec.barrier_level * 5.0)
    return (spec.w_ise * jnp.sum(metrics.ise) + spec.w_effort * jnp.sum(metrics.effort)
            + spec.w_tv * jnp.sum(metrics.tau_tv) + spec.w_barrier * barrier)


def make_cost(scn, batch_params, spec: TuneSpec, name: str = "nclptc"):
    """cost(u) = mean over the batch (vmapped rollouts) of rollout_cost."""
    roll = jax.vmap(lambda p: rollout.rollout(scn, p).metrics)

    def cost(u):
        p = batch_params._replace(gains=jax.vmap(lambda g: apply(g, u, spec, name))(batch_params.gains))
        met = roll(p)
        return jnp.mean(jax.vmap(lambda m: rollout_cost(m, spec))(met)), met

    return cost


def value_and_grad(cost, mode: str):
    """(value, aux, grad) with forward ('forward', jacfwd) or reverse ('reverse') mode."""
    if mode == "reverse":
        vg = jax.value_and_grad(cost, has_aux=True)

        def f(u):
            (v, aux), g = vg(u)
            return v, aux, g
        return f
    if mode != "forward":
        raise ValueError("grad mode must be 'forward' or 'reverse'")

    def inner(uu):
        v, aux = cost(uu)
        return v, (v, aux)

    def fwd(u):
        g, (v, aux) = jax.jacfwd(inner, has_aux=True)(u)
        return v, aux, g
    return fwd


def make_batch(params, n: int, key, e0_spread: float, payload_spread: float, q_d0):
    """A batch of n RolloutParams: initial errors scaled by U(1 - s, 1) and payload
    (plant parameters, `plants.scale_payload`: theta or the MJX model's masses) scaled by
    U(1 - p, 1 + p)."""
    k1, k2 = jax.random.split(key)
    e0 = params.q0 - q_d0
    sc = jax.random.uniform(k1, (n, 1), minval=1.0 - e0_spread, maxval=1.0, dtype=params.q0.dtype)
    pay = jax.random.uniform(k2, (n, 1), minval=1.0 - payload_spread, maxval=1.0 + payload_spread,
                             dtype=params.q0.dtype)
    b = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), params)
    scale = jax.vmap(plants.scale_payload, in_axes=(None, 0))  # theta (closed form) or mjx.Model masses
    return b._replace(q0=q_d0[None] + sc * e0[None], plant_params=scale(params.plant_params, pay[:, 0]),
                      plant_params_after=scale(params.plant_params_after, pay[:, 0]))
