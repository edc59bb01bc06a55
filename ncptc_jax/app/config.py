"""Configuration: TOML files read with the standard-library parser (tomllib, safe), checked
field by field *before* anything is compiled.

Every error is a :class:`ConfigError` naming the field path and the allowed range; the
command line turns it into one line on stderr and exit code 2. Unknown keys are errors.
"""
from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ncptc_jax import controllers as _controllers  # registers the library's controllers
from ncptc_jax.controllers import registry
from ncptc_jax.controllers.registry import (GAIN, GAIN0, GAIN_MAX, INF, LAM_MAX, NONNEG, POS, REQUIRED, STIFF,  # noqa: F401
                                           STIFF_MAX, UNIT_OPEN, ConfigError, Field)
from ncptc_jax.controllers.registry import rng as _rng
from ncptc_jax.laws import learning, ppf

# the tuning methods (tune/search.py), in the order `ncptc tune` runs them by default
TUNING_METHODS = ("gradient", "random", "cma_es")

# ----------------------------------------------------------------------------- schema
# A field spec: (kind, default, constraint) or a registry.Field (the same three and a doc
# line). kind: 'float' | 'int' | 'str' | 'bool' | 'vec_n' (float or list of n floats) |
# 'vec' (list of floats, any length) | 'mat' | 'any'. constraint: None, a (lo, hi, lo_open,
# hi_open) range, or a tuple of allowed strings. 'float_or_vec': one number, or a list of
# numbers whose length is checked where it is known (learning.Gamma: one per parameter). The common tables are here; each
# controller's table is its registry entry's `section` (SCHEMA below merges them).
COMMON: dict[str, dict[str, tuple]] = {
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
        # MJX plant: "scan" = the library's RK4 around mjx.forward (one copy of the forward
        # dynamics in the compiled step, plants.rk4_scan); "mjx" = mjx.step (four copies)
        "mjx_rk4": ("str", "scan", ("scan", "mjx")),
    },
    "initial": {
        "e0": ("vec_n", REQUIRED, None),
        "qd0": ("vec_n", 0.0, None),
    },
    "reference": {
        "kind": ("str", REQUIRED, ("steps", "circle", "sines", "fourier")),
        "times": ("vec", [], None), "levels": ("mat", [], None), "wn": ("float", 6.0, POS),
        "center": ("vec", [0.5, 0.3], None), "radius": ("float", 0.15, POS),
        "period": ("float", 4.0, POS), "phase": ("float", 0.0, None), "elbow": ("float", 1.0, (1.0, -1.0)),
        "offset": ("vec", [], None), "amp": ("mat", [], None), "freq": ("vec", [], None), "phases": ("mat", [], None),
        # kind = "fourier" (references.FourierReference): velocity amplitudes a, b (n, L) [rad/s]
        # of harmonics 1..L of base_freq [Hz] about `offset`; `ncptc excite` writes them
        "a": ("mat", [], None), "b": ("mat", [], None), "base_freq": ("float", 0.5, _rng(1e-3, 100.0)),
    },
    # `ncptc excite` (tune/excite.py): a Fourier reference optimised for interval excitation
    "excite": {
        "harmonics": ("int", 5, _rng(1, 50)),          # L, the number of harmonics
        "base_freq": ("float", 0.5, _rng(1e-3, 100.0)),  # [Hz]; the period 1/base_freq should fit the window
        "iters": ("int", 300, _rng(0, 100_000)),
        "lr": ("float", 0.03, POS),
        "seed": ("int", 0, _rng(0, 2**31 - 1)),
        "objective": ("str", "a_optimal", ("a_optimal", "lambda_min", "cond")),
        "sample_dt": ("float", 0.005, _rng(1e-5, 0.1)),  # [s] sampling of the window in the optimisation
        # joint limits kept at every iterate: positions [rad] (empty: the MJCF joint range where
        # the joint is limited, else offset -/+ q_span), speeds [rad/s], accelerations [rad/s^2]
        "q_min": ("vec", [], None), "q_max": ("vec", [], None), "q_span": ("float", 0.8, POS),
        "qd_max": ("vec_n", 2.0, POS), "qdd_max": ("vec_n", 15.0, POS),
        # the reference's centre [rad]; empty: the configured reference's offset, or its q_d(0)
        "offset": ("vec", [], None),
    },
    "ppf": {
        "chi0": ("vec_n", REQUIRED, POS), "chi_inf": ("vec_n", REQUIRED, POS),
        "l": ("vec_n", REQUIRED, _rng(1.0, INF, True)), "T": ("vec_n", REQUIRED, POS),
        "vartheta": ("vec_n", REQUIRED, UNIT_OPEN),
        # after an error leaves its bounds: "reinit" restarts the performance function of
        # that joint from the current error (ppf.reinit_outside, docs/method.md §12.21);
        # "none" is the paper's (the clamped transform, no position feedback outside)
        "recovery": ("str", "reinit", ppf.RECOVERY),
        "recovery_fraction": ("float", 0.5, UNIT_OPEN),  # where the error starts in the new bounds
    },
    "controller": {
        # choices and default: the registered controllers (SCHEMA fills them in)
        "name": ("str", "nclptc", None),
        "compare": ("any", None, None),
        "tau_max": ("vec_n", INF, POS),
        "Lambda": ("vec_n", REQUIRED, POS),
        "theta_nominal": ("vec", [], None),
    },
    "learning": {
        # one number for every parameter, or one per estimated parameter (the tuner writes
        # a diagonal Gamma this way); times theta_nominal^2 with Gamma_scaling = "nominal_squared"
        "Gamma": ("float_or_vec", REQUIRED, GAIN),
        "Gamma_scaling": ("str", "nominal_squared", ("nominal_squared", "identity")),
        "a": ("float", 20.0, GAIN), "t_d": ("float", 1.2, POS), "blocks": ("int", 12, _rng(1, 1000)),
        "T_e": ("float", REQUIRED, NONNEG), "freeze": ("str", "fixed", ("fixed", "best", "never")),
        "sigma": ("float", 0.06, POS), "step": ("str", "implicit", ("implicit", "explicit")),
        "eps_gain": ("float", 1.0, STIFF), "v_floor": ("float", 1e-12, POS),
        "theta_hat0": ("vec", [], None), "box": ("float", 10.0, POS),
        "lower": ("str", "zero", ("zero", "symmetric")), "learn": ("bool", True, None),
        "monitor": ("bool", True, None), "eigh": ("str", "lapack", ("lapack", "jacobi")),
        # the monitor's lambda_min solver (learning.excitation_step): "auto" = the fused
        # Jacobi sweeps for m <= 16, LAPACK above, and LAPACK in the real-time wrapper
        # (realtime.RealTimeController: one environment, one library call at a time)
        "monitor_eigh": ("str", "auto", ("auto", "jacobi", "lapack")),
        "refresh": ("str", "step", ("step", "block")),
        # n constant-torque parameters appended to the learning controllers' regressor
        # (controllers.base.WithBias, docs/method.md §12.23): the constant part of a
        # disturbance is learnt as a torque instead of biasing the arm's parameters
        "bias_terms": ("bool", False, None),
        "bias_scale": ("float", 1.0, POS),  # [N m] their nominal scale (Gamma, box, IE normalisation)
    },
    "tuning": {
        # the budget of every method, in forward-rollout equivalents (tune/search.py): a
        # training rollout is 1, a gradient of the batch B x its measured cost ratio
        "budget": ("float", 1280.0, _rng(1.0, 1e9)), "batch": ("int", 8, _rng(1, 1 << 20)),
        "heldout": ("int", 16, _rng(1, 1 << 20)),
        "methods": ("any", list(TUNING_METHODS), None),
        # the gradient tuner: screening points (scrambled Sobol, box of half-width
        # screen_radius in the tuning map's log coordinates), then adam from the best
        # `starts` at once, halving them every `rung` iterations
        "screen": ("int", 16, _rng(0, 1 << 16)), "screen_radius": ("float", 2.0, _rng(0.0, 20.0)),
        "starts": ("int", 1, _rng(1, 1024)), "rung": ("int", 4, _rng(1, 100_000)),
        # the gradient tuner evaluates its iterates' training cost every eval_every iterations
        # (and at each halving and the last), choosing among the evaluated ones
        "eval_every": ("int", 1, _rng(1, 100_000)),
        # a descent whose best training cost has not improved over `patience` evaluated
        # iterates restarts from the best unused start of finite cost (0: never)
        "patience": ("int", 0, _rng(0, 100_000)),
        "lr": ("float", 0.1, POS), "clip": ("float", 1.0, POS),
        # 'auto': forward or reverse mode by the number of variables (tune/tuner.py: plan_gradient)
        "grad_mode": ("str", "auto", ("auto", "forward", "reverse")),
        # reverse mode's nested checkpointing depth (sim/rollout.py: nested_scan); 'auto': the
        # smallest depth whose residuals fit grad_memory_mb
        "checkpoint": ("any", "auto", None), "grad_memory_mb": ("float", 2048.0, _rng(1.0, 1e7)),
        # FRE of one gradient per batch member; 0: measured in the run (loop.calibrate)
        "grad_cost": ("float", 0.0, _rng(0.0, 1e4)),
        "grad_surrogate": ("str", "softsat", ("softsat", "tanh", "none")),
        # its half-width; a list narrows it in stages over each descent (equal shares of the
        # descent's iterations, in order): a wide switch is smooth, a narrow one close to sat
        "surrogate_width": ("float_or_vec", 0.5, _rng(0.0, 1.0, True)),
        # the black boxes' step size in the same coordinates (random search u0 + sigma N(0, I),
        # CMA-ES's initial sigma)
        "sigma": ("float", 0.7, POS),
        "blackbox_chunk": ("int", 1, _rng(1, 1 << 16)), "per_joint": ("bool", False, None),
        # NCLPTC: false holds the configured k and tunes omega alone (k acts only through omega k,
        # so (k, omega) has one redundant dimension; docs/tuning.md)
        "tune_k": ("bool", True, None),
        # the training and held-out batches split over every local device: 'auto' where
        # more than one device divides both batch sizes (tune/loop.py: shard_devices)
        "shard": ("str", "auto", ("auto", "on", "off")),
        # NCLPTC's Gamma: 'scalar' one multiplier, 'diagonal' one per estimated parameter
        "gamma": ("str", "scalar", ("scalar", "diagonal")),
        # the gains tuned.toml holds: "best", the lowest training cost of the methods run whose
        # best candidate kept every held-out rollout finite (of all of them where none did);
        # "gradient", the gradient tuner's (docs/method.md §13)
        "select": ("str", "best", ("best", "gradient")),
        "tau_max": ("vec_n", INF, POS), "e0_spread": ("float", 0.5, _rng(0.0, 1.0)),
        "payload_spread": ("float", 0.2, _rng(0.0, 0.9)), "Tc_floor": ("float", 0.3, POS),
        "horizon": ("float", 2.0, POS), "w_ise": ("float", 1.0, NONNEG), "w_effort": ("float", 1e-4, NONNEG),
        "w_tv": ("float", 1e-5, NONNEG), "w_barrier": ("float", 1e-3, NONNEG),
        # identification-aware cost: the mean squared relative error of the parameters at the
        # end of the rollout, the same averaged from T_f = T_s + T_c + T_e on (NCLPTC with
        # learning.freeze = 'fixed'; over window_samples evenly spaced samples and the end),
        # and the integral of the depth of bound violations
        "w_param": ("float", 0.0, NONNEG), "w_param_window": ("float", 0.0, NONNEG),
        "window_samples": ("int", 50, _rng(1, 100_000)), "w_violation": ("float", 0.0, NONNEG),
        "seed": ("int", 1, _rng(0, 2**31 - 1)),
        # the batches: "spread", initial errors x U(1 - e0_spread, 1) and payload x U(1 +- payload_spread);
        # "sweep", rows of the config's [sweep] distributions (every input it samples, noise and
        # disturbances included) drawn as `ncptc sweep --seed tuning.seed` draws them: training rows
        # 0..batch-1, held-out rows batch..batch+heldout-1 (tune/loop.py: sweep_batches); a
        # certificate refuses that seed (tune/certify.py)
        "distribution": ("str", "spread", ("spread", "sweep")),
        # the tail term: w_tail x the mean of the barrier over the tail_fraction of the batch
        # with the smallest margins (a CVaR, tune/tuner.py: tail_terms), so the gradient sees the
        # near-violations of the worst rollouts and not the batch mean alone
        "w_tail": ("float", 0.0, NONNEG), "tail_fraction": ("float", 0.1, _rng(0.0, 1.0, True)),
        # the margin below which the barrier and the tail term rise (a fraction of the bound's width)
        "barrier_level": ("float", 0.05, _rng(0.0, 1.0, True)),
        # NCLPTC: tune a multiplier of the robust term's gain nclptc.K_r (> 0 configured: the start)
        "tune_K_r": ("bool", False, None),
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
    # `ncptc sweep` (app/sweep.py, sim/sweep.py; docs/sweeps.md): a Monte Carlo study. Every
    # range is uniform, [lo, hi]; an empty range keeps the configured value. Per-joint ranges
    # are one [lo, hi] for every joint or one [lo, hi] per joint ([[lo0, hi0], [lo1, hi1]]).
    "sweep": {
        "n": ("int", 1000, _rng(1, 10**9)),          # rollouts per controller (--n)
        "seed": ("int", 0, _rng(0, 2**31 - 1)),      # rollout k's inputs: fold_in(PRNGKey(seed), k) (--seed)
        "chunk": ("int", 256, _rng(1, 1 << 20)),     # rollouts per compiled call, over every device (--chunk)
        # rollouts one device runs at a time within a chunk; 0: 64 on CPU (jaxlib 0.10's batched
        # LAPACK kernels can deadlock several host devices above that), no limit elsewhere
        "device_batch": ("int", 0, _rng(0, 1 << 20)),
        "controllers": ("any", [], None),            # [] : [controller.name] (--controllers)
        # the initial error: "fixed" initial.e0; "scale" initial.e0 x U(e0_scale) per joint;
        # "box" U(-e0_box chi0, e0_box chi0) per joint. The support must lie inside the initial
        # bounds of eq. 9, |e0| < chi0, so every sample is a valid condition (none is clipped)
        "e0": ("str", "fixed", ("fixed", "scale", "box")),
        "e0_scale": ("vec", [], None),
        "e0_box": ("vec_n", 0.9, _rng(0.0, 1.0, False, True)),
        "payload": ("vec", [], None),                # plant parameters x U(lo, hi) (plants.scale_payload)
        "nominal": ("vec", [], None),                # each nominal-model parameter x U(lo, hi), independently
        "theta_hat0_scale": ("vec", [], None),       # theta_hat(0) = U(lo, hi) x theta (faults.theta_hat0_scale)
        "d_amp": ("any", [], None), "d_freq": ("any", [], None), "d_phase": ("any", [], None),
        "d_bias": ("any", [], None), "noise_q": ("any", [], None), "noise_qd": ("any", [], None),
        # gain multipliers U(lo, hi) per controller: {nclptc = {"smc.k" = [0.8, 1.25]}}, paths
        # into the controller's gains pytree (checked when the sweep is built)
        "gains": ("any", {}, None),
        "worst": ("int", 4, _rng(0, 64)),            # rollouts of smallest margin re-run for the figure
        "figures": ("bool", True, None),
    },
}

