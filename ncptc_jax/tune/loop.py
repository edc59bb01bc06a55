"""The tuning run (`ncptc tune`): every method of `tuning.methods` on the same training
batch, the same cost and the same budget in forward-rollout equivalents, then each
method's best candidate checked on a held-out batch (docs/method.md §13).

    result = run_tuning(cfg, checkpoint=ckpt, progress=cb)   # no file is written here
    write_tuning(out, result)                                # tuning.json, tuned.toml, figures

`run_tuning` returns the result and calls back: `checkpoint.save(state)` after every unit
of work (a screening chunk, a gradient iteration, a random-search chunk, a CMA-ES
generation; the state is JSON), `progress(method, spent, budget, best_train)`. With
`resume=True` it continues from `checkpoint.load()`: a resumed run gives the same result
as an uninterrupted one (wall times aside). The checkpoint records the run's key when it
starts (`resume_key` and the decision variables, state['key']); a checkpoint of another
key, of another STATE_VERSION or without a key is a ConfigError on '--resume' naming each
differing item (app/resume.py), raised before the tuning programs are compiled.

Budgets are counted in forward-rollout equivalents (FRE, search.py): one training
rollout is 1, one gradient of the batch is B x grad_fre, where grad_fre is the measured
time of the gradient over the time of a forward rollout of the same batch, both taken in
this process after compilation (`calibrate`), or `tuning.grad_cost` when it is set.
"""
from __future__ import annotations

import copy
import dataclasses
import functools
import math
import time
from typing import Callable, NamedTuple, Protocol

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np

from ncptc_jax.app import build
from ncptc_jax.app import config
from ncptc_jax.app import resume as app_resume
from ncptc_jax.controllers import registry
from ncptc_jax.laws import learning
from ncptc_jax.laws import references
from ncptc_jax.models.numbers import finite_or_none
from ncptc_jax.sim import rollout
from ncptc_jax.tune import search
from ncptc_jax.tune import tuner

STATE_VERSION = 2
CURVE_FIELDS = ("fre", "wall_s", "best_heldout")


class Checkpoint(Protocol):
    def load(self) -> dict | None: ...

    def save(self, state: dict) -> None: ...


class Setup(NamedTuple):
    """A tuning run's fixed parts: cfg (the config as tuned: tuning horizon, torque limit),
    built (app.build.Built), spec (TuneSpec), train and held (tuner.Batch), name."""

    cfg: dict
    built: build.Built
    spec: tuner.TuneSpec
    train: tuner.Batch
    held: tuner.Batch
    name: str


def spec_from(tc: dict) -> tuner.TuneSpec:
    return tuner.TuneSpec(Tc_floor=tc["Tc_floor"], w_ise=tc["w_ise"], w_effort=tc["w_effort"], w_tv=tc["w_tv"],
                          w_barrier=tc["w_barrier"], w_param=tc["w_param"], w_violation=tc["w_violation"],
                          w_param_window=tc["w_param_window"], per_joint=tc["per_joint"], gamma=tc["gamma"],
                          barrier_level=tc["barrier_level"], w_tail=tc["w_tail"], tail_fraction=tc["tail_fraction"],
                          tune_K_r=tc["tune_K_r"])


