"""`ncptc excite CONFIG --out DIR`: a Fourier-series joint reference whose coefficients are
optimised by gradient (optax) for interval excitation, inside joint limits kept at every
iterate (docs/method.md §12.22).

The quantity optimised is the one the controller tests against sigma: the excitation
matrix Theta = sum_k W_f(t_k)^T W_f(t_k) dt of the filtered regressor (the library's own
split regressor and first-order filters, `laws.learning`) along the reference, over the
window that is frozen at T_e ([T_e - t_d, T_e], or [0, T_e] when T_e < t_d), normalised as
the IE test normalises it (`learning.lambda_min_normalised`, "trace"):

    level = lambda_min(D Theta D) / (tr(D Theta D) / m),   D = diag(nominal parameter scale).

The closed loop tracks the reference (the performance bounds keep q within chi of q_d), so
the excitation along q_d is what the controller sees, up to the tracking error. The
objective is, by excite.objective:

  * "a_optimal" (default): log(mean(ev) mean(1/ev)), the A-optimal design criterion
    (tr (D Theta D)^-1, the summed variance of least-squares estimates, made dimensionless
    by the mean eigenvalue). It is smooth, the smallest eigenvalues dominate it, and it lies
    between -log(level) - log(m) and -log(level) (mean(1/ev) is between 1/(m ev_min) and
    1/ev_min); maximising lambda_min itself is not smooth where the smallest eigenvalues
    cross, and Adam on it oscillated on the 46-parameter arm in an exploratory run (not
    kept);
  * "lambda_min": -log(level) directly;
  * "cond": log(lambda_max / lambda_min).

Whatever the objective, the iterate with the highest level is kept.

Limits. The reference is q = offset + p(t), with p the Fourier part. Scaling joint i's
coefficients scales its excursion, velocity and acceleration together, so the reference is
always the projection s(u) u of free coefficients u, s_i the largest scale <= 1 that keeps
q_min <= q <= q_max, |qd| <= qd_max and |qdd| <= qdd_max on a grid over one period
(`limit_scale`), and the loss is differentiated through that projection: every iterate, the
starting one included, is inside the limits. The final reference is checked again on a grid
8 times finer.

The computation runs in float64 (`jax.enable_x64`), whatever the run's dtype.

sigma. The written config's `learning.sigma` is SIGMA_FRACTION (0.5) of the level reached
along the optimised reference (`after.level` of excitation.json: the quantity the IE test
compares with sigma, `learning.lambda_min_normalised` with the trace normalisation, here
along q_d), rounded to two significant figures: the closed loop follows q_d within the
performance bounds, and the factor 2 leaves room for the level along the tracked q being
lower than along q_d (the shipped configs were chosen by hand at 1/7 to 1/2 of it and
declared IE before T_e). `--sigma X` takes X instead; a warning (printed and recorded in
excitation.json `warnings`) says when X is above the level reached, since IE would then
never be declared (`ie_time` null).
"""
from __future__ import annotations

import copy
import math
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from ncptc_jax.app import build
from ncptc_jax.app import config as config_mod
from ncptc_jax.app.io import atomic_write_json, atomic_write_text
from ncptc_jax.laws import learning, references
from ncptc_jax.models.numbers import finite_or_none
from ncptc_jax.app.io import to_toml


class Limits(NamedTuple):
    """Joint limits of the reference, each (n,): q_min, q_max [rad], qd_max [rad/s],
    qdd_max [rad/s^2]."""

    q_min: np.ndarray
    q_max: np.ndarray
    qd_max: np.ndarray
    qdd_max: np.ndarray


def reference_offset(cfg) -> np.ndarray:
    """(n,) centre of the optimised reference: excite.offset, else the configured
    reference's offset (sines, fourier), else its q_d(0) (steps, circle)."""
    ex, ref = cfg["excite"], cfg["reference"]
    if len(ex["offset"]):
        return np.asarray(ex["offset"], np.float64)
    if ref["kind"] in ("sines", "fourier"):
        return np.asarray(ref["offset"], np.float64)
    with jax.enable_x64(True):
        r = build.make_reference(cfg, jnp.float64)
        return np.asarray(references.derivatives(r, jnp.asarray(0.0, jnp.float64))[0])


