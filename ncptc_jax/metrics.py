"""Run metrics (metrics.json), from the streaming accumulators of the rollout and the
recorded trajectory. Host-side numpy; no compilation."""
from __future__ import annotations

import math

import numpy as np


def _finite_or_none(x):
    x = float(x)
    return x if math.isfinite(x) else None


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
    steps * dt [s] (the streaming integrals cover every step, whatever was recorded)."""
    r, m = traj.record, traj.metrics
    t = np.asarray(r.t)
    e = np.asarray(r.q) - np.asarray(r.q_d)
    out = {
        "ppb_violations": int(m.violations),
        "ppb_first_violation": _finite_or_none(m.first_violation),
        "ppb_min_margin": float(m.min_margin) if math.isfinite(float(m.min_margin)) else None,
        "settle_time": settle_time(t, e, np.asarray(d_lo) * chi_inf, np.asarray(d_hi) * chi_inf),
        "rmse": [float(v) for v in np.sqrt(np.asarray(m.ise) / horizon)],
        "iae": [float(v) for v in np.asarray(m.iae)],
        "Tf_bound": _finite_or_none(Tf_bound),
        "ie_time": _finite_or_none(m.ie_time),
        "lambda_min_final": float(np.asarray(r.lambda_min)[-1]),
        "tau_peak": [float(v) for v in np.asarray(m.tau_peak)],
        "tau_tv": [float(v) / horizon for v in np.asarray(m.tau_tv)],
        "effort": [float(v) for v in np.asarray(m.effort)],
        "nonfinite_steps": int(m.nonfinite),
        "final_abs_error": [float(v) for v in np.abs(e[-1])],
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
