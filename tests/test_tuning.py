import copy
import dataclasses
import json

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

from ncptc_jax.tune import loop
from ncptc_jax.tune import tuner

from helpers import raw_config
from ncptc_jax.app.config import validate


def tiny_cfg(**tun):
    raw = copy.deepcopy(raw_config())
    raw["run"]["dtype"] = "float64"
    raw["tuning"] = {"iters": 3, "batch": 2, "heldout": 2, "horizon": 0.08, **tun}
    cfg = validate(raw)
    cfg["_raw"] = raw
    cfg["_path"] = "tiny"
    return cfg


def _check_against_central_differences(cost, u0, mode, h=1e-5):
    """Every element of the gradient (scalar or per-joint leaves) against central differences."""
    v, _, g = jax.jit(tuner.value_and_grad(cost, mode))(u0)
    flat, unravel = jax.flatten_util.ravel_pytree(u0)
    gflat = jax.flatten_util.ravel_pytree(g)[0]
    c = jax.jit(lambda x: cost(unravel(x))[0])
    for i in range(flat.size):
        e = jnp.zeros_like(flat).at[i].set(h)
        fd = (float(c(flat + e)) - float(c(flat - e))) / (2 * h)
        assert np.isfinite(float(gflat[i]))
        np.testing.assert_allclose(float(gflat[i]), fd, rtol=2e-3, atol=1e-9 + 1e-6 * abs(float(v)))
    return g


@pytest.mark.parametrize("mode,per_joint,surrogate", [("forward", False, "none"), ("reverse", False, "none"),
                                                      ("forward", True, "softsat")])
def test_gradients_against_central_differences(mode, per_joint, surrogate):
    cfg, b, spec, train, _ = loop.setup(tiny_cfg(per_joint=per_joint))
    scn = tuner.surrogate(b.scenario, surrogate)
    assert scn.controller.switch == ("softsat" if surrogate == "softsat" else "sat")
    u0 = {k: jnp.asarray(v) for k, v in tuner.init_u(b.params.gains, spec).items()}
    assert u0["k"].shape == ((2,) if per_joint else ())
    _check_against_central_differences(tuner.make_cost(scn, train, spec), u0, mode)


def test_surrogate_swaps_only_a_sat_switch():
    cfg, b, spec, _, _ = loop.setup(tiny_cfg())
    assert tuner.surrogate(b.scenario, "none") is b.scenario
    assert tuner.surrogate(b.scenario, "tanh").controller.switch == "tanh"
    assert tuner.surrogate(b.scenario, "softsat").controller == dataclasses.replace(b.scenario.controller, switch="softsat")
    cfg2, b2, _, _, _ = loop.setup(_baseline_cfg("ftsmc"))
    assert tuner.surrogate(b2.scenario, "softsat") is b2.scenario  # no sat switch field: unchanged
    with pytest.raises(ValueError, match="surrogate"):
        tuner.surrogate(b.scenario, "sign")


@pytest.mark.parametrize("scale", [-30.0, 0.0, 30.0])
def test_constraints_hold_exactly_for_any_u(scale):
    spec = tuner.TuneSpec(Tc_floor=0.4)
    rng = np.random.default_rng(0)
    for _ in range(50):
        u = {k: jnp.asarray(scale + 5 * rng.normal()) for k in ("k", "mu", "lam", "omega", "Tc", "Gamma")}
        c = tuner.constrained(u, spec)
        iota = float(c["lam"] / (1 + c["mu"]))
        bound = 1 / (float(c["k"]) * (iota - 1)) + np.exp(float(c["lam"]) / (2 * np.e)) / float(c["k"])
        assert iota > 1
        assert float(c["omega"]) >= bound * (1 - 1e-12)
        assert float(c["Tc"]) >= 0.4 and float(c["k"]) > 0 and float(c["mu"]) > 0


