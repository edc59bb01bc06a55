"""Issue 19: parameter metrics against the parameters in force (payload fault),
`payload_change_time`, where the controllers' nominal model comes from
(`nominal_model_source`, one line from `ncptc run` / `ncptc compare`) and run.dtype = "auto"
(float64 by the environment variable JAX_ENABLE_X64 alone)."""
import copy
import json
import math
import tomllib

import jax.numpy as jnp
import numpy as np
import pytest

from ncptc_jax.app import build
from ncptc_jax import cli
from ncptc_jax.sim import metrics
from ncptc_jax.app.config import SCHEMA, load, validate

from helpers import ROOT, raw_config, short_config, stub_trajectory

PAYLOAD1 = ROOT / "configs" / "faults" / "case1_payload.toml"
DEFAULT_LINE = ("controller.theta_nominal: defaults to the true plant parameters rounded to one significant "
                "figure (set controller.theta_nominal to decouple)")
CONFIG_LINE = "controller.theta_nominal: from the config"


_traj = stub_trajectory


def _compute(traj, theta, horizon=1.0, **kw):
    n = traj.record.q.shape[1]
    return metrics.compute(traj, np.asarray(theta, float), horizon, None, -np.ones(n), np.ones(n),
                           0.01 * np.ones(n), **kw)


# ---------------------------------------------------------------------------------------
# 1. metrics against the parameters in force


def test_theta_in_force_is_documented_and_piecewise():
    assert "theta_in_force" in metrics.compute.__doc__ and "payload_change_time" in metrics.compute.__doc__
    t = np.array([0.0, 0.5, 1.0, 1.5], np.float32)
    th = metrics.theta_in_force(t, [1.0, 2.0], [1.3, 2.6], 1.0)
    np.testing.assert_allclose(th, [[1.0, 2.0], [1.0, 2.0], [1.3, 2.6], [1.3, 2.6]])  # t >= payload_time: new
    np.testing.assert_allclose(metrics.theta_in_force(t, [1.0, 2.0], None, 1.0), np.tile([1.0, 2.0], (4, 1)))
    np.testing.assert_allclose(metrics.theta_in_force(t, [1.0, 2.0], [1.3, 2.6], math.inf), np.tile([1.0, 2.0], (4, 1)))
    # the per-row scale of a (T, m) theta is the (m,) scale of each row
    rows = np.array([[10.0, 0.0], [0.0, 0.0]])
    np.testing.assert_allclose(metrics.param_scale(rows), [[10.0, 1e-2], [1.0, 1.0]])


def test_synthetic_tracking_estimate_has_small_error_after_the_change():
    """theta_hat follows theta before t = 0.5 and 1.3 theta from t = 0.6 on (lagging one
    sample): every error is against the parameters in force, so it ends ~0 (the old metrics
    said 0.3) and the 5 % times are 0.6."""
    t = np.linspace(0.0, 1.0, 11)
    theta = np.array([2.0, 1.0])
    th = np.tile(theta, (11, 1))
    th[6:] = 1.3 * theta
    m = _compute(_traj(t, th), theta, theta_after=1.3 * theta, payload_time=0.5)
    assert m["payload_change_time"] == 0.5
    assert m["theta_in_force_final"] == pytest.approx(list(1.3 * theta))
    assert m["param_error_final"] == pytest.approx(0.0, abs=1e-12)
    assert m["param_error_per_param_final"] == pytest.approx([0.0, 0.0], abs=1e-12)
    assert m["param_time_5pct"] == pytest.approx(0.6) and m["param_time_5pct_all"] == pytest.approx(0.6)
    old = _compute(_traj(t, th), theta)  # no payload given: against theta throughout (the old behaviour)
    assert old["param_error_final"] == pytest.approx(0.3) and old["payload_change_time"] is None
    assert old["theta_in_force_final"] == pytest.approx(list(theta))
    # a change at or after the horizon is no change within it
    m = _compute(_traj(t, np.tile(theta, (11, 1))), theta, theta_after=1.3 * theta, payload_time=1.0)
    assert m["payload_change_time"] is None and m["param_error_final"] == 0.0