# The only fields where inf is a value (no torque limit, the payload never changes); every
# other number must be finite, and nan is never accepted.
INF_OK = {"controller.tau_max", "tuning.tau_max", "faults.plant_tau_max", "faults.payload_time",
          "realtime.tau_max", "realtime.rate_max"}


class _Schema(Mapping):
    """The live schema: the common tables, then every registered controller's table (so a
    controller registered at run time is configurable at once). controller.name's choices
    and controller.compare's default are the registered names."""

    def _tables(self):
        names = registry.names()
        out = dict(COMMON)
        out["controller"] = dict(COMMON["controller"], name=("str", "nclptc", names), compare=("any", list(names), None))
        for name in names:
            out[name] = registry.get(name).section
        return out

    def __getitem__(self, key):
        return self._tables()[key]

    def __iter__(self):
        return iter(self._tables())

    def __len__(self):
        return len(self._tables())


SCHEMA = _Schema()
assert set(COMMON) <= registry.RESERVED, "a common config table must be reserved in the registry"


def optional_sections() -> set[str]:
    """Tables that may be left out even where they have required fields: their fields are
    then None (a controller's table is needed only when that controller runs)."""
    return {"realtime", "tuning", "faults", "learning", "excite", *registry.names()}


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
    if kind == "float_or_vec":
        if _is_num(v):
            return _coerce(field, "float", v, c, n)
        if not isinstance(v, list) or not v or not all(_is_num(x) for x in v):
            raise ConfigError(field, f"expected a number or a non-empty list of numbers, got {v!r}")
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
                          "'two_link', 'three_link') or a path to an MJCF or URDF file")
    return int(load_model("arm.model", model)[0].nv)


