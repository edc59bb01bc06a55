"""From a validated config to a runnable (Scenario, RolloutParams): the only place where
config fields become arrays. Everything numeric ends up as a traced leaf of RolloutParams;
only structure (n, m, dt, steps, options) goes into the static Scenario."""
from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ncptc_jax.controllers import baselines
from ncptc_jax.laws import learning
from ncptc_jax.controllers import nclptc
from ncptc_jax.models import plants
from ncptc_jax.laws import references
from ncptc_jax.sim import rollout
from ncptc_jax.models import two_link
from ncptc_jax.app.config import SCHEMA, ConfigError, check_controller
from ncptc_jax.laws.ppf import PPFParams
from ncptc_jax.laws.sliding import NFPTSMGains, omega_bound

CONTROLLERS = SCHEMA["controller"]["name"][2]  # the config's list: one source of truth


class Built(NamedTuple):
    scenario: rollout.Scenario
    params: rollout.RolloutParams
    arm: Any
    theta: np.ndarray  # true parameters, (m,)
    param_names: tuple
    dtype: Any
    Tf_bound: float
    # the payload fault (faults.payload_time / payload_scale): the true parameters in force
    # from payload_time on, theta * payload_scale ((m,) float64), and that time; None and
    # inf where the parameters never change. For an MJCF arm theta are its base parameters,
    # linear in the masses, first mass moments, inertias and damping that the payload
    # scales (plants.scale_payload), so they scale by the same factor.
    theta_after: Any = None
    payload_time: float = math.inf


X64_TRUE = ("1", "true", "t", "yes", "y", "on")


def env_x64() -> bool:
    """True if the environment variable JAX_ENABLE_X64 is set to a true value (1, true, yes,
    on, t, y; any case)."""
    import os

    return os.environ.get("JAX_ENABLE_X64", "").strip().lower() in X64_TRUE


def resolve_dtype(name: str) -> str:
    """run.dtype -> "float32" | "float64". "auto" (the default) is float64 when the
    environment variable JAX_ENABLE_X64 is true (`env_x64`), else float32: one switch,
    `JAX_ENABLE_X64=1 ncptc run ...`, gives a float64 run. Only the environment variable
    counts, not jax.config's jax_enable_x64 flag, which a program may flip for its own
    reasons (the test suite turns it on globally; arm.py uses it locally) without asking for
    float64 runs. "float32" / "float64" are taken as written, whatever the environment."""
    if name == "auto":
        return "float64" if env_x64() else "float32"
    return name


def setup_dtype(cfg) -> Any:
    if resolve_dtype(cfg["run"]["dtype"]) == "float64":
        jax.config.update("jax_enable_x64", True)
        return jnp.float64
    return jnp.float32


NOMINAL_FROM_CONFIG = "config"
NOMINAL_FROM_PLANT = "true_plant_parameters_1_sig_fig"


def nominal_model_source(cfg) -> tuple[str, str]:
    """Where the controllers' nominal model (`nominal_scale`: the model-based baselines'
    feed-forward, the Gamma scaling and projection box of the learning ones) comes from:
    (key for metrics.json, one line for the command line). "config" when
    controller.theta_nominal is given; else "true_plant_parameters_1_sig_fig": the true
    parameters of the [arm] rounded to one significant figure, so that editing [arm] changes
    the controllers' model too."""
    nom = cfg["controller"]["theta_nominal"]
    if nom is not None and len(nom):
        return NOMINAL_FROM_CONFIG, "controller.theta_nominal: from the config"
    return NOMINAL_FROM_PLANT, ("controller.theta_nominal: defaults to the true plant parameters rounded to one "
                                "significant figure (set controller.theta_nominal to decouple)")


def make_arm(cfg):
    """(arm, theta_true (m,) float64, plant)."""
    a = cfg["arm"]
    if a["kind"] == "two_link":
        phys = two_link.TwoLinkPhysical(a["m1"], a["m2"], a["l1"], a["l2"], a["lc1"], a["lc2"], a["I1"], a["I2"],
                                  a["f1"], a["f2"], a["g"])
        arm = two_link.TwoLinkArm(l1=a["l1"], l2=a["l2"])
        theta = two_link.theta_from_physical(phys)
        return arm, theta, phys
    from ncptc_jax.models.arm import load_arm

    arm = load_arm(a["model"])
    return arm, np.asarray(arm.theta_base), None