def test_per_joint_constraints_hold_elementwise():
    spec = tuner.TuneSpec(Tc_floor=0.4, per_joint=True)
    rng = np.random.default_rng(1)
    for scale in (-30.0, 0.0, 30.0):
        u = {k: jnp.asarray(scale + 5 * rng.normal(size=3)) for k in ("k", "mu", "lam", "omega")}
        u.update(Tc=jnp.asarray(scale), Gamma=jnp.asarray(scale))
        c = {k: np.asarray(v, np.float64) for k, v in tuner.constrained(u, spec).items()}
        iota = c["lam"] / (1 + c["mu"])
        bound = 1 / (c["k"] * (iota - 1)) + np.exp(c["lam"] / (2 * np.e)) / c["k"]
        assert c["k"].shape == (3,) and np.all(iota > 1) and np.all(c["omega"] >= bound * (1 - 1e-12))
        om, io = tuner.margins(u, spec)
        assert io == pytest.approx(float(np.min(iota - 1))) and om >= -1e-9


def test_iterates_keep_constraints_from_adversarial_start(tmp_path):
    cfg = tiny_cfg(lr=5.0)
    res = loop.run_tuning(cfg, tmp_path, progress=False)
    for h in res["history"]:
        assert h["iota_margin"] > 0 and h["omega_margin"] >= -1e-9 and h["Tc"] >= 0.3
    toml_cfg = (tmp_path / "tuned.toml").read_text()
    from ncptc_jax.app.config import load

    p = tmp_path / "t.toml"
    p.write_text(toml_cfg)
    load(p)  # the tuned config is a complete, valid config


def test_resume_equals_uninterrupted(tmp_path):
    cfg = tiny_cfg()
    a = loop.run_tuning(cfg, tmp_path / "a", iters=3, progress=False)
    loop.run_tuning(cfg, tmp_path / "b", iters=2, progress=False)
    bres = loop.run_tuning(cfg, tmp_path / "b", iters=3, resume=True, progress=False)
    assert len(bres["history"]) == 3
    for ha, hb in zip(a["history"], bres["history"]):
        for k in ha:
            np.testing.assert_allclose(ha[k], hb[k], rtol=1e-12)
    np.testing.assert_allclose(a["train_final_cost"], bres["train_final_cost"], rtol=1e-12)
    assert json.loads((tmp_path / "b" / "checkpoint.json").read_text())["iter"] == 3


def test_resume_inside_the_black_box_equals_uninterrupted(tmp_path, monkeypatch):
    cfg = tiny_cfg(blackbox_chunk=1)
    a = loop.run_tuning(cfg, tmp_path / "a", iters=2, progress=False)
    real = loop.atomic_write_json

    def stop_after_first_chunk(path, obj):
        real(path, obj)
        if obj.get("blackbox", {}).get("done") == 2:
            raise KeyboardInterrupt  # killed right after the first chunk was checkpointed

    monkeypatch.setattr(loop, "atomic_write_json", stop_after_first_chunk)
    with pytest.raises(KeyboardInterrupt):
        loop.run_tuning(cfg, tmp_path / "b", iters=2, progress=False)
    monkeypatch.setattr(loop, "atomic_write_json", real)
    st = json.loads((tmp_path / "b" / "checkpoint.json").read_text())
    assert st["blackbox"]["done"] == 2 < st["blackbox"]["n_eval"]
    b = loop.run_tuning(cfg, tmp_path / "b", iters=2, resume=True, progress=False)
    assert b["blackbox"] == a["blackbox"] and b["history"] == a["history"]


