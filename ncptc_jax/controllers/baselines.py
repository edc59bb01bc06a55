"""The paper's baselines and the classics, behind the same controller interface as NCLPTC.

The papers of FTSMPPC [37], FTSMC [39] and GCLFTC [19] are not available; each is a
*reconstruction* from the standard published form of its family (docs/baselines.md gives
the equations and every assumption). All share these pieces:

  sig^p(x) = |x|^p sgn(x), smoothed inside |x| < delta as delta^(p-1) x (nonsingular,
  continuous, bounded slope) for the fractional powers;  reference velocity qd_r(t, q) and
  qdd_r by one jvp (no acceleration);  the regressor Y(q, qd, qd_r, qdd_r).

* FTSMC    qd_r = qd_d - Ka sig^r(e) - Kb sig^p_delta(e),  s = qd - qd_r,
           tau = Y theta_m - S (Kc s + k sig^sigma(s) + k sat(s/delta)).
* FTSMPPC  the same surface on the transformed error zeta (this paper's PPF and transform):
           qd_r = qd_d - alpha e - (K1 sig^r(zeta) + K2 sig^p_delta(zeta))/beta,
           tau = Y theta_m - S (K0 sigma + k sig^sigma(sigma) + k sat(sigma/delta)).
           theta_m: the nominal model (`model = "nominal"`) or 0 (`"none"`); S: the gain
           scaling (`gain_scaling`): the nominal inertia Lambda ("Lambda", the default: gains
           as rates, which carry over to any arm) or 1 ("none": gains as torques per unit of
           s, as the paper lists them; the paper's cases set it).
* GCLFTC   FTSMC's surface; composite learning with fixed-time rates (alpha in (0, 1) < 1 < beta):
           tau = Y theta_hat - S (k0 s + k1 sig^alpha_delta(s) + k2 sig^beta(s)),
           data-term rate c_eps (k1 V_eps^((alpha-1)/2) + k2 V_eps^((beta-1)/2)) on Theta^T Gamma eps
           (V' <= -a V^((1+alpha)/2) - b V^((1+beta)/2): fixed time). Implicit data step as
           NCLPTC's; S = Lambda by default.
* Slotine-Li   qd_r = qd_d - Lambda_e e, s = qd - qd_r, tau = Y theta_hat - KD Lambda s,
               theta' = -Gamma Y^T s.
* Composite learning (Pan & Yu)  Slotine-Li + kappa (N_bar - Theta_bar theta_hat) in the
               update (linear prediction error, exponential convergence under IE), with an
               implicit step in the data term.

theta_nom is the nominal parameter vector (order of magnitude) that model-based baselines
use as their fixed model; Lambda is the nominal diagonal inertia shared with NCLPTC. Every
mechanism that the papers do not state (the nominal model, the scaling, GCLFTC's damping
floor and stiff data-term gain) is a named field of the controller's own table.
"""
from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ncptc_jax.laws import learning
from ncptc_jax.laws import references
from ncptc_jax.laws._numerics import safe_pow_abs, sat
import numpy as np

from ncptc_jax.controllers import registry
from ncptc_jax.controllers.base import StepInfo, damping_floor, learning_gains, window_options
from ncptc_jax.controllers.registry import ABOVE_ONE, GAIN, GAIN0, POS, STIFF, UNIT_OPEN, Field, rng
from ncptc_jax.laws.ppf import PPFParams, bounds_from_initial_error, reinit_outside, transform


def sig(x, p):
    """|x|^p sgn(x) (p >= 1 here: smooth)."""
    return safe_pow_abs(x, p) * jnp.sign(x)


def sig_smooth(x, p, delta):
    """Nonsingular |x|^p sgn(x) for p in (0, 1): delta^(p-1) x inside |x| < delta."""
    inside = jnp.abs(x) < delta
    outer = safe_pow_abs(jnp.where(inside, delta, x), p) * jnp.sign(jnp.where(inside, 1.0, x))
    return jnp.where(inside, delta ** (p - 1.0) * x, outer)


def _jvp_ref(fn, t, q, qd):
    """(qd_r, qdd_r, aux) for qd_r = fn(t, q) -> (qd_r, aux)."""
    t = jnp.asarray(t, q.dtype)
    return jax.jvp(fn, (t, q), (jnp.ones_like(t), qd), has_aux=True)