def joint_ranges(cfg):
    """(lo, hi) (n,) the MJCF joint ranges, -inf / inf where a joint is not limited (and
    for the closed-form 2-link arm, which has none)."""
    n = cfg["n"]
    lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
    if cfg["arm"]["kind"] == "mjcf":
        from ncptc_jax.models.arm import compile_model

        m, _, _ = compile_model(cfg["arm"]["model"])
        for j in range(m.njnt):
            if m.jnt_limited[j]:
                d = int(m.jnt_dofadr[j])
                lo[d], hi[d] = m.jnt_range[j]
    return lo, hi


def limits_from(cfg, offset) -> Limits:
    """The limits `ncptc excite` keeps: excite.q_min / q_max where given, else the MJCF
    joint range where the joint is limited, else offset -/+ excite.q_span; excite.qd_max,
    excite.qdd_max. ConfigError (naming the field) if the offset is not strictly inside."""
    ex = cfg["excite"]
    lo, hi = joint_ranges(cfg)
    span = ex["q_span"]
    q_min = np.asarray(ex["q_min"], np.float64) if len(ex["q_min"]) else np.where(np.isfinite(lo), lo, offset - span)
    q_max = np.asarray(ex["q_max"], np.float64) if len(ex["q_max"]) else np.where(np.isfinite(hi), hi, offset + span)
    for i in range(len(offset)):
        if not q_min[i] < offset[i] < q_max[i]:
            raise config_mod.ConfigError(f"excite.offset[{i}]", f"{offset[i]:g} must lie strictly inside the position "
                                         f"limits ({q_min[i]:g}, {q_max[i]:g})")
    return Limits(q_min, q_max, np.asarray(ex["qd_max"], np.float64), np.asarray(ex["qdd_max"], np.float64))


def fourier_profiles(a, b, w, t):
    """Fourier part p(t) and its derivatives at times t (T,): each (T, n), closed form
    (q = offset + p)."""
    lw = w * jnp.arange(1, a.shape[-1] + 1, dtype=a.dtype)  # (L,)
    ph = t[:, None, None] * lw  # (T, 1, L)
    s, c = jnp.sin(ph), jnp.cos(ph)
    p = jnp.sum((a * s - b * c) / lw, axis=-1)
    pd = jnp.sum(a * c + b * s, axis=-1)
    pdd = jnp.sum((-a * s + b * c) * lw, axis=-1)
    return p, pd, pdd


def limit_scale(a, b, w, t, offset, lim: Limits):
    """(n,) per joint the largest s <= 1 with q_min <= offset + s p <= q_max, |s pd| <=
    qd_max and |s pdd| <= qdd_max at the times t (T,). Divisions are double-where guarded."""
    p, pd, pdd = fourier_profiles(a, b, w, t)
    tiny = 1e-300 if a.dtype == jnp.float64 else 1e-30
    up = jnp.max(p, axis=0)
    down = jnp.max(-p, axis=0)

    def cap(room, peak):
        ok = peak > tiny
        return jnp.where(ok, room / jnp.where(ok, peak, 1.0), jnp.inf)

    s = jnp.minimum(cap(lim.q_max - offset, up), cap(offset - lim.q_min, down))
    s = jnp.minimum(s, cap(lim.qd_max, jnp.max(jnp.abs(pd), axis=0)))
    s = jnp.minimum(s, cap(lim.qdd_max, jnp.max(jnp.abs(pdd), axis=0)))
    return jnp.minimum(s, 1.0)


def window_steps(cfg, sample_dt):
    """(steps to T_e, first step of the frozen window) on the sampling grid."""
    lc = cfg["learning"]
    T_e = lc["T_e"]
    steps = max(2, int(round(T_e / sample_dt)))
    start = max(0, int(round((T_e - lc["t_d"]) / sample_dt)))
    return steps, min(start, steps - 1)


