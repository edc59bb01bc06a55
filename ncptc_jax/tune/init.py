"""`ncptc init MODEL --out CONFIG [--controller NAME] [--task tracking|regulation|excitation]`:
a complete, validated, commented config for a user's own arm, read from its MJCF or URDF
file (docs/own-arm.md).

Every value the config holds is chosen by one of the rules below, and the written file says
which, with the figures it used (tags as in the shipped configs' CHOICE marks: MODEL, read
from the model file; RULE, computed by a rule stated here; DEFAULT, the model states
nothing; SHIPPED, the value the shipped n-link configs use, `configs/vp6242_tracking.toml`
and `configs/panda_tracking.toml`, where it does not depend on the arm).

Limits (`models/inspection.py` reads them):

* position: the joint range where the model states one (URDF `<limit lower upper>`, MJCF
  joint `range`), shrunk by the PPF band chi0 at each end, so that q = q_d + e stays inside
  the range for any error within the bounds; else the offset -/+ 1 rad (hinge) or 0.1 m
  (slide), the VP-6242 excitation config's span;
* speed: 80 % of URDF `<limit velocity>` where stated (the rest is room for the tracking
  error's own speed), at most the default 2 rad/s (0.2 m/s), the shipped arms' excitation
  speed; MJCF states no speed limits;
* acceleration: 15 rad/s^2 (1.5 m/s^2), the 2-link and Panda excitation configs' figure
  (no model format states one);
* torque (`controller.tau_max`): URDF `<limit effort>`, MJCF `actuatorfrcrange`, actuator
  `forcerange` x gear or a motor's `ctrlrange` x gear; else 1e9 (no clipping, as in the
  shipped configs).

The reference's offset (centre): the keyframe "home" (else the first keyframe) where it lies
inside the position limits, else the middle of the joint range, else the model's reference
pose (qpos0).

Nominal inertia `controller.Lambda` = LAMBDA_FRACTION (0.8) x diag H at the offset pose, H
by MuJoCo (`mj_fullM`: rotor armature included), two significant figures: the VP-6242
config's rule (it reproduces that config's Lambda). H_ii is the inertia joint i shows with
the other joints held, which is what the other joints' own feedback does. The alternative,
0.5 / diag(H^-1) (the Panda config's; 1 / (H^-1)_ii is the inertia with the other joints
free, the Schur complement of H, computed here with `mj_solveM` and reported), is 3-4x
smaller on distal joints strongly coupled to their neighbours, too weak a feedback for an
arm that starts at rest and must catch the optimised reference's initial speed (up to
excite.qd_max): on the shipped 3-joint URDF arm it let the elbow leave its bound, where
0.8 diag H kept it inside (docs/own-arm.md has the runs). The comment reports the largest eigenvalue of Lambda H^-1, the coupled rate of the feedback per
unit kappa (docs/method.md §12.1, §12.3).

PPF band: chi0 = 0.2 rad, chi_inf = 0.05 rad (0.02 m, 0.005 m for slides), l = 1.5,
T = 0.9 s, vartheta = 0.5: the Panda config's band, the wider of the two shipped n-link
bands (0.02 rad left the Panda's light wrist joints outside), which kept every joint of
both arms inside; initial errors +/-0.05 rad alternating, a quarter of chi0 (both configs).
NCLPTC's gains (k, mu, lam, T_s, T_c, eta, k0, kappa_cap) are those of both shipped n-link
configs: they are rates and times, the arm's inertia enters through Lambda. Learning: the
shipped n-link settings (Gamma 0.8 with nominal-squared scaling, window t_d = T_e = 2 s,
20 blocks, implicit step, symmetric box of 10) with c_eps = 1e10 instead of 1e9 (the least
excited direction converges at a rate proportional to c_eps lambda_min(Theta_bar)^2, and an
optimised reference leaves that direction weakly excited on n-link arms; docs/own-arm.md
has the run behind the factor 10), `refresh = "block"` above 32
base parameters (the per-step eigendecomposition then dominates the control step). run:
dt = 1 ms, float64 (identifying every base parameter of an n-link arm needs it,
docs/identification.md), horizon T_f + 0.2 s with T_f = T_s + T_c + T_e = 3.8 s, so the
identification time is measured.

learning.sigma = excite.SIGMA_FRACTION (0.5) x the IE level the written reference reaches
along q_d over the frozen window (tune/excite.py: `reference_level`, the quantity the IE
test compares with sigma), the rule `ncptc excite` applies to its optimised reference.

References (all inside the position, speed and acceleration limits above):

* tracking: the shipped configs' three sines per joint (0.3, 0.15, 0.1 rad at 1.5, 2.7,
  4.1 rad/s; a tenth in metres for slides), each joint's amplitudes scaled down together
  where a limit needs it;
* regulation: steps of 0.3 rad (0.03 m) up, back and down, 1 s apart, through the paper's
  critically damped filter (wn = 6 rad/s), smaller where a limit needs it;
* excitation: one sine per joint at excite.base_freq, a placeholder `ncptc excite` replaces.

Errors are ConfigErrors naming the element (`init: joint 'elbow': ...`), raised before
anything is compiled.
"""
from __future__ import annotations

