"""The tuner: the tuning maps' constraints, the cost terms, gradients against forward mode
and central differences (with and without nested checkpointing), the gradient plan, the
search methods on known problems, budget accounting, resume, and the written outputs."""
import copy
import dataclasses
import json
import math
import re

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import raw_config
from ncptc_jax.app.config import ConfigError, validate
from ncptc_jax.controllers.nclptc import log_excess
from ncptc_jax.sim import rollout
from ncptc_jax.tune import loop, search, tuner


def tiny_cfg(nclptc=None, **tun):
    raw = copy.deepcopy(raw_config())
    raw["run"]["dtype"] = "float64"
    raw["nclptc"].update(nclptc or {})
    raw["tuning"] = {"budget": 24.0, "batch": 2, "heldout": 2, "horizon": 0.05, "screen": 2, "grad_cost": 3.0,
                     "grad_mode": "reverse", **tun}
    cfg = validate(raw)
    cfg["_raw"] = raw
    cfg["_path"] = "tiny"
    return cfg


class MemoryCheckpoint:
    """The checkpoint callback in memory, optionally interrupting after `stop_after` saves."""

    def __init__(self, stop_after=None):
        self.state, self.saves, self.stop_after = None, 0, stop_after

    def load(self):
        return None if self.state is None else json.loads(json.dumps(self.state))

    def save(self, state):
        self.state = json.loads(json.dumps(state))
        self.saves += 1
        if self.stop_after is not None and self.saves >= self.stop_after:
            raise KeyboardInterrupt  # killed right after this save


def _u0(s):
    return {k: jnp.asarray(v, s.built.dtype) for k, v in tuner.init_u(s.built.params.gains, s.spec, s.name).items()}


# ----------------------------------------------------------------------------- nested scans
@pytest.mark.parametrize("length", [1, 7, 50, 64])
def test_nested_scan_equals_the_plain_scan_in_value_and_gradient(length):
    def f(c, _):
        x, a = c
        y = jnp.sin(a * x) + 0.1 * x * x
        return (y, a), y

    def run(a, levels):
        (x, _), ys = rollout.nested_scan(f, (jnp.asarray(0.3), a), length, levels)
        return x + jnp.sum(ys**2), ys

    a = jnp.asarray(1.7)
    ref, ys_ref = run(a, 1)
    g_ref = jax.grad(lambda a: run(a, 1)[0])(a)
    for levels in (2, 3, 4):
        v, ys = run(a, levels)
        assert ys.shape == (length,)
        np.testing.assert_allclose(np.asarray(ys), np.asarray(ys_ref), rtol=1e-12, atol=0)
        np.testing.assert_allclose(float(v), float(ref), rtol=1e-12)
        np.testing.assert_allclose(float(jax.grad(lambda a: run(a, levels)[0])(a)), float(g_ref), rtol=1e-10)


# ----------------------------------------------------------------------------- gradients
def _central(cost, flat0, unravel, idx, h=1e-5):
    """Central differences of cost's value in the coordinates idx, (len(idx),): all the
    shifted points in one jitted, vmapped call."""
    X = []
    for i in idx:
        e = np.zeros(flat0.size)
        e[i] = h
        X += [np.asarray(flat0) + e, np.asarray(flat0) - e]
    c = np.asarray(jax.jit(jax.vmap(lambda x: cost(unravel(x))[0]))(jnp.asarray(np.stack(X))), np.float64)
    return (c[0::2] - c[1::2]) / (2 * h)


@pytest.mark.parametrize("levels", [pytest.param((2,), marks=pytest.mark.slow, id="depth2"),
                                    pytest.param((1, 3), marks=[pytest.mark.slow, pytest.mark.extended], id="depth1-3")])
def test_checkpointed_reverse_equals_forward_mode_and_central_differences(levels):
    """Reverse mode at each checkpoint depth of `levels` (1: the plain scan) equals forward
    mode, and forward mode equals central differences (the depths share one forward
    gradient and one difference batch, so each is compiled once). CI runs depth 2, the
    checkpointed rollout; the plain scan's reverse mode is JAX's own and nested_scan's
    depths are checked on a small loop above."""
    s = loop.setup(tiny_cfg())
    scn = tuner.surrogate(s.built.scenario, "softsat")
    u0 = _u0(s)
    flat0, unravel = jax.flatten_util.ravel_pytree(u0)
    grads = {}
    for mode, lv in (("forward", 1),) + tuple(("reverse", lv) for lv in levels):
        cost = tuner.make_cost(scn, s.train, s.spec, checkpoint=lv)
        v, _, g = jax.jit(tuner.value_and_grad(cost, mode))(u0)
        grads[(mode, lv)] = np.asarray(jax.flatten_util.ravel_pytree(g)[0])
        assert np.all(np.isfinite(grads[(mode, lv)]))
    assert len(grads) == 1 + len(levels)
    ref = grads[("forward", 1)]
    for key, g in grads.items():
        np.testing.assert_allclose(g, ref, rtol=1e-9, atol=1e-14 * np.abs(ref).max(), err_msg=str(key))
    cost = tuner.make_cost(scn, s.train, s.spec)
    fd = _central(cost, flat0, unravel, range(flat0.size))
    np.testing.assert_allclose(ref, fd, rtol=2e-3, atol=1e-9 + 1e-6 * float(v))


@pytest.mark.slow
def test_high_dimensional_map_gradients_agree():
    """Per-joint k, mu, lam, omega, a diagonal Gamma and T_c (16 variables on the 2-link
    arm): reverse mode with checkpointing equals central differences in every coordinate
    (forward mode equals reverse mode at every depth in the test above; the per-joint map
    changes the variables, not the differentiation)."""
    s = loop.setup(tiny_cfg(per_joint=True, gamma="diagonal"))
    u0 = _u0(s)
    assert u0["k"].shape == (2,) and u0["Gamma"].shape == (7,)
    flat0, unravel = jax.flatten_util.ravel_pytree(u0)
    assert flat0.size == 4 * 2 + 7 + 1
    scn = tuner.surrogate(s.built.scenario, "softsat")
    v, _, gr = jax.jit(tuner.value_and_grad(tuner.make_cost(scn, s.train, s.spec, checkpoint=2), "reverse"))(u0)
    gr = np.asarray(jax.flatten_util.ravel_pytree(gr)[0])
    assert np.all(np.isfinite(gr)) and np.all(gr[[i for i in range(flat0.size)
                                                 if unravel(jnp.eye(flat0.size)[i])["Gamma"].any()]] != 0)
    cost = tuner.make_cost(scn, s.train, s.spec)
    v = float(v)  # the cost at u0, from the reverse pass above (no separate compile)
    np.testing.assert_allclose(gr, _central(cost, flat0, unravel, range(flat0.size)), rtol=2e-3, atol=1e-9 + 1e-6 * v)


