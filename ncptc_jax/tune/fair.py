"""`ncptc compare CONFIG --tuned`: every controller tuned with the same rollout budget on the
same training batch, then every controller, at its configured (paper) gains and at its
tuned gains, evaluated on the same held-out batch (docs/method.md §13).

Fairness, as built here:
  * one tuner for all: CMA-ES (evosax; `search.CMAES` through `loop.run_tuning`) in each controller's own
    tuning coordinates u (its registry entry's tuning map: NCLPTC's constrained
    parameterisation, the baselines' positive multipliers of their configured gains), from
    u = 0 (the configured gains) with the same step size, so no controller gets the
    gradient tuner and the others a black box;
  * the same budget: `budget` rollouts each (candidates x training batch members), in the
    same coordinates (every u a log scale) with the same step size tuning.sigma;
  * the same data: the training and held-out batches come from `[tuning]` (initial errors
    and payloads, same seeds), identical for every controller, and the same cost
    (tuning.w_*: tracking, effort, torque variation, barrier) under the same torque limit;
  * the held-out batch is never used for selection: each controller's candidate with the
    lowest training cost is reported.
Per controller and gain set the held-out figures are the mean, standard deviation, min and
max of the per-rollout cost, the number of held-out rollouts with any bound violation and
the violating steps in all, and the peak torque. Results are written atomically after each
controller; `resume=True` keeps the controllers already in `comparison_tuned.json` and
continues only a comparison of the same key (`compare_tuned`).
"""
from __future__ import annotations

import copy
import json
import time
from pathlib import Path

import jax
import numpy as np

from ncptc_jax.app import resume as app_resume
from ncptc_jax.app.figures import heldout_spread_figure
from ncptc_jax.app.io import JsonCheckpoint, atomic_write_json, atomic_write_text, to_toml
from ncptc_jax.tune import loop

DOC_VERSION = 1  # the layout of comparison_tuned.json


def _stats(h: dict) -> dict:
    """Per-rollout statistics of a held-out summary (loop._heldout_summary)."""
    c = np.asarray([np.nan if x is None else x for x in h["costs"]], np.float64)
    finite = np.isfinite(c)
    cf = c[finite]
    return {"cost_mean": float(cf.mean()) if cf.size else None, "cost_std": float(cf.std()) if cf.size else None,
            "cost_min": float(cf.min()) if cf.size else None, "cost_max": float(cf.max()) if cf.size else None,
            "diverged_rollouts": int((~finite).sum()), "rollouts_with_violations": h["violating_rollouts"],
            "violation_steps": h["ppb_violations"], "rollouts": int(c.size), "tau_peak": h["tau_peak"],
            "costs": h["costs"]}  # every held-out rollout (the figure's dots)


def tuning_config(cfg, name):
    """The config `name` is tuned with: controller.name, and CMA-ES alone in the scalar map
    (tuning.methods = ['cma_es'], per_joint false, a scalar Gamma, k tuned)."""
    c = copy.deepcopy(cfg)
    c["controller"]["name"] = name
    c["tuning"] = dict(c["tuning"], methods=["cma_es"], per_joint=False, gamma="scalar", tune_k=True)
    return c


def tune_one(cfg, name, budget, ckpt, progress=None):
    """CMA-ES tuning of controller `name` with `budget` training rollouts (loop.run_tuning
    with tuning.methods = ['cma_es'], checkpointed in the file `ckpt`); returns its entry
    of comparison_tuned.json and the tuned config (a TOML dict)."""
    c = tuning_config(cfg, name)
    t0 = time.perf_counter()
    res = loop.run_tuning(c, checkpoint=JsonCheckpoint(ckpt), resume=True, progress=progress, budget=budget)
    wall = time.perf_counter() - t0
    m = res["methods"]["cma_es"]
    entry = {
        "tunable": res["tunable"], "rollouts_used": m["rollouts"], "population": m["pop"],
        "generations": m["gens"], "wall_s": wall, "train_cost_paper": res["initial"]["train_cost"],
        "train_cost_tuned": m["train_cost"],
        "paper": _stats(res["initial"]["heldout"]), "tuned": _stats(m["heldout"]),
        "tuned_gains": m["gains"], "curve": [[fre, h] for fre, _, h in res["curves"]["cma_es"]],
    }
    return entry, res["tuned_config"]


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


def compare_tuned(cfg, out: Path, budget: float | None = None, names=None, resume=False, on_done=None):
    """Tune every controller of `names` (default controller.compare) with `budget` training
    rollouts each (default tuning.budget) and write OUT/comparison_tuned.json,
    comparison_tuned.md and tuned_<name>.toml; on_done(name, entry) is called after each
    controller. Returns the results dict.

    resume=True continues the comparison in `out`: the controllers in comparison_tuned.json
    are kept, a controller's checkpoint_<name>.json is continued. comparison_tuned.json
    records its key (app.resume.run_key: library version, the config's content hash, the
    batches' seed and sizes, the budget, the cost weights) and every checkpoint its tune's
    (loop.resume_key); a file of another key, another version or none is a ConfigError on
    '--resume' naming each differing item, raised before any controller is tuned. Without
    resume an earlier comparison in `out` (its json, md, checkpoints, tuned configs) is
    removed first."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = list(names or cfg["controller"]["compare"])
    tc = cfg["tuning"]
    budget = budget or tc["budget"]
    path = out / "comparison_tuned.json"
    key = app_resume.run_key(cfg, budget)
    doc = None
    if resume:
        doc = json.loads(path.read_text()) if path.exists() else None
        app_resume.check(doc, key, DOC_VERSION, str(path))
        for name in names:  # every checkpoint this run would continue, before any tuning
            ckpt = out / f"checkpoint_{name}.json"
            if name not in (doc or {}).get("controllers", {}):
                app_resume.check(JsonCheckpoint(ckpt).load(), loop.resume_key(tuning_config(cfg, name), budget),
                                 loop.STATE_VERSION, str(ckpt))
    else:
        for f in [path, out / "comparison_tuned.md", *out.glob("checkpoint_*.json"), *out.glob("tuned_*.toml")]:
            f.unlink(missing_ok=True)
    if doc is None:
        doc = {"version": DOC_VERSION, "key": key, "config": cfg.get("_path"), "budget": budget,
               "tuner": "cma_es (evosax)", "sigma_init": tc["sigma"], "device": str(jax.devices()[0].device_kind),
               "controllers": {}}
    for name in names:
        if name in doc["controllers"]:
            continue
        ckpt = out / f"checkpoint_{name}.json"
        entry, tuned = tune_one(cfg, name, budget, ckpt)
        doc["controllers"][name] = entry
        atomic_write_text(out / f"tuned_{name}.toml", to_toml(tuned))
        atomic_write_json(path, doc)
        atomic_write_text(out / "comparison_tuned.md", markdown(doc["controllers"], budget))
        heldout_spread_figure(doc["controllers"], out / "figures" / "heldout_spread.png", title=str(cfg.get("_path", "")))
        if on_done is not None:
            on_done(name, entry)
    return doc
