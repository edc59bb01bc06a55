"""Run metrics (metrics.json), from the streaming accumulators of the rollout and the
recorded trajectory. Host-side numpy; no compilation."""
from __future__ import annotations

import math

import numpy as np

from ncptc_jax.laws import learning
from ncptc_jax.models.numbers import finite_or_none


def _finite_list(xs):
    """Per-joint values as floats, None where not finite (a diverged run)."""
    return [finite_or_none(v) for v in np.asarray(xs).reshape(-1)]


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


PARAM_SCALE_FLOOR = learning.PARAM_SCALE_FLOOR  # relative to max_j |theta_j|


def param_scale(theta):
    """(m,) scale s_i of each parameter for its relative error: s_i = max(|theta_i|,
    1e-3 max_j |theta_j|), so a parameter that is (near) 0 is measured against 1e-3 of the
    largest one instead of dividing by ~0. If every theta_j is 0 the scale is 1 (absolute
    error). theta may also be (T, m) (`theta_in_force`): the scale of each row. The same
    scale as the IE normalisation's (learning.parameter_scale)."""
    return learning.parameter_scale(theta)


def theta_in_force(t, theta, theta_after=None, payload_time=math.inf):
    """(T, m) the true parameters in force at each recorded time t: theta before
    payload_time, theta_after from it on (the payload fault: the rollout steps the plant
    with plant_params_after once t >= faults.payload_time; the comparison is made in t's
    dtype, as there). theta_after None or payload_time inf: theta throughout."""
    t = np.asarray(t)
    theta = np.asarray(theta, dtype=np.float64)
    out = np.broadcast_to(theta, (len(t),) + theta.shape).copy()
    if theta_after is not None and payload_time is not None and math.isfinite(float(payload_time)):
        after = t >= np.asarray(payload_time, dtype=t.dtype if t.dtype.kind == "f" else np.float64)
        out[after] = np.asarray(theta_after, dtype=np.float64)
    return out


def param_relative_errors(theta_hat, theta):
    """(T, m) |theta_hat_i - theta_i| / s_i (s_i: `param_scale`); inf where not finite.
    theta: (m,), or (T, m) for the parameters in force at each sample (`theta_in_force`)."""
    theta = np.asarray(theta, dtype=np.float64)
    if theta.ndim == 1:
        theta = theta[None]
    rel = np.abs(np.asarray(theta_hat, dtype=np.float64) - theta) / param_scale(theta)
    return np.where(np.isfinite(rel), rel, np.inf)


def _reentry(m, dt):
    left = int(m.violations) > 0
    last = float(m.last_violation)
    back = left and bool(m.inside_now)
    return {"ppb_last_violation": last if left and math.isfinite(last) else None,
            "ppb_reentered": back if left else None,
            "ppb_reentry_time": (last + (dt or 0.0)) if back and math.isfinite(last) else None}


