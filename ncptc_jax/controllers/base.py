"""The one controller interface every controller of the library implements.

A controller is a frozen dataclass holding static structure only (the arm, dt, options);
its numbers live in a gains NamedTuple (traced) and its memory in a state NamedTuple:

    state = ctrl.init(gains, t0, q0, qd0, ref)
    tau, state, info = ctrl.step(gains, state, t, q, qd, ref)

`info` is a :class:`StepInfo`. Everything is pure and jittable; vmap over gains, states
or references works unchanged.
"""
from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from ncptc_jax.controllers import registry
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


@dataclasses.dataclass(frozen=True)
class WithBias:
    """An arm whose regressor has n constant-torque columns appended (`learning.bias_terms`,
    docs/method.md §12.23): Y_b(q, qd, v, a) = [Y(q, qd, v, a), I_n] (n, m + n) and
    theta_b = [theta, b] with b (n,) a constant torque per joint [N m] in the model
    tau = Y theta + b, so the learning law estimates the constant part of a disturbance d
    acting on the plant as b = -d (or of any unmodelled torque, e.g. Coulomb friction at one
    sign of the speed) instead of forcing it onto the arm's parameters. In
    the acceleration-free split the bias columns belong to Y2 (they are not a time
    derivative). Static and hashable (the inner arm is)."""

    inner: Any

    @property
    def n(self) -> int:
        return self.inner.n

    @property
    def m(self) -> int:
        return self.inner.m + self.inner.n

    @property
    def n_bias(self) -> int:
        return self.inner.n

    @property
    def param_names(self) -> tuple:
        names = getattr(self.inner, "param_names", tuple(f"theta{i + 1}" for i in range(self.inner.m)))
        return tuple(names) + tuple(f"bias{j + 1}" for j in range(self.inner.n))

    def regressor(self, q, qd, v, a):
        Y = self.inner.regressor(q, qd, v, a)
        return jnp.concatenate([Y, jnp.eye(self.n, dtype=Y.dtype)], axis=1)

    def split_regressor(self, q, qd):
        Y1, Y2 = learning.split_regressor(self.inner, q, qd)
        return (jnp.concatenate([Y1, jnp.zeros((self.n, self.n), Y1.dtype)], axis=1),
                jnp.concatenate([Y2, jnp.eye(self.n, dtype=Y2.dtype)], axis=1))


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
        G = np.asarray(lc["Gamma"], np.float64)
        if G.ndim == 1 and G.shape != (m,):
            raise registry.ConfigError("learning.Gamma", f"must be one number or {m} numbers (one per estimated "
                                       f"parameter); got {G.shape[0]}")
        Gamma = G * (scale**2 if lc["Gamma_scaling"] == "nominal_squared" else np.ones(m))
    upper = lc["box"] * np.maximum(scale, 1e-6)
    lower = np.zeros(m) if lc["lower"] == "zero" else -upper
    nb = getattr(ctx.arm, "n_bias", 0)
    if nb:  # bias torques (WithBias) take either sign
        lower = lower.copy()
        lower[m - nb:] = -upper[m - nb:]
    f = ctx.f
    # freeze = "never": the window is never frozen (Theta_bar follows it for all t, eq. 25 with
    # T_e = inf; docs/method.md §12.23), so new data (a payload change) are learnt
    T_e = np.inf if lc["freeze"] == "never" else lc["T_e"]
    return learning.LearningGains(Gamma=f(Gamma), a=f(lc["a"]), T_e=f(T_e), sigma=f(lc["sigma"]),
                                  theta_scale=f(learning.parameter_scale(scale)), lower=f(lower), upper=f(upper),
                                  v_floor=f(lc["v_floor"]), eps_gain=f(lc["eps_gain"]))


def window_options(ctx) -> dict:
    """The static options of the excitation window from `[learning]` (t_d, blocks, freeze,
    eigh, refresh, monitor_eigh), as keyword arguments of a learning controller. freeze = "never"
    is the law's "fixed" with T_e = inf in the gains (`learning_gains`)."""
    lc = ctx.cfg["learning"]
    freeze = "fixed" if lc["freeze"] == "never" else lc["freeze"]  # "never": "fixed" at T_e = inf (learning_gains)
    return dict(t_d=lc["t_d"], blocks=lc["blocks"], freeze=freeze, eigh=lc["eigh"], refresh=lc["refresh"],
                monitor_eigh=lc["monitor_eigh"])


def damping_floor(k0, k0_dt_max, dt, n):
    """(n,) the damping floor in use: k0 capped per period, min(k0, k0_dt_max / dt) (a named
    departure, docs/method.md §12.4): at 1 ms, k0 = 100 s^-1 is k0 dt = 0.1 exactly and
    unchanged; at 5 ms it becomes 20 s^-1 instead of k0 dt = 0.5, which makes Case 1
    diverge."""
    k0 = np.broadcast_to(np.asarray(k0, float), (n,))
    return np.minimum(k0, k0_dt_max / dt)
