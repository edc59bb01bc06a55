"""Configuration: TOML files read with the standard-library parser (tomllib, safe), checked
field by field *before* anything is compiled.

Every error is a :class:`ConfigError` naming the field path and the allowed range; the
command line turns it into one line on stderr and exit code 2. Unknown keys are errors.
"""
from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np


class ConfigError(ValueError):
    """A configuration problem: `field` is the dotted path, the message says what is allowed."""

    def __init__(self, field: str, msg: str):
        super().__init__(f"{field}: {msg}")
        self.field = field


# ----------------------------------------------------------------------------- schema
# A field spec: (kind, default, constraint). kind: 'float' | 'int' | 'str' | 'bool' |
# 'vec_n' (float or list of n floats) | 'vec' (list of floats, any length) | 'mat' | 'any'.
# constraint: None, a (lo, hi, lo_open, hi_open) range, or a tuple of allowed strings.
REQUIRED = object()
INF = math.inf


def _rng(lo=-INF, hi=INF, lo_open=False, hi_open=False):
    return ("range", lo, hi, lo_open, hi_open)


POS = _rng(0.0, INF, True)
NONNEG = _rng(0.0)
UNIT_OPEN = _rng(0.0, 1.0, True, True)
# Upper bounds of the gains. GAIN_MAX: the feedback and adaptation gains (k, mu, Gamma, KD,
# ...; the shipped configs use at most 100): beyond 1e6 a gain times a rate or a squared
# error leaves float32's useful range at any dt, so a larger value is a typo, not a tuning.
# STIFF_MAX: the gains of the implicit (backward-Euler) terms, c_eps and kappa, shipped at
# 1e9 on purpose (README). LAM_MAX: e^(lam/2e) enters omega's bound (sliding.omega_bound):
# lam = 100 already gives omega k ~ 1e8, and past lam ~ 480 it overflows float32.
GAIN_MAX = 1e6
STIFF_MAX = 1e12
LAM_MAX = 100.0
GAIN = _rng(0.0, GAIN_MAX, True)
GAIN0 = _rng(0.0, GAIN_MAX)  # a gain that may be 0 (the term off)
STIFF = _rng(0.0, STIFF_MAX, True)