def test_plan_picks_the_mode_by_variables_and_the_depth_by_memory():
    s = loop.setup(tiny_cfg())
    one = jax.tree_util.tree_map(lambda x: x[0], s.train.params)
    scn = s.built.scenario
    per, carry = tuner.step_residual_bytes(scn, one)
    assert per > 0 and carry > 0
    few = tuner.plan_gradient(scn, one, 2, 2, "auto", "auto", 1e6)
    many = tuner.plan_gradient(scn, one, 2, 70, "auto", "auto", 1e6)
    assert few.mode == "forward" and many.mode == "reverse" and many.levels == 1
    full = many.residual_mb
    assert full == pytest.approx(2 * scn.steps * per / 2**20)
    two = tuner.plan_gradient(scn, one, 2, 70, "reverse", 2, 1e6)
    assert two.levels == 2 and two.residual_mb < full
    tight = tuner.plan_gradient(scn, one, 2, 70, "auto", "auto", two.residual_mb)
    assert tight.levels == 2 and tight.residual_mb <= two.residual_mb
    assert tuner.plan_gradient(scn, one, 2, 70, "forward", 3, 1.0).mode == "forward"
    with pytest.raises(ValueError, match="grad mode"):
        tuner.plan_gradient(scn, one, 2, 6, "sideways")
    # the close calls that a run measures: within MEASURE_BOTH_WITHIN, and only for 'auto'
    est = lambda p_: (1 + tuner.FORWARD_PER_VARIABLE * p_, tuner.REVERSE_BASE)
    for p_ in (1, 2, 6, 16, 70):
        f, r = est(p_)
        assert tuner.plan_gradient(scn, one, 2, p_, "auto", 1, 1e6).close_call() == \
            (max(f, r) < tuner.MEASURE_BOTH_WITHIN * min(f, r))
    assert tuner.plan_gradient(scn, one, 2, 6, "auto", 1, 1e6).close_call()
    assert not tuner.plan_gradient(scn, one, 2, 6, "reverse", 1, 1e6).close_call()


@pytest.mark.slow
@pytest.mark.extended
def test_auto_mode_measures_both_where_the_model_is_close_and_a_resumed_run_keeps_the_choice():
    """grad_mode = 'auto' at 6 variables (a close call of the cost model): the calibration
    times both gradients, the run takes the cheaper, tuning.json says so; a run resumed
    from its checkpoint keeps that mode and measures nothing again."""
    cfg = tiny_cfg(grad_mode="auto", grad_cost=0.0, methods=["gradient"])
    ck = MemoryCheckpoint(stop_after=3)
    with pytest.raises(KeyboardInterrupt):
        loop.run_tuning(cfg, checkpoint=ck)
    cal = ck.state["calibration"]
    m = cal["measured_modes"]
    assert set(m) == {"forward", "reverse"} and cal["mode"] == min(m, key=m.get)
    assert cal["grad_fre"] == pytest.approx(m[cal["mode"]])
    ck.stop_after = None
    res = loop.run_tuning(cfg, checkpoint=ck, resume=True)
    # the resumed run's gradient programs (res["gradient"]["mode"] is the evaluators' plan)
    assert res["gradient"]["mode"] == cal["mode"] and res["gradient"]["measured_modes"] == m
    assert "both modes were measured" in res["gradient"]["why"]
    assert ck.state["calibration"] == cal
    # a fixed grad_cost: the cost model decides, nothing is timed against the other mode
    fixed = loop.run_tuning(tiny_cfg(grad_mode="auto", grad_cost=3.0, methods=["gradient"], budget=8.0))
    assert "measured_modes" not in fixed["gradient"] and fixed["gradient"]["mode"] == "forward"


# ----------------------------------------------------------------------------- tuning maps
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
        assert all(np.isfinite(float(v)) for v in c.values())


def test_per_joint_and_diagonal_maps_hold_elementwise_and_round_trip():
    s = loop.setup(tiny_cfg(per_joint=True, gamma="diagonal"))
    spec = s.spec
    rng = np.random.default_rng(1)
    for scale in (-30.0, 0.0, 30.0):
        u = {k: jnp.asarray(scale + 5 * rng.normal(size=2)) for k in ("k", "mu", "lam", "omega")}
        u.update(Tc=jnp.asarray(scale), Gamma=jnp.asarray(scale + rng.normal(size=7)))
        c = {k: np.asarray(v, np.float64) for k, v in tuner.constrained(u, spec).items()}
        iota = c["lam"] / (1 + c["mu"])
        bound = 1 / (c["k"] * (iota - 1)) + np.exp(c["lam"] / (2 * np.e)) / c["k"]
        assert c["k"].shape == (2,) and c["Gamma"].shape == (7,)
        assert np.all(iota > 1) and np.all(c["omega"] >= bound * (1 - 1e-12)) and np.all(c["Gamma"] > 0)
        om, io = tuner.margins(u, spec)
        assert io == pytest.approx(float(np.min(iota - 1))) and om >= -1e-9
    # u0 reproduces the configured gains, and the tuned config writes a per-parameter Gamma
    g0 = s.built.params.gains
    g = tuner.apply(g0, _u0(s), spec)
    np.testing.assert_allclose(np.asarray(g.smc.k), np.asarray(g0.smc.k), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(g.learn.Gamma), np.asarray(g0.learn.Gamma), rtol=1e-12)
    u = dict(_u0(s), Gamma=jnp.asarray(log_excess(np.arange(1.0, 8.0), dict(spec.caps)["Gamma"])))
    out = loop.tuned_config(s.cfg["_raw"], u, spec)
    np.testing.assert_allclose(out["learning"]["Gamma"], 0.8 * np.arange(1.0, 8.0), rtol=1e-12)
    b2 = validate(out)
    assert len(b2["learning"]["Gamma"]) == 7


