"""Variants of the gradient tuner on one `[tuning]` table, at a budget of a fraction of the
table's: does a different global phase, step or gradient reach a target held-out cost
(by default CMA-ES's final one from a committed tune) within that budget?

Each variant is the shipped table with some `tuning.*` keys replaced, tuned by the
gradient method alone (`methods = ["gradient"]`, same training and held-out batches,
same FRE accounting as `ncptc tune`). A variant named `polish:<B1>` is two runs: the
shipped gradient tuner for B1 FRE, then adam on the *exact* (sat) pathwise gradient from
its selected gains (no screening, `grad_surrogate = "none"`, lr `--polish-lr`) for the
rest of the budget: the "last phase on exact gradients" that the surrogate's
misalignment at its optimum suggests (gradient_alignment.py).

    python benchmarks/gradient_variants.py --target benchmarks/results/tuning/case1_scalar_tune_cpu2_20261217.json:cma_es \\
        --out benchmarks/results/tuning/gradient_variants_case1_cpu2_YYYYMMDD.json

Per variant: the overrides, the FRE spent, the selected training and held-out costs, the
held-out violations, the FRE at which the held-out curve first reached the target (None:
never), the measured gradient cost in FRE and the wall time.
"""
from __future__ import annotations

import argparse
import copy
import json
import platform
import subprocess
import tempfile
import time
from pathlib import Path

import jax

from ncptc_jax.app import config
from ncptc_jax.app.io import atomic_write_json, to_toml
from ncptc_jax.tune import loop

VARIANTS = (  # (label, overrides of the [tuning] table)
    ("shipped", {}),
    ("exact gradients (no surrogate)", {"grad_surrogate": "none"}),
    ("screen radius 1.0, 16 points", {"screen_radius": 1.0, "screen": 16}),
    ("screen radius 1.5", {"screen_radius": 1.5}),
    ("screen radius 2.0, 16 points", {"screen_radius": 2.0, "screen": 16}),
    ("screen radius 2.0, 64 points", {"screen_radius": 2.0, "screen": 64}),
    ("4 starts, halving every 2", {"starts": 4, "rung": 2}),
    ("lr 0.2", {"lr": 0.2}),
    ("surrogate width 0.2", {"surrogate_width": 0.2}),
    ("polish:600", {}),
    ("no screening (adam from u0)", {"screen": 0}),
    ("lr 0.2, surrogate width 0.2", {"lr": 0.2, "surrogate_width": 0.2}),
    ("restart after 3 stalled evaluations", {"patience": 3}),
    ("restart after 3 stalled evaluations; surrogate width 0.2", {"patience": 3, "surrogate_width": 0.2}),
    ("reverse mode", {"grad_mode": "reverse"}),
    ("surrogate width 0.1", {"surrogate_width": 0.1}),
    ("reverse mode, surrogate width 0.1, lr 0.3", {"grad_mode": "reverse", "surrogate_width": 0.1, "lr": 0.3}),
    ("reverse mode, surrogate width 0.1, lr 0.3, 16 screened",
     {"grad_mode": "reverse", "surrogate_width": 0.1, "lr": 0.3, "screen": 16}),
    ("reverse mode, surrogate width 0.5 then 0.1", {"grad_mode": "reverse", "surrogate_width": [0.5, 0.1]}),
    ("reverse mode, surrogate width 0.5 then 0.1, lr 0.2",
     {"grad_mode": "reverse", "surrogate_width": [0.5, 0.1], "lr": 0.2}),
    ("one surrogate width, 0.5", {"surrogate_width": 0.5}),
)


def _row(label, ov, r, target, wall):
    g = r["methods"]["gradient"]
    return {"variant": label, "overrides": ov, "spent_fre": g["spent"], "train_cost": g["train_cost"],
            "heldout_cost": g["heldout"]["cost"], "heldout_violating_rollouts": g["heldout"]["violating_rollouts"],
            "reached_target_at_fre": loop.first_reaching(r["curves"]["gradient"], target),
            "grad_fre": r["gradient"]["grad_fre"], "wall_s": wall, "gains": g["gains"],
            "descents": g.get("descents")}


