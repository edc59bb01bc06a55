"""The controller registry: one entry per controller, registered by the controller's own
module (in the manner of brax's `envs.register_environment`).

An entry holds everything the rest of the library needs to know about a controller:

* `section`: its config table, `[<name>]` -- a dict of `Field`s (kind, default, allowed
  range, one line of documentation). The config schema (app/config.py) is the common
  sections plus every registered section; no controller reads another's table. The shared
  tables (`[controller]`, `[ppf]`, `[learning]`, `[run]`) reach the builder through
  `BuildContext`.
* `build(ctx, section) -> (controller, gains)`: the static controller and its traced gains
  pytree from its validated table.
* `tuning`: its tunable gains, the map from unconstrained variables u to gains that keep
  the controller's constraints at every iterate, and how tuned values are written back to
  a config: a `TuningMap` (`MultiplierTuning` for the common case; NCLPTC has its own).
* `uses_learning`: True if it needs the `[learning]` table (the filtered regressor and the
  excitation window); `check` and `warnings`: relations between its fields, checked by
  `ncptc validate` before anything is compiled; `time_bound`: a predefined bound on the
  convergence time, where the controller has one (NCLPTC: T_s + T_c + T_e).

Adding a controller = one module that defines it and calls `register`, plus one import line
in `ncptc_jax/controllers/__init__.py` (README, Developer guide, has a worked example).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, NamedTuple, Protocol, runtime_checkable

import jax.numpy as jnp
import numpy as np


class ConfigError(ValueError):
    """A configuration problem: `field` is the dotted path, the message says what is allowed."""

    def __init__(self, field: str, msg: str):
        super().__init__(f"{field}: {msg}")
        self.field = field


# ----------------------------------------------------------------------------- field vocabulary
REQUIRED = object()
INF = math.inf


class Field(NamedTuple):
    """One config field. kind: 'float' | 'int' | 'str' | 'bool' | 'vec_n' (a number or a
    list of n, one per joint) | 'vec' (a list of any length) | 'mat' | 'any'; default:
    a value or REQUIRED; constraint: None, a `rng(...)` range or a tuple of allowed strings;
    doc: one line for the documentation."""

    kind: str
    default: Any
    constraint: Any = None
    doc: str = ""


def rng(lo=-INF, hi=INF, lo_open=False, hi_open=False):
    """A numeric range constraint; open ends exclude the bound."""
    return ("range", lo, hi, lo_open, hi_open)


POS = rng(0.0, INF, True)
NONNEG = rng(0.0)
UNIT_OPEN = rng(0.0, 1.0, True, True)
ABOVE_ONE = rng(1.0, INF, True)
# Upper bounds of the gains. GAIN_MAX: the feedback and adaptation gains (k, mu, Gamma, KD,
# ...; the shipped configs use at most 100): beyond 1e6 a gain times a rate or a squared
# error leaves float32's useful range at any dt, so a larger value is a typo, not a tuning.
# STIFF_MAX: the gains of the implicit (backward-Euler) terms, c_eps and kappa, shipped at
# 1e9 on purpose (README). LAM_MAX: e^(lam/2e) enters omega's bound (sliding.omega_bound):
# lam = 100 already gives omega k ~ 1e8, and past lam ~ 480 it overflows float32.
GAIN_MAX = 1e6
STIFF_MAX = 1e12
LAM_MAX = 100.0
GAIN = rng(0.0, GAIN_MAX, True)
GAIN0 = rng(0.0, GAIN_MAX)  # a gain that may be 0 (the term off)
STIFF = rng(0.0, STIFF_MAX, True)


# ----------------------------------------------------------------------------- what a builder gets
class BuildContext(NamedTuple):
    """What every controller's builder receives besides its own table (app/build.py makes it).

    cfg: the whole validated config (builders read only the shared tables: `controller`,
    `learning`, `run`);  arm: the controller arm (n, m, regressor);  n, m: joints and
    estimated parameters;  dt: control period [s];  dtype: jnp.float32 | jnp.float64;
    ppf: PPFParams of `[ppf]`;  Lambda: (n,) nominal inertia;  tau_max: (n,) torque limit;
    scale: (m,) float64 nominal parameter magnitudes (controller.theta_nominal, or the true
    parameters to one significant figure);  theta_hat0: (m,) initial estimate.
    """

    cfg: dict
    arm: Any
    n: int
    m: int
    dt: float
    dtype: Any
    ppf: Any
    Lambda: Any
    tau_max: Any
    scale: np.ndarray
    theta_hat0: Any

    def f(self, v):
        """A traced leaf of the run's dtype."""
        return jnp.asarray(v, self.dtype)