def test_per_joint_tune_writes_per_joint_gains_and_the_torque_limit(tmp_path):
    import tomllib

    cfg = tiny_cfg(per_joint=True, iters=2, tau_max=[20.0, 7.0])
    cfg["_raw"]["tuning"].update(per_joint=True, tau_max=[20.0, 7.0])
    res = loop.run_tuning(cfg, tmp_path, progress=False)
    assert res["tau_max"] == [20.0, 7.0] and res["heldout_tau_peak"] <= 20.0
    assert all(len(h["k"]) == 2 and h["iota_margin"] > 0 for h in res["history"])
    tuned = tomllib.loads((tmp_path / "tuned.toml").read_text())
    np.testing.assert_allclose(tuned["nclptc"]["k"], res["final_gains"]["k"], rtol=1e-12)
    assert tuned["controller"]["tau_max"] == [20.0, 7.0] and "tuning" not in tuned
    validate(tuned)
    # tuned.toml holds the method with the lowest training cost (tuning.select = "best")
    train = {"gradient": res["train_final_cost"], "random": res["blackbox"]["train_cost"],
             "cma_es": res["cma_es"]["train_cost"]}
    train = {m: (np.inf if c is None else c) for m, c in train.items()}
    assert res["selected_method"] == min(train, key=train.get)
    assert res["selected"]["train_cost"] == pytest.approx(train[res["selected_method"]], rel=1e-12)
    sel_gains = {"gradient": res["gradient_gains"], "random": res["blackbox"]["gains"],
                 "cma_es": res["cma_es"]["gains"]}[res["selected_method"]]
    np.testing.assert_allclose(res["final_gains"]["k"], sel_gains["k"], rtol=1e-12)
    # and select = "gradient" the gradient tuner's (resumed: the loop and black boxes are done)
    cfg["tuning"]["select"] = "gradient"
    res2 = loop.run_tuning(cfg, tmp_path, resume=True, progress=False)
    assert res2["selected_method"] == "gradient" and res2["history"] == res["history"]
    np.testing.assert_allclose(res2["final_gains"]["k"], res["gradient_gains"]["k"], rtol=1e-12)
    tuned2 = tomllib.loads((tmp_path / "tuned.toml").read_text())
    np.testing.assert_allclose(tuned2["nclptc"]["k"], res["gradient_gains"]["k"], rtol=1e-12)


BASELINES = ["ftsmc", "ftsmppc", "gclftc", "slotine_li", "composite_learning"]


def _baseline_cfg(name, **tun):
    cfg = tiny_cfg(**tun)
    cfg["controller"]["name"] = name
    return cfg


@pytest.mark.parametrize("name", BASELINES)
def test_baseline_multipliers_positive_for_any_u_and_identity_at_zero(name):
    cfg, b, spec, _, _ = loop.setup(_baseline_cfg(name))
    g0 = b.params.gains
    u0 = {k: jnp.asarray(v) for k, v in tuner.init_u(g0, spec, name).items()}
    same = tuner.apply(g0, u0, spec, name)
    for a, c in zip(jax.tree_util.tree_leaves(g0), jax.tree_util.tree_leaves(same)):
        np.testing.assert_array_equal(a, c)
    for scale in (-40.0, 40.0):
        g = tuner.apply(g0, {k: jnp.asarray(scale) for k in u0}, spec, name)
        for k in tuner.tunable(name):
            leaf = g.learn.Gamma if k == "Gamma" else getattr(g, k)
            assert np.all(np.asarray(leaf) > 0) and np.all(np.isfinite(np.asarray(leaf)))
    assert tuner.margins(u0, spec, name) == (None, None)


@pytest.mark.parametrize("name", ["slotine_li", "ftsmc"])
def test_baseline_gradients_against_central_differences(name):
    cfg, b, spec, train, _ = loop.setup(_baseline_cfg(name))
    cost = tuner.make_cost(b.scenario, train, spec, name)
    u0 = {k: jnp.asarray(v) for k, v in tuner.init_u(b.params.gains, spec, name).items()}
    v, _, g = jax.jit(tuner.value_and_grad(cost, "forward"))(u0)
    c = jax.jit(lambda u: cost(u)[0])
    for k in u0:
        h = 1e-5
        fd = (float(c(dict(u0, **{k: u0[k] + h}))) - float(c(dict(u0, **{k: u0[k] - h})))) / (2 * h)
        np.testing.assert_allclose(float(g[k]), fd, rtol=2e-3, atol=1e-9 + 1e-6 * abs(float(v)))


