"""NCLPTC: the paper's controller, assembled from ppf, sliding, control and learning."""
from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ncptc_jax.laws import learning
from ncptc_jax.laws import references
from ncptc_jax.laws.torque import nclptc_torque
from ncptc_jax.controllers import registry
from ncptc_jax.controllers.base import StepInfo, damping_floor, learning_gains, window_options
from ncptc_jax.controllers.registry import (GAIN, GAIN0, LAM_MAX, POS, REQUIRED, UNIT_OPEN, ConfigError, Field,
                                           rng)
from ncptc_jax.laws.ppf import PPFParams, bounds_from_initial_error, reinit_outside
from ncptc_jax.laws.sliding import NFPTSMGains, omega_bound, sliding


class NCLPTCGains(NamedTuple):
    """All traced numbers of NCLPTC.

    ppf: PPFParams;  smc: NFPTSMGains;  Tc, eta: scalars of kappa(s) (eq. 35) and of the learning
    law's kappa_eps (eq. 27; learning.epsilon_gain): one home for both;
    Gamma_s: (n,) weights in V_s = s^2/(2 Gamma_s);  Lambda: (n,) nominal inertia [kg m^2];
    k0: (n,) damping floor [1/s];  K_r: (n,) robust gain [N m];  delta_r: (n,) its boundary
    layer in sigma [rad/s];  kappa_cap: scalar, cap of kappa*dt;  tau_max: (n,) torque limit;
    theta_hat0: (m,) initial estimate;  learn: LearningGains;  recovery_fraction: scalar, where
    the error starts in a restarted performance function (recovery 'reinit').
    """

    ppf: PPFParams
    smc: NFPTSMGains
    Tc: jax.Array
    eta: jax.Array
    Gamma_s: jax.Array
    Lambda: jax.Array
    k0: jax.Array
    K_r: jax.Array
    delta_r: jax.Array
    kappa_cap: jax.Array
    tau_max: jax.Array
    theta_hat0: jax.Array
    learn: learning.LearningGains
    recovery_fraction: jax.Array


class NCLPTCState(NamedTuple):
    theta_hat: jax.Array  # (m,)
    d_lo: jax.Array  # (n,)
    d_hi: jax.Array  # (n,)
    filt: learning.FilterState
    exc: learning.ExcitationState
    chi0: jax.Array  # (n,) chi(t0) of the performance function in use (ppf.chi0 until a restart)
    t_ppf: jax.Array  # (n,) its time origin t0 (0 until a restart)


