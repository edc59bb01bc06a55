"""Issue 19: no bad input that validates and then crashes; divergence reported, never a traceback."""
import copy
import json
import math
import types

import numpy as np
import pytest

from ncptc_jax.app import build
from ncptc_jax import cli
from ncptc_jax.app.config import SCHEMA, ConfigError, config_warnings, load, validate
from ncptc_jax.controllers import registry
from ncptc_jax.app.io import atomic_write_json

from helpers import ROOT, raw_config, short_config

CASE1 = ROOT / "configs" / "case1_regulation.toml"
ALLOWED = list(SCHEMA["controller"]["name"][2])


def _case1_text(**replace):
    text = CASE1.read_text()
    for old, new in replace.items():
        assert old in text, old
        text = text.replace(old, new)
    return text


# ----------------------------------------------------------------------------- controller names
@pytest.mark.parametrize("argv", [
    ["run", str(CASE1), "--controller", "bogus"],
    ["compare", str(CASE1), "--controllers", "nclptc,bogus"],
    ["tune", str(CASE1), "--controller", "bogus"],
])
def test_unknown_controller_is_a_config_error(argv, tmp_path, capsys):
    out = tmp_path / "o"
    assert cli.main(argv + ["--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"config error: controller: unknown controller 'bogus'; allowed: {ALLOWED}" in err
    assert not out.exists()


def test_make_controller_rejects_an_unknown_name():
    cfg = short_config(horizon=0.1)
    arm, theta, _ = build.make_arm(cfg)
    with pytest.raises(ConfigError, match="unknown controller 'bogus'") as ei:
        build.make_controller("bogus", cfg, arm, theta, np.float32)
    assert ei.value.field == "controller"
    assert tuple(registry.names()) == tuple(ALLOWED)


# ----------------------------------------------------------------------------- numbers
NONFINITE = [
    ({"nclptc.k": math.inf}, "nclptc.k[0]", "not a finite number"),
    ({"nclptc.k": math.nan}, "nclptc.k[0]", "not a finite number"),
    ({"nclptc.mu": [1.7, math.nan]}, "nclptc.mu[1]", "not a finite number"),
    ({"learning.Gamma": math.inf}, "learning.Gamma", "not a finite number"),
    ({"faults.d_phase": math.inf}, "faults.d_phase[0]", "not a finite number"),
    ({"initial.e0": [math.nan, 0.0]}, "initial.e0[0]", "not a finite number"),
    ({"reference.levels": [[0.0, 0.0], [math.inf, 0.3], [-0.3, 0.6], [0.2, 0.1]]}, "reference.levels[1][0]",
     "not a finite number"),
    ({"controller.theta_nominal": [1.0] * 6 + [math.nan]}, "controller.theta_nominal[6]", "not a finite number"),
    ({"faults.payload_time": math.nan}, "faults.payload_time", "not a finite number"),
]
HUGE = [
    ({"learning.Gamma": 1e30}, "learning.Gamma", "(0, 1e+06]"),
    ({"nclptc.k": 1e7}, "nclptc.k[0]", "(0, 1e+06]"),
    ({"nclptc.lam": 1e6}, "nclptc.lam[0]", "(0, 100]"),
    ({"nclptc.mu": 1e9}, "nclptc.mu[0]", "(0, 1e+06]"),
    ({"slotine_li.KD": 1e30}, "slotine_li.KD[0]", "(0, 1e+06]"),
    ({"ftsmc.k": 1e30}, "ftsmc.k", "(0, 1e+06]"),
    ({"composite_learning.kappa": 1e30}, "composite_learning.kappa", "(0, 1e+12]"),
]
WRONG_LENGTH = [
    ({"controller.theta_nominal": [1.0, 2.0, 3.0]}, "controller.theta_nominal", "must have 7 values"),
    ({"learning.theta_hat0": [0.0] * 8}, "learning.theta_hat0", "must have 7 values"),
]


def _raw_with(override):
    raw = copy.deepcopy(raw_config())
    for k, v in override.items():
        sec, key = k.split(".")
        raw.setdefault(sec, {})[key] = v
    return raw


@pytest.mark.parametrize("override,field,text", NONFINITE + HUGE + WRONG_LENGTH)
def test_bad_number_names_the_field(override, field, text):
    with pytest.raises(ConfigError) as ei:
        validate(_raw_with(override))
    assert ei.value.field == field
    assert text in str(ei.value)


def test_inf_is_allowed_where_it_means_no_limit():
    cfg = validate(_raw_with({"controller.tau_max": math.inf, "faults.plant_tau_max": math.inf,
                              "faults.payload_time": math.inf, "tuning.tau_max": math.inf}))
    assert np.all(np.isinf(cfg["controller"]["tau_max"]))


def test_shipped_configs_validate():
    paths = sorted((ROOT / "configs").rglob("*.toml"))  # every shipped config, sub-folders included
    assert len(paths) >= 24
    for p in paths:
        load(p)


def test_toml_inf_and_nan_literals_exit_2(tmp_path, capsys):
    for lit in ("inf", "nan", "-inf"):
        p = tmp_path / f"{lit}.toml"
        p.write_text(_case1_text(**{"k = 5.0": f"k = {lit}"}))
        assert cli.main(["validate", str(p)]) == 2
        err = capsys.readouterr().err
        assert "config error: nclptc.k[0]" in err and "Traceback" not in err


def test_theta_nominal_length_checked_against_the_built_arm_before_compiling():
    """An MJCF arm's base-parameter count is known only once it is loaded (build): a fake
    9-parameter arm stands in for it (loading a real one costs seconds)."""
    cfg = short_config(horizon=0.1, **{"controller.theta_nominal": [1.0] * 7})
    arm = types.SimpleNamespace(n=2, m=9)
    with pytest.raises(ConfigError) as ei:
        build.make_controller("nclptc", cfg, arm, np.ones(9), np.float32)
    assert ei.value.field == "controller.theta_nominal"
    assert "must have 9 values" in str(ei.value) and "got 7" in str(ei.value)


# ----------------------------------------------------------------------------- warnings
def test_k_without_effect_is_warned(tmp_path, capsys):
    ws = config_warnings(short_config(horizon=0.1))
    assert len(ws) == 1 and ws[0].startswith("nclptc.k: no effect on joint(s) [0, 1]")
    assert config_warnings(short_config(horizon=0.1), ["ftsmc"]) == []
    assert config_warnings(short_config(horizon=0.1, **{"nclptc.omega": [1.0, 0.0]}))[0].startswith(
        "nclptc.k: no effect on joint(s) [1]")
    p = tmp_path / "explicit.toml"
    p.write_text(_case1_text(**{"omega_factor = 1.05": "omega_factor = 1.05\nomega = 1.0"}))
    ws = config_warnings(load(p))
    assert len(ws) == 1 and ws[0].startswith("nclptc.omega_factor: no effect")
    assert cli.main(["validate", str(CASE1)]) == 0
    assert "warning: nclptc.k: no effect" in capsys.readouterr().err


# ----------------------------------------------------------------------------- JSON and divergence
def test_json_writer_writes_nonfinite_as_null(tmp_path):
    p = tmp_path / "x.json"
    atomic_write_json(p, {"a": math.nan, "b": [1.0, math.inf], "c": np.array([np.nan, 2.0]),
                          "d": np.float32("-inf"), "e": (np.int64(3), True), "f": "nan"})

    def strict(c):
        raise AssertionError(f"non-strict JSON token {c}")

    d = json.loads(p.read_text(), parse_constant=strict)
    assert d == {"a": None, "b": [1.0, None], "c": [None, 2.0], "d": None, "e": [3, True], "f": "nan"}


def _diverging_config(tmp_path):
    """Case 1 with dt = 0.005 and the damping floor not capped per period (k0 dt = 0.5):
    diverges at t = 0.085 s (60 steps over 0.3 s)."""
    p = tmp_path / "diverge.toml"
    p.write_text(_case1_text(**{"dt = 0.001 ": "dt = 0.005 ", "horizon = 7.0": "horizon = 0.3",
                                "kappa_cap = 0.5 ": "k0_dt_max = 0.5\nkappa_cap = 0.5 "}))
    return p


@pytest.mark.parametrize("dt", [0.002, 0.005])
def test_longer_periods_do_not_diverge_with_the_floor_capped_per_period(tmp_path, dt):
    """The same case at 2 and 5 ms with the default k0_dt_max = 0.1 (k0 = 50 and 20 1/s):
    finite, inside the bounds; the cap is reported as a warning."""
    p = tmp_path / "long_dt.toml"
    p.write_text(_case1_text(**{"dt = 0.001 ": f"dt = {dt} ", "horizon = 7.0": "horizon = 1.0"}))
    out = tmp_path / "r"
    assert cli.main(["run", str(p), "--out", str(out), "--no-figures"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["diverged"] is False and m["ppb_violations"] == 0
    assert any(w.startswith("nclptc.k0: capped") for w in m["warnings"])


def test_diverging_run_writes_metrics(tmp_path, capsys):
    out = tmp_path / "r"
    assert cli.main(["run", str(_diverging_config(tmp_path)), "--out", str(out), "--no-figures"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["diverged"] is True
    assert 0.0 < m["divergence_time"] <= 0.09
    assert m["nonfinite_steps"] > 0 and m["final_abs_error"] == [None, None]
    assert m["warnings"] and m["warnings"][0].startswith("nclptc.k:")
    assert not any(w.startswith("nclptc.k0: capped") for w in m["warnings"])  # k0_dt_max = 0.5 here
    assert "DIVERGED" in capsys.readouterr().out


def test_compare_keeps_every_controller_when_one_diverges(tmp_path):
    out = tmp_path / "c"
    assert cli.main(["compare", str(_diverging_config(tmp_path)), "--out", str(out),
                     "--controllers", "nclptc,ftsmc"]) == 0
    res = json.loads((out / "comparison.json").read_text())["controllers"]
    assert set(res) == {"nclptc", "ftsmc"}
    assert res["nclptc"]["diverged"] is True and res["nclptc"]["divergence_time"] is not None
    assert (out / "comparison.md").exists()