import dataclasses
import math
import os
import tempfile
import textwrap
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import tomlkit

from ncptc_jax.app import build
from ncptc_jax.app import config as config_mod
from ncptc_jax.app.config import ConfigError
from ncptc_jax.app.io import toml_data
from ncptc_jax.controllers import registry
from ncptc_jax.tune import excite

TASKS = ("tracking", "regulation", "excitation")
LAMBDA_FRACTION = 0.8
SPEED_FRACTION = 0.8
TAU_UNLIMITED = 1e9


@dataclasses.dataclass(frozen=True)
class JointRules:
    """The defaults of one joint kind ([rad], [rad/s], ... for hinges; [m], [m/s] for slides)."""

    span: float  # offset -/+ span where the model states no range
    qd: float  # speed limit where none is stated (and the cap of 80 % of a stated one)
    qdd: float
    chi0: float
    chi_inf: float
    e0: float
    amp: tuple  # the tracking sines' amplitudes
    step: float  # the regulation steps
    sine: float  # the excitation placeholder's amplitude


HINGE = JointRules(span=1.0, qd=2.0, qdd=15.0, chi0=0.2, chi_inf=0.05, e0=0.05, amp=(0.3, 0.15, 0.1), step=0.3,
                   sine=0.3)
SLIDE = JointRules(span=0.1, qd=0.2, qdd=1.5, chi0=0.02, chi_inf=0.005, e0=0.005, amp=(0.03, 0.015, 0.01),
                   step=0.03, sine=0.03)
FREQ = (1.5, 2.7, 4.1)  # [rad/s], the shipped n-link configs' sines
STEP_TIMES = (1.0, 2.0, 3.0)
WN = 6.0
PPF = {"l": 1.5, "T": 0.9, "vartheta": 0.5}
NCLPTC = {"k": 5.0, "mu": 1.7, "lam": 5.4, "omega_factor": 1.05, "Ts": 1.0, "delta": 0.05, "Tc": 0.8, "eta": 0.5,
          "k0": 100.0, "kappa_cap": 0.5}
LEARNING = {"Gamma": 0.8, "a": 20.0, "t_d": 2.0, "blocks": 20, "T_e": 2.0, "freeze": "fixed", "step": "implicit",
            "eps_gain": 1e10, "lower": "symmetric", "box": 10.0}
EXCITE = {"harmonics": 6, "base_freq": 0.5, "iters": 300}
BLOCK_REFRESH_ABOVE = 32  # base parameters
EPS_NOTE = ("RULE: the shipped 1e9 x 10. The least excited direction converges at a rate proportional to "
            "c_eps lambda_min(Theta_bar)^2 (docs/method.md §12.9-12.10), and an optimised reference leaves "
            "that direction weakly excited on n-link arms (docs/own-arm.md)")