def excitation_matrix(arm, ref, a_filter, sample_dt, steps, start):
    """Theta (m, m) = sum_{k >= start} W_f(t_k)^T W_f(t_k) sample_dt over t_k = k sample_dt,
    k < steps, along q_d, qd_d of `ref` (any reference pytree), with the controller's filters
    (learning.filter_init / filter_advance / filtered_regressor) started at t = 0."""
    dtype = jnp.result_type(float)
    t = jnp.arange(steps, dtype=dtype) * sample_dt
    q, qd, _ = jax.vmap(lambda tt: references.derivatives(ref, tt))(t)
    Y1, Y2 = jax.vmap(lambda qq, vv: learning.split_regressor(arm, qq, vv))(q, qd)  # (T, n, m)
    f0 = learning.filter_init(arm, q[0], qd[0])
    f0 = f0._replace(started=jnp.asarray(True))
    a_filter = jnp.asarray(a_filter, dtype)

    def body(f, x):
        y1, y2, k = x
        f = learning.filter_advance(a_filter, sample_dt, f, y1, y2)
        W = learning.filtered_regressor(a_filter, f, y1)
        return f, jnp.where(k >= start, 1.0, 0.0) * (W.T @ W)

    # the first sample is the filters' initial state (W_f(0) = a (Y1 - Y1f) + Y2f = 0)
    _, G = jax.lax.scan(body, f0, (Y1[1:], Y2[1:], jnp.arange(1, steps)))
    return jnp.sum(G, axis=0) * sample_dt


def _eigs(Theta, scale):
    Tn = scale[:, None] * Theta * scale[None, :]
    return jnp.linalg.eigvalsh(0.5 * (Tn + Tn.T))


def _level_cond(ev):
    mean = jnp.mean(ev)
    ok = (ev[0] > 0) & (mean > 0)
    level = jnp.where(ok, ev[0] / jnp.where(ok, mean, 1.0), 0.0)
    cond = jnp.where(ok, ev[-1] / jnp.where(ok, ev[0], 1.0), jnp.inf)
    return level, cond


def excitation_level(Theta, scale):
    """(level, cond) of D Theta D, D = diag(scale): level = lambda_min / mean eigenvalue
    (the IE test's 'trace' normalisation, in [0, 1]) and cond = lambda_max / lambda_min
    (inf where lambda_min <= 0). Differentiable where lambda_min is simple."""
    return _level_cond(_eigs(Theta, scale))


class Problem(NamedTuple):
    """What the optimisation needs, built once from the config (host values)."""

    arm: object
    scale: np.ndarray  # (m,) D of the IE test (learning.parameter_scale of the nominal scale)
    theta: np.ndarray  # (m,) true parameters (for the torque report)
    offset: np.ndarray  # (n,)
    lim: Limits
    w: float  # base frequency [rad/s]
    L: int
    a_filter: float
    sample_dt: float
    steps: int
    start: int
    t_check: np.ndarray  # (T,) one period, the grid the limits are kept on


def problem(cfg) -> Problem:
    ex = cfg["excite"]
    arm, theta, _ = build.make_arm(cfg)
    offset = reference_offset(cfg)
    lim = limits_from(cfg, offset)
    w = 2 * math.pi * ex["base_freq"]
    steps, start = window_steps(cfg, ex["sample_dt"])
    period = 1.0 / ex["base_freq"]
    L = ex["harmonics"]
    n_check = max(1000, 200 * L)  # >= 200 samples per period of the highest harmonic
    return Problem(arm=arm, scale=learning.parameter_scale(build.nominal_scale(cfg, theta, arm.m)), theta=np.asarray(theta, np.float64),
                   offset=offset, lim=lim, w=w, L=L, a_filter=cfg["learning"]["a"], sample_dt=ex["sample_dt"],
                   steps=steps, start=start, t_check=np.linspace(0.0, period, n_check, endpoint=False))


def _fourier(pb: Problem, a, b):
    return references.FourierReference(jnp.asarray(pb.offset), a, b, jnp.asarray(pb.w, a.dtype))


def objective_fn(pb: Problem, objective: str):
    """loss(a, b) -> (loss, (level, cond)); a, b: (n, L) float64."""
    scale = jnp.asarray(pb.scale)

    def loss(a, b):
        Theta = excitation_matrix(pb.arm, _fourier(pb, a, b), pb.a_filter, pb.sample_dt, pb.steps, pb.start)
        ev = _eigs(Theta, scale)
        tiny = 1e-300
        lo = jnp.maximum(ev[0], 1e-30 * jnp.maximum(ev[-1], tiny))  # finite log where lambda_min <= 0
        ev_f = jnp.maximum(ev, lo)
        mean = jnp.maximum(jnp.mean(ev), tiny)
        if objective == "a_optimal":  # log(mean(ev) mean(1/ev)) >= -log(level): smooth, led by the smallest
            value = jnp.log(mean) + jnp.log(jnp.mean(1.0 / ev_f))
        elif objective == "cond":
            value = jnp.log(jnp.maximum(ev[-1], tiny)) - jnp.log(lo)
        else:  # "lambda_min": -log(level), not smooth where the smallest eigenvalues cross
            value = jnp.log(mean) - jnp.log(lo)
        return value, _level_cond(ev)

    return loss


