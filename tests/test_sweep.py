"""`ncptc sweep` (app/sweep.py, sim/sweep.py, app/sweep_io.py): the confidence bound, the
[sweep] config errors, reproducible row inputs, the nominal-model mismatch, the streaming
settling time, resumption, replay of a row, and two processes against one."""
import json
import math
import os
import socket
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ncptc_jax import cli
from ncptc_jax.app import build
from ncptc_jax.app import sweep as app_sweep
from ncptc_jax.app import sweep_io
from ncptc_jax.app.config import ConfigError, load, validate
from ncptc_jax.app.io import to_toml
from ncptc_jax.sim import metrics, rollout
from ncptc_jax.sim import sweep as sim_sweep

from helpers import ROOT, raw_config, short_config

SWEEP = {"sweep.e0": "box", "sweep.payload": [0.8, 1.2], "sweep.nominal": [0.7, 1.3], "sweep.d_amp": [0.0, 0.5],
         "sweep.d_freq": [2.0, 12.0], "sweep.d_bias": [[-0.25, 0.25], [-0.1, 0.1]], "sweep.noise_q": [0.0, 1e-4],
         "sweep.noise_qd": [0.0, 2e-3], "sweep.gains": {"nclptc": {"smc.k": [0.8, 1.25]}}, "sweep.worst": 2}


def _config_file(tmp_path, horizon=0.05, dtype="float64", **over):
    """A config file (base = the shipped Case 1) with a short horizon and the SWEEP table."""
    raw = {"base": str(ROOT / "configs" / "case1_regulation.toml"), "run": {"horizon": horizon, "dtype": dtype},
           "learning": {"T_e": min(0.3, horizon)}, "sweep": {}}
    for k, v in {**SWEEP, **over}.items():
        sec, key = k.split(".")
        raw.setdefault(sec, {})[key] = v
    path = tmp_path / "sweep_case.toml"
    gains = raw["sweep"].pop("gains", None)
    text = to_toml(raw)
    if gains:
        text += "\n[sweep.gains.nclptc]\n" + "".join(f'"{p}" = {list(r)}\n' for p, r in gains["nclptc"].items())
    path.write_text(text)
    return path


# ----------------------------------------------------------------------------- the bound
def test_clopper_pearson_upper_bound_known_values():
    for n in (1, 10, 2000, 10000):
        assert sim_sweep.violation_upper_bound(0, n) == pytest.approx(1 - 0.05 ** (1 / n), rel=1e-9)
    assert sim_sweep.violation_upper_bound(0, 10000) == pytest.approx(2.9953e-4, rel=1e-4)
    assert sim_sweep.violation_upper_bound(5, 5) == 1.0
    # k > 0: the p at which P(X <= k | n, p) = 0.05, by bisection on the binomial CDF
    for k, n in ((1, 10), (3, 100), (12, 2000)):
        cdf = lambda p: sum(math.comb(n, i) * p**i * (1 - p) ** (n - i) for i in range(k + 1))
        lo, hi = 0.0, 1.0
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if cdf(mid) > 0.05 else (lo, mid)
        assert sim_sweep.violation_upper_bound(k, n) == pytest.approx(lo, rel=1e-7)
    assert sim_sweep.violation_upper_bound(1, 10) == pytest.approx(0.3941633, rel=1e-6)


# ----------------------------------------------------------------------------- config errors
BAD = [
    ({"e0": "scale", "e0_scale": [-2.0, 6.0]}, "sweep.e0_scale", "outside the initial bounds"),
    ({"e0": "scale"}, "sweep.e0_scale", "required with sweep.e0 = 'scale'"),
    ({"e0_box": 1.0}, "sweep.e0_box[0]", "out of range"),
    ({"payload": [1.2, 0.8]}, "sweep.payload", "lo <= hi"),
    ({"payload": [0.0, 1.0]}, "sweep.payload", "> 0"),
    ({"nominal": [0.5]}, "sweep.nominal", "range [lo, hi]"),
    ({"d_amp": [[0.0, 1.0]]}, "sweep.d_amp", "expected 2 ranges"),
    ({"d_amp": [[0.0, 1.0], [-1.0, 1.0]]}, "sweep.d_amp[1]", ">= 0"),
    ({"noise_q": [0.0, float("nan")]}, "sweep.noise_q", "not a finite number"),
    ({"controllers": ["pid"]}, "sweep.controllers[0]", "unknown controller"),
    ({"gains": {"pid": {"k": [0.5, 2.0]}}}, "sweep.gains.pid", "unknown controller"),
    ({"gains": {"nclptc": {"smc.k": [2.0, 0.5]}}}, "sweep.gains.nclptc.smc.k", "lo <= hi"),
    ({"chunk": 0}, "sweep.chunk", "out of range"),
    ({"bogus": 1}, "sweep.bogus", "unknown key"),
]