SCHEMA: dict[str, dict[str, tuple]] = {
    "run": {
        "dt": ("float", 0.001, _rng(1e-5, 0.1)),
        "horizon": ("float", REQUIRED, _rng(0.0, 600.0, True)),
        # "auto": float64 if the environment variable JAX_ENABLE_X64 is true, else float32
        # (build.setup_dtype); "float32" / "float64" as written.
        "dtype": ("str", "auto", ("auto", "float32", "float64")),
        "record_every": ("int", 1, _rng(1, 10_000)),
        "seed": ("int", 0, _rng(0, 2**31 - 1)),
        "unroll": ("int", 1, _rng(1, 64)),
    },
    "arm": {
        "kind": ("str", "two_link", ("two_link", "mjcf")),
        "model": ("str", "", None),
        "m1": ("float", 1.0, POS), "m2": ("float", 0.5, POS),
        "l1": ("float", 0.5, POS), "l2": ("float", 0.5, POS),
        "lc1": ("float", 0.25, POS), "lc2": ("float", 0.25, POS),
        "I1": ("float", 1.0 * 0.25 / 12, POS), "I2": ("float", 0.5 * 0.25 / 12, POS),
        "f1": ("float", 0.2, NONNEG), "f2": ("float", 0.1, NONNEG),
        "g": ("float", 9.81, NONNEG),
    },
    "plant": {
        "kind": ("str", "closed_form", ("closed_form", "mjx")),
        "integrator": ("str", "rk4", ("rk4", "euler")),
    },
    "initial": {
        "e0": ("vec_n", REQUIRED, None),
        "qd0": ("vec_n", 0.0, None),
    },
    "reference": {
        "kind": ("str", REQUIRED, ("steps", "circle", "sines")),
        "times": ("vec", [], None), "levels": ("mat", [], None), "wn": ("float", 6.0, POS),
        "center": ("vec", [0.5, 0.3], None), "radius": ("float", 0.15, POS),
        "period": ("float", 4.0, POS), "phase": ("float", 0.0, None), "elbow": ("float", 1.0, (1.0, -1.0)),
        "offset": ("vec", [], None), "amp": ("mat", [], None), "freq": ("vec", [], None), "phases": ("mat", [], None),
    },
    "ppf": {
        "chi0": ("vec_n", REQUIRED, POS), "chi_inf": ("vec_n", REQUIRED, POS),
        "l": ("vec_n", REQUIRED, _rng(1.0, INF, True)), "T": ("vec_n", REQUIRED, POS),
        "vartheta": ("vec_n", REQUIRED, UNIT_OPEN),
    },
    "controller": {
        "name": ("str", "nclptc", ("nclptc", "ftsmc", "ftsmppc", "gclftc", "slotine_li", "composite_learning")),
        "compare": ("any", ["nclptc", "ftsmc", "ftsmppc", "gclftc", "slotine_li", "composite_learning"], None),
        "tau_max": ("vec_n", INF, POS),
        "Lambda": ("vec_n", REQUIRED, POS),
        "theta_nominal": ("vec", [], None),
    },
    "nclptc": {
        "k": ("vec_n", REQUIRED, GAIN), "lam": ("vec_n", REQUIRED, _rng(0.0, LAM_MAX, True)),
        "mu": ("vec_n", REQUIRED, GAIN),
        "omega": ("vec_n", 0.0, GAIN0), "omega_factor": ("float", 1.05, _rng(1.0, 1e3)),
        "Ts": ("vec_n", REQUIRED, POS), "delta": ("vec_n", 0.05, POS),
        "switch": ("str", "sat", ("sat", "tanh", "softsat")),
        "Tc": ("float", REQUIRED, POS), "eta": ("float", REQUIRED, UNIT_OPEN),
        "Gamma_s": ("vec_n", 1.0, GAIN), "k0": ("vec_n", 100.0, GAIN0),
        "K_r": ("vec_n", 0.0, GAIN0), "delta_r": ("vec_n", 1.0, POS),
        "kappa_cap": ("float", 0.5, _rng(0.0, 2.0, True)),
        # the damping floor per period: k0 is used as min(k0, k0_dt_max / run.dt), so a
        # longer period cannot push k0 dt towards the sampled-data limit (README, Robustness)
        "k0_dt_max": ("float", 0.1, _rng(0.0, 2.0, True)),
    },
    "learning": {
        "Gamma": ("float", REQUIRED, GAIN),
        "Gamma_scaling": ("str", "nominal_squared", ("nominal_squared", "identity")),
        "a": ("float", 20.0, GAIN), "t_d": ("float", 1.2, POS), "blocks": ("int", 12, _rng(1, 1000)),
        "T_e": ("float", REQUIRED, NONNEG), "freeze": ("str", "fixed", ("fixed", "best")),
        "sigma": ("float", 0.06, POS), "step": ("str", "implicit", ("implicit", "explicit")),
        "eps_gain": ("float", 1.0, STIFF), "v_floor": ("float", 1e-12, POS),
        "theta_hat0": ("vec", [], None), "box": ("float", 10.0, POS),
        "lower": ("str", "zero", ("zero", "symmetric")), "learn": ("bool", True, None),
        "monitor": ("bool", True, None), "eigh": ("str", "lapack", ("lapack", "jacobi")),
        "refresh": ("str", "step", ("step", "block")),
    },
    "ftsmc": {
        "p": ("float", 0.7, UNIT_OPEN), "r": ("float", 2.3, _rng(1.0, INF, True)), "k": ("float", 3.0, GAIN),
        "delta": ("float", 0.03, POS), "sigma": ("float", 2.5, _rng(1.0, INF, True)),
        "Ka": ("vec_n", 3.0, GAIN), "Kb": ("vec_n", 2.0, GAIN), "Kc": ("vec_n", 6.0, GAIN),
    },
    "ftsmppc": {
        "r": ("float", 2.8, _rng(1.0, INF, True)), "p": ("float", 0.9, UNIT_OPEN), "k": ("float", 3.0, GAIN),
        "sigma": ("float", 3.2, _rng(1.0, INF, True)), "delta": ("float", 0.02, POS),
        "K0": ("vec_n", 3.0, GAIN), "K1": ("vec_n", 0.003, GAIN), "K2": ("vec_n", 0.2, GAIN),
    },
    "gclftc": {
        "p": ("float", 0.7, UNIT_OPEN), "r": ("float", 2.3, _rng(1.0, INF, True)),
        "Ka": ("vec_n", 3.0, GAIN), "Kb": ("vec_n", 2.0, GAIN), "k1": ("float", 5.0, GAIN), "k2": ("float", 5.0, GAIN),
        "eps_gain": ("float", 1e9, STIFF),
    },
    "slotine_li": {"Lambda_e": ("vec_n", 10.0, GAIN), "KD": ("vec_n", 100.0, GAIN), "Gamma": ("float", 0.8, GAIN)},
    "composite_learning": {
        "Lambda_e": ("vec_n", 10.0, GAIN), "KD": ("vec_n", 100.0, GAIN), "Gamma": ("float", 0.8, GAIN),
        "kappa": ("float", 1e9, STIFF),
    },
    "tuning": {
        "iters": ("int", 30, _rng(1, 100_000)), "batch": ("int", 8, _rng(1, 1 << 20)),
        "heldout": ("int", 16, _rng(1, 1 << 20)), "lr": ("float", 0.05, POS), "clip": ("float", 1.0, POS),
        "grad_mode": ("str", "forward", ("forward", "reverse")),
        "blackbox_chunk": ("int", 1, _rng(1, 1 << 16)), "per_joint": ("bool", False, None),
        "tau_max": ("vec_n", INF, POS), "grad_surrogate": ("str", "softsat", ("softsat", "tanh", "none")), "e0_spread": ("float", 0.5, _rng(0.0, 1.0)),
        "payload_spread": ("float", 0.2, _rng(0.0, 0.9)), "Tc_floor": ("float", 0.3, POS),
        "horizon": ("float", 2.0, POS), "w_ise": ("float", 1.0, NONNEG), "w_effort": ("float", 1e-4, NONNEG),
        "w_tv": ("float", 1e-5, NONNEG), "w_barrier": ("float", 1e-3, NONNEG), "seed": ("int", 1, _rng(0, 2**31 - 1)),
    },
    "faults": {
        "d_amp": ("vec_n", 0.0, NONNEG), "d_freq": ("vec_n", 0.0, NONNEG), "d_phase": ("vec_n", 0.0, None),
        "d_bias": ("vec_n", 0.0, None), "noise_q": ("vec_n", 0.0, NONNEG), "noise_qd": ("vec_n", 0.0, NONNEG),
        "plant_tau_max": ("vec_n", INF, POS), "payload_time": ("float", INF, NONNEG),
        "payload_scale": ("float", 1.0, POS), "delay_steps": ("int", 0, _rng(0, 100)),
        "theta_hat0_scale": ("float", 0.0, NONNEG),
    },
    # the torque path of the real-time wrapper (realtime.py; ncptc realtime)
    "realtime": {
        "tau_max": ("vec_n", INF, POS),       # saturation [N m]; inf: controller.tau_max
        "rate_max": ("float", INF, POS),      # torque-rate limit [N m/s]; inf: off
        "max_bad_steps": ("int", 20, _rng(1, 1_000_000)),  # consecutive non-finite steps before a fault
        "deadline": ("float", 0.0, _rng(0.0, 1.0)),  # [s]; 0: the control period
    },
}