def reference_level(pb: Problem, ref):
    """(level, cond) of a given reference pytree (float64) over the same window."""
    Theta = excitation_matrix(pb.arm, ref, pb.a_filter, pb.sample_dt, pb.steps, pb.start)
    return excitation_level(Theta, jnp.asarray(pb.scale))


def check_limits(pb: Problem, a, b, refine: int = 8):
    """Peaks of the reference over one period on a grid `refine` times finer than the one
    the optimiser keeps the limits on: dict of per-joint lists and `kept` (bool)."""
    t = np.linspace(0.0, pb.t_check[-1] + (pb.t_check[1] - pb.t_check[0]), refine * len(pb.t_check), endpoint=False)
    p, pd, pdd = (np.asarray(x) for x in fourier_profiles(jnp.asarray(a), jnp.asarray(b), pb.w, jnp.asarray(t)))
    q = pb.offset + p
    tol = 1e-9
    kept = bool(np.all(q.min(0) >= pb.lim.q_min - tol) and np.all(q.max(0) <= pb.lim.q_max + tol)
                and np.all(np.abs(pd).max(0) <= pb.lim.qd_max * (1 + tol))
                and np.all(np.abs(pdd).max(0) <= pb.lim.qdd_max * (1 + tol)))
    return {"q_min": q.min(0).tolist(), "q_max": q.max(0).tolist(), "qd_peak": np.abs(pd).max(0).tolist(),
            "qdd_peak": np.abs(pdd).max(0).tolist(), "kept": kept}


def torque_peak(pb: Problem, ref, t):
    """(n,) peak |tau| of the inverse dynamics along the reference at times t (true
    parameters, the arm's regressor: what the reference asks of the motors)."""
    q, qd, qdd = jax.vmap(lambda tt: references.derivatives(ref, tt))(jnp.asarray(t))
    Y = jax.vmap(lambda a, b, c: pb.arm.regressor(a, b, b, c))(q, qd, qdd)
    return np.abs(np.asarray(Y @ jnp.asarray(pb.theta))).max(axis=0)


KEEP = 0.999  # the optimiser keeps the limits scaled by this on its grid (see optimise)


