import copy
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tuning import cli as TC
from tuning import tuner as T

from helpers import raw_config
from ncptc_jax.config import validate


def tiny_cfg(**tun):
    raw = copy.deepcopy(raw_config())
    raw["run"]["dtype"] = "float64"
    raw["tuning"] = {"iters": 3, "batch": 2, "heldout": 2, "horizon": 0.08, **tun}
    cfg = validate(raw)
    cfg["_raw"] = raw
    cfg["_path"] = "tiny"
    return cfg


@pytest.mark.parametrize("mode", ["forward", "reverse"])
def test_gradients_against_central_differences(mode):
    cfg, b, spec, train, _ = TC.setup(tiny_cfg())
    cost = T.make_cost(b.scenario, train, spec)
    u0 = {k: jnp.asarray(v) for k, v in T.init_u(b.params.gains, spec).items()}
    v, _, g = jax.jit(T.value_and_grad(cost, mode))(u0)
    c = jax.jit(lambda u: cost(u)[0])
    for k in u0:
        h = 1e-5
        up = dict(u0, **{k: u0[k] + h})
        dn = dict(u0, **{k: u0[k] - h})
        fd = (float(c(up)) - float(c(dn))) / (2 * h)
        assert np.isfinite(float(g[k]))
        np.testing.assert_allclose(float(g[k]), fd, rtol=2e-3, atol=1e-9 + 1e-6 * abs(float(v)))


@pytest.mark.parametrize("scale", [-30.0, 0.0, 30.0])
def test_constraints_hold_exactly_for_any_u(scale):
    spec = T.TuneSpec(Tc_floor=0.4)
    rng = np.random.default_rng(0)
    for _ in range(50):
        u = {k: jnp.asarray(scale + 5 * rng.normal()) for k in ("k", "mu", "lam", "omega", "Tc", "Gamma")}
        c = T.constrained(u, spec)
        iota = float(c["lam"] / (1 + c["mu"]))
        bound = 1 / (float(c["k"]) * (iota - 1)) + np.exp(float(c["lam"]) / (2 * np.e)) / float(c["k"])
        assert iota > 1
        assert float(c["omega"]) >= bound * (1 - 1e-12)
        assert float(c["Tc"]) >= 0.4 and float(c["k"]) > 0 and float(c["mu"]) > 0


def test_iterates_keep_constraints_from_adversarial_start(tmp_path):
    cfg = tiny_cfg(lr=5.0)
    res = TC.run_tuning(cfg, tmp_path, progress=False)
    for h in res["history"]:
        assert h["iota_margin"] > 0 and h["omega_margin"] >= -1e-9 and h["Tc"] >= 0.3
    toml_cfg = (tmp_path / "tuned.toml").read_text()
    from ncptc_jax.config import load

    p = tmp_path / "t.toml"
    p.write_text(toml_cfg)
    load(p)  # the tuned config is a complete, valid config


def test_resume_equals_uninterrupted(tmp_path):
    cfg = tiny_cfg()
    a = TC.run_tuning(cfg, tmp_path / "a", iters=3, progress=False)
    TC.run_tuning(cfg, tmp_path / "b", iters=2, progress=False)
    bres = TC.run_tuning(cfg, tmp_path / "b", iters=3, resume=True, progress=False)
    assert len(bres["history"]) == 3
    for ha, hb in zip(a["history"], bres["history"]):
        for k in ha:
            np.testing.assert_allclose(ha[k], hb[k], rtol=1e-12)
    np.testing.assert_allclose(a["train_final_cost"], bres["train_final_cost"], rtol=1e-12)
    assert json.loads((tmp_path / "b" / "checkpoint.json").read_text())["iter"] == 3


BASELINES = ["ftsmc", "ftsmppc", "gclftc", "slotine_li", "composite_learning"]


def _baseline_cfg(name, **tun):
    cfg = tiny_cfg(**tun)
    cfg["controller"]["name"] = name
    return cfg


@pytest.mark.parametrize("name", BASELINES)
def test_baseline_multipliers_positive_for_any_u_and_identity_at_zero(name):
    cfg, b, spec, _, _ = TC.setup(_baseline_cfg(name))
    g0 = b.params.gains
    u0 = {k: jnp.asarray(v) for k, v in T.init_u(g0, spec, name).items()}
    same = T.apply(g0, u0, spec, name)
    for a, c in zip(jax.tree_util.tree_leaves(g0), jax.tree_util.tree_leaves(same)):
        np.testing.assert_array_equal(a, c)
    for scale in (-40.0, 40.0):
        g = T.apply(g0, {k: jnp.asarray(scale) for k in u0}, spec, name)
        for k in T.BASELINE_GAINS[name]:
            leaf = g.learn.Gamma if k == "Gamma" else getattr(g, k)
            assert np.all(np.asarray(leaf) > 0) and np.all(np.isfinite(np.asarray(leaf)))
    assert T.margins(u0, spec, name) == (None, None)


@pytest.mark.parametrize("name", ["slotine_li", "ftsmc"])
def test_baseline_gradients_against_central_differences(name):
    cfg, b, spec, train, _ = TC.setup(_baseline_cfg(name))
    cost = T.make_cost(b.scenario, train, spec, name)
    u0 = {k: jnp.asarray(v) for k, v in T.init_u(b.params.gains, spec, name).items()}
    v, _, g = jax.jit(T.value_and_grad(cost, "forward"))(u0)
    c = jax.jit(lambda u: cost(u)[0])
    for k in u0:
        h = 1e-5
        fd = (float(c(dict(u0, **{k: u0[k] + h}))) - float(c(dict(u0, **{k: u0[k] - h})))) / (2 * h)
        np.testing.assert_allclose(float(g[k]), fd, rtol=2e-3, atol=1e-9 + 1e-6 * abs(float(v)))


def test_baseline_tune_writes_a_runnable_config(tmp_path):
    from ncptc_jax.config import validate as _validate

    cfg = _baseline_cfg("composite_learning", iters=2)
    res = TC.run_tuning(cfg, tmp_path, progress=False)
    assert res["controller"] == "composite_learning" and len(res["history"]) == 2
    assert all(h["omega_margin"] is None for h in res["history"])
    import tomllib

    tuned = tomllib.loads((tmp_path / "tuned.toml").read_text())
    assert tuned["controller"]["name"] == "composite_learning"
    mult = res["final_gains"]["KD"]
    base = cfg["_raw"].get("composite_learning", {}).get("KD", 100.0)
    base = base if isinstance(base, list) else [base] * 2
    np.testing.assert_allclose(tuned["composite_learning"]["KD"], np.asarray(base) * mult, rtol=1e-12)
    _validate(tuned)