@pytest.mark.parametrize("over,field,text", BAD)
def test_malformed_sweep_field_is_a_config_error_naming_it(over, field, text):
    raw = raw_config()
    raw["sweep"].update(over)
    with pytest.raises(ConfigError) as ei:
        validate(raw)
    assert ei.value.field == field
    assert text in str(ei.value)


def test_theta_hat0_scale_with_an_explicit_theta_hat0_is_refused():
    raw = raw_config()
    raw["learning"]["theta_hat0"] = [0.0] * 7
    raw["sweep"]["theta_hat0_scale"] = [0.0, 0.5]
    with pytest.raises(ConfigError, match="sweep.theta_hat0_scale: no effect"):
        validate(raw)


def test_cli_sweep_config_error_exits_2_before_compiling(tmp_path, capsys, monkeypatch):
    bad = _config_file(tmp_path, **{"sweep.payload": [1.3, 0.7]})
    assert cli.main(["sweep", str(bad), "--n", "4", "--out", str(tmp_path / "o")]) == 2
    assert "config error: sweep.payload:" in capsys.readouterr().err
    assert cli.main(["sweep", str(_config_file(tmp_path)), "--n", "0", "--out", str(tmp_path / "o")]) == 2
    assert "config error: --n:" in capsys.readouterr().err
    # a gain path that the controller does not have: found when the sweep is built, before any compilation
    cfg = load(_config_file(tmp_path, **{"sweep.gains": {"nclptc": {"smc.kk": [0.5, 2.0]}}}))

    def no_compile(*a, **k):
        raise AssertionError("the chunk function was built")

    monkeypatch.setattr(sim_sweep, "chunk_runner", no_compile)
    with pytest.raises(ConfigError, match="sweep.gains.nclptc.smc.kk: not a gain"):
        app_sweep.run_sweep(cfg, tmp_path / "o", n=4, progress=False)
    assert not (tmp_path / "o" / "sweep.json").exists()


# ----------------------------------------------------------------------------- inputs
def _plan(cfg, name="nclptc"):
    return app_sweep.make_plan(cfg, name)


def test_row_inputs_depend_on_seed_and_index_only_and_stay_inside_the_bounds():
    cfg = short_config(horizon=0.05, **{**SWEEP, "sweep.gains": {}})
    plan = _plan(cfg)
    root = jax.random.PRNGKey(3)
    f = jax.jit(jax.vmap(lambda k: sim_sweep.sample(plan.spec, plan.base, root, k)))
    a = f(jnp.arange(0, 64, dtype=jnp.int32))
    b = f(jnp.arange(40, 48, dtype=jnp.int32))  # another batch size and offset
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k])[40:48], np.asarray(b[k]), err_msg=k)
    chi0 = np.asarray(cfg["ppf"]["chi0"])
    e0 = np.asarray(a["e0"])
    assert np.all(np.abs(e0) < 0.9 * chi0 + 1e-12) and np.all(e0.min(0) < 0) and np.all(e0.max(0) > 0)
    d_bias = np.asarray(a["d_bias"])
    assert np.all(np.abs(d_bias) <= np.array([0.25, 0.1]) + 1e-12)
    # 'scale': initial.e0 x U(lo, hi) per joint, inside |e0| < chi0 whatever the sign
    cfg2 = short_config(horizon=0.05, **{"sweep.e0": "scale", "sweep.e0_scale": [-4.0, 4.0]})
    p2 = _plan(cfg2)
    e0 = np.asarray(jax.jit(jax.vmap(lambda k: sim_sweep.sample(p2.spec, p2.base, root, k)["e0"]))(jnp.arange(256)))
    assert np.all(np.abs(e0) <= 4 * np.abs(cfg2["initial"]["e0"]) + 1e-12) and np.all(np.abs(e0) < chi0)
    # the same quantity's draw does not change when another quantity is sampled too
    cfg3 = short_config(horizon=0.05, **{**SWEEP, "sweep.gains": {}, "sweep.payload": []})
    p3 = _plan(cfg3)
    c = jax.jit(jax.vmap(lambda k: sim_sweep.sample(p3.spec, p3.base, root, k)))(jnp.arange(64))
    np.testing.assert_array_equal(np.asarray(c["e0"]), np.asarray(a["e0"]))
    np.testing.assert_array_equal(np.asarray(c["payload"]), 1.0)


