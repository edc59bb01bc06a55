"""Per-parameter identification metrics (metrics.compute), the param_errors figure, the
comparison columns, Tf_bound only where it holds (build.build) and the float32 IK clamp
(references.two_link_ik). Issue 15."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ncptc_jax.app import api, build, compare, figures
from ncptc_jax.sim import metrics
from ncptc_jax.laws import references

from helpers import short_config, stub_trajectory


_traj = stub_trajectory


def _compute(traj, theta, **kw):
    n = traj.record.q.shape[1]
    kw.setdefault("Tf_bound", 2.1)
    return metrics.compute(traj, np.asarray(theta, float), 1.0, kw.pop("Tf_bound"), -np.ones(n), np.ones(n),
                           0.01 * np.ones(n), **kw)


# ---------------------------------------------------------------------------------------
# 1. per-parameter metrics


def test_param_scale_floors_near_zero_parameters():
    s = metrics.param_scale(np.array([10.0, -2.0, 0.0, 1e-9]))
    assert np.allclose(s, [10.0, 2.0, 1e-2, 1e-2])
    assert np.allclose(metrics.param_scale(np.zeros(3)), 1.0)  # no scale at all: absolute error


def test_per_param_error_sees_a_small_parameter_the_norm_hides():
    """theta = (100, 1): the big one is exact from t = 0.1, the small one is 50 % off until
    t = 0.6 and 2 % off after. The norm ratio is < 5 % throughout; per parameter it is not."""
    t = np.linspace(0.0, 1.0, 11)
    theta = np.array([100.0, 1.0])
    th = np.tile(theta, (11, 1))
    th[0, 0] = 90.0  # big parameter 10 % off at t = 0
    th[:6, 1] = 0.5  # small parameter 50 % off until t = 0.5 (samples 0..5)
    th[6:, 1] = 1.02
    m = _compute(_traj(t, th), theta, param_names=("big", "small"))
    assert m["param_error_final"] == pytest.approx(0.02 / np.linalg.norm(theta))  # old key kept
    assert m["param_time_5pct"] == pytest.approx(0.1)  # the norm: < 5 % once the big one is right
    assert m["param_error_per_param_final"] == pytest.approx([0.0, 0.02])
    assert m["param_error_worst_final"] == pytest.approx(0.02)
    assert m["param_worst_name"] == "small"
    assert m["param_time_5pct_all"] == pytest.approx(0.6)  # first sample after the last one outside


def test_param_time_5pct_all_none_when_one_parameter_ends_outside():
    t = np.linspace(0.0, 1.0, 5)
    theta = np.array([1.0, 2.0, 3.0])
    th = np.tile(theta, (5, 1))
    th[-1, 2] = 3.3  # 10 % off at the last sample
    m = _compute(_traj(t, th), theta, param_names=("a", "b", "c"))
    assert m["param_time_5pct_all"] is None
    assert m["param_error_worst_final"] == pytest.approx(0.1)
    assert m["param_worst_name"] == "c"
    # exact throughout: the first sample, as time_below does for the norm
    m = _compute(_traj(t, np.tile(theta, (5, 1))), theta)
    assert m["param_time_5pct_all"] == 0.0 and m["param_error_worst_final"] == 0.0
    assert m["param_worst_name"] == "theta1"  # no names given: theta1..theta_m


def test_per_param_metrics_nonfinite_and_non_learning():
    t = np.linspace(0.0, 1.0, 4)
    theta = np.array([1.0, 2.0])
    th = np.tile(theta, (4, 1))
    th[2:, 1] = np.nan  # estimate blew up
    m = _compute(_traj(t, th), theta, param_names=("a", "b"))
    assert m["param_error_per_param_final"] == [0.0, None]
    assert m["param_error_worst_final"] is None and m["param_worst_name"] is None
    assert m["param_time_5pct_all"] is None
    assert m["param_error_final"] is None and m["param_time_5pct"] is None  # as before
    m = _compute(_traj(t, np.tile(theta, (4, 1))), theta, learns=False)
    for k in ("param_error_per_param_final", "param_error_worst_final", "param_worst_name", "param_time_5pct_all"):
        assert m[k] is None, k


def test_tf_bound_none_passes_through_compute():
    t = np.linspace(0.0, 1.0, 3)
    theta = np.array([1.0, 2.0])
    assert _compute(_traj(t, np.tile(theta, (3, 1))), theta, Tf_bound=None)["Tf_bound"] is None
    assert _compute(_traj(t, np.tile(theta, (3, 1))), theta, Tf_bound=float("nan"))["Tf_bound"] is None


def test_run_metrics_names_the_worst_parameter_of_a_real_run():
    cfg = short_config(horizon=0.05)
    cfg["learning"]["T_e"] = 0.05
    b, traj, _ = api.simulate(cfg)
    m = api.run_metrics(cfg, b, traj)
    assert len(m["param_error_per_param_final"]) == len(b.theta)
    assert m["param_worst_name"] in b.param_names
    worst = max(m["param_error_per_param_final"])
    assert m["param_error_worst_final"] == pytest.approx(worst)
    assert m["param_worst_name"] == b.param_names[m["param_error_per_param_final"].index(worst)]
    assert math.isfinite(m["param_error_worst_final"])


def test_param_errors_figure(tmp_path):
    t = np.linspace(0.0, 1.0, 50)
    theta = np.array([5.0, 1.0, 0.0])
    th = theta[None] * (1 - np.exp(-5 * t))[:, None]
    th[:, 2] = 1e-3 * np.sin(t)
    th[-5:, 1] = np.nan  # non-finite samples must not break the figure
    e = np.zeros((50, 2))
    arrs = dict(t=t, q=e, q_d=e, tau=e, lower=e - 1, upper=e + 1, theta_hat=th, theta=theta,
                learns=np.asarray(True))
    figures.run_figures(arrs, tmp_path, ("p1", "p2", "p3"), title="x")
    for f in ["errors.png", "parameters.png", "theta_norm.png", "torques.png", "param_errors.png"]:
        assert (tmp_path / f).stat().st_size > 1000, f


def test_comparison_table_has_the_per_parameter_columns():
    res = {"nclptc": {"param_error_worst_final": 0.01, "param_worst_name": "f1", "param_time_5pct_all": 0.4},
           "ftsmc": {"param_error_worst_final": None, "param_time_5pct_all": None}}
    md = compare.markdown_table(res)
    assert "worst param err final" in md and "t(all params<5%) [s]" in md
    row = [ln for ln in md.splitlines() if ln.startswith("| nclptc")][0]
    assert "**0.01 (f1)**" in row and "**0.4**" in row
    assert "| - |" in [ln for ln in md.splitlines() if ln.startswith("| ftsmc")][0]


# ---------------------------------------------------------------------------------------
# 2a. Tf_bound only for NCLPTC with a fixed freeze time


def test_tf_bound_only_for_nclptc_with_fixed_freeze():
    cfg = short_config(horizon=0.5)
    b = build.build(cfg, "nclptc")
    nc = cfg["nclptc"]
    assert b.Tf_bound == pytest.approx(float(np.max(nc["Ts"])) + nc["Tc"] + cfg["learning"]["T_e"])
    for name in ["ftsmc", "ftsmppc", "gclftc", "slotine_li", "composite_learning"]:
        assert build.build(cfg, name).Tf_bound is None, name
    cfg = short_config(horizon=0.5, **{"learning.freeze": "best"})
    assert build.build(cfg, "nclptc").Tf_bound is None


# ---------------------------------------------------------------------------------------
# 2b. the IK clamp in float32


def test_ik_clamp_works_in_float32():
    f32 = jnp.float32
    l1, l2 = jnp.asarray(0.5, f32), jnp.asarray(0.5, f32)
    for x in ([1.0, 0.0], [0.0, 1.0], [0.6, 0.8], [1.0001, 0.0], [0.0, -1.2]):  # |x| = l1 + l2, or beyond
        x = jnp.asarray(x, f32)
        c2 = (jnp.sum(x**2) - l1**2 - l2**2) / (2 * l1 * l2)
        assert float(c2) >= 1.0  # the cosine argument is at or above 1 in float32
        q = references.two_link_ik(x, l1, l2, jnp.asarray(1.0, f32))
        J = jax.jacfwd(references.two_link_ik)(x, l1, l2, jnp.asarray(1.0, f32))
        assert q.dtype == f32 and J.dtype == f32
        assert np.all(np.isfinite(np.asarray(q))) and np.all(np.isfinite(np.asarray(J))), (x, q, J)
        assert abs(float(q[1])) < 2e-3  # straight arm, to the clamp's resolution
    # the fully folded arm (cosine -1) too
    x = jnp.asarray([0.0, 0.0], f32)
    J = jax.jacfwd(references.two_link_ik)(x + jnp.asarray([1e-4, 0.0], f32), l1, l2, jnp.asarray(1.0, f32))
    assert np.all(np.isfinite(np.asarray(J)))


def test_circle_reference_touching_the_workspace_boundary_float32():
    """A circle that touches |x| = l1 + l2 at t = 0: q_d, qd_d, qdd_d finite in float32."""
    f = lambda v: jnp.asarray(v, jnp.float32)
    ref = references.CircleReference(f([0.5, 0.0]), f(0.5), f(2.0), f(0.0), f(0.5), f(0.5), f(1.0))
    for tt in (0.0, 1e-3):
        q, qd, qdd = references.derivatives(ref, f(tt))
        for v in (q, qd, qdd):
            assert v.dtype == jnp.float32
            assert np.all(np.isfinite(np.asarray(v))), (tt, q, qd, qdd)


def test_ik_unchanged_in_float64_inside_the_workspace():
    x = jnp.asarray([0.7, 0.3])
    q = references.two_link_ik(x, 0.5, 0.5, 1.0)
    assert np.allclose(np.asarray(references.two_link_fk(q, 0.5, 0.5)), np.asarray(x), atol=1e-12)