def _vals(xs, digits=6):
    return [excite.round_sig(x, digits) for x in xs]


def _toml(value) -> str:
    """`value` as TOML text: `toml_data` (app/io.py, the library's TOML writer's conversion:
    numpy to Python, tuples to lists) formatted by tomlkit, arrays inline."""
    return tomlkit.item(toml_data(value)).as_string()


class _Doc:
    """A commented TOML text: tables of `key = value` lines (a value is a scalar or an
    array), each after its comment or with it on the line where it fits. Keys, table names
    and values are formatted by tomlkit (`_toml`); `raw` is what `tomllib` reads back from
    `text()`. A value of None is not written (TOML has no null; the loader's default
    applies)."""

    def __init__(self):
        self.lines: list[str] = []
        self.raw: dict = {}
        self._sec = None

    def comment(self, text: str, indent: str = ""):
        for para in text.split("\n"):
            for ln in textwrap.wrap(para, 98, break_long_words=False, break_on_hyphens=False) or [""]:
                self.lines.append(f"{indent}# {ln}".rstrip())

    def table(self, name: str, note: str | None = None):
        if self.lines:
            self.lines.append("")
        if note:
            self.comment(note)
        self.lines.append(f"[{tomlkit.key(name).as_string()}]")
        self.raw[name] = {}
        self._sec = name

    def kv(self, key: str, value, note: str | None = None):
        if value is None:
            return
        value = toml_data(value, f"{self._sec}.{key}")
        line = f"{tomlkit.key(key).as_string()} = {_toml(value)}"
        if note and len(line) + len(note) + 3 <= 110 and "\n" not in note:
            self.lines.append(f"{line}  # {note}")
        else:
            if note:
                self.comment(note)
            self.lines.append(line)
        self.raw[self._sec][key] = value

    def text(self) -> str:
        return "\n".join(self.lines) + "\n"


@dataclasses.dataclass
class Plan:
    """What `plan` decided: the config text and its parsed form, the facts it used, and the
    warnings to print."""

    text: str
    raw: dict
    facts: dict
    warnings: list


def _model_entry(model: str, out: Path) -> tuple[str, str, bool]:
    """(the model as the config gives it, the source to load now, shipped?)."""
    from ncptc_jax.models import arm

    if not isinstance(model, str) or not model.strip():
        raise ConfigError("init", "MODEL: give an MJCF or URDF file or a shipped model name")
    if model.lstrip().startswith("<"):
        raise ConfigError("init", "MODEL: give a file or a shipped model name, not inline XML")
    try:
        path = arm.model_path(model)
    except FileNotFoundError as exc:
        raise ConfigError("init", str(exc)) from None
    if not Path(model).suffix:  # a shipped name
        return model, model, True
    src = str(path.resolve())
    if Path(model).is_absolute():
        return model, src, False
    return os.path.relpath(src, out.resolve().parent), src, False


def _describe(source):
    from ncptc_jax.models import inspection
    from ncptc_jax.models.urdf import ModelError

    try:
        return inspection.describe(source)
    except FileNotFoundError as exc:
        raise ConfigError("init", str(exc)) from None
    except ModelError as exc:
        raise ConfigError("init", str(exc)) from None
    except ValueError as exc:
        raise ConfigError("init", f"MuJoCo could not load the model: {exc}") from None


