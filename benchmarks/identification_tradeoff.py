"""Tracking against identification: two tunes' selected gains on one held-out batch.

Both gain sets (each tune's tuning.json, its selected method's gains) are evaluated on the
held-out batch of one config (by default the identification-aware tune's, so the same
rollouts, horizon and cost weights for both): the tracking part of the cost (ISE, effort,
torque variation, barrier), the identification term, and, per rollout, the worst relative
parameter error from T_f = T_s + T_c + T_e on (tune/loop.py: identification_check).

    python benchmarks/identification_tradeoff.py \\
        --tracking out/case1_scalar/tuning.json --identification out/case1_identification/tuning.json \\
        --config configs/tuning/case1_identification.toml \\
        --out benchmarks/results/tuning/case1_identification_tradeoff_cpu2_YYYYMMDD.json
"""
from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ncptc_jax.app import config
from ncptc_jax.app.io import atomic_write_json
from ncptc_jax.tune import loop, tuner


def config_with(path, gains) -> dict:
    """The config with a tuning.json gains dict written in as the configured gains."""
    cfg0 = config.load(path)
    g0 = np.asarray(cfg0["learning"]["Gamma"], np.float64)
    gam = g0 * np.asarray(gains["Gamma"], np.float64)
    ov = {"nclptc.k": gains["k"], "nclptc.mu": gains["mu"], "nclptc.lam": gains["lam"],
          "nclptc.omega": gains["omega"], "nclptc.Tc": gains["Tc"],
          "learning.Gamma": gam.tolist() if gam.ndim else float(gam)}
    return config.load(path, ov)


def evaluate(path, gains) -> dict:
    s = loop.setup(config_with(path, gains))
    u0 = {k: jnp.asarray(v, s.built.dtype) for k, v in tuner.init_u(s.built.params.gains, s.spec, s.name).items()}
    cost = tuner.make_cost(s.built.scenario, s.held, s.spec, s.name)
    c, (terms, met) = jax.jit(cost)(u0)
    terms = {k: np.asarray(v, np.float64) for k, v in terms.items()}
    track = sum(terms[k] for k in tuner.TRACKING_TERMS)
    ident = loop.identification_check(s, u0)
    return {"gains": gains, "cost": float(c), "tracking_cost": float(track.mean()),
            "terms": {k: float(v.mean()) for k, v in terms.items()},
            "ppb_violations": int(np.asarray(met.violations).sum()), "identification": ident}


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tracking", required=True, help="tuning.json of the tracking-only tune")
    ap.add_argument("--identification", required=True, help="tuning.json of the identification-aware tune")
    ap.add_argument("--config", default="configs/tuning/case1_identification.toml")
    ap.add_argument("--out", default="out/identification_tradeoff.json")
    a = ap.parse_args(argv)
    res = {"command": "python benchmarks/identification_tradeoff.py " + " ".join(argv), "config": a.config,
           "device": str(jax.devices()[0].device_kind), "host": platform.node(),
           "commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()}
    for key, path in (("tracking_only", a.tracking), ("identification_aware", a.identification)):
        doc = json.loads(Path(path).read_text())
        res[key] = {"tuning_json": path, "selected_method": doc["selected_method"],
                    **evaluate(a.config, doc["final_gains"])}
    t0, t1 = res["tracking_only"]["tracking_cost"], res["identification_aware"]["tracking_cost"]
    res["tracking_cost_ratio"] = t1 / t0
    print(f"tracking cost {t0:.4g} (tracking-only) vs {t1:.4g} (identification-aware): x{t1 / t0:.3f}")
    for key in ("tracking_only", "identification_aware"):
        i = res[key]["identification"]
        print(f"  {key}: worst error after T_f {i['worst_after_Tf']} (T_f {i['Tf']}), "
              f"{i['rollouts_within_5pct_after_Tf']} / {i['rollouts']} rollouts within 5 %")
    atomic_write_json(Path(a.out), res)
    print(f"-> {a.out}")


if __name__ == "__main__":
    main()