def one_sig_fig(x):
    """Round each entry to one significant figure (the 'order of magnitude' a user knows)."""
    x = np.asarray(x, dtype=np.float64)
    out = np.zeros_like(x)
    nz = np.abs(x) > 1e-12
    e = np.floor(np.log10(np.abs(x[nz])))
    out[nz] = np.round(x[nz] / 10**e) * 10**e
    return out


def make_reference(cfg, dtype):
    r = cfg["reference"]
    f = lambda v: jnp.asarray(v, dtype)
    if r["kind"] == "steps":
        return references.StepReference(f(r["times"]), f(r["levels"]), f(r["wn"]))
    if r["kind"] == "circle":
        a = cfg["arm"]
        return references.CircleReference(f(r["center"]), f(r["radius"]), f(2 * math.pi / r["period"]), f(r["phase"]),
                                 f(a["l1"]), f(a["l2"]), f(r["elbow"]))
    return references.SinesReference(f(r["offset"]), f(r["amp"]), f(r["freq"]), f(r["phases"]))


def make_ppf(cfg, dtype):
    p = cfg["ppf"]
    return PPFParams(*(jnp.asarray(p[k], dtype) for k in ("chi0", "chi_inf", "l", "T", "vartheta")))


def learning_gains(cfg, scale, dtype, m):
    lc = cfg["learning"]
    f = lambda v: jnp.asarray(v, dtype)
    if lc["Gamma_scaling"] == "nominal_squared":
        Gamma = lc["Gamma"] * scale**2
    else:
        Gamma = lc["Gamma"] * np.ones(m)
    upper = lc["box"] * np.maximum(scale, 1e-6)
    lower = np.zeros(m) if lc["lower"] == "zero" else -upper
    nc = cfg["nclptc"]
    Tc = nc["Tc"] if nc["Tc"] is not None else 0.8
    eta = nc["eta"] if nc["eta"] is not None else 0.5
    return learning.LearningGains(f(Gamma), f(lc["a"]), f(lc["T_e"]), f(lc["sigma"]), f(scale), f(lower), f(upper),
                           f(Tc), f(eta), f(lc["v_floor"]), f(lc["eps_gain"]))


def theta_hat0(cfg, theta_true, m):
    th0 = cfg["learning"]["theta_hat0"]
    scale = cfg["faults"]["theta_hat0_scale"]
    if th0 is not None and len(th0):
        if len(th0) != m:
            raise ConfigError("learning.theta_hat0", f"must have {m} values, got {len(th0)}")
        return np.asarray(th0)
    return scale * np.asarray(theta_true)  # 0 by default (the paper); a model-mismatch fault otherwise


def nominal_scale(cfg, theta_true, m):
    """(m,) positive parameter scale: |controller.theta_nominal|, or the true parameters to
    one significant figure when it is empty; zeros become 1e-3. ConfigError if
    theta_nominal does not have the arm's m (base) parameters (for an MJCF arm the count
    is known only once the arm is loaded, so this is where it is checked, before any jit)."""
    nom = cfg["controller"]["theta_nominal"]
    if nom is not None and len(nom):
        if len(nom) != m:
            raise ConfigError("controller.theta_nominal", f"must have {m} values (the arm's base parameters) "
                              f"or be empty; got {len(nom)}")
        scale = np.asarray(nom)
    else:
        scale = one_sig_fig(np.abs(theta_true))
    return np.where(np.abs(scale) > 0, np.abs(scale), 1e-3)


def damping_floor(cfg, n):
    """(n,) the damping floor k0 in use: nclptc.k0 capped per period, min(k0, k0_dt_max /
    run.dt) (a named departure, docs/method.md §12.4): at the shipped 1 ms, k0 = 100 s^-1 is
    k0 dt = 0.1 exactly and unchanged; at 5 ms it becomes 20 s^-1 instead of k0 dt = 0.5,
    which diverged within 85 ms on Case 1."""
    nc = cfg["nclptc"]
    k0 = np.broadcast_to(np.asarray(nc["k0"] if nc["k0"] is not None else 100.0, float), (n,))
    return np.minimum(k0, nc["k0_dt_max"] / cfg["run"]["dt"])