def _joint_plan(spec):
    """Per joint: offset, reference limits, speed, acceleration, torque and where each came
    from. ConfigError (naming the joint) where a stated range cannot hold the PPF band."""
    q0 = np.asarray(spec.model.qpos0, np.float64)
    rows = []
    for i, js in enumerate(spec.joints):
        R = HINGE if js.kind == "hinge" else SLIDE
        unit = "rad" if js.kind == "hinge" else "m"
        row = {"name": js.name, "kind": js.kind, "R": R, "unit": unit}
        home = None if spec.home is None else float(spec.home[1][js.dof])
        if js.range is not None:
            lo, hi = js.range
            if hi - lo <= 2 * R.chi0 + 2 * R.e0:
                raise ConfigError("init", f"joint '{js.name}': range [{lo:g}, {hi:g}] {unit} ({js.range_source}) is "
                                  f"too narrow for the PPF band: it must be wider than 2 (chi0 + e0) = "
                                  f"{2 * (R.chi0 + R.e0):g} {unit}")
            q_lo, q_hi = lo + R.chi0, hi - R.chi0
            row["limit_src"] = f"{js.range_source} [{lo:g}, {hi:g}] less chi0 = {R.chi0:g} at each end"
            if home is not None and q_lo < home < q_hi:
                off, osrc = home, f"keyframe '{spec.home[0]}'"
            else:
                off, osrc = 0.5 * (lo + hi), "the middle of the joint range"
        else:
            if home is not None:
                off, osrc = home, f"keyframe '{spec.home[0]}'"
            else:
                off, osrc = float(q0[js.dof]), "the model's reference pose qpos0"
            q_lo, q_hi = off - R.span, off + R.span
            row["limit_src"] = f"no range stated: offset -/+ {R.span:g} {unit}"
        row.update(offset=off, offset_src=osrc, q_min=q_lo, q_max=q_hi)
        if js.velocity is not None:
            row["qd_max"] = min(SPEED_FRACTION * js.velocity, R.qd)
            row["qd_src"] = f"min({SPEED_FRACTION:g} x {js.velocity:g} ({js.velocity_source}), {R.qd:g})"
        else:
            row["qd_max"], row["qd_src"] = R.qd, "none stated"
        row["qdd_max"] = R.qdd
        if js.effort is not None:
            row["tau_max"], row["tau_src"] = js.effort, js.effort_source
        else:
            row["tau_max"], row["tau_src"] = TAU_UNLIMITED, "none stated"
        rows.append(row)
    return rows


def _scale(row, amps, freqs):
    """The largest s <= 1 with s * (the sum of sines) inside the joint's limits (peaks
    bounded by the sums of amplitudes, exact for some phase)."""
    a = np.asarray(amps, np.float64)
    w = np.asarray(freqs, np.float64)
    room = min(row["offset"] - row["q_min"], row["q_max"] - row["offset"])
    return min(1.0, room / a.sum(), row["qd_max"] / (a * w).sum(), row["qdd_max"] / (a * w * w).sum())