@pytest.mark.parametrize("name", ["nclptc", "ftsmc", "gclftc", "slotine_li", "composite_learning", "ftsmppc"])
def test_nominal_multipliers_equal_a_controller_built_with_that_nominal_model(name):
    cfg = short_config(horizon=0.05, **{"sweep.nominal": [0.5, 2.0], "run.dtype": "float64"})
    plan = _plan(cfg, name)
    mu = np.linspace(0.55, 1.9, plan.spec.m)
    inputs = {"nominal": jnp.asarray(mu), "theta_hat0_scale": jnp.asarray(0.0)}
    got = sim_sweep.perturb_gains(plan.spec, plan.base, plan.base.params.gains, inputs)
    arm, theta, _ = build.make_arm(cfg)
    c2 = dict(cfg)
    c2["controller"] = dict(cfg["controller"], theta_nominal=build.nominal_scale(cfg, theta, arm.m) * mu)
    want = build.make_controller(name, c2, arm, theta, jnp.float64)[1]
    jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12), got, want)


def test_nominal_multipliers_with_bias_terms():
    cfg = short_config(horizon=0.05, **{"sweep.nominal": [0.5, 2.0], "run.dtype": "float64",
                                        "learning.bias_terms": True})
    plan = _plan(cfg)
    assert plan.spec.m_total == plan.spec.m + 2
    mu = np.linspace(0.55, 1.9, plan.spec.m)
    got = sim_sweep.perturb_gains(plan.spec, plan.base, plan.base.params.gains,
                           {"nominal": jnp.asarray(mu), "theta_hat0_scale": jnp.asarray(0.0)})
    arm, theta, _ = build.make_arm(cfg)
    c2 = dict(cfg)
    c2["controller"] = dict(cfg["controller"], theta_nominal=build.nominal_scale(cfg, theta, arm.m) * mu)
    want = build.make_controller("nclptc", c2, arm, theta, jnp.float64)[1]
    jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12), got, want)


def test_streaming_settling_time_equals_the_recorded_one():
    cfg = short_config(horizon=0.4, **{"run.dtype": "float64", "initial.e0": [0.3, -0.08], "faults.d_bias": [0.0, 0.4]})
    b = build.build(cfg)
    tr = jax.tree_util.tree_map(np.asarray, rollout.make_rollout(b.scenario)(b.params))
    from ncptc_jax.app.api import initial_error_bounds

    d_lo, d_hi = initial_error_bounds(b)
    chi_inf = np.asarray(cfg["ppf"]["chi_inf"])
    want = metrics.settle_time(tr.record.t, tr.record.q - tr.record.q_d, d_lo * chi_inf, d_hi * chi_inf)
    got = sim_sweep.settle_times(tr.metrics.band_last_outside[None], b.scenario.steps, b.scenario.dt)[0]
    assert any(w is None for w in want) or any(w and w > 0 for w in want)  # the case is not trivial
    for g, w in zip(got, want):
        assert (w is None and np.isnan(g)) or g == pytest.approx(w, abs=1e-12)


# ----------------------------------------------------------------------------- the run
def _table(d):
    t = sweep_io.read_table(d).sort_by([("controller", "ascending"), ("index", "ascending")])
    return t


def _assert_same_table(a, b, rtol=0.0):
    assert a.schema.names == b.schema.names and a.num_rows == b.num_rows
    for name in a.schema.names:
        x, y = a.column(name).to_pylist(), b.column(name).to_pylist()
        if a.schema.field(name).type in ("double",) and rtol:
            xa = np.asarray([np.nan if v is None else v for v in x], float)
            ya = np.asarray([np.nan if v is None else v for v in y], float)
            np.testing.assert_allclose(xa, ya, rtol=rtol, atol=1e-12, equal_nan=True, err_msg=name)
        else:
            assert x == y, name