def setup(cfg, name: str | None = None) -> Setup:
    """The config as the tuner runs it (tuning.horizon, tuning.tau_max in place of the
    controller's, T_e within the horizon, one recorded sample), the built run and the
    training and held-out batches (`tuning.seed`)."""
    tc = cfg["tuning"]
    name = name or cfg["controller"]["name"]
    cfg = copy.deepcopy(cfg)
    cfg["controller"]["name"] = name
    lim = np.asarray(tc["tau_max"], np.float64)
    if np.all(np.isfinite(lim)):  # the tuning's torque limit replaces the controller's
        cfg["controller"]["tau_max"] = np.minimum(lim, np.asarray(cfg["controller"]["tau_max"], np.float64)).tolist()
    cfg["run"]["horizon"] = tc["horizon"]
    steps = int(round(tc["horizon"] / cfg["run"]["dt"]))
    cfg["run"]["record_every"] = steps
    cfg["learning"]["T_e"] = min(cfg["learning"]["T_e"], tc["horizon"])
    if tc["gamma"] == "diagonal" and name != "nclptc":
        raise config.ConfigError("tuning.gamma", f"'diagonal' is NCLPTC's (learning.Gamma); {name!r} tunes a "
                                 "scalar multiplier of its own Gamma")
    if tc["tune_K_r"] and name != "nclptc":
        raise config.ConfigError("tuning.tune_K_r", f"true tunes NCLPTC's robust gain nclptc.K_r; {name!r} tunes "
                                 "multipliers of its own gains: leave it false")
    if tc["tune_K_r"] and not np.all(np.asarray(cfg["nclptc"]["K_r"], np.float64) > 0):
        raise config.ConfigError("tuning.tune_K_r", f"needs nclptc.K_r > 0 on every joint (the start and the unit of "
                                 f"the tuned multiplier); got {cfg['nclptc']['K_r']}")
    if not tc["tune_k"] and name != "nclptc":
        raise config.ConfigError("tuning.tune_k", f"false holds NCLPTC's k (which acts only through omega k); "
                                 f"{name!r} tunes multipliers of its own gains: leave it true")
    window_from = 0.0
    if tc["w_param_window"]:
        entry = registry.get(name)
        Tf = entry.time_bound(cfg) if entry.time_bound is not None else None
        if Tf is None or "Tc" not in tuner.tunable(name):
            raise config.ConfigError("tuning.w_param_window", "> 0 needs a tuned T_c and a predefined time bound "
                                     f"T_f = T_s + T_c + T_e (NCLPTC with learning.freeze = 'fixed'); {name!r} with "
                                     f"freeze = {cfg['learning']['freeze']!r} has none: set it to 0")
        window_from = Tf - float(cfg[name]["Tc"])
        every = rollout.record_every_for(steps, steps // tc["window_samples"])
        cfg["run"]["record_every"] = every  # the samples the window term averages (tuner.window_error)
    b = build.build(cfg, name)
    spec = spec_from(tc)._replace(window_from=window_from)
    spec = spec._replace(caps=tuner.tuning_map(name).caps_for(b.params.gains, spec))
    if not tc["tune_k"]:
        spec = spec._replace(k_fixed=tuple(np.asarray(b.params.gains.smc.k, np.float64).ravel().tolist()))
    if tc["distribution"] == "sweep":
        train, held = sweep_batches(cfg, name, b, tc["seed"], tc["batch"], tc["heldout"])
    else:
        q_d0 = references.derivatives(b.params.ref, jnp.asarray(0.0, b.params.q0.dtype))[0]
        ktr, kho = jax.random.split(jax.random.PRNGKey(tc["seed"]))
        train = tuner.make_batch(b.params, tc["batch"], ktr, tc["e0_spread"], tc["payload_spread"], q_d0, b.theta)
        held = tuner.make_batch(b.params, tc["heldout"], kho, tc["e0_spread"], tc["payload_spread"], q_d0, b.theta)
    devices = shard_devices(tc["shard"], tc["batch"], tc["heldout"])
    if devices:
        train, held = shard(train, devices), shard(held, devices)
    return Setup(cfg, b, spec, train, held, name)


def sweep_rows(seed: int, batch: int, heldout: int) -> tuple[range, range]:
    """The [sweep] rows a tune with tuning.distribution = 'sweep' draws under `seed`:
    (training rows, held-out rows), the rows `ncptc sweep --seed seed` would run first."""
    return range(0, batch), range(batch, batch + heldout)


def sweep_batches(cfg, name: str, b: build.Built, seed: int, batch: int, heldout: int):
    """(train, held) tuner.Batch of rows of the config's [sweep] distributions
    (`sweep_rows`): each row's inputs (initial error, payload, nominal model, initial
    estimate, disturbance, sensor noise and its key) exactly as sim.sweep.row_params draws
    them from fold_in(PRNGKey(seed), row). theta (B, m): payload x the arm's true
    parameters, theta_scale their floored scale. cfg: the config as tuned (`setup`).
    ConfigError where [sweep] samples nothing, or multiplies a gain of the tuned controller
    (which the tuner sets itself)."""
    from ncptc_jax.app import sweep as app_sweep
    from ncptc_jax.sim import sweep as sim_sweep

    plan = app_sweep.make_plan(cfg, name)
    sp = plan.spec
    if sp.gains:  # the tuner writes these gains itself: a multiplier would be overwritten or compound
        raise config.ConfigError(f"sweep.gains.{name}", "tuning.distribution = 'sweep' tunes these gains: leave the "
                                 "tuned controller's gain multipliers out of [sweep] (or tune with 'spread')")
    if sp.e0 == "fixed" and all(x is None for x in (sp.payload, sp.nominal, sp.theta_hat0_scale)) \
            and all(r is None for _, r in sp.faults):
        raise config.ConfigError("tuning.distribution", "'sweep' needs a [sweep] table that samples something (every "
                                 "row would be the configured condition): give its ranges, or use 'spread'")
    root = jax.random.PRNGKey(seed)
    rows = jax.jit(jax.vmap(lambda k: sim_sweep.row_params(plan.spec, plan.base, root, k)))

    def one(r):
        inputs, params = rows(jnp.asarray(np.asarray(r), jnp.int32))
        pay = np.asarray(inputs["payload"], np.float64)
        th = pay[:, None] * np.asarray(b.theta, np.float64)[None]
        dt = b.params.q0.dtype
        return tuner.Batch(params, jnp.asarray(th, dt), jnp.asarray(learning.parameter_scale(th), dt),
                           jnp.asarray(pay, dt))

    tr, ho = sweep_rows(seed, batch, heldout)
    return one(tr), one(ho)


def shard_devices(mode, *sizes):
    """The devices the batches are split over: every local device, for tuning.shard =
    'auto' when there is more than one and they divide every batch size (else none), for
    'on' always (ConfigError if they do not divide); none for 'off'. Local: the tuner
    reads its costs and per-rollout metrics back on the host, which an array split over
    several processes does not allow."""
    devs = jax.local_devices()
    if mode == "off" or (mode == "auto" and (len(devs) < 2 or any(n % len(devs) for n in sizes))):
        return None
    bad = [n for n in sizes if n % len(devs)]
    if bad:
        raise config.ConfigError("tuning.shard", f"'on' needs batch sizes divisible by the {len(devs)} devices; "
                                 f"got {list(sizes)}")
    return devs


def shard(batch: tuner.Batch, devices) -> tuner.Batch:
    """The batch with its leading axis split over `devices` (one mesh axis 'batch'), each
    device's block cut from the whole batch (drawn from the seed)."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.asarray(devices), ("batch",))

    def put(x):
        x = np.asarray(x) if not jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x
        sh = NamedSharding(mesh, PartitionSpec("batch", *([None] * (np.ndim(x) - 1))))
        return jax.make_array_from_callback(np.shape(x), sh, lambda idx: x[idx])

    return jax.tree_util.tree_map(put, batch)


def tuned_config(raw, u, spec, name="nclptc"):
    """The complete config (a TOML dict) with the tuned gains written in, the tuning torque
    limit kept as controller.tau_max, the [tuning] table dropped, except, for a tune over
    the [sweep] distributions, its distribution, seed, batch and heldout: the rows it
    trained and checked on, which a certificate of the tuned config refuses to reuse."""
    c = {k: tuner.as_number(v) for k, v in tuner.constrained(u, spec, name).items()}
    raw = copy.deepcopy(raw)
    raw.setdefault("controller", {})["name"] = name
    lim = np.asarray(raw.get("tuning", {}).get("tau_max", np.inf), np.float64)
    if np.all(np.isfinite(lim)):  # the tuned gains were found under this torque limit: keep it
        old = np.asarray(raw["controller"].get("tau_max", np.inf), np.float64)
        new = np.minimum(lim, old)  # a number or a per-joint list, as either was written
        raw["controller"]["tau_max"] = float(new) if new.ndim == 0 else new.tolist()
    tuner.tuning_map(name).write_config(raw, c, name, config.SCHEMA[name])
    tc = raw.pop("tuning", None) or {}
    if tc.get("distribution") == "sweep":  # what a certificate must not reuse (tune/certify.py)
        raw["tuning"] = {"distribution": "sweep", "seed": tc.get("seed", config.SCHEMA["tuning"]["seed"][1]),
                         "batch": tc.get("batch", config.SCHEMA["tuning"]["batch"][1]),
                         "heldout": tc.get("heldout", config.SCHEMA["tuning"]["heldout"][1])}
    return raw


def _timed(fs, x, n: int = 5) -> list[float]:
    """The shortest of n calls of each f(x) of fs, interleaved (f1, f2, ..., f1, f2, ...)
    after one call of each (compilation): the shortest is the least disturbed by other work
    on the machine, and interleaving gives all the same conditions."""
    for f in fs:
        jax.block_until_ready(f(x))
    ts = [[] for _ in fs]
    for _ in range(n):
        for f, t_ in zip(fs, ts):
            t = time.perf_counter()
            jax.block_until_ready(f(x))
            t_.append(time.perf_counter() - t)
    return [float(min(t_)) for t_ in ts]


class Evaluators(NamedTuple):
    """The jitted programs of a run (flat u (p,) in, numbers out; the batches bound)."""

    train1: Callable      # x -> training cost
    train: Callable       # X (k, p) -> (k,) training costs
    grad: Callable        # X (k, p), stage -> ((k,) surrogate costs, (k, p) gradients) at that stage's width
    grad1: Callable       # x -> (value, aux, grad) of the first stage's surrogate
    heldout: Callable     # x -> (cost, (terms, metrics)) on the held-out batch
    plan: tuner.GradientPlan


@functools.lru_cache(maxsize=16)
def _programs(scn, gscn, spec, name, levels, mode, treedef, shapes):
    """The jitted programs of one tuning problem, with the batch an argument: runs of the
    same structure (equal scenarios, spec and variable shapes; any batch of the same size)
    share one compilation."""
    unravel = lambda x: jax.tree_util.tree_unflatten(treedef, _split(x, shapes))

    def cost(s_, batch, x, lv=1):
        return tuner.make_cost(s_, batch, spec, name, checkpoint=lv)(unravel(x))

    vg = lambda x, batch: tuner.value_and_grad(lambda xx: cost(gscn, batch, xx, levels), mode)(x)
    return {"train1": jax.jit(lambda x, batch: cost(scn, batch, x)[0]),
            "chunked": jax.jit(jax.vmap(lambda x, batch: cost(scn, batch, x)[0], in_axes=(0, None))),
            "grad1": jax.jit(vg),
            "gmany": jax.jit(jax.vmap(lambda x, batch: (lambda v, a, g: (v, g))(*vg(x, batch)), in_axes=(0, None))),
            "heldout": jax.jit(lambda x, batch: cost(scn, batch, x))}


def _split(x, shapes):
    out, o = [], 0
    for sh in shapes:
        k = int(np.prod(sh))
        out.append(x[o:o + k].reshape(sh))
        o += k
    return out


def evaluators(s: Setup, u0, mode: str | None = None) -> Evaluators:
    """The programs of the setup's tuning problem in the variables of u0 (a pytree); their
    gradients in `mode` ('forward' | 'reverse'; None: tuning.grad_mode, 'auto' by the cost
    model of tuner.plan_gradient)."""
    tc = s.cfg["tuning"]
    scn, name, spec = s.built.scenario, s.name, s.spec
    gscns = [tuner.surrogate(scn, tc["grad_surrogate"], float(w)) for w in surrogate_widths(tc)]
    leaves, treedef = jax.tree_util.tree_flatten(u0)
    shapes = tuple(tuple(np.shape(x)) for x in leaves)
    p = int(sum(np.prod(sh) for sh in shapes))
    one = jax.tree_util.tree_map(lambda x: x[0], s.train.params)
    plan = tuner.plan_gradient(gscns[0], one, tc["batch"], p, mode or tc["grad_mode"], tc["checkpoint"],
                               tc["grad_memory_mb"])
    Ps = [_programs(scn, g, spec, name, plan.levels, plan.mode, treedef, shapes) for g in gscns]
    P = Ps[0]
    tr, ho, dt = s.train, s.held, s.built.dtype
    train1 = lambda x: P["train1"](x, tr)
    grad1 = lambda x: P["grad1"](x, tr)

    def train(X):
        X = jnp.asarray(np.asarray(X), dt)
        if X.shape[0] == 1 or tc["blackbox_chunk"] == 1:  # one program per candidate (see config)
            return np.asarray([float(train1(x)) for x in X])
        return np.asarray(P["chunked"](X, tr), np.float64)

    def grad(X, stage: int = 0):
        X = jnp.asarray(np.asarray(X), dt)
        Q = Ps[stage]
        if X.shape[0] == 1:
            v, _, g = Q["grad1"](X[0], tr)
            return np.asarray(v, np.float64)[None], np.asarray(g, np.float64)[None]
        v, g = Q["gmany"](X, tr)
        return np.asarray(v, np.float64), np.asarray(g, np.float64)

    return Evaluators(train1, train, grad, grad1, lambda x: P["heldout"](x, ho), plan)


def surrogate_widths(tc) -> list[float]:
    """tuning.surrogate_width as the list of its stages' widths (one number: one stage)."""
    return [float(w) for w in np.atleast_1d(np.asarray(tc["surrogate_width"], np.float64))]


def calibrate(ev: Evaluators, flat0, tc, alt: Evaluators | None = None) -> dict:
    """The training cost of u0, the gradient's mode and the cost of one gradient in forward
    rollouts of the same batch (the shortest of interleaved timings of both, compiled first),
    or tuning.grad_cost where it is > 0; no gradient is compiled when no method uses one.

    alt: the evaluators of the other gradient mode (grad_mode = 'auto' where the cost
    model's estimates are close, GradientPlan.close_call): both gradients are timed and the
    cheaper mode is the run's (`mode`; `measured_modes` gives both)."""
    t0 = time.perf_counter()
    c0 = float(ev.train1(flat0))
    if "gradient" not in tc["methods"]:
        return {"c0": c0, "grad_fre": None, "mode": ev.plan.mode, "source": "no gradient method",
                "calibration_s": time.perf_counter() - t0}
    evs = [ev] + ([alt] if alt is not None else [])
    t = _timed([ev.train1] + [e.grad1 for e in evs], flat0)
    fres = {e.plan.mode: tg / t[0] for e, tg in zip(evs, t[1:])}
    mode = min(fres, key=fres.get)
    out = {"c0": c0, "mode": mode, "forward_s": t[0], "gradient_s": t[1 + [e.plan.mode for e in evs].index(mode)],
           "measured_fre": fres[mode],
           "grad_fre": float(tc["grad_cost"]) if tc["grad_cost"] > 0 else fres[mode],
           "source": "tuning.grad_cost" if tc["grad_cost"] > 0 else "measured"}
    if alt is not None:
        out["measured_modes"] = fres
    out["calibration_s"] = time.perf_counter() - t0
    return out


def methods_from(tc, budget) -> list:
    out = []
    for m in tc["methods"]:
        if m == "gradient":
            out.append(search.GradientSearch(budget, tc["lr"], tc["clip"], screen=tc["screen"],
                                             radius=tc["screen_radius"], starts=tc["starts"], rung=tc["rung"],
                                             chunk=tc["blackbox_chunk"], eval_every=tc["eval_every"],
                                             patience=tc["patience"]))
        elif m == "random":
            out.append(search.RandomSearch(budget, tc["sigma"], chunk=tc["blackbox_chunk"]))
        elif m == "cma_es":
            out.append(search.CMAES(budget, tc["sigma"]))
    return out


def _point(st) -> list:
    return [st["spent"], st["wall_s"], st.get("best_heldout")]


def _heldout_summary(ev: Evaluators, x, spec) -> dict:
    """The held-out batch at x: the mean cost, each term's mean, every rollout's cost, the
    violating steps and rollouts, the peak torque and the diverged rollouts."""
    c, (terms, met) = ev.heldout(x)
    v = np.asarray(met.violations)
    per = np.asarray(tuner.rollout_cost(terms), np.float64)
    return {"cost": finite_or_none(c), "terms": {k: finite_or_none(np.mean(np.asarray(t))) for k, t in terms.items()},
            "costs": [finite_or_none(x) for x in per],
            "ppb_violations": int(v.sum()), "violating_rollouts": int((v > 0).sum()),
            "tau_peak": float(np.nanmax(np.asarray(met.tau_peak))), "diverged_rollouts": int(np.sum(
                np.asarray(met.nonfinite) > 0))}


@functools.lru_cache(maxsize=16)
def _recorded(scn, spec, name):
    """(u, batch params) -> (theta_hat (B, T, m), t (T,)) of the batch's rollouts at gains u,
    jitted once per recorded scenario."""
    def f(u, params):
        gains = jax.vmap(lambda g: tuner.apply(g, u, spec, name))(params.gains)
        tr = jax.vmap(lambda p: rollout.rollout(scn, p))(params._replace(gains=gains))
        return tr.record.theta_hat, tr.record.t[0]
    return jax.jit(f)


def identification_check(s: Setup, u, every: int = 10) -> dict | None:
    """The held-out rollouts at gains u, recorded every `every` steps: per rollout the
    worst relative error of any parameter, |theta_hat_i - theta_i| / s_i, over the samples
    at or after T_f (the controller's bound T_s + T_c + T_e at these gains; None where it
    has none, or T_f beyond the tuning horizon) and at the end. None for a controller that
    estimates nothing."""
    b, name = s.built, s.name
    if not b.scenario.controller.learns or b.theta.size == 0:
        return None
    entry = registry.get(name)
    Tf = None
    if entry.time_bound is not None:
        cfg = copy.deepcopy(s.cfg)
        vals = tuner.constrained(u, s.spec, name)
        if "Tc" in vals and name in cfg:
            cfg[name]["Tc"] = float(vals["Tc"])
        Tf = entry.time_bound(cfg)
    steps = b.scenario.steps
    scn = dataclasses.replace(b.scenario, record_every=rollout.record_every_for(steps, every))
    th, t = _recorded(scn, s.spec, name)(u, s.held.params)
    m = b.theta.size
    th = np.asarray(th, np.float64)[..., :m]  # (B, T, m)
    rel = np.abs(th - np.asarray(s.held.theta, np.float64)[:, None]) / np.asarray(s.held.theta_scale, np.float64)[:, None]
    worst = np.where(np.isfinite(rel), rel, np.inf).max(axis=-1)  # (B, T)
    t = np.asarray(t, np.float64)
    final = worst[:, -1]
    out = {"Tf": Tf, "worst_final": float(final.max()), "worst_final_per_rollout": final.tolist()}
    if Tf is not None and Tf <= t[-1]:
        after = worst[:, t >= Tf - 1e-9].max(axis=1)
        out.update(worst_after_Tf=float(after.max()), worst_after_Tf_per_rollout=after.tolist(),
                   rollouts_within_5pct_after_Tf=int((after <= 0.05).sum()), rollouts=int(after.size))
    else:
        out.update(worst_after_Tf=None, rollouts_within_5pct_after_Tf=None, rollouts=int(final.size))
    return out


def select_method(methods: dict, select: str) -> str:
    """The method whose gains tuned.toml holds (tuning.select): 'gradient' where it ran;
    else ('best') the lowest training cost among the methods whose best candidate kept
    every held-out rollout finite (a finite held-out cost, no diverged rollout), or among
    all of them where none did. methods: {name: {"train_cost", "heldout": {"cost",
    "diverged_rollouts"}}} as the report holds them."""
    if select == "gradient" and "gradient" in methods:
        return "gradient"
    finite = lambda m: methods[m]["train_cost"] if methods[m]["train_cost"] is not None else math.inf
    kept = [m for m in methods if methods[m]["heldout"]["cost"] is not None
            and not methods[m]["heldout"]["diverged_rollouts"]]
    return min(kept or methods, key=finite)


def resume_key(cfg, budget: float) -> dict:
    """What a tune of `cfg` (the config as passed to run_tuning, before `setup`) with
    `budget` may continue: app.resume.run_key (library version, the config's content hash,
    tuning.seed / distribution / batch / heldout, the budget, the cost weights) and the
    controller tuned. run_tuning records it, with the decision variables, as state['key']."""
    return app_resume.run_key(cfg, budget, controller=cfg["controller"]["name"])


def run_tuning(cfg, *, checkpoint: Checkpoint | None = None, resume: bool = False,
               progress: Callable | None = None, budget: float | None = None) -> dict:
    """Tune controller.name's gains with every method of tuning.methods (budget: FRE per
    method, default tuning.budget); returns the result (what tuning.json holds, plus
    `tuned_config`, the TOML dict of the selected gains). See the module docstring."""
    t_start = time.perf_counter()
    budget = float(budget if budget is not None else cfg["tuning"]["budget"])
    key = resume_key(cfg, budget)
    saved = checkpoint.load() if (resume and checkpoint is not None) else None
    app_resume.check(saved, key, STATE_VERSION, "the checkpoint")  # before anything is built or compiled
    s = setup(cfg)
    tc, b, spec, name = s.cfg["tuning"], s.built, s.spec, s.name
    if budget < tc["batch"]:
        raise config.ConfigError("tuning.budget", f"{budget:g} is below one training batch ({tc['batch']} rollouts)")
    u0 = {k: jnp.asarray(v, b.dtype) for k, v in tuner.init_u(b.params.gains, spec, name).items()}
    flat0, unravel = jax.flatten_util.ravel_pytree(u0)
    variables = [[k, int(np.size(u0[k]))] for k in sorted(u0)]  # the decision variables and their sizes
    app_resume.check(saved, {"variables": variables}, STATE_VERSION, "the checkpoint",
                     notes={"variables": "tuning.per_joint, tuning.gamma or tuning.tune_k differ"})
    state = saved or {"version": STATE_VERSION, "methods": {}, "key": {**key, "variables": variables}}
    state["variables"] = variables
    # with grad_mode = 'auto' a resumed run keeps the gradient mode its calibration chose
    stored = state.get("calibration", {}).get("mode")
    mode = stored if tc["grad_mode"] == "auto" else tc["grad_mode"]
    ev = evaluators(s, u0, mode)
    if "calibration" not in state or (tc["grad_cost"] > 0 and state["calibration"]["grad_fre"] != tc["grad_cost"]) \
            or ("gradient" in tc["methods"] and state["calibration"]["grad_fre"] is None) \
            or (stored is not None and stored != ev.plan.mode):
        alt = None
        # both modes are measured only before any work (a run never changes its mode midway) and
        # not with a fixed tuning.grad_cost (whose point is a path that does not depend on timings)
        if not state["methods"] and tc["grad_cost"] <= 0 and "gradient" in tc["methods"] and ev.plan.close_call():
            alt = evaluators(s, u0, "forward" if ev.plan.mode == "reverse" else "reverse")
        state["calibration"] = calibrate(ev, flat0, tc, alt)
        if alt is not None and state["calibration"]["mode"] == alt.plan.mode:
            ev = alt
        state["calibration"]["why"] = _why(ev, state["calibration"])
    cal = state["calibration"]
    prob = search.Problem(np.asarray(flat0), unravel, tc["batch"], ev.train, ev.grad, cal["grad_fre"] or 0.0,
                          cal["c0"], tc["seed"], b.dtype, stages=len(surrogate_widths(tc)))
    h0 = _heldout_summary(ev, flat0, spec)
    save = (lambda: checkpoint.save(state)) if checkpoint is not None else (lambda: None)
    for method in methods_from(tc, budget):
        st = state["methods"].get(method.name)
        if st is None:
            st = method.init(prob)
            st["curve"] = [[0.0, 0.0, h0["cost"]]]
            st["best_heldout"] = h0["cost"]
            st["improved"] = False
        while not method.done(st):
            t = time.perf_counter()
            st = method.step(prob, st)
            st["wall_s"] += time.perf_counter() - t
            if st.pop("improved", False):  # held-out cost of the new incumbent (curves only; never selects)
                st["best_heldout"] = finite_or_none(ev.heldout(jnp.asarray(st["best_u"], b.dtype))[0])
            st["improved"] = False
            if _point(st)[0] != st["curve"][-1][0]:  # a unit of work that spent nothing adds no point
                st["curve"].append(_point(st))
            state["methods"][method.name] = st
            save()
            if progress is not None:
                progress(method.name, st["spent"], budget, st["best_train"])
        state["methods"][method.name] = st
    save()
    return _report(s, ev, state, flat0, unravel, h0, budget, time.perf_counter() - t_start)


def _report(s: Setup, ev: Evaluators, state, flat0, unravel, h0, budget, total_s) -> dict:
    tc, b, spec, name = s.cfg["tuning"], s.built, s.spec, s.name
    methods = {}
    for mname, st in state["methods"].items():
        x = jnp.asarray(st["best_u"], b.dtype)
        u = unravel(x)
        om, io = tuner.margins(u, spec, name)
        methods[mname] = {"budget": st["budget"], "spent": st["spent"], "rollouts": st["rollouts"],
                          "wall_s": st["wall_s"], "train_cost": st["best_train"],
                          "heldout": _heldout_summary(ev, x, spec), "gains": tuner.gains_dict(u, spec, name),
                          "omega_margin": om, "iota_margin": io, "identification": identification_check(s, u)}
        for k in ("pop", "gens", "n", "schedule", "start_ids", "descents", "screen_c", "trace"):
            if k in st:
                methods[mname][k] = st[k]
    sel = select_method(methods, tc["select"])
    u_sel = unravel(jnp.asarray(state["methods"][sel]["best_u"], b.dtype))
    h_sel = methods[sel]["heldout"]
    names = [k for k in tuner.tunable(name, spec)]
    return {
        "controller": name, "config": s.cfg.get("_path"), "device": str(jax.devices()[0].device_kind),
        "variables": int(flat0.size), "tunable": names, "budget_fre": budget,
        "gradient": {**state["calibration"], "why": state["calibration"].get("why", ev.plan.why),
                     "mode": ev.plan.mode, "checkpoint_levels": ev.plan.levels, "residual_mb": ev.plan.residual_mb,
                     "surrogate": tc["grad_surrogate"], "surrogate_width": tuner.as_number(tc["surrogate_width"])},
        "cost_weights": {k: getattr(spec, k) for k in ("w_ise", "w_effort", "w_tv", "w_barrier", "w_param",
                                                        "w_param_window", "w_violation", "w_tail", "tail_fraction",
                                                        "barrier_level")},
        "distribution": tc["distribution"], "seed": tc["seed"], "batch": tc["batch"], "heldout": tc["heldout"],
        "initial": {"train_cost": state["calibration"]["c0"], "heldout": h0,
                    "gains": tuner.gains_dict(unravel(flat0), spec, name)},
        "methods": methods,
        "curves": {m: state["methods"][m]["curve"] for m in methods}, "curve_fields": list(CURVE_FIELDS),
        "selected_method": sel,
        "selected": {"method": sel, "train_cost": methods[sel]["train_cost"], "heldout": h_sel,
                     "heldout_reduction": (None if h_sel["cost"] is None or not (h0["cost"] or 0) > 0
                                           else 1.0 - h_sel["cost"] / h0["cost"])},
        "final_gains": tuner.gains_dict(u_sel, spec, name),
        "tau_max": np.asarray(s.cfg["controller"]["tau_max"], np.float64).tolist(),
        "total_wall_s": total_s,
        "tuned_config": tuned_config(s.cfg["_raw"], u_sel, spec, name),
    }


def _why(ev: Evaluators, cal: dict) -> str:
    """Why the run's gradients are in their mode: the plan's reason, or both modes' measured
    cost where the calibration measured both."""
    m = cal.get("measured_modes")
    if not m:
        return ev.plan.why
    return (f"auto: the cost model's estimates were within {tuner.MEASURE_BOTH_WITHIN:g}x of each other, so both "
            "modes were measured: " + ", ".join(f"{k} {v:.2f}" for k, v in sorted(m.items()))
            + f" forward rollouts per gradient (checkpoint depth {ev.plan.levels})")


def first_reaching(curve, target) -> float | None:
    """The FRE at which a tuning curve ([[fre, wall_s, best held-out cost], ...]) first
    reaches `target` or below, a cost within a relative 1e-12 of `target` counting as
    reaching it (a tie up to rounding: the target is usually another curve's final value);
    None if it never does or `target` is None."""
    for fre, _, c in curve:
        if c is not None and target is not None and c <= target + 1e-12 * abs(target):
            return float(fre)
    return None


def write_tuning(out, result: dict, title: str = "") -> None:
    """A tune's outputs in the folder `out`: tuned.toml (result['tuned_config']),
    figures/tuning_curves.png, and tuning.json (the rest of the result; written last, so
    that its presence marks a complete run)."""
    from pathlib import Path

    from ncptc_jax.app.figures import tuning_curves_figure
    from ncptc_jax.app.io import atomic_write_json, atomic_write_text, to_toml

    out = Path(out)
    atomic_write_text(out / "tuned.toml", to_toml(result["tuned_config"]))
    tuning_curves_figure(result["curves"], out / "figures" / "tuning_curves.png", title=title)
    atomic_write_json(out / "tuning.json", {k: v for k, v in result.items() if k != "tuned_config"})