def _reference(task, rows, base_freq):
    """([reference] fields, comment)."""
    n = len(rows)
    offset = _vals([r["offset"] for r in rows])
    if task == "regulation":
        deltas = []
        for r in rows:
            R = r["R"]
            room = min(r["offset"] - r["q_min"], r["q_max"] - r["offset"])
            # a step d through the filter: peak speed d wn / e, peak acceleration d wn^2
            deltas.append(min(R.step, room, r["qdd_max"] / WN**2, math.e * r["qd_max"] / WN))
        d = np.asarray(deltas)
        off = np.asarray(offset)
        levels = [off, off + d, off, off - d]
        ref = {"kind": "steps", "times": list(STEP_TIMES), "levels": [_vals(x) for x in levels], "wn": WN}
        note = (f"RULE (regulation): steps up, back and down by {_vals(d, 3)} about the offset, {STEP_TIMES[1] - STEP_TIMES[0]:g} s "
                f"apart, through the critically damped filter wn = {WN:g} rad/s (paper eq. 49): each step the shipped "
                f"0.3 rad (0.03 m) or less, so that its peak speed d wn / e and acceleration d wn^2 keep the limits")
        return ref, note
    if task == "excitation":
        w = 2 * math.pi * base_freq
        amps = [[r["R"].sine * _scale(r, [r["R"].sine], [w])] for r in rows]
        ref = {"kind": "sines", "offset": offset, "freq": [excite.round_sig(w, 6)], "amp": [_vals(a, 4) for a in amps],
               "phases": [[excite.round_sig(0.5 * i, 6)] for i in range(n)]}
        note = ("RULE (excitation): a placeholder, one sine per joint at excite.base_freq (the 'before' of the "
                "excitation report); `ncptc excite` replaces it by the optimised Fourier series")
        return ref, note
    amps, phases = [], []
    for i, r in enumerate(rows):
        s = _scale(r, r["R"].amp, FREQ)
        amps.append(_vals(np.asarray(r["R"].amp) * s, 4))
        phases.append(_vals(np.mod(0.5 * i + np.arange(len(FREQ)), 2 * math.pi), 4))
    ref = {"kind": "sines", "offset": offset, "freq": list(FREQ), "amp": amps, "phases": phases}
    note = ("RULE (tracking): the shipped n-link configs' three sines per joint (0.3, 0.15, 0.1 rad; a tenth in m "
            "for slides) about the offset, each joint's amplitudes scaled down together where a position, speed or "
            "acceleration limit needs it (peaks bounded by the sums of the sines)")
    return ref, note


def _controller_tables(name):
    """(tables to write {name: {key: value}}, compare list)."""
    check = config_mod.check_controller
    check(name, "--controller")
    tables = {"nclptc": dict(NCLPTC)}
    if name != "nclptc":
        sec = registry.get(name).section
        req = [k for k, f in sec.items() if f.default is registry.REQUIRED]
        if req:
            raise ConfigError("--controller", f"{name!r}: its fields {req} have no default and `ncptc init` has no "
                              "rule for them; init writes gains for nclptc and for controllers whose fields all "
                              "have defaults")
        tables[name] = {k: f.default for k, f in sec.items()}
    compare = [x for x in registry.names()
               if x in tables or not any(f.default is registry.REQUIRED for f in registry.get(x).section.values())]
    if name not in compare:
        compare.insert(0, name)
    return tables, compare