def test_a_killed_and_resumed_sweep_gives_the_uninterrupted_table(tmp_path):
    cfg = load(_config_file(tmp_path, dtype="float32"))
    full = tmp_path / "full"
    app_sweep.run_sweep(cfg, full, n=10, chunk=4, progress=False, figures=False)
    cut = tmp_path / "cut"

    class Kill(Exception):
        pass

    def kill_after_first(name, k, table):
        if k == 0:
            raise Kill

    with pytest.raises(Kill):
        app_sweep.run_sweep(cfg, cut, n=10, chunk=4, progress=False, figures=False, on_chunk=kill_after_first)
    parts = sorted(p.name for p in (cut / "parts").iterdir())
    assert parts == ["nclptc-000000-p000.parquet"] and not (cut / "rollouts.parquet").exists()
    (cut / "parts" / ".nclptc-000001-p000.parquet.x.tmp").write_bytes(b"half a file")  # a kill mid-write
    done = []
    doc = app_sweep.run_sweep(cfg, cut, n=10, chunk=4, resume=True, progress=False, figures=True,
                              on_chunk=lambda name, k, t: done.append(k))
    assert done == [1, 2]  # the finished chunk is not redone
    _assert_same_table(_table(full), _table(cut))
    assert doc["rows"] == 10 and doc["e0_inside_initial_bounds"]
    assert (cut / "figures" / "histograms.png").is_file() and (cut / "figures" / "worst_nclptc.png").is_file()
    # the table loads without the library: pyarrow and DuckDB, SQL over the files
    import duckdb
    import pyarrow.parquet as pq

    t = pq.read_table(cut / "rollouts.parquet")
    assert t.num_rows == 10 and t.column("index").to_pylist() == list(range(10))
    assert json.loads(t.schema.metadata[b"param_names"])[0] == "I_arm"
    n, viol = duckdb.connect().execute(f"SELECT count(*), sum(CASE WHEN ppb_violations > 0 THEN 1 ELSE 0 END) "
                                       f"FROM '{cut}/rollouts*.parquet'").fetchone()
    s = json.loads((cut / "summary.json").read_text())["controllers_summary"]["nclptc"]
    assert (n, viol) == (10, s["violating"])
    assert s["violation_probability_upper_95"] == pytest.approx(sim_sweep.violation_upper_bound(viol, 10))
    # a resume of another study is refused, naming the flag
    with pytest.raises(ConfigError, match="--resume: n = 12 differs"):
        app_sweep.run_sweep(cfg, cut, n=12, chunk=4, resume=True, progress=False)