def _implicit_data_step(ctrl, Gamma, theta_b, exc, c, quadratic: bool):
    """Proximal step of the data term of a composite law (see learning.composite_update):
    quadratic=True for a Theta^T Gamma eps term, False for a linear eps term
    (z' = kappa (G^1/2 N - S z) in z = G^-1/2 theta). With refresh='block' it reuses the
    eigendecomposition kept in the excitation state (no eigensolve per step)."""
    cache = (exc.U, exc.s) if ctrl.refresh == "block" else None
    return learning.implicit_data_step(Gamma, exc.Theta_bar, c, theta_b / jnp.sqrt(Gamma), exc.N_bar, quadratic,
                                ctrl.eigh, cache)


# ----------------------------------------------------------------------------- learning core
@dataclasses.dataclass(frozen=True)
class _CompositeData:
    """Shared structure of the learning baselines: the excitation window's static options
    (learning: t_d, blocks, freeze, eigh, refresh, monitor_eigh; base.window_options) and the
    initial state."""

    arm: Any
    dt: float
    t_d: float = 1.2
    blocks: int = 12
    freeze: str = "fixed"
    eigh: str = "lapack"
    refresh: str = "step"
    monitor_eigh: str = "auto"

    @property
    def block_steps(self):
        return learning.block_steps(self.t_d, self.blocks, self.dt)

    def init(self, g, t0, q0, qd0, ref):
        return _cl_init(self.arm, self.blocks, g.theta_hat0, q0, qd0)


class CLState(NamedTuple):
    theta_hat: jax.Array
    filt: learning.FilterState
    exc: learning.ExcitationState


def _cl_init(arm, blocks, theta0, q0, qd0):
    return CLState(theta0, learning.filter_init(arm, q0, qd0), learning.excitation_init(arm.m, blocks, q0.dtype))


def _cl_data(ctrl, lg, st: CLState, t, q, qd):
    Y1, Y2 = learning.split_regressor(ctrl.arm, q, qd)
    filt = learning.filter_advance(lg.a, ctrl.dt, st.filt, Y1, Y2)
    Wf = learning.filtered_regressor(lg.a, filt, Y1)
    exc = learning.excitation_step(lg, st.exc, Wf, filt.tauf, t, ctrl.dt, ctrl.block_steps, ctrl.freeze, True,
                            ctrl.monitor_eigh, refresh=ctrl.refresh, step_eigh=ctrl.eigh)
    return filt, exc


# ----------------------------------------------------------------------------- FTSMC
class FTSMCGains(NamedTuple):
    p: jax.Array
    r: jax.Array
    k: jax.Array
    delta: jax.Array
    sigma: jax.Array
    Ka: jax.Array
    Kb: jax.Array
    Kc: jax.Array
    S: jax.Array          # (n,) gain scaling: ones (gain_scaling "none") or Lambda
    theta_nom: jax.Array  # (p,) the fixed model (zeros with model = "none")
    tau_max: jax.Array


class ModelFreeState(NamedTuple):
    theta_hat: jax.Array  # the fixed nominal model (reported as the estimate)


@dataclasses.dataclass(frozen=True)
class FTSMC:
    arm: Any
    dt: float
    name: str = "ftsmc"
    learns: bool = False

    def init(self, g, t0, q0, qd0, ref):
        return ModelFreeState(g.theta_nom)

    def step(self, g: FTSMCGains, st, t, q, qd, ref):
        def qdr(tt, qq):
            q_d, qd_d, _ = references.derivatives(ref, tt)
            e = qq - q_d
            return qd_d - g.Ka * sig(e, g.r) - g.Kb * sig_smooth(e, g.p, g.delta), e

        qd_r, qdd_r, _ = _jvp_ref(qdr, t, q, qd)
        s = qd - qd_r
        Y = self.arm.regressor(q, qd, qd_r, qdd_r)
        fb = g.Kc * s + g.k * sig(s, g.sigma) + g.k * sat(s / g.delta)
        tau = jnp.clip(Y @ g.theta_nom - g.S * fb, -g.tau_max, g.tau_max)
        return tau, st, StepInfo(g.theta_nom, jnp.zeros((), q.dtype), jnp.asarray(jnp.inf, q.dtype))