def _write_payload_config(tmp_path, horizon, payload_time, extra=""):
    p = tmp_path / "payload.toml"
    p.write_text(f'base = "{PAYLOAD1}"\n[run]\nhorizon = {horizon}\n[faults]\npayload_time = {payload_time}\n{extra}')
    return p


def test_case1_payload_run_reports_against_the_new_parameters(tmp_path, capsys):
    """`ncptc run` on the Case 1 payload fault (configs/faults/case1_payload.toml: every
    plant parameter x payload_scale = 1.3), 3 s with the change at 1.5 s. The final errors
    are against 1.3 theta; NCLPTC's estimate, frozen at T_e = 0.3 s, is stale after the
    change and the metrics now say so (~1 - 1/1.3 = 0.23). An estimate that re-identifies
    the new payload (within 3e-4, from t = 1.6 s on) has a small final error."""
    cfgp = _write_payload_config(tmp_path, 3.0, 1.5)
    cfg = load(cfgp)
    scale = cfg["faults"]["payload_scale"]
    assert scale == 1.3 and cfg["faults"]["payload_time"] == 1.5  # read from the shipped fault config
    assert cli.main(["run", str(cfgp), "--out", str(tmp_path / "r"), "--no-figures"]) == 0
    assert DEFAULT_LINE in capsys.readouterr().out.splitlines()
    m = json.loads((tmp_path / "r" / "metrics.json").read_text())
    z = np.load(tmp_path / "r" / "trajectory.npz")
    theta, new = z["theta"], z["theta"] * scale
    assert m["payload_change_time"] == 1.5
    assert m["nominal_model_source"] == build.NOMINAL_FROM_PLANT
    np.testing.assert_allclose(m["theta_in_force_final"], new, rtol=1e-12)
    rel = np.abs(z["theta_hat"][-1].astype(np.float64) - new) / metrics.param_scale(new)
    np.testing.assert_allclose(m["param_error_per_param_final"], rel, rtol=1e-9)
    assert m["param_error_worst_final"] == pytest.approx(rel.max())
    assert m["param_error_final"] == pytest.approx(1 - 1 / scale, abs=0.01)  # the stale estimate is visible

    # an estimate that tracks the new payload: small final error against the new parameters
    b = build.build(cfg)
    assert b.payload_time == 1.5
    np.testing.assert_allclose(b.theta_after, theta * scale)
    t = z["t"]
    th = z["theta_hat"].astype(np.float64)
    th[t >= np.float32(1.6)] = new * (1 + 3e-4)
    tr = _traj(t, th)
    kw = dict(learns=True, param_names=b.param_names)
    got = _compute(tr, b.theta, horizon=3.0, theta_after=b.theta_after, payload_time=b.payload_time, **kw)
    assert got["param_error_worst_final"] < 1e-3
    assert max(got["param_error_per_param_final"]) < 1e-3
    assert got["param_error_final"] < 1e-3
    assert got["param_time_5pct_all"] == pytest.approx(1.6, abs=2e-3)
    assert got["param_time_5pct"] is not None and got["param_time_5pct"] <= got["param_time_5pct_all"]
    before = _compute(tr, b.theta, horizon=3.0, **kw)  # against the pre-change theta, as before the fix
    assert before["param_error_final"] == pytest.approx(scale - 1, rel=1e-2)
    assert before["param_time_5pct_all"] is None