def load_model(field: str, model: str):
    """(MjModel, text, name) of a model source (models/arm.py: compile_model), with every
    problem as a ConfigError naming `field`: a missing or unreadable file, MuJoCo's compile
    error, or what is out of scope (models/urdf.py: ModelError, whose message names the
    joint or link)."""
    from ncptc_jax.models.arm import compile_model
    from ncptc_jax.models.urdf import ModelError

    try:
        return compile_model(model)
    except FileNotFoundError as exc:
        raise ConfigError(field, str(exc)) from None
    except OSError as exc:  # a folder, permissions, a name too long, ...
        raise ConfigError(field, f"{_short(model)}: cannot be read ({exc.strerror or exc})") from None
    except ModelError as exc:
        raise ConfigError(field, str(exc)) from None
    except ValueError as exc:
        raise ConfigError(field, f"MuJoCo could not load it: {exc}") from None


def _short(text: str, width: int = 80) -> str:
    """repr of `text`, cut to about `width` characters (a model source may be a whole file)."""
    return repr(text) if len(text) <= width else repr(text[:width]) + f"... ({len(text)} characters)"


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
    optional = optional_sections()
    for sec, fields in SCHEMA.items():
        given = raw.get(sec)
        if given is None:
            if sec not in optional and any(spec[1] is REQUIRED for spec in fields.values()):
                raise ConfigError(sec, "section is missing")
            given = {}
        if not isinstance(given, dict):
            raise ConfigError(sec, "must be a table")
        for key in given:
            if key not in fields:
                raise ConfigError(f"{sec}.{key}", f"unknown key; allowed: {sorted(fields)}")
        res = {}
        for key, spec in fields.items():
            kind, default, c = spec[0], spec[1], spec[2]
            field = f"{sec}.{key}"
            if key in given:
                res[key] = _coerce(field, kind, given[key], c, n)
            elif default is REQUIRED:
                if sec in optional and sec not in raw:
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
    elif ref["kind"] == "fourier":
        if ref["offset"].shape != (n,):
            raise ConfigError("reference.offset", f"must be {n} values")
        if ref["a"].ndim != 2 or ref["a"].shape[0] != n or ref["a"].shape[1] < 1:
            raise ConfigError("reference.a", f"must be {n} rows (one per joint) of L >= 1 values; got shape {ref['a'].shape}")
        if ref["b"].shape != ref["a"].shape:
            raise ConfigError("reference.b", f"must have the shape of reference.a {ref['a'].shape}; got {ref['b'].shape}")
    else:
        K = len(ref["freq"])
        if ref["offset"].shape != (n,):
            raise ConfigError("reference.offset", f"must be {n} values")
        for key in ("amp", "phases"):
            if ref[key].shape != (n, K):
                raise ConfigError(f"reference.{key}", f"must be {n} rows of {K} values (len(freq)); got shape {ref[key].shape}")
    allowed = SCHEMA["controller"]["name"][2]
    comp = c["controller"]["compare"]
    if not isinstance(comp, list) or not all(isinstance(x, str) and x in allowed for x in comp) or not comp:
        raise ConfigError("controller.compare", f"{comp!r}: must be a non-empty list drawn from {list(allowed)}")
    ctrl_needed = {c["controller"]["name"], *comp}
    entries = [registry.get(x, "controller.compare") for x in sorted(ctrl_needed)]
    if any(e.uses_learning for e in entries):
        if c["learning"]["Gamma"] is None:
            raise ConfigError("learning", "section is missing (needed by the learning controllers: "
                              f"{[e.name for e in entries if e.uses_learning]})")
        if c["learning"]["T_e"] > r["horizon"]:
            raise ConfigError("learning.T_e", f"must be <= run.horizon = {r['horizon']:g}")
    for e in entries:  # each controller's own table: present where required, then its relations
        sec = c[e.name]
        if any(sec[k] is None for k in e.section):
            raise ConfigError(e.name, f"section is missing (needed by controller {e.name!r})")
        if e.check is not None:
            e.check(c, sec)
    if c["arm"]["kind"] == "two_link":  # an MJCF arm's parameter count is checked in build (it loads the arm)
        from ncptc_jax.models.two_link import PARAM_NAMES

        m = len(PARAM_NAMES)
        for field, what in (("learning.theta_hat0", "zeros"), ("controller.theta_nominal", "the true parameters' orders of magnitude")):
            sec, key = field.split(".")
            v = c[sec][key]
            if v is not None and len(v) and len(v) != m:
                raise ConfigError(field, f"must have {m} values (the 2-link parameters {', '.join(PARAM_NAMES)}) "
                                  f"or be empty for {what}; got {len(v)}")
    ex = c["excite"]
    for key in ("q_min", "q_max", "offset"):
        if len(ex[key]) not in (0, n):
            raise ConfigError(f"excite.{key}", f"must be {n} values (one per joint) or empty; got {len(ex[key])}")
    if len(ex["q_min"]) and len(ex["q_max"]):
        for i in range(n):
            if not ex["q_min"][i] < ex["q_max"][i]:
                raise ConfigError(f"excite.q_min[{i}]", f"must be < excite.q_max[{i}] = {ex['q_max'][i]:g}")
    _check_tuning(c["tuning"])
    _check_sweep(c)
    th = c["tuning"]["horizon"] / r["dt"]
    if abs(th - round(th)) > 1e-6 * max(1.0, th) or round(th) < 1:
        raise ConfigError("tuning.horizon", f"must be a whole number (>= 1) of steps of run.dt = {r['dt']:g}")
    if c["plant"]["kind"] == "mjx" and c["faults"]["payload_time"] != INF:
        raise ConfigError("faults.payload_time", "payload changes are supported on the closed-form plant only")