def test_run_from_sweep_reproduces_the_rows_metrics(tmp_path):
    path = _config_file(tmp_path, horizon=0.1)
    out = tmp_path / "sw"
    assert cli.main(["sweep", str(path), "--n", "6", "--chunk", "4", "--out", str(out), "--no-progress",
                     "--no-figures"]) == 0
    table = _table(out)
    for row in (1, 4):
        run = tmp_path / f"run{row}"
        assert cli.main(["run", str(path), "--from-sweep", str(out), "--row", str(row), "--out", str(run),
                         "--no-figures"]) == 0
        met = json.loads((run / "metrics.json").read_text())
        r = {k: v[row] for k, v in table.to_pydict().items()}
        assert met["from_sweep"]["row"] == row
        assert met["ppb_violations"] == r["ppb_violations"] and met["diverged"] == r["diverged"]
        close = lambda a, b: (a is None and b is None) or a == pytest.approx(b, rel=1e-9, abs=1e-12)
        assert close(met["ppb_min_margin"], r["ppb_min_margin"])
        assert close(met["ppb_first_violation"], r["ppb_first_violation"])
        for j in range(2):
            assert close(met["rmse"][j], r[f"rmse_{j}"]) and close(met["tau_peak"][j], r[f"tau_peak_{j}"])
            assert close(met["settle_time"][j], r[f"settle_time_{j}"]), (met["settle_time"], r)
        assert close(met["param_error_final"], r["param_error_final"])
        assert close(met["param_error_worst_final"], r["param_error_worst_final"])
        assert met["param_worst_name"] == r["param_worst_name"]
        for i in range(7):
            assert close(met["param_error_per_param_final"][i], r[f"param_error_{i}"])
    assert cli.main(["run", str(path), "--from-sweep", str(out), "--row", "6", "--out", str(tmp_path / "r")]) == 2


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_give_the_same_table_as_one(tmp_path):
    """Two processes x two forced host devices (gloo collectives over localhost) against
    this process's four devices: the same rows, to float rounding."""
    path = _config_file(tmp_path, horizon=0.03)
    one = tmp_path / "one"
    app_sweep.run_sweep(load(path), one, n=10, chunk=4, progress=False, figures=False)
    two = tmp_path / "two"
    port = _free_port()
    # the compiler flags of this process (tests/conftest.py), with two devices each
    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if "device_count" not in f)
    env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count=2 {flags}", "JAX_PLATFORMS": "cpu"}
    env.pop("JAX_ENABLE_X64", None)
    cmd = [sys.executable, "-m", "ncptc_jax.cli", "sweep", str(path), "--n", "10", "--chunk", "4", "--out", str(two),
           "--no-progress", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2"]
    logs = [tmp_path / f"process{i}.log" for i in range(2)]  # files: neither can block on a full pipe
    procs = []
    for i in range(2):
        with open(logs[i], "w") as f:
            procs.append(subprocess.Popen(cmd + ["--process-id", str(i)], env=env, stdout=f, stderr=subprocess.STDOUT))
    for p in procs:
        p.wait(timeout=900)
    outs = [f.read_text() for f in logs]
    assert [p.returncode for p in procs] == [0, 0], "\n".join(o[-3000:] for o in outs)
    files = sweep_io.table_files(two)
    assert [f.name for f in files] == ["rollouts-0.parquet", "rollouts-1.parquet"]
    import pyarrow.dataset as ds
    import pyarrow.parquet as pq

    per = [pq.read_table(f).column("index").to_pylist() for f in files]
    assert per[0] and per[1] and sorted(per[0] + per[1]) == list(range(10))
    assert ds.dataset([str(f) for f in files]).count_rows() == 10
    _assert_same_table(_table(one), _table(two), rtol=1e-9)
    doc = json.loads((two / "summary.json").read_text())
    assert doc["processes"] == 2 and doc["devices"] == 4 and doc["rows"] == 10
    assert (two / "figures" / "histograms.png").is_file()


# ----------------------------------------------------------------------------- the table's columns
def test_to_table_refuses_missing_and_unknown_columns_naming_each():
    """A writer gives exactly the schema's columns (sweep_io.metric_columns, the one list
    of names): a missing or misspelt metric is a ValueError naming it, never a null column;
    None is an all-null column (a controller that does not learn has no parameter errors)."""
    n, m = 2, 3
    sch = sweep_io.schema(["payload"], n, m, ("a", "b", "c"))
    assert sch.names == ["controller", "index", "payload", *sweep_io.metric_columns(n, m)]
    assert set(sweep_io.param_columns(m)) <= set(sch.names)
    full = {c: np.zeros(2) for c in sch.names}
    full.update(controller=["x", "x"], index=np.arange(2), param_worst_name=None, diverged=np.zeros(2, bool))
    t = sweep_io.to_table(full, sch)
    assert t.num_rows == 2 and t.column("param_worst_name").null_count == 2 and t.schema == sch
    missing = {k: v for k, v in full.items() if k not in ("rmse_1", "param_error_2")}
    with pytest.raises(ValueError, match=r"missing columns \['rmse_1', 'param_error_2'\]") as exc:
        sweep_io.to_table(missing, sch)
    assert "unknown" not in str(exc.value)
    misspelt = {("ppb_min_margn" if k == "ppb_min_margin" else k): v for k, v in full.items()}
    misspelt["tau_peak_2"] = np.zeros(2)  # a joint the schema does not have
    with pytest.raises(ValueError, match=r"missing columns \['ppb_min_margin'\]; unknown columns "
                                         r"\['ppb_min_margn', 'tau_peak_2'\]"):
        sweep_io.to_table(misspelt, sch)
    with pytest.raises(ValueError, match="different lengths"):
        sweep_io.to_table({**full, "payload": np.zeros(3)}, sch)
