"""The gradient tuner against CMA-ES on one `[tuning]` table over several seeds: is a
comparison of one tune a property of the methods or of one draw?

`tuning.seed` draws the training and held-out batches and every method's randomness, so
each seed is a paired comparison on its own problem instance (both methods on the same
batches, budget and cost). Per seed: each method's FRE spent, training and held-out cost,
held-out violations, gains and curve; the gradient's best held-out cost at a third of
CMA-ES's spent budget, and the FRE at which its curve first reached CMA-ES's final held-out
cost (None: never), the criterion of the gradient tuner's issue.

    python benchmarks/tuning_seeds.py --seeds 2,3,4,5 \\
        --out benchmarks/results/tuning/case1_seeds_gradient_cma_cpu2_YYYYMMDD.json

`--set SECTION.KEY=VALUE` (repeatable) changes the table for every seed, e.g.
`--set tuning.tune_k=false`. Resumable: seeds already in `--out` are skipped (with the same
overrides only); the file is rewritten atomically after each seed.
"""
from __future__ import annotations

import argparse
import json
import platform
import subprocess
import time
import tomllib
from pathlib import Path

import jax

from ncptc_jax.app import config
from ncptc_jax.app.io import atomic_write_json
from ncptc_jax.tune import loop


def run_seed(cfg_path: str, seed: int, methods=("gradient", "cma_es"), overrides=None) -> dict:
    cfg = config.load(cfg_path, {**(overrides or {}), "tuning.seed": seed, "tuning.methods": list(methods)})
    t = time.perf_counter()
    r = loop.run_tuning(cfg)
    row = {"seed": seed, "wall_s": time.perf_counter() - t, "gradient_calibration": r["gradient"],
           "initial_heldout": r["initial"]["heldout"]["cost"]}
    for m in methods:
        g = r["methods"][m]
        row[m] = {"spent": g["spent"], "train": g["train_cost"], "heldout": g["heldout"]["cost"],
                  "heldout_violating_rollouts": g["heldout"]["violating_rollouts"], "gains": g["gains"],
                  "curve": r["curves"][m]}
    target, third = row["cma_es"]["heldout"], row["cma_es"]["spent"] / 3.0
    curve = r["curves"]["gradient"]
    row["gradient_reached_cma_final_at_fre"] = loop.first_reaching(curve, target)
    before = [c for c in curve if c[0] <= third]
    row["gradient_best_heldout_at_third"] = before[-1][2] if before else None
    return row


def main(argv=None):
    import sys

    argv = sys.argv[1:] if argv is None else list(argv)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="configs/case1_regulation.toml")
    ap.add_argument("--seeds", default="2,3,4,5", help="tuning.seed values, comma-separated")
    ap.add_argument("--out", default="out/tuning_seeds.json")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="a config override (VALUE in TOML: true, 0.2, [0.5, 0.1], \"x\"); repeatable")
    a = ap.parse_args(argv)
    overrides = {k: tomllib.loads(f"v = {v}")["v"] for k, v in (x.split("=", 1) for x in a.set)}
    seeds = [int(s) for s in a.seeds.split(",")]
    out = Path(a.out)
    res = json.loads(out.read_text()) if out.exists() else {
        "command": "python benchmarks/tuning_seeds.py " + " ".join(argv), "config": a.config,
        "device": str(jax.devices()[0].device_kind), "host": platform.node(),
        "commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip(),
        "overrides": overrides, "curve_fields": list(loop.CURVE_FIELDS), "runs": []}
    if res.get("overrides", {}) != overrides:
        raise SystemExit(f"{out} holds a study with overrides {res.get('overrides', {})}, not {overrides}: "
                         "give another --out")
    done = {r["seed"] for r in res["runs"]}
    for sd in seeds:
        if sd in done:
            continue
        row = run_seed(a.config, sd, overrides=overrides)
        res["runs"].append(row)
        atomic_write_json(out, res)
        third = row["gradient_best_heldout_at_third"]  # None: no point of the curve by then
        print(f"seed {sd}: CMA-ES final held-out {row['cma_es']['heldout']:.4e}; gradient final "
              f"{row['gradient']['heldout']:.4e}, at a third {third if third is None else f'{third:.4e}'}, "
              f"reached CMA-ES's final at {row['gradient_reached_cma_final_at_fre']} FRE", flush=True)
    print(f"-> {out}")


if __name__ == "__main__":
    main()