def optimise(cfg, iters: int | None = None, progress: bool = True, history: bool = False):
    """Optimise the Fourier coefficients of the config's arm for interval excitation.

    Returns a dict: a, b (n, L) lists (velocity amplitudes, limits kept), base_freq [Hz],
    offset (n,), before / start / after: {level, cond} of the configured reference, of the
    starting Fourier reference and of the optimised one, limits (the limits kept) and
    check (`check_limits` of the result), tau_peak (n,) of the result, seconds; with
    history: `levels`, the level of each iterate (the start first), and
    `kept_every_iterate`, `check_limits(...)["kept"]` of each.
    """
    ex = cfg["excite"]
    iters = ex["iters"] if iters is None else iters
    t0 = time.perf_counter()
    with jax.enable_x64(True):
        pb = problem(cfg)
        n, L = len(pb.offset), pb.L
        key = jax.random.PRNGKey(ex["seed"])
        ka, kb = jax.random.split(key)
        # start: random velocity amplitudes decaying with the harmonic (1/l), scaled into the limits
        decay = 1.0 / jnp.arange(1, L + 1, dtype=jnp.float64)
        a = jax.random.normal(ka, (n, L), jnp.float64) * decay * jnp.asarray(pb.lim.qd_max)[:, None]
        b = jax.random.normal(kb, (n, L), jnp.float64) * decay * jnp.asarray(pb.lim.qd_max)[:, None]
        t_check = jnp.asarray(pb.t_check)
        offset = jnp.asarray(pb.offset)
        # kept with a margin of 1e-3 on the grid: between its samples (>= 200 per period of the
        # highest harmonic) a peak exceeds the sampled one by less than (pi / 200)^2 / 2 ~ 1.2e-4
        lim = Limits(jnp.asarray(pb.offset - KEEP * (pb.offset - pb.lim.q_min)),
                     jnp.asarray(pb.offset + KEEP * (pb.lim.q_max - pb.offset)),
                     jnp.asarray(KEEP * pb.lim.qd_max), jnp.asarray(KEEP * pb.lim.qdd_max))

        def project(a, b):
            s = limit_scale(a, b, pb.w, t_check, offset, lim)[:, None]
            return a * s, b * s

        loss = objective_fn(pb, ex["objective"])
        # the optimiser works on free coefficients u relative to the limits' velocity scale
        # (O(1)); the reference is always their projection s(u) u into the limits, and the
        # loss is differentiated through the projection (limit_scale), so every iterate is
        # inside the limits and the gradient knows it.
        unit = jnp.asarray(pb.lim.qd_max)[:, None]

        def loss_u(u):
            a, b = project(u[0] * unit, u[1] * unit)
            value, aux = loss(a, b)
            return value, (aux, a, b)

        grad = jax.jit(jax.value_and_grad(loss_u, has_aux=True))
        opt = optax.adam(ex["lr"])
        a, b = project(a, b)
        u = (a / unit, b / unit)
        state = opt.init(u)
        # one compiled call (op by op, the vmapped regressor dispatches hundreds of executables)
        before = jax.jit(lambda r: reference_level(pb, r))(build.make_reference(cfg, jnp.float64))
        levels, kept, best, start_aux = [], [], None, None
        bar = tqdm(range(iters + 1), desc="excite", disable=not progress)
        for it in bar:
            (_, (aux, a, b)), g = grad(u)
            lev = float(aux[0])
            levels.append(lev)
            if history:  # the limits of every iterate, on the fine grid of check_limits
                kept.append(check_limits(pb, np.asarray(a), np.asarray(b))["kept"])
            start_aux = aux if it == 0 else start_aux
            if best is None or lev > best[0]:
                best = (lev, a, b, aux)
            bar.set_postfix(level=f"{lev:.3g}", best=f"{best[0]:.3g}")
            if it == iters:
                break
            upd, state = opt.update(g, state, u)
            u = optax.apply_updates(u, upd)
        _, a, b, aux = best
        a_np, b_np = np.asarray(a), np.asarray(b)
        ref_after = _fourier(pb, a, b)
        t_tau = np.linspace(0.0, pb.t_check[-1], 200)
        res = {
            "a": a_np.tolist(), "b": b_np.tolist(), "base_freq": ex["base_freq"], "offset": pb.offset.tolist(),
            "objective": ex["objective"], "iters": iters,
            "window": [pb.start * pb.sample_dt, pb.steps * pb.sample_dt], "sample_dt": pb.sample_dt,
            "before": {"level": float(before[0]), "cond": finite_or_none(before[1])},
            "start": {"level": float(start_aux[0]), "cond": finite_or_none(start_aux[1])},
            "after": {"level": float(aux[0]), "cond": finite_or_none(aux[1])},
            "limits": {k: np.asarray(v).tolist() for k, v in pb.lim._asdict().items()},
            "check": check_limits(pb, a_np, b_np),
            "tau_peak": torque_peak(pb, ref_after, t_tau).tolist(),
            "seconds": time.perf_counter() - t0,
        }
        if history:
            res["levels"] = levels
            res["kept_every_iterate"] = kept
        return res


SIGMA_FRACTION = 0.5  # learning.sigma = this x the level reached along the optimised reference


def round_sig(x: float, digits: int = 2) -> float:
    """x rounded to `digits` significant figures (0 stays 0)."""
    x = float(x)
    if x == 0 or not math.isfinite(x):
        return x
    return float(f"{x:.{digits - 1}e}")


def check_sigma(sigma):
    """--sigma: None, or a finite number > 0 (ConfigError naming the flag)."""
    if sigma is not None and not (math.isfinite(sigma) and sigma > 0):
        raise config_mod.ConfigError("--sigma", f"{sigma!r}: must be a finite number > 0")
    return sigma