def _sweep_range(field, v, lo_min=None, positive=False):
    """[] -> None; [lo, hi] -> (lo, hi), finite, lo <= hi, lo >= lo_min (> 0 if positive)."""
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if v is None or (isinstance(v, list) and not v):
        return None
    if not isinstance(v, list) or len(v) != 2 or not all(_is_num(x) for x in v):
        raise ConfigError(field, f"{v!r}: expected a range [lo, hi] (two numbers) or [] (not sampled)")
    lo, hi = float(v[0]), float(v[1])
    _check_finite(field, lo)
    _check_finite(field, hi)
    if not lo <= hi:
        raise ConfigError(field, f"{v!r}: needs lo <= hi")
    if positive and not lo > 0:
        raise ConfigError(field, f"{v!r}: multipliers must be > 0")
    if lo_min is not None and lo < lo_min:
        raise ConfigError(field, f"{v!r}: values must be >= {lo_min:g}")
    return lo, hi


def _sweep_joint_ranges(field, v, n, lo_min=None):
    """[] -> None; [lo, hi] (every joint) or [[lo, hi]] * n -> (n, 2) float64."""
    if v is None or (isinstance(v, list) and not v):
        return None
    if isinstance(v, list) and v and all(isinstance(r, list) for r in v):
        if len(v) != n:
            raise ConfigError(field, f"expected {n} ranges (one [lo, hi] per joint), got {len(v)}")
        return np.asarray([_sweep_range(f"{field}[{j}]", r, lo_min) for j, r in enumerate(v)], np.float64)
    r = _sweep_range(field, v, lo_min)
    return np.asarray([r] * n, np.float64)