def run_variant(cfg_path, label, ov, budget, target, polish_lr):
    cfg = config.load(cfg_path, {**{f"tuning.{k}": v for k, v in ov.items()}, "tuning.methods": ["gradient"]})
    t = time.perf_counter()
    if not label.startswith("polish:"):
        r = loop.run_tuning(cfg, budget=budget)
        return _row(label, ov, r, target, time.perf_counter() - t)
    b1 = float(label.split(":")[1])
    r1 = loop.run_tuning(cfg, budget=b1)
    spent1 = r1["methods"]["gradient"]["spent"]
    raw = r1["tuned_config"]
    raw["tuning"] = copy.deepcopy(cfg["_raw"]["tuning"])
    raw["tuning"].update(methods=["gradient"], screen=0, lr=polish_lr, grad_surrogate="none", eval_every=1)
    # beside the config, so that its relative paths (base, model files) resolve as the original's
    with tempfile.NamedTemporaryFile("w", suffix=".toml", dir=Path(cfg_path).parent, delete=False) as fh:
        fh.write(to_toml(raw))
    try:
        cfg2 = config.load(fh.name)
    finally:
        Path(fh.name).unlink()
    r2 = loop.run_tuning(cfg2, budget=budget - spent1)
    row = _row(label, {"phase1_fre": b1, "polish_lr": polish_lr, "grad_surrogate": "none"}, r2, target,
               time.perf_counter() - t)
    row["spent_fre"] += spent1
    c1 = r1["curves"]["gradient"]
    reach1 = loop.first_reaching(c1, target)
    reach2 = row["reached_target_at_fre"]
    row["reached_target_at_fre"] = reach1 if reach1 is not None else (None if reach2 is None else spent1 + reach2)
    row["phase1"] = {"spent_fre": spent1, "train_cost": r1["methods"]["gradient"]["train_cost"],
                     "heldout_cost": r1["methods"]["gradient"]["heldout"]["cost"]}
    return row


def main(argv=None):
    import sys

    argv = sys.argv[1:] if argv is None else list(argv)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="configs/case1_regulation.toml")
    ap.add_argument("--target", required=True, help="TUNING_JSON:METHOD whose final held-out cost is the target")
    ap.add_argument("--fraction", type=float, default=1 / 3, help="budget = this x the table's tuning.budget")
    ap.add_argument("--polish-lr", type=float, default=0.03)
    ap.add_argument("--only", default=None, help="variant labels separated by '|' (default: all)")
    ap.add_argument("--out", default="out/gradient_variants.json")
    a = ap.parse_args(argv)
    path, method = a.target.rsplit(":", 1)
    tj = json.loads(Path(path).read_text())
    target = tj["methods"][method]["heldout"]["cost"]
    budget = a.fraction * float(config.load(a.config)["tuning"]["budget"])
    only = set(a.only.split("|")) if a.only else None
    res = {"command": "python benchmarks/gradient_variants.py " + " ".join(argv), "config": a.config,
           "target": {"from": a.target, "heldout_cost": target, "budget_fre": tj["methods"][method]["spent"]},
           "budget_fre": budget, "device": str(jax.devices()[0].device_kind), "host": platform.node(),
           "commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip(),
           "variants": []}
    for label, ov in VARIANTS:
        if only and label not in only:
            continue
        row = run_variant(a.config, label, ov, budget, target, a.polish_lr)
        res["variants"].append(row)
        print(f"{label}: held-out {row['heldout_cost']:.4e} at {row['spent_fre']:.0f} FRE, reached target at "
              f"{row['reached_target_at_fre']}", flush=True)
        atomic_write_json(Path(a.out), res)
    print(f"-> {a.out}")


if __name__ == "__main__":
    main()