# ----------------------------------------------------------------------------- FTSMPPC
class FTSMPPCGains(NamedTuple):
    ppf: PPFParams
    p: jax.Array
    r: jax.Array
    k: jax.Array
    delta: jax.Array
    sigma: jax.Array
    K0: jax.Array
    K1: jax.Array
    K2: jax.Array
    S: jax.Array          # (n,) gain scaling, as FTSMCGains.S
    theta_nom: jax.Array
    tau_max: jax.Array
    recovery_fraction: jax.Array  # the shared [ppf] recovery policy (as NCLPTC's)


class PPCState(NamedTuple):
    theta_hat: jax.Array
    d_lo: jax.Array
    d_hi: jax.Array
    chi0: jax.Array  # (n,) the performance function in use (recovery 'reinit'), as NCLPTCState
    t_ppf: jax.Array


@dataclasses.dataclass(frozen=True)
class FTSMPPC:
    """recovery: the shared [ppf] policy after a bound is crossed ('reinit' | 'none'), as NCLPTC's."""

    arm: Any
    dt: float
    recovery: str = "reinit"
    name: str = "ftsmppc"
    learns: bool = False

    def init(self, g, t0, q0, qd0, ref):
        q_d, _, _ = references.derivatives(ref, t0)
        d_lo, d_hi = bounds_from_initial_error(g.ppf, q0 - q_d)
        return PPCState(theta_hat=g.theta_nom, d_lo=d_lo, d_hi=d_hi, chi0=g.ppf.chi0, t_ppf=jnp.zeros_like(g.ppf.chi0))

    def step(self, g: FTSMPPCGains, st, t, q, qd, ref):
        pp = g.ppf._replace(chi0=st.chi0, t0=st.t_ppf)
        if self.recovery == "reinit":
            pp, _ = reinit_outside(pp, st.d_lo, st.d_hi, t, q - references.derivatives(ref, t)[0], g.recovery_fraction)
        st = st._replace(chi0=pp.chi0, t_ppf=pp.t0)

        def qdr(tt, qq):
            q_d, qd_d, _ = references.derivatives(ref, tt)
            e = qq - q_d
            tr = transform(pp, st.d_lo, st.d_hi, tt, e)
            z = tr.zeta
            return qd_d - tr.alpha * e - (g.K1 * sig(z, g.r) + g.K2 * sig_smooth(z, g.p, g.delta)) / tr.beta, e

        qd_r, qdd_r, _ = _jvp_ref(qdr, t, q, qd)
        sg = qd - qd_r
        Y = self.arm.regressor(q, qd, qd_r, qdd_r)
        fb = g.K0 * sg + g.k * sig(sg, g.sigma) + g.k * sat(sg / g.delta)
        tau = jnp.clip(Y @ g.theta_nom - g.S * fb, -g.tau_max, g.tau_max)
        return tau, st, StepInfo(g.theta_nom, jnp.zeros((), q.dtype), jnp.asarray(jnp.inf, q.dtype))


# ----------------------------------------------------------------------------- GCLFTC
class GCLFTCGains(NamedTuple):
    p: jax.Array
    r: jax.Array
    delta: jax.Array
    Ka: jax.Array
    Kb: jax.Array
    k1: jax.Array
    k2: jax.Array
    k0: jax.Array
    alpha: jax.Array      # fixed-time powers alpha < 1 < beta
    beta: jax.Array
    S: jax.Array          # (n,) gain scaling: Lambda (default) or ones
    v_floor: jax.Array    # floor of V_eps under its negative power
    eps_gain: jax.Array
    theta_hat0: jax.Array
    tau_max: jax.Array
    learn: learning.LearningGains