def plan(model: str, out, controller: str = "nclptc", task: str = "tracking", command: str | None = None) -> Plan:
    """Decide every value of the config for `model` (a file or a shipped name) to be
    written at `out`; ConfigError naming the element or flag before anything is compiled."""
    out = Path(out)
    if task not in TASKS:
        raise ConfigError("--task", f"{task!r} is not allowed; choose one of {list(TASKS)}")
    tables, compare = _controller_tables(controller)
    given, source, shipped = _model_entry(model, out)
    notes = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        spec = _describe(source)
        rows = _joint_plan(spec)
        n = spec.n
        offset = np.asarray([r["offset"] for r in rows])
        from ncptc_jax.models import inspection

        H, hinv = inspection.inertia_at(spec.model, offset)
        Lam = np.asarray(_vals(LAMBDA_FRACTION * np.diag(H), 2))
        Ls = np.sqrt(Lam)
        rate = float(np.linalg.eigvalsh(Ls[:, None] * np.linalg.inv(H) * Ls[None, :]).max())
        ref, ref_note = _reference(task, rows, EXCITE["base_freq"])
        horizon = NCLPTC["Ts"] + NCLPTC["Tc"] + LEARNING["T_e"] + 0.2
        doc = _Doc()
        _write(doc, locals())
        # sigma from the level the written reference reaches (needs the arm: the base parameters)
        raw = _with_model(doc.raw, source)
        raw["learning"]["sigma"] = 0.06
        cfg = config_mod.validate(raw)
        with jax.enable_x64(True):
            pb = excite.problem(cfg)
            lev, tau_peak = _level_and_torque(pb, build.make_reference(cfg, jnp.float64), horizon)
        m = pb.arm.m
    from ncptc_jax.models.urdf import ModelWarning

    notes += list(dict.fromkeys(str(w.message) for w in caught if issubclass(w.category, ModelWarning)))
    facts = {"n": n, "m": m, "format": spec.format, "name": spec.name, "level": lev, "tau_peak": tau_peak.tolist(),
             "Lambda": Lam.tolist(), "diag_H": np.diag(H).tolist(), "diag_Hinv": hinv.tolist(),
             "offset": offset.tolist(), "Lambda_H_inv_max_eig": rate}
    for i, r in enumerate(rows):
        if r["tau_max"] < TAU_UNLIMITED and tau_peak[i] > r["tau_max"]:
            notes.append(f"controller.tau_max[{i}]: the reference needs {tau_peak[i]:.3g} at joint '{r['name']}' "
                         f"(inverse dynamics, true model) against the model's limit {r['tau_max']:g}")
    if lev > 0:
        sigma, snote = excite.round_sig(excite.SIGMA_FRACTION * lev), (
            f"RULE: {excite.SIGMA_FRACTION:g} x the IE level this reference reaches along q_d over the frozen window "
            f"({lev:.3g}: lambda_min / mean eigenvalue of D Theta D, tune/excite.py), 2 significant figures; "
            "`ncptc excite` sets it the same way from its optimised reference")
    else:
        sigma, snote = 0.06, ("DEFAULT (the paper's): this reference leaves some parameter combination unexcited "
                              "(level 0), so IE will not be declared; run `ncptc excite`")
    if lev < 1e-6 and lev > 0:
        snote += (f". A level of {lev:.1e} means some base parameters are barely excited by this reference: IE is "
                  "declared at it, but only `ncptc excite` gives a reference that identifies every parameter")
    refresh = "block" if m > BLOCK_REFRESH_ABOVE else "step"
    doc = _Doc()
    ctx = dict(locals())
    _write(doc, ctx, sigma=(sigma, snote), refresh=refresh)
    header = _header(ctx, command)
    text = header + doc.text()
    return Plan(text=text, raw=doc.raw, facts={**facts, "sigma": sigma, "refresh": refresh}, warnings=notes)


def _level_and_torque(pb, ref, horizon):
    """(IE level of `ref` along q_d over the frozen window, (n,) peak |tau| of the inverse
    dynamics along it over the horizon): excite.reference_level and excite.torque_peak in
    one compiled call (op by op they dispatch hundreds of small executables)."""
    t = jnp.linspace(0.0, horizon, 400)

    def f(r):
        lev = excite.reference_level(pb, r)[0]
        q, qd, qdd = jax.vmap(lambda tt: excite.references.derivatives(r, tt))(t)
        Y = jax.vmap(lambda a, b, c: pb.arm.regressor(a, b, b, c))(q, qd, qdd)
        return lev, jnp.max(jnp.abs(Y @ jnp.asarray(pb.theta)), axis=0)

    lev, tau = jax.jit(f)(ref)
    return float(lev), np.asarray(tau)


def _with_model(raw, source):
    import copy

    r = copy.deepcopy(raw)
    r["arm"]["model"] = source
    return r


def _header(c, command):
    spec, m, n = c["spec"], c["m"], c["n"]
    fmt = spec.format.upper()
    lines = [
        f"Written by `{command or 'ncptc init'}` (ncptc_jax/tune/init.py; docs/own-arm.md explains every choice).",
        f"Arm: {spec.name} ({fmt}, {n} joints, {m} base parameters); task: {c['task']}.",
        "Each value says where it came from: MODEL (read from the model file), RULE (a stated rule of `ncptc init`, "
        "with the figures it used), DEFAULT (the model states nothing: the stated default), SHIPPED (the value of the "
        "shipped n-link configs, configs/vp6242_tracking.toml and configs/panda_tracking.toml, where it does not "
        "depend on the arm). Change any of them by hand; `ncptc validate` checks the result.",
        f"Next: ncptc excite {c['out']} --out out/excite, then ncptc run out/excite/excited.toml --out out/run "
        f"(or ncptc run {c['out']} directly).",
    ]
    for w in c["notes"]:
        lines.append(f"warning: {w}")
    d = _Doc()
    for ln in lines:
        d.comment(ln)
    return "\n".join(d.lines) + "\n\n"


