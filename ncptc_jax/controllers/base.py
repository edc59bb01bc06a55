"""The one controller interface every controller of the library implements.

A controller is a frozen dataclass holding static structure only (the arm, dt, options);
its numbers live in a gains NamedTuple (traced) and its memory in a state NamedTuple:

    state = ctrl.init(gains, t0, q0, qd0, ref)
    tau, state, info = ctrl.step(gains, state, t, q, qd, ref)

`info` is a :class:`StepInfo`. Everything is pure and jittable; vmap over gains, states
or references works unchanged.
"""
from __future__ import annotations

from typing import NamedTuple, Protocol

import jax
import numpy as np

from ncptc_jax.laws import learning


class StepInfo(NamedTuple):
    """Per-step diagnostics common to all controllers.

    theta_hat: (m,) current estimate (the true-size zero vector for model-free controllers);
    lambda_min: scalar lambda_min of the normalised frozen excitation matrix (0 if none);
    ie_time: scalar first time IE held (inf if never / not applicable).
    """

    theta_hat: jax.Array
    lambda_min: jax.Array
    ie_time: jax.Array


class Controller(Protocol):
    name: str
    learns: bool

    def init(self, gains, t0, q0, qd0, ref): ...

    def step(self, gains, state, t, q, qd, ref): ...


# ----------------------------------------------------------------------------- builder helpers
# Shared by the builders of the controllers that learn (registry.ControllerEntry.build): they
# read only the shared tables ([learning]) and the controller's own table.

def learning_gains(ctx, Gamma=None):
    """LearningGains from the shared `[learning]` table.

    ctx: registry.BuildContext;  Gamma: (m,) adaptation gains to use instead of
    learning.Gamma (Slotine-Li and composite learning have their own `Gamma`); by default
    learning.Gamma times scale^2 (Gamma_scaling = 'nominal_squared') or times ones
    ('identity'). The projection box is [0 or -box scale, box scale]. The IE test's
    normalisation theta_scale is learning.parameter_scale(scale): the nominal scale with
    parameters below 1e-3 of the largest floored there (the unit of the per-parameter
    metrics)."""
    lc, scale, m = ctx.cfg["learning"], ctx.scale, ctx.m
    if Gamma is None:
        Gamma = lc["Gamma"] * (scale**2 if lc["Gamma_scaling"] == "nominal_squared" else np.ones(m))
    upper = lc["box"] * np.maximum(scale, 1e-6)
    lower = np.zeros(m) if lc["lower"] == "zero" else -upper
    f = ctx.f
    return learning.LearningGains(Gamma=f(Gamma), a=f(lc["a"]), T_e=f(lc["T_e"]), sigma=f(lc["sigma"]),
                                  theta_scale=f(learning.parameter_scale(scale)), lower=f(lower), upper=f(upper),
                                  v_floor=f(lc["v_floor"]), eps_gain=f(lc["eps_gain"]))


def window_options(ctx) -> dict:
    """The static options of the excitation window from `[learning]` (t_d, blocks, freeze,
    eigh, refresh, ie_norm), as keyword arguments of a learning controller."""
    lc = ctx.cfg["learning"]
    return dict(t_d=lc["t_d"], blocks=lc["blocks"], freeze=lc["freeze"], eigh=lc["eigh"], refresh=lc["refresh"],
                ie_norm=lc["ie_normalisation"])


def damping_floor(k0, k0_dt_max, dt, n):
    """(n,) the damping floor in use: k0 capped per period, min(k0, k0_dt_max / dt) (a named
    departure, docs/method.md §12.4): at 1 ms, k0 = 100 s^-1 is k0 dt = 0.1 exactly and
    unchanged; at 5 ms it becomes 20 s^-1 instead of k0 dt = 0.5, which diverged within
    85 ms on Case 1."""
    k0 = np.broadcast_to(np.asarray(k0, float), (n,))
    return np.minimum(k0, k0_dt_max / dt)
