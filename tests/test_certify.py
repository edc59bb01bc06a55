"""Certified prescribed performance (tune/certify.py, tuning.distribution = 'sweep'): the
certificate's bound against the Beta quantile and its closed form, the seed a tune drew its
rows from refused, a killed and resumed certificate equal to an uninterrupted one, the
tuner's sweep-drawn batches equal to the sweep's own rows, the robust objective's gradient
(tail term, tuned K_r) against central differences, and its config errors before any
compilation."""
import copy
import json

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import ROOT, raw_config
from ncptc_jax import cli
from ncptc_jax.app import sweep as app_sweep
from ncptc_jax.app.config import ConfigError, load, validate
from ncptc_jax.app.io import to_toml
from ncptc_jax.sim import sweep as sim_sweep
from ncptc_jax.tune import certify, loop, tuner

SWEEP = {"e0": "box", "e0_box": 0.2, "payload": [0.8, 1.2], "nominal": [0.7, 1.3], "d_amp": [[0.0, 0.1], [0.0, 0.03]],
         "d_freq": [2.0, 12.0], "noise_q": [0.0, 1e-4], "noise_qd": [0.0, 2e-3]}


def _cfg(horizon=0.05, dtype="float32", tuning=None, nclptc=None):
    raw = copy.deepcopy(raw_config())
    raw["run"].update(horizon=horizon, dtype=dtype)
    raw["learning"]["T_e"] = min(0.3, horizon)
    raw["sweep"] = dict(SWEEP)
    raw["tuning"] = {"budget": 24.0, "batch": 4, "heldout": 4, "horizon": horizon, "screen": 2, "grad_cost": 3.0,
                     "grad_mode": "reverse", **(tuning or {})}
    raw["nclptc"].update(nclptc or {})
    cfg = validate(raw)
    cfg["_raw"] = raw
    cfg["_path"] = "tiny"
    return cfg


def _file(tmp_path, **tuning):
    raw = {"base": str(ROOT / "configs" / "case1_regulation.toml"), "run": {"horizon": 0.05},
           "learning": {"T_e": 0.05}, "tuning": {"horizon": 0.05, **tuning}}
    p = tmp_path / "c.toml"
    p.write_text(to_toml(raw))
    return p


def test_the_bound_is_the_beta_quantile_and_its_closed_form_at_zero():
    from scipy.stats import beta

    for k, n in ((0, 10), (1, 64), (3, 1000), (944, 10000), (9, 100000)):
        assert sim_sweep.violation_upper_bound(k, n) == pytest.approx(beta.ppf(0.95, k + 1, n - k), rel=1e-12)
    # none in 1e5: 1 - 0.05^(1/n), the figure a violation-free certificate states
    assert sim_sweep.violation_upper_bound(0, 100_000) == pytest.approx(1 - 0.05 ** 1e-5, rel=1e-9)
    assert sim_sweep.violation_upper_bound(0, 100_000) == pytest.approx(2.9957e-5, rel=1e-4)