# ----------------------------------------------------------------------------- tuning maps
@runtime_checkable
class TuningMap(Protocol):
    """What the tuner (tune/tuner.py, tune/loop.py) asks of a controller's tuning map: the
    map from unconstrained variables u (a dict of arrays, by name) to the controller's
    gains, keeping its constraints at every u. `spec` is the tuner's TuneSpec.

    names: every name u may hold;  names_for(spec): the names of u under `spec`;
    caps_for(gains, spec): TuneSpec.caps for these configured gains (() where the map has
    no caps);  init_u(gains, spec): the u that reproduces the configured gains;
    constrained(u, spec): the tuned values {name: value} at u;  apply(gains, u, spec): the
    gains pytree with u applied (traced);  margins(u, spec): (omega_margin, iota_margin),
    (None, None) without a predefined-time constraint;  write_config(raw, values, name,
    section): `raw` (a parsed TOML dict, changed in place and returned) with the tuned
    `values` written back."""

    names: tuple[str, ...]

    def names_for(self, spec) -> tuple: ...

    def caps_for(self, gains, spec) -> tuple: ...

    def init_u(self, gains, spec) -> dict: ...

    def constrained(self, u, spec) -> dict: ...

    def apply(self, gains, u, spec): ...

    def margins(self, u, spec) -> tuple: ...

    def write_config(self, raw: dict, values: dict, name: str, section: dict) -> dict: ...


class MultiplierTuning:
    """The common tuning map: each named positive gain g of the controller's gains pytree is
    g_0 exp(u_g), a multiplier of its configured value (all joints together), so positivity
    holds exactly and u = 0 is the configured controller. "Gamma" is the adaptation gain
    `gains.learn.Gamma` (config key `Gamma` of the controller's table)."""

    def __init__(self, names: tuple[str, ...]):
        self.names = tuple(names)

    def names_for(self, spec) -> tuple:
        """The names of u under `spec`: every named gain (a baseline holds none fixed)."""
        return self.names

    def caps_for(self, gains, spec) -> tuple:
        """(): a multiplier has no cap."""
        return ()

    def init_u(self, gains, spec) -> dict:
        return {k: 0.0 for k in self.names}

    def constrained(self, u, spec) -> dict:
        return {k: jnp.exp(u[k]) for k in self.names}

    def apply(self, gains, u, spec):
        for k, mult in self.constrained(u, spec).items():
            if k == "Gamma":
                learn = gains.learn
                gains = gains._replace(learn=learn._replace(Gamma=learn.Gamma * mult.astype(learn.Gamma.dtype)))
            else:
                old = getattr(gains, k)
                gains = gains._replace(**{k: old * mult.astype(old.dtype)})
        return gains

    def margins(self, u, spec):
        return None, None  # no predefined-time constraint to report

    def write_config(self, raw: dict, values: dict, name: str, section: dict) -> dict:
        """`raw` (a parsed TOML dict, modified in place) with the tuned gains written into
        the controller's own table: configured value (or default) times the multiplier."""
        sec = raw.setdefault(name, {})
        for k, mult in values.items():
            v = sec.get(k, section[k].default)
            sec[k] = [float(x) * mult for x in v] if isinstance(v, (list, tuple)) else float(v) * mult
        return raw


# ----------------------------------------------------------------------------- the registry
@dataclasses.dataclass(frozen=True)
class ControllerEntry:
    name: str
    summary: str
    section: dict
    build: Callable[[BuildContext, dict], tuple[Any, Any]]
    tuning: TuningMap
    uses_learning: bool = False
    check: Callable[[dict, dict], None] | None = None
    warnings: Callable[[dict, dict], list[str]] | None = None
    time_bound: Callable[[dict], float | None] | None = None


_REGISTRY: dict[str, ControllerEntry] = {}
# the config's common tables (app/config.py checks that it defines no other): no controller
# may take one of these names
RESERVED = frozenset({"run", "arm", "plant", "initial", "reference", "ppf", "controller", "learning", "tuning",
                      "faults", "realtime", "excite", "sweep", "n", "base"})


def register(entry: ControllerEntry) -> ControllerEntry:
    """Add a controller (its module calls this at import). Re-registering a name replaces
    the entry (a module reloaded); a name that clashes with a common config table is refused."""
    if not entry.name.isidentifier():
        raise ValueError(f"controller name {entry.name!r} must be an identifier (it names a config table)")
    if entry.name in RESERVED:
        raise ValueError(f"controller name {entry.name!r} clashes with the config table [{entry.name}]")
    for key, f in entry.section.items():
        if not isinstance(f, Field):
            raise TypeError(f"{entry.name}.{key}: a section's fields must be registry.Field, got {type(f).__name__}")
    _REGISTRY[entry.name] = entry
    return entry


def unregister(name: str) -> None:
    """Remove a controller (tests that register a temporary one)."""
    _REGISTRY.pop(name, None)


def names() -> tuple[str, ...]:
    """The registered controllers, in registration order (the default comparison order)."""
    return tuple(_REGISTRY)


def get(name: str, field: str = "controller") -> ControllerEntry:
    """The entry of `name`; ConfigError naming `field` and the allowed names otherwise."""
    try:
        return _REGISTRY[name]
    except (KeyError, TypeError):
        raise ConfigError(field, f"unknown controller {name!r}; allowed: {list(_REGISTRY)}") from None