def test_no_payload_change_within_the_horizon(tmp_path, capsys):
    """`ncptc compare` (one baseline, 20 steps): payload_time = horizon is never reached
    (payload_change_time None); theta_nominal given: 'from the config' printed and recorded."""
    nominal = "[controller]\ntheta_nominal = [0.3, 0.06, 0.04, 5.0, 1.0, 0.2, 0.1]\n"
    cfgp = _write_payload_config(tmp_path, 0.02, 0.02, nominal + "[learning]\nT_e = 0.02\n")
    assert build.build(load(cfgp)).payload_time == 0.02  # configured; the run ends before it
    assert cli.main(["compare", str(cfgp), "--out", str(tmp_path / "c"), "--controllers", "ftsmc"]) == 0
    assert CONFIG_LINE in capsys.readouterr().out.splitlines()
    res = json.loads((tmp_path / "c" / "comparison.json").read_text())
    assert res["nominal_model_source"] == build.NOMINAL_FROM_CONFIG
    m = res["controllers"]["ftsmc"]
    assert m["nominal_model_source"] == build.NOMINAL_FROM_CONFIG
    assert m["payload_change_time"] is None
    assert m["theta_in_force_final"] is None and m["param_error_final"] is None  # ftsmc does not learn


# ---------------------------------------------------------------------------------------
# 2. where the nominal model comes from


def test_nominal_model_source():
    cfg = short_config()
    assert build.nominal_model_source(cfg) == (build.NOMINAL_FROM_PLANT, DEFAULT_LINE)
    cfg = short_config(**{"controller.theta_nominal": [0.3, 0.06, 0.04, 5.0, 1.0, 0.2, 0.1]})
    assert build.nominal_model_source(cfg) == (build.NOMINAL_FROM_CONFIG, CONFIG_LINE)


# ---------------------------------------------------------------------------------------
# 3. run.dtype = "auto"


def _auto_config():
    raw = copy.deepcopy(raw_config())
    del raw["run"]["dtype"]  # the default
    raw["run"]["horizon"] = 0.05
    raw["learning"]["T_e"] = 0.05
    return validate(raw)


def _float_leaves(b):
    import jax

    return [x for x in jax.tree_util.tree_leaves(b.params) if jnp.issubdtype(x.dtype, jnp.floating)]


def test_dtype_auto_follows_the_environment_variable(monkeypatch):
    assert SCHEMA["run"]["dtype"][1] == "auto"
    cfg = _auto_config()
    assert cfg["run"]["dtype"] == "auto"
    monkeypatch.setenv("JAX_ENABLE_X64", "1")
    b = build.build(cfg)
    assert b.dtype == jnp.float64
    leaves = _float_leaves(b)
    assert leaves and all(x.dtype == jnp.float64 for x in leaves)
    for off in ("0", "false", ""):
        monkeypatch.setenv("JAX_ENABLE_X64", off)
        assert build.resolve_dtype("auto") == "float32"
    monkeypatch.delenv("JAX_ENABLE_X64")
    # jax_enable_x64 is on in this test process (conftest): "auto" ignores it
    import jax

    assert jax.config.read("jax_enable_x64")
    b = build.build(cfg)
    assert b.dtype == jnp.float32
    assert all(x.dtype == jnp.float32 for x in _float_leaves(b))


def test_explicit_dtype_and_shipped_configs_unaffected(monkeypatch):
    monkeypatch.setenv("JAX_ENABLE_X64", "true")
    assert build.resolve_dtype("float32") == "float32" and build.resolve_dtype("float64") == "float64"
    assert build.build(short_config(horizon=0.05)).dtype == jnp.float32  # case1 says float32
    paths = sorted((ROOT / "configs").glob("*.toml")) + sorted((ROOT / "configs" / "faults").glob("*.toml"))
    for p in paths:
        cfg = load(p)
        assert cfg["run"]["dtype"] in ("float32", "float64"), p  # explicit, directly or by its base
        assert build.resolve_dtype(cfg["run"]["dtype"]) == cfg["run"]["dtype"], p
    with open(ROOT / "configs" / "case1_regulation.toml", "rb") as fh:
        assert tomllib.load(fh)["run"]["dtype"] == "float32"