@dataclasses.dataclass(frozen=True)
class GCLFTC(_CompositeData):
    """Composite learning with fixed-time rates (fractional powers alpha < 1 < beta, the
    family's statement)."""

    name: str = "gclftc"
    learns: bool = True

    def step(self, g: GCLFTCGains, st: CLState, t, q, qd, ref):
        def qdr(tt, qq):
            q_d, qd_d, _ = references.derivatives(ref, tt)
            e = qq - q_d
            return qd_d - g.Ka * sig(e, g.r) - g.Kb * sig_smooth(e, g.p, g.delta), e

        qd_r, qdd_r, _ = _jvp_ref(qdr, t, q, qd)
        s = qd - qd_r
        Y = self.arm.regressor(q, qd, qd_r, qdd_r)
        filt, exc = _cl_data(self, g.learn, st, t, q, qd)
        eps = exc.N_bar - exc.Theta_bar @ st.theta_hat
        V = 0.5 * jnp.sum(eps**2 / g.learn.Gamma)
        # V^((alpha-1)/2) -> inf as V -> 0: floored (double-where: finite value and gradient);
        # the implicit step is stable for any rate, a huge one is a least-squares reset
        Vf = jnp.where(V > g.v_floor, V, g.v_floor)
        rate = g.k1 * Vf ** (0.5 * (g.alpha - 1.0)) + g.k2 * Vf ** (0.5 * (g.beta - 1.0))
        c = self.dt * g.eps_gain * rate
        b = st.theta_hat - self.dt * g.learn.Gamma * (Y.T @ s)
        theta = learning.project(g.learn, _implicit_data_step(self, g.learn.Gamma, b, exc, c, True))
        fb = g.k0 * s + g.k1 * sig_smooth(s, g.alpha, g.delta) + g.k2 * sig(s, g.beta)
        tau = jnp.clip(Y @ theta - g.S * fb, -g.tau_max, g.tau_max)
        filt = learning.filter_commit(filt, tau)
        return tau, CLState(theta, filt, exc), StepInfo(theta, exc.lam_bar, exc.ie_time)


# ----------------------------------------------------------------------------- Slotine-Li and composite learning
class SlotineLiGains(NamedTuple):
    Lambda_e: jax.Array
    KD: jax.Array
    Lambda: jax.Array
    theta_hat0: jax.Array
    tau_max: jax.Array
    kappa: jax.Array  # data-term gain (composite learning only; 0 gives Slotine-Li)
    learn: learning.LearningGains


@dataclasses.dataclass(frozen=True)
class SlotineLi(_CompositeData):
    """Slotine-Li adaptive control; with composite=True, Pan & Yu's composite learning."""

    composite: bool = False
    name: str = "slotine_li"
    learns: bool = True

    def step(self, g: SlotineLiGains, st: CLState, t, q, qd, ref):
        def qdr(tt, qq):
            q_d, qd_d, _ = references.derivatives(ref, tt)
            e = qq - q_d
            return qd_d - g.Lambda_e * e, e

        qd_r, qdd_r, _ = _jvp_ref(qdr, t, q, qd)
        s = qd - qd_r
        Y = self.arm.regressor(q, qd, qd_r, qdd_r)
        b = st.theta_hat - self.dt * g.learn.Gamma * (Y.T @ s)
        if self.composite:
            filt, exc = _cl_data(self, g.learn, st, t, q, qd)
            theta = _implicit_data_step(self, g.learn.Gamma, b, exc, self.dt * g.kappa, False)
        else:
            filt, exc = st.filt, st.exc
            theta = b
        theta = learning.project(g.learn, theta)
        tau = jnp.clip(Y @ theta - g.KD * g.Lambda * s, -g.tau_max, g.tau_max)
        filt = learning.filter_commit(filt, tau)
        return tau, CLState(theta, filt, exc), StepInfo(theta, exc.lam_bar, exc.ie_time)


# ----------------------------------------------------------------------------- registry entries
# Each controller's own config table and builder. The defaults are the reconstructions' gains
# (docs/baselines.md); no builder reads another controller's table.
def _nominal(ctx):
    return ctx.f(ctx.scale)


FTSMC_SECTION = {
    "p": Field("float", 0.7, UNIT_OPEN, "fractional power p < 1 of the surface"),
    "r": Field("float", 2.3, ABOVE_ONE, "power r > 1 of the surface"),
    "k": Field("float", 3.0, GAIN, "switching gain of the reaching law"),
    "delta": Field("float", 0.03, POS, "boundary layer of sig^p and of sat(s/delta)"),
    "sigma": Field("float", 2.5, ABOVE_ONE, "power of the reaching law"),
    "Ka": Field("vec_n", 3.0, GAIN, "gain of sig^r(e) in the surface"),
    "Kb": Field("vec_n", 2.0, GAIN, "gain of sig^p(e) in the surface"),
    "Kc": Field("vec_n", 6.0, GAIN, "linear gain of the reaching law"),
}
# CHOICES the papers do not state, shared by FTSMC and FTSMPPC (docs/baselines.md)
_MODEL_FIELDS = {
    "gain_scaling": Field("str", "Lambda", ("none", "Lambda"),
                          "reaching-law gains times the nominal inertia Lambda (rates, any arm) or as torques per unit ('none')"),
    "model": Field("str", "nominal", ("nominal", "none"),
                   "feed-forward Y theta_nom of the fixed nominal model, or none (model-free)"),
}
FTSMC_SECTION.update(_MODEL_FIELDS)