def test_k_acts_only_through_omega_k_and_tune_k_false_holds_it():
    """NCLPTC's closed loop depends on (k, omega) only through omega k (phi's gain), so the
    six-variable map has one redundant direction; tuning.tune_k = false removes it, holding
    the configured k (joint-averaged without per_joint), and gives the six-variable map's
    costs. A checkpoint of the other map is refused on resume, before anything compiles."""
    K = {"k": [3.0, 6.0]}
    s = loop.setup(tiny_cfg(K))
    roll = jax.jit(jax.vmap(lambda p: rollout.rollout(s.built.scenario, p).metrics.ise))
    g0 = s.train.params.gains
    base = np.asarray(roll(s.train.params))
    for c in (0.1, 7.0):  # (k, omega) -> (c k, omega / c): the same loop
        smc = g0.smc._replace(k=g0.smc.k * c, omega=g0.smc.omega / c)
        same = np.asarray(roll(s.train.params._replace(gains=g0._replace(smc=smc))))
        np.testing.assert_allclose(same, base, rtol=1e-10, atol=0)
    smc = g0.smc._replace(k=g0.smc.k * 2.0)  # k alone: another loop
    other = np.asarray(roll(s.train.params._replace(gains=g0._replace(smc=smc))))
    assert not np.allclose(other, base, rtol=1e-6, atol=0)

    for per_joint in (False, True):
        s1 = s if not per_joint else loop.setup(tiny_cfg(K, per_joint=True))
        s2 = loop.setup(tiny_cfg(K, per_joint=per_joint, tune_k=False))
        assert tuner.tunable("nclptc", s2.spec) == ("mu", "lam", "omega", "Tc", "Gamma")
        u1, u2 = _u0(s1), _u0(s2)
        assert set(u1) == set(u2) | {"k"}
        c1 = jax.jit(lambda u: tuner.make_cost(s1.built.scenario, s1.train, s1.spec)(u)[0])
        c2 = jax.jit(lambda u: tuner.make_cost(s2.built.scenario, s2.train, s2.spec)(u)[0])
        assert float(c2(u2)) == pytest.approx(float(c1(u1)), rel=1e-12)
        k_held = np.array([3.0, 6.0]) if per_joint else 4.5
        rng = np.random.default_rng(3)
        for _ in range(3):  # any u: k stays the configured one, the constraints hold, the loop is the 6-variable map's
            u = {k: jnp.asarray(v + rng.normal(size=np.shape(v))) for k, v in u2.items()}
            c = {k: np.asarray(v, np.float64) for k, v in tuner.constrained(u, s2.spec).items()}
            np.testing.assert_allclose(c["k"], k_held, rtol=1e-12)
            iota = c["lam"] / (1 + c["mu"])
            assert np.all(c["omega"] >= (1 / (c["k"] * (iota - 1)) + np.exp(c["lam"] / (2 * np.e)) / c["k"]) * (1 - 1e-12))
            kk = np.broadcast_to(c["k"], np.shape(u2["omega"]))
            u6 = dict(u, k=jnp.asarray(log_excess(kk - s1.spec.k_min, dict(s1.spec.caps)["k"])))
            assert float(c2(u)) == pytest.approx(float(c1(u6)), rel=1e-9)
        out = loop.tuned_config(s2.cfg["_raw"], u2, s2.spec)
        np.testing.assert_allclose(out["nclptc"]["k"], k_held, rtol=1e-12)
    with pytest.raises(ConfigError, match="tuning.tune_k"):
        loop.setup(_baseline_cfg("slotine_li", tune_k=False))
    ck = MemoryCheckpoint()  # a checkpoint of the six-variable map (as run_tuning writes it, test_budget_accounting_adds_up)
    held = tiny_cfg(K, tune_k=False)  # under the held-k run's key otherwise, so that only the variables differ
    six = [[k, 1] for k in sorted(u1)]
    ck.state = {"version": loop.STATE_VERSION, "methods": {}, "variables": six,
                "key": {**loop.resume_key(held, held["tuning"]["budget"]), "variables": six}}
    with pytest.raises(ConfigError, match=re.escape("--resume") + ".*variables = .*tuning.tune_k"):
        loop.run_tuning(held, checkpoint=ck, resume=True)


def test_diagonal_gamma_is_nclptcs_and_a_gamma_list_must_match_the_parameters():
    cfg = tiny_cfg(gamma="diagonal")
    cfg["controller"]["name"] = "slotine_li"
    with pytest.raises(ConfigError, match="tuning.gamma"):
        loop.setup(cfg)
    raw = copy.deepcopy(raw_config())
    raw["learning"]["Gamma"] = [0.8, 0.8]
    from ncptc_jax.app import build

    with pytest.raises(ConfigError, match="learning.Gamma"):
        build.build(validate(raw))


# ----------------------------------------------------------------------------- the cost
def test_cost_terms_are_the_weighted_metrics_and_the_identification_error():
    cfg = tiny_cfg(w_param=0.5, w_violation=2.0)
    s = loop.setup(cfg)
    u0 = _u0(s)
    c, (terms, met) = tuner.make_cost(s.built.scenario, s.train, s.spec)(u0)
    tr = jax.vmap(lambda p: rollout.rollout(s.built.scenario, p))(s.train.params)
    sp = s.spec
    np.testing.assert_allclose(np.asarray(terms["ise"]), sp.w_ise * np.asarray(met.ise).sum(-1), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(terms["effort"]), sp.w_effort * np.asarray(met.effort).sum(-1), rtol=1e-12)
    rel = (np.asarray(tr.theta_hat_final) - np.asarray(s.train.theta)) / np.asarray(s.train.theta_scale)
    np.testing.assert_allclose(np.asarray(terms["param"]), 0.5 * np.mean(rel**2, axis=-1), rtol=1e-10)
    np.testing.assert_allclose(np.asarray(terms["violation"]), 2.0 * np.asarray(met.violation_depth), rtol=1e-12)
    total = sum(np.asarray(terms[k]) for k in tuner.TERMS)
    assert float(c) == pytest.approx(float(total.mean()), rel=1e-12)
    # the batch's true parameters are the payload-scaled nominal ones
    np.testing.assert_allclose(np.asarray(s.train.theta), np.asarray(s.train.payload)[:, None] * s.built.theta[None],
                               rtol=1e-12)