def _per_joint(rows, key):
    return "; ".join(f"{r['name']}: {r[key]}" for r in rows)


def _write(doc: _Doc, c: dict, sigma=None, refresh="step"):
    rows, spec = c["rows"], c["spec"]
    n = len(rows)
    kinds = {r["kind"] for r in rows}
    doc.table("run")
    doc.kv("dt", 0.001, "SHIPPED: 1 kHz control and integration step")
    doc.kv("horizon", excite.round_sig(c["horizon"], 6),
           f"RULE: T_f + 0.2 s, T_f = T_s + T_c + T_e = {c['horizon'] - 0.2:g} s (the "
           "identification time bound), so the time every parameter is within 5 % is measured")
    doc.kv("dtype", "float64", "RULE: identifying every base parameter of an n-link arm needs float64 "
           "(docs/identification.md); float32 is faster and tracks as well")
    doc.kv("record_every", 10, "400 samples kept; the metrics stream over every step")
    doc.table("arm", f"MODEL: {spec.format.upper()} '{spec.name}', {n} joints ({', '.join(r['name'] for r in rows)})")
    doc.kv("kind", "mjcf", "MJCF and URDF files alike (URDF through MuJoCo's URDF compiler)")
    doc.kv("model", c["given"], "a shipped model name" if c["shipped"] else
           "relative paths are read from this file's folder")
    doc.table("plant")
    doc.kv("kind", "mjx", "MuJoCo MJX (contacts, constraints, actuators off); 'closed_form': the library's own "
           "recursions of the same model, faster to compile")
    doc.table("initial")
    e0 = [r["R"].e0 * (1 if i % 2 == 0 else -1) for i, r in enumerate(rows)]
    doc.kv("e0", _vals(e0), "SHIPPED: +/-0.05 rad (0.005 m) alternating, a quarter of chi0, inside eq. 9's bounds")
    doc.kv("qd0", 0.0)
    ref, ref_note = c["ref"], c["ref_note"]
    doc.table("reference", ref_note + ". Offset (the centre) per joint: " + _per_joint(rows, "offset_src")
              + "; it must lie inside the position limits of [excite]")
    for k, v in ref.items():
        doc.kv(k, v)
    doc.table("ppf", "RULE: the Panda config's band, the wider of the two shipped n-link bands (0.02 rad left the "
              "Panda's light wrist joints outside; 0.05 kept every joint of both arms inside)"
              + ("; slides: a tenth, in m" if "slide" in kinds else ""))
    doc.kv("chi0", _vals([r["R"].chi0 for r in rows]))
    doc.kv("chi_inf", _vals([r["R"].chi_inf for r in rows]))
    for k, v in PPF.items():
        doc.kv(k, v)
    doc.table("controller")
    doc.kv("name", c["controller"], "--controller")
    doc.kv("compare", c["compare"], "the registered controllers init can configure")
    doc.kv("Lambda", c["Lam"].tolist(), f"RULE: {LAMBDA_FRACTION:g} x diag H at the offset pose, H by MuJoCo "
           f"(mj_fullM; armature included), 2 significant figures: each joint's inertia with the others held "
           f"(tune/init.py, docs/own-arm.md). For reference: 1 / diag(H^-1) there (mj_solveM; the inertia with the "
           f"others free) = {_vals(1.0 / c['hinv'], 3)}; largest eigenvalue of Lambda H^-1 = {c['rate']:.3g}")
    doc.kv("tau_max", _vals([r["tau_max"] for r in rows]),
           "MODEL where stated, else DEFAULT 1e9 (no clipping): " + _per_joint(rows, "tau_src"))
    for name, tab in c["tables"].items():
        doc.table(name, "SHIPPED: the gains of both shipped n-link configs (rates and times; the arm's inertia "
                  "enters through Lambda)" if name == "nclptc" else "DEFAULT: the controller's schema defaults")
        for k, v in tab.items():
            doc.kv(k, v)
    doc.table("learning", "SHIPPED: the n-link configs' learning settings (docs/method.md §12.8-12.17)")
    for k, v in LEARNING.items():
        doc.kv(k, v, {"lower": "base parameters are combinations: either sign",
                      "T_e": "the window [T_e - t_d, T_e] = [0, 2] s is frozen at T_e",
                      "eps_gain": EPS_NOTE}.get(k))
    doc.kv("refresh", refresh, f"RULE: 'block' above {BLOCK_REFRESH_ABOVE} base parameters (the per-step "
           f"eigendecomposition then dominates the step), else the paper's 'step'; this arm has {c['m']}"
           if sigma is not None else None)
    if sigma is not None:
        doc.kv("sigma", sigma[0], sigma[1])
    doc.table("excite", "For `ncptc excite` (a Fourier reference optimised for interval excitation, docs/method.md "
              "§12.22): the limits every iterate keeps")
    doc.kv("harmonics", EXCITE["harmonics"], "SHIPPED (VP-6242, Panda)")
    doc.kv("base_freq", EXCITE["base_freq"], "[Hz] SHIPPED: period 2 s = the frozen window")
    doc.kv("iters", EXCITE["iters"], "SHIPPED")
    doc.kv("q_min", _vals([r["q_min"] for r in rows]), "RULE, per joint: " + _per_joint(rows, "limit_src"))
    doc.kv("q_max", _vals([r["q_max"] for r in rows]))
    doc.kv("qd_max", _vals([r["qd_max"] for r in rows]),
           f"RULE: {SPEED_FRACTION:g} x the stated speed limit, at most the DEFAULT 2 rad/s (0.2 m/s): "
           + _per_joint(rows, "qd_src"))
    doc.kv("qdd_max", _vals([r["qdd_max"] for r in rows]),
           "DEFAULT: 15 rad/s^2 (1.5 m/s^2), the 2-link and Panda excitation figure (no model format states one)")