def _scaling(ctx, g):
    """S of the reaching law: ones, or the nominal inertia Lambda."""
    return ctx.Lambda if g["gain_scaling"] == "Lambda" else ctx.f(np.ones(ctx.n))


def _model(ctx, g):
    """The fixed model of FTSMC / FTSMPPC: the nominal parameters, or zeros."""
    th = _nominal(ctx)
    return th if g["model"] == "nominal" else jnp.zeros_like(th)


def _build_ftsmc(ctx, g):
    f = ctx.f
    gains = FTSMCGains(p=f(g["p"]), r=f(g["r"]), k=f(g["k"]), delta=f(g["delta"]), sigma=f(g["sigma"]),
                       Ka=f(g["Ka"]), Kb=f(g["Kb"]), Kc=f(g["Kc"]), S=_scaling(ctx, g), theta_nom=_model(ctx, g),
                       tau_max=ctx.tau_max)
    return FTSMC(ctx.arm, ctx.dt), gains


FTSMPPC_SECTION = {
    "p": Field("float", 0.9, UNIT_OPEN, "fractional power p < 1 of the surface"),
    "r": Field("float", 2.8, ABOVE_ONE, "power r > 1 of the surface"),
    "k": Field("float", 3.0, GAIN, "switching gain of the reaching law"),
    "delta": Field("float", 0.02, POS, "boundary layer of sig^p and of sat(sigma/delta)"),
    "sigma": Field("float", 3.2, ABOVE_ONE, "power of the reaching law"),
    "K0": Field("vec_n", 3.0, GAIN, "linear gain of the reaching law"),
    "K1": Field("vec_n", 0.003, GAIN, "gain of sig^r(zeta) in the surface"),
    "K2": Field("vec_n", 0.2, GAIN, "gain of sig^p(zeta) in the surface"),
    **_MODEL_FIELDS,
}


def _build_ftsmppc(ctx, g):
    f = ctx.f
    gains = FTSMPPCGains(ppf=ctx.ppf, p=f(g["p"]), r=f(g["r"]), k=f(g["k"]), delta=f(g["delta"]),
                         sigma=f(g["sigma"]), K0=f(g["K0"]), K1=f(g["K1"]), K2=f(g["K2"]), S=_scaling(ctx, g),
                         theta_nom=_model(ctx, g), tau_max=ctx.tau_max,
                         recovery_fraction=f(ctx.cfg["ppf"]["recovery_fraction"]))
    return FTSMPPC(ctx.arm, ctx.dt, recovery=ctx.cfg["ppf"]["recovery"]), gains


GCLFTC_SECTION = {
    "p": Field("float", 0.7, UNIT_OPEN, "fractional power p < 1 of the surface"),
    "r": Field("float", 2.3, ABOVE_ONE, "power r > 1 of the surface"),
    "delta": Field("float", 0.03, POS, "boundary layer of sig^p in the surface and of sig^alpha in the reaching law"),
    "Ka": Field("vec_n", 3.0, GAIN, "gain of sig^r(e) in the surface"),
    "Kb": Field("vec_n", 2.0, GAIN, "gain of sig^p(e) in the surface"),
    "alpha": Field("float", 0.5, UNIT_OPEN, "fixed-time power alpha < 1"),
    "beta": Field("float", 1.5, ABOVE_ONE, "fixed-time power beta > 1"),
    "k1": Field("float", 5.0, GAIN, "rate of the alpha term"),
    "k2": Field("float", 5.0, GAIN, "rate of the beta term"),
    "eps_gain": Field("float", 1e9, STIFF, "CHOICE borrowed from NCLPTC: multiplier of the data term (implicit step)"),
    "v_floor": Field("float", 1e-20, POS, "floor of V_eps under the power (alpha - 1)/2 < 0"),
    "gain_scaling": Field("str", "Lambda", ("none", "Lambda"),
                          "feedback gains as rates times the nominal inertia ('Lambda') or as torques per unit ('none')"),
    "k0": Field("vec_n", 100.0, GAIN0, "CHOICE borrowed from NCLPTC: damping floor [1/s] (0: off)"),
    "k0_dt_max": Field("float", 0.1, rng(0.0, 2.0, True), "k0 is used as min(k0, k0_dt_max / run.dt)"),
}