@dataclasses.dataclass(frozen=True)
class NCLPTC:
    """Static structure of NCLPTC.

    arm: the arm protocol (regressor);  dt: control period [s];  t_d: window [s];
    blocks: K of the excitation ring;  switch: 'sat' | 'tanh' | 'softsat';  switch_width: the
    half-width r of softsat's transition (_numerics.soft_sat; the tuner's surrogate);  learning_step:
    'implicit' | 'explicit';  freeze: 'fixed' | 'best';  learn: False freezes theta_hat
    (pure predefined-time control with a fixed model);  monitor: compute lambda_min each step;
    eigh: 'lapack' | 'jacobi', the eigensolver of the learning step (linalg);  monitor_eigh:
    'auto' | 'jacobi' | 'lapack', the monitor's lambda_min solver (learning.excitation_step;
    auto: fused Jacobi sweeps for m <= 16);  refresh: 'step' (Theta_bar follows the
    window every step, eq. 25) | 'block' (refreshed once per excitation block, with the
    learning step's eigendecomposition: no eigensolve in the other steps; learning.py);
    recovery: 'reinit' (a joint whose error leaves its bounds gets a restarted performance
    function, ppf.reinit_outside) | 'none' (the paper's).
    """

    arm: Any
    dt: float
    t_d: float = 1.2
    blocks: int = 12
    switch: str = "sat"
    learning_step: str = "implicit"
    freeze: str = "fixed"
    learn: bool = True
    monitor: bool = True
    eigh: str = "lapack"
    refresh: str = "step"
    recovery: str = "reinit"
    monitor_eigh: str = "auto"
    name: str = "nclptc"
    learns: bool = True
    switch_width: float = 0.5

    @property
    def block_steps(self) -> int:
        return learning.block_steps(self.t_d, self.blocks, self.dt)

    def init(self, g: NCLPTCGains, t0, q0, qd0, ref) -> NCLPTCState:
        q_d, _, _ = references.derivatives(ref, t0)
        d_lo, d_hi = bounds_from_initial_error(g.ppf, q0 - q_d)
        filt = learning.filter_init(self.arm, q0, qd0)
        exc = learning.excitation_init(self.arm.m, self.blocks, q0.dtype)
        return NCLPTCState(theta_hat=g.theta_hat0, d_lo=d_lo, d_hi=d_hi, filt=filt, exc=exc, chi0=g.ppf.chi0,
                           t_ppf=jnp.zeros_like(g.ppf.chi0))

    def step(self, g: NCLPTCGains, st: NCLPTCState, t, q, qd, ref):
        arm, dt = self.arm, self.dt
        with jax.named_scope("nclptc_sliding"):
            pp = g.ppf._replace(chi0=st.chi0, t0=st.t_ppf)
            if self.recovery == "reinit":
                pp, _ = reinit_outside(pp, st.d_lo, st.d_hi, t, q - references.derivatives(ref, t)[0],
                                       g.recovery_fraction)
            sl = sliding(pp, g.smc, st.d_lo, st.d_hi, ref, t, q, qd, self.switch, self.switch_width)
        with jax.named_scope("nclptc_regressor"):
            Y = arm.regressor(q, qd, sl.qd_r, sl.qdd_r)
            Y1, Y2 = learning.split_regressor(arm, q, qd)
            filt = learning.filter_advance(g.learn.a, dt, st.filt, Y1, Y2)
            Wf = learning.filtered_regressor(g.learn.a, filt, Y1)
        with jax.named_scope("nclptc_learning"):
            exc = learning.excitation_step(g.learn, st.exc, Wf, filt.tauf, t, dt, self.block_steps,
                                    self.freeze, self.monitor, self.monitor_eigh, refresh=self.refresh,
                                    step_eigh=self.eigh)
            if self.learn:
                theta_hat, _ = learning.composite_update(g.learn, st.theta_hat, exc.Theta_bar, exc.N_bar, Y,
                                                  sl.sigma, dt, self.learning_step, self.eigh,
                                                  (exc.U, exc.s) if self.refresh == "block" else None,
                                                  Tc=g.Tc, eta=g.eta)
            else:
                theta_hat = st.theta_hat
        with jax.named_scope("nclptc_torque"):
            tau, _ = nclptc_torque(Y, theta_hat, sl.sigma, sl.s, g.Gamma_s, g.Tc, g.eta, g.Lambda, g.k0,
                                   g.K_r, g.delta_r, g.kappa_cap, g.tau_max, dt)
        filt = learning.filter_commit(filt, tau)
        info = StepInfo(theta_hat, exc.lam_bar, exc.ie_time)
        return tau, st._replace(theta_hat=theta_hat, filt=filt, exc=exc, chi0=pp.chi0, t_ppf=pp.t0), info