def compute(traj, theta, horizon, Tf_bound, d_lo, d_hi, chi_inf, learns=True, param_names=None,
            theta_after=None, payload_time=math.inf, dt=None):
    """metrics.json content. traj: a Trajectory of numpy arrays (single run); horizon:
    steps * dt [s] (the streaming integrals cover every step, whatever was recorded);
    Tf_bound: NCLPTC's T_s + T_c + T_e, or None where there is no such bound (build.build);
    param_names: (m,) names of the parameters (Built.param_names), else theta1..theta_m;
    theta_after, payload_time: the payload fault (Built.theta_after, Built.payload_time):
    the true parameters from payload_time on (None / inf: no change).

    payload_change_time: payload_time if the parameters change within the horizon (at a
    control step t < horizon), else None.

    Bounds (every step, against the configured bounds whatever the recovery policy):
    ppb_violations, ppb_first_violation, ppb_min_margin; ppb_last_violation: the time of
    the last step outside (None if none); ppb_reentered: True if the error left the bounds
    and was inside again at the last step (None if it never left); ppb_reentry_time: the
    time from which it stays inside to the end, the last violation + dt (None if it never
    left or is outside at the end).

    A run diverged when any step had a non-finite q, qd or tau: `diverged` is then true and
    `divergence_time` the time of the first such step (else null); every value that is not
    finite is None (null in JSON).

    Parameter identification (learning controllers; None otherwise), on the recorded samples.
    theta below is theta_in_force(t): at each sample the true parameters in force at that
    time (`theta_in_force`: theta before a payload change, theta * payload_scale after), so
    an estimate that has tracked the new payload has error ~0, and the times below are the
    times after which the error against the parameters in force stays small (None if it
    does not end small);
      theta_in_force_final: (m,) the parameters in force at the last sample, the ones the
        final errors are taken against;
      param_error_final, param_time_5pct: ||theta_hat - theta|| / ||theta|| at the end, and
        the time after which it stays < 5 % (dominated by the largest parameter);
      param_error_per_param_final: (m,) |theta_hat_i - theta_i| / s_i at the end, with
        s_i = max(|theta_i|, 1e-3 max_j |theta_j|) (`param_scale`: |theta_i| except for
        parameters near 0, which are measured against 1e-3 of the largest);
      param_error_worst_final: the largest of them; param_worst_name: its parameter's name;
      param_time_5pct_all: the time after which EVERY parameter stays within 5 % of its own
        scale (max_i of the relative errors < 0.05, as `time_below`), None if never.
    A non-finite estimate makes its error None, and the worst error / name None.
    bias_hat_final: (n,) the estimated constant torques [N m] with learning.bias_terms (the
    columns of theta_hat after the arm's parameters), else None; the parameter figures
    above are of the arm's parameters only."""
    r, m = traj.record, traj.metrics
    t = np.asarray(r.t)
    e = np.asarray(r.q) - np.asarray(r.q_d)
    out = {
        "diverged": bool(int(m.nonfinite) > 0),
        "divergence_time": finite_or_none(m.first_nonfinite),
        "ppb_violations": int(m.violations),
        "ppb_first_violation": finite_or_none(m.first_violation),
        "ppb_min_margin": finite_or_none(m.min_margin),
        **_reentry(m, dt),
        "settle_time": settle_time(t, e, np.asarray(d_lo) * chi_inf, np.asarray(d_hi) * chi_inf),
        "rmse": _finite_list(np.sqrt(np.asarray(m.ise) / horizon)),
        "iae": _finite_list(m.iae),
        "Tf_bound": None if Tf_bound is None else finite_or_none(Tf_bound),
        "ie_time": finite_or_none(m.ie_time),
        "lambda_min_final": finite_or_none(np.asarray(r.lambda_min)[-1]),
        "tau_peak": _finite_list(m.tau_peak),
        "tau_tv": _finite_list(np.asarray(m.tau_tv) / horizon),
        "effort": _finite_list(m.effort),
        "nonfinite_steps": int(m.nonfinite),
        "final_abs_error": _finite_list(np.abs(e[-1])),
    }
    # the rollout's steps are at t = k dt < horizon: a change at payload_time >= horizon never happens
    changes = theta_after is not None and payload_time is not None and math.isfinite(float(payload_time)) \
        and float(payload_time) < horizon * (1 - 1e-9)
    out["payload_change_time"] = float(payload_time) if changes else None
    th = np.asarray(r.theta_hat)
    theta = np.asarray(theta, dtype=np.float64)
    out["bias_hat_final"] = None
    if learns and th.shape[-1] > len(theta):  # learning.bias_terms: the n bias torques follow theta
        out["bias_hat_final"] = _finite_list(th[-1, len(theta):]) if len(t) else None
        th = th[:, :len(theta)]
    if learns and th.shape[-1] == len(theta):
        th_t = theta_in_force(t, theta, theta_after if changes else None, payload_time if changes else math.inf)
        out["theta_in_force_final"] = _finite_list(th_t[-1]) if len(t) else None
        ratio = np.linalg.norm(th - th_t, axis=1) / np.linalg.norm(th_t, axis=1)
        ratio = np.where(np.isfinite(ratio), ratio, np.inf)
        out["param_error_final"] = float(ratio[-1]) if np.isfinite(ratio[-1]) else None
        out["param_time_5pct"] = time_below(t, ratio, 0.05)
        rel = param_relative_errors(th, th_t)  # (T, m), inf where not finite
        final = rel[-1]
        out["param_error_per_param_final"] = _finite_list(final)
        worst = int(np.argmax(final)) if final.size else None
        ok = worst is not None and bool(np.all(np.isfinite(final)))
        names = tuple(param_names) if param_names is not None and len(param_names) == len(theta) \
            else tuple(f"theta{i + 1}" for i in range(len(theta)))
        out["param_error_worst_final"] = float(final[worst]) if ok else None
        out["param_worst_name"] = str(names[worst]) if ok else None
        out["param_time_5pct_all"] = time_below(t, rel.max(axis=1), 0.05) if final.size else None
    else:
        for k in ("theta_in_force_final", "param_error_final", "param_time_5pct", "param_error_per_param_final",
                  "param_error_worst_final", "param_worst_name", "param_time_5pct_all"):
            out[k] = None
    return out