# The only fields where inf is a value (no torque limit, the payload never changes); every
# other number must be finite, and nan is never accepted.
INF_OK = {"controller.tau_max", "tuning.tau_max", "faults.plant_tau_max", "faults.payload_time",
          "realtime.tau_max", "realtime.rate_max"}

OPTIONAL_SECTIONS = {"realtime", "tuning", "ftsmc", "ftsmppc", "gclftc", "slotine_li", "composite_learning", "faults", "nclptc", "learning"}


def _fmt_range(c):
    _, lo, hi, lo_open, hi_open = c
    return f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"


def _check_number(field, v, c):
    if c is None:
        return
    if c[0] == "range":
        _, lo, hi, lo_open, hi_open = c
        ok = (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
        if not ok or (isinstance(v, float) and math.isnan(v)):
            raise ConfigError(field, f"{v!r} is out of range; allowed {_fmt_range(c)}")
    elif v not in c:
        raise ConfigError(field, f"{v!r} is not allowed; choose one of {list(c)}")


def _is_num(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_finite(field, v):
    """nan is never a value; inf only in the INF_OK fields (TOML writes both as floats)."""
    x = float(v)
    if math.isnan(x) or (math.isinf(x) and field.split("[")[0] not in INF_OK):
        raise ConfigError(field, f"{x!r} is not a finite number")


def _check_all_finite(field, a):
    for idx in np.ndindex(a.shape):
        _check_finite(field + "".join(f"[{i}]" for i in idx), a[idx])


def _coerce(field, kind, v, c, n):
    if kind == "float":
        if not _is_num(v):
            raise ConfigError(field, f"expected a number, got {type(v).__name__} {v!r}")
        v = float(v)
        _check_finite(field, v)
        _check_number(field, v, c)
        return v
    if kind == "int":
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(field, f"expected an integer, got {type(v).__name__} {v!r}")
        _check_number(field, v, c)
        return v
    if kind == "str":
        if not isinstance(v, str):
            raise ConfigError(field, f"expected a string, got {type(v).__name__} {v!r}")
        _check_number(field, v, c)
        return v
    if kind == "bool":
        if not isinstance(v, bool):
            raise ConfigError(field, f"expected true or false, got {v!r}")
        return v
    if kind == "vec_n":
        if _is_num(v):
            v = [float(v)] * n
        if not isinstance(v, list) or not all(_is_num(x) for x in v):
            raise ConfigError(field, f"expected a number or a list of {n} numbers, got {v!r}")
        if len(v) != n:
            raise ConfigError(field, f"expected {n} values (one per joint), got {len(v)}")
        for i, x in enumerate(v):
            _check_finite(f"{field}[{i}]", x)
            _check_number(f"{field}[{i}]", float(x), c)
        return np.asarray(v, dtype=np.float64)
    if kind == "vec":
        if not isinstance(v, list) or not all(_is_num(x) for x in v):
            raise ConfigError(field, f"expected a list of numbers, got {v!r}")
        a = np.asarray(v, dtype=np.float64)
        _check_all_finite(field, a)
        return a
    if kind == "mat":
        if not isinstance(v, list) or not all(isinstance(r, list) and all(_is_num(x) for x in r) for r in v):
            raise ConfigError(field, f"expected a list of lists of numbers, got {v!r}")
        if v and len({len(r) for r in v}) != 1:
            raise ConfigError(field, "rows must all have the same length")
        a = np.asarray(v, dtype=np.float64)
        _check_all_finite(field, a)
        return a
    return v


def arm_dof(raw: dict) -> int:
    """Degrees of freedom of the configured arm (reads the MJCF's nv; no regressor built)."""
    arm = raw.get("arm", {})
    if not isinstance(arm, dict):
        raise ConfigError("arm", "must be a table")
    if arm.get("kind", "two_link") == "two_link":
        return 2
    if arm.get("kind") != "mjcf":
        raise ConfigError("arm.kind", f"{arm.get('kind')!r} is not allowed; choose one of ['two_link', 'mjcf']")
    model = arm.get("model", "")
    if not isinstance(model, str) or not model:
        raise ConfigError("arm.model", "required for kind = 'mjcf': a shipped model name ('vp6242', 'panda', "
                          "'two_link') or a path to an MJCF file")
    from ncptc_jax.models.arm import _model_from

    try:
        m, _, _ = _model_from(model)
    except FileNotFoundError as exc:
        raise ConfigError("arm.model", str(exc)) from None
    except ValueError as exc:
        raise ConfigError("arm.model", f"MuJoCo could not load it: {exc}") from None
    return int(m.nv)


def validate(raw: dict) -> dict:
    """Check a parsed TOML dict against SCHEMA and the relations between fields.

    Returns a new dict of sections with defaults filled in and vectors as float64 arrays.
    Raises ConfigError on the first problem.
    """
    if not isinstance(raw, dict):
        raise ConfigError("<root>", "the config must be a TOML table")
    for sec in raw:
        if sec not in SCHEMA:
            raise ConfigError(sec, f"unknown section; allowed: {sorted(SCHEMA)}")
    n = arm_dof(raw)
    out: dict[str, dict[str, Any]] = {}
    for sec, fields in SCHEMA.items():
        given = raw.get(sec)
        if given is None:
            if sec not in OPTIONAL_SECTIONS and any(d is REQUIRED for _, d, _ in fields.values()):
                raise ConfigError(sec, "section is missing")
            given = {}
        if not isinstance(given, dict):
            raise ConfigError(sec, "must be a table")
        for key in given:
            if key not in fields:
                raise ConfigError(f"{sec}.{key}", f"unknown key; allowed: {sorted(fields)}")
        res = {}
        for key, (kind, default, c) in fields.items():
            field = f"{sec}.{key}"
            if key in given:
                res[key] = _coerce(field, kind, given[key], c, n)
            elif default is REQUIRED:
                if sec in OPTIONAL_SECTIONS and sec not in raw:
                    res[key] = None
                else:
                    raise ConfigError(field, "missing required field")
            else:
                res[key] = _coerce(field, kind, default, c, n)
        out[sec] = res
    out["n"] = n
    _check_relations(out)
    return out


def _check_relations(c: dict) -> None:
    n = c["n"]
    r = c["run"]
    steps = r["horizon"] / r["dt"]
    if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
        raise ConfigError("run.horizon", f"must be a whole number of steps of run.dt = {r['dt']:g}")
    if round(steps) % r["record_every"]:
        raise ConfigError("run.record_every", f"must divide the number of steps ({round(steps)})")
    p = c["ppf"]
    for i in range(n):
        if not p["chi_inf"][i] < p["chi0"][i]:
            raise ConfigError(f"ppf.chi_inf[{i}]", f"must be < ppf.chi0[{i}] = {p['chi0'][i]:g}; got {p['chi_inf'][i]:g}")
    e0 = c["initial"]["e0"]
    for i in range(n):
        lo, hi = (-p["vartheta"][i], 1.0) if e0[i] >= 0 else (-1.0, p["vartheta"][i])
        if not lo * p["chi0"][i] < e0[i] < hi * p["chi0"][i]:
            raise ConfigError(f"initial.e0[{i}]", f"{e0[i]:g} is outside the initial bounds; allowed "
                              f"({lo * p['chi0'][i]:g}, {hi * p['chi0'][i]:g}) (eq. 9 with e0 {'>=' if e0[i] >= 0 else '<'} 0)")
    ref = c["reference"]
    if ref["kind"] == "steps":
        t, lv = ref["times"], ref["levels"]
        if lv.ndim != 2 or lv.shape != (len(t) + 1, n):
            raise ConfigError("reference.levels", f"must be {len(t) + 1} rows (len(times) + 1) of {n} values; got shape {lv.shape}")
        if len(t) and (np.any(t <= 0) or np.any(np.diff(t) <= 0)):
            raise ConfigError("reference.times", "must be positive and increasing")
    elif ref["kind"] == "circle":
        if n != 2 or c["arm"]["kind"] != "two_link":
            raise ConfigError("reference.kind", "'circle' needs the 2-link arm (arm.kind = 'two_link')")
        if ref["center"].shape != (2,):
            raise ConfigError("reference.center", "must be 2 numbers [x, y]")
        reach = c["arm"]["l1"] + c["arm"]["l2"]
        inner = abs(c["arm"]["l1"] - c["arm"]["l2"])
        dist = float(np.linalg.norm(ref["center"]))
        if not (inner < dist - ref["radius"] and dist + ref["radius"] < reach):
            raise ConfigError("reference.radius", f"the circle leaves the workspace; need {inner:g} < |center| - radius and |center| + radius < {reach:g}")
    else:
        K = len(ref["freq"])
        if ref["offset"].shape != (n,):
            raise ConfigError("reference.offset", f"must be {n} values")
        for key in ("amp", "phases"):
            if ref[key].shape != (n, K):
                raise ConfigError(f"reference.{key}", f"must be {n} rows of {K} values (len(freq)); got shape {ref[key].shape}")
    if c["controller"]["name"] is not None:
        ctrl_needed = {c["controller"]["name"]} | set(c["controller"]["compare"] or [])
    else:
        ctrl_needed = set()
    allowed = SCHEMA["controller"]["name"][2]
    comp = c["controller"]["compare"]
    if not isinstance(comp, list) or not all(isinstance(x, str) and x in allowed for x in comp) or not comp:
        raise ConfigError("controller.compare", f"must be a non-empty list drawn from {list(allowed)}")
    if ctrl_needed & {"nclptc", "gclftc", "composite_learning"}:
        for sec in ("learning",):
            if c[sec]["Gamma"] is None:
                raise ConfigError(sec, "section is missing (needed by the learning controllers)")
        if c["learning"]["T_e"] > r["horizon"]:
            raise ConfigError("learning.T_e", f"must be <= run.horizon = {r['horizon']:g}")
    if "nclptc" in ctrl_needed:
        g = c["nclptc"]
        if g["k"] is None:
            raise ConfigError("nclptc", "section is missing (needed by controller 'nclptc')")
        for i in range(n):
            iota = g["lam"][i] / (1.0 + g["mu"][i])
            if not iota > 1.0:
                raise ConfigError(f"nclptc.lam[{i}]", f"must satisfy lam > 1 + mu = {1 + g['mu'][i]:g} (iota = lam/(1+mu) > 1); got {g['lam'][i]:g}")
            den = g["k"][i] * (iota - 1.0)
            bound = (1.0 / den if den > 0 else INF) + math.exp(g["lam"][i] / (2 * math.e)) / g["k"][i]
            if not math.isfinite(g["omega_factor"] * bound):
                raise ConfigError(f"nclptc.k[{i}]", f"omega's bound 1/(k(iota-1)) + e^(lam/2e)/k is not finite "
                                  f"(k = {g['k'][i]:g}, iota - 1 = {iota - 1:g})")
            if g["omega"][i] != 0.0 and g["omega"][i] < bound:
                raise ConfigError(f"nclptc.omega[{i}]", f"must be >= 1/(k(iota-1)) + e^(lam/2e)/k = {bound:.6g} (or 0 for omega_factor x bound); got {g['omega'][i]:g}")
    if c["arm"]["kind"] == "two_link":  # an MJCF arm's parameter count is checked in build (it loads the arm)
        from ncptc_jax.models.two_link import PARAM_NAMES

        m = len(PARAM_NAMES)
        for field, what in (("learning.theta_hat0", "zeros"), ("controller.theta_nominal", "the true parameters' orders of magnitude")):
            sec, key = field.split(".")
            v = c[sec][key]
            if v is not None and len(v) and len(v) != m:
                raise ConfigError(field, f"must have {m} values (the 2-link parameters {', '.join(PARAM_NAMES)}) "
                                  f"or be empty for {what}; got {len(v)}")
    if c["plant"]["kind"] == "mjx" and c["faults"]["payload_time"] != INF:
        raise ConfigError("faults.payload_time", "payload changes are supported on the closed-form plant only")


def check_controller(name, field: str = "controller") -> str:
    """`name` if it is a controller (SCHEMA's controller.name choices), else ConfigError.
    For the command line's --controller / --controllers, before anything is built."""
    allowed = list(SCHEMA["controller"]["name"][2])
    if name not in allowed:
        raise ConfigError(field, f"unknown controller {name!r}; allowed: {allowed}")
    return name


def config_warnings(cfg: dict, controllers=None) -> list[str]:
    """Warnings for a validated config: values that are allowed but have no effect.

    controllers: the controllers that will run (default controller.name and
    controller.compare). Each warning is one line `FIELD: why`; the command line prints
    them to stderr and `ncptc run` records them in metrics.json under `warnings`. Checks
    of a value given explicitly (omega_factor) read cfg["_raw"], set by :func:`load`.
    """
    cc = cfg["controller"]
    if controllers is None:
        controllers = [cc["name"], *(cc["compare"] or [])]
    out = []
    g = cfg["nclptc"]
    raw_nc = (cfg.get("_raw") or {}).get("nclptc", {})
    if "nclptc" in controllers and g["k"] is not None:
        auto = [i for i in range(cfg["n"]) if g["omega"][i] == 0.0]
        if auto:
            out.append(f"nclptc.k: no effect on joint(s) {auto}, where nclptc.omega = 0 (automatic omega = "
                       f"omega_factor x (1/(k(iota-1)) + e^(lam/2e)/k)): the gain omega k / Ts of phi (eq. 28) "
                       f"is then omega_factor x (1/(iota-1) + e^(lam/2e)) / Ts whatever k is; give nclptc.omega "
                       f"to make k count")
        k0 = np.asarray(g["k0"], float)
        capped = [i for i in range(cfg["n"]) if k0[i] * cfg["run"]["dt"] > g["k0_dt_max"] * (1 + 1e-12)]
        if capped:
            out.append(f"nclptc.k0: capped at nclptc.k0_dt_max / run.dt = {g['k0_dt_max'] / cfg['run']['dt']:g} "
                       f"1/s on joint(s) {capped} (k0 dt <= {g['k0_dt_max']:g}; the configured {k0.max():g} at "
                       f"dt = {cfg['run']['dt']:g} s would be k0 dt = {k0.max() * cfg['run']['dt']:g})")
        if not auto and "omega_factor" in raw_nc:
            out.append("nclptc.omega_factor: no effect, nclptc.omega is given for every joint "
                       "(omega_factor scales the automatic omega only)")
    return out


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def read_raw(path, _depth=0) -> dict:
    """Parse a TOML config; a top-level `base = "other.toml"` (relative to this file) is
    read first and this file's tables are merged over it (fault configs use this)."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            raw = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError("<file>", f"{path}: no such file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("<file>", f"{path}: not valid TOML ({exc})") from None
    if "base" in raw:
        b = raw.pop("base")
        if not isinstance(b, str):
            raise ConfigError("base", "must be a path (string) to another config")
        if _depth > 4:
            raise ConfigError("base", "too many nested base configs")
        raw = _merge(read_raw(path.parent / b, _depth + 1), raw)
    return raw


def load(path) -> dict:
    """Read and validate a TOML config file. Raises ConfigError (also for unreadable files)."""
    raw = read_raw(path)
    cfg = validate(raw)
    cfg["_raw"] = raw
    cfg["_path"] = str(path)
    return cfg