def _check_sweep(c: dict) -> None:
    """[sweep]: the ranges (normalised in place: None or (lo, hi); per-joint ranges (n, 2)),
    the controllers and gain multipliers, and that every initial error the distribution can
    draw lies inside the initial bounds of eq. 9 (|e0_j| < chi0_j for either sign of e0)."""
    sw, n = c["sweep"], c["n"]
    chi0 = c["ppf"]["chi0"]
    ctrls = sw["controllers"]
    allowed = SCHEMA["controller"]["name"][2]
    if not isinstance(ctrls, list) or not all(isinstance(x, str) for x in ctrls) or len(set(ctrls)) != len(ctrls):
        raise ConfigError("sweep.controllers", f"{ctrls!r}: must be a list of distinct controller names")
    for i, x in enumerate(ctrls):
        registry.get(x, f"sweep.controllers[{i}]")
    for key, pos in (("payload", True), ("nominal", True)):
        sw[key] = _sweep_range(f"sweep.{key}", sw[key], positive=pos)
    sw["theta_hat0_scale"] = _sweep_range("sweep.theta_hat0_scale", sw["theta_hat0_scale"], lo_min=0.0)
    th0 = c["learning"]["theta_hat0"]
    if sw["theta_hat0_scale"] is not None and th0 is not None and len(th0):
        raise ConfigError("sweep.theta_hat0_scale", "no effect: learning.theta_hat0 is given explicitly")
    for key, lo_min in (("d_amp", 0.0), ("d_freq", 0.0), ("d_phase", None), ("d_bias", None), ("noise_q", 0.0),
                        ("noise_qd", 0.0)):
        sw[key] = _sweep_joint_ranges(f"sweep.{key}", sw[key], n, lo_min)
    sw["e0_scale"] = _sweep_range("sweep.e0_scale", sw["e0_scale"])
    if sw["e0"] == "scale":
        if sw["e0_scale"] is None:
            raise ConfigError("sweep.e0_scale", "required with sweep.e0 = 'scale': a range [lo, hi] of multipliers")
        e0 = c["initial"]["e0"]
        top = max(abs(sw["e0_scale"][0]), abs(sw["e0_scale"][1]))
        for j in range(n):
            if not top * abs(e0[j]) < chi0[j]:
                raise ConfigError("sweep.e0_scale", f"{list(sw['e0_scale'])} draws |e0[{j}]| up to {top * abs(e0[j]):g}, "
                                  f"outside the initial bounds of eq. 9 (|e0| < ppf.chi0[{j}] = {chi0[j]:g})")
    g = sw["gains"]
    if not isinstance(g, dict):
        raise ConfigError("sweep.gains", f"{g!r}: must be a table {{controller = {{\"path\" = [lo, hi]}}}}")
    norm = {}
    for name, tab in g.items():
        if name not in allowed:
            raise ConfigError(f"sweep.gains.{name}", f"unknown controller; allowed: {list(allowed)}")
        if not isinstance(tab, dict) or not tab:
            raise ConfigError(f"sweep.gains.{name}", "must be a non-empty table {\"path\" = [lo, hi]}")
        norm[name] = {}
        for path, r in tab.items():
            if not isinstance(path, str) or not path or any(not p.isidentifier() for p in path.split(".")):
                raise ConfigError(f"sweep.gains.{name}", f"{path!r}: a gain path is dotted names ('smc.k', 'Tc')")
            rr = _sweep_range(f"sweep.gains.{name}.{path}", r, positive=True)
            if rr is None:
                raise ConfigError(f"sweep.gains.{name}.{path}", "must be a range [lo, hi]")
            norm[name][path] = rr
    sw["gains"] = norm


