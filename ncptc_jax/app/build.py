"""From a validated config to a runnable (Scenario, RolloutParams): the only place where
config fields become arrays. Everything numeric ends up as a traced leaf of RolloutParams;
only structure (n, m, dt, steps, options) goes into the static Scenario."""
from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ncptc_jax.controllers import registry
from ncptc_jax.controllers.base import WithBias
from ncptc_jax.models import plants
from ncptc_jax.laws import references
from ncptc_jax.sim import rollout
from ncptc_jax.models import two_link
from ncptc_jax.app.config import ConfigError
from ncptc_jax.laws.ppf import PPFParams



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
    if r["kind"] == "fourier":
        return references.FourierReference(f(r["offset"]), f(r["a"]), f(r["b"]), f(2 * math.pi * r["base_freq"]))
    return references.SinesReference(f(r["offset"]), f(r["amp"]), f(r["freq"]), f(r["phases"]))


def make_ppf(cfg, dtype):
    p = cfg["ppf"]
    return PPFParams(**{k: jnp.asarray(p[k], dtype) for k in ("chi0", "chi_inf", "l", "T", "vartheta")},
                     t0=jnp.zeros_like(jnp.asarray(p["chi0"], dtype)))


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


def make_controller(name, cfg, arm, theta_true, dtype):
    """(controller, gains) of the registered controller `name` (ConfigError for any other):
    its registry entry's builder, given its own validated table and a BuildContext of the
    shared ones."""
    entry = registry.get(name)
    m = arm.m
    f = lambda v: jnp.asarray(v, dtype)
    cc = cfg["controller"]
    lc = cfg["learning"]
    theta0 = theta_hat0(cfg, theta_true, m) if lc["Gamma"] is not None else np.zeros(m)
    scale = nominal_scale(cfg, theta_true, m)
    if entry.uses_learning and lc["Gamma"] is not None and lc["bias_terms"]:
        # n constant-torque parameters after the arm's (WithBias, docs/method.md §12.23)
        arm = WithBias(arm)
        theta0 = np.concatenate([theta0, np.zeros(arm.n)])
        scale = np.concatenate([scale, np.full(arm.n, lc["bias_scale"])])
        m = arm.m
    ctx = registry.BuildContext(cfg=cfg, arm=arm, n=arm.n, m=m, dt=cfg["run"]["dt"], dtype=dtype,
                                ppf=make_ppf(cfg, dtype), Lambda=f(cc["Lambda"]), tau_max=f(cc["tau_max"]),
                                scale=scale, theta_hat0=f(theta0))
    return entry.build(ctx, cfg[name])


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
    scn = rollout.Scenario(plant=plant, controller=ctrl, dt=run["dt"], steps=steps, record_every=run["record_every"],
                           delay=cfg["faults"]["delay_steps"])
    ref = make_reference(cfg, dtype)
    q_d0 = np.asarray(references.derivatives(ref, jnp.asarray(0.0, dtype))[0])
    q0 = jnp.asarray(q_d0 + cfg["initial"]["e0"], dtype)
    qd0 = jnp.asarray(cfg["initial"]["qd0"], dtype)
    fc = cfg["faults"]
    f = lambda v: jnp.asarray(v, dtype)
    faults = rollout.Faults(**{k: f(fc[k]) for k in rollout.Faults._fields})
    params = rollout.RolloutParams(gains=gains, plant_params=plant_params, plant_params_after=after, ref=ref, q0=q0,
                                   qd0=qd0, ppf=make_ppf(cfg, dtype), faults=faults, key=jax.random.PRNGKey(run["seed"]))
    # Tf_bound: a predefined bound on the identification (and hence convergence) time, from
    # the controller's registry entry (NCLPTC: T_s + T_c + T_e with freeze = "fixed"); None
    # where the controller has none.
    entry = registry.get(name)
    Tf_bound = entry.time_bound(cfg) if entry.time_bound is not None else None
    names = getattr(arm, "param_names", tuple(f"theta{i + 1}" for i in range(arm.m)))
    # the payload change as the rollout makes it: plant_params_after = theta * payload_scale
    # for the closed-form plant, none for MJX (config: payload changes need the closed form)
    pt, ps = float(fc["payload_time"]), float(fc["payload_scale"])
    changes = cfg["plant"]["kind"] == "closed_form" and math.isfinite(pt) and ps != 1.0
    theta_after = np.asarray(theta_true, dtype=np.float64) * ps if changes else None
    return Built(scenario=scn, params=params, arm=arm, theta=np.asarray(theta_true), param_names=names, dtype=dtype,
                 Tf_bound=Tf_bound, theta_after=theta_after, payload_time=pt if changes else math.inf)
