"""The fault matrix: every shipped fault config on both paper cases, short horizon.
Documented behaviour: the run finishes with finite values; the bounds are kept, or the
violation is reported (count, first time, negative margin) - never NaN."""
import pathlib

import numpy as np
import pytest

from ncptc_jax.app import config
from ncptc_jax.app.api import run_metrics, simulate

FAULTS = sorted((pathlib.Path(__file__).resolve().parents[1] / "configs" / "faults").glob("*.toml"))


def _short(path, horizon=0.8):
    c = config.load(path)
    c["run"]["horizon"] = horizon
    c["learning"]["T_e"] = min(c["learning"]["T_e"], horizon)
    if c["faults"]["payload_time"] != float("inf"):
        c["faults"]["payload_time"] = 0.5
    return c


def test_matrix_is_complete():
    names = {p.stem for p in FAULTS}
    for case in ("case1", "case2"):
        for f in ("disturbance", "noise", "saturation", "payload", "mismatch", "delay"):
            assert f"{case}_{f}" in names


_NOMINAL = {}


def _nominal(path):
    """The same case without its fault (the fault config's base), same short horizon."""
    case = path.stem.split("_")[0]
    if case not in _NOMINAL:
        base = {"case1": "case1_regulation", "case2": "case2_tracking"}[case]
        _NOMINAL[case] = simulate(_short(path.parents[1] / f"{base}.toml"))[1]
    return _NOMINAL[case]


@pytest.mark.parametrize("path", FAULTS, ids=lambda p: p.stem)
def test_fault_run_is_finite_and_reports_violations(path):
    c = _short(path)
    b, tr, _ = simulate(c)
    m = run_metrics(c, b, tr)
    # the fault took effect: the trajectory differs from the fault-free run of the same case
    nom = _nominal(path)
    assert np.max(np.abs(tr.record.q - nom.record.q)) > 1e-7, "the fault changed nothing"
    assert m["nonfinite_steps"] == 0
    assert np.all(np.isfinite(tr.record.q)) and np.all(np.isfinite(tr.record.tau))
    assert np.all(np.isfinite(tr.record.theta_hat))
    if m["ppb_violations"] > 0:
        assert m["ppb_first_violation"] is not None and m["ppb_min_margin"] < 0
    else:
        assert m["ppb_first_violation"] is None and m["ppb_min_margin"] > 0
    if "saturation" in path.stem:
        lim = np.asarray(c["faults"]["plant_tau_max"])
        assert np.all(np.abs(tr.record.tau) <= lim + 1e-5)


def test_noise_is_seeded_and_reproducible(case1_path):
    path = case1_path.parent / "faults" / "case1_noise.toml"
    _, a, _ = simulate(_short(path, 0.2))
    _, b, _ = simulate(_short(path, 0.2))
    np.testing.assert_array_equal(a.record.q, b.record.q)
    c = _short(path, 0.2)
    c["run"]["seed"] = 5
    _, d, _ = simulate(c)
    assert not np.array_equal(a.record.q, d.record.q)


def test_long_run_bounded(case1_path):
    """60 s at 1 kHz stays bounded and finite (metrics only, one sample kept)."""
    c = config.load(case1_path)
    c["run"]["horizon"] = 60.0
    c["run"]["record_every"] = 60000
    b, tr, _ = simulate(c)
    assert int(tr.metrics.nonfinite) == 0 and int(tr.metrics.violations) == 0
    assert np.all(np.abs(tr.record.q) < 10)
