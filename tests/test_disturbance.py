"""Learning under disturbances and payload changes (README, Robustness; docs/method.md
§12.23): bias torques in the regressor, a window that is never frozen, the robust term at
its design bound."""
import pathlib

import jax.numpy as jnp
import numpy as np

from ncptc_jax.app import build, config
from ncptc_jax.app.api import run_metrics, simulate
from ncptc_jax.controllers.base import WithBias
from ncptc_jax.laws import learning
from ncptc_jax.models import two_link

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_with_bias_regressor_and_split():
    arm = two_link.TwoLinkArm()
    wb = WithBias(arm)
    assert (wb.n, wb.m, wb.n_bias) == (2, 9, 2) and wb.param_names[-2:] == ("bias1", "bias2")
    assert hash(wb) == hash(WithBias(two_link.TwoLinkArm())) and wb == WithBias(two_link.TwoLinkArm())
    rng = np.random.default_rng(0)
    theta = jnp.asarray(two_link.theta_from_physical(two_link.TwoLinkPhysical(1.0, 0.5, 0.5, 0.5, 0.25, 0.25, 0.02, 0.01, 0.2, 0.1)))
    d = jnp.asarray([0.7, -0.3])
    for _ in range(3):
        q, qd, v, a = (jnp.asarray(rng.normal(size=2)) for _ in range(4))
        np.testing.assert_allclose(wb.regressor(q, qd, v, a) @ jnp.concatenate([theta, d]),
                                   arm.regressor(q, qd, v, a) @ theta + d, atol=1e-12)
        Y1, Y2 = learning.split_regressor(wb, q, qd)
        Y1i, Y2i = learning.split_regressor(arm, q, qd)
        np.testing.assert_allclose(Y1[:, :7], Y1i, atol=1e-12)
        np.testing.assert_array_equal(Y1[:, 7:], 0.0)  # a constant torque has no d/dt part
        np.testing.assert_allclose(Y2 @ jnp.concatenate([theta, d]), Y2i @ theta + d, atol=1e-12)


def test_bias_terms_build_symmetric_bounds_and_extra_parameters():
    cfg = config.load(ROOT / "configs" / "excitation" / "two_link_disturbance.toml")
    b = build.build(cfg)
    ctrl, g = b.scenario.controller, b.params.gains
    assert ctrl.arm.m == 9 and b.theta.shape == (7,)
    lg = g.learn
    np.testing.assert_allclose(np.asarray(lg.lower[7:]), -np.asarray(lg.upper[7:]))
    np.testing.assert_allclose(np.asarray(lg.upper[7:]), cfg["learning"]["box"] * cfg["learning"]["bias_scale"])


def test_bias_terms_identify_a_constant_disturbance():
    """Constant disturbance torque on the exciting 2-link run: with the bias torques the
    disturbance is in the model class; it is identified (bias = -d) with every parameter,
    inside the bounds. Without them the same run leaves the bounds and misidentifies."""
    path = ROOT / "configs" / "excitation" / "two_link_disturbance.toml"
    cfg = config.load(path)
    b, traj, _ = simulate(cfg)
    m = run_metrics(cfg, b, traj)
    assert m["ppb_violations"] == 0
    np.testing.assert_allclose(m["bias_hat_final"], -np.asarray(cfg["faults"]["d_bias"]), atol=2e-3)
    assert m["param_error_worst_final"] < 1e-3 and m["param_time_5pct_all"] <= m["Tf_bound"]
    cfg0 = config.load(path, {"learning.bias_terms": False})
    b0, traj0, _ = simulate(cfg0)
    m0 = run_metrics(cfg0, b0, traj0)
    assert m0["bias_hat_final"] is None
    assert m0["ppb_violations"] > 0 and m0["param_error_worst_final"] > 0.1


def test_robust_term_and_open_window_keep_case1_inside_under_the_shipped_disturbance():
    cfg = config.load(ROOT / "configs" / "faults" / "case1_disturbance_robust.toml")
    assert any(w.startswith("learning.T_e") for w in config.config_warnings(cfg))
    b, traj, _ = simulate(cfg)
    assert b.Tf_bound is None  # no predefined identification time without a freeze
    m = run_metrics(cfg, b, traj)
    assert m["ppb_violations"] == 0 and not m["diverged"]
    # the documented bound under a disturbance: the projection box, |theta_hat_i| <= box s_i
    th = np.asarray(traj.record.theta_hat)
    ub = cfg["learning"]["box"] * build.nominal_scale(cfg, b.theta, 7)
    assert np.all(th <= ub * (1 + 1e-6)) and np.all(th >= -1e-9)


def test_open_window_relearns_the_payload_and_re_enters():
    shipped = config.load(ROOT / "configs" / "faults" / "case2_payload.toml")
    relearn = config.load(ROOT / "configs" / "faults" / "case2_payload_relearn.toml")
    ms = run_metrics(shipped, *simulate(shipped)[:2])
    mr = run_metrics(relearn, *simulate(relearn)[:2])
    assert ms["ppb_reentered"] is False
    assert mr["ppb_reentered"] is True and mr["ppb_violations"] < ms["ppb_violations"] / 5
    assert mr["param_error_worst_final"] < 0.02 < ms["param_error_worst_final"]  # against the new payload