def test_baseline_tune_writes_a_runnable_config(tmp_path):
    from ncptc_jax.app.config import validate as _validate

    cfg = _baseline_cfg("composite_learning", iters=2)
    res = loop.run_tuning(cfg, tmp_path, progress=False)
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


def test_tuning_gradients_on_the_mjx_plant():
    """The same tuner with the arm stepped by MuJoCo MJX: forward-mode gradients of the
    surrogate cost against central differences (payloads scale the mjx.Model's masses)."""
    cfg = tiny_cfg(iters=2, horizon=0.02)
    cfg["plant"]["kind"] = "mjx"
    cfg["_raw"]["plant"]["kind"] = "mjx"
    _, b, spec, train, _ = loop.setup(cfg)
    assert type(b.scenario.plant).__name__.lower().startswith("mjx")
    u0 = {k: jnp.asarray(v) for k, v in tuner.init_u(b.params.gains, spec).items()}
    _check_against_central_differences(tuner.make_cost(tuner.surrogate(b.scenario, "softsat"), train, spec), u0, "forward")


def test_cma_es_search_minimises_a_quadratic_and_resumes(tmp_path, monkeypatch):
    """The CMA-ES wrapper (evosax) on a known problem: a shifted quadratic in a two-leaf u,
    from u0 = 0 to the minimum at (1, -2, 0.5); checkpointed per generation, a resumed
    search equals the uninterrupted one."""
    target = {"a": jnp.asarray([1.0, -2.0]), "b": jnp.asarray(0.5)}

    def cost(u):
        d = jax.flatten_util.ravel_pytree(jax.tree_util.tree_map(lambda x, y: x - y, u, target))[0]
        return jnp.sum(d**2), None

    u0 = {"a": jnp.zeros(2), "b": jnp.asarray(0.0)}
    tc = {"seed": 3, "batch": 1}
    ck = tmp_path / "a.json"
    res = loop.cma_es_search(cost, cost, u0, 300, tc, ck, progress=False)
    assert res["population"] == 4 + int(3 * np.log(3)) and res["rollouts"] == res["generations"] * res["population"]
    assert res["train"] < 1e-3 < float(cost(u0)[0])
    np.testing.assert_allclose(np.asarray(res["u"]["a"]), [1.0, -2.0], atol=0.05)
    rs = [r for r, _ in res["curve"]]
    assert rs == sorted(rs) and rs[-1] == res["rollouts"]
    # interrupted after 5 generations, then resumed
    real = loop.atomic_write_json

    def stop(path, obj):
        real(path, obj)
        if obj.get("cma_es", {}).get("done") == 5:
            raise KeyboardInterrupt

    monkeypatch.setattr(loop, "atomic_write_json", stop)
    with pytest.raises(KeyboardInterrupt):
        loop.cma_es_search(cost, cost, u0, 300, tc, tmp_path / "b.json", progress=False)
    monkeypatch.setattr(loop, "atomic_write_json", real)
    res_b = loop.cma_es_search(cost, cost, u0, 300, tc, tmp_path / "b.json", progress=False)
    assert res_b["curve"] == res["curve"] and res_b["train"] == res["train"]


def test_tuning_json_has_curves_for_every_method(tmp_path):
    cfg = tiny_cfg(iters=2)
    res = loop.run_tuning(cfg, tmp_path, progress=False)
    assert set(res["curves"]) == {"gradient", "random", "cma_es"}
    for method, pts in res["curves"].items():
        rs = [r for r, _ in pts]
        assert rs[0] == 0 and rs == sorted(rs), method
        assert all(c is None or np.isfinite(c) for _, c in pts)
    assert res["curves"]["gradient"][-1][0] == res["rollouts_used"]
    assert res["curves"]["random"][-1][0] == res["blackbox"]["rollouts_used"]
    assert res["curves"]["cma_es"][-1][0] == res["cma_es"]["rollouts_used"] <= res["rollouts_used"]
    # the curves start at the held-out cost of the starting gains
    assert res["curves"]["gradient"][0][1] == pytest.approx(res["heldout_initial_cost"])
    assert (tmp_path / "figures" / "tuning_curves.png").stat().st_size > 0