# ----------------------------------------------------------------------------- registry entry
SECTION = {
    "k": Field("vec_n", REQUIRED, GAIN, "k of the NFPTSM surface and of phi (eq. 28); no effect while omega = 0"),
    "lam": Field("vec_n", REQUIRED, rng(0.0, LAM_MAX, True), "lambda of the NFPTSM surface; iota = lam/(1+mu) > 1"),
    "mu": Field("vec_n", REQUIRED, GAIN, "mu of the NFPTSM surface"),
    "omega": Field("vec_n", 0.0, GAIN0, "omega >= 1/(k(iota-1)) + e^(lam/2e)/k; 0: omega_factor x that bound"),
    "omega_factor": Field("float", 1.05, rng(1.0, 1e3), "the automatic omega as a multiple of its bound"),
    "Ts": Field("vec_n", REQUIRED, POS, "predefined time T_s of the sliding phase [s]"),
    "delta": Field("vec_n", 0.05, POS, "boundary layer of the switch sat(zeta/delta)"),
    "switch": Field("str", "sat", ("sat", "tanh", "softsat"), "the switch of the reaching law"),
    "Tc": Field("float", REQUIRED, POS, "predefined time T_c of kappa(s) (eq. 35) and of the learning law's eps term [s]"),
    "eta": Field("float", REQUIRED, UNIT_OPEN, "exponent eta of kappa(s) and of the eps term"),
    "Gamma_s": Field("vec_n", 1.0, GAIN, "weights of V_s = s^2/(2 Gamma_s)"),
    "k0": Field("vec_n", 100.0, GAIN0, "damping floor k0 [1/s] (docs/method.md §12.4)"),
    "K_r": Field("vec_n", 0.0, GAIN0, "robust term gain [N m] (0: off)"),
    "delta_r": Field("vec_n", 1.0, POS, "boundary layer of the robust term in sigma [rad/s]"),
    "kappa_cap": Field("float", 0.5, rng(0.0, 2.0, True), "cap of kappa(s) dt"),
    # the damping floor per period: k0 is used as min(k0, k0_dt_max / run.dt), so a longer
    # period cannot push k0 dt towards the sampled-data limit (README, Robustness)
    "k0_dt_max": Field("float", 0.1, rng(0.0, 2.0, True), "k0 is used as min(k0, k0_dt_max / run.dt)"),
}


def build(ctx, g):
    """(NCLPTC, NCLPTCGains) from the validated `[nclptc]` table `g` (registry.BuildContext ctx)."""
    f = ctx.f
    k, lam, mu = g["k"], g["lam"], g["mu"]
    bound = np.asarray(omega_bound(k, lam, mu))
    omega = np.where(g["omega"] > 0, g["omega"], g["omega_factor"] * bound)
    smc = NFPTSMGains(k=f(k), lam=f(lam), mu=f(mu), omega=f(omega), Ts=f(g["Ts"]), delta=f(g["delta"]))
    gains = NCLPTCGains(ppf=ctx.ppf, smc=smc, Tc=f(g["Tc"]), eta=f(g["eta"]), Gamma_s=f(g["Gamma_s"]),
                        Lambda=ctx.Lambda, k0=f(damping_floor(g["k0"], g["k0_dt_max"], ctx.dt, ctx.n)),
                        K_r=f(g["K_r"]), delta_r=f(g["delta_r"]), kappa_cap=f(g["kappa_cap"]), tau_max=ctx.tau_max,
                        theta_hat0=ctx.theta_hat0, learn=learning_gains(ctx),
                        recovery_fraction=f(ctx.cfg["ppf"]["recovery_fraction"]))
    lc = ctx.cfg["learning"]
    ctrl = NCLPTC(ctx.arm, ctx.dt, switch=g["switch"], learning_step=lc["step"], learn=lc["learn"],
                  monitor=lc["monitor"], recovery=ctx.cfg["ppf"]["recovery"], **window_options(ctx))
    return ctrl, gains


def _bound(k, lam, mu):
    iota = lam / (1.0 + mu)
    den = k * (iota - 1.0)
    return (1.0 / den if den > 0 else math.inf) + math.exp(lam / (2 * math.e)) / k, iota


