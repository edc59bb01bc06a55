"""`ncptc tune CONFIG --out DIR [--resume]`: gradient tuning with optax, checkpointed
atomically every iteration, with two black-box baselines at the same rollout budget (random
search and CMA-ES, evosax), and the curves of best held-out cost against rollouts."""
from __future__ import annotations

import copy
import json
import time
from pathlib import Path

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from ncptc_jax.app import build
from ncptc_jax.app import config
from ncptc_jax.laws import references
from ncptc_jax.app.io import atomic_write_json, atomic_write_text

from ncptc_jax.tune import tuner


def to_toml(d: dict) -> str:
    """Minimal TOML writer for configs (tables of scalars, strings, lists)."""
    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, (list, tuple, np.ndarray)):
            return "[" + ", ".join(val(x) for x in list(v)) + "]"
        if isinstance(v, (float, np.floating)):
            return repr(float(v)) if np.isfinite(v) else ("inf" if v > 0 else "-inf")
        return str(v)
    out = []
    for sec, tab in d.items():
        out.append(f"[{sec}]")
        for k, v in tab.items():
            out.append(f"{k} = {val(v)}")
        out.append("")
    return "\n".join(out)


def _finite_list(x):
    a = np.asarray(x)
    if a.dtype.kind == "f":
        a = np.where(np.isfinite(a), a, 0.0)
    return a.tolist()


def setup(cfg):
    tc = cfg["tuning"]
    spec = tuner.TuneSpec(Tc_floor=tc["Tc_floor"], w_ise=tc["w_ise"], w_effort=tc["w_effort"], w_tv=tc["w_tv"],
                      w_barrier=tc["w_barrier"], per_joint=tc["per_joint"])
    cfg = copy.deepcopy(cfg)
    lim = np.asarray(tc["tau_max"], np.float64)
    if np.all(np.isfinite(lim)):  # the tuning's torque limit replaces the controller's
        cfg["controller"]["tau_max"] = np.minimum(lim, np.asarray(cfg["controller"]["tau_max"], np.float64)).tolist()
    cfg["run"]["horizon"] = tc["horizon"]
    cfg["run"]["record_every"] = int(round(tc["horizon"] / cfg["run"]["dt"]))
    cfg["learning"]["T_e"] = min(cfg["learning"]["T_e"], tc["horizon"])
    b = build.build(cfg, cfg["controller"]["name"])
    q_d0 = references.derivatives(b.params.ref, jnp.asarray(0.0, b.params.q0.dtype))[0]
    key = jax.random.PRNGKey(tc["seed"])
    ktr, kho = jax.random.split(key)
    train = tuner.make_batch(b.params, tc["batch"], ktr, tc["e0_spread"], tc["payload_spread"], q_d0)
    held = tuner.make_batch(b.params, tc["heldout"], kho, tc["e0_spread"], tc["payload_spread"], q_d0)
    return cfg, b, spec, train, held


def tuned_config(raw, u, spec, name="nclptc"):
    c = {k: tuner.as_number(v) for k, v in tuner.constrained(u, spec, name).items()}
    raw = copy.deepcopy(raw)
    raw.setdefault("controller", {})["name"] = name
    lim = np.asarray(raw.get("tuning", {}).get("tau_max", np.inf), np.float64)
    if np.all(np.isfinite(lim)):  # the tuned gains were found under this torque limit: keep it
        old = np.asarray(raw["controller"].get("tau_max", np.inf), np.float64)
        new = np.minimum(lim, old)  # a number or a per-joint list, as either was written
        raw["controller"]["tau_max"] = float(new) if new.ndim == 0 else new.tolist()
    tuner.tuning_map(name).write_config(raw, c, name, config.SCHEMA[name])
    raw.pop("tuning", None)
    return raw