def test_compare_tuned_gives_every_controller_the_same_budget_and_batches(tmp_path):
    from ncptc_jax.cli import main
    from ncptc_jax.tune import fair

    cfg = tiny_cfg()
    doc = fair.compare_tuned(cfg, tmp_path, budget=20, names=["nclptc", "ftsmc"], progress=False)
    res = doc["controllers"]
    assert set(res) == {"nclptc", "ftsmc"} and doc["budget"] == 20
    for name, r in res.items():
        assert r["rollouts_used"] <= 20 or r["generations"] == 1
        assert r["paper"]["rollouts"] == r["tuned"]["rollouts"] == cfg["tuning"]["heldout"]
        assert r["train_cost_tuned"] <= r["train_cost_paper"] * (1 + 1e-12)  # the configured gains are the incumbent
        assert (tmp_path / f"tuned_{name}.toml").exists()
    # the held-out statistics at the paper gains are those of the tuner's own held-out cost at u = 0
    c, b, spec, train, held = loop.setup(dict(cfg, controller=dict(cfg["controller"], name="ftsmc")))
    u0 = tuner.init_u(b.params.gains, spec, "ftsmc")
    v, _ = tuner.make_cost(b.scenario, held, spec, "ftsmc")(u0)
    assert res["ftsmc"]["paper"]["cost_mean"] == pytest.approx(float(v), rel=1e-9)
    costs = res["ftsmc"]["paper"]["costs"]  # every held-out rollout, whose mean is the table's
    assert len(costs) == cfg["tuning"]["heldout"] and np.mean(costs) == pytest.approx(float(v), rel=1e-9)
    assert (tmp_path / "figures" / "heldout_spread.png").stat().st_size > 0
    md = (tmp_path / "comparison_tuned.md").read_text()
    assert "Paper (configured) gains" in md and "Tuned gains" in md and "| ftsmc |" in md
    # resume keeps what is done; a bad budget is a config error before anything runs
    doc2 = fair.compare_tuned(cfg, tmp_path, budget=20, names=["nclptc", "ftsmc"], resume=True, progress=False)
    assert doc2["controllers"] == doc["controllers"]
    assert main(["compare", "case1_regulation", "--tuned", "--budget", "1", "--out", str(tmp_path / "x")]) == 2


def test_tuned_config_of_a_config_with_scalar_per_joint_fields(tmp_path):
    """A config may give a per-joint field as one number (the VP-6242's ppf.chi0): the
    tuned config written from it is complete and valid, and keeps the tuned gains and the
    tuning torque limit (regression: tuned_config read len(ppf.chi0))."""
    raw = copy.deepcopy(raw_config())
    raw["ppf"]["chi0"] = 0.2
    raw["initial"]["e0"] = 0.05
    raw["tuning"] = {"tau_max": 30.0}
    cfg = validate(raw)
    cfg["_raw"] = raw
    _, b, spec, _, _ = loop.setup(cfg)
    u = tuner.init_u(b.params.gains, spec)
    out = loop.tuned_config(cfg["_raw"], u, spec)
    assert out["controller"]["tau_max"] == 30.0 and "tuning" not in out
    c = tuner.constrained(u, spec)
    np.testing.assert_allclose(out["nclptc"]["k"], np.asarray(c["k"]), rtol=1e-12)
    p = tmp_path / "t.toml"
    p.write_text(loop.to_toml(out))
    from ncptc_jax.app.config import load
    load(p)