def test_a_certificate_refuses_the_seed_the_tune_drew_from(tmp_path, capsys):
    cfg = _cfg(tuning={"distribution": "sweep", "seed": 5})
    with pytest.raises(ConfigError) as e:
        certify.certify(cfg, tmp_path / "c", n=4, seed=5, progress=False)
    assert e.value.field == "--seed" and "5" in str(e.value) and "tuning.seed" in str(e.value)
    assert not (tmp_path / "c").exists()  # refused before anything ran
    certify.check_seed(cfg, 6)  # another seed: other keys, no overlap
    certify.check_seed(_cfg(tuning={"seed": 5}), 5)  # a tune on spreads draws no [sweep] row
    # the command line: exit 2, before compiling; a tuned config keeps the seed it was tuned on
    p = _file(tmp_path, distribution="sweep", seed=11)
    assert cli.main(["certify", str(p), "--seed", "11", "--n", "4", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("config error: --seed: 11 is tuning.seed = 11")
    s = loop.setup(_cfg(tuning={"distribution": "sweep", "seed": 11}))
    tuned = loop.tuned_config(s.cfg["_raw"], tuner.init_u(s.built.params.gains, s.spec), s.spec)
    assert tuned["tuning"] == {"distribution": "sweep", "seed": 11, "batch": 4, "heldout": 4}
    with pytest.raises(ConfigError, match="--seed"):
        certify.check_seed(validate(tuned), 11)


def test_a_sweep_tune_refuses_an_empty_distribution_and_tuned_gain_multipliers():
    raw_empty = {"e0": "fixed"}
    cfg = _cfg(tuning={"distribution": "sweep"})
    empty = copy.deepcopy(cfg["_raw"])
    empty["sweep"] = raw_empty
    c2 = validate(empty)
    c2["_raw"] = empty
    with pytest.raises(ConfigError, match="tuning.distribution"):
        loop.setup(c2)
    gains = copy.deepcopy(cfg["_raw"])
    gains["sweep"]["gains"] = {"nclptc": {"smc.k": [0.8, 1.25]}}
    c3 = validate(gains)
    c3["_raw"] = gains
    with pytest.raises(ConfigError, match="sweep.gains.nclptc"):
        loop.setup(c3)


def test_bad_objective_fields_are_config_errors_before_compilation(tmp_path, capsys):
    for field, value, msg in (("w_tail", -1.0, "tuning.w_tail"), ("tail_fraction", 0.0, "tuning.tail_fraction"),
                              ("tail_fraction", 1.5, "tuning.tail_fraction"), ("distribution", "box", "tuning.distribution"),
                              ("barrier_level", 0.0, "tuning.barrier_level"), ("tune_K_r", "yes", "tuning.tune_K_r")):
        assert cli.main(["validate", str(_file(tmp_path, **{field: value}))]) == 2
        assert capsys.readouterr().err.startswith(f"config error: {msg}: "), (field, value)
    with pytest.raises(ConfigError, match="tuning.tune_K_r"):  # K_r = 0 has no unit to multiply
        loop.setup(_cfg(tuning={"tune_K_r": True}))
    with pytest.raises(ConfigError, match="tuning.tune_K_r"):
        loop.setup(_cfg(tuning={"tune_K_r": True}), "ftsmc")


def test_sweep_drawn_batches_are_the_sweeps_rows(tmp_path):
    """The tuner's rows are the rows `ncptc sweep --seed tuning.seed` writes: the batch's
    initial errors, payloads and fault inputs against the sweep table's input columns."""
    cfg = _cfg(tuning={"distribution": "sweep", "seed": 9, "batch": 3, "heldout": 2})
    s = loop.setup(cfg)
    app_sweep.run_sweep(cfg, tmp_path / "sw", n=5, chunk=5, seed=9, progress=False, figures=False)
    from ncptc_jax.app import sweep_io

    t = sweep_io.read_table(tmp_path / "sw")
    col = lambda c: np.asarray(t.column(c).to_numpy(), np.float64)
    q_d0 = np.asarray(s.built.params.q0) - np.asarray(cfg["initial"]["e0"])  # q0 = q_d(0) + e0
    for batch, rows in ((s.train, range(0, 3)), (s.held, range(3, 5))):
        for i, k in enumerate(rows):
            for j in range(2):
                assert float(batch.params.q0[i, j]) - q_d0[j] == pytest.approx(col(f"e0_{j}")[k], abs=1e-6)
                for f in ("d_amp", "d_freq", "noise_q", "noise_qd"):
                    assert float(getattr(batch.params.faults, f)[i, j]) == pytest.approx(col(f"{f}_{j}")[k], rel=1e-6)
            assert float(batch.payload[i]) == pytest.approx(col("payload")[k], rel=1e-6)
            np.testing.assert_allclose(np.asarray(batch.theta[i]), col("payload")[k] * np.asarray(s.built.theta),
                                       rtol=1e-6)
    # the rows differ in what the distribution draws: noise, disturbance, payload
    assert len({float(x) for x in np.asarray(s.train.payload)}) == 3
    assert np.ptp(np.asarray(s.train.params.faults.d_amp)[:, 0]) > 0


def test_tail_term_is_the_cvar_of_the_barrier():
    spec = tuner.TuneSpec(w_tail=2.0, tail_fraction=0.25, barrier_level=0.1)
    m = jnp.asarray([0.5, -0.2, 0.05, 0.3, 0.0, 0.2, 0.6, 0.15])
    shares = np.asarray(tuner.tail_terms(m, spec))
    b = np.log1p(np.exp(5 * (0.1 - np.asarray(m)) / 0.1))
    worst = np.argsort(-b)[:2]  # ceil(0.25 x 8) = 2 rollouts of smallest margin
    assert set(np.flatnonzero(shares)) == set(worst)
    assert shares.mean() == pytest.approx(2.0 * b[worst].mean(), rel=1e-6)
    assert np.all(np.asarray(tuner.tail_terms(m, spec._replace(w_tail=0.0))) == 0)
    # a diverged rollout (no margin) ranks worst: it is selected, its share not finite
    sh = np.asarray(tuner.tail_terms(m.at[3].set(jnp.nan), spec))
    assert np.isnan(sh[3]) and np.count_nonzero(sh[np.arange(8) != 3]) == 1


def test_a_method_whose_best_diverges_on_the_held_out_batch_is_not_selected():
    h = lambda c, d=0: {"cost": c, "diverged_rollouts": d}
    methods = {"gradient": {"train_cost": 2.0, "heldout": h(2.1)}, "cma_es": {"train_cost": 1.0, "heldout": h(None, 2)},
               "random": {"train_cost": 1.5, "heldout": h(1.6, 1)}}
    assert loop.select_method(methods, "best") == "gradient"
    assert loop.select_method(methods, "gradient") == "gradient"
    methods["gradient"]["heldout"] = h(None, 1)  # none kept every rollout finite: the lowest training cost
    assert loop.select_method(methods, "best") == "cma_es"


def test_robust_objective_gradient_matches_central_differences():
    """Reverse mode through the sweep-drawn batch (noise, disturbances, nominal model), with
    the tail term active and K_r tuned, against central differences in every coordinate
    (float64, the smooth surrogate)."""
    cfg = _cfg(dtype="float64", nclptc={"K_r": [0.2, 0.05]},
               tuning={"distribution": "sweep", "seed": 3, "w_tail": 0.5, "tail_fraction": 0.5, "barrier_level": 0.95,
                       "tune_K_r": True})
    s = loop.setup(cfg)
    assert tuner.tunable("nclptc", s.spec) == ("k", "mu", "lam", "omega", "Tc", "Gamma", "K_r")
    u0 = {k: jnp.asarray(v, s.built.dtype) for k, v in tuner.init_u(s.built.params.gains, s.spec).items()}
    flat0, unravel = jax.flatten_util.ravel_pytree(u0)
    scn = tuner.surrogate(s.built.scenario, "softsat")
    cost = tuner.make_cost(scn, s.train, s.spec)
    v, (terms, _), g = jax.jit(tuner.value_and_grad(cost, "reverse"))(u0)
    assert float(jnp.mean(terms["tail"])) > 0.1 * float(v)  # the tail term is a real part of the cost
    g = np.asarray(jax.flatten_util.ravel_pytree(g)[0])
    h = 1e-5
    X = np.stack([np.asarray(flat0) + s_ * h * np.eye(flat0.size)[i] for i in range(flat0.size) for s_ in (1, -1)])
    c = np.asarray(jax.jit(jax.vmap(lambda x: cost(unravel(x))[0]))(jnp.asarray(X)), np.float64)
    fd = (c[0::2] - c[1::2]) / (2 * h)
    assert np.all(np.isfinite(g)) and abs(g[-1]) > 0  # K_r moves the cost
    np.testing.assert_allclose(g, fd, rtol=2e-3, atol=1e-9 + 1e-6 * float(v))
    # the written config carries the tuned K_r as the configured K_r times the multiplier
    u1 = dict(u0, K_r=u0["K_r"] + np.log(2.0))
    tuned = loop.tuned_config(s.cfg["_raw"], u1, s.spec)
    mult = float(tuner.constrained(u1, s.spec)["K_r"])
    np.testing.assert_allclose(tuned["nclptc"]["K_r"], [0.2 * mult, 0.05 * mult], rtol=1e-12)


def test_a_killed_and_resumed_certificate_equals_an_uninterrupted_one(tmp_path):
    cfg = _cfg()
    other = _cfg(dtype="float64")
    other["arm"] = dict(other["arm"], m1=2.0)
    with pytest.raises(ConfigError, match="--reference"):  # another arm: refused before any rollout
        certify.certify(cfg, tmp_path / "x", n=4, reference=other, progress=False)
    assert not (tmp_path / "x").exists()
    full = certify.certify(cfg, tmp_path / "full", n=12, chunk=4, seed=2, recheck=3, progress=False, reference=cfg)
    assert full.pop("tracking_ratio") == pytest.approx(1.0, rel=1e-12)  # its own gains against themselves
    assert full.pop("tracking")["cost"] > 0

    class Kill(Exception):
        pass

    def kill(name, k, table):
        if k == 1:
            raise Kill

    with pytest.raises(Kill):
        certify.certify(cfg, tmp_path / "cut", n=12, chunk=4, seed=2, recheck=3, progress=False, on_chunk=kill)
    assert not (tmp_path / "cut" / "certificate.json").exists()
    cut = certify.certify(cfg, tmp_path / "cut", n=12, chunk=4, seed=2, recheck=3, progress=False, resume=True)
    drop = lambda c: {k: v for k, v in c.items() if k != "wall_s"}
    assert drop(json.loads(json.dumps(full))) == drop(certify.read_certificate(tmp_path / "cut"))
    assert cut["n"] == 12 and cut["seed"] == 2 and cut["library_version"] == app_sweep.library_version()
    assert cut["config_sha256"] == app_sweep.config_sha256(cfg)
    assert cut["violation_probability_upper_95"] == sim_sweep.violation_upper_bound(cut["violating"], 12)
    assert cut["precision"]["rows"] == 3 and cut["distribution"]["e0"] == "box"
    # a resume with another seed is another study: refused, naming the item
    with pytest.raises(ConfigError, match="seed"):
        certify.certify(cfg, tmp_path / "cut", n=12, chunk=4, seed=3, progress=False, resume=True)