def check(cfg, g):
    """The predefined-time constraints, iota = lam/(1+mu) > 1 and omega >= its bound, per joint."""
    for i in range(cfg["n"]):
        bound, iota = _bound(g["k"][i], g["lam"][i], g["mu"][i])
        if not iota > 1.0:
            raise ConfigError(f"nclptc.lam[{i}]", f"must satisfy lam > 1 + mu = {1 + g['mu'][i]:g} (iota = lam/(1+mu) > 1); got {g['lam'][i]:g}")
        if not math.isfinite(g["omega_factor"] * bound):
            raise ConfigError(f"nclptc.k[{i}]", f"omega's bound 1/(k(iota-1)) + e^(lam/2e)/k is not finite "
                              f"(k = {g['k'][i]:g}, iota - 1 = {iota - 1:g})")
        if g["omega"][i] != 0.0 and g["omega"][i] < bound:
            raise ConfigError(f"nclptc.omega[{i}]", f"must be >= 1/(k(iota-1)) + e^(lam/2e)/k = {bound:.6g} (or 0 for omega_factor x bound); got {g['omega'][i]:g}")


def warn(cfg, g):
    """Values that are allowed but have no effect (one line each, `FIELD: why`)."""
    out = []
    raw = (cfg.get("_raw") or {}).get("nclptc", {})
    auto = [i for i in range(cfg["n"]) if g["omega"][i] == 0.0]
    if auto:
        out.append(f"nclptc.k: no effect on joint(s) {auto}, where nclptc.omega = 0 (automatic omega = "
                   f"omega_factor x (1/(k(iota-1)) + e^(lam/2e)/k)): the gain omega k / Ts of phi (eq. 28) "
                   f"is then omega_factor x (1/(iota-1) + e^(lam/2e)) / Ts whatever k is; give nclptc.omega "
                   f"to make k count")
    k0 = np.asarray(g["k0"], float)
    dt = cfg["run"]["dt"]
    capped = [i for i in range(cfg["n"]) if k0[i] * dt > g["k0_dt_max"] * (1 + 1e-12)]
    if capped:
        out.append(f"nclptc.k0: capped at nclptc.k0_dt_max / run.dt = {g['k0_dt_max'] / dt:g} "
                   f"1/s on joint(s) {capped} (k0 dt <= {g['k0_dt_max']:g}; the configured {k0.max():g} at "
                   f"dt = {dt:g} s would be k0 dt = {k0.max() * dt:g})")
    if not auto and "omega_factor" in raw:
        out.append("nclptc.omega_factor: no effect, nclptc.omega is given for every joint "
                   "(omega_factor scales the automatic omega only)")
    return out


def time_bound(cfg):
    """NCLPTC's predefined-time bound T_f <= T_s + T_c + T_e on the identification (and hence
    convergence) time, with learning.freeze = 'fixed'. None with freeze = 'best': the window
    is then the best-excited one seen so far, taken at a data-dependent time (any block end,
    also after the configured T_e), so T_s + T_c + T_e is not a bound; None with freeze =
    'never' (the window is never frozen)."""
    if cfg["learning"]["freeze"] != "fixed":
        return None
    g = cfg["nclptc"]
    return float(np.max(g["Ts"])) + float(g["Tc"]) + float(cfg["learning"]["T_e"])


# Upper bounds of each excess (the default of TuneSpec.caps; `caps_for` widens one to 4x a
# configured value above it): they keep every tuned gain finite and inside the config's
# ranges (gains <= 1e6, lam <= 100; with mu <= 6.05 and iota <= 4.001, lam <= 28.3, so
# omega's bound e^{lam/2e}/k stays below 1e6 for k >= k_min).
CAPS = {"k": 1e4, "mu": 6.0, "lam": 3.0, "omega": 1e4, "Tc": 100.0, "Gamma": 1e4, "K_r": 1e3}


def capped_exp(u, cap):
    """An excess over a floor from its log u, softly bounded: 1 / (e^{-u} + 1/cap), i.e.
    e^u (to 1 + e^u/cap) well below the cap, cap as u -> inf; finite with finite derivatives
    for every u."""
    return 1.0 / (jnp.exp(-jnp.clip(u, -60.0, 60.0)) + 1.0 / cap)