def make_controller(name, cfg, arm, theta_true, dtype):
    """(controller, gains) for one of CONTROLLERS; ConfigError for any other name."""
    check_controller(name)
    n, m, dt = arm.n, arm.m, cfg["run"]["dt"]
    f = lambda v: jnp.asarray(v, dtype)
    cc = cfg["controller"]
    scale = nominal_scale(cfg, theta_true, m)
    Lam, tau_max = f(cc["Lambda"]), f(cc["tau_max"])
    lc = cfg["learning"]
    theta0 = f(theta_hat0(cfg, theta_true, m)) if lc["Gamma"] is not None else f(np.zeros(m))
    if name == "nclptc":
        g = cfg["nclptc"]
        k, lam, mu = g["k"], g["lam"], g["mu"]
        bound = np.asarray(omega_bound(k, lam, mu))
        omega = np.where(g["omega"] > 0, g["omega"], g["omega_factor"] * bound)
        smc = NFPTSMGains(f(k), f(lam), f(mu), f(omega), f(g["Ts"]), f(g["delta"]))
        gains = nclptc.NCLPTCGains(make_ppf(cfg, dtype), smc, f(g["Tc"]), f(g["eta"]), f(g["Gamma_s"]), Lam, f(damping_floor(cfg, n)),
                               f(g["K_r"]), f(g["delta_r"]), f(g["kappa_cap"]), tau_max, theta0,
                               learning_gains(cfg, scale, dtype, m))
        ctrl = nclptc.NCLPTC(arm, dt, t_d=lc["t_d"], blocks=lc["blocks"], switch=g["switch"], learning_step=lc["step"],
                         freeze=lc["freeze"], learn=lc["learn"], monitor=lc["monitor"],
                         eigh=lc["eigh"], refresh=lc["refresh"])
        return ctrl, gains
    if name == "ftsmc":
        g = cfg["ftsmc"]
        gains = baselines.FTSMCGains(f(g["p"]), f(g["r"]), f(g["k"]), f(g["delta"]), f(g["sigma"]), f(g["Ka"]), f(g["Kb"]),
                             f(g["Kc"]), Lam, f(scale), tau_max)
        return baselines.FTSMC(arm, dt), gains
    if name == "ftsmppc":
        g = cfg["ftsmppc"]
        gains = baselines.FTSMPPCGains(make_ppf(cfg, dtype), f(g["r"]), f(g["p"]), f(g["k"]), f(g["sigma"]), f(g["delta"]),
                               f(g["K0"]), f(g["K1"]), f(g["K2"]), Lam, f(scale), tau_max)
        return baselines.FTSMPPC(arm, dt), gains
    lg = learning_gains(cfg, scale, dtype, m)
    nc = cfg["nclptc"]
    k0 = damping_floor(cfg, n)
    if name == "gclftc":
        g = cfg["gclftc"]
        gains = baselines.GCLFTCGains(f(g["p"]), f(g["r"]), f(cfg["ftsmc"]["delta"]), f(g["Ka"]), f(g["Kb"]), f(g["k1"]),
                              f(g["k2"]), f(k0), f(np.ones(n)), Lam, f(nc["kappa_cap"]), f(g["eps_gain"]), theta0,
                              tau_max, lg)
        return baselines.GCLFTC(arm, dt, t_d=lc["t_d"], blocks=lc["blocks"], freeze=lc["freeze"], eigh=lc["eigh"],
                        refresh=lc["refresh"]), gains
    g = cfg[name]  # slotine_li or composite_learning (the name was checked above)
    lg = lg._replace(Gamma=f(g["Gamma"] * scale**2))
    kappa = g.get("kappa", 0.0) if name == "composite_learning" else 0.0
    gains = baselines.SlotineLiGains(f(g["Lambda_e"]), f(g["KD"]), Lam, theta0, tau_max, f(kappa), lg)
    ctrl = baselines.SlotineLi(arm, dt, composite=(name == "composite_learning"), t_d=lc["t_d"], blocks=lc["blocks"],
                       freeze=lc["freeze"], name=name, eigh=lc["eigh"],
                       refresh=lc["refresh"])
    return ctrl, gains


