"""Run metrics (metrics.json), from the streaming accumulators of the rollout and the
recorded trajectory. Host-side numpy; no compilation."""
from __future__ import annotations

import math

import numpy as np


def _finite_or_none(x):
    x = float(x)
    return x if math.isfinite(x) else None


def _finite_list(xs):
    """Per-joint values as floats, None where not finite (a diverged run)."""
    return [_finite_or_none(v) for v in np.asarray(xs).reshape(-1)]


def settle_time(t, e, lo_inf, hi_inf):
    """Per joint: the last time the error (re-)entered the chi_inf band, i.e. the first
    sample after the last sample outside (d_lo chi_inf, d_hi chi_inf); None if it never
    settles by the end; 0 if it was inside throughout."""
    out = []
    for j in range(e.shape[1]):
        outside = ~((e[:, j] > lo_inf[j]) & (e[:, j] < hi_inf[j]))
        if not outside.any():
            out.append(0.0)
            continue
        last = int(np.nonzero(outside)[0][-1])
        out.append(float(t[last + 1]) if last + 1 < len(t) else None)
    return out


def time_below(t, ratio, level=0.05):
    """The time after which ratio stays below level (None if it does not end below)."""
    above = ~(ratio < level)
    if not above.any():
        return float(t[0])
    last = int(np.nonzero(above)[0][-1])
    return float(t[last + 1]) if last + 1 < len(t) else None


def compute(traj, theta, horizon, Tf_bound, d_lo, d_hi, chi_inf, learns=True):
    """metrics.json content. traj: a Trajectory of numpy arrays (single run); horizon:
    steps * dt [s] (the streaming integrals cover every step, whatever was recorded).

    A run diverged when any step had a non-finite q, qd or tau: `diverged` is then true and
    `divergence_time` the time of the first such step (else null); every value that is not
    finite is None (null in JSON)."""
    r, m = traj.record, traj.metrics
    t = np.asarray(r.t)
    e = np.asarray(r.q) - np.asarray(r.q_d)
    out = {
        "diverged": bool(int(m.nonfinite) > 0),
        "divergence_time": _finite_or_none(m.first_nonfinite),
        "ppb_violations": int(m.violations),
        "ppb_first_violation": _finite_or_none(m.first_violation),
        "ppb_min_margin": float(m.min_margin) if math.isfinite(float(m.min_margin)) else None,
        "settle_time": settle_time(t, e, np.asarray(d_lo) * chi_inf, np.asarray(d_hi) * chi_inf),
        "rmse": _finite_list(np.sqrt(np.asarray(m.ise) / horizon)),
        "iae": _finite_list(m.iae),
        "Tf_bound": _finite_or_none(Tf_bound),
        "ie_time": _finite_or_none(m.ie_time),
        "lambda_min_final": _finite_or_none(np.asarray(r.lambda_min)[-1]),
        "tau_peak": _finite_list(m.tau_peak),
        "tau_tv": _finite_list(np.asarray(m.tau_tv) / horizon),
        "effort": _finite_list(m.effort),
        "nonfinite_steps": int(m.nonfinite),
        "final_abs_error": _finite_list(np.abs(e[-1])),
    }
    th = np.asarray(r.theta_hat)
    if learns and th.shape[-1] == len(theta):
        ratio = np.linalg.norm(th - theta[None], axis=1) / np.linalg.norm(theta)
        ratio = np.where(np.isfinite(ratio), ratio, np.inf)
        out["param_error_final"] = float(ratio[-1]) if np.isfinite(ratio[-1]) else None
        out["param_time_5pct"] = time_below(t, ratio, 0.05)
    else:
        out["param_error_final"] = None
        out["param_time_5pct"] = None
    return out