def log_excess(y, cap=math.inf):
    """The inverse of capped_exp (NumPy): u with capped_exp(u, cap) = y, for y in (0, cap)
    (y floored at 1e-12, capped at cap (1 - 1e-9))."""
    y = np.minimum(np.maximum(np.asarray(y, dtype=np.float64), 1e-12), cap * (1 - 1e-9))
    return -np.log(1.0 / y - 1.0 / cap)


class PredefinedTimeTuning:
    """NCLPTC's tuning map (docs/method.md §13): unconstrained u -> gains that satisfy the
    predefined-time constraints *by construction* at every iterate. Each u is the log of a
    gain's excess over its floor, so a step du is a relative change of that excess, the
    same on every scale (E(u) = capped_exp(u, CAPS[name]) ~ e^u below its cap):

        k     = k_min + E(u_k)
        mu    = mu_min + E(u_mu)
        lam   = (1 + mu) (1 + iota_margin_min + E(u_lam))  ->  iota = lam/(1+mu) > 1
        omega = bound(k, lam, mu) + E(u_omega)              ->  omega >= 1/(k(iota-1)) + e^{lam/2e}/k
        Tc    = Tc_floor + E(u_Tc)                          ->  Tc >= the user's floor
        Gamma = Gamma_0 E(u_Gamma)   (a multiplier of the configured per-parameter Gamma)
        K_r   = K_r0 E(u_K_r)        (with spec.tune_K_r: a multiplier of the configured (n,)
                                      robust gain, which must be > 0: the start and the unit)

    k acts on the loop only through omega k (the gain of phi, laws/sliding.py), and the
    omega bound is omega k >= 1/(iota - 1) + e^{lam/2e}, free of k: (k, omega) -> (c k,
    omega / c) is the same controller: u has one redundant direction (k E(u_omega) constant).
    With spec.k_fixed (tuning.tune_k = false) u has no k and k is the configured value
    (static; joint-averaged without per_joint, like every scalar gain of this map).

    The caps keep every gain finite and inside the config's ranges for any u. spec: the tuner's TuneSpec
    (k_min, mu_min, iota_margin_min, Tc_floor; per_joint: k, mu, lam, omega one per joint
    (n,), else one shared scalar each; gamma: 'scalar', one multiplier, or 'diagonal', one
    per estimated parameter (m,))."""

    names = ("k", "mu", "lam", "omega", "Tc", "Gamma", "K_r")

    def names_for(self, spec) -> tuple:
        """The names of u under `spec`: without k where spec.k_fixed holds it, with K_r only
        where spec.tune_K_r tunes it."""
        return tuple(n for n in self.names if not (n == "k" and spec.k_fixed)
                     and not (n == "K_r" and not spec.tune_K_r))

    def excesses(self, gains, spec) -> dict:
        """The configured gains' excess over each floor (NumPy; joint-averaged without
        per_joint)."""
        smc = gains.smc
        red = (lambda x: np.asarray(x, np.float64)) if spec.per_joint else (lambda x: float(np.mean(x)))
        k, mu, lam, om = red(smc.k), red(smc.mu), red(smc.lam), red(smc.omega)
        iota = lam / (1 + mu)
        bound = np.asarray(omega_bound(k, lam, mu), np.float64)
        return {"k": k - spec.k_min, "mu": mu - spec.mu_min, "lam": iota - 1 - spec.iota_margin_min,
                "omega": om - bound, "Tc": float(gains.Tc) - spec.Tc_floor, "Gamma": 1.0, "K_r": 1.0}

    def caps_for(self, gains, spec) -> tuple:
        """TuneSpec.caps for these configured gains: CAPS, each widened to 4x the configured
        excess where that is larger (so u0 reproduces the configured controller)."""
        ex = self.excesses(gains, spec)
        return tuple((k, float(max(CAPS[k], 4.0 * float(np.max(ex[k]))))) for k in self.names)

    def init_u(self, gains, spec):
        ex = self.excesses(gains, spec)
        C = dict(spec.caps) if spec.caps else CAPS
        keys = [key for key in self.names_for(spec) if key in ("k", "mu", "lam", "omega")]
        out = {key: log_excess(ex[key], C[key]) for key in keys}
        out = {key: (v.tolist() if spec.per_joint else float(v)) for key, v in out.items()}
        out["Tc"] = float(log_excess(ex["Tc"], C["Tc"]))
        m = int(np.shape(gains.learn.Gamma)[0])
        g1 = float(log_excess(1.0, C["Gamma"]))  # the multiplier 1
        out["Gamma"] = [g1] * m if spec.gamma == "diagonal" else g1
        if spec.tune_K_r:
            out["K_r"] = float(log_excess(1.0, C["K_r"]))  # the multiplier 1
        return out

    def constrained(self, u, spec):
        C = dict(spec.caps) if spec.caps else CAPS
        E = lambda key: capped_exp(u[key], C[key])
        if spec.k_fixed:
            kf = np.asarray(spec.k_fixed, np.float64)
            k = jnp.asarray(kf if spec.per_joint else float(np.mean(kf)), jnp.result_type(u["Tc"]))
        else:
            k = spec.k_min + E("k")
        mu = spec.mu_min + E("mu")
        lam = (1.0 + mu) * (1.0 + spec.iota_margin_min + E("lam"))
        omega = omega_bound(k, lam, mu) + E("omega")
        Tc = spec.Tc_floor + E("Tc")
        out = dict(k=k, mu=mu, lam=lam, omega=omega, Tc=Tc, Gamma=E("Gamma"))
        if spec.tune_K_r:
            out["K_r"] = E("K_r")  # a multiplier of the configured K_r
        return out

    def apply(self, gains, u, spec):
        c = self.constrained(u, spec)
        dt = gains.smc.k.dtype
        full = lambda v: jnp.broadcast_to(jnp.asarray(v, dt), gains.smc.k.shape)  # scalar or (n,)
        smc = gains.smc._replace(k=full(c["k"]), mu=full(c["mu"]), lam=full(c["lam"]), omega=full(c["omega"]))
        learn = gains.learn._replace(Gamma=gains.learn.Gamma * c["Gamma"].astype(dt))
        K_r = gains.K_r * c["K_r"].astype(dt) if "K_r" in c else gains.K_r
        return gains._replace(smc=smc, Tc=c["Tc"].astype(dt), learn=learn, K_r=K_r)

    def margins(self, u, spec):
        """(omega_margin, iota_margin), the smallest over the joints."""
        c = self.constrained(u, spec)
        iota = c["lam"] / (1 + c["mu"])
        om = c["omega"] - (1.0 / (c["k"] * (iota - 1.0)) + jnp.exp(c["lam"] / (2 * math.e)) / c["k"])
        return float(jnp.min(om)), float(jnp.min(iota - 1.0))

    def write_config(self, raw, values, name, section):
        # k, mu, lam, omega are per-joint fields that also accept one number for every joint;
        # learning.Gamma one number or one per parameter
        raw["nclptc"].update(k=values["k"], mu=values["mu"], lam=values["lam"],
                             omega=values["omega"], Tc=values["Tc"])
        raw["nclptc"].pop("omega_factor", None)
        g0 = np.asarray(raw["learning"]["Gamma"], np.float64)
        g = g0 * np.asarray(values["Gamma"], np.float64)
        raw["learning"]["Gamma"] = float(g) if g.ndim == 0 else g.tolist()
        if "K_r" in values:
            kr = np.asarray(raw["nclptc"]["K_r"], np.float64) * float(values["K_r"])
            raw["nclptc"]["K_r"] = float(kr) if kr.ndim == 0 else kr.tolist()
        return raw


ENTRY = registry.register(registry.ControllerEntry(
    name="nclptc", summary="the paper's NCLPTC: PPF, NFPTSM, composite learning with interval excitation",
    section=SECTION, build=build, tuning=PredefinedTimeTuning(), uses_learning=True, check=check,
    warnings=warn, time_bound=time_bound))
