import json
import subprocess
import sys

import pytest

from ncptc_jax import cli
from ncptc_jax.app.config import ConfigError, validate

from helpers import ROOT, raw_config, short_config

BAD = [
    ({"nclptc.eta": 1.2}, "nclptc.eta", "(0, 1)"),
    ({"nclptc.lam": 2.0}, "nclptc.lam[0]", "lam > 1 + mu"),
    ({"ppf.chi_inf": [0.6, 0.02]}, "ppf.chi_inf[0]", "must be < ppf.chi0[0]"),
    ({"initial.e0": [0.6, -0.02]}, "initial.e0[0]", "outside the initial bounds"),
    ({"initial.e0": [0.1, -0.02, 0.0]}, "initial.e0", "expected 2 values"),
    ({"run.horizon": "long"}, "run.horizon", "expected a number"),
    ({"run.bogus": 1}, "run.bogus", "unknown key"),
    # removed options are unknown keys like any other (no deprecation shim)
    ({"gclftc.rates": "fixed_time"}, "gclftc.rates", "unknown key"),
    ({"gclftc.kappa_cap": 0.5}, "gclftc.kappa_cap", "unknown key"),
    ({"learning.ie_normalisation": "trace"}, "learning.ie_normalisation", "unknown key"),
    ({"learning.T_e": 50.0}, "learning.T_e", "<= run.horizon"),
    ({"controller.tau_max": -1.0}, "controller.tau_max[0]", "out of range"),
    ({"nclptc.omega": [0.1, 0.1]}, "nclptc.omega[0]", ">= 1/(k(iota-1))"),
    ({"controller.name": "pid"}, "controller.name", "choose one of"),
    ({"reference.levels": [[0.0, 0.0]]}, "reference.levels", "rows"),
    ({"ppf.vartheta": 1.0}, "ppf.vartheta[0]", "(0, 1)"),
    ({"run.record_every": 3}, "run.record_every", "divide"),
]


@pytest.mark.parametrize("override,field,text", BAD)
def test_bad_config_names_field_and_range(override, field, text):
    raw = raw_config()
    for k, v in override.items():
        sec, key = k.split(".")
        raw[sec][key] = v
    with pytest.raises(ConfigError) as ei:
        validate(raw)
    assert ei.value.field == field
    assert text in str(ei.value)


def test_unknown_section_and_missing_field():
    raw = raw_config()
    raw["extra"] = {}
    with pytest.raises(ConfigError, match="unknown section"):
        validate(raw)
    raw = raw_config()
    del raw["ppf"]["T"]
    with pytest.raises(ConfigError, match="ppf.T: missing required field"):
        validate(raw)