def run_tuning(cfg, out: Path, resume=False, iters=None, progress=True):
    t_start = time.perf_counter()
    cfg, b, spec, train, held = setup(cfg)
    name = cfg["controller"]["name"]
    tc = cfg["tuning"]
    iters = iters or tc["iters"]  # stop after this many iterations (the schedule spans tuning.iters)
    scn = b.scenario
    cost_tr = jax.jit(tuner.make_cost(scn, train, spec, name))
    cost_ho = jax.jit(tuner.make_cost(scn, held, spec, name))
    gscn = tuner.surrogate(scn, tc["grad_surrogate"])  # gradients of the smooth surrogate (tuner docstring)
    use_sur = gscn is not scn
    vg = jax.jit(tuner.value_and_grad(tuner.make_cost(gscn, train, spec, name), tc["grad_mode"]))
    sched = optax.cosine_decay_schedule(tc["lr"], max(tc["iters"], 1), alpha=0.1)
    # a step whose cost or gradient is not finite (a diverged rollout) is skipped
    opt = optax.apply_if_finite(optax.chain(optax.clip_by_global_norm(tc["clip"]), optax.adam(sched)), 10**9)
    u0 = {k: jnp.asarray(v, b.dtype) for k, v in tuner.init_u(b.params.gains, spec, name).items()}
    ckpt = out / "checkpoint.json"
    if resume and ckpt.exists():
        st = json.loads(ckpt.read_text())
        u = {k: jnp.asarray(v, b.dtype) for k, v in st["u"].items()}
        ref_leaves, treedef = jax.tree_util.tree_flatten(opt.init(u0))
        leaves = [jnp.asarray(x, dtype=r.dtype) for x, r in zip(st["opt_leaves"], ref_leaves)]
        opt_state = jax.tree_util.tree_unflatten(treedef, leaves)
        history, start, rollouts, best = st["history"], st["iter"], st["rollouts_used"], st.get("best")
    else:
        u, opt_state, history, start, rollouts, best = u0, opt.init(u0), [], 0, 0, None
    flat0, unravel = jax.flatten_util.ravel_pytree(u0)
    p = flat0.size  # decision variables (jacfwd carries p tangents)
    # rollouts per iteration: the gradient (p + 1 tangent-carrying for jacfwd, forward +
    # backward for reverse) and, with a surrogate, one more batch for the true cost
    per_iter = tc["batch"] * (((p + 1) if tc["grad_mode"] == "forward" else 2) + int(use_sur))
    ho_start = cost_ho(u0)[0]
    t0 = time.perf_counter()
    bar = tqdm(range(start, iters), desc="tune", disable=not progress, initial=start, total=iters)
    for it in bar:
        v, met, g = vg(u)
        sur = {}
        if use_sur:
            sur = {"surrogate_cost": float(v) if np.isfinite(float(v)) else None}
            v = cost_tr(u)[0]
        om, io = tuner.margins(u, spec, name)
        history.append({"iter": it, "cost": float(v) if np.isfinite(float(v)) else None, **sur,
                        **{k: tuner.as_number(x) for k, x in tuner.constrained(u, spec, name).items()},
                        "omega_margin": om, "iota_margin": io})
        if np.isfinite(float(v)) and (best is None or float(v) < best["cost"]):
            # the selected iterate: lowest true training cost seen (never the held-out batch)
            best = {"iter": it, "cost": float(v), "u": {k: tuner.as_number(x) for k, x in u.items()},
                    "heldout": _fin(cost_ho(u)[0])}  # for the curves only; selection never reads it
        upd, opt_state = opt.update(g, opt_state, u)
        u = optax.apply_updates(u, upd)
        rollouts += per_iter
        history[-1]["rollouts"] = rollouts
        history[-1]["best_heldout"] = best["heldout"] if best is not None else _fin(ho_start)
        bar.set_postfix(cost=f"{float(v):.4g}")
        leaves = jax.tree_util.tree_leaves(opt_state)
        atomic_write_json(ckpt, {"iter": it + 1, "u": {k: tuner.as_number(x) for k, x in u.items()},
                                 "opt_leaves": [_finite_list(x) for x in leaves], "history": history,
                                 "rollouts_used": rollouts, "best": best})
    wall = time.perf_counter() - t0
    last_tr = float(cost_tr(u)[0])  # the iterate after the last step (not in the history)
    if best is not None and not (np.isfinite(last_tr) and last_tr < best["cost"]):
        u = {k: jnp.asarray(v, b.dtype) for k, v in best["u"].items()}
        selected, final_tr = best["iter"], best["cost"]
    else:
        selected, final_tr = iters, last_tr  # selected_iter == iters: the iterate after the last step
    init_tr = float(cost_tr(u0)[0])
    ho_final, ho_met = cost_ho(u)
    ho_init, ho_met0 = cost_ho(u0)
    ho_init = float(ho_init)
    # black box at equal budget: random search around the start, u0 + 0.7 N(0, I), the
    # candidates evaluated `blackbox_chunk` at a time (> 1: in one vmapped call, so that on a
    # GPU the rollouts of a chunk run in parallel; 1, the default: one call each, the CPU
    # way -- under pytest, after many other compilations, jaxlib 0.10.2's CPU compiler
    # segfaulted twice compiling the nested vmap); progress is checkpointed per chunk
    n_eval = max(1, rollouts // tc["batch"])
    keys = jax.random.split(jax.random.PRNGKey(tc["seed"] + 7), n_eval)
    noise = jax.vmap(lambda kk: jax.random.normal(kk, (p,), b.dtype))(keys)  # (n_eval, p)
    cands = jax.vmap(unravel)(flat0[None] + 0.7 * noise)  # u pytree, leaves (n_eval, ...)
    bb = json.loads(ckpt.read_text()).get("blackbox") if ckpt.exists() else None
    if bb is None or bb.get("n_eval") != n_eval:
        bb = {"n_eval": n_eval, "done": 0, "best": -1, "best_cost": init_tr}
    chunk = tc["blackbox_chunk"]
    if chunk == 1:  # one candidate a call: the training-cost program already compiled above
        cost_many = lambda U: jnp.stack([cost_tr(jax.tree_util.tree_map(lambda x: x[0], U))[0]])
    else:  # candidates x batch in one vmapped call (for a GPU)
        cost_many = jax.jit(jax.vmap(lambda uu: tuner.make_cost(scn, train, spec, name)(uu)[0]))
    bb.setdefault("curve", [])
    bar = tqdm(total=n_eval, initial=bb["done"], desc="random search", disable=not progress)
    while bb["done"] < n_eval:
        lo = bb["done"]
        idx = np.minimum(np.arange(lo, lo + chunk), n_eval - 1)  # a short last chunk repeats its end
        cs = np.asarray(cost_many({k: v[idx] for k, v in cands.items()}), dtype=np.float64)
        improved = False
        for i, c in zip(idx[: min(chunk, n_eval - lo)], cs):
            if np.isfinite(c) and c < bb["best_cost"]:
                bb["best"], bb["best_cost"], improved = int(i), float(c), True
        if improved or not bb["curve"]:  # held-out cost of the best-by-training candidate (curves only)
            bu = u0 if bb["best"] < 0 else {k: v[bb["best"]] for k, v in cands.items()}
            bb["best_heldout"] = _fin(cost_ho(bu)[0])
        bb["done"] = min(n_eval, lo + chunk)
        bb["curve"].append([bb["done"] * tc["batch"], bb["best_heldout"]])
        bar.update(bb["done"] - lo)
        st = json.loads(ckpt.read_text())
        st["blackbox"] = bb
        atomic_write_json(ckpt, st)
    bar.close()
    best_u = u0 if bb["best"] < 0 else {k: v[bb["best"]] for k, v in cands.items()}
    best_c = bb["best_cost"]
    bb_ho, bb_met = cost_ho(best_u)
    bb_ho = float(bb_ho)
    cma = cma_es_search(cost_tr, cost_ho, u0, n_eval, tc, ckpt, progress,
                        cost_many=None if chunk == 1 else cost_many)
    fin = _fin
    # the gains written to tuned.toml: tuning.select = "best" takes the method with the lowest
    # *training* cost (the held-out batch never selects), "gradient" the gradient tuner's;
    # each method's held-out figures were computed above (none is evaluated again)
    summary = {
        "gradient": (final_tr, u, fin(ho_final), int(np.sum(np.asarray(ho_met.violations))),
                     float(np.max(np.asarray(ho_met.tau_peak)))),
        "random": (best_c, best_u, fin(bb_ho), int(np.sum(np.asarray(bb_met.violations))),
                   float(np.max(np.asarray(bb_met.tau_peak)))),
        "cma_es": (cma["train"], cma["u"], cma["heldout"], cma["heldout_ppb_violations"], cma["heldout_tau_peak"]),
    }
    finite_train = lambda m: summary[m][0] if summary[m][0] is not None and np.isfinite(summary[m][0]) else np.inf
    sel = "gradient" if tc["select"] == "gradient" else min(summary, key=finite_train)
    sel_train, u_sel, sel_ho, sel_viol, sel_peak = summary[sel]
    result = {
        "history": history, "train_initial_cost": fin(init_tr), "train_final_cost": fin(final_tr),
        "heldout_initial_cost": fin(ho_init), "heldout_final_cost": fin(ho_final),
        "heldout_ppb_violations": int(np.sum(np.asarray(ho_met.violations))),
        "heldout_tau_peak": float(np.max(np.asarray(ho_met.tau_peak))),
        "heldout_initial_tau_peak": float(np.max(np.asarray(ho_met0.tau_peak))),
        "tau_max": np.asarray(cfg["controller"]["tau_max"], np.float64).tolist(),
        "rollouts_used": rollouts, "grad_mode": tc["grad_mode"],
        "grad_surrogate": tc["grad_surrogate"] if use_sur else "none", "selected_iter": selected,
        "wall_time_s": wall, "total_wall_s": time.perf_counter() - t_start,
        "device": str(jax.devices()[0].device_kind),
        "blackbox": {"method": "random_search", "rollouts_used": n_eval * tc["batch"], "heldout_cost": fin(bb_ho),
                     "train_cost": fin(best_c), "heldout_ppb_violations": int(np.sum(np.asarray(bb_met.violations))),
                     "heldout_tau_peak": float(np.max(np.asarray(bb_met.tau_peak))),
                     "gains": {k: tuner.as_number(x) for k, x in tuner.constrained(best_u, spec, name).items()}},
        "cma_es": {"method": "cma_es (evosax)", "rollouts_used": cma["rollouts"], "heldout_cost": cma["heldout"],
                   "train_cost": cma["train"], "population": cma["population"], "generations": cma["generations"],
                   "heldout_ppb_violations": cma["heldout_ppb_violations"], "heldout_tau_peak": cma["heldout_tau_peak"],
                   "sigma_init": CMA_SIGMA,
                   "gains": {k: tuner.as_number(x) for k, x in tuner.constrained(cma["u"], spec, name).items()}},
        # best held-out cost so far (of each method's best-by-training candidate) against the
        # rollouts spent: the tuner comparison of docs/method.md §13
        "curves": {"gradient": [[0, fin(ho_start)]] + [[h["rollouts"], h["best_heldout"]] for h in history
                                                      if "rollouts" in h],
                   "random": [[0, fin(ho_start)]] + bb["curve"], "cma_es": [[0, fin(ho_start)]] + cma["curve"]},
        "controller": name,
        "gradient_gains": {k: tuner.as_number(x) for k, x in tuner.constrained(u, spec, name).items()},
        # what tuned.toml holds (tuning.select): the method, its costs and its gains
        "selected_method": sel,
        "selected": {"method": sel, "train_cost": fin(sel_train), "heldout_cost": sel_ho,
                     "heldout_ppb_violations": sel_viol, "heldout_tau_peak": sel_peak,
                     "heldout_reduction": None if sel_ho is None or not ho_init > 0 else 1.0 - sel_ho / ho_init},
        "final_gains": {k: tuner.as_number(x) for k, x in tuner.constrained(u_sel, spec, name).items()},
    }
    atomic_write_text(out / "tuned.toml", to_toml(tuned_config(cfg["_raw"], u_sel, spec, name)))
    from ncptc_jax.app.figures import tuning_curves_figure

    tuning_curves_figure(result["curves"], out / "figures" / "tuning_curves.png", title=f"{name}, {cfg.get('_path', '')}")
    atomic_write_json(out / "tuning.json", result)
    return result


def _fin(x):
    x = float(x)
    return x if np.isfinite(x) else None


CMA_SIGMA = 0.7  # initial step size in u, the spread of the random search


def cma_es_search(cost_tr, cost_ho, u0, n_eval, tc, ckpt, progress=True, cost_many=None):
    """CMA-ES (evosax) in the tuner's unconstrained coordinates u from u0 with step size
    CMA_SIGMA, n_eval candidates in all (the random search's budget), each candidate one
    training-batch rollout; the mean is never evaluated separately. The population is
    evosax's default for CMA-ES, 4 + floor(3 ln p). The start u0 is the incumbent: the
    result is u0 unless a candidate's training cost is lower. A non-finite cost is replaced by the
    worst finite one of its generation plus 1 (or 1e30). Checkpointed per generation in
    `ckpt` (key "cma_es"): the evosax state's leaves, so a resumed run continues the same
    search. Returns {u, train, heldout, rollouts, population, generations, curve,
    heldout_ppb_violations, heldout_tau_peak (None where cost_ho gives no rollout metrics)}, curve:
    [rollouts, held-out cost of the best-by-training candidate so far] per generation.
    cost_many: None, one call of cost_tr per candidate (the CPU way); else a function of a
    u pytree with a leading population axis returning (pop,) costs (one vmapped call per
    generation, `tuning.blackbox_chunk` > 1, for a GPU)."""
    from evosax.algorithms import CMA_ES

    flat0, unravel = jax.flatten_util.ravel_pytree(u0)
    p = flat0.size
    pop = 4 + int(3 * np.log(p))
    gens = max(1, n_eval // pop)
    es = CMA_ES(population_size=pop, solution=flat0)
    params = es.default_params.replace(std_init=CMA_SIGMA)
    key = jax.random.PRNGKey(tc["seed"] + 11)
    state0 = es.init(key, flat0, params)
    saved = json.loads(ckpt.read_text()).get("cma_es") if ckpt.exists() else None
    if saved is not None and saved.get("gens") == gens and saved.get("pop") == pop:
        ref, treedef = jax.tree_util.tree_flatten(state0)
        state = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(x, dtype=r.dtype) for x, r in zip(saved["state"], ref)])
        done, best, best_c, best_ho, curve = saved["done"], saved["best"], saved["best_cost"], saved["best_heldout"], saved["curve"]
        best = None if best is None else jnp.asarray(best, flat0.dtype)
        best_c = np.inf if best_c is None else best_c  # JSON holds no inf
    else:
        # the start u0 is the incumbent (as in the random search): a candidate must beat it
        c0 = float(cost_tr(u0)[0])
        state, done, best, best_c, best_ho, curve = state0, 0, None, c0 if np.isfinite(c0) else np.inf, _fin(cost_ho(u0)[0]), []
    ask = jax.jit(es.ask)
    tell = jax.jit(es.tell)
    bar = tqdm(total=gens, initial=done, desc="cma-es", disable=not progress)
    for g in range(done, gens):
        ka, kt = jax.random.split(jax.random.fold_in(key, g))
        X, state = ask(ka, state, params)
        if cost_many is None:
            cs = np.array([float(cost_tr(unravel(X[i]))[0]) for i in range(pop)])
        else:
            cs = np.asarray(cost_many(jax.vmap(unravel)(X)), dtype=np.float64)
        ok = np.isfinite(cs)
        if ok.any() and cs[ok].min() < best_c:
            i = int(np.argmin(np.where(ok, cs, np.inf)))
            best, best_c = X[i], float(cs[i])
            best_ho = _fin(cost_ho(unravel(best))[0])
        fill = (cs[ok].max() + 1.0) if ok.any() else 1e30
        state, _ = tell(kt, X, jnp.asarray(np.where(ok, cs, fill), flat0.dtype), state, params)
        curve.append([(g + 1) * pop * tc["batch"], best_ho])
        bar.update(1)
        st = json.loads(ckpt.read_text()) if ckpt.exists() else {}
        st["cma_es"] = {"gens": gens, "pop": pop, "done": g + 1, "state": [_finite_list(x) for x in jax.tree_util.tree_leaves(state)],
                        "best": None if best is None else np.asarray(best).tolist(), "best_cost": _fin(best_c),
                        "best_heldout": best_ho, "curve": curve}
        atomic_write_json(ckpt, st)
    bar.close()
    u = u0 if best is None else unravel(best)
    ho, ho_met = cost_ho(u)
    viol = getattr(ho_met, "violations", None)
    peak = getattr(ho_met, "tau_peak", None)
    return {"u": u, "train": _fin(best_c) if best is not None else _fin(cost_tr(u0)[0]),
            "heldout": _fin(ho), "rollouts": gens * pop * tc["batch"], "population": pop,
            "generations": gens, "curve": curve,
            "heldout_ppb_violations": None if viol is None else int(np.sum(np.asarray(viol))),
            "heldout_tau_peak": None if peak is None else float(np.max(np.asarray(peak)))}


def main(args):
    cfg = config.load(args.config)
    if getattr(args, "controller", None):
        cfg["controller"]["name"] = config.check_controller(args.controller)
    res = run_tuning(cfg, Path(args.out), resume=args.resume, iters=args.iters)
    print(f"train {res['train_initial_cost']} -> {res['train_final_cost']}; held-out "
          f"{res['heldout_initial_cost']} -> {res['heldout_final_cost']} "
          f"(random search at equal budget: {res['blackbox']['heldout_cost']}; CMA-ES: {res['cma_es']['heldout_cost']}); "
          f"held-out violations {res['heldout_ppb_violations']}; tuned.toml: {res['selected_method']} "
          f"(held-out {res['selected']['heldout_cost']}, violations {res['selected']['heldout_ppb_violations']}) "
          f"-> {args.out}/tuning.json")
    return 0