def make_plant(cfg, arm, phys, dtype):
    """(plant, params) for the closed form (params = theta) or MJX (params = mjx.Model)."""
    if cfg["plant"]["kind"] == "closed_form":
        return plants.ClosedFormPlant(arm, cfg["plant"]["integrator"]), None
    from ncptc_jax.models.mjcf import mjx_plant

    return mjx_plant(arm, cfg, phys, dtype)


def build(cfg, controller: str | None = None) -> Built:
    dtype = setup_dtype(cfg)
    name = controller or cfg["controller"]["name"]
    arm, theta_true, phys = make_arm(cfg)
    ctrl, gains = make_controller(name, cfg, arm, theta_true, dtype)
    plant, plant_params = make_plant(cfg, arm, phys, dtype)
    if plant_params is None:
        plant_params = jnp.asarray(theta_true, dtype)
        after = plant_params * cfg["faults"]["payload_scale"]
    else:
        after = plant_params
    run = cfg["run"]
    steps = int(round(run["horizon"] / run["dt"]))
    scn = rollout.Scenario(plant, ctrl, run["dt"], steps, run["record_every"], cfg["faults"]["delay_steps"])
    ref = make_reference(cfg, dtype)
    q_d0 = np.asarray(references.derivatives(ref, jnp.asarray(0.0, dtype))[0])
    q0 = jnp.asarray(q_d0 + cfg["initial"]["e0"], dtype)
    qd0 = jnp.asarray(cfg["initial"]["qd0"], dtype)
    fc = cfg["faults"]
    f = lambda v: jnp.asarray(v, dtype)
    faults = rollout.Faults(f(fc["d_amp"]), f(fc["d_freq"]), f(fc["d_phase"]), f(fc["d_bias"]), f(fc["noise_q"]),
                       f(fc["noise_qd"]), f(fc["plant_tau_max"]), f(fc["payload_time"]))
    params = rollout.RolloutParams(gains, plant_params, after, ref, q0, qd0, make_ppf(cfg, dtype), faults,
                              jax.random.PRNGKey(run["seed"]))
    # Tf_bound: NCLPTC's predefined-time bound T_f <= T_s + T_c + T_e on the identification
    # (and hence convergence) time. None where no such bound exists: the other controllers
    # have none, and with learning.freeze = "best" the excitation window is the best-excited
    # one seen so far, taken at a data-dependent time (any block end, also after the
    # configured T_e), so T_s + T_c + T_e from the configured T_e is not a bound. (A NaN from
    # a missing T_s / T_c / T_e also becomes None in metrics.json.)
    Tf_bound = None
    if name == "nclptc" and cfg["learning"]["freeze"] == "fixed":
        nc = cfg["nclptc"]
        Ts = float(np.max(nc["Ts"])) if nc["Ts"] is not None else float("nan")
        Tc = float(nc["Tc"]) if nc["Tc"] is not None else float("nan")
        T_e = float(cfg["learning"]["T_e"]) if cfg["learning"]["T_e"] is not None else float("nan")
        Tf_bound = Ts + Tc + T_e
    names = getattr(arm, "param_names", tuple(f"theta{i + 1}" for i in range(arm.m)))
    # the payload change as the rollout makes it: plant_params_after = theta * payload_scale
    # for the closed-form plant, none for MJX (config: payload changes need the closed form)
    pt, ps = float(fc["payload_time"]), float(fc["payload_scale"])
    changes = cfg["plant"]["kind"] == "closed_form" and math.isfinite(pt) and ps != 1.0
    theta_after = np.asarray(theta_true, dtype=np.float64) * ps if changes else None
    return Built(scn, params, arm, np.asarray(theta_true), names, dtype, Tf_bound, theta_after,
                 pt if changes else math.inf)