def test_window_term_is_the_error_from_tf_on_recomputed_from_a_recorded_rollout():
    """w_param_window: the mean over the recorded samples at t >= T_f = T_s + T_c(u) + T_e
    and the end of the rollout of mean_i ((theta_hat_i - theta_i) / s_i)^2, recomputed in
    numpy from the same rollouts recorded at every step; a T_f beyond the horizon leaves
    the end alone; a controller without a predefined time bound refuses the term by name."""
    cfg = tiny_cfg(nclptc={"Ts": 0.05}, w_param_window=0.7, window_samples=30, Tc_floor=0.001, horizon=0.3)
    cfg["learning"]["T_e"] = 0.05
    s = loop.setup(cfg)
    scn, m, spec = s.built.scenario, s.built.theta.size, s.spec
    assert scn.steps == 300 and scn.record_every == 10 and spec.window_from == pytest.approx(0.1)
    dense = dataclasses.replace(scn, record_every=1)
    theta, sc = np.asarray(s.train.theta), np.asarray(s.train.theta_scale)
    cap = dict(spec.caps)["Tc"]
    cost = jax.jit(tuner.make_cost(scn, s.train, spec))  # compiled once: T_c is traced

    @jax.jit
    def recorded(u):  # the same rollouts recorded at every step
        gains = jax.vmap(lambda g: tuner.apply(g, u, spec))(s.train.params.gains)
        return jax.vmap(lambda p: rollout.rollout(dense, p))(s.train.params._replace(gains=gains))

    for excess, n_in in ((0.154, 4), (0.184, 1), (None, 0)):  # T_f 0.255: 4 samples, 0.285: the last, ~100 s: none
        u = dict(_u0(s), Tc=jnp.asarray(30.0 if excess is None else float(log_excess(excess, cap))))
        Tf = spec.window_from + float(tuner.constrained(u, spec)["Tc"])
        _, (terms, _) = cost(u)
        tr = recorded(u)
        th, t = np.asarray(tr.record.theta_hat, np.float64)[..., :m], np.asarray(tr.record.t[0], np.float64)
        per_step = np.mean(((th - theta[:, None]) / sc[:, None]) ** 2, axis=-1)  # (B, steps)
        final = np.mean(((np.asarray(tr.theta_hat_final, np.float64)[:, :m] - theta) / sc) ** 2, axis=-1)
        idx = np.arange(0, scn.steps, 10)
        idx = idx[t[idx] >= Tf - 1e-9]
        assert idx.size == n_in, (Tf, idx)
        ref = (per_step[:, idx].sum(axis=1) + final) / (idx.size + 1)
        np.testing.assert_allclose(np.asarray(terms["param_window"]), 0.7 * ref, rtol=1e-8, err_msg=str(Tf))
        assert np.all(ref > 0)
    with pytest.raises(ConfigError, match=re.escape("tuning.w_param_window")):
        loop.setup(_baseline_cfg("slotine_li", w_param_window=0.7))


def test_violation_depth_is_the_integral_of_the_depth_outside():
    from helpers import short_config
    from ncptc_jax.app import build
    from ncptc_jax.laws import ppf as _ppf
    from ncptc_jax.laws import references

    cfg = short_config(horizon=0.3, **{"run.dtype": "float64", "ppf.chi_inf": [0.001, 0.001], "ppf.T": [0.05, 0.05],
                                       "nclptc.k0": 0.0, "ppf.recovery": "none"})
    b = build.build(cfg)
    tr = rollout.make_rollout(b.scenario)(b.params)
    m = tr.metrics
    assert int(m.violations) > 0 and float(m.violation_depth) > 0
    # recompute from the recorded trajectory: dt sum max(0, -min_j margin_j)
    p = b.params
    e0 = p.q0 - references.derivatives(p.ref, jnp.asarray(0.0))[0]
    d_lo, d_hi = _ppf.bounds_from_initial_error(p.ppf, e0)
    r = tr.record
    margins = jax.vmap(lambda t, e: _ppf.transform(p.ppf, d_lo, d_hi, t, e).margin)(r.t, r.q - r.q_d)
    ref = b.scenario.dt * np.maximum(-np.asarray(margins).min(axis=1), 0.0).sum()
    assert float(m.violation_depth) == pytest.approx(ref, rel=1e-9)
    ok = rollout.make_rollout(build.build(short_config(horizon=0.3)).scenario)(build.build(short_config(horizon=0.3)).params)
    assert int(ok.metrics.violations) == 0 and float(ok.metrics.violation_depth) == 0.0


# ----------------------------------------------------------------------------- search methods
class _Quadratic:
    """A known problem: c(x) = |x - target|^2 with its exact gradient, as a Problem."""

    def __init__(self, p=3, grad_fre=2.5):
        self.target = np.linspace(1.0, -2.0, p)
        f = lambda X: np.sum((np.asarray(X) - self.target) ** 2, axis=-1)
        g = lambda X: (f(X), 2.0 * (np.asarray(X) - self.target))
        self.prob = search.Problem(np.zeros(p), lambda x: x, 1, f, g, grad_fre, float(f(np.zeros((1, p)))[0]), 3,
                                   jnp.float64)


def _run(method, prob, stop_at=None):
    st = method.init(prob)
    n = 0
    while not method.done(st):
        st = method.step(prob, json.loads(json.dumps(st)))  # a JSON round trip, as a checkpoint makes
        n += 1
        if stop_at is not None and n == stop_at:
            return st, n
    return st, n


@pytest.mark.parametrize("method", [search.CMAES(300.0, 0.7), search.GradientSearch(300.0, 0.3, 10.0, screen=4),
                                    search.RandomSearch(300.0, 1.5)])