def _build_gclftc(ctx, g):
    f = ctx.f
    gains = GCLFTCGains(p=f(g["p"]), r=f(g["r"]), delta=f(g["delta"]), Ka=f(g["Ka"]), Kb=f(g["Kb"]),
                        k1=f(g["k1"]), k2=f(g["k2"]), k0=f(damping_floor(g["k0"], g["k0_dt_max"], ctx.dt, ctx.n)),
                        alpha=f(g["alpha"]), beta=f(g["beta"]), S=_scaling(ctx, g), v_floor=f(g["v_floor"]),
                        eps_gain=f(g["eps_gain"]), theta_hat0=ctx.theta_hat0, tau_max=ctx.tau_max,
                        learn=learning_gains(ctx))
    return GCLFTC(ctx.arm, ctx.dt, **window_options(ctx)), gains


def _slotine_section(composite: bool):
    sec = {
        "Lambda_e": Field("vec_n", 10.0, GAIN, "slope of the sliding surface s = e' + Lambda_e e [1/s]"),
        "KD": Field("vec_n", 100.0, GAIN, "feedback gain KD Lambda s [1/s]"),
        "Gamma": Field("float", 0.8, GAIN, "adaptation gain (times the nominal scale squared)"),
    }
    if composite:
        sec["kappa"] = Field("float", 1e9, STIFF, "gain of the prediction-error term (implicit step)")
    return sec


def _build_slotine(ctx, g, composite: bool, name: str):
    f = ctx.f
    gains = SlotineLiGains(Lambda_e=f(g["Lambda_e"]), KD=f(g["KD"]), Lambda=ctx.Lambda, theta_hat0=ctx.theta_hat0,
                           tau_max=ctx.tau_max, kappa=f(g["kappa"] if composite else 0.0),
                           learn=learning_gains(ctx, Gamma=g["Gamma"] * ctx.scale**2))
    return SlotineLi(ctx.arm, ctx.dt, composite=composite, name=name, **window_options(ctx)), gains


registry.register(registry.ControllerEntry(
    name="ftsmc", summary="fast terminal sliding mode control on a fixed nominal model (reconstruction of [39])",
    section=FTSMC_SECTION, build=_build_ftsmc, tuning=registry.MultiplierTuning(("k", "Ka", "Kb", "Kc"))))
registry.register(registry.ControllerEntry(
    name="ftsmppc", summary="FTSMC on the transformed error of the PPF (reconstruction of [37])",
    section=FTSMPPC_SECTION, build=_build_ftsmppc, tuning=registry.MultiplierTuning(("k", "K0", "K1", "K2"))))
registry.register(registry.ControllerEntry(
    name="gclftc", summary="composite learning with fixed-time rates (reconstruction of [19])",
    section=GCLFTC_SECTION, build=_build_gclftc, tuning=registry.MultiplierTuning(("Ka", "Kb", "k1", "k2")),
    uses_learning=True))
registry.register(registry.ControllerEntry(
    name="slotine_li", summary="Slotine-Li adaptive control",
    section=_slotine_section(False), build=lambda ctx, g: _build_slotine(ctx, g, False, "slotine_li"),
    tuning=registry.MultiplierTuning(("Lambda_e", "KD", "Gamma")), uses_learning=True))
registry.register(registry.ControllerEntry(
    name="composite_learning", summary="Pan & Yu's composite learning (Slotine-Li + prediction error)",
    section=_slotine_section(True), build=lambda ctx, g: _build_slotine(ctx, g, True, "composite_learning"),
    tuning=registry.MultiplierTuning(("Lambda_e", "KD", "Gamma")), uses_learning=True))