def choose_sigma(cfg, level: float, sigma=None) -> tuple[dict, list[str]]:
    """({value, source, level}, warnings): learning.sigma for the written config. Given
    `sigma` (--sigma), that value, with a warning when it is above `level`; otherwise
    SIGMA_FRACTION x level to two significant figures, or the config's own sigma (with a
    warning) where the reference reaches no excitation at all (level 0)."""
    warns = []
    if sigma is not None:
        out = {"value": float(sigma), "source": "--sigma", "level": level}
        if sigma > level:
            warns.append(f"learning.sigma: --sigma {sigma:g} is above the excitation level the optimised reference "
                         f"reaches ({level:.3g}): interval excitation will not be declared (ie_time null); "
                         f"choose sigma <= {level:.3g} (the default is {SIGMA_FRACTION:g} x that)")
        return out, warns
    if not level > 0:
        old = cfg["learning"]["sigma"]
        warns.append(f"learning.sigma: the optimised reference reaches no excitation (level {level:.3g}), so sigma "
                     f"stays at the config's {old:g} and interval excitation will not be declared; more harmonics, "
                     "iterations or wider limits may help")
        return {"value": old, "source": "the config (no excitation reached)", "level": level}, warns
    value = round_sig(SIGMA_FRACTION * level)
    return {"value": value, "source": f"{SIGMA_FRACTION:g} x the level reached along the optimised reference",
            "level": level}, warns


def torque_warnings(cfg, res) -> list[str]:
    """A warning per joint whose peak torque along the optimised reference (inverse
    dynamics, true model) exceeds a finite controller.tau_max (the controller would clip)."""
    tau_max = np.broadcast_to(np.asarray(cfg["controller"]["tau_max"], np.float64), (cfg["n"],))
    out = []
    for i, (peak, lim) in enumerate(zip(res["tau_peak"], tau_max)):
        if math.isfinite(lim) and peak > lim:
            out.append(f"controller.tau_max[{i}]: the optimised reference needs {peak:.3g} (inverse dynamics, true "
                       f"model) against the limit {lim:g}; the torque will be clipped (lower excite.qd_max / qdd_max)")
    return out


def excited_raw(cfg, res) -> dict:
    """The config's parsed TOML with its reference replaced by the optimised Fourier one,
    and learning.sigma by res["sigma"]["value"] where the result carries it (`choose_sigma`)."""
    raw = copy.deepcopy(cfg["_raw"])
    raw["reference"] = {"kind": "fourier", "offset": res["offset"], "a": res["a"], "b": res["b"],
                        "base_freq": res["base_freq"]}
    if "sigma" in res and isinstance(raw.get("learning"), dict):
        raw["learning"]["sigma"] = res["sigma"]["value"]
    return raw


def write(cfg, res, out: Path, name: str = "excited.toml") -> Path:
    """Write OUT/excited.toml (a complete config: validated before it is written) and
    OUT/excitation.json (the report), atomically. Nothing is continued or merged: an
    earlier excitation.json is removed before the config is written and the new one is
    written last, so an excitation.json present always belongs to the excited.toml beside it."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    raw = excited_raw(cfg, res)
    config_mod.validate(raw)  # the written config is loadable as it stands
    (out / "excitation.json").unlink(missing_ok=True)
    head = (f"# written by `ncptc excite` from {cfg.get('_path', '?')}: reference optimised for interval excitation\n"
            f"# excitation level (lambda_min / mean eigenvalue of D Theta D over the window {res['window']} s): "
            f"{res['before']['level']:.3g} before, {res['after']['level']:.3g} after\n")
    if "sigma" in res:
        head += f"# learning.sigma = {res['sigma']['value']:g}: {res['sigma']['source']}\n"
    for w in res.get("warnings", []):
        head += f"# warning: {w}\n"
    head += "\n"
    path = out / name
    atomic_write_text(path, head + to_toml(raw))
    atomic_write_json(out / "excitation.json", res)
    return path


def main(args):
    import sys

    sigma = check_sigma(getattr(args, "sigma", None))  # before anything is built
    cfg = config_mod.load(args.config)
    res = optimise(cfg, iters=args.iters, progress=not args.no_progress)
    res["sigma"], warns = choose_sigma(cfg, res["after"]["level"], sigma)
    res["warnings"] = warns + torque_warnings(cfg, res)
    for w in res["warnings"]:
        print(f"warning: {w}", file=sys.stderr)
    path = write(cfg, res, Path(args.out))
    print(f"excitation level {res['before']['level']:.3g} (configured reference) -> {res['after']['level']:.3g} "
          f"(cond {res['before']['cond'] or float('inf'):.3g} -> {res['after']['cond'] or float('inf'):.3g}); "
          f"learning.sigma = {res['sigma']['value']:g} ({res['sigma']['source']}); "
          f"limits kept: {res['check']['kept']}; wrote {path} and {Path(args.out) / 'excitation.json'} "
          f"({res['seconds']:.1f} s)")
    return 0