def test_methods_minimise_a_quadratic_within_budget_and_resume(method):
    q = _Quadratic()
    st, n = _run(method, q.prob)
    assert st["spent"] <= 300.0 + 1e-9 and st["best_train"] < float(q.prob.c0)
    if method.name != "random":
        assert st["best_train"] < 1e-3
        np.testing.assert_allclose(st["best_u"], q.target, atol=0.05)
    # interrupted halfway and continued from its JSON state: the same search
    half, _ = _run(method, q.prob, stop_at=max(1, n // 2))
    while not method.done(half):
        half = method.step(q.prob, json.loads(json.dumps(half)))
    assert half == st


def test_gradient_plan_halves_the_starts_and_fits_the_budget():
    q = _Quadratic(grad_fre=3.0)
    m = search.GradientSearch(1000.0, 0.1, 1.0, screen=0, starts=8, rung=2)
    sched = m.plan(q.prob, 1000.0)
    assert sched[:2] == [8, 8] and sched[2:4] == [4, 4] and sched[4:6] == [2, 2] and set(sched[6:]) == {1}
    cost = sum(M * 1 * (3.0 + 1.0) for M in sched)
    assert cost <= 1000.0 < cost + 4.0


def test_gradient_restarts_from_the_next_screened_point_when_a_descent_stalls():
    """Two basins built on the two screened points X0, X1: X0 is the better point but a
    local minimum (0.1); the global minimum (0) lies 0.55 from X1. Without `patience` the
    descent from X0 stays at 0.1; with it the stalled descent ends and a second one from X1
    finds the minimum, and once that one has stalled too a third starts from u0; within
    the budget, and an interrupted search resumes to the same."""
    p, seed = 2, 3
    X = 0.0 + 2.0 * search.sobol_box(p, 2, seed + 13)  # the points GradientSearch screens
    d = np.array([0.55, 0.0])
    cost = lambda X_, i: np.sum((np.asarray(X_) - ([X[0]] if i == 0 else [X[1] + d])[0]) ** 2, axis=-1)
    f = lambda Xs: np.minimum(cost(Xs, 0) + 0.1, cost(Xs, 1))
    def g(Xs):
        Xs = np.asarray(Xs)
        first = (cost(Xs, 0) + 0.1 <= cost(Xs, 1))[:, None]
        return f(Xs), np.where(first, 2.0 * (Xs - X[0]), 2.0 * (Xs - X[1] - d))
    # preconditions of the construction: X0 screens best, X1 second, u0 = 0 last
    fx = f(np.concatenate([X, np.zeros((1, p))]))
    assert fx[0] == pytest.approx(0.1) and fx[1] == pytest.approx(0.3025) and fx[2] > fx[1], fx
    prob = search.Problem(np.zeros(p), lambda x: x, 1, f, g, 2.0, float(fx[2]), seed, jnp.float64)
    kw = dict(screen=2, radius=2.0, lr_floor=0.01)
    st, _ = _run(search.GradientSearch(300.0, 0.1, 10.0, **kw), prob)
    assert st["best_train"] == pytest.approx(0.1, abs=1e-3) and st["descents"] == 1
    m = search.GradientSearch(300.0, 0.1, 10.0, patience=3, **kw)
    st, n = _run(m, prob)
    starts = {r["descent"]: r["starts"] for r in st["trace"]}
    assert starts[1] == [1] and starts[2] == [2] and st["best_train"] < 1e-3  # X0, then X1
    assert st["descents"] == 3 and starts[3] == [0]  # converged again: the last start, u0
    assert st["spent"] <= 300.0 + 1e-9 and sum(bool(r.get("restart")) for r in st["trace"]) == 2
    half, _ = _run(m, prob, stop_at=n // 2)
    while not m.done(half):
        half = m.step(prob, json.loads(json.dumps(half)))
    assert half == st
    # X1 diverges (infinite cost): a restart never starts there, and the search still ends
    f_div = lambda Xs: np.where(np.all(np.isclose(np.asarray(Xs), X[1]), axis=-1), np.inf, f(Xs))
    prob = search.Problem(np.zeros(p), lambda x: x, 1, f_div, g, 2.0, float(fx[2]), seed, jnp.float64)
    st, _ = _run(m, prob)
    starts = {r["descent"]: r["starts"] for r in st["trace"]}
    assert starts == {1: [1], 2: [0]} and 2 not in st["used"] and st["spent"] <= 300.0 + 1e-9


def test_a_surrogate_continuation_gives_each_stage_its_share_of_a_descent_and_resumes():
    """stages = 2: the first half of a descent's iterations take the stage-0 gradient, the
    rest the stage-1 one (here a quadratic's gradient towards another target, so the
    stage a step used is visible in where the search ends), and an interrupted search
    resumes to the same."""
    p = 2
    a, b = np.array([0.9, 0.1]), np.array([0.5, 0.5])
    f = lambda X: np.sum((np.asarray(X) - b) ** 2, axis=-1)
    calls = []
    def g(X, stage):
        calls.append(stage)
        X = np.asarray(X)
        return f(X), 2.0 * (X - (a if stage == 0 else b))
    prob = search.Problem(np.zeros(p), lambda x: x, 1, f, g, 2.0, float(f(np.zeros((1, p)))[0]), 3,
                          jnp.float64, stages=2)
    m = search.GradientSearch(400.0, 0.2, 10.0, screen=0, lr_floor=0.01)
    st, n = _run(m, prob)
    T = len(st["schedule"])
    assert [r["stage"] for r in st["trace"]] == [0] * (T // 2) + [1] * ((T + 1) // 2) and calls == [r["stage"] for r in st["trace"]]
    assert st["best_train"] < 1e-3  # the last stage's gradient leads to f's minimum
    half, _ = _run(m, prob, stop_at=n // 2)
    while not m.done(half):
        half = m.step(prob, json.loads(json.dumps(half)))
    assert half == st
    # one stage: grad is called with X alone, as before
    one = search.Problem(np.zeros(p), lambda x: x, 1, f, lambda X: g(X, 1), 2.0, prob.c0, 3, jnp.float64)
    assert _run(m, one)[0]["best_train"] < 1e-3
    # the last stage holds the remainder, so even the shortest descent ends in it
    assert [search.GradientSearch.stage(prob, i, 1) for i in range(1)] == [1]
    three = search.Problem(np.zeros(p), lambda x: x, 1, f, g, 2.0, prob.c0, 3, jnp.float64, stages=3)
    assert [search.GradientSearch.stage(three, i, 7) for i in range(7)] == [0, 0, 1, 1, 2, 2, 2]
    # with patience, only the last stage's iterates can stall a descent: here the first
    # stage's gradient leads away from f's minimum (to (-5, -5)), so every one of its iterates
    # fails to improve and would end the descent at once (two screened points to restart from)
    away = lambda X, stage: (f(X), 2.0 * (np.asarray(X) - (np.array([-5.0, -5.0]) if stage == 0 else b)))
    prob2 = search.Problem(np.zeros(p), lambda x: x, 1, f, away, 2.0, prob.c0, 3, jnp.float64, stages=2)
    mp = search.GradientSearch(400.0, 0.2, 10.0, screen=2, radius=0.1, lr_floor=0.01, patience=1)
    stp, _ = _run(mp, prob2)
    first = [r for r in stp["trace"] if r["descent"] == 1]
    assert first[0]["stage"] == 0 and first[0]["train_after"][0] > min(stp["screen_c"])  # no improvement
    assert {r["stage"] for r in first} == {0, 1}  # the first descent went on into the last stage
    assert all(r["stage"] == 1 for r in stp["trace"] if r.get("restart"))


@pytest.mark.slow
@pytest.mark.extended
def test_surrogate_stages_are_the_single_width_surrogates():
    """With surrogate_width = [0.5, 0.1] the gradient at stage 1 is the one a run of width
    0.1 alone follows, stage 0 the one of width 0.5; the two differ (a boundary layer wide
    enough for this short rollout's zeta/delta to enter softsat's transitions)."""
    kw = dict(nclptc={"delta": 0.5}, horizon=0.2)
    s2 = loop.setup(tiny_cfg(surrogate_width=[0.5, 0.1], **kw))
    u0 = _u0(s2)
    x = jax.flatten_util.ravel_pytree(u0)[0][None]
    ev2 = loop.evaluators(s2, u0)
    assert loop.surrogate_widths(s2.cfg["tuning"]) == [0.5, 0.1]
    for stage, w in ((0, 0.5), (1, 0.1)):
        ev1 = loop.evaluators(loop.setup(tiny_cfg(surrogate_width=w, **kw)), u0)
        np.testing.assert_allclose(ev2.grad(x, stage)[1], ev1.grad(x)[1], rtol=1e-12, atol=0)
    assert not np.allclose(ev2.grad(x, 0)[1], ev2.grad(x, 1)[1], rtol=1e-2, atol=0)


# ----------------------------------------------------------------------------- the run
@pytest.fixture(scope="module")
def tiny_run():
    cfg = tiny_cfg()
    ck = MemoryCheckpoint()
    return cfg, loop.run_tuning(cfg, checkpoint=ck), ck


def _strip_wall(res):
    """The result without wall times (they differ between runs)."""
    r = json.loads(json.dumps({k: v for k, v in res.items() if k not in ("total_wall_s", "gradient")}, default=str))
    for m in r["methods"].values():
        m.pop("wall_s")
    r["curves"] = {k: [[p[0], p[2]] for p in v] for k, v in r["curves"].items()}
    return r


def test_budget_accounting_adds_up(tiny_run):
    cfg, res, ck = tiny_run
    B, budget, g = cfg["tuning"]["batch"], res["budget_fre"], res["gradient"]["grad_fre"]
    assert g == 3.0 and res["gradient"]["source"] == "tuning.grad_cost"
    assert res["tunable"] == ["k", "mu", "lam", "omega", "Tc", "Gamma"] and res["variables"] == 6
    assert ck.state["variables"] == [[k, 1] for k in sorted(res["tunable"])]  # what a resume compares
    m = res["methods"]
    assert set(m) == {"gradient", "random", "cma_es"}
    sched = m["gradient"]["schedule"]
    n_screen = len(m["gradient"]["screen_c"])
    assert n_screen == 2
    assert m["gradient"]["spent"] == pytest.approx(n_screen * B + sum(M * B * (g + 1.0) for M in sched))
    assert m["gradient"]["rollouts"] == n_screen * B + sum(2 * M * B for M in sched)
    assert m["random"]["spent"] == m["random"]["n"] * B == (budget // B) * B
    assert m["cma_es"]["spent"] == m["cma_es"]["gens"] * m["cma_es"]["pop"] * B
    for name, r in m.items():
        curve = res["curves"][name]
        fre = [p[0] for p in curve]
        assert fre[0] == 0 and fre == sorted(fre) and fre[-1] == pytest.approx(r["spent"]), name
        assert r["spent"] <= budget + 1e-9 and r["budget"] == budget
        assert curve[0][2] == pytest.approx(res["initial"]["heldout"]["cost"])
        assert all(c is None or math.isfinite(c) for _, _, c in curve)
        # the training cost never rises above the configured gains' (they are the incumbent)
        assert r["train_cost"] <= res["initial"]["train_cost"] * (1 + 1e-12)
        terms = r["heldout"]["terms"]
        assert set(terms) == set(tuner.TERMS)
        assert r["heldout"]["cost"] == pytest.approx(sum(terms.values()), rel=1e-9)
        assert len(r["heldout"]["costs"]) == cfg["tuning"]["heldout"]


@pytest.mark.parametrize("stop_after", [1, 3, 8, 12])
def test_resume_equals_uninterrupted(tiny_run, stop_after):
    """Killed right after the k-th checkpoint (screening, descent, random search, CMA-ES),
    then resumed from it: the same result as the uninterrupted run."""
    cfg, res, ck_full = tiny_run
    assert ck_full.saves > 12
    ck = MemoryCheckpoint(stop_after=stop_after)
    with pytest.raises(KeyboardInterrupt):
        loop.run_tuning(cfg, checkpoint=ck)
    ck.stop_after = None
    resumed = loop.run_tuning(cfg, checkpoint=ck, resume=True)
    assert _strip_wall(resumed) == _strip_wall(res)


def test_selection_and_the_written_outputs(tiny_run, tmp_path):
    import tomllib

    from ncptc_jax.tune.loop import write_tuning

    cfg, res, _ = tiny_run
    train = {m: (np.inf if r["train_cost"] is None else r["train_cost"]) for m, r in res["methods"].items()}
    assert res["selected_method"] == min(train, key=train.get)
    np.testing.assert_allclose(res["final_gains"]["k"], res["methods"][res["selected_method"]]["gains"]["k"], rtol=1e-12)
    write_tuning(tmp_path, res)
    tuned = tomllib.loads((tmp_path / "tuned.toml").read_text())
    assert "tuning" not in tuned
    np.testing.assert_allclose(tuned["nclptc"]["k"], res["final_gains"]["k"], rtol=1e-12)
    validate(tuned)
    doc = json.loads((tmp_path / "tuning.json").read_text())
    assert doc["selected_method"] == res["selected_method"] and "tuned_config" not in doc
    assert (tmp_path / "figures" / "tuning_curves.png").stat().st_size > 0
    ident = res["methods"]["gradient"]["identification"]
    assert ident is not None and len(ident["worst_final_per_rollout"]) == cfg["tuning"]["heldout"]


def test_select_gradient_and_the_torque_limit_are_kept(tmp_path):
    cfg = tiny_cfg(select="gradient", tau_max=[20.0, 7.0], methods=["gradient", "cma_es"])
    cfg["_raw"]["tuning"].update(tau_max=[20.0, 7.0])
    res = loop.run_tuning(cfg)
    assert res["selected_method"] == "gradient" and set(res["methods"]) == {"gradient", "cma_es"}
    assert res["tau_max"] == [20.0, 7.0] and res["selected"]["heldout"]["tau_peak"] <= 20.0
    assert res["tuned_config"]["controller"]["tau_max"] == [20.0, 7.0]


def test_bad_tuning_fields_are_config_errors_before_compilation():
    for tun, field in (({"methods": ["gradient", "bayes"]}, "tuning.methods"), ({"methods": []}, "tuning.methods"),
                       ({"checkpoint": 9}, "tuning.checkpoint"), ({"checkpoint": "deep"}, "tuning.checkpoint"),
                       ({"budget": 0.0}, "tuning.budget"), ({"horizon": 0.0505}, "tuning.horizon"),
                       ({"gamma": "full"}, "tuning.gamma"), ({"surrogate_width": 0.0}, "tuning.surrogate_width"),
                       ({"iters": 3}, "tuning.iters"), ({"patience": -1}, "tuning.patience"),
                       ({"surrogate_width": [0.5, 1.5]}, "tuning.surrogate_width[1]"),
                       ({"surrogate_width": [0.5] * 9}, "tuning.surrogate_width"),
                       ({"surrogate_width": []}, "tuning.surrogate_width"),
                       ({"surrogate_width": [0.5, 0.1], "grad_surrogate": "tanh"}, "tuning.surrogate_width")):
        with pytest.raises(ConfigError, match=re.escape(field)):
            tiny_cfg(**tun)


# ----------------------------------------------------------------------------- baselines
BASELINES = ["ftsmc", "ftsmppc", "gclftc", "slotine_li", "composite_learning"]


def _baseline_cfg(name, **tun):
    cfg = tiny_cfg(**tun)
    cfg["controller"]["name"] = name
    return cfg


@pytest.mark.parametrize("name", BASELINES)
def test_baseline_multipliers_positive_for_any_u_and_identity_at_zero(name):
    s = loop.setup(_baseline_cfg(name))
    g0 = s.built.params.gains
    u0 = _u0(s)
    same = tuner.apply(g0, u0, s.spec, name)
    for a, c in zip(jax.tree_util.tree_leaves(g0), jax.tree_util.tree_leaves(same)):
        np.testing.assert_array_equal(a, c)
    for scale in (-40.0, 40.0):
        g = tuner.apply(g0, {k: jnp.asarray(scale) for k in u0}, s.spec, name)
        for k in tuner.tunable(name):
            leaf = g.learn.Gamma if k == "Gamma" else getattr(g, k)
            assert np.all(np.asarray(leaf) > 0) and np.all(np.isfinite(np.asarray(leaf)))
    assert tuner.margins(u0, s.spec, name) == (None, None)


@pytest.mark.parametrize("name", ["slotine_li", "ftsmc"])
def test_baseline_gradients_against_central_differences(name):
    s = loop.setup(_baseline_cfg(name))
    cost = tuner.make_cost(s.built.scenario, s.train, s.spec, name)
    u0 = _u0(s)
    v, _, g = jax.jit(tuner.value_and_grad(cost, "reverse"))(u0)
    c = jax.jit(lambda u: cost(u)[0])
    for k in u0:
        h = 1e-5
        fd = (float(c(dict(u0, **{k: u0[k] + h}))) - float(c(dict(u0, **{k: u0[k] - h})))) / (2 * h)
        np.testing.assert_allclose(float(g[k]), fd, rtol=2e-3, atol=1e-9 + 1e-6 * abs(float(v)))


@pytest.mark.slow
def test_baseline_tune_writes_a_runnable_config():
    # random search alone: a baseline's gradients are checked against central differences
    # above, and the gradient search is one code path for every controller (tiny_run's)
    cfg = _baseline_cfg("composite_learning", methods=["random"])
    res = loop.run_tuning(cfg)
    assert res["controller"] == "composite_learning"
    tuned = res["tuned_config"]
    assert tuned["controller"]["name"] == "composite_learning"
    mult = res["final_gains"]["KD"]
    base = cfg["_raw"].get("composite_learning", {}).get("KD", 100.0)
    base = base if isinstance(base, list) else [base] * 2
    np.testing.assert_allclose(tuned["composite_learning"]["KD"], np.asarray(base) * mult, rtol=1e-12)
    validate(tuned)


@pytest.mark.slow
@pytest.mark.extended
def test_tuning_gradients_on_the_mjx_plant():
    """The same tuner with the arm stepped by MuJoCo MJX: reverse-mode gradients of the
    surrogate cost equal forward mode and central differences (payloads scale the
    mjx.Model's masses)."""
    cfg = tiny_cfg(horizon=0.02)
    cfg["plant"]["kind"] = "mjx"
    cfg["_raw"]["plant"]["kind"] = "mjx"
    s = loop.setup(cfg)
    assert type(s.built.scenario.plant).__name__.lower().startswith("mjx")
    u0 = _u0(s)
    flat0, unravel = jax.flatten_util.ravel_pytree(u0)
    scn = tuner.surrogate(s.built.scenario, "softsat")
    cost = tuner.make_cost(scn, s.train, s.spec, checkpoint=2)
    gr = jax.jit(tuner.value_and_grad(cost, "reverse"))(u0)[2]
    gf = jax.jit(tuner.value_and_grad(tuner.make_cost(scn, s.train, s.spec), "forward"))(u0)[2]
    gr, gf = (np.asarray(jax.flatten_util.ravel_pytree(g)[0]) for g in (gr, gf))
    np.testing.assert_allclose(gr, gf, rtol=1e-8, atol=1e-14 * np.abs(gf).max())
    v = float(cost(u0)[0])
    np.testing.assert_allclose(gf, _central(cost, flat0, unravel, range(flat0.size)), rtol=2e-3, atol=1e-9 + 1e-6 * v)


def test_compare_tuned_gives_every_controller_the_same_budget_and_batches(tmp_path):
    from ncptc_jax.cli import main
    from ncptc_jax.tune import fair

    cfg = tiny_cfg()
    doc = fair.compare_tuned(cfg, tmp_path, budget=20, names=["nclptc", "ftsmc"])
    res = doc["controllers"]
    assert set(res) == {"nclptc", "ftsmc"} and doc["budget"] == 20
    for name, r in res.items():
        assert r["rollouts_used"] <= 20
        assert r["paper"]["rollouts"] == r["tuned"]["rollouts"] == cfg["tuning"]["heldout"]
        assert r["train_cost_tuned"] <= r["train_cost_paper"] * (1 + 1e-12)  # the configured gains are the incumbent
        assert (tmp_path / f"tuned_{name}.toml").exists()
    # the held-out statistics at the paper gains are those of the tuner's own held-out cost at u = 0
    s = loop.setup(cfg, "ftsmc")
    v, _ = tuner.make_cost(s.built.scenario, s.held, s.spec, "ftsmc")(_u0(s))
    assert res["ftsmc"]["paper"]["cost_mean"] == pytest.approx(float(v), rel=1e-9)
    costs = res["ftsmc"]["paper"]["costs"]
    assert len(costs) == cfg["tuning"]["heldout"] and np.mean(costs) == pytest.approx(float(v), rel=1e-9)
    assert (tmp_path / "figures" / "heldout_spread.png").stat().st_size > 0
    md = (tmp_path / "comparison_tuned.md").read_text()
    assert "Paper (configured) gains" in md and "Tuned gains" in md and "| ftsmc |" in md
    doc2 = fair.compare_tuned(cfg, tmp_path, budget=20, names=["nclptc", "ftsmc"], resume=True)
    assert doc2["controllers"] == doc["controllers"]
    assert main(["compare", "case1_regulation", "--tuned", "--budget", "1", "--out", str(tmp_path / "x")]) == 2


def test_tuned_config_of_a_config_with_scalar_per_joint_fields(tmp_path):
    """A config may give a per-joint field as one number (the VP-6242's ppf.chi0): the
    tuned config written from it is complete and valid, and keeps the tuned gains and the
    tuning torque limit (regression: tuned_config read len(ppf.chi0))."""
    from ncptc_jax.app.config import load
    from ncptc_jax.app.io import to_toml

    raw = copy.deepcopy(raw_config())
    raw["ppf"]["chi0"] = 0.2
    raw["initial"]["e0"] = 0.05
    raw["tuning"] = {"tau_max": 30.0}
    cfg = validate(raw)
    cfg["_raw"] = raw
    s = loop.setup(cfg)
    u = tuner.init_u(s.built.params.gains, s.spec)
    out = loop.tuned_config(cfg["_raw"], u, s.spec)
    assert out["controller"]["tau_max"] == 30.0 and "tuning" not in out
    c = tuner.constrained(u, s.spec)
    np.testing.assert_allclose(out["nclptc"]["k"], np.asarray(c["k"]), rtol=1e-12)
    p = tmp_path / "t.toml"
    p.write_text(to_toml(out))
    load(p)


@pytest.mark.slow
def test_sharded_batches_give_the_unsharded_result():
    """tuning.shard: the training and held-out batches split over every local device (4
    forced host devices, tests/conftest.py) give the programs a tune runs (the training
    cost and its gradient, the held-out cost and its terms) the values they have on one
    device, to float rounding, so every method's search is the same (its steps are
    functions of these numbers alone)."""
    D = len(jax.local_devices())
    assert D >= 2, "tests/conftest.py forces 4 host devices unless XLA_FLAGS is set otherwise"
    kw = dict(batch=D, heldout=D)
    one, many = loop.setup(tiny_cfg(shard="off", **kw)), loop.setup(tiny_cfg(shard="auto", **kw))
    assert len(many.train.params.q0.sharding.device_set) == D
    assert len(many.held.params.q0.sharding.device_set) == D and len(one.train.params.q0.sharding.device_set) == 1
    u0 = _u0(one)
    flat0 = jax.flatten_util.ravel_pytree(u0)[0]
    ev1, evD = loop.evaluators(one, u0), loop.evaluators(many, u0)
    for x in (flat0, flat0 + 0.3 * jnp.linspace(-1.0, 1.0, flat0.size)):
        (v1, g1), (vD, gD) = ev1.grad(x[None]), evD.grad(x[None])  # the training cost and its gradient
        np.testing.assert_allclose(vD, v1, rtol=1e-10)
        np.testing.assert_allclose(gD, g1, rtol=1e-8, atol=1e-12 * np.abs(g1).max())
        assert np.all(np.isfinite(g1)) and np.abs(g1).max() > 0
        c1, (t1, _) = ev1.heldout(x)
        cD, (tD, _) = evD.heldout(x)
        np.testing.assert_allclose(float(cD), float(c1), rtol=1e-10)
        for k in tuner.TERMS:
            np.testing.assert_allclose(np.asarray(tD[k]), np.asarray(t1[k]), rtol=1e-10, atol=1e-300, err_msg=k)
