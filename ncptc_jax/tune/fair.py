"""`ncptc compare CONFIG --tuned`: every controller tuned with the same rollout budget on the
same training batch, then every controller, at its configured (paper) gains and at its
tuned gains, evaluated on the same held-out batch (docs/method.md §13).

Fairness, as built here:
  * one tuner for all: CMA-ES (evosax; `loop.cma_es_search`) in each controller's own
    tuning coordinates u (its registry entry's tuning map: NCLPTC's constrained
    parameterisation, the baselines' positive multipliers of their configured gains), from
    u = 0 (the configured gains) with the same step size, so no controller gets the
    gradient tuner and the others a black box;
  * the same budget: `budget` rollouts each (candidates x training batch members);
  * the same data: the training and held-out batches come from `[tuning]` (initial errors
    and payloads, same seeds), identical for every controller, and the same cost
    (tuning.w_*: tracking, effort, torque variation, barrier) under the same torque limit;
  * the held-out batch is never used for selection: each controller's candidate with the
    lowest training cost is reported.
Per controller and gain set the held-out figures are the mean, standard deviation, min and
max of the per-rollout cost, the number of held-out rollouts with any bound violation and
the violating steps in all, and the peak torque. Results are written atomically after each
controller; `resume=True` skips the controllers already in `comparison_tuned.json`.
"""
from __future__ import annotations

import copy
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ncptc_jax.app.figures import heldout_spread_figure
from ncptc_jax.app.io import atomic_write_json, atomic_write_text
from ncptc_jax.tune import loop, tuner


def _heldout_stats(met, spec):
    """Per-rollout statistics of a held-out batch's streaming metrics."""
    c = np.asarray(jax.vmap(lambda m: tuner.rollout_cost(m, spec))(met), dtype=np.float64)
    v = np.asarray(met.violations)
    finite = np.isfinite(c)
    cf = c[finite]
    return {"cost_mean": float(cf.mean()) if cf.size else None, "cost_std": float(cf.std()) if cf.size else None,
            "cost_min": float(cf.min()) if cf.size else None, "cost_max": float(cf.max()) if cf.size else None,
            "diverged_rollouts": int((~finite).sum()), "rollouts_with_violations": int((v > 0).sum()),
            "violation_steps": int(v.sum()), "rollouts": int(c.size),
            "tau_peak": float(np.nanmax(np.asarray(met.tau_peak))),
            "costs": [float(x) if np.isfinite(x) else None for x in c]}  # every held-out rollout (the figure's dots)


def tune_one(cfg, name, budget, ckpt, progress=True):
    """CMA-ES tuning of controller `name` with `budget` training rollouts; returns its entry
    of comparison_tuned.json and the tuned u."""
    c = copy.deepcopy(cfg)
    c["controller"]["name"] = name
    c, b, spec, train, held = loop.setup(c)
    scn = b.scenario
    cost_tr = jax.jit(tuner.make_cost(scn, train, spec, name))
    cost_ho = jax.jit(tuner.make_cost(scn, held, spec, name))
    u0 = {k: jnp.asarray(v, b.dtype) for k, v in tuner.init_u(b.params.gains, spec, name).items()}
    tc = c["tuning"]
    n_eval = max(1, budget // tc["batch"])
    t0 = time.perf_counter()
    res = loop.cma_es_search(cost_tr, cost_ho, u0, n_eval, tc, ckpt, progress)
    wall = time.perf_counter() - t0
    _, met0 = cost_ho(u0)
    _, met1 = cost_ho(res["u"])
    entry = {
        "tunable": list(tuner.tunable(name)), "rollouts_used": res["rollouts"], "population": res["population"],
        "generations": res["generations"], "wall_s": wall, "train_cost_paper": loop._fin(cost_tr(u0)[0]),
        "train_cost_tuned": res["train"],
        "paper": _heldout_stats(met0, spec), "tuned": _heldout_stats(met1, spec),
        "tuned_gains": {k: tuner.as_number(x) for k, x in tuner.constrained(res["u"], spec, name).items()},
        "curve": res["curve"],
    }
    return entry, res["u"], spec


def _fmt(x, f="{:.3g}"):
    return "-" if x is None else f.format(x)


def markdown(results: dict, budget: int) -> str:
    def table(which):
        rows = ["| controller | held-out cost mean ± std | min – max | rollouts with violations | violating steps | peak τ [N m] |",
                "|---|---|---|---|---|---|"]
        best = min((r[which]["cost_mean"] for r in results.values() if r[which]["cost_mean"] is not None), default=None)
        for n, r in results.items():
            s = r[which]
            mean = f"{_fmt(s['cost_mean'])} ± {_fmt(s['cost_std'])}"
            if s["cost_mean"] is not None and s["cost_mean"] == best:
                mean = f"**{mean}**"
            rows.append(f"| {n} | {mean} | {_fmt(s['cost_min'])} – {_fmt(s['cost_max'])} | "
                        f"{s['rollouts_with_violations']} / {s['rollouts']} | {s['violation_steps']} | {_fmt(s['tau_peak'])} |")
        return "\n".join(rows)

    return ("## Paper (configured) gains, held-out batch\n\n" + table("paper") + "\n\n"
            f"## Tuned gains (CMA-ES, {budget} training rollouts each), same held-out batch\n\n" + table("tuned") + "\n\n"
            "Cost: the tuner's (tuning.w_*: tracking ISE, effort, torque variation, bound barrier) per held-out "
            "rollout, under tuning.tau_max; bold: the lowest mean. Every controller was tuned by the same CMA-ES "
            "from its configured gains with the same budget on the same training batch (ncptc_jax/tune/fair.py).\n")


def compare_tuned(cfg, out: Path, budget: int | None = None, names=None, resume=False, progress=True):
    """Tune every controller of `names` (default controller.compare) with `budget` training
    rollouts each (default tuning.iters x tuning.batch x 8) and write OUT/comparison_tuned.json,
    comparison_tuned.md and tuned_<name>.toml. Returns the results dict."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = list(names or cfg["controller"]["compare"])
    tc = cfg["tuning"]
    budget = budget or tc["iters"] * tc["batch"] * 8
    path = out / "comparison_tuned.json"
    doc = json.loads(path.read_text()) if resume and path.exists() else {}
    if doc.get("budget") != budget:
        doc = {"config": cfg.get("_path"), "budget": budget, "tuner": "cma_es (evosax)", "sigma_init": loop.CMA_SIGMA,
               "device": str(jax.devices()[0].device_kind), "controllers": {}}
    for name in names:
        if name in doc["controllers"]:
            continue
        ckpt = out / f"checkpoint_{name}.json"
        if not resume and ckpt.exists():
            ckpt.unlink()
        entry, u, spec = tune_one(cfg, name, budget, ckpt, progress)
        doc["controllers"][name] = entry
        atomic_write_text(out / f"tuned_{name}.toml", loop.to_toml(loop.tuned_config(cfg["_raw"], u, spec, name)))
        atomic_write_json(path, doc)
        atomic_write_text(out / "comparison_tuned.md", markdown(doc["controllers"], budget))
        heldout_spread_figure(doc["controllers"], out / "figures" / "heldout_spread.png", title=str(cfg.get("_path", "")))
        p, t = entry["paper"], entry["tuned"]
        print(f"  {name:20s} held-out cost {_fmt(p['cost_mean'])} -> {_fmt(t['cost_mean'])} "
              f"(violating rollouts {p['rollouts_with_violations']} -> {t['rollouts_with_violations']}), "
              f"{entry['wall_s']:.0f} s")
    return doc