MAX_SURROGATE_STAGES = 8


def _check_tuning(tc: dict) -> None:
    ms = tc["methods"]
    if not isinstance(ms, list) or not ms or not all(isinstance(m, str) and m in TUNING_METHODS for m in ms) \
            or len(set(ms)) != len(ms):
        raise ConfigError("tuning.methods", f"{ms!r}: must be a non-empty list of distinct names from "
                          f"{list(TUNING_METHODS)}")
    w = np.atleast_1d(tc["surrogate_width"])
    if w.size > MAX_SURROGATE_STAGES:
        raise ConfigError("tuning.surrogate_width", f"{w.size} widths: at most {MAX_SURROGATE_STAGES} stages "
                          "(one compiled gradient program each)")
    if w.size > 1 and tc["grad_surrogate"] != "softsat":
        raise ConfigError("tuning.surrogate_width", f"a list of widths is a continuation of softsat surrogates; "
                          f"tuning.grad_surrogate = {tc['grad_surrogate']!r} has no width (give one number)")
    ck = tc["checkpoint"]
    if not (ck == "auto" or (isinstance(ck, int) and not isinstance(ck, bool) and 1 <= ck <= 4)):
        raise ConfigError("tuning.checkpoint", f"{ck!r}: must be 'auto' or an integer depth in [1, 4]")