def init_config(model: str, out, controller: str = "nclptc", task: str = "tracking", force: bool = False,
                command: str | None = None) -> Plan:
    """Plan the config (`plan`) and write it at `out`, atomically, after checking that it
    loads (`config.load` of the written text beside `out`, so relative model paths are
    checked as they will be read). ConfigError for an existing `out` without `force`."""
    out = Path(out)
    if out.exists() and not force:
        raise ConfigError("--out", f"{out} exists; pass --force to overwrite it")
    if out.suffix != ".toml":
        raise ConfigError("--out", f"{out}: the config's file name must end in .toml")
    p = plan(model, out, controller, task, command)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f".{out.stem}.", suffix=".toml")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(p.text)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            config_mod.load(tmp)  # the written config is loadable as it stands
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return p


def main(args):
    import sys

    cmd = f"ncptc init {args.model} --out {args.out}"
    if args.controller != "nclptc":
        cmd += f" --controller {args.controller}"
    if args.task != "tracking":
        cmd += f" --task {args.task}"
    p = init_config(args.model, args.out, args.controller, args.task, force=args.force, command=cmd)
    for w in p.warnings:
        print(f"warning: {w}", file=sys.stderr)
    f = p.facts
    print(f"wrote {args.out}: {f['name']} ({f['format'].upper()}, {f['n']} joints, {f['m']} base parameters), "
          f"task {args.task}, Lambda = {f['Lambda']}, learning.sigma = {f['sigma']:g} "
          f"(IE level of the reference {f['level']:.3g})")
    return 0