def test_cli_exit_code_2_without_traceback(tmp_path):
    bad = tmp_path / "bad.toml"
    text = (ROOT / "configs" / "case1_regulation.toml").read_text().replace("eta = 0.5", "eta = 1.5")
    bad.write_text(text)
    r = subprocess.run([sys.executable, "-m", "ncptc_jax.cli", "validate", str(bad)], capture_output=True, text=True)
    assert r.returncode == 2
    assert "config error: nclptc.eta" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run([sys.executable, "-m", "ncptc_jax.cli", "run", str(bad), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and not (tmp_path / "o").exists()


def test_validate_ok(capsys, case1_path, case2_path):
    assert cli.main(["validate", str(case1_path)]) == 0
    assert cli.main(["validate", str(case2_path)]) == 0


def test_cli_run_writes_outputs(tmp_path):
    raw = (ROOT / "configs" / "case2_tracking.toml").read_text().replace("horizon = 8.0", "horizon = 0.6")
    cfgp = tmp_path / "c.toml"
    cfgp.write_text(raw)
    assert cli.main(["run", str(cfgp), "--out", str(tmp_path / "r")]) == 0
    import numpy as np

    z = np.load(tmp_path / "r" / "trajectory.npz")
    for k, shape in [("t", (600,)), ("q", (600, 2)), ("tau", (600, 2)), ("theta_hat", (600, 7)), ("theta", (7,)),
                     ("lower", (600, 2)), ("upper", (600, 2)), ("lambda_min", (600,))]:
        assert z[k].shape == shape
    m = json.loads((tmp_path / "r" / "metrics.json").read_text())
    for key in ["ppb_violations", "ppb_min_margin", "settle_time", "rmse", "param_error_final", "param_time_5pct",
                "Tf_bound", "ie_time", "tau_peak", "tau_tv"]:
        assert key in m
    assert m["ppb_violations"] == 0
    assert m["diverged"] is False and m["divergence_time"] is None and isinstance(m["warnings"], list)
    for f in ["errors.png", "parameters.png", "theta_norm.png", "torques.png"]:
        assert (tmp_path / "r" / "figures" / f).stat().st_size > 1000


def test_shipped_two_link_mjcf_matches_generator():
    from ncptc_jax.models import two_link

    cfg = short_config()
    a = cfg["arm"]
    phys = two_link.TwoLinkPhysical(a["m1"], a["m2"], a["l1"], a["l2"], a["lc1"], a["lc2"], a["I1"], a["I2"], a["f1"], a["f2"])
    assert (ROOT / "ncptc_jax" / "models" / "two_link.xml").read_text() == two_link.mjcf(phys)


def test_compare_every_controller_on_an_mjcf_arm_with_the_mjx_plant(tmp_path):
    """`ncptc compare` on an arm read from MJCF (the shipped two_link.xml, base regressor
    derived automatically) stepped by mjx.step: every controller runs, finite, and the
    outputs are written. (The 6- and 7-joint arms compile for about a minute each per
    controller on CI's CPU, so they are exercised by `ncptc run` in the README instead.)"""
    raw = (ROOT / "configs" / "case1_regulation.toml").read_text()
    raw = raw.replace('kind = "two_link"', 'kind = "mjcf"\nmodel = "two_link"')
    raw = raw.replace('kind = "closed_form"', 'kind = "mjx"').replace("horizon = 7.0", "horizon = 0.02")
    raw = raw.replace('lower = "zero"', 'lower = "symmetric"').replace("T_e = 0.3", "T_e = 0.02")
    cfgp = tmp_path / "mjcf.toml"
    cfgp.write_text(raw)
    assert cli.main(["compare", str(cfgp), "--out", str(tmp_path / "c")]) == 0
    res = json.loads((tmp_path / "c" / "comparison.json").read_text())["controllers"]
    assert set(res) == {"nclptc", "ftsmc", "ftsmppc", "gclftc", "slotine_li", "composite_learning"}
    for name, m in res.items():
        assert m["nonfinite_steps"] == 0, name
        assert all(abs(x) < 1.0 for x in m["rmse"]), name
    assert (tmp_path / "c" / "comparison.md").read_text().count("|") > 20


def test_compile_cache_reuses_executables_across_runs(tmp_path):
    """`--compile-cache DIR`: a run writes XLA's executables there; a second run, in a new
    process, loads them (JAX's "Persistent compilation cache hit" log), writes nothing new
    and gives the same metrics. Both runs are fresh processes: the cache key covers JAX's
    process-wide settings, which the test session changes."""
    import os

    raw = (ROOT / "configs" / "case1_regulation.toml").read_text()
    raw = raw.replace("horizon = 7.0", "horizon = 0.037").replace("T_e = 0.3", "T_e = 0.037")
    cfgp = tmp_path / "c.toml"
    cfgp.write_text(raw)
    cache = tmp_path / "xla"
    env = {**os.environ, "JAX_LOG_COMPILES": "1"}  # logs each persistent-cache hit
    logs = []
    for d in ("r0", "r1"):
        r = subprocess.run([sys.executable, "-m", "ncptc_jax.cli", "run", str(cfgp), "--out", str(tmp_path / d),
                            "--no-figures", "--compile-cache", str(cache)], capture_output=True, text=True, env=env)
        assert r.returncode == 0, r.stderr[-2000:]
        logs.append(r.stderr)
        if d == "r0":
            written = sorted(p.name for p in cache.iterdir())
            assert written and "Persistent compilation cache hit" not in r.stderr
    assert "Persistent compilation cache hit for 'jit_rollout'" in logs[1], "the second run compiled again"
    assert sorted(p.name for p in cache.iterdir()) == written
    runs = [json.loads((tmp_path / d / "metrics.json").read_text()) for d in ("r0", "r1")]
    for m in runs:
        m.pop("wall_time_s")
    assert runs[0] == runs[1]


def test_compile_cache_takes_effect_after_earlier_compilations(tmp_path):
    """use_compile_cache works in a process that has compiled before: the programs
    compiled after it are written to the folder."""
    import jax
    import jax.numpy as jnp
    from jax.experimental.compilation_cache import compilation_cache

    jax.jit(lambda x: x + 1.0)(jnp.ones(2)).block_until_ready()  # an earlier compilation
    min_s = jax.config.jax_persistent_cache_min_compile_time_secs
    try:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # cache even tiny programs
        cli.use_compile_cache(tmp_path / "xla")
        jax.jit(lambda x: jnp.sin(x) * 3.25 - 0.125)(jnp.arange(5.0)).block_until_ready()
        assert any((tmp_path / "xla").iterdir())
    finally:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", min_s)
        jax.config.update("jax_compilation_cache_dir", None)
        compilation_cache.reset_cache()