def check_controller(name, field: str = "controller") -> str:
    """`name` if it is a registered controller, else ConfigError naming `field`. For the
    command line's --controller / --controllers, before anything is built."""
    registry.get(name, field)
    return name


def config_warnings(cfg: dict, controllers=None) -> list[str]:
    """Warnings for a validated config: values that are allowed but have no effect.

    controllers: the controllers that will run (default controller.name and
    controller.compare). Each warning is one line `FIELD: why` (each controller's entry
    gives its own); the command line prints them to stderr and `ncptc run` records them in
    metrics.json under `warnings`. Checks of a value given explicitly read cfg["_raw"], set
    by :func:`load`.
    """
    cc = cfg["controller"]
    if controllers is None:
        controllers = [cc["name"], *(cc["compare"] or [])]
    out = []
    lc = cfg.get("learning") or {}
    if lc.get("freeze") == "never" and "T_e" in (cfg.get("_raw", {}).get("learning") or {}):
        out.append("learning.T_e: no effect with learning.freeze = 'never' (the window is never frozen; "
                   "no T_f bound is reported)")
    for name in dict.fromkeys(controllers):
        e = registry.get(name)
        sec = cfg.get(name)
        if e.warnings is not None and sec is not None and not any(v is None for v in sec.values()):
            out.extend(e.warnings(cfg, sec))
    return out


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def read_raw(path, _depth=0) -> dict:
    """Parse a TOML config; a top-level `base = "other.toml"` (relative to this file) is
    read first and this file's tables are merged over it (fault configs use this). A file
    (or base) that is missing, a folder, unreadable, not UTF-8 or not TOML is a ConfigError
    naming `<file>`."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            raw = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError("<file>", f"{path}: no such file") from None
    except IsADirectoryError:
        raise ConfigError("<file>", f"{path}: a folder, not a config file") from None
    except OSError as exc:  # permissions, a name too long, ...
        raise ConfigError("<file>", f"{path}: cannot be read ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise ConfigError("<file>", f"{path}: not UTF-8 text (byte {exc.start}: {exc.reason})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("<file>", f"{path}: not valid TOML ({exc})") from None
    _resolve_model_path(raw, path)
    if "base" in raw:
        b = raw.pop("base")
        if not isinstance(b, str):
            raise ConfigError("base", "must be a path (string) to another config")
        if _depth > 4:
            raise ConfigError("base", "too many nested base configs")
        raw = _merge(read_raw(path.parent / b, _depth + 1), raw)
    return raw


def _resolve_model_path(raw: dict, path: Path) -> None:
    """A relative `arm.model` path (a file name with a suffix: `arm.urdf`, `../models/arm.xml`)
    is read relative to the folder of the config that gives it, where that file exists,
    and replaced by its absolute path, so `ncptc run CONFIG` works from any working
    directory and configs written from this one (`ncptc excite`, `ncptc tune`) keep
    pointing at it. Otherwise it stays as given (relative to the working directory, as
    before); shipped model names (no suffix) and inline XML are left alone."""
    arm = raw.get("arm")
    model = arm.get("model") if isinstance(arm, dict) else None
    if not isinstance(model, str) or not model or model.lstrip().startswith("<"):
        return
    p = Path(model)
    if not p.suffix or p.is_absolute():
        return
    cand = path.parent / p
    if cand.is_file():
        arm["model"] = str(cand.resolve())


def apply_overrides(raw: dict, overrides: dict | None) -> dict:
    """A copy of the parsed TOML dict `raw` with `overrides` ({"section.key": value}, TOML
    values: numbers, strings, lists) written in. Overriding `run.horizon` below the
    configured `learning.T_e` also lowers T_e to the new horizon (T_e <= horizon is
    required), so a shorter run of a config needs one override."""
    import copy

    raw = copy.deepcopy(raw)
    for key, v in (overrides or {}).items():
        if not isinstance(key, str) or key.count(".") != 1:
            raise ConfigError(str(key), "an override is named 'section.key'")
        sec, k = key.split(".")
        if not isinstance(raw.setdefault(sec, {}), dict):
            raise ConfigError(sec, "must be a table")
        raw[sec][k] = v.tolist() if isinstance(v, np.ndarray) else v
    if "run.horizon" in (overrides or {}) and "learning.T_e" not in overrides:
        lc = raw.get("learning")
        if isinstance(lc, dict) and _is_num(lc.get("T_e")) and _is_num(raw["run"]["horizon"]):
            lc["T_e"] = min(lc["T_e"], raw["run"]["horizon"])
    return raw


def resolve_path(path) -> Path:
    """`path` itself if it is a file, else the shipped config of that name
    ('case1_regulation', 'faults/case1_disturbance'; app/shipped.py)."""
    p = Path(path)
    if p.is_file() or p.suffix == ".toml" and p.parent != Path("."):
        return p
    from ncptc_jax.app.shipped import shipped_config

    try:
        return shipped_config(str(path))
    except FileNotFoundError:
        return p  # read_raw reports it


def load(path, overrides: dict | None = None) -> dict:
    """Read and validate a TOML config: a file, or a shipped config by name
    ('case1_regulation'). `overrides`: {"section.key": value} applied before validation
    (`apply_overrides`), so they are checked like the file's own fields. Raises
    ConfigError (also for unreadable files)."""
    path = resolve_path(path)
    raw = apply_overrides(read_raw(path), overrides)
    cfg = validate(raw)
    cfg["_raw"] = raw
    cfg["_path"] = str(path)
    return cfg
